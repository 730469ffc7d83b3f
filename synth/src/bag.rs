//! A ROS 1 bag v2.0 writer (the format of TartanDrive's released logs).
//!
//! Layout: `#ROSBAG V2.0\n`, a bag header record padded to 4096 bytes, then chunk records (each
//! holding connection records on first use and message data records, compressed with none, bz2
//! or lz4 (roslz4 = LZ4 frame format)), each followed by one index data record per connection
//! in it; at `index_pos`, every connection record and one chunk info record per chunk. The bag
//! header is rewritten at the end with the real `index_pos` and counts.

use crate::wire::Stamp;
use std::collections::BTreeMap;
use std::io::{self, Seek, SeekFrom, Write};

const MAGIC: &[u8] = b"#ROSBAG V2.0\n";
const OP_MSG_DATA: u8 = 0x02;
const OP_BAG_HEADER: u8 = 0x03;
const OP_INDEX_DATA: u8 = 0x04;
const OP_CHUNK: u8 = 0x05;
const OP_CHUNK_INFO: u8 = 0x06;
const OP_CONNECTION: u8 = 0x07;
const BAG_HEADER_LEN: usize = 4096;

/// Chunk compression of a bag.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BagCompression {
    None,
    Bz2,
    Lz4,
}

impl BagCompression {
    fn name(self) -> &'static str {
        match self {
            BagCompression::None => "none",
            BagCompression::Bz2 => "bz2",
            BagCompression::Lz4 => "lz4",
        }
    }
}

struct Connection {
    topic: String,
    ty: String,
    md5: String,
    definition: String,
    written_in_chunk: bool,
}

struct ChunkInfo {
    pos: u64,
    start: Stamp,
    end: Stamp,
    counts: BTreeMap<u32, u32>,
}

/// Encodes a record header from `name=value` fields.
fn header(fields: &[(&str, &[u8])]) -> Vec<u8> {
    let mut out = Vec::new();
    for (name, value) in fields {
        out.extend_from_slice(&((name.len() + 1 + value.len()) as u32).to_le_bytes());
        out.extend_from_slice(name.as_bytes());
        out.push(b'=');
        out.extend_from_slice(value);
    }
    out
}

fn time_bytes(t: Stamp) -> [u8; 8] {
    let mut b = [0u8; 8];
    b[..4].copy_from_slice(&t.sec.to_le_bytes());
    b[4..].copy_from_slice(&t.nsec.to_le_bytes());
    b
}

fn record(out: &mut Vec<u8>, header: &[u8], data: &[u8]) {
    out.extend_from_slice(&(header.len() as u32).to_le_bytes());
    out.extend_from_slice(header);
    out.extend_from_slice(&(data.len() as u32).to_le_bytes());
    out.extend_from_slice(data);
}

/// A streaming ROS 1 bag writer.
pub struct BagWriter<W: Write + Seek> {
    out: W,
    pos: u64,
    compression: BagCompression,
    chunk_threshold: usize,
    chunk: Vec<u8>,
    chunk_index: BTreeMap<u32, Vec<(Stamp, u32)>>,
    chunk_time: Option<(Stamp, Stamp)>,
    conns: Vec<Connection>,
    chunks: Vec<ChunkInfo>,
}

impl<W: Write + Seek> BagWriter<W> {
    /// Start a bag on `out`; chunks are closed once they hold `chunk_threshold` bytes.
    pub fn new(
        mut out: W,
        compression: BagCompression,
        chunk_threshold: usize,
    ) -> io::Result<Self> {
        out.write_all(MAGIC)?;
        let mut w = BagWriter {
            out,
            pos: MAGIC.len() as u64,
            compression,
            chunk_threshold: chunk_threshold.max(1024),
            chunk: Vec::new(),
            chunk_index: BTreeMap::new(),
            chunk_time: None,
            conns: Vec::new(),
            chunks: Vec::new(),
        };
        let h = w.bag_header(0);
        w.put(&h)?;
        Ok(w)
    }

    fn bag_header(&self, index_pos: u64) -> Vec<u8> {
        let hdr = header(&[
            ("op", &[OP_BAG_HEADER]),
            ("index_pos", &index_pos.to_le_bytes()),
            ("conn_count", &(self.conns.len() as u32).to_le_bytes()),
            ("chunk_count", &(self.chunks.len() as u32).to_le_bytes()),
        ]);
        let pad = BAG_HEADER_LEN - 8 - hdr.len();
        let mut out = Vec::with_capacity(BAG_HEADER_LEN);
        record(&mut out, &hdr, &vec![b' '; pad]);
        out
    }

    fn put(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.out.write_all(bytes)?;
        self.pos += bytes.len() as u64;
        Ok(())
    }

    /// Register a connection; returns its id.
    pub fn add_connection(&mut self, topic: &str, ty: &str, md5: &str, definition: &str) -> u32 {
        self.conns.push(Connection {
            topic: topic.to_string(),
            ty: ty.to_string(),
            md5: md5.to_string(),
            definition: definition.to_string(),
            written_in_chunk: false,
        });
        (self.conns.len() - 1) as u32
    }

    fn connection_record(&self, id: u32, out: &mut Vec<u8>) {
        let c = &self.conns[id as usize];
        let hdr = header(&[
            ("op", &[OP_CONNECTION]),
            ("conn", &id.to_le_bytes()),
            ("topic", c.topic.as_bytes()),
        ]);
        let data = header(&[
            ("topic", c.topic.as_bytes()),
            ("type", c.ty.as_bytes()),
            ("md5sum", c.md5.as_bytes()),
            ("message_definition", c.definition.as_bytes()),
        ]);
        record(out, &hdr, &data);
    }

    /// Append one message (time = receive time) on connection `conn`.
    pub fn write(&mut self, conn: u32, time: Stamp, data: &[u8]) -> io::Result<()> {
        let Some(c) = self.conns.get_mut(conn as usize) else {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("connection {conn} was never added"),
            ));
        };
        if !c.written_in_chunk {
            c.written_in_chunk = true;
            let mut rec = Vec::new();
            self.connection_record(conn, &mut rec);
            self.chunk.extend_from_slice(&rec);
        }
        let offset = self.chunk.len() as u32;
        let hdr = header(&[
            ("op", &[OP_MSG_DATA]),
            ("conn", &conn.to_le_bytes()),
            ("time", &time_bytes(time)),
        ]);
        record(&mut self.chunk, &hdr, data);
        self.chunk_index
            .entry(conn)
            .or_default()
            .push((time, offset));
        self.chunk_time = Some(match self.chunk_time {
            None => (time, time),
            Some((a, b)) => (a.min(time), b.max(time)),
        });
        if self.chunk.len() >= self.chunk_threshold {
            self.flush_chunk()?;
        }
        Ok(())
    }

    fn flush_chunk(&mut self) -> io::Result<()> {
        let Some((start, end)) = self.chunk_time else {
            return Ok(());
        };
        let size = self.chunk.len();
        let compressed = match self.compression {
            BagCompression::None => std::mem::take(&mut self.chunk),
            BagCompression::Bz2 => {
                let mut enc = bzip2::write::BzEncoder::new(Vec::new(), bzip2::Compression::best());
                enc.write_all(&self.chunk)?;
                enc.finish()?
            }
            BagCompression::Lz4 => {
                let mut enc = lz4_flex::frame::FrameEncoder::new(Vec::new());
                enc.write_all(&self.chunk)?;
                enc.finish().map_err(io::Error::other)?
            }
        };
        let chunk_pos = self.pos;
        let hdr = header(&[
            ("op", &[OP_CHUNK]),
            ("compression", self.compression.name().as_bytes()),
            ("size", &(size as u32).to_le_bytes()),
        ]);
        let mut rec = Vec::with_capacity(compressed.len() + hdr.len() + 8);
        record(&mut rec, &hdr, &compressed);
        for (conn, entries) in &self.chunk_index {
            let hdr = header(&[
                ("op", &[OP_INDEX_DATA]),
                ("ver", &1u32.to_le_bytes()),
                ("conn", &conn.to_le_bytes()),
                ("count", &(entries.len() as u32).to_le_bytes()),
            ]);
            let mut data = Vec::with_capacity(entries.len() * 12);
            for (t, off) in entries {
                data.extend_from_slice(&time_bytes(*t));
                data.extend_from_slice(&off.to_le_bytes());
            }
            record(&mut rec, &hdr, &data);
        }
        self.put(&rec)?;
        let counts = self
            .chunk_index
            .iter()
            .map(|(c, e)| (*c, e.len() as u32))
            .collect();
        self.chunks.push(ChunkInfo {
            pos: chunk_pos,
            start,
            end,
            counts,
        });
        self.chunk.clear();
        self.chunk_index.clear();
        self.chunk_time = None;
        for c in &mut self.conns {
            c.written_in_chunk = false;
        }
        Ok(())
    }

    /// Close the last chunk, write the index section and rewrite the bag header.
    pub fn finish(mut self) -> io::Result<W> {
        self.flush_chunk()?;
        let index_pos = self.pos;
        let mut rec = Vec::new();
        for id in 0..self.conns.len() as u32 {
            self.connection_record(id, &mut rec);
        }
        for ci in &self.chunks {
            let hdr = header(&[
                ("op", &[OP_CHUNK_INFO]),
                ("ver", &1u32.to_le_bytes()),
                ("chunk_pos", &ci.pos.to_le_bytes()),
                ("start_time", &time_bytes(ci.start)),
                ("end_time", &time_bytes(ci.end)),
                ("count", &(ci.counts.len() as u32).to_le_bytes()),
            ]);
            let mut data = Vec::with_capacity(ci.counts.len() * 8);
            for (c, n) in &ci.counts {
                data.extend_from_slice(&c.to_le_bytes());
                data.extend_from_slice(&n.to_le_bytes());
            }
            record(&mut rec, &hdr, &data);
        }
        self.put(&rec)?;
        let bh = self.bag_header(index_pos);
        self.out.seek(SeekFrom::Start(MAGIC.len() as u64))?;
        self.out.write_all(&bh)?;
        self.out.seek(SeekFrom::End(0))?;
        self.out.flush()?;
        Ok(self.out)
    }
}
