//! Streaming readers for driving logs: MCAP files and ROS 1 bag v2.0 files, behind one
//! [`MessageSource`] trait that yields raw (still serialized) messages in file order.
//!
//! Readers never load a whole file: they read record by record from a buffered reader and hold
//! at most a bounded number of chunks at a time, decompressing the next few in parallel on the
//! rayon pool while the caller consumes the current one. Truncated files (a recorder killed
//! mid-write) yield every message before the cut and then record a warning instead of failing.

mod bag;
mod buffers;
mod bytes_reader;
pub(crate) mod chunks;
mod mcap;
mod read_ahead;

#[cfg(test)]
mod tests;

use std::fmt;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub use bag::BagSource;
pub use mcap::McapSource;

/// Frees the chunk buffers kept for reuse (see `buffers.rs`); the end of a batch calls it.
pub(crate) fn release_idle_buffers() {
    buffers::CHUNKS.release_idle();
}

/// How a message's bytes are serialized.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MessageEncoding {
    /// ROS 1 wire format (bags, and MCAP channels with message encoding `ros1`).
    Ros1,
    /// OMG CDR as used by ROS 2 (MCAP channels with message encoding `cdr`).
    Cdr,
}

/// A message definition as carried in the file.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct SchemaDef {
    /// Type name, e.g. `sensor_msgs/Imu` or `sensor_msgs/msg/Imu`.
    pub name: String,
    /// `ros1msg` or `ros2msg` (other MCAP schema encodings are passed through as written).
    pub encoding: String,
    /// The full definition text with its `MSG:` dependency sections.
    pub text: String,
}

/// One serialized message and where it came from.
#[derive(Debug, Clone)]
pub struct RawMessage {
    pub topic: Arc<str>,
    pub log_time_ns: u64,
    pub encoding: MessageEncoding,
    pub schema: Arc<SchemaDef>,
    /// The serialized message; a zero-copy slice of its decompressed chunk where possible.
    pub data: bytes::Bytes,
    /// Byte offset in the file of the message record, or of the chunk that holds it.
    pub offset: u64,
}

/// A topic in the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicInfo {
    pub topic: String,
    pub type_name: String,
    /// Known only from a summary/index section; None when counted from what was read so far.
    pub message_count: Option<u64>,
}

/// A reader of raw messages in file order.
pub trait MessageSource: Send {
    /// Next message in file order; None at the end. A truncated file yields its messages up to
    /// the cut and then records a warning (naming the byte offset) instead of an error. After an
    /// error the source is finished and returns None.
    fn next_message(&mut self) -> Option<Result<RawMessage, SourceError>>;
    /// Topics from the summary/index when the file has one, else the topics seen so far.
    fn topics(&self) -> Vec<TopicInfo>;
    /// Bytes consumed from the file so far, for progress bars.
    fn bytes_read(&self) -> u64;
    /// Warnings recorded since the last call (truncation, skipped channels, ...).
    fn take_warnings(&mut self) -> Vec<String>;
    /// BLAKE3 of the whole file (hex): every byte the reader read went through the hash, so
    /// this reads only what is left after the messages (the summary section, usually).
    fn content_hash(&mut self) -> Result<String, SourceError>;
}

/// A log file read through BLAKE3: the content hash comes with the one read that decodes it,
/// instead of a second pass over the file. Readers must read (not seek) past what they skip.
pub(crate) struct HashingFile {
    file: std::fs::File,
    hasher: blake3::Hasher,
}

impl HashingFile {
    pub fn new(file: std::fs::File) -> HashingFile {
        HashingFile {
            file,
            hasher: blake3::Hasher::new(),
        }
    }

    /// Reads the file to its end (hashing the rest) and returns the hash of everything read.
    pub fn finish_hash(&mut self, path: &Path) -> Result<String, SourceError> {
        std::io::copy(self, &mut std::io::sink()).map_err(|source| SourceError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(self.hasher.finalize().to_hex().to_string())
    }
}

impl Read for HashingFile {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.file.read(buf)?;
        self.hasher.update(&buf[..n]);
        Ok(n)
    }
}

/// Reads the rest of a buffered log file (hashing it) and returns the hash of the whole file.
/// The bytes still in the buffer were hashed when they were read.
pub(crate) fn finish_hash(
    reader: &mut std::io::BufReader<HashingFile>,
    path: &Path,
) -> Result<String, SourceError> {
    reader.get_mut().finish_hash(path)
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

/// The container format of a log file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogFormat {
    Mcap,
    Bag,
}

/// Everything that can go wrong reading a log file.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("could not read {}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{} is neither an MCAP file nor a ROS 1 bag v2.0 (it starts with {magic})", path.display())]
    UnknownFormat { path: PathBuf, magic: String },
    #[error("{} is corrupt at byte offset {offset}: {reason}", path.display())]
    Corrupt {
        path: PathBuf,
        offset: u64,
        reason: String,
    },
    #[error(
        "{}: the chunk at byte offset {offset} uses compression {compression:?}, which is not supported \
         (supported: {supported})",
        path.display()
    )]
    UnknownCompression {
        path: PathBuf,
        offset: u64,
        compression: String,
        supported: &'static str,
    },
    #[error(
        "{}: the chunk at byte offset {offset} fails its CRC check (stored {stored:#010x}, computed {computed:#010x})",
        path.display()
    )]
    ChunkCrc {
        path: PathBuf,
        offset: u64,
        stored: u32,
        computed: u32,
    },
    #[error("{}: the {compression} chunk at byte offset {offset} does not decompress: {reason}", path.display())]
    Decompress {
        path: PathBuf,
        offset: u64,
        compression: String,
        reason: String,
    },
    #[error(
        "{}: the message at byte offset {offset} refers to {what} {id}, which no earlier record defines",
        path.display()
    )]
    UnknownReference {
        path: PathBuf,
        offset: u64,
        what: &'static str,
        id: u32,
    },
}

/// A short printable rendering of the first bytes, for "unknown format" errors.
struct MagicPreview<'a>(&'a [u8]);

impl fmt::Display for MagicPreview<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:?}", String::from_utf8_lossy(self.0))
    }
}

pub(crate) const MCAP_MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
pub(crate) const BAG_MAGIC: &[u8; 13] = b"#ROSBAG V2.0\n";

/// Tells MCAP from bag by the magic bytes (the extension is not trusted).
pub fn file_kind(path: &Path) -> Result<LogFormat, SourceError> {
    let io_error = |source| SourceError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut file = std::fs::File::open(path).map_err(io_error)?;
    let mut start = Vec::with_capacity(BAG_MAGIC.len());
    file.by_ref()
        .take(BAG_MAGIC.len() as u64)
        .read_to_end(&mut start)
        .map_err(io_error)?;
    if start.starts_with(MCAP_MAGIC) {
        Ok(LogFormat::Mcap)
    } else if start.starts_with(BAG_MAGIC) {
        Ok(LogFormat::Bag)
    } else {
        Err(SourceError::UnknownFormat {
            path: path.to_path_buf(),
            magic: MagicPreview(&start).to_string(),
        })
    }
}

/// Opens a log file for streaming, choosing the reader by its magic bytes.
pub fn open(path: &Path) -> Result<Box<dyn MessageSource>, SourceError> {
    Ok(match file_kind(path)? {
        LogFormat::Mcap => Box::new(McapSource::open(path)?),
        LogFormat::Bag => Box::new(BagSource::open(path)?),
    })
}
