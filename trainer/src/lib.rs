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

mod absent;
mod checkpoint;
mod data;
mod dist;
mod embed;
mod error;
mod eval;
mod memory;
mod model;
mod optim;
mod query;
mod selection;
mod simclr;
mod state_encoder;
/// Synthetic stores for tests, examples and benchmarks (the `fixtures` feature).
#[cfg(feature = "fixtures")]
pub mod synthetic;
mod train;

pub use absent::{check_absent_channels, FillAbsent};
pub use checkpoint::{
    find_checkpoint, load_model, model_dir, named_cpu, read_model_file, save_checkpoint,
    EpochMetrics, LoadedModel, ModelFile, TrainerState,
};
pub use data::{read_triplets, triplet_files, Batch, Loader, LoaderConfig, Share};
pub use dist::{launch, nccl_built, Backend, DataParallel, Negatives, ProcessGroup, RankEnv};
pub use embed::{embed, embed_with, read_embeddings, EmbedOptions, EmbedReport, StoredEmbeddings};
pub use error::TrainError;
pub use eval::{eval_retrieval, RetrievalReport};
pub use memory::keep_freed_tensor_memory;
/// The Swin backbone by stages, and torchvision ImageNet weights for it (segmentation).
pub use model::swin::{load_torchvision, swin_stages};
/// The model's building blocks, for the PyTorch parity tests (the `fixtures` feature).
#[cfg(feature = "fixtures")]
pub use model::{export, sensor, swin};
pub use model::{info_nce, Arch, Mcrl, ModelConfig, Objective, SwinConfig, VisionPreset};
pub use optim::Adam;
pub use query::QueryEncoder;
pub use simclr::{SimclrLoss, AUTHORS_NOISE_VAR};
pub use state_encoder::StateEncoder;
pub use train::{parse_device, rank_device_spec, train, Shuffle, TrainConfig, TrainReport};
