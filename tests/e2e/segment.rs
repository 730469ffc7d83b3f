//! Freespace segmentation through the real binary (SPEC §9): `mcrl synth --orfd` writes a
//! small dataset in ORFD's layout, `mcrl segment train --preset tiny` learns it from random
//! weights and `mcrl segment eval --json` reports Table 3's metrics, above those of calling
//! every pixel traversable; every predicted mask is a PNG of its label's size, and the IoU
//! recomputed here from those PNGs and the labels alone matches the report. A backbone from a
//! `mcrl train`-ed model loads its every tensor; an unknown init model is a clear error.

use std::path::{Path, PathBuf};

use crate::common::{run_mcrl, scratch, stderr, synth_mcap_files};

/// A 48-image synthetic ORFD set (once per run).
fn dataset() -> PathBuf {
    static DATA: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    DATA.get_or_init(|| {
        let dir = scratch("segment-orfd");
        let d = dir.to_str().expect("utf-8 path");
        let o = run_mcrl(&[
            "synth",
            "--orfd",
            d,
            "--orfd-images",
            "48",
            "--orfd-size",
            "96x48",
            "--seed",
            "1",
            "--json",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let r: serde_json::Value = serde_json::from_slice(&o.stdout).expect("synth JSON");
        assert_eq!(
            r["training"].as_u64().unwrap_or(0)
                + r["validation"].as_u64().unwrap_or(0)
                + r["testing"].as_u64().unwrap_or(0),
            48,
            "{r}"
        );
        dir
    })
    .clone()
}

/// Tiny training flags: 64×32 input, 4 epochs, one CPU thread.
const TINY: [&str; 12] = [
    "--preset",
    "tiny",
    "--width",
    "64",
    "--height",
    "32",
    "--epochs",
    "4",
    "--device",
    "cpu",
    "--torch-threads",
    "1",
];

fn train(data: &Path, store: &Path, id: &str, init: &str) -> serde_json::Value {
    let (d, s) = (
        data.to_str().expect("utf-8"),
        store.to_str().expect("utf-8"),
    );
    let mut args = vec![
        "segment",
        "train",
        "--data",
        d,
        "--store",
        s,
        "--model-id",
        id,
        "--init",
        init,
        "--json",
    ];
    args.extend(TINY);
    let o = run_mcrl(&args);
    assert!(
        o.status.success(),
        "segment train --init {init}: {}",
        stderr(&o)
    );
    serde_json::from_slice(&o.stdout).expect("train JSON")
}

fn traversable(path: &Path) -> (u32, u32, Vec<bool>) {
    let img = image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_rgb8();
    let (w, h) = img.dimensions();
    (w, h, img.pixels().map(|p| p.0[2] > 200).collect())
}

/// IoU of the traversable class from the stored masks and the dataset's labels only.
fn recompute_iou(data: &Path, store: &Path, id: &str) -> (usize, f64) {
    let predictions = store.join(format!("segmentation/model={id}/predictions"));
    let (mut inter, mut union, mut images) = (0u64, 0u64, 0usize);
    for seq in std::fs::read_dir(&predictions)
        .expect("predictions")
        .flatten()
    {
        for mask in std::fs::read_dir(seq.path()).expect("sequence").flatten() {
            let name = mask
                .path()
                .file_stem()
                .and_then(|s| s.to_str())
                .expect("name")
                .to_string();
            let label = data
                .join("testing")
                .join(seq.file_name())
                .join("gt_image")
                .join(format!("{name}_fillcolor.png"));
            let (pw, ph, p) = traversable(&mask.path());
            let (lw, lh, t) = traversable(&label);
            assert_eq!((pw, ph), (lw, lh), "{name}: the mask has its label's size");
            for (a, b) in p.iter().zip(&t) {
                inter += u64::from(*a && *b);
                union += u64::from(*a || *b);
            }
            images += 1;
        }
    }
    (images, inter as f64 / union.max(1) as f64)
}

#[test]
fn a_tiny_run_learns_and_its_table_recomputes_from_the_masks() {
    let data = dataset();
    let store = scratch("segment-store");
    let rep = train(&data, &store, "rnd", "random");
    assert_eq!(rep["backbone_tensors_loaded"], 0, "{rep}");
    assert_eq!(
        rep["network"]["use_normal"], true,
        "synthetic ORFD has depth: {rep}"
    );
    assert_eq!(rep["epochs"].as_array().map(Vec::len), Some(4), "{rep}");

    let s = store.to_str().expect("utf-8");
    let d = data.to_str().expect("utf-8");
    let o = run_mcrl(&[
        "segment",
        "eval",
        "--data",
        d,
        "--store",
        s,
        "--model-id",
        "rnd",
        "--device",
        "cpu",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let m: serde_json::Value = serde_json::from_slice(&o.stdout).expect("eval JSON");
    for key in ["accuracy", "precision", "recall", "f_score", "iou"] {
        let v = m[key].as_f64().unwrap_or(-1.0);
        assert!((0.0..=1.0).contains(&v), "{key} = {v}: {m}");
    }
    let iou = m["iou"].as_f64().unwrap_or(0.0);
    let everything = m["all_traversable"]["iou"].as_f64().unwrap_or(1.0);
    assert!(
        iou > everything,
        "IoU {iou} is not above every-pixel-traversable's {everything}"
    );
    let (images, recomputed) = recompute_iou(&data, &store, "rnd");
    assert_eq!(Some(images as u64), m["images"].as_u64(), "{m}");
    assert!(
        (recomputed - iou).abs() < 1e-9,
        "recomputed {recomputed}, reported {iou}"
    );
    let stored: serde_json::Value = serde_json::from_slice(
        &std::fs::read(store.join("segmentation/model=rnd/metrics.json")).expect("metrics.json"),
    )
    .expect("JSON");
    assert_eq!(stored["iou"], m["iou"]);

    let o = run_mcrl(&[
        "segment",
        "eval",
        "--data",
        d,
        "--store",
        s,
        "--model-id",
        "nosuch",
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("nosuch"), "{}", stderr(&o));
}

/// `mcrl train` on the synth logs (one epoch of swin-nano), then its vision encoder as the
/// backbone; an init model that does not exist is named in the error.
#[test]
fn the_backbone_starts_from_a_trained_mcrl_model() {
    let store = scratch("segment-mcrl-store");
    let s = store.to_str().expect("utf-8");
    let mut ingest = vec!["ingest".to_string()];
    ingest.extend(synth_mcap_files().iter().map(|p| p.display().to_string()));
    ingest.extend(["--store".into(), s.into(), "--split".into(), "train".into()]);
    let o = run_mcrl(&ingest.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "ingest: {}", stderr(&o));
    let o = run_mcrl(&[
        "train",
        "--store",
        s,
        "--model-id",
        "pre",
        "--vision",
        "swin-nano",
        "--epochs",
        "1",
        "--batch-size",
        "4",
        "--device",
        "cpu",
    ]);
    assert!(o.status.success(), "mcrl train: {}", stderr(&o));

    let rep = train(&dataset(), &store, "seg-pre", "pre");
    assert_eq!(rep["network"]["backbone_preset"], "swin-nano", "{rep}");
    // swin-nano: patch embedding (conv + norm, 4 tensors), 4 blocks of 13, 3 mergings of 3.
    assert_eq!(rep["backbone_tensors_loaded"], 4 + 4 * 13 + 3 * 3, "{rep}");

    let d = dataset();
    let mut args = vec![
        "segment",
        "train",
        "--data",
        d.to_str().expect("utf-8"),
        "--store",
        s,
        "--model-id",
        "x",
        "--init",
        "nosuch",
    ];
    args.extend(TINY);
    let o = run_mcrl(&args);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("nosuch"), "{}", stderr(&o));
}
