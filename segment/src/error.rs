//! The errors of segmentation, each a sentence naming the file or model it is about.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum SegError {
    #[error("{0}")]
    Input(String),
    #[error("could not read {path}: {reason}")]
    Read { path: PathBuf, reason: String },
    #[error("could not write {path}: {reason}")]
    Write { path: PathBuf, reason: String },
    #[error("{path} is not an ORFD dataset: {reason}")]
    Layout { path: PathBuf, reason: String },
    #[error("segmentation model `{model_id}` does not exist in {dir} (train it with `mcrl segment train --model-id {model_id}`)")]
    NoModel { model_id: String, dir: PathBuf },
    #[error("libtorch failed while {what}: {source}")]
    Torch {
        what: &'static str,
        source: tch::TchError,
    },
    #[error(transparent)]
    Trainer(#[from] mcrl_trainer::TrainError),
    #[error(transparent)]
    Store(#[from] mcrl_store::StoreError),
}

impl SegError {
    pub fn read(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> SegError + '_ {
        move |e| SegError::Read {
            path: path.to_path_buf(),
            reason: e.to_string(),
        }
    }

    pub fn write(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> SegError + '_ {
        move |e| SegError::Write {
            path: path.to_path_buf(),
            reason: e.to_string(),
        }
    }

    pub fn torch(what: &'static str) -> impl FnOnce(tch::TchError) -> SegError {
        move |source| SegError::Torch { what, source }
    }
}
