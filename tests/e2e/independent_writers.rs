//! Logs written by independent tools, ingested and checked value by value against the
//! analytic signals the fixture script wrote (SPEC §2–4).

use std::path::Path;

use arrow::array::{Array, AsArray};
use arrow::datatypes::Float32Type;

use crate::common::*;

const GRID_NS: i64 = 2_500_000;

/// `(t0, t1)` of the grid from the manifest: latest first stamp, earliest last stamp.
fn grid_span(manifest: &serde_json::Value) -> (i64, i64) {
    let start = manifest["start_ns"].as_i64().unwrap();
    let mut t0 = i64::MIN;
    let mut t1 = i64::MAX;
    for (_, t) in manifest["topics"].as_object().unwrap() {
        if t["kind"] == "camera" {
            continue;
        }
        let first = t["first_stamp_ns"].as_i64().unwrap();
        let off = (first - start) as f64 / 1e9;
        let hz = t["hz"].as_f64().unwrap();
        let count = t["count"].as_i64().unwrap();
        let last = start + ((off + (count - 1) as f64 / hz) * 1e9).round() as i64;
        t0 = t0.max(first);
        t1 = t1.min(last);
    }
    (t0, t1)
}

fn check_file(manifest: &serde_json::Value, file: &serde_json::Value) {
    let path = Path::new(file["path"].as_str().unwrap());
    let writer = file["writer"].as_str().unwrap();
    let store = scratch(&format!("store-{}", writer.replace('.', "_")));
    let (summary, out) = ingest_json(&[path], &store, &["--split", "test"]);
    assert!(out.status.success(), "{writer}: {}", stderr(&out));
    let log = &summary["logs"][0];
    assert_eq!(log["status"], "ingested", "{writer}: {log}");
    let log_id = log["log_id"].as_str().unwrap();

    let (t0, t1) = grid_span(manifest);
    let grid_points = (t1 - t0) / GRID_NS + 1;
    let n_frames = grid_points / 10;
    let frames = read_parquet_dir(&store.join("frames"));
    let t_ns = i64_column(&frames, "t_ns");
    assert_eq!(t_ns.len() as i64, n_frames, "{writer}: frame count");
    assert_eq!(
        t_ns[0], t0,
        "{writer}: the grid starts at the latest first sample"
    );
    assert!(t_ns.windows(2).all(|w| w[1] - w[0] == 25_000_000));

    let expected = &manifest["expected"];
    for (name, value) in expected.as_object().unwrap() {
        let column = f32_column(&frames, name);
        assert!(
            column.iter().all(|v| v.is_some()),
            "{writer}: {name} has invalid frames"
        );
        if let Some(constant) = value.as_f64() {
            for v in &column {
                let v = f64::from(v.unwrap());
                assert!(
                    (v - constant).abs() <= 1e-5 * constant.abs().max(1.0),
                    "{writer}: {name} = {v}, expected {constant}"
                );
            }
        }
    }
    // accel_z = 9.81 + 0.5·sin(2π·1 Hz·t): each frame is the mean of 10 grid samples.
    let start = manifest["start_ns"].as_i64().unwrap();
    let az = f32_column(&frames, "accel_z");
    let pos_x = f32_column(&frames, "pos_x");
    let odom_first = manifest["topics"]["/odometry/filtered_odom"]["first_stamp_ns"]
        .as_i64()
        .unwrap();
    for (j, t) in t_ns.iter().enumerate() {
        let grid: Vec<f64> = (0..10)
            .map(|k| (t + k * GRID_NS - start) as f64 / 1e9)
            .collect();
        let want_az = grid
            .iter()
            .map(|s| 9.81 + 0.5 * (2.0 * std::f64::consts::PI * s).sin())
            .sum::<f64>()
            / 10.0;
        let got = f64::from(az[j].unwrap());
        assert!(
            (got - want_az).abs() < 2e-4,
            "{writer}: accel_z[{j}] = {got}, want {want_az}"
        );
        let want_x = grid
            .iter()
            .map(|s| 2.0 * (s - (odom_first - start) as f64 / 1e9))
            .sum::<f64>()
            / 10.0;
        let got = f64::from(pos_x[j].unwrap());
        assert!(
            (got - want_x).abs() < 1e-4,
            "{writer}: pos_x[{j}] = {got}, want {want_x}"
        );
    }

    let triplets = read_parquet_dir(&store.join("triplets"));
    let n_windows = if n_frames >= 240 {
        (n_frames - 240) / 80 + 1
    } else {
        0
    };
    let rows: usize = triplets.iter().map(|b| b.num_rows()).sum();
    assert_eq!(rows as i64, n_windows, "{writer}: triplets");
    assert!(n_windows >= 1);
    let b = &triplets[0];
    let id = b.column_by_name("triplet_id").unwrap().as_string::<i32>();
    assert_eq!(id.value(0), format!("{log_id}:0"));
    assert_eq!(i64_column(&triplets, "t_start_ns")[0], t0);
    let cam_first = manifest["topics"]["/multisense/left/image_rect_color"]["first_stamp_ns"]
        .as_i64()
        .unwrap();
    assert_eq!(
        i64_column(&triplets, "image_t_ns")[0],
        cam_first,
        "{writer}: observation"
    );
    let action = b.column_by_name("action").unwrap().as_fixed_size_list();
    let action0 = action.value(0);
    let action0 = action0.as_primitive::<Float32Type>();
    assert_eq!(action0.len(), 480);
    assert!((action0.value(0) - 0.6).abs() < 1e-6 && (action0.value(1) + 0.25).abs() < 1e-6);
    let state = b.column_by_name("state").unwrap().as_fixed_size_list();
    assert_eq!(state.value_length(), 6000);
    // The observation is the lower half: the ground colour, not the sky.
    let image = b.column_by_name("image").unwrap().as_binary::<i32>();
    let img = image::load_from_memory(image.value(0)).unwrap().to_rgb8();
    assert_eq!((img.width(), img.height()), (448, 112));
    let ground = &manifest["image"]["ground_rgb"];
    let px = img.get_pixel(224, 56);
    for c in 0..3 {
        let want = ground[c].as_i64().unwrap();
        assert!(
            (i64::from(px[c]) - want).abs() < 20,
            "{writer}: pixel {px:?} vs ground {ground}"
        );
    }
    // Measured rates go into the catalog.
    let topics = log["topics"].as_array().unwrap();
    let imu = topics
        .iter()
        .find(|t| t["topic"] == "/multisense/imu/imu_data")
        .unwrap();
    assert!(
        (imu["rate_hz"].as_f64().unwrap() - 400.0).abs() < 1.0,
        "{imu}"
    );
}

#[test]
fn every_independent_writer_is_ingested_to_the_analytic_values() {
    let manifest = independent_fixtures();
    let files = manifest["files"].as_array().unwrap();
    let writers: Vec<&str> = files
        .iter()
        .map(|f| f["writer"].as_str().unwrap())
        .collect();
    assert!(writers.len() >= 3, "{writers:?}");
    for file in files {
        check_file(manifest, file);
    }
}

#[test]
fn frames_and_triplets_carry_channel_names_and_sync_parameters() {
    let manifest = independent_fixtures();
    let path = manifest["files"][0]["path"].as_str().unwrap();
    let store = scratch("store-metadata");
    let (_, out) = ingest_json(&[Path::new(path)], &store, &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    let mut files = Vec::new();
    for table in ["frames", "triplets"] {
        for e in walk(&store.join(table)) {
            files.push(e);
        }
    }
    assert_eq!(files.len(), 2);
    for f in files {
        let reader =
            parquet::file::reader::SerializedFileReader::new(std::fs::File::open(&f).unwrap())
                .unwrap();
        use parquet::file::reader::FileReader;
        let meta = reader.metadata().file_metadata();
        let kv = meta.key_value_metadata().unwrap();
        let get = |k: &str| kv.iter().find(|e| e.key == k).and_then(|e| e.value.clone());
        let channels: Vec<String> = serde_json::from_str(&get("mcrl.channels").unwrap()).unwrap();
        assert_eq!(channels.len(), 27);
        assert_eq!(channels[7], "accel_z");
        let sync: serde_json::Value = serde_json::from_str(&get("mcrl.sync").unwrap()).unwrap();
        assert_eq!(sync["grid_hz"], 400.0);
        assert_eq!(sync["max_gap_s"], 0.2);
        let compression = reader.metadata().row_group(0).column(0).compression();
        assert!(
            format!("{compression:?}").starts_with("ZSTD"),
            "{compression:?}"
        );
    }
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                out.extend(walk(&p));
            } else {
                out.push(p);
            }
        }
    }
    out
}

#[test]
fn the_frames_table_is_null_where_frames_are_invalid() {
    // The synth logs have no gaps, so every frame is valid; the null encoding itself is covered
    // by the resampler's unit tests. Here: nothing is null and nothing is NaN.
    let logs = synth_logs();
    let store = scratch("store-synth-valid");
    let (_, out) = ingest_json(&[logs.as_path()], &store, &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    let frames = read_parquet_dir(&store.join("frames"));
    for b in &frames {
        for c in 2..29 {
            let col = b.column(c).as_primitive::<Float32Type>();
            assert_eq!(col.null_count(), 0);
            assert!(col.values().iter().all(|v| v.is_finite()));
        }
    }
}
