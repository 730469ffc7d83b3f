//! `mcrl segment train`: OFF-Net's training on the ORFD training split (cross-entropy on the
//! quarter-resolution label; SGD with momentum 0.9, weight decay 5e-4, learning rate × 0.9
//! every 25 epochs, as OFF-Net's defaults; AdamW for CPU-sized runs), the validation split's
//! metrics after each epoch, and the network of the best validation F-score (OFF-Net keeps
//! that one as "best") written to `segmentation/model=<id>/`.

use std::path::PathBuf;
use std::time::Instant;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Reduction};

use mcrl_trainer::VisionPreset;

use crate::data::load_batch;
use crate::error::SegError;
use crate::folder::SegFolder;
use crate::init::{backbone_config, load_backbone, Init};
use crate::metrics::{Confusion, Metrics};
use crate::model::{SegNet, SegNetConfig};
use crate::orfd::{list, Sample, Split};

/// Whether the network also reads surface normals.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NormalInput {
    /// When every training image has depth and intrinsics.
    Auto,
    On,
    Off,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OptimizerKind {
    /// OFF-Net's: momentum 0.9.
    Sgd,
    Adamw,
}

/// A training run.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SegTrainConfig {
    pub data: PathBuf,
    pub store: PathBuf,
    pub model_id: String,
    pub init: Init,
    /// The backbone when `init` is not a model (a model brings its own).
    pub backbone: VisionPreset,
    pub input_width: i64,
    pub input_height: i64,
    pub decoder_dim: i64,
    pub normal: NormalInput,
    pub epochs: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub optimizer: OptimizerKind,
    pub weight_decay: f64,
    pub seed: u64,
    pub device: String,
    #[serde(skip)]
    pub progress: bool,
    #[serde(skip)]
    pub torch_threads: Option<usize>,
}

impl SegTrainConfig {
    /// The paper's setup (OFF-Net's defaults): Swin-T, 640×352, batch 12, 30 epochs, SGD 1e-3.
    pub fn paper(data: PathBuf, store: PathBuf, model_id: &str, init: Init) -> Self {
        Self {
            data,
            store,
            model_id: model_id.to_string(),
            init,
            backbone: VisionPreset::SwinT,
            input_width: 640,
            input_height: 352,
            decoder_dim: 256,
            normal: NormalInput::Auto,
            epochs: 30,
            batch_size: 12,
            lr: 1e-3,
            optimizer: OptimizerKind::Sgd,
            weight_decay: 5e-4,
            seed: 0,
            device: "auto".into(),
            progress: false,
            torch_threads: None,
        }
    }

    /// A CPU run of a few minutes: a small backbone, 128×64, AdamW.
    pub fn tiny(data: PathBuf, store: PathBuf, model_id: &str, init: Init) -> Self {
        Self {
            backbone: VisionPreset::SwinNano,
            input_width: 128,
            input_height: 64,
            decoder_dim: 32,
            epochs: 6,
            batch_size: 8,
            lr: 2e-3,
            optimizer: OptimizerKind::Adamw,
            weight_decay: 1e-2,
            ..Self::paper(data, store, model_id, init)
        }
    }
}

/// One epoch of training.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpochLog {
    pub epoch: usize,
    pub loss: f64,
    pub lr: f64,
    /// On the validation split at the label's quarter resolution (None without one).
    pub validation: Option<Metrics>,
    pub images_per_s: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SegTrainReport {
    pub model_id: String,
    pub init: Init,
    pub network: SegNetConfig,
    pub train_images: usize,
    pub validation_images: usize,
    pub parameters: i64,
    pub backbone_tensors_loaded: usize,
    pub epochs: Vec<EpochLog>,
    /// The epoch whose weights were kept: the best validation F-score (OFF-Net's "best"
    /// model), or the last epoch without a validation split.
    pub kept_epoch: usize,
    pub seconds: f64,
}

/// The network's `config.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StoredConfig {
    pub network: SegNetConfig,
    pub train: SegTrainConfig,
}

fn validate(cfg: &SegTrainConfig) -> Result<(), SegError> {
    if cfg.input_width % 32 != 0
        || cfg.input_height % 32 != 0
        || cfg.input_width <= 0
        || cfg.input_height <= 0
    {
        return Err(SegError::Input(format!(
            "the input size must be positive multiples of 32 (OFF-Net resizes to 640×352), not {}×{}",
            cfg.input_width, cfg.input_height
        )));
    }
    if cfg.batch_size == 0 || cfg.epochs == 0 || cfg.decoder_dim <= 0 {
        return Err(SegError::Input(
            "--batch-size, --epochs and --decoder-dim must be at least 1".into(),
        ));
    }
    Ok(())
}

fn use_normal(cfg: &SegTrainConfig, train: &[Sample]) -> Result<bool, SegError> {
    let all_have_depth = train.iter().all(|s| s.depth.is_some());
    match cfg.normal {
        NormalInput::Off => Ok(false),
        NormalInput::Auto => Ok(all_have_depth),
        NormalInput::On if all_have_depth => Ok(true),
        NormalInput::On => Err(SegError::Input(format!(
            "--normal on needs dense_depth/ and calib/ for every training image of {}",
            cfg.data.display()
        ))),
    }
}

pub(crate) fn progress_bar(len: u64, show: bool, what: &str) -> indicatif::ProgressBar {
    use std::io::IsTerminal;
    if !show || !std::io::stderr().is_terminal() {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(len);
    let style = indicatif::ProgressStyle::with_template(
        "{prefix} [{elapsed_precise}] {wide_bar} {pos}/{len} {msg} ETA {eta}",
    )
    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
    bar.set_style(style);
    bar.set_prefix(what.to_string());
    bar
}

/// Validation metrics at the label's resolution.
fn validate_epoch(
    net: &SegNet,
    samples: &[Sample],
    cfg: &SegTrainConfig,
    normal: bool,
    device: Device,
) -> Result<Metrics, SegError> {
    let _g = tch::no_grad_guard();
    let mut c = Confusion::default();
    for chunk in samples.chunks(cfg.batch_size) {
        let refs: Vec<&Sample> = chunk.iter().collect();
        let b = load_batch(&refs, cfg.input_width, cfg.input_height, normal, device)?;
        let pred = net
            .forward_t(&b.rgb, b.normal.as_ref(), false)
            .argmax(1, false);
        let truth: Vec<bool> = bools(&b.label.eq(1));
        c.add(&truth, &bools(&pred.eq(1)));
    }
    Ok(c.metrics())
}

pub(crate) fn bools(t: &tch::Tensor) -> Vec<bool> {
    let flat = t.flatten(0, -1).to_kind(Kind::Uint8).to_device(Device::Cpu);
    let n = flat.numel();
    let mut out = vec![0u8; n];
    flat.copy_data(&mut out, n);
    out.into_iter().map(|x| x != 0).collect()
}

/// Trains a network (see the module doc) and writes it to the store.
/// The network for `cfg` on `device`, its backbone loaded from `cfg.init`, and its optimiser;
/// also how many backbone tensors were loaded.
fn build(
    cfg: &SegTrainConfig,
    network: &SegNetConfig,
    device: Device,
) -> Result<(nn::VarStore, SegNet, nn::Optimizer, usize), SegError> {
    tch::manual_seed(cfg.seed as i64);
    let vs = nn::VarStore::new(device);
    let net = SegNet::new(&vs.root(), network);
    let loaded = load_backbone(&vs, &cfg.init, &cfg.store)?;
    let opt = match cfg.optimizer {
        OptimizerKind::Sgd => nn::Sgd {
            momentum: 0.9,
            wd: cfg.weight_decay,
            ..Default::default()
        }
        .build(&vs, cfg.lr),
        OptimizerKind::Adamw => nn::AdamW {
            wd: cfg.weight_decay,
            ..Default::default()
        }
        .build(&vs, cfg.lr),
    }
    .map_err(SegError::torch("building the optimiser"))?;
    Ok((vs, net, opt, loaded))
}

/// One pass over `train_set` (in its current order); returns the mean loss per image.
fn train_epoch(
    net: &SegNet,
    opt: &mut nn::Optimizer,
    train_set: &[Sample],
    cfg: &SegTrainConfig,
    normal: bool,
    device: Device,
    bar: &indicatif::ProgressBar,
) -> Result<f64, SegError> {
    let mut loss_sum = 0.0;
    for chunk in train_set.chunks(cfg.batch_size) {
        let refs: Vec<&Sample> = chunk.iter().collect();
        let b = load_batch(&refs, cfg.input_width, cfg.input_height, normal, device)?;
        let logits = net.forward_t(&b.rgb, b.normal.as_ref(), true);
        let loss =
            logits.cross_entropy_loss::<tch::Tensor>(&b.label, None, Reduction::Mean, -100, 0.0);
        opt.backward_step(&loss);
        loss_sum += loss.double_value(&[]) * chunk.len() as f64;
        bar.inc(1);
    }
    Ok(loss_sum / train_set.len().max(1) as f64)
}

/// The training and validation samples of `cfg.data` (training must have some).
fn read_splits(cfg: &SegTrainConfig) -> Result<(Vec<Sample>, Vec<Sample>), SegError> {
    let train_set = list(&cfg.data, Split::Training)?;
    if train_set.is_empty() {
        return Err(SegError::Layout {
            path: cfg.data.clone(),
            reason: "it has no training/<sequence>/image_data/*.png".into(),
        });
    }
    Ok((train_set, list(&cfg.data, Split::Validation)?))
}

/// Trains a network (see the module doc) and writes it to the store.
pub fn train(cfg: &SegTrainConfig) -> Result<SegTrainReport, SegError> {
    validate(cfg)?;
    let started = Instant::now();
    if let Some(n) = cfg.torch_threads {
        tch::set_num_threads(n as i32);
    }
    let device = mcrl_trainer::parse_device(&cfg.device)?;
    let folder = SegFolder::new(&cfg.store, &cfg.model_id)?;
    let (mut train_set, val_set) = read_splits(cfg)?;
    let normal = use_normal(cfg, &train_set)?;
    let (backbone_preset, backbone) = backbone_config(&cfg.init, &cfg.store, cfg.backbone)?;
    let network = SegNetConfig {
        backbone_preset,
        backbone,
        input_width: cfg.input_width,
        input_height: cfg.input_height,
        decoder_dim: cfg.decoder_dim,
        use_normal: normal,
    };
    let (vs, net, mut opt, loaded) = build(cfg, &network, device)?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let batches = train_set.len().div_ceil(cfg.batch_size);
    let bar = progress_bar((batches * cfg.epochs) as u64, cfg.progress, "segment train");
    let mut epochs = Vec::with_capacity(cfg.epochs);
    let mut best: Option<Best> = None;
    for epoch in 0..cfg.epochs {
        let t0 = Instant::now();
        // OFF-Net's "lambda" policy: × 0.9 every 25 epochs.
        let lr = cfg.lr * 0.9f64.powi(((epoch + 1) / 25) as i32);
        opt.set_lr(lr);
        train_set.shuffle(&mut rng);
        let loss = train_epoch(&net, &mut opt, &train_set, cfg, normal, device, &bar)?;
        let validation = if val_set.is_empty() {
            None
        } else {
            Some(validate_epoch(&net, &val_set, cfg, normal, device)?)
        };
        bar.set_message(format!("loss {loss:.4}"));
        if let Some(m) = validation {
            if best.as_ref().is_none_or(|b| m.f_score > b.f_score) {
                best = Some(Best {
                    f_score: m.f_score,
                    epoch: epoch + 1,
                    weights: snapshot(&vs),
                });
            }
        }
        epochs.push(EpochLog {
            epoch: epoch + 1,
            loss,
            lr,
            validation,
            images_per_s: train_set.len() as f64 / t0.elapsed().as_secs_f64().max(1e-9),
        });
    }
    bar.finish_and_clear();
    let kept_epoch = match best {
        Some(b) => {
            restore(&vs, &b.weights);
            b.epoch
        }
        None => cfg.epochs,
    };
    let report = SegTrainReport {
        model_id: cfg.model_id.clone(),
        init: cfg.init.clone(),
        network: network.clone(),
        train_images: train_set.len(),
        validation_images: val_set.len(),
        parameters: vs
            .trainable_variables()
            .iter()
            .map(|t| t.numel() as i64)
            .sum(),
        backbone_tensors_loaded: loaded,
        epochs,
        kept_epoch,
        seconds: started.elapsed().as_secs_f64(),
    };
    save(&folder, &vs, &network, cfg, &report)?;
    Ok(report)
}

/// The epoch with the best validation F-score so far, and a copy of its weights.
struct Best {
    f_score: f64,
    epoch: usize,
    weights: Vec<(String, tch::Tensor)>,
}

/// A copy of every variable, to keep the best epoch's weights while training goes on.
fn snapshot(vs: &nn::VarStore) -> Vec<(String, tch::Tensor)> {
    vs.variables()
        .into_iter()
        .map(|(name, t)| (name, t.detach().copy()))
        .collect()
}

fn restore(vs: &nn::VarStore, weights: &[(String, tch::Tensor)]) {
    let _g = tch::no_grad_guard();
    let mut vars = vs.variables();
    for (name, saved) in weights {
        if let Some(v) = vars.get_mut(name) {
            v.copy_(saved);
        }
    }
}

fn save(
    folder: &SegFolder,
    vs: &nn::VarStore,
    network: &SegNetConfig,
    cfg: &SegTrainConfig,
    report: &SegTrainReport,
) -> Result<(), SegError> {
    folder.write_weights(vs)?;
    let config = StoredConfig {
        network: network.clone(),
        train: cfg.clone(),
    };
    folder.write_json(mcrl_store::ModelDir::CONFIG, &config)?;
    folder.write_json(SegFolder::TRAIN_REPORT, report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::{evaluate, SegEvalConfig};

    /// A tiny synthetic ORFD set, a tiny network with normals, a few epochs: better than
    /// calling every pixel traversable, with one mask written per test image.
    #[test]
    fn a_tiny_run_learns_and_writes_its_predictions() {
        let dir = tempfile::tempdir().expect("tempdir");
        let data = dir.path().join("orfd");
        let synth = mcrl_synth::OrfdConfig {
            images: 48,
            width: 96,
            height: 48,
            images_per_sequence: 4,
            seed: 1,
        };
        let written = mcrl_synth::write_orfd(&data, &synth).expect("synth");
        let store = dir.path().join("store");
        let mut cfg = SegTrainConfig::tiny(data.clone(), store.clone(), "tiny", Init::Random);
        cfg.device = "cpu".into();
        cfg.input_width = 64;
        cfg.input_height = 32;
        cfg.epochs = 4;
        cfg.torch_threads = Some(1);
        let r = train(&cfg).expect("train");
        assert!(r.network.use_normal, "synthetic ORFD has depth");
        assert_eq!(r.train_images, written.images[0]);
        let (first, last) = (r.epochs[0].loss, r.epochs[r.epochs.len() - 1].loss);
        assert!(last < first, "loss {first} → {last}");
        let best = r.epochs[r.kept_epoch - 1]
            .validation
            .expect("validation")
            .f_score;
        assert!(r
            .epochs
            .iter()
            .all(|e| e.validation.is_some_and(|m| m.f_score <= best)));
        let e = evaluate(&SegEvalConfig {
            data,
            store: store.clone(),
            model_id: "tiny".into(),
            device: "cpu".into(),
            progress: false,
        })
        .expect("eval");
        assert_eq!(e.images, written.images[2]);
        assert_eq!(e.pixels, (e.images * 96 * 48) as u64);
        assert!(
            e.metrics.iou > e.all_traversable.iou,
            "IoU {} is not above every-pixel-traversable's {}",
            e.metrics.iou,
            e.all_traversable.iou
        );
        let predictions = store.join("segmentation/model=tiny/predictions");
        let masks: usize = std::fs::read_dir(&predictions)
            .expect("predictions")
            .flatten()
            .map(|seq| std::fs::read_dir(seq.path()).expect("sequence").count())
            .sum();
        assert_eq!(masks, e.images);
        assert!(store.join("segmentation/model=tiny/metrics.json").is_file());
        assert!(store.join("segmentation/model=tiny/config.json").is_file());
    }
}
