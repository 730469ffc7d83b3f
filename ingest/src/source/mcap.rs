//! Streaming MCAP reader through the `mcap` crate: its sans-I/O `LinearReader` frames the data
//! section and `mcap::parse_record` parses the schema, channel and chunk records (the summary
//! comes from its `SummaryReader`), while this module feeds the file in 1 MiB reads through the
//! content hash, decompresses chunks on the rayon pool a few ahead of the consumer
//! (`read_ahead.rs`), and hands out each message as a zero-copy slice of its decompressed chunk.
//! Works with and without chunks, summary and footer; a file cut off mid-record yields
//! everything before the cut and then records a warning.
//!
//! The reader runs in `emit_chunks` mode: the crate's own chunk decompression is serial and lends
//! out records borrowed from its buffer, so using it would mean decompressing on the reading
//! thread and copying every message.

use std::collections::{HashMap, HashSet};
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;
use std::sync::Arc;

use ::mcap::records::{op, ChunkHeader, Record as McapRecord};
use ::mcap::sans_io::{
    LinearReadEvent, LinearReader, LinearReaderOptions, SummaryReadEvent, SummaryReader,
    SummaryReaderOptions,
};
use ::mcap::McapError;
use bytes::Bytes;

use super::buffers::CHUNKS;
use super::bytes_reader::FieldReader;
use super::chunks::{ChunkJob, Compression, PendingChunk, MAX_RECORD_LEN};
use super::read_ahead::{self, Queued, ReadAhead, RecordFormat};
use super::{
    read_up_to, HashingFile, MessageEncoding, MessageSource, RawMessage, SchemaDef, SourceError,
    TopicInfo, MCAP_MAGIC,
};

/// opcode (1) + length (8).
const RECORD_PREFIX_LEN: u64 = 9;
/// channel id (2) + sequence (4) + log time (8) + publish time (8).
const MESSAGE_HEADER_LEN: usize = 22;
/// Bytes read from the file at a time, whatever the reader asks for: its requests are exact
/// (nine bytes for a record prefix), and reading that little would cost a system call each.
const READ_SIZE: usize = 1 << 20;
/// The summary is a convenience, not a requirement: a larger record in it means "no summary".
const MAX_SUMMARY_RECORD_LEN: usize = 64 << 20;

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
    file: HashingFile,
    file_len: u64,
    linear: LinearReader,
    /// A second handle on the file, for looking at a record the linear reader has not finished.
    peek: File,
    /// Bytes read from the file and handed to `linear`.
    fed: u64,
    /// File offset of the record `linear` yields next: the magic plus every record before it.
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
        let peek = File::open(path).map_err(io_error)?;
        let mut file = HashingFile::new(file);
        let mut magic = [0u8; 8];
        let got = read_up_to(&mut file, &mut magic).map_err(io_error)?;
        if got < magic.len() || &magic != MCAP_MAGIC {
            return Err(SourceError::UnknownFormat {
                path: path.to_path_buf(),
                magic: format!("{:?}", String::from_utf8_lossy(&magic[..got])),
            });
        }
        let mut linear = LinearReader::new_with_options(reader_options());
        // The reader checks the magic again; it was read here for the error message above.
        linear.insert(magic.len()).copy_from_slice(&magic);
        linear.notify_read(magic.len());
        let summary_topics = read_summary_topics(&peek, file_len);
        Ok(McapSource {
            path: Arc::from(path),
            file,
            file_len,
            linear,
            peek,
            fed: magic.len() as u64,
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

    fn io_error(&self, source: std::io::Error) -> Item {
        Queued::Error(SourceError::Io {
            path: self.path.to_path_buf(),
            source,
        })
    }

    /// Reads the next top-level record. None when the data section ended cleanly.
    fn next_top_level(&mut self) -> Option<Item> {
        loop {
            let offset = self.position;
            let event = match self.linear.next_event() {
                // Only after the end magic, which the reader never reaches: it stops at the
                // data end or footer record.
                None => {
                    self.ahead.input_done = true;
                    return None;
                }
                Some(Err(McapError::RecordTooLarge { opcode, len })) if skippable(opcode) => {
                    if let Err(item) = self.skip_record(len) {
                        return Some(item);
                    }
                    continue;
                }
                Some(Err(error)) => return Some(Queued::Error(self.reader_error(offset, error))),
                Some(Ok(event)) => event,
            };
            let (opcode, data) = match event {
                LinearReadEvent::ReadRequest(need) => {
                    if let Err(item) = self.feed(need) {
                        return Some(item);
                    }
                    continue;
                }
                LinearReadEvent::Record { opcode, data } => (opcode, data),
            };
            self.position += RECORD_PREFIX_LEN + data.len() as u64;
            match opcode {
                // Everything after the data section is summary; no messages follow.
                op::DATA_END | op::FOOTER => {
                    self.ahead.input_done = true;
                    return None;
                }
                op::SCHEMA | op::CHANNEL | op::MESSAGE => {
                    return Some(Queued::Record {
                        record: (opcode, Bytes::copy_from_slice(data)),
                        offset,
                    })
                }
                op::CHUNK => {
                    let chunk = match ::mcap::parse_record(op::CHUNK, data) {
                        Ok(McapRecord::Chunk { header, data }) => {
                            Ok((header, CHUNKS.copy_of(&data)))
                        }
                        Ok(_) => Err("the chunk record parses as another kind of record".into()),
                        Err(error) => Err(format!(
                            "the chunk header does not parse: {}",
                            detail(&error)
                        )),
                    };
                    return Some(match chunk {
                        Ok((header, compressed)) => {
                            self.start_chunk(header, compressed, offset, false)
                        }
                        Err(reason) => Queued::Error(self.corrupt(offset, reason)),
                    });
                }
                // The header, indexes, attachments, metadata: not needed for streaming messages.
                // They were read rather than sought past, for the content hash.
                _ => continue,
            }
        }
    }

    /// Reads the next block of the file into the linear reader, which needs `need` more bytes to
    /// finish the record it is on. A record that runs past the end of the file is a cut.
    fn feed(&mut self, need: usize) -> Result<(), Item> {
        if need > READ_SIZE {
            if let Some(len) = self.skippable_record_len()? {
                return self.skip_record(len);
            }
        }
        let remaining = self.file_len.saturating_sub(self.fed);
        if need as u64 > remaining {
            return Err(self.cut_off());
        }
        // `remaining` is at least `need`, so it fits in a usize.
        let want = need.max(READ_SIZE).min(remaining as usize);
        let got = read_up_to(&mut self.file, self.linear.insert(want));
        let got = match got {
            Ok(got) => got,
            Err(source) => return Err(self.io_error(source)),
        };
        self.fed += got as u64;
        self.linear.notify_read(got);
        if got < need {
            // The file shrank since it was opened.
            self.file_len = self.fed;
            return Err(self.cut_off());
        }
        Ok(())
    }

    /// The body length of the record at `position` when it is one that is skipped (an
    /// attachment, metadata, an index), else None.
    fn skippable_record_len(&self) -> Result<Option<u64>, Item> {
        let prefix = match read_at(&self.peek, self.position, RECORD_PREFIX_LEN) {
            Ok(prefix) => prefix,
            Err(source) => return Err(self.io_error(source)),
        };
        Ok(record_prefix(prefix)
            .filter(|&(opcode, _)| skippable(opcode))
            .map(|(_, len)| len))
    }

    /// Streams past the record at `position`, whose body is `len` bytes, through the content
    /// hash without holding it, and goes on with a fresh linear reader after it. The linear
    /// reader would hold a whole attachment in memory before handing it out, and refuses one
    /// over its record limit; both are legal in a log and neither matters to its messages.
    fn skip_record(&mut self, len: u64) -> Result<(), Item> {
        let end = self
            .position
            .saturating_add(RECORD_PREFIX_LEN)
            .saturating_add(len);
        if end > self.file_len {
            return Err(self.cut_off());
        }
        if end < self.fed {
            // The reader asks for more only while the record runs past what it was given.
            return Err(Queued::Error(self.corrupt(
                self.position,
                "a record to skip ends inside what was already read",
            )));
        }
        let to_skip = end - self.fed;
        let copied = std::io::copy(&mut (&mut self.file).take(to_skip), &mut std::io::sink());
        let copied = match copied {
            Ok(copied) => copied,
            Err(source) => return Err(self.io_error(source)),
        };
        self.fed += copied;
        if copied < to_skip {
            // The file shrank since it was opened.
            self.file_len = self.fed;
            return Err(self.cut_off());
        }
        self.position = end;
        self.linear = LinearReader::new_with_options(reader_options().with_skip_start_magic(true));
        Ok(())
    }

    /// The record at `position` runs past the end of the file: says where and how, and queues
    /// the complete records at the start of a chunk that the cut goes through, so that a
    /// recorder killed mid-write loses only what was really not written.
    fn cut_off(&mut self) -> Item {
        let offset = self.position;
        let remaining = self.file_len.saturating_sub(offset);
        if remaining == 0 {
            return Queued::Truncated {
                offset,
                description: "ends without an MCAP footer".to_string(),
            };
        }
        if remaining < RECORD_PREFIX_LEN {
            return Queued::Truncated {
                offset,
                description: "is cut off inside the opcode/length prefix of a record".to_string(),
            };
        }
        // The linear reader holds these bytes but does not lend out a record it cannot finish;
        // they are read again, by a handle of their own (the content hash saw them already).
        let prefix = match read_at(&self.peek, offset, RECORD_PREFIX_LEN) {
            Ok(prefix) => prefix,
            Err(source) => return self.io_error(source),
        };
        let Some((opcode, length)) = record_prefix(prefix) else {
            return Queued::Truncated {
                offset,
                description: "is cut off inside the opcode/length prefix of a record".to_string(),
            };
        };
        let available = remaining - RECORD_PREFIX_LEN;
        if opcode == op::CHUNK && available <= MAX_RECORD_LEN {
            match read_at(&self.peek, offset + RECORD_PREFIX_LEN, available) {
                Ok(body) => {
                    if let Some(chunk) = self.partial_chunk(body, offset) {
                        self.ahead.push_salvaged(chunk);
                    }
                }
                Err(source) => return self.io_error(source),
            }
        }
        Queued::Truncated {
            offset,
            description: format!(
                "is cut off inside a record (opcode {opcode:#04x}) that needs {length} bytes but only \
                 {available} remain"
            ),
        }
    }

    /// The readable start of a chunk that the end of the file cuts off; None when not even its
    /// header is there.
    fn partial_chunk(&self, body: Bytes, offset: u64) -> Option<Item> {
        use binrw::BinRead;
        let mut cursor = std::io::Cursor::new(&body[..]);
        let header = ChunkHeader::read_le(&mut cursor).ok()?;
        let start = usize::try_from(cursor.position()).ok()?;
        let records = body.slice(start..);
        let len = usize::try_from(header.compressed_size)
            .unwrap_or(usize::MAX)
            .min(records.len());
        Some(self.start_chunk(header, records.slice(..len), offset, true))
    }

    fn start_chunk(
        &self,
        header: ChunkHeader,
        compressed: Bytes,
        offset: u64,
        partial: bool,
    ) -> Item {
        let compression = match header.compression.as_str() {
            "" | "none" => Compression::None,
            "zstd" => Compression::Zstd,
            "lz4" => Compression::Lz4Frame,
            _ => {
                return Queued::Error(SourceError::UnknownCompression {
                    path: self.path.to_path_buf(),
                    offset,
                    compression: header.compression,
                    supported: "zstd, lz4, none",
                })
            }
        };
        let crc = header.uncompressed_crc;
        let job = ChunkJob {
            path: Arc::clone(&self.path),
            offset,
            compression,
            compressed,
            uncompressed_size: header.uncompressed_size,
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

    /// An error from the linear reader about the record at `offset`, as a sentence.
    fn reader_error(&self, offset: u64, error: McapError) -> SourceError {
        let reason = match error {
            McapError::RecordTooLarge { opcode, len } => format!(
                "a record (opcode {opcode:#04x}) claims {len} bytes, more than the {MAX_RECORD_LEN} bytes \
                 this reader accepts for one record"
            ),
            other => format!("the record here does not parse: {}", detail(&other)),
        };
        self.corrupt(offset, reason)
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
        if opcode == op::MESSAGE {
            return self.message_record(body, offset);
        }
        let record = match ::mcap::parse_record(opcode, &body) {
            Ok(record) => record,
            Err(error) => {
                let kind = match opcode {
                    op::SCHEMA => "schema",
                    op::CHANNEL => "channel",
                    _ => "",
                };
                return Some(Err(self.corrupt(
                    offset,
                    format!("a {kind} record does not parse: {}", detail(&error)),
                )));
            }
        };
        match record {
            McapRecord::Schema { header, data } => {
                let text = String::from_utf8_lossy(&data).into_owned();
                self.schemas.insert(
                    header.id,
                    Arc::new(SchemaDef {
                        name: header.name,
                        encoding: header.encoding,
                        text,
                    }),
                );
                None
            }
            McapRecord::Channel(channel) => {
                if !self.channels.contains_key(&channel.id) {
                    self.channel_order.push(channel.id);
                }
                self.channels.insert(
                    channel.id,
                    Channel {
                        topic: Arc::from(channel.topic.as_str()),
                        schema_id: channel.schema_id,
                        message_encoding: channel.message_encoding,
                    },
                );
                None
            }
            // Other records inside chunks (none are defined today) are ignored.
            _ => None,
        }
    }

    /// A message record: its fixed header (channel u16, sequence u32, log and publish time u64)
    /// is read in place and the payload stays a slice of `body`. This is the one record parsed
    /// here rather than by `mcap::parse_record`: through binrw it cost about 0.1 µs more per
    /// message, 7–9 % of reading a message-heavy log (README, "Ingest").
    fn message_record(
        &mut self,
        body: Bytes,
        offset: u64,
    ) -> Option<Result<RawMessage, SourceError>> {
        let header = body.get(..MESSAGE_HEADER_LEN).and_then(|header| {
            let channel_id = u16::from_le_bytes(header[0..2].try_into().ok()?);
            let log_time_ns = u64::from_le_bytes(header[6..14].try_into().ok()?);
            Some((channel_id, log_time_ns))
        });
        let Some((channel_id, log_time_ns)) = header else {
            return Some(Err(self.corrupt(
                offset,
                format!(
                    "a message record of {} bytes is shorter than its {MESSAGE_HEADER_LEN}-byte header",
                    body.len()
                ),
            )));
        };
        let data = body.slice(MESSAGE_HEADER_LEN..);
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
}

/// An `mcap` error as one line. Its parse errors say only "Record parse failed"; the binrw error
/// inside says what ran out and in which field, but prints as a multi-line coloured backtrace.
fn detail(error: &McapError) -> String {
    let McapError::Parse(parse) = error else {
        return error.to_string();
    };
    let binrw::Error::Backtrace(backtrace) = parse else {
        return parse.to_string();
    };
    let mut line = backtrace.error.to_string();
    for frame in &backtrace.frames {
        let context = match frame {
            binrw::error::BacktraceFrame::Full { message, .. }
            | binrw::error::BacktraceFrame::Message(message) => message.to_string(),
            binrw::error::BacktraceFrame::Custom(custom) => custom.to_string(),
        };
        // "While parsing field 'name' in SchemaHeader" goes on the sentence.
        let mut chars = context.chars();
        line.push_str(", ");
        line.extend(chars.next().map(|first| first.to_ascii_lowercase()));
        line.push_str(chars.as_str());
    }
    line
}

/// How the linear reader is set up: chunks come out whole, records over the limit are errors.
fn reader_options() -> LinearReaderOptions {
    LinearReaderOptions::default()
        .with_emit_chunks(true)
        .with_record_length_limit(MAX_RECORD_LEN as usize)
}

/// Records that say nothing about the messages: attachments, metadata, indexes, statistics.
fn skippable(opcode: u8) -> bool {
    !matches!(
        opcode,
        op::SCHEMA | op::CHANNEL | op::MESSAGE | op::CHUNK | op::DATA_END | op::FOOTER
    )
}

/// The opcode and body length in a record's 9-byte prefix; None when it is shorter.
fn record_prefix(prefix: Bytes) -> Option<(u8, u64)> {
    let mut fields = FieldReader::new(prefix);
    Some((fields.u8()?, fields.u64()?))
}

/// `len` bytes of the file at `offset` (fewer where the file ends first).
fn read_at(mut file: &File, offset: u64, len: u64) -> std::io::Result<Bytes> {
    file.seek(SeekFrom::Start(offset))?;
    let mut bytes = Vec::new();
    file.take(len).read_to_end(&mut bytes)?;
    Ok(Bytes::from(bytes))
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

    /// Chunks hold a flat sequence of `opcode u8, length u64, body`; `parse_record` parses each
    /// body in [`McapSource::apply_record`].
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

    /// The records handed out so far; up to one read ahead of that is already read.
    fn bytes_read(&self) -> u64 {
        self.position
    }

    fn take_warnings(&mut self) -> Vec<String> {
        std::mem::take(&mut self.warnings)
    }

    fn content_hash(&mut self) -> Result<String, SourceError> {
        self.file.finish_hash(&self.path)
    }
}

/// Topics with message counts from the summary section (`mcap::sans_io::SummaryReader`), when
/// the file has a footer pointing at one. Any problem means "no summary": the linear read does
/// not depend on it.
fn read_summary_topics(mut file: &File, file_len: u64) -> Option<Vec<TopicInfo>> {
    let mut reader = SummaryReader::new_with_options(
        SummaryReaderOptions::default()
            .with_file_size(file_len)
            .with_record_length_limit(MAX_SUMMARY_RECORD_LEN),
    );
    while let Some(event) = reader.next_event() {
        match event.ok()? {
            SummaryReadEvent::ReadRequest(need) => {
                let got = read_up_to(&mut file, reader.insert(need)).ok()?;
                reader.notify_read(got);
            }
            SummaryReadEvent::SeekRequest(to) => reader.notify_seeked(file.seek(to).ok()?),
        }
    }
    let summary = reader.finish()?;
    if summary.channels.is_empty() {
        return None;
    }
    let counts = summary.stats.as_ref().map(|s| &s.channel_message_counts);
    let mut channels: Vec<_> = summary.channels.values().collect();
    channels.sort_by_key(|channel| channel.id);
    let mut by_topic: Vec<TopicInfo> = Vec::new();
    for channel in channels {
        let count = counts.map(|c| c.get(&channel.id).copied().unwrap_or(0));
        if let Some(existing) = by_topic.iter_mut().find(|t| t.topic == channel.topic) {
            existing.message_count = match (existing.message_count, count) {
                (Some(a), Some(b)) => Some(a + b),
                _ => None,
            };
            continue;
        }
        by_topic.push(TopicInfo {
            topic: channel.topic.clone(),
            type_name: channel
                .schema
                .as_ref()
                .map(|schema| schema.name.clone())
                .unwrap_or_default(),
            message_count: count,
        });
    }
    Some(by_topic)
}
