//! The trainer's errors, each one a sentence that says what went wrong and where.

use std::path::PathBuf;

use thiserror::Error;

#[derive(Debug, Error)]
pub enum TrainError {
    #[error("cannot {action} {path}: {source}")]
    Io {
        action: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the store at {root} has no triplet shards for split(s) {splits:?}; ingest logs into it first (`mcrl ingest LOGS --store {root}`)")]
    NoTriplets { root: PathBuf, splits: Vec<String> },
    #[error("cannot read Parquet file {path}: {reason}")]
    Parquet { path: PathBuf, reason: String },
    #[error("triplet {triplet_id} in {path} is malformed: {reason}")]
    BadTriplet {
        path: PathBuf,
        triplet_id: String,
        reason: String,
    },
    #[error("libtorch failed while {action}: {source}")]
    Torch {
        action: &'static str,
        #[source]
        source: tch::TchError,
    },
    #[error("device `{0}` is not one of auto, cpu, cuda or cuda:N (or CUDA is not available in this build)")]
    Device(String),
    #[error("the training configuration is invalid: {0}")]
    Config(String),
    #[error("cannot load pretrained Swin weights from {path}: {reason}")]
    Pretrained { path: PathBuf, reason: String },
    #[error("training diverged at epoch {epoch}, step {step}: the {what} is {value}; stopped, and the last good checkpoint (epoch {last_good:?}) is kept")]
    NonFinite {
        epoch: usize,
        step: u64,
        what: &'static str,
        value: f64,
        last_good: Option<usize>,
    },
    #[error("rank {rank} of {world}: {reason}")]
    Distributed {
        rank: usize,
        world: usize,
        reason: String,
    },
    #[error("model `{model_id}` has no checkpoint under {dir}: train it first")]
    NoCheckpoint { model_id: String, dir: PathBuf },
    #[error("model `{model_id}`'s checkpoint is unusable: {reason}")]
    BadCheckpoint { model_id: String, reason: String },
    #[error("model `{model_id}` was pretrained with --objective simclr: it has a locomotion encoder only (no trained scene encoder), so it has no embeddings to write; use it as a frozen state encoder (`mcrl dynamics train --encoder {model_id}`)")]
    LocomotionOnly { model_id: String },
    #[error("cannot resume model `{model_id}`: {reason}")]
    Resume { model_id: String, reason: String },
    #[error("model `{model_id}` has no embeddings for {missing} of the {total} {split} triplets (first: {first}); run `mcrl embed --model-id {model_id}`")]
    MissingEmbeddings {
        model_id: String,
        split: String,
        missing: usize,
        total: usize,
        first: String,
    },
    #[error("input is malformed: {0}")]
    Input(String),
    #[error("the data loader stopped unexpectedly")]
    LoaderGone,
    #[error(transparent)]
    Store(mcrl_store::StoreError),
    #[error("cannot (de)serialise {what}: {source}")]
    Json {
        what: String,
        #[source]
        source: serde_json::Error,
    },
}

impl From<mcrl_store::StoreError> for TrainError {
    /// The store's read errors keep their own variants (the loader matches on them).
    fn from(e: mcrl_store::StoreError) -> Self {
        match e {
            mcrl_store::StoreError::BadRow {
                path,
                triplet_id,
                reason,
            } => TrainError::BadTriplet {
                path,
                triplet_id,
                reason,
            },
            mcrl_store::StoreError::ReadParquet { path, message } => TrainError::Parquet {
                path,
                reason: message,
            },
            other => TrainError::Store(other),
        }
    }
}

impl TrainError {
    pub(crate) fn io(
        action: &'static str,
        path: impl Into<PathBuf>,
    ) -> impl FnOnce(std::io::Error) -> Self {
        let path = path.into();
        move |source| TrainError::Io {
            action,
            path,
            source,
        }
    }

    pub(crate) fn torch(action: &'static str) -> impl FnOnce(tch::TchError) -> Self {
        move |source| TrainError::Torch { action, source }
    }
}
