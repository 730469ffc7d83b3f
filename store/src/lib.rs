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

mod catalog;
mod dynamics;
mod embeddings;
mod error;
mod fingerprint;
mod frames;
mod integrity;
mod layout;
mod models;
mod name;
mod publish;
mod read;
mod remote;
mod triplets;
mod url;
mod verify;
mod writer;

pub use catalog::{CatalogEntry, FileRecord, TopicStats};
pub use dynamics::{DynamicsDir, DynamicsFile, PredictionRow};
pub use embeddings::{
    migrate_legacy, null_vectors, read_embedding_files, EmbeddingRows, EmbeddingStamp,
    EmbeddingsWriter,
};
pub use error::StoreError;
pub use fingerprint::FileStamp;
pub use frames::LogFrames;
pub use integrity::{Problem, ProblemKind, PublishedFiles};
/// Paths relative to the store root (the keys under a bucket prefix).
pub use layout::rel;
pub use layout::{part_file_name, Store, TripletLog};
pub use models::{CheckpointFiles, ModelDir};
pub use name::{check_name, NameKind, PartitionName};
pub use publish::{clean_stale_staging, LogStaging, StagedDir};
pub use read::key_value_metadata;
pub use remote::{prepare_local, ObjectMeta, Remote, ALL_TABLES, STALE_STAGING_AGE};
pub use triplets::{
    read_image, read_triplet_ids, read_triplet_meta, read_triplet_meta_file, read_window,
    training_rows, write_triplets, TrainingRow, TripletFile, TripletMeta, WindowData,
};
pub use url::StoreUrl;
pub use verify::{quarantine, verify, Level, LogVerdict, QuarantineRecord, VerifyReport};
pub use writer::{write_file, ParquetSink, TableKind, WrittenFile};
