//! Dynamics prediction through the real binary: `mcrl synth` logs ingested with a train and a
//! test split, `mcrl dynamics train` (KBM and a one-epoch GRU), `mcrl dynamics eval` (text and
//! JSON, agreeing with what training reported, and its three RMSEs recomputed from the Parquet
//! files by tests/dynamics/recompute_table2.py, without mcrl), `POST /v1/predict/trajectory` on `mcrl serve`
//! (a stored window and a raw history, and its 4xx answers), and the CLI's clear errors for a
//! model id that does not exist, a store without frames and a history longer than the
//! encoder's window. A GRU on the frozen encoder of a `mcrl train --objective simclr` model
//! (the appendix's single-modal baseline) trains, evaluates as its own Table-2 row and its
//! figures recompute; `mcrl embed` of that model refuses.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use crate::common::{
    ingest_json, python, run_mcrl, scratch, stderr, stdout, synth_logs, synth_mcap_files,
};

/// The three combined figures of SPEC §8.
const FIGURES: [&str; 3] = ["rmse_pooled", "rmse_tartandrive", "rmse_authors"];

/// tests/dynamics/recompute_table2.py on a model of the store: numpy and pyarrow only.
fn recompute_table2(store: &std::path::Path, model_id: &str) -> serde_json::Value {
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/dynamics/recompute_table2.py");
    let o = std::process::Command::new(python())
        .arg(script)
        .arg(store)
        .arg(model_id)
        .output()
        .expect("python runs");
    assert!(
        o.status.success(),
        "recompute_table2.py {model_id}: {}",
        stderr(&o)
    );
    serde_json::from_slice(&o.stdout).expect("recompute_table2.py prints JSON")
}

/// The metrics JSON in the key-value metadata of every predictions file of a model.
fn predictions_metadata(store: &std::path::Path, model_id: &str) -> Vec<serde_json::Value> {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    let dir = store.join(format!("dynamics/model={model_id}/predictions"));
    let mut out = Vec::new();
    for log in std::fs::read_dir(&dir)
        .expect("predictions folder")
        .flatten()
    {
        for f in std::fs::read_dir(log.path()).expect("log folder").flatten() {
            let r = SerializedFileReader::new(std::fs::File::open(f.path()).expect("open"))
                .expect("parquet");
            let kv = r.metadata().file_metadata().key_value_metadata().cloned();
            let v = kv
                .unwrap_or_default()
                .into_iter()
                .find(|k| k.key == "mcrl.dynamics.metrics")
                .and_then(|k| k.value)
                .unwrap_or_else(|| panic!("{} has no mcrl.dynamics.metrics", f.path().display()));
            out.push(serde_json::from_str(&v).expect("the metrics metadata is JSON"));
        }
    }
    assert!(!out.is_empty(), "no predictions file in {}", dir.display());
    out
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-5 * a.abs().max(b.abs())
}

/// The synth logs ingested into one store (once per run): the first two as `train`, the third
/// as `test`.
fn store() -> std::path::PathBuf {
    static STORE: std::sync::OnceLock<std::path::PathBuf> = std::sync::OnceLock::new();
    STORE.get_or_init(|| ingest_store("dynamics-store")).clone()
}

fn ingest_store(name: &str) -> std::path::PathBuf {
    let store = scratch(name);
    let logs = synth_mcap_files();
    assert_eq!(logs.len(), 3);
    for (files, split) in [(&logs[..2], "train"), (&logs[2..], "test")] {
        let mut args = vec!["ingest".to_string()];
        args.extend(files.iter().map(|p| p.display().to_string()));
        args.extend([
            "--store".into(),
            store.display().to_string(),
            "--split".into(),
            split.into(),
        ]);
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = run_mcrl(&a);
        assert!(o.status.success(), "ingest failed: {}", stderr(&o));
    }
    store
}

struct KillOnDrop(Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn http(port: u16, method: &str, path: &str, body: &str) -> Option<(u16, serde_json::Value)> {
    let mut s = TcpStream::connect(("127.0.0.1", port)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(60))).ok()?;
    let head = format!(
        "{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    );
    s.write_all(head.as_bytes()).ok()?;
    s.write_all(body.as_bytes()).ok()?;
    let mut buf = Vec::new();
    s.read_to_end(&mut buf).ok()?;
    let text = String::from_utf8_lossy(&buf).to_string();
    let status = text.split(' ').nth(1)?.parse().ok()?;
    let (_, payload) = text.split_once("\r\n\r\n")?;
    let payload = if text
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked")
    {
        // Small answers come as one chunk: "<hex>\r\n<data>\r\n0\r\n\r\n".
        payload.split_once("\r\n").map(|(_, r)| r).unwrap_or("")
    } else {
        payload
    };
    let end = payload.rfind('}').map(|i| i + 1).unwrap_or(payload.len());
    Some((
        status,
        serde_json::from_str(&payload[..end]).unwrap_or(serde_json::Value::Null),
    ))
}

#[cfg(feature = "torch")]
#[test]
fn dynamics_train_eval_and_predict_over_http() {
    let store = store();
    let s = store.to_str().unwrap();
    let o = run_mcrl(&[
        "dynamics",
        "train",
        "--store",
        s,
        "--model-id",
        "kbm",
        "--predictor",
        "kbm",
        "--stride-s",
        "0.5",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let trained: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(trained["test_samples"].as_u64().unwrap() > 10, "{trained}");
    let kbm_rmse = trained["report"]["rows"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["model_id"] == "kbm")
        .unwrap()["metrics"]["rmse_pooled"]
        .as_f64()
        .unwrap();
    assert!(store.join("dynamics/model=kbm/predictions").is_dir());

    let o = run_mcrl(&[
        "dynamics",
        "train",
        "--store",
        s,
        "--model-id",
        "gru",
        "--predictor",
        "gru",
        "--stride-s",
        "0.5",
        "--epochs",
        "1",
        "--device",
        "cpu",
        "-q",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));

    let o = run_mcrl(&[
        "dynamics",
        "eval",
        "--store",
        s,
        "--model-id",
        "gru",
        "--baseline",
        "kbm",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let rep: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let rows = rep["rows"].as_array().unwrap();
    let methods: Vec<&str> = rows.iter().map(|r| r["method"].as_str().unwrap()).collect();
    assert_eq!(
        methods,
        vec!["hold still", "constant velocity", "KBM", "TartanDrive"]
    );
    let again = rows.iter().find(|r| r["model_id"] == "kbm").unwrap()["metrics"]["rmse_pooled"]
        .as_f64()
        .unwrap();
    assert!((again - kbm_rmse).abs() < 1e-12, "{again} vs {kbm_rmse}");

    // Acceptance (issue 26): each figure recomputed from the predictions' Parquet and the
    // frames by a script that does not use mcrl, equal to the eval's JSON and to the
    // predictions' metadata within 1e-5 relative.
    for id in ["kbm", "gru"] {
        let row = rows.iter().find(|r| r["model_id"] == id).unwrap();
        let by_script = recompute_table2(&store, id);
        assert_eq!(
            by_script["samples"], row["metrics"]["samples"],
            "{id}: {by_script}"
        );
        assert_eq!(by_script["steps"], 80, "{id}: {by_script}");
        let metas = predictions_metadata(&store, id);
        for key in FIGURES {
            let ours = row["metrics"][key].as_f64().unwrap();
            let theirs = by_script[key].as_f64().unwrap();
            assert!(
                close(ours, theirs),
                "{id} {key}: mcrl {ours}, script {theirs}"
            );
            for m in &metas {
                let stored = m[key].as_f64().unwrap();
                assert!(
                    close(ours, stored),
                    "{id} {key}: eval {ours}, metadata {stored}"
                );
            }
            println!("{id} {key}: mcrl {ours:.6}, recompute_table2.py {theirs:.6}");
        }
        // The figures differ as their definitions say: the final step summed over 7
        // components is well above the pooled mean.
        let m = &row["metrics"];
        assert!(
            m["rmse_tartandrive"].as_f64() > m["rmse_pooled"].as_f64(),
            "{m}"
        );
        assert_eq!(metas[0]["authors_batch"], 64);
    }
    // With more than 64 test samples the authors' figure (a mean of per-batch RMSEs) parts
    // from the pooled one: a KBM on a 0.1 s stride.
    let o = run_mcrl(&[
        "dynamics",
        "train",
        "--store",
        s,
        "--model-id",
        "kbm-dense",
        "--predictor",
        "kbm",
        "--stride-s",
        "0.1",
        "-q",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = run_mcrl(&[
        "dynamics",
        "eval",
        "--store",
        s,
        "--model-id",
        "kbm-dense",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let dense: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let m = &dense["rows"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["model_id"] == "kbm-dense")
        .unwrap()["metrics"];
    let by_script = recompute_table2(&store, "kbm-dense");
    assert!(m["authors_batches"].as_u64().unwrap() >= 2, "{m}");
    assert_eq!(by_script["authors_batches"], m["authors_batches"]);
    for key in FIGURES {
        let (ours, theirs) = (m[key].as_f64().unwrap(), by_script[key].as_f64().unwrap());
        assert!(
            close(ours, theirs),
            "kbm-dense {key}: mcrl {ours}, script {theirs}"
        );
        println!(
            "kbm-dense {key}: mcrl {ours:.6}, recompute_table2.py {theirs:.6} ({} samples, {} batches)",
            m["samples"], m["authors_batches"]
        );
    }
    let (pooled, authors) = (
        m["rmse_pooled"].as_f64().unwrap(),
        m["rmse_authors"].as_f64().unwrap(),
    );
    assert!(!close(pooled, authors), "{m}");
    let o = run_mcrl(&[
        "dynamics",
        "eval",
        "--store",
        s,
        "--model-id",
        "gru",
        "--baseline",
        "kbm",
    ]);
    let text = stdout(&o);
    assert!(text.contains("paper Table 2"), "{text}");
    // A paper figure stands beside the metric that produced it: KBM's after its
    // rmse_tartandrive, before its rmse_authors.
    let kbm_line = text
        .lines()
        .find(|l| l.starts_with("KBM "))
        .unwrap_or_else(|| panic!("no KBM line in {text}"));
    let kbm = rows.iter().find(|r| r["model_id"] == "kbm").unwrap();
    let cell = |key: &str| format!("{:.4}", kbm["metrics"][key].as_f64().unwrap());
    let at = |needle: &str| {
        kbm_line
            .find(needle)
            .unwrap_or_else(|| panic!("{needle} not in {kbm_line}"))
    };
    let (td, paper, authors) = (
        at(&cell("rmse_tartandrive")),
        at("1.1638"),
        kbm_line.rfind(&cell("rmse_authors")).unwrap(),
    );
    assert!(td < paper && paper < authors, "{kbm_line}");
    for (id, value) in [("kbm", 1.1638), ("gru", 0.1674)] {
        let paper = &rows.iter().find(|r| r["model_id"] == id).unwrap()["paper"];
        assert_eq!(paper[0]["metric"], "rmse_tartandrive", "{id}: {paper}");
        assert_eq!(paper[0]["value"].as_f64(), Some(value), "{id}: {paper}");
    }

    // The API: a stored window, a raw history, and bad input.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .unwrap();
    let child = crate::common::mcrl()
        .args([
            "serve",
            "--store",
            s,
            "--addr",
            &format!("127.0.0.1:{port}"),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let _serve = KillOnDrop(child);
    let t = Instant::now();
    while http(port, "GET", "/healthz", "").map(|r| r.0) != Some(200) {
        assert!(t.elapsed() < Duration::from_secs(60), "serve did not start");
        std::thread::sleep(Duration::from_millis(200));
    }
    let (st, models) = http(port, "GET", "/v1/dynamics/models", "").unwrap();
    assert_eq!(st, 200, "{models}");
    assert_eq!(models["models"].as_array().unwrap().len(), 3, "{models}");
    let test_log = models["models"][0]["test_logs"][0]
        .as_str()
        .unwrap()
        .to_string();
    let o = run_mcrl(&[
        "sql",
        &format!(
            "SELECT t_ns FROM frames WHERE log_id = '{test_log}' ORDER BY t_ns LIMIT 1 OFFSET 200"
        ),
        "--store",
        s,
        "--format",
        "csv",
    ]);
    let t_ns: i64 = stdout(&o).lines().nth(1).unwrap().trim().parse().unwrap();
    let body = format!(r#"{{"model": "kbm", "log_id": "{test_log}", "t_ns": {t_ns}}}"#);
    let (st, r) = http(port, "POST", "/v1/predict/trajectory", &body).unwrap();
    assert_eq!(st, 200, "{r}");
    assert_eq!(r["poses"].as_array().unwrap().len(), 80);
    assert_eq!(r["truth"].as_array().unwrap().len(), 80);
    assert_eq!(r["history"].as_array().unwrap().len(), 80);
    assert!(r["pos_rmse_m"].as_f64().unwrap().is_finite());

    // A raw history: 80 frames of the same log's state and action, from the triplets' window.
    let state: Vec<Vec<f64>> = (0..80)
        .map(|_| {
            let mut f = vec![0.0; 25];
            f[20] = 1.0; // quat_w
            f
        })
        .collect();
    let action: Vec<Vec<f64>> = (0..80).map(|_| vec![0.5, 0.0]).collect();
    let fut: Vec<Vec<f64>> = (0..40).map(|_| vec![0.5, 0.2]).collect();
    let body = serde_json::json!({"model": "gru", "history": {"state": state, "action": action}, "future_action": fut});
    let (st, r) = http(port, "POST", "/v1/predict/trajectory", &body.to_string()).unwrap();
    assert_eq!(st, 200, "{r}");
    assert_eq!(r["poses"].as_array().unwrap().len(), 40);

    for (body, want, needle) in [
        (r#"{"model": "nope", "log_id": "x", "t_ns": 1}"#.to_string(), 404, "unknown dynamics model"),
        (format!(r#"{{"model": "kbm", "log_id": "nolog", "t_ns": {t_ns}}}"#), 404, "no frames"),
        (format!(r#"{{"model": "kbm", "log_id": "{test_log}", "t_ns": 5}}"#), 400, "not within half a frame"),
        (r#"{"model": "kbm"}"#.to_string(), 400, "give either"),
        (
            serde_json::json!({"model": "kbm", "history": {"state": vec![vec![0.0; 25]; 90], "action": vec![vec![0.0; 2]; 90]}, "future_action": [[0.1, 0.0]]}).to_string(),
            400,
            "90 history frames",
        ),
        (
            serde_json::json!({"model": "kbm", "history": {"state": vec![vec![0.0; 24]; 80], "action": vec![vec![0.0; 2]; 80]}, "future_action": [[0.1, 0.0]]}).to_string(),
            400,
            "every frame has 25",
        ),
    ] {
        let (st, r) = http(port, "POST", "/v1/predict/trajectory", &body).unwrap();
        assert_eq!(st, want, "{body}: {r}");
        assert!(r["error"].as_str().unwrap().contains(needle), "{body}: {r}");
    }

    // A stored log whose topic map left channels out (SPEC §11) is refused, naming them. Its
    // own split keeps it out of the other tests' train and test logs.
    let fixtures =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/third_party");
    let bag = fixtures.join("rosbag.js/example-bz2.bag");
    let map = fixtures.join("turtlesim.toml");
    let (json, o) = ingest_json(
        &[bag.as_path()],
        &store,
        &["--topics", map.to_str().unwrap(), "--split", "absent"],
    );
    assert!(o.status.success(), "{json} {}", stderr(&o));
    let log = json["logs"][0]["log_id"].as_str().unwrap();
    let body = format!(r#"{{"model": "kbm", "log_id": "{log}", "t_ns": 1}}"#);
    let (st, r) = http(port, "POST", "/v1/predict/trajectory", &body).unwrap();
    assert_eq!(st, 400, "{r}");
    let error = r["error"].as_str().unwrap();
    assert!(
        error.contains(&format!("log '{log}' lacks the channels")) && error.contains("shock_fl"),
        "{r}"
    );
}

/// The SimCLR baseline through the binary, in a store of its own (the HTTP test counts the
/// models of the shared one).
#[cfg(feature = "torch")]
#[test]
fn dynamics_with_a_simclr_encoder() {
    let store = ingest_store("dynamics-simclr-store");
    let s = store.to_str().unwrap();
    let o = run_mcrl(&[
        "train",
        "--store",
        s,
        "--model-id",
        "simclr",
        "--objective",
        "simclr",
        "--vision",
        "swin-nano",
        "--epochs",
        "2",
        "--batch-size",
        "4",
        "--device",
        "cpu",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let rep: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(rep["embed"].is_null(), "{rep}");
    assert!(rep["global_step"].as_u64().unwrap() >= 2, "{rep}");
    let config: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(store.join("models/simclr/config.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(config["model"]["objective"], "simclr");

    let o = run_mcrl(&[
        "embed",
        "--store",
        s,
        "--model-id",
        "simclr",
        "--device",
        "cpu",
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("locomotion encoder only"),
        "{}",
        stderr(&o)
    );

    let o = run_mcrl(&[
        "dynamics",
        "train",
        "--store",
        s,
        "--model-id",
        "gru-simclr",
        "--predictor",
        "gru",
        "--encoder",
        "simclr",
        "--stride-s",
        "0.5",
        "--epochs",
        "1",
        "--device",
        "cpu",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let trained: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(trained["encoder_unchanged"], true, "{trained}");
    let file: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(store.join("dynamics/model=gru-simclr/config.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(file["encoder"], "simclr");
    assert_eq!(file["encoder_objective"], "simclr");

    let o = run_mcrl(&[
        "dynamics",
        "eval",
        "--store",
        s,
        "--model-id",
        "gru-simclr",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let rep: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let rows = rep["rows"].as_array().unwrap();
    let row = rows.iter().find(|r| r["model_id"] == "gru-simclr").unwrap();
    assert_eq!(row["method"], "SimCLR single-modal (simclr)", "{row}");
    assert_eq!(row["backbone"], "GRU");
    assert_eq!(row["encoder_objective"], "simclr");
    let by_script = recompute_table2(&store, "gru-simclr");
    for key in FIGURES {
        let (ours, theirs) = (
            row["metrics"][key].as_f64().unwrap(),
            by_script[key].as_f64().unwrap(),
        );
        assert!(
            ours.is_finite() && close(ours, theirs),
            "{key}: mcrl {ours}, script {theirs}"
        );
    }
    let o = run_mcrl(&["dynamics", "eval", "--store", s, "--model-id", "gru-simclr"]);
    let text = stdout(&o);
    assert!(text.contains("SimCLR single-modal (simclr)"), "{text}");
}

#[cfg(feature = "torch")]
#[test]
fn dynamics_cli_errors_are_clear() {
    let store = store();
    let s = store.to_str().unwrap();
    let o = run_mcrl(&[
        "dynamics",
        "eval",
        "--store",
        s,
        "--model-id",
        "does-not-exist",
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("dynamics model does-not-exist does not exist"),
        "{}",
        stderr(&o)
    );

    let o = run_mcrl(&[
        "dynamics",
        "train",
        "--store",
        s,
        "--model-id",
        "g",
        "--predictor",
        "gru",
        "--encoder",
        "m",
        "--history-s",
        "7",
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("longer than the encoder's window of 6 s"),
        "{}",
        stderr(&o)
    );

    // A store whose catalog has a log but whose frames table is gone.
    let bare = scratch("dynamics-no-frames");
    let o = run_mcrl(&[
        "ingest",
        synth_logs().join("").to_str().unwrap(),
        "--store",
        bare.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    std::fs::remove_dir_all(bare.join("frames")).unwrap();
    let o = run_mcrl(&[
        "dynamics",
        "train",
        "--store",
        bare.to_str().unwrap(),
        "--model-id",
        "k",
        "--predictor",
        "kbm",
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("no frames"), "{}", stderr(&o));
}

#[cfg(not(feature = "torch"))]
#[test]
fn dynamics_without_libtorch_says_how_to_get_it() {
    let o = run_mcrl(&["dynamics", "eval", "--store", "x", "--model-id", "y"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("without libtorch"), "{}", stderr(&o));
}
