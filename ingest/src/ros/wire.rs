//! Byte cursor over one serialized message, hiding the differences between the ROS 1 wire format
//! (little-endian, unaligned) and CDR (either byte order, primitives aligned to their size
//! relative to the first byte after the 4-byte encapsulation header).

use super::msgdef::Primitive;
use super::DecodeError;
use crate::source::MessageEncoding;

/// A read past the end of the message; the walker adds the type and field names.
#[derive(Debug, Clone, Copy)]
pub(crate) struct OutOfBounds {
    pub offset: usize,
    pub needed: usize,
}

#[derive(Debug, Clone)]
pub(crate) struct Cursor<'a> {
    data: &'a [u8],
    pos: usize,
    /// Where CDR alignment is measured from (after the encapsulation header).
    origin: usize,
    cdr: bool,
    big_endian: bool,
}

impl<'a> Cursor<'a> {
    pub fn new(
        data: &'a [u8],
        encoding: MessageEncoding,
        type_name: &str,
    ) -> Result<Self, DecodeError> {
        match encoding {
            MessageEncoding::Ros1 => Ok(Cursor {
                data,
                pos: 0,
                origin: 0,
                cdr: false,
                big_endian: false,
            }),
            MessageEncoding::Cdr => {
                let header = data.get(..4).ok_or_else(|| DecodeError::BadEncapsulation {
                    type_name: type_name.to_string(),
                    header: data.to_vec(),
                })?;
                // 0/2 are big-endian CDR / PL_CDR, 1/3 little-endian; ROS 2 messages never carry
                // parameter lists, so the PL variants decode as plain CDR.
                let big_endian = match (header[0], header[1]) {
                    (0, 0) | (0, 2) => true,
                    (0, 1) | (0, 3) => false,
                    _ => {
                        return Err(DecodeError::BadEncapsulation {
                            type_name: type_name.to_string(),
                            header: header.to_vec(),
                        })
                    }
                };
                Ok(Cursor {
                    data,
                    pos: 4,
                    origin: 4,
                    cdr: true,
                    big_endian,
                })
            }
        }
    }

    pub fn position(&self) -> usize {
        self.pos
    }

    pub fn len(&self) -> usize {
        self.data.len()
    }

    pub fn remaining(&self) -> usize {
        self.data.len().saturating_sub(self.pos)
    }

    /// Moves to the next multiple of `alignment` (CDR only). May move past the end; the next read
    /// then reports the truncation.
    #[inline]
    pub fn align(&mut self, alignment: usize) {
        if self.cdr && alignment > 1 {
            let relative = self.pos - self.origin;
            let padding = (alignment - relative % alignment) % alignment;
            self.pos = self.pos.saturating_add(padding);
        }
    }

    #[inline]
    pub fn take(&mut self, count: usize) -> Result<&'a [u8], OutOfBounds> {
        let end = self
            .pos
            .checked_add(count)
            .filter(|&end| end <= self.data.len());
        match end {
            Some(end) => {
                let bytes = &self.data[self.pos..end];
                self.pos = end;
                Ok(bytes)
            }
            None => Err(OutOfBounds {
                offset: self.pos,
                needed: count,
            }),
        }
    }

    #[inline]
    fn array<const N: usize>(&mut self) -> Result<[u8; N], OutOfBounds> {
        self.align(N);
        let bytes = self.take(N)?;
        let mut array = [0u8; N];
        array.copy_from_slice(bytes);
        Ok(array)
    }

    #[inline]
    pub fn u8(&mut self) -> Result<u8, OutOfBounds> {
        Ok(self.array::<1>()?[0])
    }

    #[inline]
    pub fn u16(&mut self) -> Result<u16, OutOfBounds> {
        let bytes = self.array::<2>()?;
        Ok(if self.big_endian {
            u16::from_be_bytes(bytes)
        } else {
            u16::from_le_bytes(bytes)
        })
    }

    #[inline]
    pub fn u32(&mut self) -> Result<u32, OutOfBounds> {
        let bytes = self.array::<4>()?;
        Ok(if self.big_endian {
            u32::from_be_bytes(bytes)
        } else {
            u32::from_le_bytes(bytes)
        })
    }

    #[inline]
    pub fn u64(&mut self) -> Result<u64, OutOfBounds> {
        let bytes = self.array::<8>()?;
        Ok(if self.big_endian {
            u64::from_be_bytes(bytes)
        } else {
            u64::from_le_bytes(bytes)
        })
    }

    /// A `string`: uint32 length then bytes; in CDR the length counts a trailing NUL, dropped here.
    pub fn string_bytes(&mut self) -> Result<&'a [u8], OutOfBounds> {
        let length = self.u32()? as usize;
        let bytes = self.take(length)?;
        if self.cdr {
            if let Some((&0, without_nul)) = bytes.split_last() {
                return Ok(without_nul);
            }
        }
        Ok(bytes)
    }

    /// A `wstring`: ROS 1 stores it like a string; CDR stores a uint32 character count followed by
    /// one 4-byte code unit per character. Returned as raw bytes.
    pub fn wstring_bytes(&mut self) -> Result<&'a [u8], OutOfBounds> {
        let length = self.u32()? as usize;
        if self.cdr {
            let byte_count = length.checked_mul(4).ok_or(OutOfBounds {
                offset: self.pos,
                needed: usize::MAX,
            })?;
            self.take(byte_count)
        } else {
            self.take(length)
        }
    }

    /// Skips `count` fixed-size primitives in one jump.
    #[inline]
    pub fn skip_primitives(
        &mut self,
        primitive: Primitive,
        size: usize,
        count: usize,
    ) -> Result<(), OutOfBounds> {
        if count == 0 {
            return Ok(());
        }
        self.align(primitive.cdr_alignment());
        let total = size.checked_mul(count).ok_or(OutOfBounds {
            offset: self.pos,
            needed: usize::MAX,
        })?;
        self.take(total).map(|_| ())
    }

    /// Reads a time-like primitive as (sec, nsec).
    pub fn time(&mut self, primitive: Primitive) -> Result<(i64, i64), OutOfBounds> {
        let sec = self.u32()?;
        let nsec = self.u32()?;
        Ok(match primitive {
            Primitive::Time => (i64::from(sec), i64::from(nsec)),
            Primitive::Duration => (i64::from(sec as i32), i64::from(nsec as i32)),
            _ => (i64::from(sec as i32), i64::from(nsec)),
        })
    }

    /// Reads any numeric primitive as f64 (bools as 0/1, times as seconds).
    pub fn number(&mut self, primitive: Primitive) -> Result<f64, OutOfBounds> {
        use Primitive::*;
        Ok(match primitive {
            Bool => f64::from(u8::from(self.u8()? != 0)),
            Int8 => f64::from(self.u8()? as i8),
            UInt8 => f64::from(self.u8()?),
            Int16 => f64::from(self.u16()? as i16),
            UInt16 => f64::from(self.u16()?),
            Int32 => f64::from(self.u32()? as i32),
            UInt32 => f64::from(self.u32()?),
            Int64 => self.u64()? as i64 as f64,
            UInt64 => self.u64()? as f64,
            Float32 => f64::from(f32::from_bits(self.u32()?)),
            Float64 => f64::from_bits(self.u64()?),
            Time | Duration | Ros2Time => {
                let (sec, nsec) = self.time(primitive)?;
                sec as f64 + nsec as f64 * 1e-9
            }
            String | WString => {
                // Callers never ask for strings as numbers; skip so the walk stays in step.
                if primitive == String {
                    self.string_bytes()?;
                } else {
                    self.wstring_bytes()?;
                }
                f64::NAN
            }
        })
    }
}
