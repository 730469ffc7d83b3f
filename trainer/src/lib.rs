//! mcrl-trainer: MCRL4OR contrastive pretraining with tch (libtorch) on the store's triplet
//! shards (SPEC §5–7).
//!
//! - [`train`]: stream `triplets/split=…` shards, pretrain the vision (Swin), state and action
//!   encoders with symmetric InfoNCE, checkpoint every epoch under `models/<id>/`, export the
//!   encoders as safetensors, and (by default) write the embeddings.
//! - [`embed`]: write `embeddings/model=<id>/` for every triplet, atomically.
//! - [`eval_retrieval`]: rank-1/5/10/50 retrieval in both directions from the stored
//!   embeddings, with the random and "mask a" baselines (paper Table 1).
//! - [`QueryEncoder`]: the API's query path.
//! - [`StateEncoder`]: the frozen locomotion encoder of a trained model, for downstream tasks.
//!
//! Nothing here needs a GPU; `device = "auto"` uses CUDA when the build and machine have it.

pub mod checkpoint;
pub mod data;
pub mod embed;
pub mod error;
pub mod eval;
pub mod model;
pub mod optim;
pub mod query;
pub mod state_encoder;
pub mod synthetic;
pub mod train;

pub use checkpoint::{EpochMetrics, TrainerState};
pub use embed::{embed, read_embeddings, EmbedReport, StoredEmbeddings};
pub use error::TrainError;
pub use eval::{eval_retrieval, RetrievalReport};
pub use model::{FusionKind, ModelConfig, SensorEncoderKind, VisionPreset};
pub use query::QueryEncoder;
pub use state_encoder::StateEncoder;
pub use train::{parse_device, train, TrainConfig, TrainReport};
