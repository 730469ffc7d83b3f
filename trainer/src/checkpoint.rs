//! The files of a model under `<store>/models/<id>/`:
//!
//! ```text
//! config.json                 {"model": ModelConfig, "train": TrainConfig}
//! ckpt/weights.safetensors    every variable of the model (incl. BatchNorm running stats)
//! ckpt/optimizer.safetensors  Adam moments m.<var>, v.<var>
//! ckpt/state.json             epochs done, global step, Adam step, per-epoch metrics
//! metrics.csv, metrics.json   one row per finished epoch
//! export/*.safetensors        PyTorch state dicts (see `model::export`)
//! ```
//!
//! The folder and file names are the store's ([`mcrl_store::ModelDir`],
//! [`mcrl_store::CheckpointFiles`]), and so is every write: a checkpoint is written to the
//! folder's staging place and published by the store (its files synced, the previous one
//! renamed aside first and removed after, with directory syncs), so a killed run leaves
//! either the old or the new one; the small files go through a synced rename.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Tensor};

use mcrl_store::{CheckpointFiles, ModelDir, Store};

use crate::error::TrainError;
use crate::model::{Mcrl, ModelConfig};

/// Metrics of one finished epoch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochMetrics {
    pub epoch: usize,
    pub steps: u64,
    pub samples: u64,
    pub loss_mean: f64,
    pub loss_last: f64,
    pub temperature: f64,
    pub lr: f64,
    pub grad_norm_mean: f64,
    pub seconds: f64,
    pub samples_per_s: f64,
    /// Seconds the training step waited for the loader.
    pub loader_wait_s: f64,
    /// The loss of every step (averaged over ranks), in order.
    #[serde(default)]
    pub losses: Vec<f64>,
}

/// `ckpt/state.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainerState {
    pub epochs_done: usize,
    pub global_step: u64,
    pub adam_step: i64,
    pub metrics: Vec<EpochMetrics>,
}

pub fn model_dir(store: &Path, model_id: &str) -> PathBuf {
    Store::at(store).model_dir(model_id)
}

/// The store's view of the model folder `dir` (`<store>/models/<id>`).
pub(crate) fn folder(dir: &Path) -> ModelDir {
    ModelDir::at(dir)
}

/// The live checkpoint folder, falling back to the one renamed aside by an interrupted swap.
pub fn find_checkpoint(dir: &Path) -> Option<PathBuf> {
    folder(dir).checkpoint().map(|c| c.dir().to_path_buf())
}

pub(crate) fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, TrainError> {
    Ok(ModelDir::read_json(path)?)
}

/// Every variable of `vs` as CPU tensors, sorted by name.
pub fn named_cpu(vs: &VarStore) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .map(|(k, t)| (k, t.detach().to_device(Device::Cpu)))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Writes the weights of `vs`, the moments of `opt` and `state` as the next checkpoint of
/// `folder` and publishes it through the store (synced, swapped in). The one way any model of
/// this workspace (contrastive or dynamics) saves a checkpoint.
pub fn save_checkpoint<S: Serialize>(
    folder: &ModelDir,
    vs: &VarStore,
    opt: &crate::optim::Adam,
    state: &S,
) -> Result<(), TrainError> {
    let staged = folder.begin_checkpoint()?;
    Tensor::write_safetensors(&named_cpu(vs), &staged.weights)
        .map_err(TrainError::torch("saving the weights"))?;
    opt.save(&staged.optimizer)?;
    let text = serde_json::to_string_pretty(state).map_err(|source| TrainError::Json {
        what: staged.state.display().to_string(),
        source,
    })?;
    std::fs::write(&staged.state, text).map_err(TrainError::io("write", &staged.state))?;
    Ok(folder.commit_checkpoint(staged)?)
}

/// Copies the saved weights into `vs` (every variable must be present).
pub(crate) fn load_weights(
    vs: &mut VarStore,
    ckpt: &Path,
    model_id: &str,
) -> Result<(), TrainError> {
    let path = CheckpointFiles::of(ckpt).weights;
    vs.load(&path).map_err(|e| TrainError::BadCheckpoint {
        model_id: model_id.to_string(),
        reason: format!("{} does not fit the model: {e}", path.display()),
    })
}

/// `config.json` of a model.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ModelFile {
    pub model: ModelConfig,
    pub train: serde_json::Value,
}

/// `models/<id>/config.json`, without the weights.
pub fn read_model_file(store: &Path, model_id: &str) -> Result<ModelFile, TrainError> {
    read_json(&folder(&model_dir(store, model_id)).config_file())
}

/// A trained model loaded for inference (eval mode, no gradients needed).
pub struct LoadedModel {
    pub vs: VarStore,
    pub model: Mcrl,
    pub config: ModelConfig,
    pub state: TrainerState,
}

/// Loads `models/<id>/` onto `device`.
pub fn load_model(store: &Path, model_id: &str, device: Device) -> Result<LoadedModel, TrainError> {
    let dir = model_dir(store, model_id);
    let ckpt = find_checkpoint(&dir).ok_or_else(|| TrainError::NoCheckpoint {
        model_id: model_id.to_string(),
        dir: dir.clone(),
    })?;
    let file: ModelFile = read_json(&folder(&dir).config_file())?;
    let state: TrainerState = read_json(&CheckpointFiles::of(&ckpt).state)?;
    let mut vs = VarStore::new(device);
    let model = Mcrl::new(&vs.root(), &file.model);
    load_weights(&mut vs, &ckpt, model_id)?;
    Ok(LoadedModel {
        vs,
        model,
        config: file.model,
        state,
    })
}
