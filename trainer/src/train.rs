//! Contrastive pretraining (paper §3.4, SPEC §6): Adam with the linear warm-up schedule (the
//! paper) or constant 1e-4 for 10 epochs (what the reference code ran), symmetric InfoNCE,
//! optional gradient clipping (off by default: neither the paper nor the reference clips), a
//! full random permutation of the training triplets every epoch (or a bounded shuffle buffer),
//! a NaN guard, a checkpoint per epoch with exact resume (weights, BatchNorm statistics, Adam
//! moments and step, data order and torch RNG seeded per epoch), metrics per epoch, a progress
//! bar, and the model exported as PyTorch state dicts at the end.
//!
//! Under torchrun's environment (`WORLD_SIZE` > 1, SPEC §10) the run is one rank of a
//! data-parallel group ([`crate::dist`]): `batch_size` is per rank, each epoch's permutation is
//! split into equal disjoint shares, gradients are all-reduced, the loss contrasts every rank's
//! embeddings (global negatives) or each rank's own (local, the authors' DDP), the ranks'
//! parameters are compared every epoch, and rank 0 alone writes the model folder.
//!
//! `objective = simclr` trains the state encoder and projector alone on two augmented views
//! of each state window ([`crate::simclr`]), one process only, and writes no embeddings (the
//! model has no trained scene encoder).
//!
//! The torch RNG is libtorch's process-wide generator: two trainings running at once in one
//! process draw from it in turn, and neither is then reproducible (one run per process is).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::Device;

use mcrl_store::{check_name, ModelDir, NameKind, Store};

use crate::checkpoint::{
    self, load_weights, save_checkpoint, EpochMetrics, ModelFile, TrainerState,
};
use crate::data::{load_all, Loader, LoaderConfig, Share};
use crate::dist::{Backend, DataParallel, Negatives, RankEnv};
use crate::embed::{embed, EmbedReport};
use crate::error::TrainError;
use crate::model::{export, swin, Arch, Mcrl, ModelConfig, Objective, VisionPreset};
use crate::optim::Adam;
use crate::selection::{select_triplets, selected_rows};
use crate::simclr::{self, SimclrLoss, AUTHORS_NOISE_VAR};

/// How the training triplets are ordered each epoch.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Shuffle {
    /// A full random permutation per epoch (the split is held in memory, read once).
    #[default]
    Full,
    /// Streamed through a shuffle buffer of `shuffle_buffer` samples (bounded memory).
    Buffer,
}

impl Shuffle {
    pub fn name(self) -> &'static str {
        match self {
            Self::Full => "full",
            Self::Buffer => "buffer",
        }
    }
}

impl std::str::FromStr for Shuffle {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "full" => Ok(Self::Full),
            "buffer" => Ok(Self::Buffer),
            o => Err(format!("unknown shuffle `{o}` (expected full or buffer)")),
        }
    }
}

/// Everything `mcrl train` can set; [`TrainConfig::new`] holds the SPEC defaults.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub store: PathBuf,
    pub model_id: String,
    /// `auto` (CUDA when available), `cpu`, `cuda` or `cuda:N`.
    pub device: String,
    pub arch: Arch,
    pub vision: VisionPreset,
    /// torchvision `swin_t` ImageNet weights as safetensors (swin-t preset only).
    pub pretrained: Option<PathBuf>,
    /// ImageNet mean/std normalisation of pixels (paper arch; the reference always feeds
    /// [0, 1] pixels).
    pub imagenet_norm: bool,
    pub epochs: usize,
    pub batch_size: usize,
    /// Learning rate of epoch 0, rising linearly to `lr_peak` at `warmup_epochs`, then constant.
    pub lr_start: f64,
    pub lr_peak: f64,
    pub warmup_epochs: usize,
    pub mask_action: bool,
    pub seed: u64,
    /// Continue from the last checkpoint of `model_id` (a fresh start when it has none).
    pub resume: bool,
    /// Selectors of the training triplets (`selection`): split names or `<split>:train`.
    pub splits: Vec<String>,
    pub shuffle: Shuffle,
    /// Samples held by the shuffle buffer of `Shuffle::Buffer` (≤ 1: stored order).
    pub shuffle_buffer: usize,
    /// JPEG decode threads.
    pub loader_threads: usize,
    /// Batches decoded ahead of the training step.
    pub prefetch: usize,
    /// libtorch intra-op threads (None: libtorch's default).
    pub torch_threads: Option<usize>,
    /// Global gradient-norm clip (None: no clipping).
    pub grad_clip: Option<f64>,
    /// Stop after this many optimiser steps in all (tests, demos); the epoch it falls in is
    /// checkpointed as finished.
    pub max_steps: Option<u64>,
    pub progress: bool,
    /// Write `embeddings/model=<id>/` for every triplet after training.
    pub embed_after: bool,
    /// Negatives of the contrastive loss when several ranks train (None: global for the
    /// paper's architecture, local for the reference, as the authors ran DDP).
    #[serde(default)]
    pub negatives: Option<Negatives>,
    /// How long a rank waits for the others (rendezvous, each collective) before it gives up.
    #[serde(default = "default_dist_timeout_s")]
    pub dist_timeout_s: u64,
    /// Synchronise BatchNorm across ranks (the reference architecture's projectors).
    #[serde(default)]
    pub sync_bn: bool,
    /// The collectives' backend (None: NCCL for CUDA devices when built, else Gloo).
    #[serde(default)]
    pub dist_backend: Option<Backend>,
    /// MCRL4OR (default) or the single-modal SimCLR baseline ([`crate::simclr`]).
    #[serde(default)]
    pub objective: Objective,
    /// SimCLR's loss (None: NT-Xent for the paper's architecture, the authors' for the
    /// reference).
    #[serde(default)]
    pub simclr_loss: Option<SimclrLoss>,
    /// Variance of the Gaussian noise of SimCLR's first view (the authors': 0.001).
    #[serde(default = "default_simclr_noise_var")]
    pub simclr_noise_var: f64,
    /// What the encoders see in channels a log's topic map left out; None: such logs are
    /// refused (SPEC §11).
    #[serde(default)]
    pub fill_absent: Option<crate::absent::FillAbsent>,
}

fn default_dist_timeout_s() -> u64 {
    TrainConfig::DEFAULT_DIST_TIMEOUT_S
}

fn default_simclr_noise_var() -> f64 {
    AUTHORS_NOISE_VAR
}

/// The defaults of the settings that do not depend on the architecture: [`TrainConfig::new`]
/// starts from them, and `mcrl train` shows and reads them from here.
impl TrainConfig {
    pub const DEFAULT_DEVICE: &'static str = "auto";
    pub const DEFAULT_ARCH: Arch = Arch::Paper;
    pub const DEFAULT_VISION: VisionPreset = VisionPreset::SwinT;
    pub const DEFAULT_BATCH_SIZE: usize = 64;
    pub const DEFAULT_SEED: u64 = 0;
    pub const DEFAULT_SPLIT: &'static str = "train";
    pub const DEFAULT_SHUFFLE: Shuffle = Shuffle::Full;
    pub const DEFAULT_LOADER_THREADS: usize = 2;
    pub const DEFAULT_DIST_TIMEOUT_S: u64 = 300;
    pub const DEFAULT_OBJECTIVE: Objective = Objective::Mcrl4or;
    pub const DEFAULT_SIMCLR_NOISE_VAR: f64 = AUTHORS_NOISE_VAR;
}

impl TrainConfig {
    /// The paper's settings (`--arch paper`).
    pub fn new(store: impl Into<PathBuf>, model_id: impl Into<String>) -> Self {
        Self {
            store: store.into(),
            model_id: model_id.into(),
            device: Self::DEFAULT_DEVICE.into(),
            arch: Self::DEFAULT_ARCH,
            vision: Self::DEFAULT_VISION,
            pretrained: None,
            imagenet_norm: true,
            epochs: 20,
            batch_size: Self::DEFAULT_BATCH_SIZE,
            lr_start: 1e-4,
            lr_peak: 1e-3,
            warmup_epochs: 10,
            mask_action: false,
            seed: Self::DEFAULT_SEED,
            resume: false,
            splits: vec![Self::DEFAULT_SPLIT.into()],
            shuffle: Self::DEFAULT_SHUFFLE,
            shuffle_buffer: 2048,
            loader_threads: Self::DEFAULT_LOADER_THREADS,
            prefetch: 4,
            torch_threads: None,
            grad_clip: None,
            max_steps: None,
            progress: true,
            embed_after: true,
            negatives: None,
            dist_timeout_s: default_dist_timeout_s(),
            sync_bn: false,
            dist_backend: None,
            objective: Self::DEFAULT_OBJECTIVE,
            simclr_loss: None,
            simclr_noise_var: Self::DEFAULT_SIMCLR_NOISE_VAR,
            fill_absent: None,
        }
    }

    /// The loss a SimCLR run uses.
    pub fn simclr_loss(&self) -> SimclrLoss {
        self.simclr_loss
            .unwrap_or_else(|| SimclrLoss::for_arch(self.arch))
    }

    /// The negatives a data-parallel run uses.
    pub fn negatives(&self) -> Negatives {
        self.negatives.unwrap_or(match self.arch {
            Arch::Paper => Negatives::Global,
            Arch::Reference => Negatives::Local,
        })
    }

    /// The settings of `arch`: the paper's, or for `Arch::Reference` what the authors' code
    /// ran (swin-t, [0, 1] pixels, Adam at a constant 1e-4 — their LambdaLR is stepped once,
    /// after training — for 10 epochs, batch 64).
    pub fn for_arch(store: impl Into<PathBuf>, model_id: impl Into<String>, arch: Arch) -> Self {
        let mut c = Self::new(store, model_id);
        c.arch = arch;
        if arch == Arch::Reference {
            c.imagenet_norm = false;
            c.epochs = 10;
            c.lr_start = 1e-4;
            c.lr_peak = 1e-4;
            c.warmup_epochs = 0;
        }
        c
    }

    pub fn model_config(&self) -> ModelConfig {
        let mut m = ModelConfig::new(self.arch, self.vision, self.mask_action);
        m.imagenet_norm = self.imagenet_norm && self.arch == Arch::Paper;
        m.objective = self.objective;
        m
    }

    /// The learning rate of an epoch (0-based).
    pub fn lr_at(&self, epoch: usize) -> f64 {
        if self.warmup_epochs == 0 {
            return self.lr_peak;
        }
        let f = (epoch.min(self.warmup_epochs)) as f64 / self.warmup_epochs as f64;
        self.lr_start + (self.lr_peak - self.lr_start) * f
    }

    fn validate(&self) -> Result<(), TrainError> {
        let bad = |m: &str| Err(TrainError::Config(m.to_string()));
        check_name(NameKind::Model, &self.model_id)
            .map_err(|e| TrainError::Config(e.to_string()))?;
        if self.batch_size < 2 {
            return bad("the batch size must be at least 2 (InfoNCE needs negatives)");
        }
        if self.epochs == 0 {
            return bad("epochs must be at least 1");
        }
        if self.splits.is_empty() {
            return bad("at least one split must be given");
        }
        if !(self.lr_start > 0.0 && self.lr_peak > 0.0) {
            return bad("learning rates must be positive");
        }
        if self.pretrained.is_some() && self.vision != VisionPreset::SwinT {
            return bad("pretrained torchvision weights fit only the swin-t preset");
        }
        if self.arch == Arch::Reference {
            if self.vision != VisionPreset::SwinT {
                return bad("--arch reference is the authors' CLIP4OR, whose vision encoder is swin-t only; pick --vision swin-t (or --arch paper for the smaller presets)");
            }
            if self.imagenet_norm {
                return bad("--arch reference feeds [0, 1] pixels without ImageNet mean/std; ImageNet normalisation applies to --arch paper only");
            }
        }
        if self.grad_clip.is_some_and(|c| c.is_nan() || c <= 0.0) {
            return bad("the gradient clip must be a positive norm");
        }
        if self.sync_bn && self.arch == Arch::Paper {
            return bad("--sync-bn applies to --arch reference: the paper's architecture has no BatchNorm (its encoders use GroupNorm and instance norm)");
        }
        if self.dist_timeout_s == 0 {
            return bad("the distributed timeout must be at least 1 s");
        }
        if self.objective == Objective::Simclr {
            if self.mask_action {
                return bad("--mask-action does nothing under --objective simclr, which trains the state encoder alone; drop it");
            }
            if self.pretrained.is_some() {
                return bad("--pretrained loads vision weights, which --objective simclr does not train; drop it");
            }
            if !(self.simclr_noise_var.is_finite() && self.simclr_noise_var >= 0.0) {
                return bad("the SimCLR noise variance must be a finite number ≥ 0");
            }
        } else if self.simclr_loss.is_some() || self.simclr_noise_var != AUTHORS_NOISE_VAR {
            return bad("--simclr-loss and --simclr-noise-var apply to --objective simclr only");
        }
        Ok(())
    }
}

/// What a training run did.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainReport {
    pub model_id: String,
    pub model_dir: PathBuf,
    pub device: String,
    /// Epoch the run started at (> 0 when resumed).
    pub start_epoch: usize,
    pub epochs_done: usize,
    pub global_step: u64,
    /// Metrics of every finished epoch of the model (resumed ones included).
    pub metrics: Vec<EpochMetrics>,
    /// Samples per second over all ranks.
    pub samples_per_s: f64,
    pub parameters: i64,
    /// Ranks that trained (1 without a launcher).
    pub world_size: usize,
    /// `batch_size` is per rank; one optimiser step takes `world_size × batch_size` triplets.
    pub global_batch: usize,
    /// `global` or `local` (SPEC §10); global when one process trains alone.
    pub negatives: Negatives,
    /// Training triplets left out of every epoch: the share remainder and the last
    /// incomplete batch of each rank.
    pub dropped_per_epoch: u64,
    pub embed: Option<EmbedReport>,
}

/// `auto` → CUDA 0 when available, else CPU.
pub fn parse_device(s: &str) -> Result<Device, TrainError> {
    let cuda = |i: usize| {
        if tch::Cuda::is_available() && (i as i64) < tch::Cuda::device_count() {
            Ok(Device::Cuda(i))
        } else {
            Err(TrainError::Device(s.to_string()))
        }
    };
    match s {
        "auto" => Ok(Device::cuda_if_available()),
        "cpu" => Ok(Device::Cpu),
        "cuda" => cuda(0),
        other => match other.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(i)) => cuda(i),
            _ => Err(TrainError::Device(s.to_string())),
        },
    }
}

/// The device of one rank: with several ranks on a node, `auto` and `cuda` mean the rank's own
/// GPU (`cuda:LOCAL_RANK`), as torchrun's scripts pick it.
fn rank_device(spec: &str, env: Option<&RankEnv>) -> Result<Device, TrainError> {
    let device = parse_device(spec)?;
    match (device, env) {
        (Device::Cuda(0), Some(e)) if e.world_size > 1 && (spec == "auto" || spec == "cuda") => {
            parse_device(&format!("cuda:{}", e.local_rank))
        }
        _ => Ok(device),
    }
}

/// [`rank_device`] as a device name (`cuda:LOCAL_RANK`, or `spec` as given).
pub fn rank_device_spec(spec: &str, env: Option<&RankEnv>) -> Result<String, TrainError> {
    match rank_device(spec, env)? {
        Device::Cuda(i) if spec == "auto" || spec == "cuda" => Ok(format!("cuda:{i}")),
        _ => Ok(spec.to_string()),
    }
}

pub(crate) fn device_name(d: Device) -> String {
    match d {
        Device::Cpu => "cpu".into(),
        Device::Cuda(i) => format!("cuda:{i}"),
        other => format!("{other:?}").to_lowercase(),
    }
}

fn all_finite(vs: &VarStore) -> bool {
    let _g = tch::no_grad_guard();
    vs.variables()
        .values()
        .all(|t| t.isfinite().all().int64_value(&[]) == 1)
}

/// `metrics.json` and `metrics.csv` of the model (one row per finished epoch).
fn write_metrics(folder: &ModelDir, metrics: &[EpochMetrics]) -> Result<(), TrainError> {
    let mut csv = String::from(
        "epoch,steps,samples,loss_mean,loss_last,temperature,lr,grad_norm_mean,seconds,samples_per_s,loader_wait_s\n",
    );
    for m in metrics {
        csv.push_str(&format!(
            "{},{},{},{:.6},{:.6},{:.6},{:.3e},{:.4},{:.2},{:.2},{:.2}\n",
            m.epoch,
            m.steps,
            m.samples,
            m.loss_mean,
            m.loss_last,
            m.temperature,
            m.lr,
            m.grad_norm_mean,
            m.seconds,
            m.samples_per_s,
            m.loader_wait_s
        ));
    }
    Ok(folder.write_metrics(metrics, &csv)?)
}

fn total_rows(files: &[crate::data::TripletFile]) -> Result<u64, TrainError> {
    files.iter().map(selected_rows).sum()
}

/// The model, optimiser and progress of a run, as they stand before its next epoch.
struct Run {
    vs: VarStore,
    model: Mcrl,
    opt: Adam,
    state: TrainerState,
    mcfg: ModelConfig,
    device: Device,
    folder: ModelDir,
    /// Whether this process writes the model folder (rank 0, or the only process).
    writer: bool,
}

/// Opens (or resumes) the model of `cfg` on `device`; only the writer touches the folder.
fn open_run(cfg: &TrainConfig, device: Device, writer: bool) -> Result<Run, TrainError> {
    let folder = Store::at(&cfg.store).model(&cfg.model_id)?;
    let dir = folder.dir().to_path_buf();
    let existing = folder.checkpoint();
    let mcfg = cfg.model_config();
    if existing.is_some() && !cfg.resume {
        return Err(TrainError::Config(format!(
            "model `{}` already has a checkpoint in {}; pass --resume to continue it, or pick another --model-id",
            cfg.model_id,
            dir.display()
        )));
    }
    tch::manual_seed(cfg.seed as i64);
    let mut vs = VarStore::new(device);
    let model = Mcrl::new(&vs.root(), &mcfg);
    if mcfg.objective == Objective::Simclr {
        simclr::freeze_untrained(&vs, cfg.simclr_loss());
    }
    let mut opt = Adam::new(&vs, cfg.lr_at(0));
    let mut state = TrainerState::default();
    if let Some(ckpt) = existing.as_ref().filter(|_| cfg.resume) {
        let saved: ModelFile = checkpoint::read_json(&folder.config_file())?;
        if saved.model != mcfg {
            return Err(TrainError::Resume {
                model_id: cfg.model_id.clone(),
                reason: format!(
                    "its model configuration differs from the requested one (saved --objective {} --arch {} --vision {}, mask_action {}, imagenet_norm {})",
                    saved.model.objective.name(),
                    saved.model.arch.name(),
                    saved.model.vision_preset.name(),
                    saved.model.mask_action,
                    saved.model.imagenet_norm
                ),
            });
        }
        state = checkpoint::read_json(&ckpt.state)?;
        load_weights(&mut vs, ckpt.dir(), &cfg.model_id)?;
        opt.load(&ckpt.optimizer, state.adam_step)
            .map_err(|e| TrainError::Resume {
                model_id: cfg.model_id.clone(),
                reason: e.to_string(),
            })?;
        tracing::info!(model = %cfg.model_id, epochs_done = state.epochs_done, "resuming");
    } else if let Some(path) = &cfg.pretrained {
        let n = swin::load_torchvision(&vs, mcfg.arch.backbone_prefix(), path)?;
        tracing::info!(tensors = n, path = %path.display(), "loaded ImageNet Swin-T weights");
    }
    if writer {
        // The SimCLR loss as it runs, not as left to the architecture's default.
        let mut saved = cfg.clone();
        if cfg.objective == Objective::Simclr {
            saved.simclr_loss = Some(cfg.simclr_loss());
        }
        folder.write_json(
            ModelDir::CONFIG,
            &ModelFile {
                model: mcfg.clone(),
                train: serde_json::to_value(&saved).map_err(|source| TrainError::Json {
                    what: "the training configuration".into(),
                    source,
                })?,
            },
        )?;
    }
    Ok(Run {
        vs,
        model,
        opt,
        state,
        mcfg,
        device,
        folder,
        writer,
    })
}

/// Test hook for the parameter check (SPEC §10): `MCRL_TEST_PERTURB_RANK=R` makes rank R
/// nudge one weight before the first epoch's check, which must then stop the run.
fn perturb_for_test(vs: &VarStore, rank: usize, epoch: usize) {
    let wanted = std::env::var("MCRL_TEST_PERTURB_RANK")
        .ok()
        .and_then(|v| v.parse::<usize>().ok());
    if epoch != 0 || wanted != Some(rank) {
        return;
    }
    let _g = tch::no_grad_guard();
    if let Some((_, mut t)) = vs
        .variables()
        .into_iter()
        .filter(|(_, t)| t.requires_grad())
        .min_by(|a, b| a.0.cmp(&b.0))
    {
        let _ = t.f_add_scalar_(1e-3);
    }
}

/// Trains `cfg.model_id` on the store's triplets; see the module doc.
pub fn train(cfg: &TrainConfig) -> Result<TrainReport, TrainError> {
    cfg.validate()?;
    let env = RankEnv::from_env()?;
    let device = rank_device(&cfg.device, env.as_ref())?;
    if let Some(n) = cfg.torch_threads {
        tch::set_num_threads(n as i32);
    }
    let files = select_triplets(&cfg.store, &cfg.splits)?;
    let logs = files.iter().map(|f| f.log.as_str());
    crate::absent::check_absent_channels(&cfg.store, logs, cfg.fill_absent, "training")?;
    if files.is_empty() {
        return Err(TrainError::NoTriplets {
            root: cfg.store.clone(),
            splits: cfg.splits.clone(),
        });
    }
    let mut dp = join_ranks(cfg, env.as_ref(), device)?;
    let share = dp.as_ref().map_or(Share::WHOLE, |d| Share {
        rank: d.rank(),
        world: d.world(),
    });
    let mut run = open_run(cfg, device, share.rank == 0)?;
    if let Some(dp) = dp.as_mut() {
        dp.broadcast_variables(&run.vs)?;
    }
    // What the optimiser trains (under SimCLR the state encoder and projector only).
    let parameters: i64 = run.opt.params().iter().map(|(_, t)| t.numel() as i64).sum();
    let start_epoch = run.state.epochs_done;
    let memory = match cfg.shuffle {
        Shuffle::Full => Some(Arc::new(load_all(&files)?)),
        Shuffle::Buffer => None,
    };
    let rows = match &memory {
        Some(m) => m.len() as u64,
        None => total_rows(&files)?,
    };
    let plan = EpochPlan::new(cfg, rows, share)?;
    let (mut run_samples, mut run_seconds) = (0u64, 0f64);
    for epoch in start_epoch..cfg.epochs {
        if cfg.max_steps.is_some_and(|m| run.state.global_step >= m) {
            break;
        }
        let lcfg = plan.loader_config(cfg, &run.mcfg, epoch);
        let loader = match &memory {
            Some(m) => Loader::from_memory(Arc::clone(m), lcfg)?,
            None => Loader::start(files.clone(), lcfg)?,
        };
        let m = run_epoch(
            cfg,
            &mut run,
            loader,
            dp.as_mut(),
            epoch,
            plan.steps_per_epoch,
        )?;
        if let Some(dp) = dp.as_mut() {
            perturb_for_test(&run.vs, share.rank, epoch);
            dp.check_parameters(&run.vs, epoch)?;
        }
        run_samples += m.samples;
        run_seconds += m.seconds;
        end_epoch(&mut run, m, epoch)?;
    }
    let done = finish_run(cfg, run, dp)?;
    Ok(TrainReport {
        model_id: cfg.model_id.clone(),
        model_dir: done.dir,
        device: device_name(device),
        start_epoch,
        epochs_done: done.state.epochs_done,
        global_step: done.state.global_step,
        metrics: done.state.metrics,
        samples_per_s: run_samples as f64 / run_seconds.max(1e-9),
        parameters,
        world_size: share.world,
        global_batch: plan.global_batch,
        negatives: if share.world > 1 {
            cfg.negatives()
        } else {
            Negatives::Global
        },
        dropped_per_epoch: plan.dropped_per_epoch,
        embed: done.embed,
    })
}

/// Joins the other ranks when a launcher started several (None when training alone).
fn join_ranks(
    cfg: &TrainConfig,
    env: Option<&RankEnv>,
    device: Device,
) -> Result<Option<DataParallel>, TrainError> {
    let Some(e) = env.filter(|e| e.world_size > 1) else {
        return Ok(None);
    };
    if cfg.objective == Objective::Simclr {
        return Err(TrainError::Config(
            "--objective simclr trains in one process; data-parallel SimCLR is not implemented (drop --nproc-per-node / the launcher)".into(),
        ));
    }
    let timeout = std::time::Duration::from_secs(cfg.dist_timeout_s);
    let backend = Backend::choose(cfg.dist_backend, device)?;
    let dp = DataParallel::join_over(e, timeout, cfg.negatives(), backend)?;
    Ok(Some(dp.with_sync_bn(cfg.sync_bn)))
}

/// How the triplets divide into the ranks' epochs.
struct EpochPlan {
    share: Share,
    /// Triplets each rank reads per epoch.
    per_rank: u64,
    steps_per_epoch: u64,
    global_batch: usize,
    dropped_per_epoch: u64,
}

impl EpochPlan {
    fn new(cfg: &TrainConfig, rows: u64, share: Share) -> Result<EpochPlan, TrainError> {
        let per_rank = rows / share.world as u64;
        let steps_per_epoch = per_rank / cfg.batch_size as u64;
        if steps_per_epoch == 0 {
            return Err(TrainError::Config(format!(
                "split(s) {:?} hold {rows} triplets, fewer than one batch of {} for each of {} rank(s)",
                cfg.splits, cfg.batch_size, share.world
            )));
        }
        let global_batch = cfg.batch_size * share.world;
        let dropped_per_epoch = rows - steps_per_epoch * global_batch as u64;
        if share.rank == 0 && share.world > 1 {
            tracing::info!(
                world_size = share.world,
                batch_per_rank = cfg.batch_size,
                global_batch,
                negatives = cfg.negatives().name(),
                dropped_per_epoch,
                "data-parallel training"
            );
        }
        Ok(EpochPlan {
            share,
            per_rank,
            steps_per_epoch,
            global_batch,
            dropped_per_epoch,
        })
    }

    fn loader_config(&self, cfg: &TrainConfig, mcfg: &ModelConfig, epoch: usize) -> LoaderConfig {
        LoaderConfig {
            batch_size: cfg.batch_size,
            shuffle_buffer: cfg.shuffle_buffer,
            seed: cfg.seed,
            epoch,
            drop_last: true,
            threads: cfg.loader_threads,
            prefetch: cfg.prefetch,
            image_height: mcfg.vision.image_height as u32,
            image_width: mcfg.vision.image_width as u32,
            share: self.share,
            share_len: Some(self.per_rank as usize),
        }
    }
}

/// Records a finished epoch; the writer checkpoints it and rewrites the metrics.
fn end_epoch(run: &mut Run, m: EpochMetrics, epoch: usize) -> Result<(), TrainError> {
    run.state.metrics.push(m);
    run.state.epochs_done = epoch + 1;
    run.state.adam_step = run.opt.step;
    if run.writer {
        save_checkpoint(&run.folder, &run.vs, &run.opt, &run.state)?;
        write_metrics(&run.folder, &run.state.metrics)?;
    }
    Ok(())
}

/// What is left of a run once it is over.
struct FinishedRun {
    dir: PathBuf,
    state: TrainerState,
    embed: Option<EmbedReport>,
}

/// Exports the model (writer only), lets every rank finish together, then embeds if asked.
fn finish_run(
    cfg: &TrainConfig,
    run: Run,
    mut dp: Option<DataParallel>,
) -> Result<FinishedRun, TrainError> {
    if run.writer {
        export::export(
            &run.folder,
            &run.vs,
            &run.mcfg,
            run.state.global_step as i64,
        )?;
    }
    let Run {
        vs,
        model,
        state,
        folder,
        writer,
        ..
    } = run;
    drop(model);
    drop(vs);
    // The others must not exit (and close their sockets) while rank 0 still publishes.
    if let Some(dp) = dp.as_mut() {
        dp.barrier()?;
    }
    drop(dp);
    if cfg.objective == Objective::Simclr && cfg.embed_after {
        tracing::info!(model = %cfg.model_id, "a SimCLR model has no trained scene encoder: no embeddings written");
    }
    let embed = if cfg.embed_after && writer && cfg.objective == Objective::Mcrl4or {
        Some(embed(&cfg.store, &cfg.model_id, &cfg.device)?)
    } else {
        None
    };
    Ok(FinishedRun {
        dir: folder.dir().to_path_buf(),
        state,
        embed,
    })
}

/// One epoch of `run` over `loader`'s batches; returns its metrics (samples over all ranks).
fn run_epoch(
    cfg: &TrainConfig,
    run: &mut Run,
    loader: Loader,
    mut dp: Option<&mut DataParallel>,
    epoch: usize,
    steps_per_epoch: u64,
) -> Result<EpochMetrics, TrainError> {
    let world = dp.as_ref().map_or(1, |d| d.world()) as u64;
    run.opt.lr = cfg.lr_at(epoch);
    let rank = dp.as_ref().map_or(0, |d| d.rank());
    tch::manual_seed(
        cfg.seed
            .wrapping_add(1 + epoch as u64)
            .wrapping_add(rank as u64 * 1_000_003) as i64,
    );
    let pb = progress_bar(
        cfg.progress && rank == 0,
        steps_per_epoch,
        epoch,
        cfg.epochs,
    );
    let t0 = Instant::now();
    let mut tally = EpochTally::new(steps_per_epoch);
    let last_good = run.state.epochs_done.checked_sub(1);
    let mut tw = Instant::now();
    for batch in loader {
        let batch = batch?;
        tally.wait += tw.elapsed().as_secs_f64();
        let n = batch.len() as u64 * world;
        let (lv, gn) = train_step(cfg, run, dp.as_deref_mut(), &batch).map_err(|d| match d {
            StepError::Train(e) => e,
            StepError::Diverged(d) => TrainError::NonFinite {
                epoch,
                step: run.state.global_step,
                what: d.what,
                value: d.value,
                last_good,
            },
        })?;
        run.state.global_step += 1;
        tally.add(n, lv, gn);
        pb.set_message(format!(
            "loss {lv:.4} T {:.4} {:.1} samples/s",
            temperature(cfg, &run.model),
            tally.samples as f64 / t0.elapsed().as_secs_f64().max(1e-9)
        ));
        pb.inc(1);
        if cfg.max_steps.is_some_and(|m| run.state.global_step >= m)
            || tally.steps == steps_per_epoch
        {
            break;
        }
        tw = Instant::now();
    }
    pb.finish_and_clear();
    if tally.steps == 0 {
        return Err(TrainError::Config(format!(
            "split(s) {:?} gave no full batch of {} this epoch",
            cfg.splits, cfg.batch_size
        )));
    }
    if !all_finite(&run.vs) {
        return Err(TrainError::NonFinite {
            epoch,
            step: run.state.global_step,
            what: "model weights",
            value: f64::NAN,
            last_good,
        });
    }
    let m = tally.metrics(epoch, temperature(cfg, &run.model), run.opt.lr, t0);
    tracing::info!(
        epoch,
        loss = m.loss_mean,
        temperature = m.temperature,
        samples_per_s = m.samples_per_s,
        "epoch done"
    );
    Ok(m)
}

/// Why a training step did not step: an error, or a loss or gradient that is not finite.
enum StepError {
    Train(TrainError),
    Diverged(crate::optim::Divergence),
}

impl From<TrainError> for StepError {
    fn from(e: TrainError) -> Self {
        StepError::Train(e)
    }
}

/// One optimiser step on `batch` (data-parallel when `dp` is given); its loss and gradient norm.
fn train_step(
    cfg: &TrainConfig,
    run: &mut Run,
    mut dp: Option<&mut DataParallel>,
    batch: &crate::data::Batch,
) -> Result<(f64, f64), StepError> {
    if let Some(dp) = dp.as_deref_mut() {
        dp.broadcast_buffers(&run.vs)?;
    }
    let images = batch.images.to_device(run.device);
    let st = batch.state.to_device(run.device);
    let ac = batch.action.to_device(run.device);
    let stepped = match dp {
        _ if cfg.objective == Objective::Simclr => {
            let loss = simclr::batch_loss(
                &run.model,
                &st,
                cfg.simclr_loss(),
                cfg.simclr_noise_var,
                true,
            );
            run.opt.guarded_step(&loss, cfg.grad_clip)
        }
        Some(dp) => {
            let loss = dp.batch_loss(&run.model, &images, &st, &ac)?;
            dp.step(&mut run.opt, &loss, cfg.grad_clip)?
        }
        None => {
            let e = run.model.forward(&images, &st, &ac, true);
            run.opt.guarded_step(&run.model.loss(&e), cfg.grad_clip)
        }
    };
    stepped.map_err(StepError::Diverged)
}

/// The running sums of one epoch.
struct EpochTally {
    steps: u64,
    samples: u64,
    loss_sum: f64,
    loss_last: f64,
    grad_norm_sum: f64,
    losses: Vec<f64>,
    /// Seconds the step waited for the loader.
    wait: f64,
}

impl EpochTally {
    fn new(steps_per_epoch: u64) -> EpochTally {
        EpochTally {
            steps: 0,
            samples: 0,
            loss_sum: 0.0,
            loss_last: f64::NAN,
            grad_norm_sum: 0.0,
            losses: Vec::with_capacity(steps_per_epoch as usize),
            wait: 0.0,
        }
    }

    fn add(&mut self, samples: u64, loss: f64, grad_norm: f64) {
        self.steps += 1;
        self.samples += samples;
        self.loss_sum += loss;
        self.loss_last = loss;
        self.grad_norm_sum += grad_norm;
        self.losses.push(loss);
    }

    fn metrics(self, epoch: usize, temperature: f64, lr: f64, t0: Instant) -> EpochMetrics {
        let seconds = t0.elapsed().as_secs_f64();
        EpochMetrics {
            epoch,
            steps: self.steps,
            samples: self.samples,
            loss_mean: self.loss_sum / self.steps as f64,
            loss_last: self.loss_last,
            temperature,
            lr,
            grad_norm_mean: self.grad_norm_sum / self.steps as f64,
            seconds,
            samples_per_s: self.samples as f64 / seconds.max(1e-9),
            loader_wait_s: self.wait,
            losses: self.losses,
        }
    }
}

/// The temperature of the run's loss (1 under the authors' SimCLR loss, which has none).
fn temperature(cfg: &TrainConfig, model: &Mcrl) -> f64 {
    match cfg.objective {
        Objective::Mcrl4or => model.temperature(),
        Objective::Simclr => simclr::temperature(model, cfg.simclr_loss()),
    }
}

fn progress_bar(on: bool, steps: u64, epoch: usize, epochs: usize) -> indicatif::ProgressBar {
    if !on {
        return indicatif::ProgressBar::hidden();
    }
    let pb = indicatif::ProgressBar::new(steps);
    let style = indicatif::ProgressStyle::with_template(
        "{prefix} [{elapsed_precise}] {bar:30} {pos}/{len} {msg}",
    )
    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
    pb.set_style(style);
    pb.set_prefix(format!("epoch {}/{epochs}", epoch + 1));
    pb
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_is_linear_then_constant() {
        let c = TrainConfig::new("/tmp/x", "m");
        assert!((c.lr_at(0) - 1e-4).abs() < 1e-12);
        assert!((c.lr_at(5) - 5.5e-4).abs() < 1e-12);
        assert!((c.lr_at(10) - 1e-3).abs() < 1e-12);
        assert!((c.lr_at(19) - 1e-3).abs() < 1e-12);
        assert_eq!(c.grad_clip, None);
        assert_eq!(c.shuffle, Shuffle::Full);
        // The reference ran a constant 1e-4 for 10 epochs.
        let r = TrainConfig::for_arch("/tmp/x", "m", Arch::Reference);
        assert_eq!(r.epochs, 10);
        assert!((0..10).all(|e| (r.lr_at(e) - 1e-4).abs() < 1e-12));
        assert!(!r.model_config().imagenet_norm);
        assert!(r.validate().is_ok());
    }

    #[test]
    fn settings_that_do_not_apply_to_the_reference_are_refused() {
        let mut r = TrainConfig::for_arch("/tmp/x", "m", Arch::Reference);
        r.vision = VisionPreset::SwinNano;
        assert!(matches!(r.validate(), Err(TrainError::Config(m)) if m.contains("swin-t")));
        let mut r = TrainConfig::for_arch("/tmp/x", "m", Arch::Reference);
        r.imagenet_norm = true;
        assert!(matches!(r.validate(), Err(TrainError::Config(m)) if m.contains("ImageNet")));
        let mut p = TrainConfig::new("/tmp/x", "m");
        p.grad_clip = Some(0.0);
        assert!(p.validate().is_err());
    }

    #[test]
    fn devices_parse() {
        assert_eq!(parse_device("cpu").ok(), Some(Device::Cpu));
        assert!(parse_device("tpu").is_err());
        assert!(parse_device("auto").is_ok());
        if !tch::Cuda::is_available() {
            assert!(parse_device("cuda:0").is_err());
        }
    }
}
