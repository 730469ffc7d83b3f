//! The feature store: a Hive-partitioned Parquet tree under one root (SPEC §5).
//!
//! This crate knows where every table lives, writes Parquet the way the contract asks (zstd,
//! key-value metadata, row groups sized for image columns), publishes a log atomically through
//! a staging folder, keeps the catalog of ingested logs, and opens the tables for SQL with
//! DataFusion. The `remote` module mirrors such a tree to and from S3-compatible object
//! storage. It knows nothing of how logs are decoded or models trained.

pub mod catalog;
pub mod dynamics;
pub mod error;
pub mod frames;
pub mod layout;
pub mod publish;
pub mod remote;
pub mod sql;
pub mod url;
pub mod writer;

pub use catalog::CatalogEntry;
pub use dynamics::{CheckpointFiles, DynamicsDir, DynamicsFile, PredictionRow};
pub use error::StoreError;
pub use frames::LogFrames;
pub use layout::Store;
pub use publish::{LogStaging, StagedDir};
pub use remote::{prepare_local, Remote};
pub use url::StoreUrl;
pub use writer::{ParquetSink, TableKind};
