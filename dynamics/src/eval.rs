//! `mcrl dynamics eval`: the paper's Table 2 from the store alone. Each model's stored test
//! predictions are joined with the `frames` table on (log, `t_ns`) and scored with
//! [`crate::metrics`]; "hold still" and "constant velocity" are computed on the same samples
//! from the frames. All models of one report are scored on the samples they all predicted
//! (the intersection of their (log, `t0_ns`) keys), so their numbers are comparable.
//!
//! Every row carries the three combined figures of [`crate::metrics`] (`rmse_pooled`,
//! `rmse_tartandrive`, `rmse_authors`); a paper figure is printed only beside the metric that
//! produced it (KBM and GRU: TartanDrive's evaluation; MCRL4OR rows: the authors' `exp.py`).
//! A predictor whose frozen encoder was pretrained with `--objective simclr` is its own row,
//! "SimCLR single-modal" (the appendix's baseline: 0.0393 with the Informer), beside the
//! MCRL4OR one.

use std::collections::{BTreeMap, HashMap};
use std::fmt;

use serde::{Deserialize, Serialize};

use mcrl_schemas::channels::{ACTION_CHANNELS, N_ACTION, N_CHANNELS};
use mcrl_store::{LogFrames, PredictionRow, Store};
use mcrl_trainer::Objective;

use crate::error::DynError;
use crate::geometry::{frame_pose, Pose};
use crate::metrics::{Accum, Metrics, AUTHORS_BATCH};
use crate::model::{ModelFile, PredictorKind};
use crate::predictor::{baseline_poses, read_model_file};
use crate::sample::{contiguous, SampleInput};

/// How the figures of the table are formed (also printed and written in the JSON).
pub const RMSE_DEFINITION: &str =
    "over the 7 pose components (x y z in m, qx qy qz qw; quaternions compared up to sign): \
     pooled = sqrt(mean over test samples, horizon steps and components of the squared error); \
     tartandrive = sqrt(mean over samples of the final step's squared error summed over the \
     components) (TartanDrive's evaluation/eval_prob_world_model.py); authors = the mean over \
     batches of 64 samples (in log, t0_ns order; the last partial) of sqrt(mean over the \
     batch, steps and components) (the authors' exp.py finetune_eval, averaged in main.py); \
     pos = sqrt(mean |p̂ − p|²) in m, orient = sqrt(mean |q̂ − q|²) and its RMS angle in degrees";

/// The Parquet key-value metadata key of the predictions' metrics (a JSON object).
pub const METRICS_METADATA_KEY: &str = "mcrl.dynamics.metrics";

/// A figure of the paper's Table 2 and the metric whose definition produced it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PaperFigure {
    /// `rmse_tartandrive` or `rmse_authors` (a field of [`Metrics`]).
    pub metric: String,
    pub value: f64,
    /// The history m (s) it was measured with (TartanDrive test set, horizon n = 2 s).
    pub history_s: f64,
}

/// One line of the report.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Row {
    pub method: String,
    pub backbone: String,
    /// The dynamics model (None for the two reference baselines).
    pub model_id: Option<String>,
    pub predictor: Option<PredictorKind>,
    pub encoder: Option<String>,
    /// The encoder's pretraining objective (None without an encoder).
    #[serde(default)]
    pub encoder_objective: Option<Objective>,
    pub epochs: Option<usize>,
    /// The paper's Table 2 figures for this method, on TartanDrive (n = 2 s), each with the
    /// metric that produced it.
    pub paper: Vec<PaperFigure>,
    pub paper_epochs: Option<usize>,
    pub metrics: Metrics,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Report {
    pub split: String,
    pub logs: Vec<String>,
    pub samples: usize,
    pub history_s: f64,
    pub horizon_s: f64,
    pub steps: usize,
    pub rmse_definition: String,
    pub rows: Vec<Row>,
    /// Whether GRU + frozen encoder < GRU from scratch < KBM < hold still holds, and why not.
    pub notes: Vec<String>,
}

/// A paper figure of `metric`.
fn figure(metric: &str, value: f64, history_s: f64) -> PaperFigure {
    PaperFigure {
        metric: metric.into(),
        value,
        history_s,
    }
}

/// (method, backbone, paper figures, paper epochs, rank in the table) of a model. The KBM and
/// GRU rows are TartanDrive's (the paper reports them from TartanDrive, whose evaluation
/// script is the final-step metric); the MCRL4OR rows come from the authors' exp.py.
fn describe(f: &ModelFile) -> (String, String, Vec<PaperFigure>, Option<usize>, u8) {
    const TD: &str = "rmse_tartandrive";
    const AUTHORS: &str = "rmse_authors";
    let simclr = f.encoder_objective() == Some(Objective::Simclr);
    match (f.predictor, f.encoder.as_deref()) {
        (PredictorKind::Kbm, _) => (
            "KBM".into(),
            "Mathematical model".into(),
            vec![figure(TD, 1.1638, 4.0)],
            None,
            2,
        ),
        (PredictorKind::Gru, None) => (
            "TartanDrive".into(),
            "GRU".into(),
            vec![figure(TD, 0.1674, 4.0)],
            Some(5000),
            3,
        ),
        // The appendix reports the SimCLR encoder with the Informer only.
        (PredictorKind::Gru, Some(m)) if simclr => (
            format!("SimCLR single-modal ({m})"),
            "GRU".into(),
            Vec::new(),
            None,
            4,
        ),
        (PredictorKind::Gru, Some(m)) => (
            format!("Ours (MCRL4OR {m})"),
            "GRU".into(),
            vec![figure(AUTHORS, 0.0593, 4.0)],
            Some(240),
            5,
        ),
        (PredictorKind::Informer, None) => (
            "Informer, no encoder".into(),
            "Informer".into(),
            Vec::new(),
            None,
            6,
        ),
        // Appendix: "the RMSE of Informer with the pre-trained locomotion state encoder is
        // 0.0393, inferior to 0.0355 of ours" (0.0355 is the m = 4 s figure).
        (PredictorKind::Informer, Some(m)) if simclr => (
            format!("SimCLR single-modal ({m})"),
            "Informer".into(),
            vec![figure(AUTHORS, 0.0393, 4.0)],
            Some(240),
            7,
        ),
        (PredictorKind::Informer, Some(m)) => (
            format!("Ours (MCRL4OR {m})"),
            "Informer".into(),
            vec![figure(AUTHORS, 0.0355, 4.0), figure(AUTHORS, 0.0394, 2.0)],
            Some(240),
            8,
        ),
    }
}

type Key = (String, i64);
/// Per horizon step (index k − 1): the frame time and predicted pose, once read.
type Steps = Vec<Option<(i64, [f32; 7])>>;

/// One model's predictions by sample.
type ByKey = HashMap<Key, Steps>;

/// A model's predictions by sample: per step (1-based, index k − 1) the frame time and pose.
fn predictions_by_sample(
    rows: Vec<PredictionRow>,
    model_id: &str,
    horizon: usize,
) -> Result<HashMap<Key, Steps>, DynError> {
    let mut by: HashMap<Key, Steps> = HashMap::new();
    for r in rows {
        if r.step < 1 || r.step as usize > horizon {
            return Err(DynError::BadModel {
                model_id: model_id.into(),
                reason: format!(
                    "its predictions hold step {} (log {}, t0_ns {}), outside 1..={horizon}",
                    r.step, r.log_id, r.t0_ns
                ),
            });
        }
        let slot = by
            .entry((r.log_id.clone(), r.t0_ns))
            .or_insert_with(|| vec![None; horizon]);
        slot[r.step as usize - 1] = Some((r.t_ns, r.pred));
    }
    Ok(by)
}

/// The SampleInput of the window ending at frame `e` (history `h`, horizon `f`).
fn input_at(frames: &LogFrames, e: usize, h: usize, f: usize) -> SampleInput {
    let mut history = Vec::with_capacity(h * N_CHANNELS);
    for j in e + 1 - h..=e {
        history.extend_from_slice(frames.frame(j));
    }
    let mut future_action = Vec::with_capacity(f * N_ACTION);
    for j in e + 1..=e + f {
        future_action.extend_from_slice(&frames.frame(j)[ACTION_CHANNELS]);
    }
    SampleInput {
        history,
        future_action,
    }
}

/// Scores `model_id` and `baselines` on the test predictions they share (see the module doc).
pub fn evaluate(store: &Store, model_id: &str, baselines: &[String]) -> Result<Report, DynError> {
    evaluate_with(store, model_id, baselines, None)
}

/// Scores `model_id` alone on `rows`, its predictions before they are stored (training
/// writes them with the metrics in their metadata).
pub fn evaluate_predictions(
    store: &Store,
    model_id: &str,
    rows: Vec<PredictionRow>,
) -> Result<Report, DynError> {
    evaluate_with(store, model_id, &[], Some(rows))
}

/// The Parquet key-value metadata of `model_id`'s predictions: its row's figures in `report`
/// (scored on all its predictions), as JSON under [`METRICS_METADATA_KEY`].
pub fn metrics_metadata(report: &Report, model_id: &str) -> Vec<(String, String)> {
    let Some(row) = report
        .rows
        .iter()
        .find(|r| r.model_id.as_deref() == Some(model_id))
    else {
        return Vec::new();
    };
    let m = &row.metrics;
    let value = serde_json::json!({
        "model_id": model_id,
        "samples": m.samples,
        "steps": m.steps,
        "rmse_pooled": m.rmse_pooled,
        "rmse_tartandrive": m.rmse_tartandrive,
        "rmse_authors": m.rmse_authors,
        "authors_batch": AUTHORS_BATCH,
        "authors_batches": m.authors_batches,
        "pos_rmse_m": m.pos_rmse_m,
        "orient_rmse": m.orient_rmse,
        "sample_order": "log_id, t0_ns",
        "definition": RMSE_DEFINITION,
    });
    vec![(METRICS_METADATA_KEY.to_string(), value.to_string())]
}

/// The model files of `model_id` and its baselines (each once), all of one horizon.
fn model_files(
    store: &Store,
    model_id: &str,
    baselines: &[String],
) -> Result<(Vec<String>, Vec<ModelFile>), DynError> {
    let mut ids = vec![model_id.to_string()];
    for b in baselines {
        if !ids.contains(b) {
            ids.push(b.clone());
        }
    }
    let files: Vec<ModelFile> = ids
        .iter()
        .map(|id| read_model_file(store, id))
        .collect::<Result<_, _>>()?;
    let main = &files[0];
    for f in &files[1..] {
        if f.window.horizon != main.window.horizon {
            return Err(DynError::Config(format!(
                "model {} predicts {} steps and {} predicts {}: a report compares one horizon",
                main.model_id, main.window.horizon, f.model_id, f.window.horizon
            )));
        }
    }
    Ok((ids, files))
}

/// Every model's predictions by sample: the main model's rows as given (`own`), or from the
/// store like every baseline's; and the samples all of them predicted completely, in order.
fn common_predictions(
    store: &Store,
    ids: &[String],
    own: Option<Vec<PredictionRow>>,
    horizon: usize,
) -> Result<(Vec<ByKey>, Vec<Key>), DynError> {
    let mut own = own;
    let mut preds = Vec::with_capacity(ids.len());
    for id in ids {
        let rows = match own.take() {
            Some(rows) => rows,
            None => store.dynamics(id)?.read_predictions()?,
        };
        preds.push(predictions_by_sample(rows, id, horizon)?);
    }
    let complete =
        |m: &HashMap<Key, Steps>, k: &Key| m.get(k).is_some_and(|v| v.iter().all(|s| s.is_some()));
    let mut keys: Vec<Key> = preds[0]
        .keys()
        .filter(|k| preds.iter().all(|m| complete(m, k)))
        .cloned()
        .collect();
    keys.sort();
    if keys.is_empty() {
        return Err(DynError::NoData {
            root: store.root().display().to_string(),
            reason: format!(
                "models {ids:?} have no complete test sample in common (different --history-s or --stride-s?)"
            ),
        });
    }
    Ok((preds, keys))
}

/// The frame index of sample `key`'s anchor in `fr`, checked to lie on valid frames with
/// `h` frames of history and `horizon` after.
fn anchor_frame(
    fr: &LogFrames,
    key: &Key,
    model_id: &str,
    h: usize,
    horizon: usize,
) -> Result<usize, DynError> {
    let (log, t0) = key;
    let bad = |why: &str| DynError::BadModel {
        model_id: model_id.to_string(),
        reason: format!("a prediction for log {log}, t0_ns {t0} {why}"),
    };
    let e = fr
        .index_of(*t0)
        .ok_or_else(|| bad("is not anchored on a frame of the log"))?;
    if e + horizon >= fr.len() || e + 1 < h || !contiguous(fr, e + 1 - h, e + 1 + horizon) {
        return Err(bad("does not lie on valid frames of the log"));
    }
    Ok(e)
}

/// One model's predicted poses of a sample anchored at frame `e`, each step checked to be
/// at its frame's time.
fn predicted_poses(
    fr: &LogFrames,
    key: &Key,
    e: usize,
    steps: &Steps,
    model_id: &str,
) -> Result<Vec<Pose>, DynError> {
    let mut poses: Vec<Pose> = Vec::with_capacity(steps.len());
    for (k, s) in steps.iter().enumerate() {
        let Some((t_ns, p)) = s else { continue };
        if *t_ns != fr.t_ns[e + k + 1] {
            return Err(DynError::BadModel {
                model_id: model_id.to_string(),
                reason: format!(
                    "its step {} of log {}, t0_ns {} says t_ns {t_ns}, the frame is at {}",
                    k + 1,
                    key.0,
                    key.1,
                    fr.t_ns[e + k + 1]
                ),
            });
        }
        poses.push(p.map(|v| v as f64));
    }
    Ok(poses)
}

/// The accumulated errors of every model (`ids`, whose files are `files`), then of "hold
/// still" and "constant velocity", over `keys`; and the frames of the logs read.
fn score(
    store: &Store,
    ids: &[String],
    files: &[ModelFile],
    preds: &[HashMap<Key, Steps>],
    keys: &[Key],
) -> Result<(Vec<Accum>, BTreeMap<String, LogFrames>), DynError> {
    let (h, horizon) = (files[0].window.history, files[0].window.horizon);
    let n = files.len();
    let mut frames: BTreeMap<String, LogFrames> = BTreeMap::new();
    let mut acc: Vec<Accum> = (0..n + 2).map(|_| Accum::new(horizon)).collect();
    for key in keys {
        let log = &key.0;
        if !frames.contains_key(log) {
            frames.insert(log.clone(), store.read_frames(log)?);
        }
        let fr = &frames[log];
        let e = anchor_frame(fr, key, &ids[0], h, horizon)?;
        let truth: Vec<Pose> = (1..=horizon).map(|k| frame_pose(fr.frame(e + k))).collect();
        for (mi, m) in preds.iter().enumerate() {
            let poses = predicted_poses(fr, key, e, &m[key], &ids[mi])?;
            acc[mi].add_trajectory(&poses, &truth);
        }
        let input = input_at(fr, e, h, horizon);
        acc[n].add_trajectory(&baseline_poses(&input, false), &truth);
        acc[n + 1].add_trajectory(&baseline_poses(&input, true), &truth);
    }
    Ok((acc, frames))
}

/// A reference baseline's row ("hold still" or "constant velocity").
fn baseline_row(name: &str, metrics: Metrics) -> Row {
    Row {
        method: name.into(),
        backbone: "-".into(),
        model_id: None,
        predictor: None,
        encoder: None,
        encoder_objective: None,
        epochs: None,
        paper: Vec::new(),
        paper_epochs: None,
        metrics,
    }
}

/// The rows of the report in the paper's order: the two reference baselines, then the models.
fn report_rows(store: &Store, files: &[ModelFile], acc: &[Accum]) -> Result<Vec<Row>, DynError> {
    let n = files.len();
    let mut rows: Vec<(u8, Row)> = vec![
        (0, baseline_row("hold still", acc[n].finish())),
        (1, baseline_row("constant velocity", acc[n + 1].finish())),
    ];
    for (i, f) in files.iter().enumerate() {
        let epochs = match f.predictor {
            PredictorKind::Kbm => None,
            _ => Some(crate::train::epochs_done(store, &f.model_id)?),
        };
        let (method, backbone, paper, paper_epochs, rank) = describe(f);
        rows.push((
            rank,
            Row {
                method,
                backbone,
                model_id: Some(f.model_id.clone()),
                predictor: Some(f.predictor),
                encoder: f.encoder.clone(),
                encoder_objective: f.encoder_objective(),
                epochs,
                paper,
                paper_epochs,
                metrics: acc[i].finish(),
            },
        ));
    }
    rows.sort_by_key(|(r, _)| *r);
    Ok(rows.into_iter().map(|(_, r)| r).collect())
}

fn evaluate_with(
    store: &Store,
    model_id: &str,
    baselines: &[String],
    own: Option<Vec<PredictionRow>>,
) -> Result<Report, DynError> {
    let (ids, files) = model_files(store, model_id, baselines)?;
    let main = &files[0];
    let horizon = main.window.horizon;
    let (preds, keys) = common_predictions(store, &ids, own, horizon)?;
    let (acc, frames) = score(store, &ids, &files, &preds, &keys)?;
    let rows = report_rows(store, &files, &acc)?;
    let notes = order_notes(&rows);
    Ok(Report {
        split: main.test_splits.join(","),
        logs: frames.keys().cloned().collect(),
        samples: keys.len(),
        history_s: main.window.history_s(),
        horizon_s: main.window.horizon_s(),
        steps: horizon,
        rmse_definition: RMSE_DEFINITION.into(),
        rows,
        notes,
    })
}

fn order_notes(rows: &[Row]) -> Vec<String> {
    let find = |pred: &dyn Fn(&Row) -> bool| rows.iter().find(|r| pred(r));
    let chain = [
        find(&|r| {
            r.predictor == Some(PredictorKind::Gru)
                && r.encoder_objective == Some(Objective::Mcrl4or)
        }),
        find(&|r| r.predictor == Some(PredictorKind::Gru) && r.encoder.is_none()),
        find(&|r| r.predictor == Some(PredictorKind::Kbm)),
        find(&|r| r.method == "hold still"),
    ];
    let present: Vec<&Row> = chain.iter().flatten().copied().collect();
    if present.len() < 2 {
        return Vec::new();
    }
    let label = |r: &Row| match (&r.model_id, r.predictor, &r.encoder) {
        (Some(id), Some(PredictorKind::Gru), Some(_)) => format!("GRU + frozen encoder ({id})"),
        (Some(id), Some(PredictorKind::Gru), None) => format!("GRU from scratch ({id})"),
        (Some(id), Some(PredictorKind::Kbm), _) => format!("KBM ({id})"),
        _ => r.method.clone(),
    };
    let mut fails = Vec::new();
    for w in present.windows(2) {
        let (a, b) = (w[0], w[1]);
        if a.metrics.rmse_pooled >= b.metrics.rmse_pooled {
            fails.push(format!(
                "{} ({:.4}) is not below {} ({:.4})",
                label(a),
                a.metrics.rmse_pooled,
                label(b),
                b.metrics.rmse_pooled
            ));
        }
    }
    let chain_text = present
        .iter()
        .map(|r| label(r))
        .collect::<Vec<_>>()
        .join(" < ");
    if fails.is_empty() {
        vec![format!("order holds (rmse_pooled): {chain_text}")]
    } else {
        let mut v = vec![format!("order {chain_text} does NOT hold (rmse_pooled):")];
        v.extend(fails);
        v
    }
}

/// The paper's figures of `metric` for a row: the one measured with the row's history when
/// there is one, else all of them ("-" for none).
fn paper_cell(r: &Row, metric: &str, history_s: f64) -> String {
    let figures: Vec<&PaperFigure> = r.paper.iter().filter(|p| p.metric == metric).collect();
    let same: Vec<&&PaperFigure> = figures
        .iter()
        .filter(|p| (p.history_s - history_s).abs() < 1e-9)
        .collect();
    let shown: Vec<String> = if same.is_empty() {
        figures.iter().map(|p| format!("{:.4}", p.value)).collect()
    } else {
        same.iter().map(|p| format!("{:.4}", p.value)).collect()
    };
    if shown.is_empty() {
        "-".into()
    } else {
        shown.join("/")
    }
}

impl Report {
    /// The table: one row per method, the paper's figures beside the metric of each.
    fn write_table(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // The method and model columns are as wide as their longest entries.
        let w = self
            .rows
            .iter()
            .map(|r| r.method.chars().count())
            .max()
            .unwrap_or(0)
            .max(24);
        let wm = self
            .rows
            .iter()
            .filter_map(|r| r.model_id.as_ref().map(|m| m.chars().count()))
            .max()
            .unwrap_or(0)
            .max(14);
        writeln!(
            f,
            "{:<w$} {:<19} {:<wm$} {:>6} {:>8} {:>11} {:>13} {:>8} {:>13} {:>8} {:>8} {:>8} {:>8}",
            "method",
            "backbone",
            "model",
            "epochs",
            "pooled",
            "tartandrive",
            "paper (td)",
            "authors",
            "paper (auth.)",
            "pos m",
            "orient",
            "orient°",
            "paper ep"
        )?;
        for r in &self.rows {
            let m = &r.metrics;
            writeln!(
            f,
            "{:<w$} {:<19} {:<wm$} {:>6} {:>8.4} {:>11.4} {:>13} {:>8.4} {:>13} {:>8.4} {:>8.4} {:>8.3} {:>8}",
            r.method,
            r.backbone,
            r.model_id.as_deref().unwrap_or("-"),
            r.epochs.map_or("-".into(), |e| e.to_string()),
            m.rmse_pooled,
            m.rmse_tartandrive,
            paper_cell(r, "rmse_tartandrive", self.history_s),
            m.rmse_authors,
            paper_cell(r, "rmse_authors", self.history_s),
            m.pos_rmse_m,
            m.orient_rmse,
            m.orient_rmse_deg,
            r.paper_epochs.map_or("-".into(), |e| e.to_string()),
        )?;
        }
        Ok(())
    }

    /// Pooled RMSE (and position RMSE) every 10 horizon steps and at the last, per row.
    fn write_per_step(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "pooled RMSE by horizon step (position RMSE in m in brackets):"
        )?;
        write!(f, "{:>5} {:>6}", "step", "t s")?;
        for r in &self.rows {
            let name = r.model_id.clone().unwrap_or_else(|| r.method.clone());
            write!(f, " {:>20}", truncate(&name, 20))?;
        }
        writeln!(f)?;
        let every = 10.min(self.steps.max(1));
        let mut steps: Vec<usize> = (every..=self.steps).step_by(every).collect();
        if steps.last() != Some(&self.steps) {
            steps.push(self.steps);
        }
        for s in steps {
            write!(f, "{:>5} {:>6.3}", s, s as f64 * crate::sample::FRAME_DT)?;
            for r in &self.rows {
                let m = &r.metrics.per_step[s - 1];
                write!(f, " {:>10.4} ({:>7.3})", m.rmse_pooled, m.pos_rmse_m)?;
            }
            writeln!(f)?;
        }
        Ok(())
    }
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "Dynamics prediction (paper Table 2), split={}: {} samples from {} logs, history {} s, horizon {} s ({} steps at 40 Hz)",
            self.split,
            self.samples,
            self.logs.len(),
            self.history_s,
            self.horizon_s,
            self.steps
        )?;
        writeln!(f, "{}", self.rmse_definition)?;
        writeln!(f)?;
        self.write_table(f)?;
        writeln!(f)?;
        self.write_per_step(f)?;
        writeln!(f)?;
        writeln!(
            f,
            "paper figures (TartanDrive test set, horizon n = 2 s, history m = 4 s; Informer with m = 2 s: 0.0394), each beside the metric that produced it: KBM and GRU from TartanDrive's evaluation (td), MCRL4OR rows from the authors' exp.py (auth.); ours: this store's {} split",
            self.split
        )?;
        for n in &self.notes {
            writeln!(f, "{n}")?;
        }
        Ok(())
    }
}

fn truncate(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_string()
    } else {
        s.chars().take(n - 1).collect::<String>() + "…"
    }
}
