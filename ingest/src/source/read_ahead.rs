//! What the MCAP and bag readers share: top-level records read ahead of the consumer while the
//! next few chunks decompress on the rayon pool, handed out in file order, and the loop that
//! turns them (and the records inside each chunk) into messages. A format supplies only how to
//! read its records ([`RecordFormat`]).

use std::collections::VecDeque;
use std::path::Path;

use super::bytes_reader::FieldReader;
use super::chunks::{lookahead_chunks, PendingChunk};
use super::{RawMessage, SourceError};

/// Upper bound on top-level records read ahead, so unchunked files do not buffer much.
const MAX_QUEUED_RECORDS: usize = 256;

/// One top-level item read ahead of the consumer; `R` is the format's record.
pub(crate) enum Queued<R> {
    Record {
        record: R,
        offset: u64,
    },
    Chunk {
        offset: u64,
        partial: bool,
        pending: PendingChunk,
    },
    /// The input ended early; the description ("is cut off inside …") is reported when reached.
    Truncated {
        offset: u64,
        description: String,
    },
    Error(SourceError),
}

struct CurrentChunk {
    offset: u64,
    records: FieldReader,
    /// Cut off by the end of the file: a short last record is expected, not corruption.
    partial: bool,
}

/// The queue of items read ahead, and the chunk being consumed.
pub(crate) struct ReadAhead<R> {
    queue: VecDeque<Queued<R>>,
    queued_chunks: usize,
    lookahead: usize,
    current_chunk: Option<CurrentChunk>,
    /// No more top-level records will be read (end of the data section, an error, a cut).
    pub input_done: bool,
    finished: bool,
}

impl<R> ReadAhead<R> {
    pub fn new() -> ReadAhead<R> {
        ReadAhead {
            queue: VecDeque::new(),
            queued_chunks: 0,
            lookahead: lookahead_chunks(),
            current_chunk: None,
            input_done: false,
            finished: false,
        }
    }

    /// Sets how many chunks may be decompressing ahead of the reader (at least 1).
    pub fn set_lookahead(&mut self, chunks: usize) {
        self.lookahead = chunks.max(1);
    }

    fn wants_more(&self) -> bool {
        !self.input_done
            && (self.queue.is_empty()
                || (self.queued_chunks < self.lookahead && self.queue.len() < MAX_QUEUED_RECORDS))
    }

    pub fn push(&mut self, item: Queued<R>) {
        if matches!(item, Queued::Chunk { .. }) {
            self.queued_chunks += 1;
        }
        if matches!(item, Queued::Error(_) | Queued::Truncated { .. }) {
            self.input_done = true;
        }
        self.queue.push_back(item);
    }

    /// Queues the readable start of a chunk that the end of the file cuts off (it goes before
    /// the `Truncated` item that the reader returns next); anything but a chunk is dropped,
    /// since the cut is reported anyway.
    pub fn push_salvaged(&mut self, item: Queued<R>) {
        if matches!(item, Queued::Chunk { .. }) {
            self.queued_chunks += 1;
            self.queue.push_back(item);
        }
    }

    fn fail(&mut self, error: SourceError) -> Option<Result<RawMessage, SourceError>> {
        self.finished = true;
        self.queue.clear();
        self.current_chunk = None;
        Some(Err(error))
    }
}

/// A log format as the shared loop sees it.
pub(crate) trait RecordFormat {
    type Record;
    /// How a record inside a decompressed chunk is malformed, completing "the record at byte N
    /// of the decompressed chunk …".
    const MALFORMED_CHUNK_RECORD: &'static str;

    fn read_ahead(&mut self) -> &mut ReadAhead<Self::Record>;
    /// Reads the next top-level record: None when it was skipped or the input ended cleanly.
    fn read_top_level(&mut self) -> Option<Queued<Self::Record>>;
    /// Splits the next record off a chunk's decompressed records; None when it is malformed.
    fn chunk_record(records: &mut FieldReader) -> Option<Self::Record>;
    /// Applies a definition record, or turns a message record into a [`RawMessage`].
    fn handle_record(
        &mut self,
        record: Self::Record,
        offset: u64,
    ) -> Option<Result<RawMessage, SourceError>>;
    fn path(&self) -> &Path;
    fn messages_yielded(&self) -> u64;
    fn warn(&mut self, warning: String);
    /// Called once after the last item (e.g. to warn about a missing index).
    fn at_end(&mut self) {}
}

/// The next message of `file`, in file order; after an error, None.
pub(crate) fn next_message<F: RecordFormat>(
    file: &mut F,
) -> Option<Result<RawMessage, SourceError>> {
    loop {
        if file.read_ahead().finished {
            return None;
        }
        if file.read_ahead().current_chunk.is_some() {
            match next_in_chunk(file) {
                Some(Err(error)) => return file.read_ahead().fail(error),
                Some(ok) => return Some(ok),
                None => continue,
            }
        }
        while file.read_ahead().wants_more() {
            if let Some(item) = file.read_top_level() {
                file.read_ahead().push(item);
            }
        }
        match file.read_ahead().queue.pop_front() {
            None => {
                file.read_ahead().finished = true;
                file.at_end();
                return None;
            }
            Some(Queued::Record { record, offset }) => match file.handle_record(record, offset) {
                Some(Err(error)) => return file.read_ahead().fail(error),
                Some(ok) => return Some(ok),
                None => continue,
            },
            Some(Queued::Chunk {
                offset,
                partial,
                pending,
            }) => {
                let ahead = file.read_ahead();
                ahead.queued_chunks = ahead.queued_chunks.saturating_sub(1);
                match pending.wait() {
                    Ok(records) => {
                        ahead.current_chunk = Some(CurrentChunk {
                            offset,
                            records: FieldReader::new(records),
                            partial,
                        })
                    }
                    Err(error) => return ahead.fail(error),
                }
            }
            Some(Queued::Truncated {
                offset,
                description,
            }) => {
                let warning = format!(
                    "{} {description} at byte offset {offset}; the recording was probably interrupted. \
                     Read {} messages before that point",
                    file.path().display(),
                    file.messages_yielded()
                );
                file.warn(warning);
            }
            Some(Queued::Error(error)) => return file.read_ahead().fail(error),
        }
    }
}

/// Next message from the current chunk; None when the chunk holds no more messages.
fn next_in_chunk<F: RecordFormat>(file: &mut F) -> Option<Result<RawMessage, SourceError>> {
    loop {
        let chunk = file.read_ahead().current_chunk.as_mut()?;
        if chunk.records.is_empty() {
            file.read_ahead().current_chunk = None;
            return None;
        }
        let (chunk_offset, partial) = (chunk.offset, chunk.partial);
        let inner_offset = chunk.records.position();
        let Some(record) = F::chunk_record(&mut chunk.records) else {
            file.read_ahead().current_chunk = None;
            if partial {
                return None;
            }
            return Some(Err(SourceError::Corrupt {
                path: file.path().to_path_buf(),
                offset: chunk_offset,
                reason: format!(
                    "the record at byte {inner_offset} of the decompressed chunk {}",
                    F::MALFORMED_CHUNK_RECORD
                ),
            }));
        };
        if let Some(result) = file.handle_record(record, chunk_offset) {
            return Some(result);
        }
    }
}
