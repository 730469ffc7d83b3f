//! Chunk decompression (zstd, LZ4 frame, bzip2, none) with CRC checking, run on the rayon pool so
//! that the next few chunks decompress while the caller works through the current one. The
//! readers keep the pending chunks in file order, so message order is preserved.

use std::io::Read;
use std::path::Path;
use std::sync::Arc;

use bytes::Bytes;

use super::buffers::CHUNKS;
use super::SourceError;
use crate::background::Background;

/// A chunk compression scheme.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Compression {
    None,
    Zstd,
    /// LZ4 frame format: MCAP `lz4` and ROS bag `lz4` (roslz4 writes standard frames).
    Lz4Frame,
    Bz2,
}

impl Compression {
    pub fn name(self) -> &'static str {
        match self {
            Compression::None => "none",
            Compression::Zstd => "zstd",
            Compression::Lz4Frame => "lz4",
            Compression::Bz2 => "bz2",
        }
    }
}

/// One compressed chunk to decompress and check.
pub(crate) struct ChunkJob {
    pub path: Arc<Path>,
    /// File offset of the chunk record, for error messages.
    pub offset: u64,
    pub compression: Compression,
    pub compressed: Bytes,
    /// Size the header promises, checked after decompression.
    pub uncompressed_size: u64,
    /// CRC32 of the decompressed bytes; None (MCAP CRC 0, or bags) means "not computed".
    pub crc: Option<u32>,
    /// The file was cut inside this chunk: decompress what is there and skip the checks.
    pub partial: bool,
}

/// Largest record (chunk, message, ...) read into memory. Real chunks are a few MB; a larger
/// length is a corrupt length field, and reading it would exhaust memory on a many-GB file.
pub(crate) const MAX_RECORD_LEN: u64 = 1 << 30;

/// Most bytes reserved up front for one chunk; larger chunks grow as they decompress, so a
/// corrupt size field cannot reserve gigabytes.
const MAX_UPFRONT_RESERVATION: u64 = 64 << 20;

pub(crate) fn decompress(job: &ChunkJob) -> Result<Bytes, SourceError> {
    let decompress_error = |reason: String| SourceError::Decompress {
        path: job.path.to_path_buf(),
        offset: job.offset,
        compression: job.compression.name().to_string(),
        reason,
    };
    if job.uncompressed_size == 0 && job.compressed.is_empty() {
        // An empty chunk (a recorder killed before it rewrote the chunk header) holds nothing.
        return Ok(Bytes::new());
    }
    let data = match job.compression {
        Compression::None => job.compressed.clone(),
        // The fast path; anything unusual takes the streaming path below, which also says
        // precisely what is wrong.
        Compression::Zstd if !job.partial && job.uncompressed_size <= MAX_UPFRONT_RESERVATION => {
            match zstd_whole(job) {
                Some(output) => CHUNKS.shared(output),
                None => stream_decompress(job)?,
            }
        }
        _ => stream_decompress(job)?,
    };
    if job.partial {
        return Ok(data);
    }
    let actual = data.len() as u64;
    if actual > job.uncompressed_size {
        return Err(decompress_error(format!(
            "it decompresses to more than the {} bytes its header promises",
            job.uncompressed_size
        )));
    }
    if actual < job.uncompressed_size {
        return Err(decompress_error(format!(
            "it decompresses to {actual} bytes but its header promises {}",
            job.uncompressed_size
        )));
    }
    if let Some(stored) = job.crc {
        let computed = crc32fast::hash(&data);
        if computed != stored {
            return Err(SourceError::ChunkCrc {
                path: job.path.to_path_buf(),
                offset: job.offset,
                stored,
                computed,
            });
        }
    }
    Ok(data)
}

/// Decompresses through a `Read` stream, reading one byte more than promised so that an
/// over-long stream is noticed; a partial chunk keeps what decoded before the cut.
fn stream_decompress(job: &ChunkJob) -> Result<Bytes, SourceError> {
    let decompress_error = |reason: String| SourceError::Decompress {
        path: job.path.to_path_buf(),
        offset: job.offset,
        compression: job.compression.name().to_string(),
        reason,
    };
    let data = match job.compression {
        Compression::None => job.compressed.clone(),
        compressed_kind => {
            let input: &[u8] = &job.compressed;
            let mut decoder: Box<dyn Read + '_> = match compressed_kind {
                Compression::Zstd => Box::new(
                    zstd::stream::read::Decoder::new(input)
                        .map_err(|e| decompress_error(e.to_string()))?,
                ),
                Compression::Lz4Frame => Box::new(lz4_flex::frame::FrameDecoder::new(input)),
                Compression::Bz2 => Box::new(bzip2::read::BzDecoder::new(input)),
                Compression::None => Box::new(input),
            };
            // Read one byte more than promised so an over-long stream is noticed.
            let mut output =
                CHUNKS.take(job.uncompressed_size.min(MAX_UPFRONT_RESERVATION) as usize);
            let outcome = decoder
                .by_ref()
                .take(job.uncompressed_size.saturating_add(1))
                .read_to_end(&mut output);
            match outcome {
                Ok(_) => {}
                // A cut-off stream ends in an error; what decoded before it is still good.
                Err(_) if job.partial => {}
                Err(e) => return Err(decompress_error(e.to_string())),
            }
            CHUNKS.shared(output)
        }
    };
    Ok(data)
}

thread_local! {
    /// One zstd context per thread, reused for every chunk (creating one per chunk was 6 % of
    /// an ingest's profile, with its allocations).
    static ZSTD: std::cell::RefCell<Option<zstd::bulk::Decompressor<'static>>> =
        const { std::cell::RefCell::new(None) };
}

/// Decompresses a whole zstd chunk in one call into a buffer of exactly the promised size; a
/// stream that needs more room is "longer than its header promises".
/// None when it fails for any reason (the caller retries on the streaming path).
fn zstd_whole(job: &ChunkJob) -> Option<Vec<u8>> {
    ZSTD.with(|cell| {
        let mut cell = cell.borrow_mut();
        let decompressor = match &mut *cell {
            Some(d) => d,
            None => cell.insert(zstd::bulk::Decompressor::new().ok()?),
        };
        // Room for one byte beyond the promise, so that an over-long stream is noticed rather
        // than cut to fit.
        let mut output = CHUNKS.take(job.uncompressed_size as usize + 1);
        decompressor
            .decompress_to_buffer(&job.compressed[..], &mut output)
            .ok()?;
        Some(output)
    })
}

/// A chunk queued for decompression on the pool (see [`Background`] for why the reader runs
/// it itself when no pool thread has started it).
pub(crate) struct PendingChunk {
    task: Background<Result<Bytes, SourceError>>,
    path: Arc<Path>,
    offset: u64,
}

impl PendingChunk {
    /// Starts decompressing in the background.
    pub fn spawn(job: ChunkJob) -> PendingChunk {
        let path = Arc::clone(&job.path);
        let offset = job.offset;
        PendingChunk {
            task: Background::spawn(move || decompress(&job)),
            path,
            offset,
        }
    }

    /// The decompressed bytes: decompresses here if no pool thread has started yet, else waits.
    pub fn wait(self) -> Result<Bytes, SourceError> {
        let (path, offset) = (self.path, self.offset);
        self.task.wait().unwrap_or_else(|panic| {
            Err(SourceError::Decompress {
                path: path.to_path_buf(),
                offset,
                compression: "?".to_string(),
                reason: format!("the decompression task failed: {panic}"),
            })
        })
    }
}

/// How many chunks to decompress ahead of the one being read.
pub(crate) fn lookahead_chunks() -> usize {
    (2 * rayon::current_num_threads()).clamp(2, 16)
}
