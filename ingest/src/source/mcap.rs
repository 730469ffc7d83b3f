//! Streaming MCAP reader: walks the data section record by record from a buffered reader,
//! decompressing chunks (zstd, lz4, none) on the rayon pool a few chunks ahead, and yields the
//! messages in file order. Works with and without chunks, summary and footer; a file cut off
//! mid-record yields everything before the cut and then records a warning.
//!
//! Records are parsed by hand (the format is a flat sequence of `opcode u8, length u64, body`)
//! so that nothing but the current records is ever in memory and every error can name its
//! byte offset.

use std::collections::{HashMap, HashSet};
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::Path;
use std::sync::Arc;

use bytes::Bytes;

use super::bytes_reader::FieldReader;
use super::chunks::{ChunkJob, Compression, PendingChunk, MAX_RECORD_LEN};
use super::read_ahead::{self, Queued, ReadAhead, RecordFormat};
use super::{
    finish_hash, skip_bytes, HashingFile, MessageEncoding, MessageSource, RawMessage, SchemaDef,
    SourceError, TopicInfo, MCAP_MAGIC,
};

const OP_SCHEMA: u8 = 0x03;
const OP_CHANNEL: u8 = 0x04;
const OP_MESSAGE: u8 = 0x05;
const OP_CHUNK: u8 = 0x06;
const OP_FOOTER: u8 = 0x02;
const OP_STATISTICS: u8 = 0x0B;
const OP_DATA_END: u8 = 0x0F;

/// opcode (1) + length (8).
const RECORD_PREFIX_LEN: u64 = 9;
/// Footer record (9 + 20 bytes) followed by the closing magic.
const FOOTER_AND_MAGIC_LEN: u64 = RECORD_PREFIX_LEN + 20 + 8;
/// The summary is read eagerly only when it is small; it is a convenience, not a requirement.
const MAX_SUMMARY_LEN: u64 = 64 << 20;

struct Channel {
    topic: Arc<str>,
    schema_id: u16,
    message_encoding: String,
}

/// An MCAP record: opcode and body.
type Record = (u8, Bytes);
type Item = Queued<Record>;

/// A streaming reader of one MCAP file.
pub struct McapSource {
    path: Arc<Path>,
    reader: BufReader<HashingFile>,
    file_len: u64,
    position: u64,
    ahead: ReadAhead<Record>,
    schemas: HashMap<u16, Arc<SchemaDef>>,
    channels: HashMap<u16, Channel>,
    channel_order: Vec<u16>,
    summary_topics: Option<Vec<TopicInfo>>,
    warned_channels: HashSet<u16>,
    warnings: Vec<String>,
    messages_yielded: u64,
}

impl McapSource {
    pub fn open(path: &Path) -> Result<McapSource, SourceError> {
        let io_error = |source| SourceError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = File::open(path).map_err(io_error)?;
        let file_len = file.metadata().map_err(io_error)?.len();
        let mut reader = BufReader::with_capacity(1 << 20, HashingFile::new(file));
        let mut magic = [0u8; 8];
        let got = read_up_to(&mut reader, &mut magic).map_err(io_error)?;
        if got < magic.len() || &magic != MCAP_MAGIC {
            return Err(SourceError::UnknownFormat {
                path: path.to_path_buf(),
                magic: format!("{:?}", String::from_utf8_lossy(&magic[..got])),
            });
        }
        let summary_topics = read_summary_topics(path, file_len);
        Ok(McapSource {
            path: Arc::from(path),
            reader,
            file_len,
            position: magic.len() as u64,
            ahead: ReadAhead::new(),
            schemas: HashMap::new(),
            channels: HashMap::new(),
            channel_order: Vec::new(),
            summary_topics,
            warned_channels: HashSet::new(),
            warnings: Vec::new(),
            messages_yielded: 0,
        })
    }

    /// Sets how many chunks may be decompressing ahead of the reader (at least 1).
    pub fn set_lookahead(&mut self, chunks: usize) {
        self.ahead.set_lookahead(chunks);
    }

    fn corrupt(&self, offset: u64, reason: impl Into<String>) -> SourceError {
        SourceError::Corrupt {
            path: self.path.to_path_buf(),
            offset,
            reason: reason.into(),
        }
    }

    /// Reads the next top-level record. None when a record was skipped or the input ended cleanly.
    fn next_top_level(&mut self) -> Option<Item> {
        let record_offset = self.position;
        let mut prefix = [0u8; RECORD_PREFIX_LEN as usize];
        let got = match read_up_to(&mut self.reader, &mut prefix) {
            Ok(got) => got,
            Err(source) => {
                return Some(Queued::Error(SourceError::Io {
                    path: self.path.to_path_buf(),
                    source,
                }))
            }
        };
        self.position += got as u64;
        if got == 0 {
            return Some(Queued::Truncated {
                offset: record_offset,
                description: "ends without an MCAP footer".to_string(),
            });
        }
        if got < prefix.len() {
            return Some(Queued::Truncated {
                offset: record_offset,
                description: "is cut off inside the opcode/length prefix of a record".to_string(),
            });
        }
        let opcode = prefix[0];
        let mut length_bytes = [0u8; 8];
        length_bytes.copy_from_slice(&prefix[1..]);
        let length = u64::from_le_bytes(length_bytes);
        let available = self.file_len.saturating_sub(self.position);
        if length > available {
            if opcode == OP_CHUNK && available <= MAX_RECORD_LEN {
                self.salvage_partial_chunk(available, record_offset);
            }
            return Some(Queued::Truncated {
                offset: record_offset,
                description: format!(
                    "is cut off inside a record (opcode {opcode:#04x}) that needs {length} bytes but only \
                     {available} remain"
                ),
            });
        }
        match opcode {
            OP_FOOTER | OP_DATA_END => {
                // Everything after the data section is summary; no messages follow.
                self.ahead.input_done = true;
                if let Ok(skipped) = skip_bytes(&mut self.reader, length) {
                    self.position += skipped;
                }
                None
            }
            OP_SCHEMA | OP_CHANNEL | OP_MESSAGE | OP_CHUNK if length > MAX_RECORD_LEN => {
                Some(Queued::Error(self.corrupt(
                    record_offset,
                    format!(
                        "a record (opcode {opcode:#04x}) claims {length} bytes, more than the {MAX_RECORD_LEN} \
                         bytes this reader accepts for one record"
                    ),
                )))
            }
            OP_SCHEMA | OP_CHANNEL | OP_MESSAGE | OP_CHUNK => {
                let body = match self.read_body(length) {
                    Ok(body) => body,
                    Err(item) => return Some(item),
                };
                if opcode == OP_CHUNK {
                    Some(self.start_chunk(body, record_offset, false))
                } else {
                    Some(Queued::Record {
                        record: (opcode, body),
                        offset: record_offset,
                    })
                }
            }
            _ => {
                // Indexes, attachments, metadata, statistics: not needed for streaming messages,
                // but read rather than sought past, for the content hash.
                match skip_bytes(&mut self.reader, length) {
                    Ok(skipped) => self.position += skipped,
                    Err(source) => {
                        return Some(Queued::Error(SourceError::Io {
                            path: self.path.to_path_buf(),
                            source,
                        }))
                    }
                }
                None
            }
        }
    }

    fn read_body(&mut self, length: u64) -> Result<Bytes, Item> {
        let mut body = vec![0u8; length as usize];
        let got = read_up_to(&mut self.reader, &mut body).map_err(|source| {
            Queued::Error(SourceError::Io {
                path: self.path.to_path_buf(),
                source,
            })
        })?;
        self.position += got as u64;
        if got < body.len() {
            return Err(Queued::Truncated {
                offset: self.position,
                description: "is cut off inside a record body".to_string(),
            });
        }
        Ok(Bytes::from(body))
    }

    /// Queues the complete records at the start of a chunk that the file cuts off: recorders
    /// killed mid-write lose only what was really not written.
    fn salvage_partial_chunk(&mut self, available: u64, offset: u64) {
        let Ok(body) = self.read_body(available) else {
            return;
        };
        let chunk = self.start_chunk(body, offset, true);
        self.ahead.push_salvaged(chunk);
    }

    fn start_chunk(&self, body: Bytes, offset: u64, partial: bool) -> Item {
        let mut fields = FieldReader::new(body);
        let header = (|| {
            let _message_start_time = fields.u64()?;
            let _message_end_time = fields.u64()?;
            let uncompressed_size = fields.u64()?;
            let uncompressed_crc = fields.u32()?;
            let compression = fields.string()?;
            let records_len = fields.u64()?;
            Some((
                uncompressed_size,
                uncompressed_crc,
                compression,
                records_len,
            ))
        })();
        let Some((uncompressed_size, crc, compression_name, records_len)) = header else {
            return Queued::Error(self.corrupt(
                offset,
                "the chunk header is shorter than the format requires",
            ));
        };
        let records_len = if partial {
            records_len.min(fields.remaining() as u64)
        } else {
            records_len
        };
        let compressed = match usize::try_from(records_len).ok().and_then(|len| fields.bytes(len)) {
            Some(records) => records,
            None => {
                return Queued::Error(self.corrupt(
                    offset,
                    format!(
                        "the chunk claims {records_len} bytes of records but its record has only {} left",
                        fields.remaining()
                    ),
                ))
            }
        };
        let compression = match compression_name.as_str() {
            "" | "none" => Compression::None,
            "zstd" => Compression::Zstd,
            "lz4" => Compression::Lz4Frame,
            _ => {
                return Queued::Error(SourceError::UnknownCompression {
                    path: self.path.to_path_buf(),
                    offset,
                    compression: compression_name,
                    supported: "zstd, lz4, none",
                })
            }
        };
        let job = ChunkJob {
            path: Arc::clone(&self.path),
            offset,
            compression,
            compressed,
            uncompressed_size,
            // A CRC of 0 means the writer did not compute one.
            crc: (crc != 0).then_some(crc),
            partial,
        };
        Queued::Chunk {
            offset,
            partial,
            pending: PendingChunk::spawn(job),
        }
    }

    fn warn_channel_once(&mut self, channel_id: u16, message: String) {
        if self.warned_channels.insert(channel_id) {
            self.warnings.push(message);
        }
    }

    /// Applies a schema/channel record or turns a message record into a [`RawMessage`].
    fn apply_record(
        &mut self,
        opcode: u8,
        body: Bytes,
        offset: u64,
    ) -> Option<Result<RawMessage, SourceError>> {
        let mut fields = FieldReader::new(body);
        match opcode {
            OP_SCHEMA => {
                let parsed = (|| {
                    let id = fields.u16()?;
                    let name = fields.string()?;
                    let encoding = fields.string()?;
                    let length = fields.u32()? as usize;
                    let text = fields.bytes(length)?;
                    Some((id, name, encoding, text))
                })();
                let Some((id, name, encoding, text)) = parsed else {
                    return Some(Err(self.corrupt(
                        offset,
                        "a schema record is shorter than its fields require",
                    )));
                };
                let text = String::from_utf8_lossy(&text).into_owned();
                self.schemas.insert(
                    id,
                    Arc::new(SchemaDef {
                        name,
                        encoding,
                        text,
                    }),
                );
                None
            }
            OP_CHANNEL => {
                let parsed = (|| {
                    let id = fields.u16()?;
                    let schema_id = fields.u16()?;
                    let topic = fields.string()?;
                    let message_encoding = fields.string()?;
                    Some((id, schema_id, topic, message_encoding))
                })();
                let Some((id, schema_id, topic, message_encoding)) = parsed else {
                    return Some(Err(self.corrupt(
                        offset,
                        "a channel record is shorter than its fields require",
                    )));
                };
                if !self.channels.contains_key(&id) {
                    self.channel_order.push(id);
                }
                self.channels.insert(
                    id,
                    Channel {
                        topic: Arc::from(topic.as_str()),
                        schema_id,
                        message_encoding,
                    },
                );
                None
            }
            OP_MESSAGE => {
                let parsed = (|| {
                    let channel_id = fields.u16()?;
                    let _sequence = fields.u32()?;
                    let log_time = fields.u64()?;
                    let _publish_time = fields.u64()?;
                    Some((channel_id, log_time))
                })();
                let Some((channel_id, log_time_ns)) = parsed else {
                    return Some(Err(self.corrupt(
                        offset,
                        "a message record is shorter than its fields require",
                    )));
                };
                let data = fields.rest();
                let Some(channel) = self.channels.get(&channel_id) else {
                    return Some(Err(SourceError::UnknownReference {
                        path: self.path.to_path_buf(),
                        offset,
                        what: "channel",
                        id: u32::from(channel_id),
                    }));
                };
                let topic = Arc::clone(&channel.topic);
                let encoding = match channel.message_encoding.as_str() {
                    "ros1" => MessageEncoding::Ros1,
                    "cdr" => MessageEncoding::Cdr,
                    other => {
                        let warning = format!(
                            "{}: skipping topic {topic}, whose message encoding {other:?} is neither ros1 nor cdr",
                            self.path.display()
                        );
                        self.warn_channel_once(channel_id, warning);
                        return None;
                    }
                };
                let schema_id = channel.schema_id;
                let Some(schema) = self.schemas.get(&schema_id).cloned() else {
                    let warning = format!(
                        "{}: skipping topic {topic}, whose channel names schema {schema_id}, which the file does \
                         not define before its first message (byte offset {offset})",
                        self.path.display()
                    );
                    self.warn_channel_once(channel_id, warning);
                    return None;
                };
                self.messages_yielded += 1;
                Some(Ok(RawMessage {
                    topic,
                    log_time_ns,
                    encoding,
                    schema,
                    data,
                    offset,
                }))
            }
            // Other records inside chunks (none are defined today) are ignored.
            _ => None,
        }
    }
}

impl RecordFormat for McapSource {
    type Record = Record;
    const MALFORMED_CHUNK_RECORD: &'static str = "runs past the end of the chunk";

    fn read_ahead(&mut self) -> &mut ReadAhead<Record> {
        &mut self.ahead
    }

    fn read_top_level(&mut self) -> Option<Item> {
        self.next_top_level()
    }

    fn chunk_record(records: &mut FieldReader) -> Option<Record> {
        let opcode = records.u8()?;
        let length = usize::try_from(records.u64()?).ok()?;
        Some((opcode, records.bytes(length)?))
    }

    fn handle_record(
        &mut self,
        (opcode, body): Record,
        offset: u64,
    ) -> Option<Result<RawMessage, SourceError>> {
        self.apply_record(opcode, body, offset)
    }

    fn path(&self) -> &Path {
        &self.path
    }

    fn messages_yielded(&self) -> u64 {
        self.messages_yielded
    }

    fn warn(&mut self, warning: String) {
        self.warnings.push(warning);
    }
}

impl MessageSource for McapSource {
    fn next_message(&mut self) -> Option<Result<RawMessage, SourceError>> {
        read_ahead::next_message(self)
    }

    fn topics(&self) -> Vec<TopicInfo> {
        if let Some(topics) = &self.summary_topics {
            return topics.clone();
        }
        let mut seen = HashSet::new();
        self.channel_order
            .iter()
            .filter_map(|id| self.channels.get(id))
            .filter(|channel| seen.insert(Arc::clone(&channel.topic)))
            .map(|channel| TopicInfo {
                topic: channel.topic.to_string(),
                type_name: self
                    .schemas
                    .get(&channel.schema_id)
                    .map(|s| s.name.clone())
                    .unwrap_or_default(),
                message_count: None,
            })
            .collect()
    }

    fn bytes_read(&self) -> u64 {
        self.position
    }

    fn take_warnings(&mut self) -> Vec<String> {
        std::mem::take(&mut self.warnings)
    }

    fn content_hash(&mut self) -> Result<String, SourceError> {
        finish_hash(&mut self.reader, &self.path)
    }
}

/// Reads until `buffer` is full or the input ends; returns the number of bytes read.
pub(crate) fn read_up_to<R: Read + ?Sized>(
    reader: &mut R,
    buffer: &mut [u8],
) -> std::io::Result<usize> {
    let mut filled = 0;
    while filled < buffer.len() {
        match reader.read(&mut buffer[filled..]) {
            Ok(0) => break,
            Ok(n) => filled += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e),
        }
    }
    Ok(filled)
}

/// Topics with message counts from the summary section, when the file has a footer pointing at
/// one. Any problem means "no summary": the linear read does not depend on it.
fn read_summary_topics(path: &Path, file_len: u64) -> Option<Vec<TopicInfo>> {
    let footer_start = file_len.checked_sub(FOOTER_AND_MAGIC_LEN)?;
    let mut file = File::open(path).ok()?;
    file.seek(SeekFrom::Start(footer_start)).ok()?;
    let mut footer = [0u8; FOOTER_AND_MAGIC_LEN as usize];
    file.read_exact(&mut footer).ok()?;
    if footer[0] != OP_FOOTER || &footer[footer.len() - 8..] != MCAP_MAGIC {
        return None;
    }
    let mut fields = FieldReader::new(Bytes::copy_from_slice(&footer[1..]));
    if fields.u64()? != 20 {
        return None;
    }
    let summary_start = fields.u64()?;
    if summary_start == 0
        || summary_start >= footer_start
        || footer_start - summary_start > MAX_SUMMARY_LEN
    {
        return None;
    }
    file.seek(SeekFrom::Start(summary_start)).ok()?;
    let mut summary = vec![0u8; (footer_start - summary_start) as usize];
    file.read_exact(&mut summary).ok()?;
    let mut records = FieldReader::new(Bytes::from(summary));
    let mut schema_names: HashMap<u16, String> = HashMap::new();
    let mut channels: Vec<(u16, u16, String)> = Vec::new();
    let mut counts: Option<HashMap<u16, u64>> = None;
    while !records.is_empty() {
        let opcode = records.u8()?;
        let length = usize::try_from(records.u64()?).ok()?;
        let mut body = FieldReader::new(records.bytes(length)?);
        match opcode {
            OP_SCHEMA => {
                let id = body.u16()?;
                schema_names.insert(id, body.string()?);
            }
            OP_CHANNEL => {
                let id = body.u16()?;
                let schema_id = body.u16()?;
                channels.push((id, schema_id, body.string()?));
            }
            OP_STATISTICS => {
                // message_count u64, schema u16, channel u32, attachment u32, metadata u32, chunk u32,
                // start u64, end u64, then the per-channel count map.
                body.bytes(8 + 2 + 4 + 4 + 4 + 4 + 8 + 8)?;
                let map_len = body.u32()? as usize;
                let mut map = FieldReader::new(body.bytes(map_len)?);
                let mut per_channel = HashMap::new();
                while !map.is_empty() {
                    let id = map.u16()?;
                    per_channel.insert(id, map.u64()?);
                }
                counts = Some(per_channel);
            }
            _ => {}
        }
    }
    if channels.is_empty() {
        return None;
    }
    let mut by_topic: Vec<TopicInfo> = Vec::new();
    for (id, schema_id, topic) in channels {
        let count = counts.as_ref().map(|c| c.get(&id).copied().unwrap_or(0));
        if let Some(existing) = by_topic.iter_mut().find(|t| t.topic == topic) {
            existing.message_count = match (existing.message_count, count) {
                (Some(a), Some(b)) => Some(a + b),
                _ => None,
            };
            continue;
        }
        by_topic.push(TopicInfo {
            topic,
            type_name: schema_names.get(&schema_id).cloned().unwrap_or_default(),
            message_count: count,
        });
    }
    Some(by_topic)
}
