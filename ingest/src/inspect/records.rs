//! Random-access reads of a log file for inspect: small record headers are read, bodies that
//! are not needed (chunk payloads, message data) are skipped by seeking.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use crate::source::SourceError;

/// Largest record body read into memory (a longer length field is corruption).
const MAX_BODY: u64 = 1 << 30;

pub(crate) struct LogFile {
    file: File,
    path: PathBuf,
    pub len: u64,
}

impl LogFile {
    pub fn open(path: &Path) -> Result<LogFile, SourceError> {
        let io = |source| SourceError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = File::open(path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        Ok(LogFile {
            file,
            path: path.to_path_buf(),
            len,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn corrupt(&self, offset: u64, reason: impl Into<String>) -> SourceError {
        SourceError::Corrupt {
            path: self.path.clone(),
            offset,
            reason: reason.into(),
        }
    }

    /// `len` bytes at `offset`; None when the file ends first.
    pub fn read_at(&mut self, offset: u64, len: u64) -> Result<Option<Vec<u8>>, SourceError> {
        if offset.checked_add(len).is_none_or(|end| end > self.len) {
            return Ok(None);
        }
        if len > MAX_BODY {
            return Err(self.corrupt(offset, format!("a record claims {len} bytes")));
        }
        let mut buffer = vec![0u8; len as usize];
        let io = |source| SourceError::Io {
            path: self.path.clone(),
            source,
        };
        self.file.seek(SeekFrom::Start(offset)).map_err(io)?;
        self.file.read_exact(&mut buffer).map_err(io)?;
        Ok(Some(buffer))
    }

    /// CRC32 of the bytes `[start, end)`, streamed.
    pub fn crc_of(&mut self, start: u64, end: u64) -> Result<u32, SourceError> {
        let io = |source| SourceError::Io {
            path: self.path.clone(),
            source,
        };
        self.file.seek(SeekFrom::Start(start)).map_err(io)?;
        let mut hasher = crc32fast::Hasher::new();
        let mut rest = end.saturating_sub(start);
        let mut buffer = vec![0u8; 1 << 20];
        while rest > 0 {
            let n = rest.min(buffer.len() as u64) as usize;
            self.file.read_exact(&mut buffer[..n]).map_err(io)?;
            hasher.update(&buffer[..n]);
            rest -= n as u64;
        }
        Ok(hasher.finalize())
    }
}

/// Little-endian fields from the front of a byte slice.
pub(crate) struct Cursor<'a> {
    data: &'a [u8],
}

impl<'a> Cursor<'a> {
    pub fn new(data: &'a [u8]) -> Cursor<'a> {
        Cursor { data }
    }

    pub fn remaining(&self) -> usize {
        self.data.len()
    }

    pub fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        if self.data.len() < n {
            return None;
        }
        let (head, tail) = self.data.split_at(n);
        self.data = tail;
        Some(head)
    }

    pub fn u8(&mut self) -> Option<u8> {
        self.take(1).map(|b| b[0])
    }

    pub fn u16(&mut self) -> Option<u16> {
        self.take(2).map(|b| u16::from_le_bytes([b[0], b[1]]))
    }

    pub fn u32(&mut self) -> Option<u32> {
        self.take(4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    pub fn u64(&mut self) -> Option<u64> {
        let b = self.take(8)?;
        let mut bytes = [0u8; 8];
        bytes.copy_from_slice(b);
        Some(u64::from_le_bytes(bytes))
    }

    /// A u32-length-prefixed UTF-8 string.
    pub fn string(&mut self) -> Option<String> {
        let len = self.u32()? as usize;
        self.take(len)
            .map(|b| String::from_utf8_lossy(b).into_owned())
    }
}
