//! Wire encoders: ROS 1 serialization (little-endian, packed) and CDR (XCDR1 little-endian with
//! natural alignment measured from the end of the 4-byte encapsulation header `00 01 00 00`).
//! Message encoders in [`crate::messages`] are written once against the [`Wire`] trait.

/// A ROS timestamp: seconds and nanoseconds since the Unix epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct Stamp {
    pub sec: u32,
    pub nsec: u32,
}

impl Stamp {
    /// The stamp of `ns` nanoseconds since the epoch.
    pub fn from_ns(ns: u64) -> Self {
        Stamp {
            sec: (ns / 1_000_000_000) as u32,
            nsec: (ns % 1_000_000_000) as u32,
        }
    }
}

/// A serializer for one message.
pub trait Wire {
    fn u8(&mut self, v: u8);
    fn u32(&mut self, v: u32);
    fn f32(&mut self, v: f32);
    fn f64(&mut self, v: f64);
    fn string(&mut self, s: &str);
    /// A `uint8[]` (variable-length byte sequence).
    fn bytes(&mut self, b: &[u8]);
    /// A `std_msgs/Header` (ROS 1: seq, time, frame_id; ROS 2: Time{sec,nanosec}, frame_id).
    fn header(&mut self, seq: u32, stamp: Stamp, frame_id: &str);
    /// A fixed-size `float64[N]` array (no length prefix in either format).
    fn f64_array(&mut self, v: &[f64]) {
        for x in v {
            self.f64(*x);
        }
    }
    fn finish(self) -> Vec<u8>;
}

/// ROS 1 serialization.
pub struct Ros1 {
    buf: Vec<u8>,
}

impl Ros1 {
    pub fn with_capacity(n: usize) -> Self {
        Ros1 {
            buf: Vec::with_capacity(n),
        }
    }
}

impl Wire for Ros1 {
    fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    fn u32(&mut self, v: u32) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    fn f32(&mut self, v: f32) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    fn string(&mut self, s: &str) {
        self.u32(s.len() as u32);
        self.buf.extend_from_slice(s.as_bytes());
    }
    fn bytes(&mut self, b: &[u8]) {
        self.u32(b.len() as u32);
        self.buf.extend_from_slice(b);
    }
    fn header(&mut self, seq: u32, stamp: Stamp, frame_id: &str) {
        self.u32(seq);
        self.u32(stamp.sec);
        self.u32(stamp.nsec);
        self.string(frame_id);
    }
    fn finish(self) -> Vec<u8> {
        self.buf
    }
}

/// CDR little-endian serialization with the encapsulation header.
pub struct Cdr {
    buf: Vec<u8>,
}

impl Cdr {
    pub fn with_capacity(n: usize) -> Self {
        let mut buf = Vec::with_capacity(n + 4);
        buf.extend_from_slice(&[0x00, 0x01, 0x00, 0x00]);
        Cdr { buf }
    }
    fn align(&mut self, n: usize) {
        let pos = self.buf.len() - 4;
        let pad = (n - pos % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }
}

impl Wire for Cdr {
    fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    fn f32(&mut self, v: f32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }
    fn bytes(&mut self, b: &[u8]) {
        self.u32(b.len() as u32);
        self.buf.extend_from_slice(b);
    }
    fn header(&mut self, _seq: u32, stamp: Stamp, frame_id: &str) {
        self.u32(stamp.sec); // int32 sec (same bytes for any stamp before 2038)
        self.u32(stamp.nsec);
        self.string(frame_id);
    }
    fn finish(self) -> Vec<u8> {
        self.buf
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cdr_aligns_after_encapsulation_header() {
        let mut w = Cdr::with_capacity(32);
        w.header(7, Stamp { sec: 1, nsec: 2 }, "ab");
        w.f64(1.0);
        let b = w.finish();
        // 4 encap + sec 4 + nsec 4 + len 4 + "ab\0" 3 = 19 -> body offset 15, pad to 16 -> 20 + 8.
        assert_eq!(&b[..4], &[0, 1, 0, 0]);
        assert_eq!(b.len(), 4 + 16 + 8);
        assert_eq!(&b[20..], &1.0f64.to_le_bytes());
    }

    #[test]
    fn ros1_is_packed() {
        let mut w = Ros1::with_capacity(32);
        w.header(7, Stamp { sec: 1, nsec: 2 }, "ab");
        w.f64(1.0);
        assert_eq!(w.finish().len(), 4 + 8 + 4 + 2 + 8);
    }
}
