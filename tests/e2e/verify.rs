//! The store's integrity end to end (`mcrl verify`, issue 29): four kinds of damage — a
//! truncated file, a flipped byte inside a data page, a missing file, a catalog row without
//! its files — on a local store and on an S3-compatible server (moto). `mcrl verify` names
//! each damaged file and, with --repair, re-ingests the logs whose sources are still there and
//! quarantines the rest; `mcrl ingest` re-ingests a damaged log instead of skipping it; SQL
//! names the file it could not read; `mcrl serve` starts without the damaged logs and reports
//! them in /healthz and /metrics.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use serde_json::Value;

use crate::common::*;
use crate::object_store::{http, ingest_s3, serve, Moto};

/// Four short synthetic logs (written once per run).
fn four_logs() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let out = scratch("verify-synth");
        let o = run_mcrl(&[
            "synth",
            "--out",
            out.to_str().unwrap(),
            "--logs",
            "4",
            "--seconds",
            "14",
            "--seed",
            "29",
            "--width",
            "128",
            "--height",
            "68",
        ]);
        assert!(o.status.success(), "synth failed: {}", stderr(&o));
        out
    })
}

/// A copy of [`four_logs`] that a test may move files out of, and the log ids, sorted.
fn fresh_logs(name: &str) -> (PathBuf, Vec<String>) {
    let dir = scratch(name);
    let mut ids = Vec::new();
    for e in std::fs::read_dir(four_logs()).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "mcap") {
            let copy = dir.join(p.file_name().unwrap());
            std::fs::copy(&p, &copy).unwrap();
            // Settled (an hour old), so that ingest records the mtime and its next run takes
            // the size-and-mtime fast path.
            let hour_ago = std::time::SystemTime::now() - std::time::Duration::from_secs(3600);
            std::fs::File::options()
                .write(true)
                .open(&copy)
                .unwrap()
                .set_modified(hour_ago)
                .unwrap();
            ids.push(p.file_stem().unwrap().to_string_lossy().to_string());
        }
    }
    ids.sort();
    assert_eq!(ids.len(), 4);
    (dir, ids)
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}

/// `mcrl verify --json` with `extra`; the parsed report and the output.
fn verify_json(mut cmd: Command, store: &str, extra: &[&str]) -> (Value, Output) {
    let o = cmd
        .args(["verify", "--store", store, "--json"])
        .args(extra)
        .output()
        .expect("mcrl runs");
    let v = serde_json::from_slice(&o.stdout).unwrap_or_else(|e| {
        panic!(
            "verify printed no JSON ({e}): {}\n{}",
            stdout(&o),
            stderr(&o)
        )
    });
    (v, o)
}

/// `(log, file, kind)` of every problem of a report's `damaged` list, sorted.
fn problems(damaged: &Value) -> Vec<(String, String, String)> {
    let mut out = Vec::new();
    for log in damaged.as_array().expect("damaged is a list") {
        for p in log["problems"].as_array().expect("problems") {
            out.push((
                log["log_id"].as_str().unwrap().to_string(),
                p["file"].as_str().unwrap().to_string(),
                p["kind"].as_str().unwrap().to_string(),
            ));
        }
    }
    out.sort();
    out
}

/// The end of the path of a log's triplets file: the synthetic logs land in split train or
/// test by the hash of their id, so the split folder is left out. (Only under `triplets/`: an
/// embeddings file ends the same way.)
fn triplets_of(id: &str) -> String {
    format!("/log={id}/part-0.parquet")
}

fn frames_of(id: &str) -> String {
    format!("frames/log={id}/part-0.parquet")
}

/// The four kinds of damage that every test expects, as `(log, file suffix, kind)`.
fn expected(ids: &[String]) -> Vec<(String, String, String)> {
    let t = |i: usize, kind: &str| (ids[i].clone(), triplets_of(&ids[i]), kind.to_string());
    let f = |i: usize| (ids[i].clone(), frames_of(&ids[i]), "missing".to_string());
    let mut want = vec![t(0, "size"), t(1, "checksum"), f(2), f(3), t(3, "missing")];
    want.sort();
    want
}

/// Asserts that `got` is `want` up to the split folder of triplets files.
fn assert_problems(got: &[(String, String, String)], want: &[(String, String, String)]) {
    assert_eq!(got.len(), want.len(), "{got:#?}");
    for w in want {
        assert!(
            got.iter().any(|g| g.0 == w.0
                && g.1.ends_with(&w.1)
                && (!w.1.starts_with('/') || g.1.starts_with("triplets/"))
                && g.2 == w.2),
            "{w:?} not in {got:#?}"
        );
    }
}

/// A row of the ingest summary by log id.
fn log_report<'a>(summary: &'a Value, id: &str) -> &'a Value {
    summary["logs"]
        .as_array()
        .unwrap()
        .iter()
        .find(|l| l["log_id"] == id)
        .unwrap_or_else(|| panic!("{id} not in {summary}"))
}

/// The triplets file of a store folder whose path ends with `suffix`.
fn find_triplets(store: &Path, suffix: &str) -> PathBuf {
    let mut stack = vec![store.join("triplets")];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                if !p.file_name().unwrap().to_string_lossy().starts_with('_') {
                    stack.push(p);
                }
            } else if p.to_string_lossy().ends_with(suffix) {
                return p;
            }
        }
    }
    panic!("no file ending with {suffix} under {}", store.display());
}

fn flip_middle(bytes: &mut [u8]) {
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
}

/// Damages a local store as [`expected`] says.
fn damage_local(store: &Path, ids: &[String]) {
    let truncated = find_triplets(store, &triplets_of(&ids[0]));
    let len = std::fs::metadata(&truncated).unwrap().len();
    std::fs::OpenOptions::new()
        .write(true)
        .open(&truncated)
        .unwrap()
        .set_len(len / 2)
        .unwrap();
    // A byte in the middle of the triplets file: inside the image column's data page.
    let flipped = find_triplets(store, &triplets_of(&ids[1]));
    let mtime = std::fs::metadata(&flipped).unwrap().modified().unwrap();
    let mut bytes = std::fs::read(&flipped).unwrap();
    flip_middle(&mut bytes);
    std::fs::write(&flipped, bytes).unwrap();
    std::fs::File::options()
        .write(true)
        .open(&flipped)
        .unwrap()
        .set_modified(mtime)
        .unwrap();
    std::fs::remove_file(store.join(frames_of(&ids[2]))).unwrap();
    std::fs::remove_dir_all(store.join(format!("frames/log={}", ids[3]))).unwrap();
    let t3 = find_triplets(store, &triplets_of(&ids[3]));
    std::fs::remove_dir_all(t3.parent().unwrap()).unwrap();
}

fn healthz(port: u16) -> Value {
    let (status, body) = http(port, "GET", "/healthz", b"").expect("serve answers");
    assert_eq!(status, 200, "{body}");
    serde_json::from_str(&body).expect("healthz is JSON")
}

/// Serve's report of a damaged store: status, the damaged files, the metrics.
fn assert_serve_reports(port: u16, ids: &[String], triplets_left: u64) {
    let h = healthz(port);
    assert_eq!(h["status"], "degraded", "{h}");
    assert_eq!(h["triplets"], triplets_left, "{h}");
    let files: Vec<(String, String)> = h["damaged"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| {
            (
                d["log_id"].as_str().unwrap().to_string(),
                d["file"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    // Serve checks sizes (and reads what it loads), not checksums: the flipped byte in the
    // image column goes unnoticed there; `mcrl verify` finds it.
    for (i, suffix) in [
        (0, triplets_of(&ids[0])),
        (2, frames_of(&ids[2])),
        (3, frames_of(&ids[3])),
    ] {
        assert!(
            files
                .iter()
                .any(|(l, f)| *l == ids[i] && f.ends_with(&suffix)),
            "{suffix} not in {h}"
        );
    }
    let (status, metrics) = http(port, "GET", "/metrics", b"").unwrap();
    assert_eq!(status, 200);
    assert!(metrics.contains("mcrl_damaged_logs 3"), "{metrics}");
    assert!(
        metrics.contains(&format!("mcrl_damaged_file{{log=\"{}\"", ids[0])),
        "{metrics}"
    );
}

#[test]
fn four_kinds_of_damage_on_a_local_store_are_named_reingested_and_quarantined() {
    let (logs, ids) = fresh_logs("verify-local-logs");
    let store = scratch("verify-local-store");
    let s = store.to_str().unwrap();
    let (first, out) = ingest_json(&[logs.as_path()], &store, &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(first["ingested"], 4, "{first}");
    let (sound, o) = verify_json(mcrl(), s, &[]);
    assert!(o.status.success(), "{sound}");
    assert_eq!(
        (sound["sound"].as_bool(), sound["unverified"].as_u64()),
        (Some(true), Some(0))
    );
    assert_eq!(
        sound["files"], 12,
        "4 catalog rows, 4 frames and 4 triplets files"
    );

    damage_local(&store, &ids);

    // SQL names the file it could not read.
    let o = run_mcrl(&["sql", "SELECT count(*) FROM triplets", "--store", s]);
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(err.contains(&triplets_of(&ids[0])), "{err}");
    assert!(err.contains("mcrl verify --store"), "{err}");

    // verify names every damaged file; --quick misses only the flipped byte.
    let (report, o) = verify_json(mcrl(), s, &[]);
    assert_eq!(o.status.code(), Some(1), "{report}");
    assert_problems(&problems(&report["damaged"]), &expected(&ids));
    let human = run_mcrl(&["verify", "--store", s]);
    assert_eq!(human.status.code(), Some(1));
    assert!(
        stderr(&human).contains(&frames_of(&ids[2])),
        "{}",
        stderr(&human)
    );
    let (quick, _) = verify_json(mcrl(), s, &["--quick"]);
    let quick_logs: Vec<&str> = quick["damaged"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l["log_id"].as_str().unwrap())
        .collect();
    assert_eq!(quick_logs, vec![&ids[0], &ids[2], &ids[3]]);
    assert_eq!(quick["bytes_hashed"], 0);

    // serve starts without the damaged logs and says so.
    {
        let served = serve(mcrl(), s, &[]);
        let left = log_report(&first, &ids[1])["triplets"].as_u64().unwrap();
        assert_serve_reports(served.port, &ids, left);
    }

    // Keep a damaged copy for --repair, then let ingest mend this one.
    let repair_store = scratch("verify-local-repair");
    copy_dir(&store, &repair_store);
    let (again, out) = ingest_json(&[logs.as_path()], &store, &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    for i in [0, 2, 3] {
        let log = log_report(&again, &ids[i]);
        assert_eq!(log["status"], "ingested", "{log}");
        let warning = log["warnings"][0].as_str().unwrap_or("");
        assert!(
            warning.contains("damaged") && warning.contains(&format!("log={}", ids[i])),
            "{log}"
        );
    }
    // The flipped byte keeps size and mtime: the fast path does not read it, --rehash does.
    assert_eq!(log_report(&again, &ids[1])["status"], "skipped");
    let (rehashed, _) = ingest_json(&[logs.as_path()], &store, &["--rehash"]);
    let log = log_report(&rehashed, &ids[1]);
    assert_eq!(log["status"], "ingested", "{log}");
    assert!(
        log["warnings"][0].as_str().unwrap_or("").contains("BLAKE3"),
        "{log}"
    );
    assert_eq!(rehashed["skipped"], 3, "{rehashed}");
    let (mended, o) = verify_json(mcrl(), s, &[]);
    assert!(o.status.success() && mended["sound"] == true, "{mended}");

    // --repair: three logs re-ingested from their sources; the fourth, whose source is gone
    // (a catalog row without its files), quarantined with a record.
    let gone = logs.join(format!("{}.mcap", ids[3]));
    std::fs::rename(&gone, scratch("verify-local-gone").join("moved.mcap")).unwrap();
    let r = repair_store.to_str().unwrap();
    let (repaired, o) = verify_json(mcrl(), r, &["--repair"]);
    assert!(o.status.success(), "{repaired}\n{}", stderr(&o));
    assert_eq!(repaired["after"]["sound"], true, "{repaired}");
    let actions: Vec<(String, String)> = repaired["repairs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| {
            (
                x["log_id"].as_str().unwrap().to_string(),
                x["action"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    let want: Vec<(String, String)> = ids
        .iter()
        .zip(["reingested", "reingested", "reingested", "quarantined"])
        .map(|(id, a)| (id.clone(), a.to_string()))
        .collect();
    assert_eq!(actions, want, "{repaired}");
    let folder = repaired["repairs"][3]["quarantined"][0]["folder"]
        .as_str()
        .unwrap();
    assert!(
        folder.starts_with(&format!("_quarantine/{}/", ids[3])),
        "{folder}"
    );
    let record: Value = serde_json::from_slice(
        &std::fs::read(repair_store.join(folder).join("quarantine.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        record["moved"][0]["from"],
        format!("logs/part-{}.parquet", ids[3])
    );
    assert_eq!(record["problems"][0]["kind"], "missing");
    assert_eq!(record["catalog_row"]["log_id"], ids[3].as_str());
    let o = run_mcrl(&[
        "sql",
        "SELECT count(*) AS n FROM logs",
        "--store",
        r,
        "--format",
        "csv",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(stdout(&o).lines().nth(1), Some("3"));
    let (after, o) = verify_json(mcrl(), r, &[]);
    assert!(o.status.success() && after["sound"] == true, "{after}");
}

/// Damages objects of a bucket with boto3 (from the test venv): `truncate:KEY`, `flip:KEY`
/// (the middle byte) or `delete:KEY`.
fn damage_s3(moto: &Moto, bucket: &str, ops: &[String]) {
    let script = r#"
import sys, boto3
s3 = boto3.client("s3")
bucket = sys.argv[1]
for op in sys.argv[2:]:
    kind, key = op.split(":", 1)
    if kind == "delete":
        s3.delete_object(Bucket=bucket, Key=key)
        continue
    b = bytearray(s3.get_object(Bucket=bucket, Key=key)["Body"].read())
    if kind == "truncate":
        b = b[: len(b) // 2]
    else:
        b[len(b) // 2] ^= 0xFF
    s3.put_object(Bucket=bucket, Key=key, Body=bytes(b))
"#;
    let mut cmd = Command::new(python());
    moto.apply(&mut cmd);
    let o = cmd
        .args(["-c", script, bucket])
        .args(ops)
        .output()
        .expect("python runs");
    assert!(o.status.success(), "boto3 failed: {}", stderr(&o));
}

#[test]
fn four_kinds_of_damage_on_an_s3_store_are_named_reingested_and_quarantined() {
    let moto = Moto::start();
    let bucket = "mcrl-verify";
    moto.create_bucket(bucket);
    let url = format!("s3://{bucket}/store");
    let (logs, ids) = fresh_logs("verify-s3-logs");
    let first = ingest_s3(&moto, &logs, &url, &scratch("verify-s3-ingest"));
    assert_eq!(first["ingested"], 4, "{first}");
    let (sound, o) = verify_json(moto.mcrl(), &url, &[]);
    assert!(o.status.success(), "{sound}\n{}", stderr(&o));

    let keys = moto.keys(bucket);
    let key = |suffix: &str| -> String {
        keys.iter()
            .find(|k| {
                k.ends_with(suffix) && (suffix.starts_with("frames/") || k.contains("/triplets/"))
            })
            .unwrap_or_else(|| panic!("no key ends with {suffix}: {keys:#?}"))
            .clone()
    };
    damage_s3(
        &moto,
        bucket,
        &[
            format!("truncate:{}", key(&triplets_of(&ids[0]))),
            format!("flip:{}", key(&triplets_of(&ids[1]))),
            format!("delete:{}", key(&frames_of(&ids[2]))),
            format!("delete:{}", key(&frames_of(&ids[3]))),
            format!("delete:{}", key(&triplets_of(&ids[3]))),
        ],
    );

    // SQL on the bucket, in place, names the file.
    let o = moto
        .mcrl()
        .args(["sql", "SELECT count(*) FROM triplets", "--store", &url])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(stderr(&o).contains(&triplets_of(&ids[0])), "{}", stderr(&o));

    let (report, o) = verify_json(moto.mcrl(), &url, &[]);
    assert_eq!(o.status.code(), Some(1), "{report}\n{}", stderr(&o));
    assert_problems(&problems(&report["damaged"]), &expected(&ids));

    // serve pulls the bucket and leaves the damaged logs out.
    {
        let work = scratch("verify-s3-serve");
        let served = serve(moto.mcrl(), &url, &["--work-dir", work.to_str().unwrap()]);
        let left = log_report(&first, &ids[1])["triplets"].as_u64().unwrap();
        assert_serve_reports(served.port, &ids, left);
    }

    // An ingest from a fresh work folder checks the bucket's files before skipping.
    let again = ingest_s3(&moto, &logs, &url, &scratch("verify-s3-ingest-2"));
    for i in [0, 2, 3] {
        let log = log_report(&again, &ids[i]);
        assert_eq!(log["status"], "ingested", "{log}");
        assert!(
            log["warnings"][0]
                .as_str()
                .unwrap_or("")
                .contains("damaged"),
            "{log}"
        );
    }
    assert_eq!(log_report(&again, &ids[1])["status"], "skipped");

    // --repair: the flipped byte re-ingested; a log whose frames are gone again and whose
    // source is gone quarantined, in the bucket.
    let keys = moto.keys(bucket);
    let frames2 = keys
        .iter()
        .find(|k| k.ends_with(&frames_of(&ids[2])))
        .unwrap()
        .clone();
    damage_s3(&moto, bucket, &[format!("delete:{frames2}")]);
    std::fs::remove_file(logs.join(format!("{}.mcap", ids[2]))).unwrap();
    let work = scratch("verify-s3-repair");
    let (repaired, o) = verify_json(
        moto.mcrl(),
        &url,
        &["--repair", "--work-dir", work.to_str().unwrap()],
    );
    assert!(o.status.success(), "{repaired}\n{}", stderr(&o));
    let actions: Vec<(&str, &str)> = repaired["repairs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| (x["log_id"].as_str().unwrap(), x["action"].as_str().unwrap()))
        .collect();
    assert_eq!(
        actions,
        vec![
            (ids[1].as_str(), "reingested"),
            (ids[2].as_str(), "quarantined")
        ],
        "{repaired}"
    );
    let keys = moto.keys(bucket);
    let prefix = format!("store/_quarantine/{}/", ids[2]);
    assert!(
        keys.iter()
            .any(|k| k.starts_with(&prefix) && k.ends_with("/quarantine.json")),
        "{keys:#?}"
    );
    assert!(
        !keys
            .iter()
            .any(|k| k.ends_with(&format!("logs/part-{}.parquet", ids[2]))
                && !k.contains("_quarantine")),
        "the catalog row left the tables: {keys:#?}"
    );
    let (after, o) = verify_json(moto.mcrl(), &url, &[]);
    assert!(o.status.success() && after["sound"] == true, "{after}");
    assert_eq!(after["logs"], 3);
}

/// With libtorch: damaged embeddings are quarantined and computed again, and a re-ingested
/// log is re-embedded with every model that had embeddings of it.
#[cfg(feature = "torch")]
#[test]
fn repair_re_embeds_with_each_model_that_had_embeddings() {
    let (logs, ids) = fresh_logs("verify-embed-logs");
    let store = scratch("verify-embed-store");
    let s = store.to_str().unwrap();
    let (first, out) = ingest_json(&[logs.as_path()], &store, &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    let o = run_mcrl(&tiny_train_args(s, "4", &[]));
    assert!(o.status.success(), "train failed: {}", stderr(&o));
    let (sound, o) = verify_json(mcrl(), s, &[]);
    assert!(o.status.success(), "{sound}");

    // ids[0]: its embeddings truncated; ids[1]: its triplets truncated.
    let emb = store.join(format!(
        "embeddings/model=tiny/log={}/part-0.parquet",
        ids[0]
    ));
    let len = std::fs::metadata(&emb).unwrap().len();
    std::fs::OpenOptions::new()
        .write(true)
        .open(&emb)
        .unwrap()
        .set_len(len - 100)
        .unwrap();
    let trip = find_triplets(&store, &triplets_of(&ids[1]));
    let len = std::fs::metadata(&trip).unwrap().len();
    std::fs::OpenOptions::new()
        .write(true)
        .open(&trip)
        .unwrap()
        .set_len(len / 3)
        .unwrap();
    let (report, _) = verify_json(mcrl(), s, &[]);
    let damaged = report["damaged"].as_array().unwrap();
    assert_eq!(damaged.len(), 2, "{report}");
    assert_eq!(damaged[0]["damaged_models"], serde_json::json!(["tiny"]));

    let (repaired, o) = verify_json(mcrl(), s, &["--repair", "--embed-device", "cpu"]);
    assert!(o.status.success(), "{repaired}\n{}", stderr(&o));
    let r = &repaired["repairs"];
    assert_eq!(
        (r[0]["log_id"].as_str(), r[0]["action"].as_str()),
        (Some(ids[0].as_str()), Some("reembedded")),
        "{repaired}"
    );
    assert_eq!(
        r[0]["reembedded"],
        serde_json::json!(["tiny"]),
        "{repaired}"
    );
    assert_eq!(
        (r[1]["log_id"].as_str(), r[1]["action"].as_str()),
        (Some(ids[1].as_str()), Some("reingested")),
        "{repaired}"
    );
    assert_eq!(
        r[1]["reembedded"],
        serde_json::json!(["tiny"]),
        "{repaired}"
    );
    let o = run_mcrl(&[
        "sql",
        &format!(
            "SELECT count(*) AS n FROM embeddings WHERE log = '{}'",
            ids[1]
        ),
        "--store",
        s,
        "--format",
        "csv",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let n_triplets = log_report(&first, &ids[1])["triplets"].as_u64().unwrap();
    assert_eq!(
        stdout(&o).lines().nth(1),
        Some(n_triplets.to_string().as_str())
    );
    let (after, o) = verify_json(mcrl(), s, &[]);
    assert!(o.status.success() && after["sound"] == true, "{after}");
}
