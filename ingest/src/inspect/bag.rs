//! Inspecting a ROS 1 bag v2.0: one pass over the top-level records that seeks over chunk
//! payloads and takes message times from the index-data records after each chunk; a chunk
//! without them (a bag cut off before its index was written) is decompressed and walked.

use std::collections::BTreeMap;
use std::path::Path;

use bytes::Bytes;

use super::records::{Cursor, LogFile};
use super::{decompress_chunk, ChannelInfo, ChunkSpan, Collected};
use crate::source::chunks::Compression;
use crate::source::{SourceError, BAG_MAGIC};

const OP_MESSAGE_DATA: u8 = 0x02;
const OP_BAG_HEADER: u8 = 0x03;
const OP_INDEX_DATA: u8 = 0x04;
const OP_CHUNK: u8 = 0x05;
const OP_CHUNK_INFO: u8 = 0x06;
const OP_CONNECTION: u8 = 0x07;

/// The `name=value` fields of a record header.
struct Fields<'a>(Vec<(&'a [u8], &'a [u8])>);

impl<'a> Fields<'a> {
    fn parse(header: &'a [u8]) -> Option<Fields<'a>> {
        let mut c = Cursor::new(header);
        let mut fields = Vec::new();
        while c.remaining() > 0 {
            let len = c.u32()? as usize;
            let field = c.take(len)?;
            let equals = field.iter().position(|&b| b == b'=')?;
            fields.push((&field[..equals], &field[equals + 1..]));
        }
        Some(Fields(fields))
    }

    fn get(&self, name: &str) -> Option<&'a [u8]> {
        self.0
            .iter()
            .find(|(n, _)| *n == name.as_bytes())
            .map(|(_, v)| *v)
    }

    fn string(&self, name: &str) -> Option<String> {
        self.get(name)
            .map(|v| String::from_utf8_lossy(v).into_owned())
    }

    fn op(&self) -> Option<u8> {
        self.get("op")?.first().copied()
    }

    fn u32(&self, name: &str) -> Option<u32> {
        Cursor::new(self.get(name)?).u32()
    }

    fn u64(&self, name: &str) -> Option<u64> {
        Cursor::new(self.get(name)?).u64()
    }

    /// A ROS time (u32 seconds, u32 nanoseconds) as nanoseconds.
    fn time(&self, name: &str) -> Option<u64> {
        ros_time(&mut Cursor::new(self.get(name)?))
    }
}

fn ros_time(c: &mut Cursor) -> Option<u64> {
    let secs = u64::from(c.u32()?);
    Some(secs * 1_000_000_000 + u64::from(c.u32()?))
}

struct ChunkRef {
    offset: u64,
    compression: String,
    size: u64,
    data_offset: u64,
    data_len: u64,
    indexed: Vec<(u32, u64)>,
    has_index: bool,
}

#[derive(Default)]
struct Walk {
    collected: Collected,
    chunks: Vec<ChunkRef>,
    index_pos: u64,
    claimed: BTreeMap<u32, u64>,
    /// (chunk position, start, end) from the chunk-info records.
    chunk_spans: Vec<(u64, u64, u64)>,
    index_connections: usize,
}

pub(crate) fn inspect(path: &Path, verify: bool) -> Result<Collected, SourceError> {
    let mut file = LogFile::open(path)?;
    let mut walk = Walk::default();
    walk.collected.bytes = file.len;
    walk.collected.profile = "ros1".to_string();
    walk.records(&mut file)?;
    walk.read_chunks(&mut file, verify)?;
    walk.finish();
    Ok(walk.collected)
}

impl Walk {
    fn records(&mut self, file: &mut LogFile) -> Result<(), SourceError> {
        let mut offset = BAG_MAGIC.len() as u64;
        while offset < file.len {
            let Some((header, data_offset, data_len)) = read_header(file, offset)? else {
                let message = format!("the bag is cut off at byte {offset}, inside a record: a recorder was stopped mid-write");
                self.collected.problem("cut_off", message);
                return Ok(());
            };
            let fields = Fields::parse(&header)
                .ok_or_else(|| file.corrupt(offset, "a record header is malformed"))?;
            self.record(file, &fields, offset, data_offset, data_len)?;
            offset = data_offset + data_len;
        }
        Ok(())
    }

    fn record(
        &mut self,
        file: &mut LogFile,
        fields: &Fields,
        offset: u64,
        data_offset: u64,
        data_len: u64,
    ) -> Result<(), SourceError> {
        let path = file.path().to_path_buf();
        let bad = |what: &str| SourceError::Corrupt {
            path: path.clone(),
            offset,
            reason: format!("the {what} record is malformed"),
        };
        match fields.op() {
            Some(OP_BAG_HEADER) => {
                self.index_pos = fields.u64("index_pos").ok_or_else(|| bad("bag header"))?
            }
            Some(OP_CHUNK) => {
                self.collected.chunks += 1;
                let compression = fields.string("compression").ok_or_else(|| bad("chunk"))?;
                self.collected.compression.insert(compression.clone());
                self.chunks.push(ChunkRef {
                    offset,
                    compression,
                    size: u64::from(fields.u32("size").ok_or_else(|| bad("chunk"))?),
                    data_offset,
                    data_len,
                    indexed: Vec::new(),
                    has_index: false,
                });
            }
            Some(OP_INDEX_DATA) => {
                let data = file.read_at(data_offset, data_len)?.unwrap_or_default();
                self.index_data(fields, &data)
                    .ok_or_else(|| bad("index data"))?;
            }
            Some(OP_CONNECTION) => {
                let data = file.read_at(data_offset, data_len)?.unwrap_or_default();
                self.connection(fields, &data)
                    .ok_or_else(|| bad("connection"))?;
                self.index_connections +=
                    usize::from(offset >= self.index_pos && self.index_pos > 0);
            }
            Some(OP_CHUNK_INFO) => {
                let data = file.read_at(data_offset, data_len)?.unwrap_or_default();
                self.chunk_info(fields, &data)
                    .ok_or_else(|| bad("chunk info"))?;
            }
            Some(OP_MESSAGE_DATA) => self.message(fields).ok_or_else(|| bad("message data"))?,
            _ => {}
        }
        Ok(())
    }

    fn index_data(&mut self, fields: &Fields, data: &[u8]) -> Option<()> {
        let conn = fields.u32("conn")?;
        let count = fields.u32("count")?;
        let chunk = self.chunks.last_mut()?;
        chunk.has_index = true;
        let mut c = Cursor::new(data);
        for _ in 0..count {
            let time = ros_time(&mut c)?;
            c.u32()?;
            chunk.indexed.push((conn, time));
        }
        Some(())
    }

    fn connection(&mut self, fields: &Fields, data: &[u8]) -> Option<()> {
        let conn = fields.u32("conn")?;
        let details = Fields::parse(data)?;
        let topic = fields.string("topic").or_else(|| details.string("topic"))?;
        let info = ChannelInfo {
            topic,
            type_name: details.string("type").unwrap_or_default(),
            encoding: "ros1".to_string(),
        };
        self.collected.channels.insert(conn, info);
        Some(())
    }

    fn chunk_info(&mut self, fields: &Fields, data: &[u8]) -> Option<()> {
        let span = (
            fields.u64("chunk_pos")?,
            fields.time("start_time")?,
            fields.time("end_time")?,
        );
        self.chunk_spans.push(span);
        let mut c = Cursor::new(data);
        while c.remaining() > 0 {
            let conn = c.u32()?;
            *self.claimed.entry(conn).or_default() += u64::from(c.u32()?);
        }
        Some(())
    }

    fn message(&mut self, fields: &Fields) -> Option<()> {
        self.collected
            .add_time(fields.u32("conn")?, fields.time("time")?);
        Some(())
    }

    fn read_chunks(&mut self, file: &mut LogFile, verify: bool) -> Result<(), SourceError> {
        for chunk in std::mem::take(&mut self.chunks) {
            if chunk.has_index && !verify {
                for &(conn, time) in &chunk.indexed {
                    self.collected.add_time(conn, time);
                }
                continue;
            }
            let Some(records) = self.decompress(file, &chunk)? else {
                continue;
            };
            self.collected.decompressed_chunks += 1;
            let found = self.chunk_records(&records, chunk.offset, file)?;
            if chunk.has_index && found != chunk.indexed.len() {
                let message = format!(
                    "the chunk at byte {} holds {found} messages but its index lists {}",
                    chunk.offset,
                    chunk.indexed.len()
                );
                self.collected.problem("count_mismatch", message);
            }
        }
        Ok(())
    }

    fn decompress(
        &mut self,
        file: &mut LogFile,
        chunk: &ChunkRef,
    ) -> Result<Option<Bytes>, SourceError> {
        let compression = match chunk.compression.as_str() {
            "none" => Some(Compression::None),
            "bz2" => Some(Compression::Bz2),
            "lz4" => Some(Compression::Lz4Frame),
            _ => None,
        };
        let span = ChunkSpan {
            offset: chunk.offset,
            data_offset: chunk.data_offset,
            data_len: chunk.data_len,
            compression_name: &chunk.compression,
            compression,
            uncompressed_size: chunk.size,
            crc: None,
        };
        decompress_chunk(&mut self.collected, file, span)
    }

    fn chunk_records(
        &mut self,
        records: &[u8],
        chunk_offset: u64,
        file: &LogFile,
    ) -> Result<usize, SourceError> {
        let mut c = Cursor::new(records);
        let mut messages = 0;
        while c.remaining() > 0 {
            let record = next_record(&mut c);
            let bad = || {
                file.corrupt(
                    chunk_offset,
                    "a record inside the chunk is malformed or runs past its end",
                )
            };
            let (fields, data) = record.ok_or_else(bad)?;
            match fields.op() {
                Some(OP_MESSAGE_DATA) => {
                    messages += 1;
                    self.message(&fields).ok_or_else(bad)?;
                }
                Some(OP_CONNECTION) => self.connection(&fields, data).ok_or_else(bad)?,
                _ => {}
            }
        }
        Ok(messages)
    }

    fn finish(&mut self) {
        if self.index_pos == 0 || self.index_connections == 0 {
            self.collected.problem(
                "missing_index",
                "the bag has no index section (the recorder did not close it; `rosbag reindex` rebuilds one): counts come from a scan",
            );
        } else {
            self.collected.claimed_counts = Some(std::mem::take(&mut self.claimed));
        }
        self.chunk_spans.sort_unstable();
        let mut latest_end = 0;
        let mut unsorted = 0;
        for (i, &(_, start, end)) in self.chunk_spans.iter().enumerate() {
            unsorted += usize::from(i > 0 && start < latest_end);
            latest_end = latest_end.max(end);
        }
        if unsorted > 0 {
            let message = format!("{unsorted} chunks start before an earlier chunk ends (message time): readers must merge them");
            self.collected.problem("unsorted_chunks", message);
        }
    }
}

/// The header fields and data of the next record inside a decompressed chunk.
fn next_record<'a>(c: &mut Cursor<'a>) -> Option<(Fields<'a>, &'a [u8])> {
    let header_len = c.u32()? as usize;
    let header = c.take(header_len)?;
    let data_len = c.u32()? as usize;
    let data = c.take(data_len)?;
    Some((Fields::parse(header)?, data))
}

/// The header of the record at `offset`, and where its data lies; None when the file ends
/// inside the record.
fn read_header(
    file: &mut LogFile,
    offset: u64,
) -> Result<Option<(Vec<u8>, u64, u64)>, SourceError> {
    let Some(len) = file.read_at(offset, 4)? else {
        return Ok(None);
    };
    let header_len = u64::from(Cursor::new(&len).u32().unwrap_or(0));
    let Some(header) = file.read_at(offset + 4, header_len)? else {
        return Ok(None);
    };
    let data_len_at = offset + 4 + header_len;
    let Some(data_len) = file.read_at(data_len_at, 4)? else {
        return Ok(None);
    };
    let data_len = u64::from(Cursor::new(&data_len).u32().unwrap_or(0));
    if data_len_at + 4 + data_len > file.len {
        return Ok(None);
    }
    Ok(Some((header, data_len_at + 4, data_len)))
}
