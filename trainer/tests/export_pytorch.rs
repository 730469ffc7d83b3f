//! A `--arch reference` model trained here (swin-t, one step on a tiny synthetic store) is
//! exported, loaded into the authors' CLIP4OR module as tests/parity/models.py describes it
//! (PyTorch 2.11, `load_state_dict(strict=True)`), and run on the stored triplets with their
//! preprocessing: its `av_emb` / `state_emb` / `vf` must match what `mcrl embed` stored,
//! cosine ≥ 0.9999 for every triplet (tests/parity/check_export.py).
//!
//! Needs a Python with torch 2.11 and torchvision 0.26: `$MCRL_PYTHON` (the test venv, which
//! has pyarrow and Pillow) with `$MCRL_TORCH_PYTHONPATH` (default `.cache/torch-py-2.11`, what
//! `make parity-deps` installs; `make test` does). Without it the test fails and says so. The
//! same property is also proven without Python by the golden fixtures (tests/parity.rs: key
//! names, shapes and dtypes of the export, and every module's numerics).

use std::path::{Path, PathBuf};
use std::process::Command;

use mcrl_trainer::{synthetic, train, Arch, TrainConfig};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn python() -> (String, String) {
    let py = std::env::var("MCRL_PYTHON")
        .unwrap_or_else(|_| repo().join(".venv/bin/python").display().to_string());
    let path = std::env::var("MCRL_TORCH_PYTHONPATH")
        .unwrap_or_else(|_| repo().join(".cache/torch-py-2.11").display().to_string());
    (py, path)
}

fn check(py: &str, torch_path: &str, store: &Path, model_id: &str) -> serde_json::Value {
    let out = Command::new(py)
        .arg(repo().join("tests/parity/check_export.py"))
        .args([
            "--store",
            &store.display().to_string(),
            "--model-id",
            model_id,
            "--limit",
            "16",
        ])
        .env("PYTHONPATH", torch_path)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {py} ({e}); set MCRL_PYTHON or run `make venv`"));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let line = stdout.lines().last().unwrap_or_default();
    serde_json::from_str(line).unwrap_or_else(|_| {
        panic!(
            "check_export.py printed no result (exit {:?}); is torch 2.11 importable from PYTHONPATH={torch_path}? run `make parity-deps`.\nstdout: {stdout}\nstderr: {stderr}",
            out.status.code()
        )
    })
}

#[test]
fn a_reference_export_loads_strict_into_clip4or_and_reproduces_mcrl_embed() {
    let (py, torch_path) = python();
    let dir = tempfile::tempdir().expect("tempdir");
    let root = dir.path();
    synthetic::make_store(root, 1, 1, 3).expect("a synthetic store");
    let mut cfg = TrainConfig::for_arch(root, "ref", Arch::Reference);
    cfg.device = "cpu".into();
    cfg.batch_size = 3;
    cfg.max_steps = Some(1);
    cfg.loader_threads = 1;
    cfg.progress = false;
    let report = train(&cfg).expect("a reference training step");
    assert_eq!(report.global_step, 1);
    assert_eq!(report.embed.as_ref().map(|e| e.rows), Some(6));
    let export = root.join("models/ref/export/clip4or.safetensors");
    assert!(export.is_file(), "no {}", export.display());

    // The API's query path gives the stored embeddings for this architecture too.
    let q = mcrl_trainer::QueryEncoder::load(root, "ref", "cpu").expect("query encoder");
    let stored = mcrl_trainer::read_embeddings(root, "ref").expect("embeddings");
    let files = mcrl_trainer::triplet_files(root, &["test".to_string()]).expect("shards");
    let mut first = None;
    mcrl_trainer::read_triplets(&files[0].path, 4, |rows| {
        first = first.take().or(rows.into_iter().next());
        Ok(())
    })
    .expect("a test shard");
    let t = first.expect("a test triplet");
    let i = stored.index[&t.id];
    let diff = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max)
    };
    let loc = q.encode_state(&t.state).expect("encode state");
    let scene = q.encode_scene(&t.jpeg, &t.action).expect("encode scene");
    assert!(diff(&loc, &stored.locomotion[i * 128..(i + 1) * 128]) < 1e-4);
    assert!(diff(&scene, &stored.scene[i * 128..(i + 1) * 128]) < 1e-4);
    drop(q);

    let result = check(&py, &torch_path, root, "ref");
    println!("{result}");
    assert_eq!(result["ok"], true, "{result}");
    assert_eq!(result["triplets"], 6);
    for k in ["locomotion", "scene", "vision"] {
        let c = result["min_cosine"][k].as_f64().unwrap_or(0.0);
        assert!(c >= 0.9999, "{k}: cosine {c}");
    }

    // A broken export is caught: a state dict with one tensor missing fails the strict load
    // (a buffer: PyTorch tolerates a missing BatchNorm num_batches_tracked, not this).
    let missing = "vision_encoder.0.features.5.3.attn.relative_position_index";
    let mut sd = tch::Tensor::read_safetensors(&export).expect("read the export");
    let before = sd.len();
    sd.retain(|(k, _)| k != missing);
    assert_eq!(sd.len() + 1, before);
    tch::Tensor::write_safetensors(&sd, &export).expect("rewrite");
    let out = Command::new(&py)
        .arg(repo().join("tests/parity/check_export.py"))
        .args([
            "--store",
            &root.display().to_string(),
            "--model-id",
            "ref",
            "--limit",
            "2",
        ])
        .env("PYTHONPATH", &torch_path)
        .output()
        .expect("run check_export.py");
    assert!(
        !out.status.success(),
        "a state dict without a key loaded strict"
    );
    assert!(
        String::from_utf8_lossy(&out.stderr).contains(missing),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
