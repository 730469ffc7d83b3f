//! The store's errors. Each names the path or URL it was working on.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{action} {path}: {source}")]
    Io {
        action: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot write Parquet file {path}: {source}")]
    Parquet {
        path: PathBuf,
        source: parquet::errors::ParquetError,
    },
    #[error("cannot read Parquet file {path}: {message}")]
    ReadParquet { path: PathBuf, message: String },
    #[error("Arrow error while {context}: {source}")]
    Arrow {
        context: String,
        source: arrow::error::ArrowError,
    },
    #[error("{action} {url}: {source}")]
    Remote {
        action: &'static str,
        url: String,
        // Boxed: object_store's error is large, and every Result of the ingest carries this type.
        source: Box<object_store::Error>,
    },
    #[error("triplet {triplet_id} in {path} is malformed: {reason}")]
    BadRow {
        path: PathBuf,
        triplet_id: String,
        reason: String,
    },
    #[error("{0}")]
    Invalid(String),
}

impl StoreError {
    pub fn io(
        action: &'static str,
        path: impl Into<PathBuf>,
    ) -> impl FnOnce(std::io::Error) -> Self {
        let path = path.into();
        move |source| StoreError::Io {
            action,
            path,
            source,
        }
    }
}
