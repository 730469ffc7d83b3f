//! The feature store: a Hive-partitioned Parquet tree under one root (SPEC §5).
//!
//! This crate is the only one that knows where every table lives: it writes Parquet the way
//! the contract asks (zstd, key-value metadata, row groups sized for image columns), publishes
//! folders atomically through a staging area, keeps the catalog of ingested logs, and reads the
//! tables back with typed readers (triplets for the trainer and the server, embeddings per log,
//! model folders). The `remote` module mirrors such a tree to and from S3-compatible object
//! storage. It knows nothing of how logs are decoded or models trained, and nothing of SQL:
//! `mcrl-sql` registers these tables with DataFusion, so that ingest does not build or link a
//! query engine.

pub mod catalog;
pub mod dynamics;
pub mod embeddings;
pub mod error;
pub mod fingerprint;
pub mod frames;
pub mod integrity;
pub mod layout;
pub mod models;
pub mod name;
pub mod publish;
pub mod read;
pub mod remote;
pub mod triplets;
pub mod url;
pub mod verify;
pub mod writer;

pub use catalog::{CatalogEntry, FileRecord};
pub use dynamics::{DynamicsDir, DynamicsFile, PredictionRow};
pub use embeddings::{EmbeddingRows, EmbeddingStamp, EmbeddingsWriter};
pub use error::StoreError;
pub use frames::LogFrames;
pub use integrity::{Problem, ProblemKind, PublishedFiles};
pub use layout::{Store, TripletLog};
pub use models::{CheckpointFiles, ModelDir};
pub use name::{check_name, NameKind, PartitionName};
pub use publish::{LogStaging, StagedDir};
pub use remote::{prepare_local, Remote};
pub use triplets::{TrainingRow, TripletFile, TripletMeta};
pub use url::StoreUrl;
pub use writer::{ParquetSink, TableKind, WrittenFile};
