//! Inspecting an MCAP file: one pass over the top-level records that reads record headers and
//! seeks over chunk payloads and message data. A chunk is decompressed only when no message
//! index follows it, when its channels are not repeated in the summary, or to verify it.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use bytes::Bytes;

use super::records::{Cursor, LogFile};
use super::{decompress_chunk, ChannelInfo, ChunkSpan, Collected};
use crate::source::chunks::Compression;
use crate::source::{SourceError, MCAP_MAGIC};

const OP_HEADER: u8 = 0x01;
const OP_FOOTER: u8 = 0x02;
const OP_SCHEMA: u8 = 0x03;
const OP_CHANNEL: u8 = 0x04;
const OP_MESSAGE: u8 = 0x05;
const OP_CHUNK: u8 = 0x06;
const OP_MESSAGE_INDEX: u8 = 0x07;
const OP_STATISTICS: u8 = 0x0B;
const OP_DATA_END: u8 = 0x0F;
/// Opcode, then a u64 body length.
const RECORD_PREFIX: u64 = 9;
/// A message body starts with channel id (u16), sequence (u32), log time (u64).
const MESSAGE_PREFIX: u64 = 14;

/// A chunk seen in the data section.
struct ChunkRef {
    offset: u64,
    compression: String,
    uncompressed_size: u64,
    crc: u32,
    records_offset: u64,
    records_len: u64,
    /// (channel, log time) from the message indexes after the chunk.
    indexed: Vec<(u16, u64)>,
    has_index: bool,
}

#[derive(Default)]
struct Walk {
    collected: Collected,
    chunks: Vec<ChunkRef>,
    schemas: HashMap<u16, String>,
    channel_schemas: Vec<(u16, u16)>,
    data_end: Option<(u64, u32)>,
    /// Offset and (summary start, summary crc) of the footer.
    footer: Option<(u64, u64, u32)>,
    in_summary: bool,
    summary_channels: bool,
    latest_chunk_end: u64,
    unsorted_chunks: u64,
}

pub(crate) fn inspect(path: &Path, verify: bool) -> Result<Collected, SourceError> {
    let mut file = LogFile::open(path)?;
    let mut walk = Walk::default();
    walk.collected.bytes = file.len;
    walk.records(&mut file)?;
    walk.read_chunks(&mut file, verify)?;
    walk.finish(&mut file, verify)?;
    Ok(walk.collected)
}

impl Walk {
    fn records(&mut self, file: &mut LogFile) -> Result<(), SourceError> {
        let mut offset = MCAP_MAGIC.len() as u64;
        loop {
            let Some(prefix) = file.read_at(offset, RECORD_PREFIX)? else {
                self.cut_off(offset, "between records");
                return Ok(());
            };
            let mut cursor = Cursor::new(&prefix);
            let (op, len) = (cursor.u8().unwrap_or(0), cursor.u64().unwrap_or(0));
            let body = offset + RECORD_PREFIX;
            if body.checked_add(len).is_none_or(|end| end > file.len) {
                self.cut_off(offset, &format!("inside a record of opcode {op:#04x}"));
                return Ok(());
            }
            self.record(file, op, offset, body, len)?;
            offset = body + len;
            if op == OP_FOOTER {
                if file.read_at(offset, 8)?.as_deref() != Some(MCAP_MAGIC.as_slice()) {
                    self.cut_off(offset, "after the footer, where the closing magic belongs");
                }
                return Ok(());
            }
        }
    }

    fn cut_off(&mut self, offset: u64, where_: &str) {
        let message = format!(
            "the file is cut off at byte {offset} ({where_}): a recorder was stopped mid-write"
        );
        self.collected.problem("cut_off", message);
    }

    fn record(
        &mut self,
        file: &mut LogFile,
        op: u8,
        offset: u64,
        body: u64,
        len: u64,
    ) -> Result<(), SourceError> {
        match op {
            OP_MESSAGE => {
                let prefix = file
                    .read_at(body, MESSAGE_PREFIX.min(len))?
                    .unwrap_or_default();
                self.message(&prefix, offset, file)
            }
            OP_CHUNK => self.chunk(file, offset, body, len),
            OP_HEADER | OP_FOOTER | OP_SCHEMA | OP_CHANNEL | OP_MESSAGE_INDEX | OP_STATISTICS
            | OP_DATA_END => {
                let data = file.read_at(body, len)?.unwrap_or_default();
                self.small_record(op, &data, offset, file)
            }
            _ => Ok(()),
        }
    }

    fn small_record(
        &mut self,
        op: u8,
        data: &[u8],
        offset: u64,
        file: &LogFile,
    ) -> Result<(), SourceError> {
        let mut c = Cursor::new(data);
        let bad = |what: &str| file.corrupt(offset, format!("the {what} record is too short"));
        match op {
            OP_HEADER => {
                self.collected.profile = c.string().ok_or_else(|| bad("header"))?;
                self.collected.library = c.string().ok_or_else(|| bad("header"))?;
            }
            OP_FOOTER => {
                let start = c.u64().ok_or_else(|| bad("footer"))?;
                c.u64().ok_or_else(|| bad("footer"))?;
                self.footer = Some((offset, start, c.u32().ok_or_else(|| bad("footer"))?));
            }
            OP_SCHEMA | OP_CHANNEL => self
                .definition(op, &mut c)
                .ok_or_else(|| bad("schema or channel"))?,
            OP_MESSAGE_INDEX => self
                .message_index(&mut c)
                .ok_or_else(|| bad("message index"))?,
            OP_STATISTICS => self.statistics(&mut c).ok_or_else(|| bad("statistics"))?,
            OP_DATA_END => {
                self.data_end = Some((offset, c.u32().ok_or_else(|| bad("data end"))?));
                self.in_summary = true;
            }
            _ => {}
        }
        Ok(())
    }

    fn definition(&mut self, op: u8, c: &mut Cursor) -> Option<()> {
        let id = c.u16()?;
        if op == OP_SCHEMA {
            self.schemas.insert(id, c.string()?);
            return Some(());
        }
        let schema = c.u16()?;
        let topic = c.string()?;
        let encoding = c.string()?;
        self.channel_schemas.push((id, schema));
        self.summary_channels |= self.in_summary;
        let info = ChannelInfo {
            topic,
            type_name: String::new(),
            encoding,
        };
        self.collected.channels.insert(u32::from(id), info);
        Some(())
    }

    fn message(&mut self, prefix: &[u8], offset: u64, file: &LogFile) -> Result<(), SourceError> {
        let mut c = Cursor::new(prefix);
        let (Some(channel), Some(_sequence), Some(log_time)) = (c.u16(), c.u32(), c.u64()) else {
            return Err(file.corrupt(offset, "the message record is too short"));
        };
        self.collected.add_time(u32::from(channel), log_time);
        Ok(())
    }

    fn message_index(&mut self, c: &mut Cursor) -> Option<()> {
        let channel = c.u16()?;
        let entries = c.u32()? as usize / 16;
        let chunk = self.chunks.last_mut()?;
        chunk.has_index = true;
        for _ in 0..entries {
            let log_time = c.u64()?;
            c.u64()?;
            chunk.indexed.push((channel, log_time));
        }
        Some(())
    }

    fn statistics(&mut self, c: &mut Cursor) -> Option<()> {
        c.take(8 + 2 + 4 + 4 + 4 + 4 + 8 + 8)?;
        let mut counts = BTreeMap::new();
        let map_len = c.u32()? as usize;
        let mut entries = Cursor::new(c.take(map_len)?);
        while entries.remaining() > 0 {
            counts.insert(u32::from(entries.u16()?), entries.u64()?);
        }
        self.collected.claimed_counts = Some(counts);
        Some(())
    }

    fn chunk(
        &mut self,
        file: &mut LogFile,
        offset: u64,
        body: u64,
        len: u64,
    ) -> Result<(), SourceError> {
        let path = file.path().to_path_buf();
        let bad = || SourceError::Corrupt {
            path: path.clone(),
            offset,
            reason: "the chunk header is malformed".into(),
        };
        let head = file.read_at(body, 32.min(len))?.ok_or_else(bad)?;
        let mut c = Cursor::new(&head);
        let fields = (c.u64(), c.u64(), c.u64(), c.u32(), c.u32());
        let (Some(start), Some(end), Some(uncompressed_size), Some(crc), Some(name_len)) = fields
        else {
            return Err(bad());
        };
        let name = file
            .read_at(body + 32, u64::from(name_len) + 8)?
            .ok_or_else(bad)?;
        let mut c = Cursor::new(&name);
        let compression =
            String::from_utf8_lossy(c.take(name_len as usize).ok_or_else(bad)?).into_owned();
        let records_len = c.u64().ok_or_else(bad)?;
        let records_offset = body + 32 + u64::from(name_len) + 8;
        if records_offset + records_len > body + len {
            return Err(file.corrupt(offset, "the chunk's records run past the chunk record"));
        }
        if !self.chunks.is_empty() && start < self.latest_chunk_end {
            self.unsorted_chunks += 1;
        }
        self.latest_chunk_end = self.latest_chunk_end.max(end);
        self.collected.chunks += 1;
        let shown = if compression.is_empty() {
            "none"
        } else {
            compression.as_str()
        };
        self.collected.compression.insert(shown.to_string());
        self.chunks.push(ChunkRef {
            offset,
            compression,
            uncompressed_size,
            crc,
            records_offset,
            records_len,
            indexed: Vec::new(),
            has_index: false,
        });
        Ok(())
    }

    /// Index times for the chunks that have them; the others (or all, to verify, or to find
    /// channels the summary does not repeat) are decompressed and their records walked.
    fn read_chunks(&mut self, file: &mut LogFile, verify: bool) -> Result<(), SourceError> {
        // Channels and schemas that only a chunk defines are found only by opening it.
        let schemas_known = self
            .channel_schemas
            .iter()
            .all(|(_, schema)| *schema == 0 || self.schemas.contains_key(schema));
        let definitions_known = self.summary_channels && schemas_known;
        for chunk in std::mem::take(&mut self.chunks) {
            if chunk.has_index && !verify && definitions_known {
                for &(channel, time) in &chunk.indexed {
                    self.collected.add_time(u32::from(channel), time);
                }
                continue;
            }
            let Some(records) = self.decompress(file, &chunk, verify)? else {
                continue;
            };
            self.collected.decompressed_chunks += 1;
            let found = self.chunk_records(&records, chunk.offset, file)?;
            if chunk.has_index && found != chunk.indexed.len() {
                let message = format!(
                    "the chunk at byte {} holds {found} messages but its message indexes list {}",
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
        verify: bool,
    ) -> Result<Option<Bytes>, SourceError> {
        let compression = match chunk.compression.as_str() {
            "" => Some(Compression::None),
            "zstd" => Some(Compression::Zstd),
            "lz4" => Some(Compression::Lz4Frame),
            _ => None,
        };
        let span = ChunkSpan {
            offset: chunk.offset,
            data_offset: chunk.records_offset,
            data_len: chunk.records_len,
            compression_name: &chunk.compression,
            compression,
            uncompressed_size: chunk.uncompressed_size,
            crc: (verify && chunk.crc != 0).then_some(chunk.crc),
        };
        decompress_chunk(&mut self.collected, file, span)
    }

    /// Walks a decompressed chunk; returns how many messages it holds.
    fn chunk_records(
        &mut self,
        records: &[u8],
        chunk_offset: u64,
        file: &LogFile,
    ) -> Result<usize, SourceError> {
        let mut c = Cursor::new(records);
        let mut messages = 0;
        while c.remaining() > 0 {
            let Some((op, body)) = next_record(&mut c) else {
                let reason = "a record inside the chunk runs past the chunk's end";
                return Err(file.corrupt(chunk_offset, reason));
            };
            match op {
                OP_MESSAGE => {
                    messages += 1;
                    self.message(body, chunk_offset, file)?;
                }
                OP_SCHEMA | OP_CHANNEL => {
                    let ok = self.definition(op, &mut Cursor::new(body));
                    ok.ok_or_else(|| {
                        file.corrupt(
                            chunk_offset,
                            "a schema or channel record in the chunk is too short",
                        )
                    })?;
                }
                _ => {}
            }
        }
        Ok(messages)
    }

    fn finish(&mut self, file: &mut LogFile, verify: bool) -> Result<(), SourceError> {
        for &(channel, schema) in &self.channel_schemas {
            if let (Some(info), Some(name)) = (
                self.collected.channels.get_mut(&u32::from(channel)),
                self.schemas.get(&schema),
            ) {
                info.type_name = name.clone();
            }
        }
        if self.unsorted_chunks > 0 {
            let message = format!(
                "{} chunks start before an earlier chunk ends (log time): readers must merge them",
                self.unsorted_chunks
            );
            self.collected.problem("unsorted_chunks", message);
        }
        match self.footer {
            Some((_, 0, _)) | None => self.collected.problem(
                "missing_summary",
                "the file has no summary section (no statistics or indexes): counts come from a scan",
            ),
            Some(_) => {}
        }
        if verify {
            self.verify_crcs(file)?;
        }
        Ok(())
    }

    fn verify_crcs(&mut self, file: &mut LogFile) -> Result<(), SourceError> {
        if let Some((offset, stored)) = self.data_end.filter(|&(_, crc)| crc != 0) {
            let computed = file.crc_of(0, offset)?;
            if computed != stored {
                let message = format!("the data section fails its CRC (stored {stored:#010x}, computed {computed:#010x})");
                self.collected.problem("crc", message);
            }
        }
        if let Some((offset, start, stored)) = self.footer.filter(|&(_, _, crc)| crc != 0) {
            let from = if start == 0 { offset } else { start };
            let computed = file.crc_of(from, offset + RECORD_PREFIX + 16)?;
            if computed != stored {
                let message = format!("the summary section fails its CRC (stored {stored:#010x}, computed {computed:#010x})");
                self.collected.problem("crc", message);
            }
        }
        Ok(())
    }
}

/// The opcode and body of the next record inside a decompressed chunk.
fn next_record<'a>(c: &mut Cursor<'a>) -> Option<(u8, &'a [u8])> {
    let op = c.u8()?;
    let len = usize::try_from(c.u64()?).ok()?;
    Some((op, c.take(len)?))
}
