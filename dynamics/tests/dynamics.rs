//! End-to-end tests of the dynamics job on real stores written here (frames from the synth
//! crate's simulation, catalog rows, a tiny MCRL4OR model): the synthetic task is honest (a KBM
//! fitted on every terrain errs clearly more on mud), the stored predictions reproduce the
//! reported metric when recomputed independently from the Parquet files, the frozen encoder
//! is bit-for-bit unchanged by training, resume continues, and bad input is refused clearly.
//! Models and data are tiny: these run on 2 CPU cores in seconds.

mod common;

use std::collections::HashMap;
use std::fs::File;

use arrow::array::{Array, AsArray};
use arrow::datatypes::{Float32Type, Int32Type, Int64Type};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use mcrl_dynamics::fit_kbm;
use mcrl_dynamics::{evaluate, train, DynTrainConfig, Predictor, PredictorKind};
use mcrl_dynamics::{wrap, yaw_of};
use mcrl_dynamics::{Dataset, Window};
use mcrl_store::Store;
use mcrl_synth::Terrain;
use mcrl_trainer::StateEncoder;

use common::{sim_log, sim_store, tiny_encoder_model, write_log};

fn before_dim(root: &std::path::Path) -> i64 {
    StateEncoder::load(root, "m", tch::Device::Cpu)
        .unwrap()
        .dim()
}

fn quick(root: &std::path::Path, id: &str, p: PredictorKind) -> DynTrainConfig {
    let mut c = DynTrainConfig::new(root, id, p);
    c.device = "cpu".into();
    c.stride_s = 1.0;
    c.epochs = 2;
    c.progress = false;
    c.torch_threads = Some(1);
    c
}

/// The KBM's mean final-step heading error (rad) and position error (m) over the samples of
/// `logs` (2 s history, 2 s horizon).
fn kbm_errors(fit: &mcrl_dynamics::KbmParams, logs: &[mcrl_store::LogFrames]) -> (f64, f64) {
    let w = Window::from_seconds(2.0, 2.0, 0.5).unwrap();
    let d = Dataset::cut(logs.to_vec(), w);
    let (mut yaw, mut pos) = (0.0, 0.0);
    for i in 0..d.len() {
        let inp = d.input(i);
        let a = inp.anchor();
        let p = *fit.rollout(&inp, 0.025).unwrap().last().unwrap();
        let t = a.to_rel(d.truth(i).last().unwrap());
        let y = |q: &[f64; 7]| yaw_of([q[3], q[4], q[5], q[6]]);
        yaw += wrap(y(&p) - y(&t)).abs();
        pos += ((p[0] - t[0]).powi(2) + (p[1] - t[1]).powi(2)).sqrt();
    }
    (yaw / d.len() as f64, pos / d.len() as f64)
}

/// The synthetic task is honest (issue: "a KBM fitted on all terrains has a clear error on
/// slippery terrain"): on mud, the KBM fitted on every terrain turns far more wrongly than a
/// KBM fitted on mud alone, while on packed dirt the two are close. So there is a terrain
/// effect that a model which recognises the terrain from the history can learn.
#[test]
fn a_kbm_fitted_on_every_terrain_errs_clearly_more_on_mud() {
    let mixed: Vec<_> = (0..4)
        .map(|i| sim_log(&format!("m{i}"), 100 + i, 90.0, None))
        .collect();
    let all = fit_kbm(&mixed).unwrap().params;
    let excess = |t: Terrain| {
        let logs: Vec<_> = (0..2)
            .map(|i| sim_log(&format!("{t:?}{i}"), 200 + i, 60.0, Some(t)))
            .collect();
        let own = fit_kbm(&logs).unwrap().params;
        let (ya, pa) = kbm_errors(&all, &logs);
        let (yo, po) = kbm_errors(&own, &logs);
        println!("{t:?}: heading error {ya:.3} rad (own fit {yo:.3}), position {pa:.3} m (own fit {po:.3})");
        ya / yo
    };
    let (dirt, mud) = (excess(Terrain::Dirt), excess(Terrain::Mud));
    println!(
        "heading error of the all-terrain KBM / own-terrain KBM: dirt {dirt:.2}, mud {mud:.2}"
    );
    assert!(
        mud > 2.0 && mud > 1.5 * dirt,
        "dirt {dirt:.2} vs mud {mud:.2}"
    );
}

/// Reads the predictions Parquet with the parquet crate alone and scores it against the frames
/// Parquet files, by hand.
fn rmse_from_parquet(root: &std::path::Path, model: &str) -> (f64, f64, usize) {
    let mut frames: HashMap<(String, i64), [f64; 7]> = HashMap::new();
    for entry in std::fs::read_dir(root.join("frames")).unwrap() {
        let dir = entry.unwrap().path();
        for f in std::fs::read_dir(&dir).unwrap() {
            let r =
                ParquetRecordBatchReaderBuilder::try_new(File::open(f.unwrap().path()).unwrap())
                    .unwrap()
                    .build()
                    .unwrap();
            for b in r {
                let b = b.unwrap();
                let log = b
                    .column_by_name("log_id")
                    .unwrap()
                    .as_string::<i32>()
                    .clone();
                let t = b
                    .column_by_name("t_ns")
                    .unwrap()
                    .as_primitive::<Int64Type>()
                    .clone();
                let cols: Vec<_> = [
                    "pos_x", "pos_y", "pos_z", "quat_x", "quat_y", "quat_z", "quat_w",
                ]
                .iter()
                .map(|c| {
                    b.column_by_name(c)
                        .unwrap()
                        .as_primitive::<Float32Type>()
                        .clone()
                })
                .collect();
                for i in 0..b.num_rows() {
                    if cols[0].is_null(i) {
                        continue;
                    }
                    let mut p = [0f64; 7];
                    for c in 0..7 {
                        p[c] = cols[c].value(i) as f64;
                    }
                    let n = (p[3] * p[3] + p[4] * p[4] + p[5] * p[5] + p[6] * p[6]).sqrt();
                    for v in &mut p[3..] {
                        *v /= n;
                    }
                    frames.insert((log.value(i).to_string(), t.value(i)), p);
                }
            }
        }
    }
    let pred_dir = root
        .join("dynamics")
        .join(format!("model={model}"))
        .join("predictions");
    let (mut se, mut se_pos, mut n) = (0.0, 0.0, 0usize);
    for entry in std::fs::read_dir(pred_dir).unwrap() {
        for f in std::fs::read_dir(entry.unwrap().path()).unwrap() {
            let r =
                ParquetRecordBatchReaderBuilder::try_new(File::open(f.unwrap().path()).unwrap())
                    .unwrap()
                    .build()
                    .unwrap();
            for b in r {
                let b = b.unwrap();
                let log = b
                    .column_by_name("log_id")
                    .unwrap()
                    .as_string::<i32>()
                    .clone();
                let t = b
                    .column_by_name("t_ns")
                    .unwrap()
                    .as_primitive::<Int64Type>()
                    .clone();
                let step = b
                    .column_by_name("step")
                    .unwrap()
                    .as_primitive::<Int32Type>()
                    .clone();
                let pred = b
                    .column_by_name("pred")
                    .unwrap()
                    .as_fixed_size_list()
                    .clone();
                assert_eq!(pred.value_length(), 7);
                for i in 0..b.num_rows() {
                    assert!(step.value(i) >= 1);
                    let truth = frames[&(log.value(i).to_string(), t.value(i))];
                    let v = pred.value(i);
                    let v = v.as_primitive::<Float32Type>();
                    let p: Vec<f64> = (0..7).map(|c| v.value(c) as f64).collect();
                    let pos: f64 = (0..3).map(|c| (p[c] - truth[c]).powi(2)).sum();
                    let qd: f64 = (3..7).map(|c| (p[c] - truth[c]).powi(2)).sum();
                    let qs: f64 = (3..7).map(|c| (p[c] + truth[c]).powi(2)).sum();
                    se += pos + qd.min(qs);
                    se_pos += pos;
                    n += 1;
                }
            }
        }
    }
    ((se / (7 * n) as f64).sqrt(), (se_pos / n as f64).sqrt(), n)
}

#[test]
fn kbm_predictions_in_parquet_reproduce_the_reported_metric() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    sim_store(root, 3, 1, 40.0);
    let rep = train(&quick(root, "kbm", PredictorKind::Kbm)).unwrap();
    let row = rep
        .report
        .rows
        .iter()
        .find(|r| r.model_id.as_deref() == Some("kbm"))
        .unwrap();
    let (rmse, pos, n) = rmse_from_parquet(root, "kbm");
    assert_eq!(n, rep.test_samples * 80);
    assert!(
        (rmse - row.metrics.rmse_pooled).abs() < 1e-6,
        "{rmse} vs {}",
        row.metrics.rmse_pooled
    );
    assert!(
        (pos - row.metrics.pos_rmse_m).abs() < 1e-6,
        "{pos} vs {}",
        row.metrics.pos_rmse_m
    );
    // Every predictions file carries the model's three figures in its key-value metadata.
    let file = root.join(format!(
        "dynamics/model=kbm/predictions/log={}/part-0.parquet",
        rep.report.logs[0]
    ));
    let kv = mcrl_store::key_value_metadata(&file).unwrap();
    let meta: serde_json::Value = kv
        .iter()
        .find(|(k, _)| k == mcrl_dynamics::METRICS_METADATA_KEY)
        .map(|(_, v)| serde_json::from_str(v).unwrap())
        .unwrap_or_else(|| panic!("no metrics in {kv:?}"));
    let m = &row.metrics;
    for (key, want) in [
        ("rmse_pooled", m.rmse_pooled),
        ("rmse_tartandrive", m.rmse_tartandrive),
        ("rmse_authors", m.rmse_authors),
    ] {
        let got = meta[key].as_f64().unwrap_or(f64::NAN);
        assert!((got - want).abs() <= 1e-12 * want.abs(), "{key}: {meta}");
    }
    assert_eq!(meta["samples"].as_u64(), Some(rep.test_samples as u64));
    // The KBM beats holding still by far on a moving vehicle.
    let still = rep
        .report
        .rows
        .iter()
        .find(|r| r.method == "hold still")
        .unwrap();
    assert!(row.metrics.rmse_pooled < 0.5 * still.metrics.rmse_pooled);
    println!("{}", rep.report);
}

#[test]
fn the_frozen_encoder_is_bit_for_bit_unchanged_by_training() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    sim_store(root, 2, 1, 30.0);
    tiny_encoder_model(root, "m");
    let weights = root.join("models/m/ckpt/weights.safetensors");
    let before_bytes = std::fs::read(&weights).unwrap();
    let before = StateEncoder::load(root, "m", tch::Device::Cpu)
        .unwrap()
        .parameters();
    assert!(!before.is_empty());

    let mut cfg = quick(root, "gru-m", PredictorKind::Gru);
    cfg.encoder = Some("m".into());
    cfg.net = Some(mcrl_dynamics::NetConfig::Gru {
        hidden: 16,
        action_embed: 8,
    });
    let rep = train(&cfg).unwrap();
    assert_eq!(rep.encoder_unchanged, Some(true));
    assert_eq!(rep.epochs_done, 2);
    assert!(rep.metrics.iter().all(|m| m.loss_mean.is_finite()));

    // Informer with the frozen embedding added to its encoder tokens (d_model = its width).
    let dim = before_dim(root);
    let mut ic = quick(root, "inf-m", PredictorKind::Informer);
    ic.encoder = Some("m".into());
    ic.epochs = 1;
    ic.net = Some(mcrl_dynamics::NetConfig::Informer(
        mcrl_dynamics::InformerConfig {
            d_model: dim,
            n_heads: 2,
            e_layers: 2,
            d_layers: 1,
            d_ff: 32,
            ..mcrl_dynamics::InformerConfig::authors(0, 0)
        },
    ));
    let rep = train(&ic).unwrap();
    assert_eq!(rep.encoder_unchanged, Some(true));
    assert!(rep.metrics.iter().all(|m| m.loss_mean.is_finite()));
    // config.json records the Informer configuration, seq_len and pred_len the window's.
    let text = std::fs::read_to_string(root.join("dynamics/model=inf-m/config.json")).unwrap();
    let net = &serde_json::from_str::<serde_json::Value>(&text).unwrap()["net"];
    assert_eq!(net["kind"], "informer", "{net}");
    assert_eq!(
        (net["seq_len"].as_i64(), net["pred_len"].as_i64()),
        (Some(80), Some(80))
    );
    assert_eq!(
        (net["attn"].as_str(), net["distil"].as_bool()),
        (Some("prob"), Some(true))
    );

    assert_eq!(std::fs::read(&weights).unwrap(), before_bytes);
    let after = StateEncoder::load(root, "m", tch::Device::Cpu).unwrap();
    let after_p = after.parameters();
    assert_eq!(before.len(), after_p.len());
    for ((na, a), (nb, b)) in before.iter().zip(&after_p) {
        assert_eq!(na, nb);
        assert!(a.equal(b), "{na} changed");
    }
    assert!(!after.any_trainable());

    // The stored predictions are what the reloaded model (with the reloaded encoder) predicts
    // (Informer: its ProbSparse samples restart from the same seed every call).
    let store = Store::open_existing(root).unwrap();
    for id in ["gru-m", "inf-m"] {
        let p = Predictor::load(&store, id, "cpu").unwrap();
        let rows = store.dynamics(id).unwrap().read_predictions().unwrap();
        let r0 = &rows[0];
        let win = mcrl_dynamics::stored_window(&store, &r0.log_id, r0.t0_ns, p.window()).unwrap();
        let again = p.predict(std::slice::from_ref(&win.input)).unwrap();
        for r in rows
            .iter()
            .filter(|r| r.log_id == r0.log_id && r.t0_ns == r0.t0_ns)
        {
            let q = again[0][r.step as usize - 1];
            for (c, v) in q.iter().enumerate() {
                assert!(
                    (*v as f32 - r.pred[c]).abs() < 1e-4,
                    "{id}: step {} c {c}",
                    r.step
                );
            }
        }
    }
}

#[test]
fn gru_and_informer_train_resume_and_evaluate_together() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    sim_store(root, 2, 1, 30.0);
    let small_gru = mcrl_dynamics::NetConfig::Gru {
        hidden: 16,
        action_embed: 8,
    };
    let mut g = quick(root, "gru", PredictorKind::Gru);
    g.net = Some(small_gru.clone());
    g.epochs = 1;
    let first = train(&g).unwrap();
    assert_eq!((first.start_epoch, first.epochs_done), (0, 1));
    // Without --resume an existing model is refused; with it, training continues.
    g.epochs = 2;
    let err = train(&g).unwrap_err().to_string();
    assert!(
        err.contains("already exists") && err.contains("--resume"),
        "{err}"
    );
    g.resume = true;
    let second = train(&g).unwrap();
    assert_eq!((second.start_epoch, second.epochs_done), (1, 2));
    assert_eq!(second.metrics.len(), 2);
    // A resume that changes the model is refused.
    let mut other = g.clone();
    other.history_s = 1.0;
    let err = train(&other).unwrap_err().to_string();
    assert!(err.contains("cannot resume"), "{err}");

    let mut i = quick(root, "inf", PredictorKind::Informer);
    // seq_len and pred_len follow the window.
    i.net = Some(mcrl_dynamics::NetConfig::Informer(
        mcrl_dynamics::InformerConfig {
            d_model: 16,
            n_heads: 2,
            e_layers: 2,
            d_layers: 1,
            d_ff: 32,
            ..mcrl_dynamics::InformerConfig::authors(0, 0)
        },
    ));
    i.epochs = 1;
    train(&i).unwrap();
    train(&quick(root, "kbm", PredictorKind::Kbm)).unwrap();

    let store = Store::open_existing(root).unwrap();
    let rep = evaluate(&store, "gru", &["kbm".into(), "inf".into()]).unwrap();
    let methods: Vec<&str> = rep.rows.iter().map(|r| r.method.as_str()).collect();
    assert_eq!(
        methods,
        vec![
            "hold still",
            "constant velocity",
            "KBM",
            "TartanDrive",
            "Informer, no encoder"
        ]
    );
    assert!(rep.rows.iter().all(|r| r.metrics.samples == rep.samples));
    assert!(rep.rows.iter().all(|r| r.metrics.per_step.len() == 80));
    let text = rep.to_string();
    assert!(text.contains("1.1638") && text.contains("0.1674"), "{text}");
    assert!(text.contains("order"), "{text}");
    // Per-step and overall figures agree: the overall MSE is the mean of the per-step MSEs.
    for r in &rep.rows {
        let m = &r.metrics;
        let mean_sq: f64 = m
            .per_step
            .iter()
            .map(|s| s.rmse_pooled.powi(2))
            .sum::<f64>()
            / m.per_step.len() as f64;
        assert!((mean_sq.sqrt() - m.rmse_pooled).abs() < 1e-9);
    }
}

#[test]
fn bad_input_is_refused_with_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();

    // An empty store, then one whose catalog lists logs without frames.
    Store::open(root).unwrap();
    let err = train(&quick(root, "k", PredictorKind::Kbm))
        .unwrap_err()
        .to_string();
    assert!(err.contains("catalog lists no logs"), "{err}");
    let store = Store::open(root).unwrap();
    let f = sim_log("noframes", 1, 10.0, None);
    write_log(&store, &f, "train", false);
    let err = train(&quick(root, "k", PredictorKind::Kbm))
        .unwrap_err()
        .to_string();
    assert!(err.contains("no frames"), "{err}");

    // A history longer than the encoder's 6 s window.
    let mut c = quick(root, "g", PredictorKind::Gru);
    c.encoder = Some("m".into());
    c.history_s = 7.0;
    let err = train(&c).unwrap_err().to_string();
    assert!(
        err.contains("longer than the encoder's window of 6 s"),
        "{err}"
    );
    // A KBM with an encoder, a window that is not whole frames.
    let mut c = quick(root, "k", PredictorKind::Kbm);
    c.encoder = Some("m".into());
    assert!(train(&c)
        .unwrap_err()
        .to_string()
        .contains("uses no encoder"));
    let mut c = quick(root, "k", PredictorKind::Kbm);
    c.horizon_s = 0.01;
    assert!(train(&c).unwrap_err().to_string().contains("--horizon-s"));

    // Logs shorter than one sample.
    let short = tempfile::tempdir().unwrap();
    let s = Store::open(short.path()).unwrap();
    write_log(&s, &sim_log("a", 1, 3.0, None), "train", true);
    write_log(&s, &sim_log("b", 2, 3.0, None), "test", true);
    let err = train(&quick(short.path(), "k", PredictorKind::Kbm))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("no sample of 2 s history + 2 s horizon fits"),
        "{err}"
    );

    // A model id that does not exist, for evaluation and prediction.
    let err = evaluate(&s, "nope", &[]).unwrap_err().to_string();
    assert!(err.contains("dynamics model nope does not exist"), "{err}");
    let err = Predictor::load(&s, "nope", "cpu").unwrap_err().to_string();
    assert!(err.contains("does not exist"), "{err}");
    assert!(s.dynamics("../evil").is_err());
}
