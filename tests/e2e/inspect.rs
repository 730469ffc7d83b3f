//! `mcrl inspect` on files other tools wrote — foxglove/mcap's conformance variants and real
//! recorders' bags and MCAP files — against the counts those suites and the independent
//! readers give; and ingest of a real turtlesim bag with a map that leaves channels and the
//! camera out, its frames against an independent numpy resampling (SPEC §3, §11).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use crate::common::{
    f32_column, i64_column, ingest_json, python, read_parquet_dir, run_mcrl, scratch, stderr,
    stdout,
};

fn fixtures(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(rel)
}

/// `mcrl inspect --json` of `inputs`: the reports by path.
fn inspect_json(inputs: &[&Path], extra: &[&str]) -> BTreeMap<String, serde_json::Value> {
    let mut args = vec!["inspect", "--json"];
    let paths: Vec<String> = inputs.iter().map(|p| p.display().to_string()).collect();
    args.extend(paths.iter().map(String::as_str));
    args.extend(extra);
    let o = run_mcrl(&args);
    assert!(o.status.success(), "inspect failed: {}", stderr(&o));
    let json: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("inspect prints JSON");
    let reports = match json {
        serde_json::Value::Array(reports) => reports,
        one => vec![one],
    };
    reports
        .into_iter()
        .map(|r| (r["path"].as_str().unwrap_or_default().to_string(), r))
        .collect()
}

fn topic_counts(report: &serde_json::Value) -> BTreeMap<String, u64> {
    report["topics"]
        .as_array()
        .expect("topics")
        .iter()
        .map(|t| {
            (
                t["topic"].as_str().unwrap().to_string(),
                t["messages"].as_u64().unwrap(),
            )
        })
        .collect()
}

#[test]
fn inspect_reads_every_mcap_conformance_variant_with_the_expected_counts() {
    let root = fixtures("mcap-conformance");
    let expected: BTreeMap<String, BTreeMap<String, u64>> =
        serde_json::from_slice(&std::fs::read(root.join("expected.json")).unwrap()).unwrap();
    assert_eq!(expected.len(), 416, "the suite's variants");
    let data = root.join("data");
    let reports = inspect_json(&[&data], &["--verify"]);
    assert_eq!(reports.len(), expected.len());
    for (variant, counts) in &expected {
        let path = data.join(variant).display().to_string();
        let report = reports
            .get(&path)
            .unwrap_or_else(|| panic!("no report for {variant}"));
        assert_eq!(&topic_counts(report), counts, "{variant}: {report}");
        let problems = report["problems"].as_array().unwrap();
        let bad: Vec<_> = problems
            .iter()
            .filter(|p| {
                ["crc", "corrupt", "cut_off", "count_mismatch"]
                    .contains(&p["kind"].as_str().unwrap())
            })
            .collect();
        assert!(bad.is_empty(), "{variant}: {bad:?}");
        // A variant without chunk indexes or statistics reads without a summary's help.
        let has_summary = variant.contains("-sum")
            || variant.contains("-st")
            || variant.contains("-chx")
            || variant.contains("-rch")
            || variant.contains("-rsh")
            || variant.contains("-ax")
            || variant.contains("-mdx");
        let missing = problems.iter().any(|p| p["kind"] == "missing_summary");
        if !has_summary {
            assert!(missing, "{variant}: {problems:?}");
        }
    }
}

/// The per-topic counts and first/last log times the independent Python readers give.
fn reference_counts(logs: &[PathBuf]) -> serde_json::Value {
    let o = Command::new(python())
        .arg(fixtures("count_reference.py"))
        .args(logs)
        .output()
        .expect("python runs");
    assert!(
        o.status.success(),
        "count_reference.py: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn inspect_agrees_with_the_independent_readers_on_real_recordings() {
    let dir = fixtures("third_party");
    let logs: Vec<PathBuf> = [
        "rosbag.js/example-bz2.bag",
        "rosbag.js/example-lz4.bag",
        "rosbag.js/example-unsorted-chunks.bag",
        "rosbag.js/no-messages.bag",
        "rosbag2/cdr_test_0.mcap",
        "rosbag2/only_topics.mcap",
        "rosbag2/test_bag_for_seek_0.mcap",
        "rosbag2/talker.mcap",
    ]
    .iter()
    .map(|f| dir.join(f))
    .collect();
    let expected = reference_counts(&logs);
    let refs: Vec<&Path> = logs.iter().map(PathBuf::as_path).collect();
    let reports = inspect_json(&refs, &[]);
    for log in &logs {
        let key = log.display().to_string();
        let report = &reports[&key];
        let want = expected[&key].as_object().unwrap();
        for topic in report["topics"].as_array().unwrap() {
            let name = topic["topic"].as_str().unwrap();
            let reference = &want[name];
            assert_eq!(topic["messages"], reference["count"], "{key} {name}");
            assert_eq!(topic["first_ns"], reference["first_ns"], "{key} {name}");
            assert_eq!(topic["last_ns"], reference["last_ns"], "{key} {name}");
        }
        assert_eq!(
            report["topics"].as_array().unwrap().len(),
            want.len(),
            "{key}"
        );
    }
    let unsorted = &reports[&logs[2].display().to_string()];
    assert!(
        unsorted["problems"].to_string().contains("unsorted_chunks"),
        "{unsorted}"
    );
    let turtles = &reports[&logs[0].display().to_string()];
    assert_eq!(turtles["format"], "bag");
    assert_eq!(turtles["compression"], serde_json::json!(["bz2"]));
    assert_eq!(turtles["counts_from"], "index");
    // The TartanDrive map finds none of its topics, and no camera, in a turtlesim bag.
    let missing = turtles["map"]["missing_channels"].as_array().unwrap();
    assert_eq!(missing.len(), 26, "{missing:?}");
    assert_eq!(missing[25], "camera");
    assert!(turtles["map"]["camera_topic"].is_null());
}

#[test]
fn inspect_shows_how_a_map_reads_a_log() {
    let bag = fixtures("third_party/rosbag.js/example-bz2.bag");
    let map = fixtures("third_party/turtlesim.toml");
    let o = run_mcrl(&[
        "inspect",
        bag.to_str().unwrap(),
        "--topics",
        map.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(text.contains("/turtle1/pose"), "{text}");
    assert!(
        text.contains("-> pos_x pos_y gyro_z") || text.contains("gyro_z pos_x pos_y"),
        "{text}"
    );
    assert!(text.contains("none (frames only, no triplets)"), "{text}");
    let reports = inspect_json(&[&bag], &["--topics", map.to_str().unwrap()]);
    let report = reports.values().next().unwrap();
    assert_eq!(
        report["map"]["absent_channels"].as_array().unwrap().len(),
        22
    );
    assert!(report["map"]["missing_channels"]
        .as_array()
        .unwrap()
        .is_empty());
}

#[test]
fn a_map_without_camera_and_most_channels_ingests_frames_matching_numpy() {
    let bag = fixtures("third_party/rosbag.js/example-bz2.bag");
    let map = fixtures("third_party/turtlesim.toml");
    let store = scratch("turtlesim-store");
    let (json, o) = ingest_json(&[&bag], &store, &["--topics", map.to_str().unwrap()]);
    let log = &json["logs"][0];
    assert_eq!(log["status"], "ingested", "{json} {}", stderr(&o));
    assert_eq!(log["triplets"], 0);
    assert_eq!(
        log["absent_channels"].as_array().unwrap().len(),
        22,
        "{log}"
    );
    assert!(log["warnings"].to_string().contains("no [camera]"), "{log}");

    let frames = read_parquet_dir(&store.join("frames"));
    let t_ns = i64_column(&frames, "t_ns");
    let o = Command::new(python())
        .arg(fixtures("resample_reference.py"))
        .args([
            bag.to_str().unwrap(),
            "/turtle1/pose",
            "x,y,angular_velocity",
            "--relative",
            "x,y",
        ])
        .output()
        .expect("python runs");
    assert!(
        o.status.success(),
        "resample_reference.py: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let reference: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let ref_t: Vec<i64> = serde_json::from_value(reference["t_ns"].clone()).unwrap();
    assert_eq!(t_ns, ref_t, "frame stamps");
    for (channel, field) in [
        ("pos_x", "x"),
        ("pos_y", "y"),
        ("gyro_z", "angular_velocity"),
    ] {
        let ours = f32_column(&frames, channel);
        let theirs: Vec<Option<f32>> = serde_json::from_value(reference[field].clone()).unwrap();
        assert_eq!(ours.len(), theirs.len());
        let moving = theirs.iter().flatten().filter(|v| v.abs() > 0.1).count();
        assert!(moving > 100, "{channel}: the turtle moves in this bag");
        for (k, (a, b)) in ours.iter().zip(&theirs).enumerate() {
            match (a, b) {
                (Some(a), Some(b)) => assert!(
                    (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
                    "{channel}[{k}]: {a} vs {b}"
                ),
                _ => assert_eq!(a.is_some(), b.is_some(), "{channel}[{k}] validity"),
            }
        }
    }
    for absent in [
        "throttle_cmd",
        "accel_x",
        "shock_fl",
        "quat_w",
        "rpm_rr",
        "brake_on",
    ] {
        assert!(
            f32_column(&frames, absent).iter().all(Option::is_none),
            "{absent} is null"
        );
    }
    let catalog = read_parquet_dir(&store.join("logs"));
    let absent = catalog[0]
        .column_by_name("absent_channels")
        .expect("absent_channels column");
    assert_eq!(arrow::array::Array::len(absent), 1);
    assert!(format!("{absent:?}").contains("shock_fl"));
}

#[test]
fn a_channel_the_map_names_but_the_log_lacks_stays_an_error() {
    let bag = fixtures("third_party/rosbag.js/example-bz2.bag");
    let dir = scratch("turtlesim-missing");
    let map = dir.join("map.toml");
    let text = std::fs::read_to_string(fixtures("third_party/turtlesim.toml")).unwrap()
        + "shock_fl = { sources = [{ topic = \"/turtle1/shocks\", field = \"front_left\" }] }\n";
    std::fs::write(&map, text).unwrap();
    let (json, _) = ingest_json(
        &[&bag],
        &dir.join("store"),
        &["--topics", map.to_str().unwrap()],
    );
    let log = &json["logs"][0];
    assert_eq!(log["status"], "failed", "{log}");
    let error = log["error"].as_str().unwrap();
    assert!(
        error.contains("shock_fl") && error.contains("/turtle1/shocks"),
        "{error}"
    );
}

/// With libtorch: training refuses logs whose map left channels out, naming log and channels;
/// `--fill-absent zero` trains on them and the model's config says so.
#[cfg(feature = "torch")]
#[test]
fn training_refuses_logs_with_absent_channels_unless_asked_for_zeros() {
    let logs = crate::common::synth_mcap_files();
    let dir = scratch("absent-train");
    let map = dir.join("no_shocks.toml");
    let text: String = mcrl_schemas::topics::TARTANDRIVE_TOML
        .lines()
        .filter(|l| !l.trim_start().starts_with("shock_"))
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(&map, text).unwrap();
    let store = dir.join("store");
    let (json, o) = ingest_json(
        &[&logs[0]],
        &store,
        &["--topics", map.to_str().unwrap(), "--split", "train"],
    );
    assert!(o.status.success(), "{json} {}", stderr(&o));
    assert_eq!(
        json["logs"][0]["absent_channels"].as_array().unwrap().len(),
        4,
        "{json}"
    );
    let s = store.to_str().unwrap();
    let train = |extra: &[&str]| {
        let mut args = vec![
            "train",
            "--store",
            s,
            "--model-id",
            "tiny",
            "--device",
            "cpu",
            "--vision",
            "swin-nano",
            "--epochs",
            "1",
            "--batch-size",
            "4",
            "--max-steps",
            "1",
            "--no-embed",
        ];
        args.extend(extra);
        run_mcrl(&args)
    };
    let refused = train(&[]);
    assert!(!refused.status.success());
    let message = stderr(&refused);
    let log_id = logs[0].file_stem().unwrap().to_str().unwrap();
    assert!(
        message.contains(log_id)
            && message.contains("shock_fl")
            && message.contains("--fill-absent zero"),
        "{message}"
    );
    let o = train(&["--fill-absent", "zero"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(store.join("models/tiny/config.json")).unwrap())
            .unwrap();
    assert_eq!(config["train"]["fill_absent"], "zero", "{config}");
}
