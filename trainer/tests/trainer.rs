//! End-to-end tests of the trainer on tiny synthetic stores written here (CPU, nano preset):
//! training beats random retrieval by a margin an untrained model cannot reach, resume is
//! exact, the NaN guard keeps the last good checkpoint, embeddings are written atomically and
//! read back, and retrieval numbers match a hand computation from Parquet.
//!
//! The data is `mcrl_trainer::synthetic` (see its doc): a working model retrieves each
//! triplet's own state, a "mask a" model only its terrain (rank-10 ≈ 10/32 on 64 test
//! triplets), an untrained one nothing (≈ 10/64).

use std::fs::File;
use std::path::Path;
use std::sync::{Arc, RwLock, RwLockReadGuard, RwLockWriteGuard};

use arrow::array::{ArrayRef, RecordBatch, StringArray};
use parquet::arrow::ArrowWriter;

use mcrl_schemas::tables::embeddings_schema;
use mcrl_store::Store;
use mcrl_trainer::synthetic;
use mcrl_trainer::{
    embed, embed_with, eval_retrieval, read_embeddings, train, EmbedOptions, QueryEncoder, Shuffle,
    TrainConfig, TrainError, VisionPreset,
};

/// The one shard of the first test log of a synthetic store.
fn test_shard(root: &Path) -> std::path::PathBuf {
    Store::at(root)
        .triplets_dir("test", "20211010_00")
        .join(mcrl_store::part_file_name(0))
}

/// Training seeds libtorch's one process-wide generator (init, dropout, drop-path), and cargo
/// runs these tests on threads of one process: a test that wants bit-exact runs must have the
/// generator to itself. The others share it (their checks do not depend on the draws).
static TORCH_RNG: RwLock<()> = RwLock::new(());

fn torch_rng_shared() -> RwLockReadGuard<'static, ()> {
    TORCH_RNG.read().unwrap_or_else(|e| e.into_inner())
}

fn torch_rng_alone() -> RwLockWriteGuard<'static, ()> {
    TORCH_RNG.write().unwrap_or_else(|e| e.into_inner())
}

fn make_store(root: &Path, train_logs: usize, test_logs: usize, per_log: usize) {
    synthetic::make_store(root, train_logs, test_logs, per_log).expect("write a synthetic store");
}

fn nano(root: &Path, id: &str) -> TrainConfig {
    let mut c = TrainConfig::new(root, id);
    c.device = "cpu".into();
    c.vision = VisionPreset::SwinNano;
    c.batch_size = 32;
    c.lr_start = 1e-3;
    c.lr_peak = 1e-3;
    c.warmup_epochs = 0;
    c.shuffle_buffer = 128;
    c.loader_threads = 1;
    c.progress = false;
    c.seed = 7;
    c
}

#[test]
fn training_beats_random_mask_a_and_an_untrained_model() {
    let _rng = torch_rng_shared();
    let dir = tempfile::tempdir().expect("tempdir");
    let root = dir.path();
    make_store(root, 8, 2, 32);

    let mut cfg = nano(root, "ours");
    cfg.epochs = 5;
    let rep = train(&cfg).expect("training runs");
    for m in &rep.metrics {
        println!(
            "epoch {} loss {:.3} {:.1} samples/s, loader wait {:.2}s of {:.2}s",
            m.epoch, m.loss_mean, m.samples_per_s, m.loader_wait_s, m.seconds
        );
    }
    assert_eq!(rep.epochs_done, 5);
    assert_eq!(rep.global_step, 5 * 8);
    let first = rep.metrics[0].loss_mean;
    let last = rep.metrics.last().map(|m| m.loss_mean).unwrap_or(f64::NAN);
    assert!(last < first * 0.7, "loss {first} -> {last}");
    let emb = rep
        .embed
        .as_ref()
        .expect("embeddings written after training");
    assert_eq!(emb.rows, 320);

    let mut masked = nano(root, "mask-a");
    masked.epochs = 5;
    masked.mask_action = true;
    train(&masked).expect("mask-a training runs");

    let mut untrained = nano(root, "untrained");
    untrained.epochs = 1;
    untrained.lr_start = 1e-12;
    untrained.lr_peak = 1e-12;
    train(&untrained).expect("a no-op run");

    let report = eval_retrieval(root, "ours", Some("mask-a"), "test").expect("eval");
    println!("{report}");
    assert_eq!(report.n, 64);
    // random rank-10 = 10/64 = 15.6 %.
    let k10 = 2;
    assert_eq!(report.ks[k10], 10);
    assert!((report.random[k10] - 10.0 / 64.0).abs() < 1e-12);
    let ours = (
        report.scores.locomotion_to_scene[k10],
        report.scores.scene_to_locomotion[k10],
    );
    assert!(ours.0 >= 0.5 && ours.1 >= 0.5, "rank-10 {ours:?}");
    let b = report.baseline.as_ref().expect("baseline scores");
    assert!(ours.0 > b.scores.locomotion_to_scene[k10], "{b:?}");
    assert!(ours.1 > b.scores.scene_to_locomotion[k10], "{b:?}");

    let control = eval_retrieval(root, "untrained", None, "test").expect("eval untrained");
    assert!(
        control.scores.locomotion_to_scene[k10] < 0.5
            && control.scores.scene_to_locomotion[k10] < 0.5,
        "an untrained model passes the bound: {control:?}"
    );
    assert!(root.join("models/ours/retrieval-test.json").is_file());

    // The stored embeddings are unit vectors for every triplet, and the query path reproduces them.
    let stored = read_embeddings(root, "ours").expect("read embeddings");
    assert_eq!(stored.ids.len(), 320);
    let norm: f32 = stored.scene[..128]
        .iter()
        .map(|x| x * x)
        .sum::<f32>()
        .sqrt();
    assert!((norm - 1.0).abs() < 1e-4);
    assert!(stored.vision.is_some());
    let q = QueryEncoder::load(root, "ours", "cpu").expect("load the query encoder");
    let mut first_test = None;
    mcrl_trainer::read_triplets(&test_shard(root), 4, |rows| {
        if first_test.is_none() {
            first_test = rows.into_iter().next();
        }
        Ok(())
    })
    .expect("read a test shard");
    let t = first_test.expect("a test triplet");
    let i = stored.index[&t.id];
    let loc = q.encode_state(&t.state).expect("encode state");
    let scene = q.encode_scene(&t.jpeg, &t.action).expect("encode scene");
    let max_diff = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max)
    };
    assert!(max_diff(&loc, &stored.locomotion[i * 128..(i + 1) * 128]) < 1e-4);
    assert!(max_diff(&scene, &stored.scene[i * 128..(i + 1) * 128]) < 1e-4);
    assert!(q.encode_state(&t.state[..100]).is_err());

    // Exports for PyTorch users.
    for f in ["vision_encoder", "state_encoder", "action_encoder", "heads"] {
        assert!(
            root.join(format!("models/ours/export/{f}.safetensors"))
                .is_file(),
            "{f}"
        );
    }
}

fn weights(root: &Path, id: &str) -> Vec<(String, tch::Tensor)> {
    let mut v =
        tch::Tensor::read_safetensors(root.join(format!("models/{id}/ckpt/weights.safetensors")))
            .expect("read weights");
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

#[test]
fn resume_continues_exactly_and_the_nan_guard_keeps_the_last_checkpoint() {
    let _rng = torch_rng_alone();
    let dir = tempfile::tempdir().expect("tempdir");
    let root = dir.path();
    make_store(root, 2, 0, 32);
    let mut base = nano(root, "straight");
    // The streaming loader (the default --shuffle full is exercised by the other tests).
    base.shuffle = Shuffle::Buffer;
    base.batch_size = 16;
    base.embed_after = false;
    base.epochs = 2;
    base.lr_start = 1e-4;
    base.lr_peak = 1e-3;
    base.warmup_epochs = 2;
    train(&base).expect("two epochs");

    let mut a = base.clone();
    a.model_id = "resumed".into();
    a.epochs = 1;
    train(&a).expect("first epoch");
    // Without resume an existing model is not overwritten.
    assert!(matches!(train(&a), Err(TrainError::Config(_))));
    a.epochs = 2;
    a.resume = true;
    let rep = train(&a).expect("resumed epoch");
    assert_eq!(rep.start_epoch, 1);
    assert_eq!(rep.metrics.len(), 2);
    let (w1, w2) = (weights(root, "straight"), weights(root, "resumed"));
    assert_eq!(w1.len(), w2.len());
    for ((n1, t1), (n2, t2)) in w1.iter().zip(&w2) {
        assert_eq!(n1, n2);
        let d = (t1 - t2).abs().max().double_value(&[]);
        assert!(d == 0.0, "{n1} differs by {d} after resume");
    }

    // A log with NaN states makes the loss non-finite: the run stops, epoch 1's checkpoint stays.
    synthetic::write_log(root, "train", "20210910_99", 32, 5, true).expect("write a NaN log");
    let mut c = a.clone();
    c.epochs = 3;
    match train(&c) {
        Err(TrainError::NonFinite {
            last_good, epoch, ..
        }) => {
            assert_eq!(epoch, 2);
            assert_eq!(last_good, Some(1));
        }
        other => panic!("expected the NaN guard, got {other:?}"),
    }
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            Store::at(root)
                .model("resumed")
                .expect("model id")
                .checkpoint()
                .expect("a checkpoint")
                .state,
        )
        .expect("state"),
    )
    .expect("json");
    assert_eq!(state["epochs_done"], 2);
    for (_, t) in weights(root, "resumed") {
        assert_eq!(t.isfinite().all().int64_value(&[]), 1);
    }
}

#[test]
fn embeddings_replace_atomically_and_eval_matches_a_hand_computation() {
    let _rng = torch_rng_shared();
    let dir = tempfile::tempdir().expect("tempdir");
    let root = dir.path();
    make_store(root, 1, 1, 20);
    let mut cfg = nano(root, "m");
    cfg.batch_size = 10;
    cfg.epochs = 1;
    cfg.max_steps = Some(1);
    let rep = train(&cfg).expect("one step");
    assert_eq!(rep.global_step, 1);
    // Training embedded both logs; embedding again finds nothing to do, --all redoes both.
    let again = embed(root, "m", "cpu").expect("re-embed");
    assert_eq!((again.rows, again.up_to_date), (0, 2), "{again:?}");
    let mut all = EmbedOptions::new("cpu");
    all.all = true;
    let again = embed_with(root, "m", &all).expect("re-embed all");
    assert_eq!(again.rows, 40);
    assert_eq!(again.logs, vec!["20210910_00", "20211010_00"]);
    assert_eq!(
        Store::at(root).embedded_logs("m").expect("logs"),
        vec!["20210910_00", "20211010_00"]
    );
    // One more log: exactly that one is embedded.
    synthetic::write_log(root, "train", "20210910_01", 8, 77, false).expect("write a log");
    let more = embed(root, "m", "cpu").expect("embed the new log");
    assert_eq!(
        (more.logs.clone(), more.rows),
        (vec!["20210910_01".to_string()], 8)
    );
    // Its triplets change: it is embedded again; its triplets go: its embeddings go too.
    synthetic::write_log(root, "train", "20210910_01", 4, 78, false).expect("rewrite a log");
    assert_eq!(embed(root, "m", "cpu").expect("embed").rows, 4);
    std::fs::remove_dir_all(Store::at(root).triplets_dir("train", "20210910_01")).expect("rm");
    let gone = embed(root, "m", "cpu").expect("embed");
    assert_eq!(
        (gone.rows, gone.removed.clone()),
        (0, vec!["20210910_01".to_string()])
    );
    // Shards split the logs between workers.
    let mut shard = all.clone();
    let counts: Vec<usize> = (0..2)
        .map(|i| {
            shard.shard = Some((i, 2));
            embed_with(root, "m", &shard).expect("shard").logs.len()
        })
        .collect();
    assert_eq!(counts.iter().sum::<usize>(), 2);
    let emb_root = root.join("embeddings");
    let names: Vec<String> = std::fs::read_dir(&emb_root)
        .expect("list")
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
        .collect();
    let table = Store::at(root).embeddings_dir("m");
    assert_eq!(
        names,
        vec![table.file_name().unwrap().to_string_lossy().to_string()],
        "no leftovers beside the table"
    );
    let staging: Vec<_> = std::fs::read_dir(root.join("_staging"))
        .expect("staging")
        .collect();
    assert!(staging.is_empty());

    // Hand case: overwrite model=hand with 3 test triplets in 2-d (padded to 128).
    let ids: Vec<String> = {
        let mut v = Vec::new();
        mcrl_trainer::read_triplets(&test_shard(root), 64, |rows| {
            v.extend(rows.into_iter().map(|r| r.id));
            Ok(())
        })
        .expect("ids");
        v
    };
    let n = ids.len();
    // locomotion_i = e_i and scene_i = e_i, except scene_0 (below).
    let unit = |i: usize| {
        let mut v = vec![0f32; 128];
        v[i % 128] = 1.0;
        v
    };
    let loc: Vec<f32> = (0..n).flat_map(unit).collect();
    let mut scene_rows: Vec<Vec<f32>> = (0..n).map(unit).collect();
    // Triplet 0's scene points halfway between e0 and e1: loc_0 and loc_1 both score 0.707.
    scene_rows[0] = {
        let mut v = vec![0f32; 128];
        v[0] = std::f32::consts::FRAC_1_SQRT_2;
        v[1] = std::f32::consts::FRAC_1_SQRT_2;
        v
    };
    let scene: Vec<f32> = scene_rows.concat();
    let out = Store::at(root).embeddings_log_dir("hand", "20211010_00");
    std::fs::create_dir_all(&out).expect("mkdir");
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(ids.clone())),
        Arc::new(synthetic::f32_list(loc, 128)),
        Arc::new(synthetic::f32_list(scene, 128)),
        Arc::new(arrow::array::new_null_array(
            &embeddings_schema().field(3).data_type().clone(),
            n,
        )),
    ];
    let batch = RecordBatch::try_new(embeddings_schema(), cols).expect("batch");
    let mut w = ArrowWriter::try_new(
        File::create(out.join(mcrl_store::part_file_name(0))).expect("file"),
        embeddings_schema(),
        None,
    )
    .expect("writer");
    w.write(&batch).expect("write");
    w.close().expect("close");
    let r = eval_retrieval(root, "hand", None, "test").expect("eval hand");
    // loc → scene: query 0 sees scene_0 = .707 (own) and nothing higher → rank 0; query 1
    // sees own 1.0 → rank 0; all others rank 0: rank-1 = 100 %.
    assert_eq!(r.scores.locomotion_to_scene[0], 1.0);
    // scene → loc: scene_0's column is loc_0 · s0 = .707 and loc_1 · s0 = .707, a tie counted
    // against the query → rank 1; the others rank 0. rank-1 = (n-1)/n, rank-5 = 1.
    assert!((r.scores.scene_to_locomotion[0] - (n as f64 - 1.0) / n as f64).abs() < 1e-12);
    assert_eq!(r.scores.scene_to_locomotion[1], 1.0);
    assert!((r.random[0] - 1.0 / n as f64).abs() < 1e-12);

    // Missing embeddings are reported, not skipped.
    assert!(matches!(
        eval_retrieval(root, "nope", None, "test"),
        Err(TrainError::MissingEmbeddings { missing: 20, .. })
    ));
    assert!(matches!(
        train(&nano(&root.join("empty"), "x")),
        Err(TrainError::NoTriplets { .. })
    ));
}

/// `--objective simclr`: the state encoder and projector alone are trained (the loss falls,
/// vision and action weights stay as initialised), the model's config records the objective,
/// resume is exact, no embeddings are written and `embed` refuses, and the frozen
/// [`StateEncoder`](mcrl_trainer::StateEncoder) loads it.
#[test]
fn simclr_pretrains_the_state_encoder_alone() {
    use mcrl_trainer::{Objective, StateEncoder};
    let _rng = torch_rng_alone();
    let dir = tempfile::tempdir().expect("tempdir");
    let root = dir.path();
    make_store(root, 4, 1, 32);
    let mut base = nano(root, "simclr");
    base.objective = Objective::Simclr;
    base.epochs = 4;
    let rep = train(&base).expect("simclr training runs");
    let losses: Vec<f64> = rep.metrics.iter().map(|m| m.loss_mean).collect();
    println!("simclr loss per epoch {losses:?}");
    assert_eq!(rep.global_step, 4 * 4);
    assert!(rep.embed.is_none(), "a SimCLR model writes no embeddings");
    let (first, last) = (losses[0], losses[losses.len() - 1]);
    assert!(last < first * 0.8, "loss {first} -> {last}");

    let config: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(root.join("models/simclr/config.json")).expect("config"),
    )
    .expect("json");
    assert_eq!(config["model"]["objective"], "simclr");
    assert_eq!(config["train"]["objective"], "simclr");
    assert_eq!(config["train"]["simclr_loss"], "nt_xent");
    // The report counts what is trained: the state encoder, its projector, the temperature.
    let state_params: i64 = weights(root, "simclr")
        .iter()
        .filter(|(n, _)| {
            n.starts_with("state_encoder.")
                || n.starts_with("state_projector.")
                || n == "logit_scale"
        })
        .map(|(_, t)| t.numel() as i64)
        .sum();
    assert_eq!(rep.parameters, state_params);

    // Resumed after 2 epochs: bit-equal to the straight run.
    let mut a = base.clone();
    a.model_id = "simclr-resumed".into();
    a.epochs = 2;
    train(&a).expect("two epochs");
    let half = weights(root, "simclr-resumed");
    a.epochs = 4;
    a.resume = true;
    train(&a).expect("resumed");
    let (straight, resumed) = (weights(root, "simclr"), weights(root, "simclr-resumed"));
    assert_eq!(straight.len(), resumed.len());
    for (((n, s), (_, r)), (_, h)) in straight.iter().zip(&resumed).zip(&half) {
        assert_eq!(
            (s - r).abs().max().double_value(&[]),
            0.0,
            "{n} after resume"
        );
        let moved = (s - h).abs().max().double_value(&[]);
        let trained = n.starts_with("state_encoder.") || n.starts_with("state_projector.");
        if trained && n.ends_with("weight") {
            assert!(moved > 0.0, "{n} did not train in epochs 3-4");
        }
        if !trained && n != "logit_scale" {
            assert_eq!(moved, 0.0, "{n} is not SimCLR's to train");
        }
    }
    // Resuming as the other objective is refused.
    let mut other = a.clone();
    other.objective = Objective::Mcrl4or;
    other.simclr_loss = None;
    other.epochs = 5;
    assert!(matches!(train(&other), Err(TrainError::Resume { .. })));

    match embed(root, "simclr", "cpu") {
        Err(e @ TrainError::LocomotionOnly { .. }) => {
            assert!(e.to_string().contains("--objective simclr"), "{e}")
        }
        other => panic!("embed of a SimCLR model must refuse, got {other:?}"),
    }
    let enc = StateEncoder::load(root, "simclr", tch::Device::Cpu).expect("state encoder");
    assert_eq!(enc.objective(), Objective::Simclr);
    assert!(!enc.any_trainable());
    let z = enc
        .encode(&tch::Tensor::randn(
            [2, 80, 25],
            (tch::Kind::Float, tch::Device::Cpu),
        ))
        .expect("encode");
    assert_eq!(z.size(), vec![2, 128]);
    let norms = z.norm_scalaropt_dim(2.0, [1], false);
    assert!((norms - 1.0).abs().max().double_value(&[]) < 1e-5);
}
