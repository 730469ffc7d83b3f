//! The reference code's data path end to end, as a user reproducing Table 1 runs it:
//! `mcrl ingest --protocol table1` (the authors' synchronisation, 0.25 s stride, the image at
//! 4 s, every log in split `table1`), recorded in the catalog and the Parquet metadata;
//! re-ingesting with the other sync redoes the logs; `mcrl train --protocol table1` then
//! `mcrl eval retrieval --protocol table1` use the first ¾ / last ¼ of the triplets.

use std::path::Path;

use arrow::array::{Array, AsArray};

use crate::common::*;

fn catalog_sync(store: &Path) -> Vec<serde_json::Value> {
    read_parquet_dir(&store.join("logs"))
        .iter()
        .flat_map(|b| {
            let col = b
                .column_by_name("sync_params")
                .expect("the catalog has sync_params")
                .as_string::<i32>()
                .clone();
            (0..col.len())
                .map(move |i| serde_json::from_str(col.value(i)).expect("sync_params is JSON"))
                .collect::<Vec<_>>()
        })
        .collect()
}

fn parquet_meta(dir: &Path, key: &str) -> String {
    let file = std::fs::read_dir(dir)
        .expect("list")
        .flatten()
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|x| x == "parquet"))
        .expect("a parquet file");
    let reader =
        parquet::file::reader::SerializedFileReader::new(std::fs::File::open(&file).expect("open"))
            .expect("parquet");
    use parquet::file::reader::FileReader;
    reader
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .and_then(|kv| {
            kv.iter()
                .find(|k| k.key == key)
                .and_then(|k| k.value.clone())
        })
        .unwrap_or_default()
}

/// (frames, windows kept + dropped) of every log of an ingest's JSON summary, by log id.
fn windows_by_log(summary: &serde_json::Value) -> Vec<(String, u64, u64)> {
    let mut v: Vec<(String, u64, u64)> = summary["logs"]
        .as_array()
        .expect("logs")
        .iter()
        .map(|l| {
            let n = |k: &str| l[k].as_u64().unwrap_or_else(|| panic!("{k} in {l}"));
            (
                l["log_id"].as_str().expect("log_id").to_string(),
                n("frames"),
                n("triplets") + n("dropped_invalid_windows") + n("dropped_no_image_windows"),
            )
        })
        .collect();
    v.sort();
    v
}

#[test]
fn table1_protocol_ingests_like_the_reference_code_and_splits_three_quarters() {
    let logs = synth_logs();
    let store = scratch("store-table1");
    let (first, out) = ingest_json(&[logs.as_path()], &store, &["--protocol", "table1"]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(first["ingested"], 3, "{first}");
    for log in first["logs"].as_array().expect("logs") {
        assert_eq!(log["split"], "table1", "{log}");
    }
    // The authors' utils/dataset.py: (rows − n_his − n_future) // sparse_factor windows a log,
    // kept and dropped together; the last window that fits is left out.
    for (log, frames, windows) in windows_by_log(&first) {
        assert_eq!(windows, (frames - 240) / 10, "{log}: {frames} frames");
    }
    for p in catalog_sync(&store) {
        assert_eq!(p["sync"], "reference", "{p}");
        assert_eq!(p["stride_frames"], 10, "{p}");
        assert_eq!(p["image_offset_s"], 4.0, "{p}");
    }
    let log_dir = std::fs::read_dir(store.join("triplets/split=table1"))
        .expect("split=table1")
        .flatten()
        .map(|e| e.path())
        .next()
        .expect("a log folder");
    let meta: serde_json::Value =
        serde_json::from_str(&parquet_meta(&log_dir, "mcrl.sync")).expect("mcrl.sync metadata");
    assert_eq!(meta["sync"], "reference");

    // Frames are every 10th IMU row (400 Hz): 25 ms apart up to the IMU's jitter.
    let frames = read_parquet_dir(&store.join("frames"));
    let t = i64_column(&frames[..1], "t_ns");
    let steps: Vec<i64> = t.windows(2).map(|w| w[1] - w[0]).collect();
    assert!(
        steps.iter().all(|d| (20_000_000..30_000_000).contains(d)),
        "frame steps {:?}",
        &steps[..steps.len().min(20)]
    );
    // Windows every 10 frames; the image near 4 s into the window.
    let trip = read_parquet_dir(&log_dir);
    let frames_of_window = i64_column(&trip, "start_frame");
    assert!(
        frames_of_window.len() > 20,
        "{} triplets",
        frames_of_window.len()
    );
    assert!(
        frames_of_window.windows(2).all(|w| w[1] - w[0] == 10),
        "{frames_of_window:?}"
    );
    let start_t = i64_column(&trip, "t_start_ns");
    let image_t = i64_column(&trip, "image_t_ns");
    for (s, i) in start_t.iter().zip(&image_t) {
        let d = (i - s) as f64 / 1e9;
        assert!(
            (3.5..4.6).contains(&d),
            "image {d} s after the window start"
        );
    }

    // The other sync is another ingest: not skipped as unchanged.
    let (again, out) = ingest_json(
        &[logs.as_path()],
        &store,
        &["--protocol", "table1", "--sync", "average"],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(again["ingested"], 3, "{again}");
    assert!(catalog_sync(&store).iter().all(|p| p["sync"] == "average"));
    assert!(catalog_sync(&store)
        .iter()
        .all(|p| p["window_count"] == "authors"));
    // The protocol counts as the authors do whichever sync; without it, every window that fits
    // is made: one more a log, over the same frames.
    let table1_average = windows_by_log(&again);
    let fit_store = scratch("store-table1-fit");
    let (fit, out) = ingest_json(&[logs.as_path()], &fit_store, &["--stride-s", "0.25"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let fit = windows_by_log(&fit);
    assert_eq!(fit.len(), 3);
    for ((log, frames, theirs), (_, fit_frames, ours)) in table1_average.iter().zip(&fit) {
        assert_eq!(frames, fit_frames, "{log}");
        assert_eq!(*theirs, (frames - 240) / 10, "{log}: {frames} frames");
        assert_eq!(*ours, (frames - 240) / 10 + 1, "{log}: {frames} frames");
        println!("{log}: {frames} frames, {ours} windows that fit, {theirs} as the authors count");
    }
    assert!(catalog_sync(&fit_store)
        .iter()
        .all(|p| p.get("window_count").is_none()));
    let (back, _) = ingest_json(&[logs.as_path()], &store, &["--protocol", "table1"]);
    assert_eq!(back["ingested"], 3, "{back}");
    let total: u64 = back["logs"]
        .as_array()
        .expect("logs")
        .iter()
        .map(|l| l["triplets"].as_u64().unwrap_or(0))
        .sum();

    let s = store.to_str().expect("utf-8 path");
    let o = run_mcrl(&[
        "train",
        "--store",
        s,
        "--model-id",
        "t1",
        "--protocol",
        "table1",
        "--vision",
        "swin-nano",
        "--device",
        "cpu",
        "--epochs",
        "1",
        "--batch-size",
        "16",
        "--max-steps",
        "1",
        "--json",
    ]);
    assert!(o.status.success(), "train: {}", stderr(&o));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).expect("train --json");
    assert_eq!(report["global_step"], 1, "{report}");
    let config: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(store.join("models/t1/config.json")).expect("config.json"),
    )
    .expect("json");
    assert_eq!(config["model"]["arch"], "paper");
    assert_eq!(config["train"]["splits"][0], "table1:train");
    let o = run_mcrl(&[
        "eval",
        "retrieval",
        "--store",
        s,
        "--model-id",
        "t1",
        "--protocol",
        "table1",
        "--json",
    ]);
    assert!(o.status.success(), "eval: {}", stderr(&o));
    let eval: serde_json::Value = serde_json::from_slice(&o.stdout).expect("eval --json");
    assert_eq!(eval["n"].as_u64(), Some(total - total / 4 * 3), "{eval}");
    assert_eq!(eval["split"], "table1:test");

    // A flag that does nothing under the reference architecture is refused.
    let o = run_mcrl(&[
        "train",
        "--store",
        s,
        "--model-id",
        "r",
        "--arch",
        "reference",
        "--no-imagenet-norm",
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--no-imagenet-norm"), "{}", stderr(&o));
}
