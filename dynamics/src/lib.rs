//! mcrl-dynamics: off-road dynamics prediction, the paper's Task 2 (MCRL4OR §4.2, §5.1 and the
//! appendix "Dynamics Prediction"; TartanDrive's setup; SPEC §8), as a job on the store.
//!
//! - [`authors`]: the MCRL4OR authors' sampling of a 6 s window (their `exp.py`), beside the
//!   paper's text.
//! - [`sample`]: samples cut from the 40 Hz `frames` table (history of state and action, future
//!   actions, future poses), never across an invalid frame or a log boundary.
//! - [`kbm`]: the kinematic bicycle model fitted on the train logs by least squares.
//! - [`nets`]: TartanDrive's GRU world model and Informer ([`informer`]: Informer2020's, as the
//!   MCRL4OR authors configured it), optionally
//!   fed MCRL4OR's frozen locomotion encoder (`mcrl_trainer::StateEncoder`).
//! - [`train()`]: fit or train, checkpoint, predict the test split into
//!   `dynamics/model=<id>/predictions/`.
//! - [`evaluate`]: the paper's Table 2 from the stored predictions and the frames, with the
//!   "hold still" and "constant velocity" baselines.
//! - [`Predictor`]: a trained model for the API (`POST /v1/predict/trajectory`).

pub mod authors;
pub mod baselines;
pub mod error;
pub mod eval;
pub mod features;
pub mod geometry;
pub mod informer;
pub mod kbm;
pub mod metrics;
pub mod model;
pub mod nets;
pub mod predictor;
pub mod sample;
pub mod train;

pub use error::DynError;
pub use eval::{evaluate, Report};
pub use geometry::Pose;
/// The store types a caller of this crate needs (the API opens the store through these).
pub use mcrl_store::{DynamicsFile, Store};
pub use metrics::Metrics;
pub use model::{ModelFile, PredictorKind};
pub use predictor::{stored_window, Predictor, StoredWindow};
pub use sample::{SampleInput, Window};
pub use train::{train, DynTrainConfig, DynTrainReport};
