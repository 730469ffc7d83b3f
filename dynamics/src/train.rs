//! `mcrl dynamics train`: cut the samples of the catalog's train and test logs from the
//! `frames` table, fit (KBM) or train (GRU, Informer; Adam, batch 64, a checkpoint per epoch
//! and `--resume`) a predictor, then predict every test sample and write the predictions and
//! the evaluation report into `dynamics/model=<id>/`.
//!
//! With `--encoder M`, MCRL4OR model M's locomotion encoder is loaded frozen (no gradient, eval
//! mode, its variables outside the optimiser's reach); because it is frozen, the embeddings of
//! the train samples are computed once. At the end its variables are compared bit for bit with
//! what was loaded, and a difference is an error.

use std::path::PathBuf;
use std::time::Instant;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use mcrl_schemas::channels::{N_ACTION, N_STATE, WINDOW_FRAMES};
use mcrl_store::{DynamicsDir, DynamicsFile, LogFrames, PredictionRow, Store};
use mcrl_trainer::save_checkpoint;
use mcrl_trainer::Adam;
use mcrl_trainer::StateEncoder;

use crate::error::DynError;
use crate::eval::{evaluate_predictions, metrics_metadata, Report};
use crate::features::{history_features, relative_targets, Normaliser, N_FEAT};
use crate::geometry::POSE_LEN;
use crate::kbm::{self, KbmFit, KbmParams};
use crate::model::{EpochMetrics, ModelFile, PredictorKind, TrainState};
use crate::nets::{DynamicsNet, NetConfig, NetInput};
use crate::predictor::{read_model_file, Inner, NetParts, Predictor};
use crate::sample::{Dataset, Window};

/// Everything `mcrl dynamics train` can set; [`DynTrainConfig::new`] holds the defaults.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DynTrainConfig {
    pub store: PathBuf,
    pub model_id: String,
    pub predictor: PredictorKind,
    /// MCRL4OR model whose frozen locomotion encoder feeds the network.
    pub encoder: Option<String>,
    pub history_s: f64,
    pub horizon_s: f64,
    pub stride_s: f64,
    pub epochs: usize,
    pub batch_size: usize,
    pub lr: f64,
    /// KBM integration step (s).
    pub dt: f64,
    pub seed: u64,
    pub resume: bool,
    pub device: String,
    pub train_splits: Vec<String>,
    pub test_splits: Vec<String>,
    pub grad_clip: Option<f64>,
    /// libtorch intra-op threads (None: libtorch's default, one per core).
    pub torch_threads: Option<usize>,
    /// Network sizes (None: the predictor's defaults).
    pub net: Option<NetConfig>,
    pub progress: bool,
}

/// The defaults of `mcrl dynamics train`: [`DynTrainConfig::new`] starts from them, and the
/// command line shows and reads them from here.
impl DynTrainConfig {
    /// TartanDrive's 2 s (the paper also reports 4).
    pub const DEFAULT_HISTORY_S: f64 = 2.0;
    pub const DEFAULT_HORIZON_S: f64 = 2.0;
    pub const DEFAULT_STRIDE_S: f64 = 0.25;
    /// The paper fine-tunes 240 epochs.
    pub const DEFAULT_EPOCHS: usize = 240;
    pub const DEFAULT_BATCH_SIZE: usize = 64;
    pub const DEFAULT_LR: f64 = 1e-3;
    /// One 25 ms frame.
    pub const DEFAULT_DT: f64 = 0.025;
    pub const DEFAULT_SEED: u64 = 0;
    pub const DEFAULT_DEVICE: &'static str = "auto";
    pub const DEFAULT_TRAIN_SPLIT: &'static str = "train";
    pub const DEFAULT_TEST_SPLIT: &'static str = "test";
    pub const DEFAULT_GRAD_CLIP: f64 = 1.0;
    // The networks are small: one libtorch thread beats several that spin-wait for cores
    // other jobs hold (16 s against 215 s per GRU epoch on a loaded 2-core VM).
    pub const DEFAULT_TORCH_THREADS: usize = 1;
}

impl DynTrainConfig {
    pub fn new(
        store: impl Into<PathBuf>,
        model_id: impl Into<String>,
        predictor: PredictorKind,
    ) -> Self {
        Self {
            store: store.into(),
            model_id: model_id.into(),
            predictor,
            encoder: None,
            history_s: Self::DEFAULT_HISTORY_S,
            horizon_s: Self::DEFAULT_HORIZON_S,
            stride_s: Self::DEFAULT_STRIDE_S,
            epochs: Self::DEFAULT_EPOCHS,
            batch_size: Self::DEFAULT_BATCH_SIZE,
            lr: Self::DEFAULT_LR,
            dt: Self::DEFAULT_DT,
            seed: Self::DEFAULT_SEED,
            resume: false,
            device: Self::DEFAULT_DEVICE.into(),
            train_splits: vec![Self::DEFAULT_TRAIN_SPLIT.into()],
            test_splits: vec![Self::DEFAULT_TEST_SPLIT.into()],
            grad_clip: Some(Self::DEFAULT_GRAD_CLIP),
            torch_threads: Some(Self::DEFAULT_TORCH_THREADS),
            net: None,
            progress: true,
        }
    }

    fn validate(&self) -> Result<Window, DynError> {
        let w = Window::from_seconds(self.history_s, self.horizon_s, self.stride_s)?;
        let bad = |m: String| Err(DynError::Config(m));
        if self.predictor == PredictorKind::Kbm && self.encoder.is_some() {
            return bad(
                "the KBM uses no encoder; drop --encoder or pick --predictor gru|informer".into(),
            );
        }
        if self.encoder.is_some() && w.history > WINDOW_FRAMES {
            return bad(format!(
                "--history-s {} is longer than the encoder's window of {} s ({WINDOW_FRAMES} frames): the frozen encoder cannot see more",
                self.history_s,
                WINDOW_FRAMES as f64 * crate::sample::FRAME_DT
            ));
        }
        if self.batch_size == 0 || self.epochs == 0 && self.predictor != PredictorKind::Kbm {
            return bad("--batch-size and --epochs must be at least 1".into());
        }
        if self.lr.is_nan() || self.lr <= 0.0 {
            return bad(format!("--lr must be positive, got {}", self.lr));
        }
        KbmParams::substeps(self.dt)?;
        if self.train_splits.is_empty() || self.test_splits.is_empty() {
            return bad("name at least one train and one test split".into());
        }
        Ok(w)
    }

    /// The network's configuration; an Informer's `seq_len` and `pred_len` are the window's.
    fn net_config(&self, w: &Window) -> NetConfig {
        match self.net.clone() {
            Some(NetConfig::Informer(mut c)) => {
                c.seq_len = w.history as i64;
                c.pred_len = w.horizon as i64;
                NetConfig::Informer(c)
            }
            Some(n) => n,
            None if self.predictor == PredictorKind::Informer => {
                NetConfig::informer(w.history, w.horizon)
            }
            None => NetConfig::gru(),
        }
    }
}

/// What a training run did.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DynTrainReport {
    pub model_id: String,
    pub predictor: PredictorKind,
    pub encoder: Option<String>,
    pub device: String,
    pub train_logs: usize,
    pub train_samples: usize,
    pub test_samples: usize,
    pub start_epoch: usize,
    pub epochs_done: usize,
    pub parameters: i64,
    pub kbm: Option<KbmFit>,
    pub metrics: Vec<EpochMetrics>,
    pub predictions: usize,
    /// The frozen encoder's variables compared bit for bit after training (None: no encoder).
    pub encoder_unchanged: Option<bool>,
    pub seconds: f64,
    /// This model's evaluation on its test predictions, with the two reference baselines.
    pub report: Report,
}

/// Epochs a trained network has finished (0 for a KBM or a model without checkpoint).
pub fn epochs_done(store: &Store, model_id: &str) -> Result<usize, DynError> {
    let dir = store.dynamics(model_id)?;
    match dir.folder().checkpoint() {
        Some(c) => Ok(read_state(&c.state)?.epochs_done),
        None => Ok(0),
    }
}

fn read_state(path: &std::path::Path) -> Result<TrainState, DynError> {
    Ok(mcrl_store::ModelDir::read_json(path)?)
}

/// The frames of every catalog log in `splits`, with their ids.
fn load_split(store: &Store, splits: &[String]) -> Result<Vec<LogFrames>, DynError> {
    let root = store.root().display().to_string();
    let catalog = store.catalog()?;
    if catalog.is_empty() {
        return Err(DynError::NoData {
            root,
            reason: "its catalog lists no logs; run `mcrl ingest` first".into(),
        });
    }
    let with_frames = store.frame_logs()?;
    if with_frames.is_empty() {
        return Err(DynError::NoData {
            root,
            reason:
                "it has no frames table (frames/log=<id>/); ingest the logs again with this mcrl"
                    .into(),
        });
    }
    let mut out = Vec::new();
    for e in catalog.iter().filter(|e| splits.contains(&e.split)) {
        if !with_frames.contains(&e.log_id) {
            return Err(DynError::NoData {
                root,
                reason: format!(
                    "log {} is in the catalog (split {}) but has no frames; re-ingest it with --force",
                    e.log_id, e.split
                ),
            });
        }
        out.push(store.read_frames(&e.log_id)?);
    }
    if out.is_empty() {
        let have: std::collections::BTreeSet<&str> =
            catalog.iter().map(|e| e.split.as_str()).collect();
        return Err(DynError::NoData {
            root,
            reason: format!("no log is in split(s) {splits:?} (the catalog has {have:?})"),
        });
    }
    Ok(out)
}

/// The pretraining objective of trained model `model_id` (a clear error when it has none).
fn encoder_objective(
    root: &std::path::Path,
    model_id: &str,
) -> Result<mcrl_trainer::Objective, DynError> {
    use mcrl_trainer::{find_checkpoint, model_dir, read_model_file};
    let dir = model_dir(root, model_id);
    if find_checkpoint(&dir).is_none() {
        return Err(mcrl_trainer::TrainError::NoCheckpoint {
            model_id: model_id.to_string(),
            dir,
        }
        .into());
    }
    Ok(read_model_file(root, model_id)?.model.objective)
}

fn cut(logs: Vec<LogFrames>, w: Window, what: &str, root: &str) -> Result<Dataset, DynError> {
    let d = Dataset::cut(logs, w);
    if d.is_empty() {
        let longest = d
            .logs
            .iter()
            .map(|f| {
                let (mut best, mut run) = (0usize, 0usize);
                for v in &f.valid {
                    run = if *v { run + 1 } else { 0 };
                    best = best.max(run);
                }
                best
            })
            .max()
            .unwrap_or(0);
        return Err(DynError::NoData {
            root: root.to_string(),
            reason: format!(
                "no sample of {} s history + {} s horizon fits in the {what} logs (the longest run of valid frames is {:.2} s)",
                w.history_s(),
                w.horizon_s(),
                longest as f64 * crate::sample::FRAME_DT
            ),
        });
    }
    Ok(d)
}

/// Flat arrays of a dataset: history features, future actions, relative targets.
struct Arrays {
    hist: Vec<f32>,
    fut: Vec<f32>,
    tgt: Vec<f32>,
}

fn arrays(d: &Dataset) -> Arrays {
    let mut a = Arrays {
        hist: Vec::with_capacity(d.len() * d.window.history * N_FEAT),
        fut: Vec::with_capacity(d.len() * d.window.horizon * N_ACTION),
        tgt: Vec::with_capacity(d.len() * d.window.horizon * POSE_LEN),
    };
    for i in 0..d.len() {
        let inp = d.input(i);
        a.hist.extend(history_features(&inp));
        a.fut.extend_from_slice(&inp.future_action);
        a.tgt.extend(relative_targets(&inp.anchor(), &d.truth(i)));
    }
    a
}

/// Embeddings (N, 128) on the CPU of every sample's history, in chunks.
fn embed_all(d: &Dataset, enc: &StateEncoder) -> Result<Tensor, DynError> {
    let h = d.window.history as i64;
    let mut parts = Vec::new();
    for chunk in (0..d.len()).collect::<Vec<_>>().chunks(256) {
        let state: Vec<f32> = chunk
            .iter()
            .flat_map(|&i| d.input(i).history_state().collect::<Vec<_>>())
            .collect();
        let t = Tensor::from_slice(&state).view([chunk.len() as i64, h, N_STATE as i64]);
        parts.push(enc.encode(&t)?.to_device(Device::Cpu));
    }
    Ok(Tensor::cat(&parts, 0))
}

fn write_json<T: Serialize>(dir: &DynamicsDir, f: DynamicsFile, v: &T) -> Result<(), DynError> {
    Ok(dir.folder().write_json(f.name(), v)?)
}

fn write_metrics(dir: &DynamicsDir, m: &[EpochMetrics]) -> Result<(), DynError> {
    let mut csv = String::from("epoch,steps,samples,loss_mean,lr,seconds,samples_per_s\n");
    for e in m {
        csv.push_str(&format!(
            "{},{},{},{:.6},{:.3e},{:.2},{:.1}\n",
            e.epoch, e.steps, e.samples, e.loss_mean, e.lr, e.seconds, e.samples_per_s
        ));
    }
    Ok(dir.folder().write_metrics(m, &csv)?)
}

fn same_tensors(a: &[(String, Tensor)], b: &[(String, Tensor)]) -> bool {
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .all(|((na, ta), (nb, tb))| na == nb && ta.equal(tb))
}

/// The model already in the store, when `cfg` resumes it; an error when it exists and `cfg`
/// does not resume, or when it was trained otherwise than `cfg` asks.
fn previous_model(
    cfg: &DynTrainConfig,
    store: &Store,
    dir: &DynamicsDir,
    window: Window,
) -> Result<Option<ModelFile>, DynError> {
    if !dir.exists() {
        return Ok(None);
    }
    if !cfg.resume {
        return Err(DynError::Config(format!(
            "dynamics model `{}` already exists in {}; pass --resume to continue it, or pick another --model-id",
            cfg.model_id,
            dir.path().display()
        )));
    }
    let p = read_model_file(store, &cfg.model_id)?;
    let same = p.predictor == cfg.predictor
        && p.encoder == cfg.encoder
        && p.window == window
        && (cfg.predictor == PredictorKind::Kbm
            || p.net.as_ref() == Some(&cfg.net_config(&window)));
    if !same {
        return Err(DynError::Config(format!(
            "cannot resume `{}`: it was trained as {} (encoder {:?}, history {} s, horizon {} s, stride {} s), not as asked",
            cfg.model_id,
            p.predictor.name(),
            p.encoder,
            p.window.history_s(),
            p.window.horizon_s(),
            p.window.stride as f64 * crate::sample::FRAME_DT
        )));
    }
    Ok(Some(p))
}

/// The train and test samples, cut from the catalog's splits.
fn datasets(
    cfg: &DynTrainConfig,
    store: &Store,
    window: Window,
) -> Result<(Dataset, Dataset), DynError> {
    let root = store.root().display().to_string();
    let train_logs = load_split(store, &cfg.train_splits)?;
    let test_logs = load_split(store, &cfg.test_splits)?;
    Ok((
        cut(train_logs, window, "train", &root)?,
        cut(test_logs, window, "test", &root)?,
    ))
}

/// The model's `config.json` before fitting: what it is and what it is trained on.
fn model_file(
    cfg: &DynTrainConfig,
    store: &Store,
    window: Window,
    train_ds: &Dataset,
    test_ds: &Dataset,
) -> Result<ModelFile, DynError> {
    let ids = |d: &Dataset| d.logs.iter().map(|f| f.log_id.clone()).collect::<Vec<_>>();
    let encoder_objective = match &cfg.encoder {
        Some(m) => Some(encoder_objective(store.root(), m)?),
        None => None,
    };
    Ok(ModelFile {
        model_id: cfg.model_id.clone(),
        predictor: cfg.predictor,
        encoder: cfg.encoder.clone(),
        encoder_objective,
        window,
        dt: cfg.dt,
        kbm: None,
        net: None,
        normaliser: None,
        train_splits: cfg.train_splits.clone(),
        test_splits: cfg.test_splits.clone(),
        train_logs: ids(train_ds),
        test_logs: ids(test_ds),
        train_samples: train_ds.len(),
        test_samples: test_ds.len(),
        epochs: cfg.epochs,
        batch_size: cfg.batch_size,
        lr: cfg.lr,
        seed: cfg.seed,
        parameters: 0,
    })
}

/// What fitting or training leaves: the predictor, its training state, the epoch it started
/// from and whether the frozen encoder stayed unchanged (None: a KBM, which has none).
struct Trained {
    predictor: Predictor,
    state: TrainState,
    start_epoch: usize,
    encoder_unchanged: Option<bool>,
}

/// Fits the KBM on the train logs' frames.
fn fit_kbm(
    dir: &DynamicsDir,
    file: &mut ModelFile,
    train_ds: &Dataset,
    device: Device,
) -> Result<Trained, DynError> {
    let fit = kbm::fit(&train_ds.logs)?;
    tracing::info!(?fit, "fitted the KBM");
    let params = fit.params;
    file.kbm = Some(fit);
    write_json(dir, DynamicsFile::Config, &*file)?;
    Ok(Trained {
        predictor: Predictor::from_parts(file.clone(), Inner::Kbm(params), device),
        state: TrainState::default(),
        start_epoch: 0,
        encoder_unchanged: None,
    })
}

/// The prediction rows of every test sample (horizon steps 1..=f of each).
fn predict_test(predictor: &Predictor, test_ds: &Dataset) -> Result<Vec<PredictionRow>, DynError> {
    let inputs: Vec<_> = (0..test_ds.len()).map(|i| test_ds.input(i)).collect();
    let poses = predictor.predict(&inputs)?;
    let mut rows = Vec::with_capacity(test_ds.len() * test_ds.window.horizon);
    for (i, traj) in poses.iter().enumerate() {
        for (k, p) in traj.iter().enumerate() {
            rows.push(PredictionRow {
                log_id: test_ds.log_id(i).to_string(),
                t0_ns: test_ds.t0_ns(i),
                step: (k + 1) as i32,
                t_ns: test_ds.t_ns(i, k + 1),
                pred: p.map(|v| v as f32),
            });
        }
    }
    Ok(rows)
}

/// Trains `cfg.model_id`; see the module doc.
pub fn train(cfg: &DynTrainConfig) -> Result<DynTrainReport, DynError> {
    let t_start = Instant::now();
    let window = cfg.validate()?;
    let store = Store::open_existing(&cfg.store)?;
    let dir = store.dynamics(&cfg.model_id)?;
    let previous = previous_model(cfg, &store, &dir, window)?;
    let (train_ds, test_ds) = datasets(cfg, &store, window)?;
    let mut file = model_file(cfg, &store, window, &train_ds, &test_ds)?;
    let device = mcrl_trainer::parse_device(&cfg.device)?;
    let trained = match cfg.predictor {
        PredictorKind::Kbm => fit_kbm(&dir, &mut file, &train_ds, device)?,
        PredictorKind::Gru | PredictorKind::Informer => {
            train_net(cfg, &store, &dir, &mut file, previous, &train_ds, device)?
        }
    };
    let Trained {
        predictor,
        state,
        start_epoch,
        encoder_unchanged,
    } = trained;
    let rows = predict_test(&predictor, &test_ds)?;
    // Scored before they are published, so that their files carry the figures (SPEC §8).
    let report = evaluate_predictions(&store, &cfg.model_id, rows.clone())?;
    let predictions = dir.write_predictions(&rows, &metrics_metadata(&report, &cfg.model_id))?;
    write_json(&dir, DynamicsFile::Report, &report)?;
    Ok(DynTrainReport {
        model_id: cfg.model_id.clone(),
        predictor: cfg.predictor,
        encoder: cfg.encoder.clone(),
        device: format!("{device:?}").to_lowercase(),
        train_logs: train_ds.logs.len(),
        train_samples: train_ds.len(),
        test_samples: test_ds.len(),
        start_epoch,
        epochs_done: state.epochs_done,
        parameters: predictor.file().parameters,
        kbm: predictor.file().kbm.clone(),
        metrics: state.metrics,
        predictions,
        encoder_unchanged,
        seconds: t_start.elapsed().as_secs_f64(),
        report,
    })
}

/// The whole train set as tensors on the CPU, and the loss weights on the device.
struct TrainTensors {
    n: i64,
    hist: Tensor,
    fut: Tensor,
    tgt: Tensor,
    /// The frozen encoder's embeddings of every sample's history.
    emb: Option<Tensor>,
    /// Per pose component, `1 / target_std²`.
    weights: Tensor,
}

impl TrainTensors {
    fn new(
        a: Arrays,
        ds: &Dataset,
        norm: &Normaliser,
        emb: Option<Tensor>,
        device: Device,
    ) -> Self {
        let (h, f) = (ds.window.history as i64, ds.window.horizon as i64);
        let n = ds.len() as i64;
        let inv_var: Vec<f32> = norm.target_std.iter().map(|s| 1.0 / (s * s)).collect();
        Self {
            n,
            hist: Tensor::from_slice(&a.hist).view([n, h, N_FEAT as i64]),
            fut: Tensor::from_slice(&a.fut).view([n, f, N_ACTION as i64]),
            tgt: Tensor::from_slice(&a.tgt).view([n, f, POSE_LEN as i64]),
            emb,
            weights: Tensor::from_slice(&inv_var).to_device(device),
        }
    }

    /// The batch of samples `idx` on `device`, and its targets.
    fn batch(&self, idx: &[i64], device: Device) -> (NetInput, Tensor) {
        let ix = Tensor::from_slice(idx);
        let x = NetInput {
            hist: self.hist.index_select(0, &ix).to_device(device),
            fut: self.fut.index_select(0, &ix).to_device(device),
            emb: self
                .emb
                .as_ref()
                .map(|e| e.index_select(0, &ix).to_device(device)),
        };
        (x, self.tgt.index_select(0, &ix).to_device(device))
    }
}

/// Continues the model's last checkpoint into `vs` and `opt` when `cfg` resumes.
fn resume(
    cfg: &DynTrainConfig,
    dir: &DynamicsDir,
    vs: &mut VarStore,
    opt: &mut Adam,
) -> Result<TrainState, DynError> {
    let Some(files) = dir.folder().checkpoint().filter(|_| cfg.resume) else {
        return Ok(TrainState::default());
    };
    let state = read_state(&files.state)?;
    vs.load(&files.weights).map_err(|e| DynError::BadModel {
        model_id: cfg.model_id.clone(),
        reason: format!("{} does not fit the network: {e}", files.weights.display()),
    })?;
    opt.load(&files.optimizer, state.adam_step)?;
    tracing::info!(model = %cfg.model_id, epochs_done = state.epochs_done, "resuming");
    Ok(state)
}

/// One epoch over the train set in a seeded order; its metrics.
fn run_epoch(
    cfg: &DynTrainConfig,
    net: &DynamicsNet,
    opt: &mut Adam,
    data: &TrainTensors,
    epoch: usize,
    state: &mut TrainState,
) -> Result<EpochMetrics, DynError> {
    let t0 = Instant::now();
    let device = data.weights.device();
    let mut order: Vec<i64> = (0..data.n).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(
        cfg.seed.wrapping_mul(1_000_003).wrapping_add(epoch as u64),
    ));
    let bs = cfg.batch_size;
    let pb = progress(
        cfg.progress,
        order.len().div_ceil(bs) as u64,
        epoch,
        cfg.epochs,
    );
    let (mut steps, mut loss_sum) = (0u64, 0f64);
    for idx in order.chunks(bs) {
        let (x, tgt) = data.batch(idx, device);
        let pred = net.forward_t(&x, true)?;
        let loss = ((pred - tgt).square() * &data.weights).mean(Kind::Float);
        let (lv, _) = opt
            .guarded_step(&loss, cfg.grad_clip)
            .map_err(|d| DynError::NonFinite {
                epoch,
                step: state.global_step,
                what: d.what,
                value: d.value,
            })?;
        state.global_step += 1;
        steps += 1;
        loss_sum += lv;
        pb.set_message(format!("loss {lv:.4}"));
        pb.inc(1);
    }
    pb.finish_and_clear();
    let seconds = t0.elapsed().as_secs_f64();
    Ok(EpochMetrics {
        epoch,
        steps,
        samples: data.n as u64,
        loss_mean: loss_sum / steps.max(1) as f64,
        lr: opt.lr,
        seconds,
        samples_per_s: data.n as f64 / seconds.max(1e-9),
    })
}

/// Whether the frozen encoder's variables are what was loaded (an error when they are not).
fn check_frozen(
    cfg: &DynTrainConfig,
    encoder: Option<&StateEncoder>,
    before: Option<&[(String, Tensor)]>,
) -> Result<bool, DynError> {
    let (Some(e), Some(before)) = (encoder, before) else {
        return Ok(true);
    };
    if same_tensors(before, &e.parameters()) && !e.any_trainable() {
        return Ok(true);
    }
    Err(DynError::BadModel {
        model_id: cfg.model_id.clone(),
        reason: format!(
            "the frozen encoder of {} changed during training",
            e.model_id()
        ),
    })
}

/// Trains a GRU or Informer network: normaliser, frozen embeddings, network, optimiser (from
/// the last checkpoint on `--resume`), then the epochs, a checkpoint after each.
fn train_net(
    cfg: &DynTrainConfig,
    store: &Store,
    dir: &DynamicsDir,
    file: &mut ModelFile,
    previous: Option<ModelFile>,
    ds: &Dataset,
    device: Device,
) -> Result<Trained, DynError> {
    if let Some(n) = cfg.torch_threads {
        tch::set_num_threads(n as i32);
    }
    let a = arrays(ds);
    // Resuming keeps the statistics the weights were trained with.
    let norm = match previous.as_ref().and_then(|p| p.normaliser.clone()) {
        Some(n) => n,
        None => Normaliser::fit(&a.hist, &a.tgt, ds.window.horizon),
    };
    let encoder = match &cfg.encoder {
        Some(m) => Some(StateEncoder::load(store.root(), m, device)?),
        None => None,
    };
    let frozen_before = encoder.as_ref().map(|e| e.parameters());
    let emb = encoder.as_ref().map(|e| embed_all(ds, e)).transpose()?;
    let data = TrainTensors::new(a, ds, &norm, emb, device);

    let net_cfg = cfg.net_config(&ds.window);
    tch::manual_seed(cfg.seed as i64);
    let mut vs = VarStore::new(device);
    let net = DynamicsNet::new(
        &vs.root(),
        &net_cfg,
        &norm,
        encoder.as_ref().map(|e| e.dim()),
    )?;
    // ProbSparse key samples: a stream from --seed (restarted, not continued, on --resume).
    net.reseed(cfg.seed);
    let mut opt = Adam::new(&vs, cfg.lr);
    let mut state = resume(cfg, dir, &mut vs, &mut opt)?;
    file.net = Some(net_cfg);
    file.normaliser = Some(norm);
    file.parameters = vs
        .trainable_variables()
        .iter()
        .map(|t| t.numel() as i64)
        .sum();
    write_json(dir, DynamicsFile::Config, &*file)?;

    let start_epoch = state.epochs_done;
    for epoch in start_epoch..cfg.epochs {
        let m = run_epoch(cfg, &net, &mut opt, &data, epoch, &mut state)?;
        tracing::info!(
            epoch,
            loss = m.loss_mean,
            samples_per_s = m.samples_per_s,
            "epoch done"
        );
        state.metrics.push(m);
        state.epochs_done = epoch + 1;
        state.adam_step = opt.step;
        save_checkpoint(dir.folder(), &vs, &opt, &state)?;
        write_metrics(dir, &state.metrics)?;
    }
    let unchanged = check_frozen(cfg, encoder.as_ref(), frozen_before.as_deref())?;
    vs.freeze();
    let parts = NetParts {
        _vs: vs,
        net,
        encoder,
    };
    Ok(Trained {
        predictor: Predictor::from_parts(file.clone(), Inner::Net(Box::new(parts)), device),
        state,
        start_epoch,
        encoder_unchanged: Some(unchanged),
    })
}

fn progress(on: bool, steps: u64, epoch: usize, epochs: usize) -> indicatif::ProgressBar {
    use std::io::IsTerminal;
    if !on || !std::io::stderr().is_terminal() {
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
