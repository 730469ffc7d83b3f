//! Freespace segmentation through the real binary (SPEC §9): `mcrl synth --orfd` writes a
//! small dataset in ORFD's layout, `mcrl segment train --preset tiny` learns it from random
//! weights and `mcrl segment eval --json` reports Table 3's metrics, above those of calling
//! every pixel traversable; every predicted mask is a PNG of its label's size, and the IoU
//! recomputed here from those PNGs and the labels alone matches the report. A backbone from a
//! `mcrl train`-ed model loads its every tensor; an unknown init model is a clear error.
//! `mcrl serve` on the evaluated store lists the model with its metrics and answers each
//! published example's image, true mask and predicted mask as the very PNG files, and the page
//! has the section that shows them.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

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
    served_examples_are_the_stored_files(&data, &store, "rnd", &m);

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

struct KillOnDrop(Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// One HTTP/1.0 GET (so the body is neither chunked nor kept alive): status and body bytes.
fn get(port: u16, path: &str) -> Option<(u16, Vec<u8>)> {
    let mut s = TcpStream::connect(("127.0.0.1", port)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(60))).ok()?;
    s.write_all(format!("GET {path} HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n").as_bytes())
        .ok()?;
    let mut buf = Vec::new();
    s.read_to_end(&mut buf).ok()?;
    let end = buf.windows(4).position(|w| w == b"\r\n\r\n")?;
    let head = String::from_utf8_lossy(&buf[..end]).to_string();
    let status = head.split(' ').nth(1)?.parse().ok()?;
    Some((status, buf[end + 4..].to_vec()))
}

fn serve(store: &Path) -> (u16, KillOnDrop) {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port");
    let child = crate::common::mcrl()
        .args(["serve", "--store", store.to_str().expect("utf-8")])
        .args(["--addr", &format!("127.0.0.1:{port}")])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("mcrl serve");
    let guard = KillOnDrop(child);
    let t = Instant::now();
    while get(port, "/healthz").map(|r| r.0) != Some(200) {
        assert!(t.elapsed() < Duration::from_secs(60), "serve did not start");
        std::thread::sleep(Duration::from_millis(200));
    }
    (port, guard)
}

/// Names that could leave the model folder, an unknown picture, example or model.
fn refusals(port: u16, id: &str) {
    for bad in [
        format!("/v1/segmentation/{id}/examples/%2e%2e/metrics/image"),
        "/v1/segmentation/%2e%2e/examples/a/b/image".to_string(),
        format!("/v1/segmentation/{id}/examples/../../config/image"),
    ] {
        let (status, _) = get(port, &bad).expect(&bad);
        assert!(status == 400 || status == 404, "{bad}: {status}");
    }
    let (status, body) =
        get(port, &format!("/v1/segmentation/{id}/examples/a/b/mask")).expect("kind");
    assert_eq!(status, 400);
    assert!(String::from_utf8_lossy(&body).contains("mask"));
    let (status, body) =
        get(port, &format!("/v1/segmentation/{id}/examples/a/b/truth")).expect("example");
    assert_eq!(status, 404);
    assert!(String::from_utf8_lossy(&body).contains("a/b"));
    let (status, body) = get(port, "/v1/segmentation/nosuch/examples/a/b/image").expect("model");
    assert_eq!(status, 404);
    assert!(String::from_utf8_lossy(&body).contains("nosuch"));
}

/// The models list carries `metrics.json`'s numbers; each picture of each example decodes and
/// is byte for byte the dataset's image and label and the stored prediction; names that could
/// leave the model folder are refused; the page has the segmentation section.
fn served_examples_are_the_stored_files(
    data: &Path,
    store: &Path,
    id: &str,
    report: &serde_json::Value,
) {
    let (port, _serve) = serve(store);
    let (status, body) = get(port, "/v1/segmentation/models").expect("models");
    let list: serde_json::Value = serde_json::from_slice(&body).expect("models JSON");
    assert_eq!(status, 200, "{list}");
    let model = &list["models"][0];
    assert_eq!(model["id"], id, "{list}");
    for key in [
        "accuracy",
        "precision",
        "recall",
        "f_score",
        "iou",
        "images",
    ] {
        assert_eq!(model["metrics"][key], report[key], "{key}: {list}");
    }
    let examples = model["examples"].as_array().expect("examples");
    assert_eq!(examples.len(), 3, "the first three test images: {list}");
    for ex in examples {
        let (seq, name) = (
            ex["sequence"].as_str().expect("seq"),
            ex["name"].as_str().expect("name"),
        );
        let test = data.join("testing").join(seq);
        for (kind, file) in [
            ("image", test.join("image_data").join(format!("{name}.png"))),
            (
                "truth",
                test.join("gt_image").join(format!("{name}_fillcolor.png")),
            ),
            (
                "prediction",
                store.join(format!(
                    "segmentation/model={id}/predictions/{seq}/{name}.png"
                )),
            ),
        ] {
            let url = format!("/v1/segmentation/{id}/examples/{seq}/{name}/{kind}");
            let (status, png) = get(port, &url).expect(&url);
            assert_eq!(status, 200, "{url}: {}", String::from_utf8_lossy(&png));
            assert_eq!(png, std::fs::read(&file).expect("stored file"), "{url}");
            image::load_from_memory_with_format(&png, image::ImageFormat::Png).expect(&url);
        }
    }
    refusals(port, id);
    let (status, page) = get(port, "/").expect("page");
    assert_eq!(status, 200);
    let page = String::from_utf8_lossy(&page);
    assert!(
        page.contains("Freespace segmentation (Task 3)"),
        "the page has the section"
    );
    assert!(
        page.contains("/v1/segmentation/models"),
        "the page loads the models"
    );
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
