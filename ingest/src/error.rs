//! Why a log could not be ingested. Every error names the file, and the topic and byte offset
//! where they apply, so a user can find the bad spot with any MCAP or bag tool.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error(transparent)]
    Source(Box<crate::source::SourceError>),
    #[error("{}: topic {topic} (type {type_name}): {source}", path.display())]
    Schema {
        path: PathBuf,
        topic: String,
        type_name: String,
        source: Box<crate::ros::DecodeError>,
    },
    #[error("{}: topic {topic}, message at byte offset {offset}: {source}", path.display())]
    Decode {
        path: PathBuf,
        topic: String,
        offset: u64,
        source: Box<crate::ros::DecodeError>,
    },
    #[error("{}: topic {topic}, message at byte offset {offset}: {source} (use --lenient to drop such samples instead)", path.display())]
    BadSample {
        path: PathBuf,
        topic: String,
        offset: u64,
        source: crate::sync::SampleError,
    },
    #[error("{}: no message on {wanted} for channel {channel}; topics present in the file: {present}", path.display())]
    MissingTopic {
        path: PathBuf,
        channel: String,
        wanted: String,
        present: String,
    },
    #[error("{}: the log covers {seconds:.2} s of synchronised data, shorter than one {window_s:.1} s window", path.display())]
    TooShort {
        path: PathBuf,
        seconds: f64,
        window_s: f64,
    },
    #[error("{}: camera topic {topic}, message at byte offset {offset}: {reason}", path.display())]
    Camera {
        path: PathBuf,
        topic: String,
        offset: u64,
        reason: String,
    },
    #[error("{}: {source}", path.display())]
    Store {
        path: PathBuf,
        source: mcrl_store::StoreError,
    },
    #[error("{}: {context}: {source}", path.display())]
    Arrow {
        path: PathBuf,
        context: &'static str,
        source: arrow::error::ArrowError,
    },
    #[error("{}: cannot read: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: ingest panicked (a bug in mcrl; please report it): {message}", path.display())]
    Panic { path: PathBuf, message: String },
}

impl From<crate::source::SourceError> for IngestError {
    fn from(e: crate::source::SourceError) -> Self {
        IngestError::Source(Box::new(e))
    }
}
