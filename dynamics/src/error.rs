//! The errors of the dynamics job, each a sentence that says what was wrong and where.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum DynError {
    #[error(transparent)]
    Store(#[from] mcrl_store::StoreError),
    #[error(transparent)]
    Train(#[from] mcrl_trainer::TrainError),
    #[error("the dynamics configuration is invalid: {0}")]
    Config(String),
    #[error("the input is invalid: {0}")]
    Input(String),
    #[error("the store at {root} has no usable data: {reason}")]
    NoData { root: String, reason: String },
    #[error("dynamics model `{model_id}` cannot be used: {reason}")]
    BadModel { model_id: String, reason: String },
    #[error("libtorch failed while {action}: {source}")]
    Torch {
        action: &'static str,
        #[source]
        source: tch::TchError,
    },
    #[error("training diverged at epoch {epoch}, step {step}: the {what} is {value}; stopped, the last good checkpoint is kept")]
    NonFinite {
        epoch: usize,
        step: u64,
        what: &'static str,
        value: f64,
    },
    #[error("cannot (de)serialise {what}: {source}")]
    Json {
        what: String,
        #[source]
        source: serde_json::Error,
    },
}

impl DynError {
    pub(crate) fn torch(action: &'static str) -> impl FnOnce(tch::TchError) -> Self {
        move |source| DynError::Torch { action, source }
    }

    pub(crate) fn json(what: impl Into<String>) -> impl FnOnce(serde_json::Error) -> Self {
        let what = what.into();
        move |source| DynError::Json { what, source }
    }
}
