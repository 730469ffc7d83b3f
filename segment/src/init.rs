//! Where the backbone's weights start (`--init`): a trained mcrl model's vision encoder (its
//! last checkpoint in the store's `models/<id>/`), ImageNet weights in a safetensors file
//! (torchvision's `swin_t` state dict, see `mcrl_trainer::load_torchvision`), or
//! random (torchvision's initialisation).

use std::path::{Path, PathBuf};

use tch::nn::VarStore;
use tch::Device;

use mcrl_trainer::VisionPreset;
use mcrl_trainer::{load_model, load_torchvision, read_model_file, SwinConfig};

use crate::error::SegError;
use crate::model::BACKBONE;

/// The backbone's starting weights.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Init {
    Random,
    /// A trained mcrl model of the store (its vision encoder).
    Model(String),
    /// A safetensors file with torchvision `swin_t` names.
    File(PathBuf),
}

impl std::str::FromStr for Init {
    type Err = String;
    /// `random`, a path to a `.safetensors` file (or any existing file), else a model id.
    fn from_str(s: &str) -> Result<Self, String> {
        if s.is_empty() {
            return Err("--init takes MODEL_ID, random or a safetensors FILE, not nothing".into());
        }
        if s == "random" {
            return Ok(Init::Random);
        }
        let path = Path::new(s);
        if s.ends_with(".safetensors") || path.is_file() {
            return Ok(Init::File(path.to_path_buf()));
        }
        Ok(Init::Model(s.to_string()))
    }
}

impl std::fmt::Display for Init {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Init::Random => write!(f, "random"),
            Init::Model(id) => write!(f, "the vision encoder of mcrl model {id}"),
            Init::File(p) => write!(f, "{}", p.display()),
        }
    }
}

/// The backbone architecture: the init model's own, else `preset`.
pub fn backbone_config(
    init: &Init,
    store: &Path,
    preset: VisionPreset,
) -> Result<(VisionPreset, SwinConfig), SegError> {
    match init {
        Init::Model(id) => {
            let m = read_model_file(store, id)?.model;
            Ok((m.vision_preset, m.vision))
        }
        _ => Ok((preset, preset.config())),
    }
}

/// Loads the backbone of `vs` (its variables under `backbone.`) from `init`; returns how many
/// tensors were copied (0 for random).
pub fn load_backbone(vs: &VarStore, init: &Init, store: &Path) -> Result<usize, SegError> {
    match init {
        Init::Random => Ok(0),
        Init::File(file) => Ok(load_torchvision(vs, BACKBONE, file)?),
        Init::Model(id) => copy_from_model(vs, store, id),
    }
}

fn copy_from_model(vs: &VarStore, store: &Path, model_id: &str) -> Result<usize, SegError> {
    let theirs = load_model(store, model_id, Device::Cpu)?;
    let prefix = theirs.config.arch.backbone_prefix();
    let source = theirs.vs.variables();
    let mut ours = vs.variables();
    let _guard = tch::no_grad_guard();
    let mut copied = 0;
    let own_prefix = format!("{BACKBONE}.");
    for (name, dst) in ours.iter_mut() {
        let Some(rest) = name.strip_prefix(&own_prefix) else {
            continue;
        };
        let key = format!("{prefix}.{rest}");
        let src = source.get(&key).ok_or_else(|| {
            SegError::Input(format!(
                "mcrl model {model_id} has no vision-encoder tensor `{key}` (its backbone is not a Swin of the segmentation network's shape)"
            ))
        })?;
        if src.size() != dst.size() {
            return Err(SegError::Input(format!(
                "mcrl model {model_id}'s `{key}` has shape {:?} where the segmentation backbone expects {:?}",
                src.size(),
                dst.size()
            )));
        }
        dst.copy_(&src.to_kind(dst.kind()));
        copied += 1;
    }
    Ok(copied)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{SegNet, SegNetConfig};
    use mcrl_trainer::{named_cpu, Arch, Mcrl, ModelConfig, ModelFile, TrainerState};

    /// A model folder as `mcrl train` leaves it: config.json and a checkpoint of an MCRL4OR
    /// model with random weights.
    fn stored_mcrl_model(store: &Path, id: &str, arch: Arch) -> VarStore {
        tch::manual_seed(7);
        let vs = VarStore::new(Device::Cpu);
        let config = ModelConfig::new(arch, VisionPreset::SwinNano, false);
        let _model = Mcrl::new(&vs.root(), &config);
        let folder = mcrl_store::Store::at(store).model(id).expect("model id");
        let ckpt = folder.begin_checkpoint().expect("checkpoint");
        let file = ModelFile {
            model: config,
            train: serde_json::json!({}),
        };
        folder
            .write_json(mcrl_store::ModelDir::CONFIG, &file)
            .expect("config");
        tch::Tensor::write_safetensors(&named_cpu(&vs), &ckpt.weights).expect("weights");
        let state = serde_json::to_vec(&TrainerState::default()).expect("state");
        std::fs::write(&ckpt.state, state).expect("state.json");
        folder.commit_checkpoint(ckpt).expect("commit");
        vs
    }

    #[test]
    fn a_models_vision_encoder_loads_into_the_backbone() {
        for (arch, prefix) in [
            (Arch::Paper, "vision."),
            (Arch::Reference, "vision_encoder.0."),
        ] {
            let dir = tempfile::tempdir().expect("tempdir");
            let theirs = stored_mcrl_model(dir.path(), "pre", arch);
            let init = Init::Model("pre".into());
            let (preset, backbone) =
                backbone_config(&init, dir.path(), VisionPreset::SwinT).expect("config");
            assert_eq!(preset, VisionPreset::SwinNano);
            let network = SegNetConfig {
                backbone_preset: preset,
                backbone,
                input_width: 64,
                input_height: 32,
                decoder_dim: 8,
                use_normal: false,
            };
            tch::manual_seed(99);
            let vs = VarStore::new(Device::Cpu);
            let _net = SegNet::new(&vs.root(), &network);
            let n = load_backbone(&vs, &init, dir.path()).expect("load");
            let theirs = theirs.variables();
            let ours = vs.variables();
            let backbone: Vec<_> = ours.keys().filter(|k| k.starts_with("backbone.")).collect();
            assert_eq!(n, backbone.len());
            assert!(n > 10, "{n}");
            for k in backbone {
                let src = &theirs[&format!("{prefix}{}", &k["backbone.".len()..])];
                let d = (&ours[k] - src).abs().max().double_value(&[]);
                assert_eq!(d, 0.0, "{k}");
            }
            // A model whose backbone is another size does not load, and says why.
            let wide = SegNetConfig {
                backbone_preset: VisionPreset::SwinMicro,
                backbone: VisionPreset::SwinMicro.config(),
                ..network
            };
            let vs = VarStore::new(Device::Cpu);
            let _net = SegNet::new(&vs.root(), &wide);
            let e = load_backbone(&vs, &init, dir.path()).expect_err("shape mismatch");
            assert!(e.to_string().contains("pre"), "{e}");
        }
    }

    #[test]
    fn parses_the_three_kinds() {
        assert_eq!("random".parse::<Init>(), Ok(Init::Random));
        assert_eq!("demo".parse::<Init>(), Ok(Init::Model("demo".into())));
        assert_eq!(
            "w/swin_t.safetensors".parse::<Init>(),
            Ok(Init::File("w/swin_t.safetensors".into()))
        );
        assert!("".parse::<Init>().is_err());
    }
}
