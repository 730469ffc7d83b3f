//! mcrl-dynamics: off-road dynamics prediction, the paper's Task 2 (MCRL4OR §4.2, §5.1 and the
//! appendix "Dynamics Prediction"; TartanDrive's setup; SPEC §8), as a job on the store.
//!
//! - [`authors`]: the MCRL4OR authors' sampling of a 6 s window (their `exp.py`), beside the
//!   paper's text.
//! - [`Dataset`]: samples cut from the 40 Hz `frames` table (history of state and action, future
//!   actions, future poses), never across an invalid frame or a log boundary.
//! - [`fit_kbm`]: the kinematic bicycle model fitted on the train logs by least squares.
//! - [`NetConfig`]: TartanDrive's GRU world model and Informer ([`Informer`]: Informer2020's,
//!   as the MCRL4OR authors configured it), optionally
//!   fed MCRL4OR's frozen locomotion encoder (`mcrl_trainer::StateEncoder`).
//! - [`train()`]: fit or train, checkpoint, predict the test split into
//!   `dynamics/model=<id>/predictions/`.
//! - [`evaluate`]: the paper's Table 2 from the stored predictions and the frames, with the
//!   "hold still" and "constant velocity" baselines.
//! - [`Predictor`]: a trained model for the API (`POST /v1/predict/trajectory`).

/// The authors' sampling of a window (their `data_preprocess`), for the parity test and the
/// protocol option that will use it.
pub mod authors;
mod baselines;
mod error;
mod eval;
mod features;
mod geometry;
mod informer;
mod kbm;
mod metrics;
mod model;
mod nets;
mod predictor;
mod sample;
mod train;

pub use error::DynError;
pub use eval::{evaluate, Report, METRICS_METADATA_KEY};
pub use geometry::{quat, quat_err2, wrap, yaw_of, Anchor, Pose};
pub use informer::{Activation, AttnKind, Informer, InformerConfig, KeySampler};
pub use kbm::{fit as fit_kbm, KbmFit, KbmParams};
/// The store types a caller of this crate needs (the API opens the store through these).
pub use mcrl_store::{DynamicsFile, Store};
pub use metrics::Metrics;
pub use model::{ModelFile, PredictorKind};
pub use nets::{DynamicsNet, NetConfig};
pub use predictor::{stored_window, Predictor, StoredWindow};
pub use sample::{Dataset, SampleInput, Window};
pub use train::{train, DynTrainConfig, DynTrainReport};
