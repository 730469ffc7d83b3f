//! mcrl-trainer: MCRL4OR contrastive pretraining with tch (libtorch) on the store's triplet
//! shards (SPEC §5–7). Every path and Parquet file goes through `mcrl-store`.
//!
//! - [`train`]: stream `triplets/split=…` shards, pretrain the vision (Swin), state and action
//!   encoders with symmetric InfoNCE in the paper's or the authors' architecture ([`Arch`]),
//!   checkpoint every epoch under `models/<id>/`, export the encoders as safetensors and
//!   PyTorch state dicts, and (by default) write the embeddings.
//!   `--objective simclr` pretrains the state encoder alone instead ([`simclr`], the
//!   appendix's single-modal baseline).
//! - [`embed`]: embed the logs whose embeddings are missing or stale, one log at a time, each
//!   published atomically by the store (per-log layout, SPEC §5).
//! - [`eval_retrieval`]: rank-1/5/10/50 retrieval in both directions from the stored
//!   embeddings, with the random and "mask a" baselines (paper Table 1).
//! - [`QueryEncoder`]: the API's query path.
//! - [`StateEncoder`]: the frozen locomotion encoder of a trained model, for downstream tasks.
//!
//! - `dist`: data-parallel training on libtorch's c10d (SPEC §10), `--nproc-per-node`.
//!
//! Nothing here needs a GPU; `device = "auto"` uses CUDA when the build and machine have it.

pub mod absent;
pub mod checkpoint;
pub mod data;
mod dist;
pub mod embed;
pub mod error;
pub mod eval;
pub mod memory;
pub mod model;
pub mod optim;
pub mod query;
pub mod selection;
pub mod simclr;
pub mod state_encoder;
pub mod synthetic;
pub mod train;

pub use checkpoint::{EpochMetrics, TrainerState};
pub use dist::{launch, nccl_built, Backend, DataParallel, Negatives, ProcessGroup, RankEnv};
pub use embed::{embed, embed_with, read_embeddings, EmbedOptions, EmbedReport, StoredEmbeddings};
pub use error::TrainError;
pub use eval::{eval_retrieval, RetrievalReport};
pub use model::{Arch, ModelConfig, Objective, VisionPreset};
pub use query::QueryEncoder;
pub use simclr::SimclrLoss;
pub use state_encoder::StateEncoder;
pub use train::{parse_device, rank_device_spec, train, Shuffle, TrainConfig, TrainReport};
