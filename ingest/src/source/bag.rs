//! Streaming reader for ROS 1 bag v2.0 files (TartanDrive's native format).
//!
//! A bag is the magic line followed by records of `header_len u32, header fields, data_len u32,
//! data`; header fields are `len u32, name=value`. Messages live inside chunk records
//! (compression `none`, `bz2` or `lz4`); connection records (topic, type, definition) appear inside
//! chunks before their first message and again in the index after the chunks. Chunks are
//! decompressed on the rayon pool a few ahead of the reader; index records are skipped.

use std::collections::{HashMap, HashSet};
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::Path;
use std::sync::Arc;

use bytes::Bytes;

use super::buffers::CHUNKS;
use super::bytes_reader::FieldReader;
use super::chunks::{ChunkJob, Compression, PendingChunk, MAX_RECORD_LEN};
use super::read_ahead::{self, Queued, ReadAhead, RecordFormat};
use super::{
    finish_hash, read_up_to, HashingFile, MessageEncoding, MessageSource, RawMessage, SchemaDef,
    SourceError, TopicInfo, BAG_MAGIC,
};

const OP_MESSAGE_DATA: u8 = 0x02;
const OP_BAG_HEADER: u8 = 0x03;
const OP_CHUNK: u8 = 0x05;
const OP_CHUNK_INFO: u8 = 0x06;
const OP_CONNECTION: u8 = 0x07;
/// The index is read eagerly (for topic counts) only when it is small.
const MAX_INDEX_LEN: u64 = 64 << 20;

/// The `name=value` fields of a record header.
pub(crate) struct HeaderFields(Vec<(Bytes, Bytes)>);

impl HeaderFields {
    fn parse(header: Bytes) -> Option<HeaderFields> {
        let mut reader = FieldReader::new(header);
        let mut fields = Vec::new();
        while !reader.is_empty() {
            let length = reader.u32()? as usize;
            let field = reader.bytes(length)?;
            let equals = field.iter().position(|&b| b == b'=')?;
            fields.push((field.slice(..equals), field.slice(equals + 1..)));
        }
        Some(HeaderFields(fields))
    }

    fn get(&self, name: &str) -> Option<&Bytes> {
        self.0
            .iter()
            .find(|(n, _)| n.as_ref() == name.as_bytes())
            .map(|(_, v)| v)
    }

    fn string(&self, name: &str) -> Option<String> {
        self.get(name)
            .map(|v| String::from_utf8_lossy(v).into_owned())
    }

    fn u8(&self, name: &str) -> Option<u8> {
        self.get(name).and_then(|v| v.first().copied())
    }

    fn u32(&self, name: &str) -> Option<u32> {
        FieldReader::new(self.get(name)?.clone()).u32()
    }

    fn u64(&self, name: &str) -> Option<u64> {
        FieldReader::new(self.get(name)?.clone()).u64()
    }
}

struct Connection {
    topic: Arc<str>,
    schema: Arc<SchemaDef>,
}

/// A bag record: its header fields and data.
type Record = (HeaderFields, Bytes);
type Item = Queued<Record>;

/// A streaming reader of one ROS 1 bag v2.0 file.
pub struct BagSource {
    path: Arc<Path>,
    reader: BufReader<HashingFile>,
    file_len: u64,
    position: u64,
    ahead: ReadAhead<Record>,
    connections: HashMap<u32, Connection>,
    connection_order: Vec<u32>,
    index_topics: Option<Vec<TopicInfo>>,
    index_pos: Option<u64>,
    warnings: Vec<String>,
    messages_yielded: u64,
}

/// One record read from a byte source.
enum ReadRecord {
    Record {
        header: Bytes,
        data: Bytes,
    },
    End,
    /// The input ends inside the record; a complete header and the data present up to the cut
    /// are kept so that a cut-off chunk can still give its first messages.
    Truncated {
        description: String,
        header: Option<Bytes>,
        partial_data: Option<Bytes>,
    },
    /// A length field too large to be real (corrupt data).
    TooLarge(String),
}

/// One length-prefixed part (header or data) of a record.
enum Part {
    Complete(Bytes),
    /// Nothing at all was left to read.
    Nothing,
    Short {
        description: String,
        partial: Option<Bytes>,
    },
    TooLarge(String),
}

fn read_part(
    reader: &mut impl Read,
    what: &str,
    remaining: u64,
    consumed: &mut u64,
) -> std::io::Result<Part> {
    let mut length_bytes = [0u8; 4];
    let got = read_up_to(reader, &mut length_bytes)?;
    *consumed += got as u64;
    if got == 0 {
        return Ok(Part::Nothing);
    }
    if got < 4 {
        return Ok(Part::Short {
            description: format!("is cut off inside the length of a record {what}"),
            partial: None,
        });
    }
    let length = u64::from(u32::from_le_bytes(length_bytes));
    let left = remaining.saturating_sub(4);
    let wanted = length.min(left);
    if wanted > MAX_RECORD_LEN {
        return Ok(Part::TooLarge(format!(
            "a record {what} claims {length} bytes, more than the {MAX_RECORD_LEN} bytes this reader accepts"
        )));
    }
    let mut buffer = CHUNKS.take(wanted as usize);
    buffer.resize(wanted as usize, 0);
    let got = read_up_to(reader, &mut buffer)?;
    *consumed += got as u64;
    buffer.truncate(got);
    if (got as u64) < length {
        return Ok(Part::Short {
            description: format!(
                "is cut off inside a record {what} that needs {length} bytes but only {got} remain"
            ),
            partial: Some(CHUNKS.shared(buffer)),
        });
    }
    Ok(Part::Complete(CHUNKS.shared(buffer)))
}

/// Reads one record from `reader`, never reading more than `available` bytes.
fn read_record(
    reader: &mut impl Read,
    available: u64,
    consumed: &mut u64,
) -> std::io::Result<ReadRecord> {
    let header = match read_part(reader, "header", available, consumed)? {
        Part::Complete(header) => header,
        Part::Nothing => return Ok(ReadRecord::End),
        Part::Short { description, .. } => {
            return Ok(ReadRecord::Truncated {
                description,
                header: None,
                partial_data: None,
            })
        }
        Part::TooLarge(reason) => return Ok(ReadRecord::TooLarge(reason)),
    };
    let remaining = available.saturating_sub(4 + header.len() as u64);
    match read_part(reader, "data", remaining, consumed)? {
        Part::Complete(data) => Ok(ReadRecord::Record { header, data }),
        Part::Nothing => Ok(ReadRecord::Truncated {
            description: "is cut off after a record header".to_string(),
            header: Some(header),
            partial_data: Some(Bytes::new()),
        }),
        Part::Short {
            description,
            partial,
        } => Ok(ReadRecord::Truncated {
            description,
            header: Some(header),
            partial_data: partial,
        }),
        Part::TooLarge(reason) => Ok(ReadRecord::TooLarge(reason)),
    }
}

impl BagSource {
    pub fn open(path: &Path) -> Result<BagSource, SourceError> {
        let io_error = |source| SourceError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = File::open(path).map_err(io_error)?;
        let file_len = file.metadata().map_err(io_error)?.len();
        let mut reader = BufReader::with_capacity(1 << 20, HashingFile::new(file));
        let mut magic = [0u8; BAG_MAGIC.len()];
        let got = read_up_to(&mut reader, &mut magic).map_err(io_error)?;
        if got < magic.len() || &magic != BAG_MAGIC {
            return Err(SourceError::UnknownFormat {
                path: path.to_path_buf(),
                magic: format!("{:?}", String::from_utf8_lossy(&magic[..got])),
            });
        }
        let mut source = BagSource {
            path: Arc::from(path),
            reader,
            file_len,
            position: magic.len() as u64,
            ahead: ReadAhead::new(),
            connections: HashMap::new(),
            connection_order: Vec::new(),
            index_topics: None,
            index_pos: None,
            warnings: Vec::new(),
            messages_yielded: 0,
        };
        // The bag header comes first; reading it now makes `topics()` answer from the index
        // before the first message is requested.
        if let Some(item) = source.next_top_level() {
            source.ahead.push(item);
        }
        Ok(source)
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

    fn next_top_level(&mut self) -> Option<Item> {
        let offset = self.position;
        let available = self.file_len.saturating_sub(offset);
        let outcome = match read_record(&mut self.reader, available, &mut self.position) {
            Ok(outcome) => outcome,
            Err(source) => {
                return Some(Queued::Error(SourceError::Io {
                    path: self.path.to_path_buf(),
                    source,
                }))
            }
        };
        let (header, data) = match outcome {
            ReadRecord::End => {
                self.ahead.input_done = true;
                return None;
            }
            ReadRecord::TooLarge(reason) => {
                return Some(Queued::Error(self.corrupt(offset, reason)))
            }
            ReadRecord::Truncated {
                description,
                header,
                partial_data,
            } => {
                if let (Some(header), Some(partial_data)) = (header, partial_data) {
                    self.salvage_partial_chunk(header, partial_data, offset);
                }
                return Some(Queued::Truncated {
                    offset,
                    description,
                });
            }
            ReadRecord::Record { header, data } => (header, data),
        };
        let Some(header) = HeaderFields::parse(header) else {
            return Some(Queued::Error(
                self.corrupt(offset, "a record header has a malformed field"),
            ));
        };
        match header.u8("op") {
            Some(OP_CHUNK) => Some(self.start_chunk(&header, data, offset, false)),
            Some(OP_BAG_HEADER) => {
                let index_pos = header.u64("index_pos").unwrap_or(0);
                self.index_pos = Some(index_pos);
                if index_pos > 0 && index_pos < self.file_len {
                    self.index_topics = read_index_topics(&self.path, index_pos, self.file_len);
                }
                None
            }
            Some(OP_CONNECTION | OP_MESSAGE_DATA) => Some(Queued::Record {
                record: (header, data),
                offset,
            }),
            Some(_) => None,
            None => Some(Queued::Error(
                self.corrupt(offset, "a record header has no op field"),
            )),
        }
    }

    /// Queues what a chunk cut off by the end of the file holds before the cut.
    fn salvage_partial_chunk(&mut self, header: Bytes, partial_data: Bytes, offset: u64) {
        let Some(header) = HeaderFields::parse(header) else {
            return;
        };
        if header.u8("op") != Some(OP_CHUNK) {
            return;
        }
        let chunk = self.start_chunk(&header, partial_data, offset, true);
        self.ahead.push_salvaged(chunk);
    }

    fn start_chunk(
        &self,
        header: &HeaderFields,
        compressed: Bytes,
        offset: u64,
        partial: bool,
    ) -> Item {
        let compression_name = header.string("compression").unwrap_or_default();
        let Some(size) = header.u32("size") else {
            return Queued::Error(
                self.corrupt(offset, "a chunk record header lacks its size field"),
            );
        };
        let compression = match compression_name.as_str() {
            "none" => Compression::None,
            "bz2" => Compression::Bz2,
            "lz4" => Compression::Lz4Frame,
            _ => {
                return Queued::Error(SourceError::UnknownCompression {
                    path: self.path.to_path_buf(),
                    offset,
                    compression: compression_name,
                    supported: "none, bz2, lz4",
                })
            }
        };
        let job = ChunkJob {
            path: Arc::clone(&self.path),
            offset,
            compression,
            compressed,
            uncompressed_size: u64::from(size),
            crc: None,
            partial,
        };
        Queued::Chunk {
            offset,
            partial,
            pending: PendingChunk::spawn(job),
        }
    }

    fn apply_record(
        &mut self,
        header: &HeaderFields,
        data: Bytes,
        offset: u64,
    ) -> Option<Result<RawMessage, SourceError>> {
        match header.u8("op") {
            Some(OP_CONNECTION) => {
                let Some(conn) = header.u32("conn") else {
                    return Some(Err(
                        self.corrupt(offset, "a connection record lacks its conn field")
                    ));
                };
                if self.connections.contains_key(&conn) {
                    return None;
                }
                let Some(details) = HeaderFields::parse(data) else {
                    return Some(Err(self.corrupt(
                        offset,
                        format!("connection {conn} has a malformed connection header"),
                    )));
                };
                let topic = header
                    .string("topic")
                    .or_else(|| details.string("topic"))
                    .unwrap_or_default();
                let schema = SchemaDef {
                    name: details.string("type").unwrap_or_default(),
                    encoding: "ros1msg".to_string(),
                    text: details.string("message_definition").unwrap_or_default(),
                };
                self.connections.insert(
                    conn,
                    Connection {
                        topic: Arc::from(topic.as_str()),
                        schema: Arc::new(schema),
                    },
                );
                self.connection_order.push(conn);
                None
            }
            Some(OP_MESSAGE_DATA) => {
                let (Some(conn), Some(time)) = (header.u32("conn"), header.u64("time")) else {
                    return Some(Err(
                        self.corrupt(offset, "a message record lacks its conn or time field")
                    ));
                };
                let Some(connection) = self.connections.get(&conn) else {
                    return Some(Err(SourceError::UnknownReference {
                        path: self.path.to_path_buf(),
                        offset,
                        what: "connection",
                        id: conn,
                    }));
                };
                // `time` is sec (u32) then nsec (u32), little-endian.
                let seconds = time & 0xffff_ffff;
                let nanoseconds = time >> 32;
                self.messages_yielded += 1;
                Some(Ok(RawMessage {
                    topic: Arc::clone(&connection.topic),
                    log_time_ns: seconds * 1_000_000_000 + nanoseconds,
                    encoding: MessageEncoding::Ros1,
                    schema: Arc::clone(&connection.schema),
                    data,
                    offset,
                }))
            }
            _ => None,
        }
    }
}

impl RecordFormat for BagSource {
    type Record = Record;
    const MALFORMED_CHUNK_RECORD: &'static str = "is malformed or runs past its end";

    fn read_ahead(&mut self) -> &mut ReadAhead<Record> {
        &mut self.ahead
    }

    fn read_top_level(&mut self) -> Option<Item> {
        self.next_top_level()
    }

    fn chunk_record(records: &mut FieldReader) -> Option<Record> {
        let header_len = records.u32()? as usize;
        let header = records.bytes(header_len)?;
        let data_len = records.u32()? as usize;
        let data = records.bytes(data_len)?;
        Some((HeaderFields::parse(header)?, data))
    }

    fn handle_record(
        &mut self,
        (header, data): Record,
        offset: u64,
    ) -> Option<Result<RawMessage, SourceError>> {
        self.apply_record(&header, data, offset)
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

    fn at_end(&mut self) {
        let truncated_before_index = self.index_pos.filter(|&pos| pos > self.file_len);
        if let Some(index_pos) = truncated_before_index {
            self.warnings.push(format!(
                "{} ends at byte offset {} but its bag header puts the index at byte offset {index_pos}: \
                 the file is truncated; read {} messages before the cut",
                self.path.display(),
                self.file_len,
                self.messages_yielded
            ));
        } else if self.index_pos == Some(0) {
            self.warnings.push(format!(
                "{} has no index (its bag header says index_pos 0): the recorder was probably not \
                 closed cleanly; read {} messages",
                self.path.display(),
                self.messages_yielded
            ));
        }
    }
}

impl MessageSource for BagSource {
    fn next_message(&mut self) -> Option<Result<RawMessage, SourceError>> {
        read_ahead::next_message(self)
    }

    fn topics(&self) -> Vec<TopicInfo> {
        if let Some(topics) = &self.index_topics {
            return topics.clone();
        }
        let mut seen = HashSet::new();
        self.connection_order
            .iter()
            .filter_map(|conn| self.connections.get(conn))
            .filter(|connection| seen.insert(Arc::clone(&connection.topic)))
            .map(|connection| TopicInfo {
                topic: connection.topic.to_string(),
                type_name: connection.schema.name.clone(),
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

/// Topics with message counts from the index section (connection and chunk-info records after
/// the chunks). Any problem means "no index"; the linear read does not depend on it.
fn read_index_topics(path: &Path, index_pos: u64, file_len: u64) -> Option<Vec<TopicInfo>> {
    if file_len - index_pos > MAX_INDEX_LEN {
        return None;
    }
    let mut file = File::open(path).ok()?;
    file.seek(SeekFrom::Start(index_pos)).ok()?;
    let mut reader = BufReader::new(file);
    let mut consumed = 0u64;
    let mut topics: Vec<(u32, String, String)> = Vec::new();
    let mut counts: HashMap<u32, u64> = HashMap::new();
    loop {
        let available = (file_len - index_pos).saturating_sub(consumed);
        match read_record(&mut reader, available, &mut consumed).ok()? {
            ReadRecord::End => break,
            ReadRecord::Truncated { .. } | ReadRecord::TooLarge(_) => return None,
            ReadRecord::Record { header, data } => {
                let header = HeaderFields::parse(header)?;
                match header.u8("op")? {
                    OP_CONNECTION => {
                        let details = HeaderFields::parse(data)?;
                        let topic = header.string("topic").or_else(|| details.string("topic"))?;
                        topics.push((
                            header.u32("conn")?,
                            topic,
                            details.string("type").unwrap_or_default(),
                        ));
                    }
                    OP_CHUNK_INFO => {
                        let mut entries = FieldReader::new(data);
                        while !entries.is_empty() {
                            let conn = entries.u32()?;
                            *counts.entry(conn).or_default() += u64::from(entries.u32()?);
                        }
                    }
                    _ => {}
                }
            }
        }
    }
    if topics.is_empty() {
        return None;
    }
    let mut by_topic: Vec<TopicInfo> = Vec::new();
    for (conn, topic, type_name) in topics {
        let count = counts.get(&conn).copied().unwrap_or(0);
        match by_topic.iter_mut().find(|t| t.topic == topic) {
            Some(existing) => existing.message_count = existing.message_count.map(|c| c + count),
            None => by_topic.push(TopicInfo {
                topic,
                type_name,
                message_count: Some(count),
            }),
        }
    }
    Some(by_topic)
}
