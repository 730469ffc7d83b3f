//! `models/<id>/export/`: the trained model as PyTorch state dicts (safetensors).
//!
//! - `clip4or.safetensors` (`--arch reference`): the authors' `CLIP4OR` state dict, every key
//!   with their name, shape and dtype, BatchNorm `num_batches_tracked` and Swin
//!   `relative_position_index` buffers included, so that
//!   `CLIP4OR(imagenet_pretrained=False).load_state_dict(sd, strict=True)` accepts it.
//! - `mcrl4or_paper.safetensors` (`--arch paper`): the same for the paper architecture, as
//!   `tests/parity/models.py::Paper` names it.
//! - `vision_encoder.safetensors`: the Swin backbone with torchvision's `swin_t` names
//!   (`features.*`, `norm.*`, index buffers) and the vision head as `head.*` (reference:
//!   `swin_t(num_classes=128).load_state_dict(sd)` takes it whole);
//!   `state_encoder.safetensors`, `action_encoder.safetensors` (names below the encoder), and
//!   `heads.safetensors` (projectors, fusion, `logit_scale`, full names).

use std::path::PathBuf;

use tch::nn::VarStore;
use tch::{Kind, Tensor};

use super::{swin, Arch, ModelConfig};
use mcrl_store::ModelDir;

use crate::checkpoint::named_cpu;
use crate::error::TrainError;

/// File name of the whole-model state dict of an architecture.
pub fn state_dict_file(arch: Arch) -> &'static str {
    match arch {
        Arch::Reference => "clip4or.safetensors",
        Arch::Paper => "mcrl4or_paper.safetensors",
    }
}

/// The model's variables plus the buffers PyTorch keeps in its state dict: Swin's
/// `relative_position_index` per block and BatchNorm's `num_batches_tracked` (set to
/// `batches_tracked`, the number of training forwards), sorted by name, on the CPU.
pub fn state_dict(
    vs: &VarStore,
    config: &ModelConfig,
    batches_tracked: i64,
) -> Vec<(String, Tensor)> {
    let mut out = named_cpu(vs);
    let mut extra = Vec::new();
    let index = swin::relative_position_index(config.vision.window_size, tch::Device::Cpu);
    for (name, _) in &out {
        if let Some(block) = name.strip_suffix(".attn.relative_position_bias_table") {
            extra.push((
                format!("{block}.attn.relative_position_index"),
                index.shallow_clone(),
            ));
        }
        if let Some(bn) = name.strip_suffix(".running_mean") {
            extra.push((
                format!("{bn}.num_batches_tracked"),
                Tensor::from(batches_tracked).to_kind(Kind::Int64),
            ));
        }
    }
    out.extend(extra);
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// Writes every file of the module doc into `<model dir>/export/`.
pub fn export(
    folder: &ModelDir,
    vs: &VarStore,
    config: &ModelConfig,
    batches_tracked: i64,
) -> Result<PathBuf, TrainError> {
    let out = folder.export_dir();
    std::fs::create_dir_all(&out).map_err(TrainError::io("create", &out))?;
    let all = state_dict(vs, config, batches_tracked);
    let write = |file: &str, tensors: &[(String, Tensor)]| {
        Tensor::write_safetensors(tensors, out.join(file))
            .map_err(TrainError::torch("exporting the model"))
    };
    write(state_dict_file(config.arch), &all)?;

    let backbone = format!("{}.", config.arch.backbone_prefix());
    let head = match config.arch {
        Arch::Paper => "vision.head.",
        Arch::Reference => "vision_encoder.1.",
    };
    let (mut vision, mut state, mut action, mut heads) = (vec![], vec![], vec![], vec![]);
    for (name, t) in all {
        if let Some(rest) = name.strip_prefix(head) {
            vision.push((format!("head.{rest}"), t));
        } else if let Some(rest) = name.strip_prefix(&backbone) {
            vision.push((rest.to_string(), t));
        } else if let Some(rest) = name.strip_prefix("state_encoder.") {
            state.push((rest.to_string(), t));
        } else if let Some(rest) = name.strip_prefix("action_encoder.") {
            action.push((rest.to_string(), t));
        } else {
            heads.push((name, t));
        }
    }
    write("vision_encoder.safetensors", &vision)?;
    write("state_encoder.safetensors", &state)?;
    write("action_encoder.safetensors", &action)?;
    write("heads.safetensors", &heads)?;
    Ok(folder.sync_export()?)
}
