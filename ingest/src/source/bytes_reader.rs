//! Bounds-checked little-endian field parsing over an in-memory record body: the bag reader's
//! records, and the framing of the records inside a decompressed chunk for both readers. Every
//! read returns None past the end so corrupt lengths become errors, never panics.

use bytes::Bytes;

pub(crate) struct FieldReader {
    data: Bytes,
    pos: usize,
}

impl FieldReader {
    pub fn new(data: Bytes) -> Self {
        FieldReader { data, pos: 0 }
    }

    pub fn position(&self) -> usize {
        self.pos
    }

    pub fn remaining(&self) -> usize {
        self.data.len().saturating_sub(self.pos)
    }

    pub fn is_empty(&self) -> bool {
        self.remaining() == 0
    }

    /// A zero-copy slice of the next `count` bytes.
    pub fn bytes(&mut self, count: usize) -> Option<Bytes> {
        let end = self
            .pos
            .checked_add(count)
            .filter(|&end| end <= self.data.len())?;
        let slice = self.data.slice(self.pos..end);
        self.pos = end;
        Some(slice)
    }

    /// The next `count` bytes, borrowed (no reference-count traffic for small fields).
    fn borrow(&mut self, count: usize) -> Option<&[u8]> {
        let end = self.pos.checked_add(count)?;
        let slice = self.data.get(self.pos..end)?;
        self.pos = end;
        Some(slice)
    }

    fn array<const N: usize>(&mut self) -> Option<[u8; N]> {
        let slice = self.borrow(N)?;
        let mut array = [0u8; N];
        array.copy_from_slice(slice);
        Some(array)
    }

    pub fn u8(&mut self) -> Option<u8> {
        Some(self.array::<1>()?[0])
    }

    pub fn u32(&mut self) -> Option<u32> {
        self.array().map(u32::from_le_bytes)
    }

    pub fn u64(&mut self) -> Option<u64> {
        self.array().map(u64::from_le_bytes)
    }
}
