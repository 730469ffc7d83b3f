//! A store that stays fresh: incremental `mcrl embed` (per-log embeddings, stamped with what
//! they were computed from), `mcrl ingest --watch` (complete files only, each once, across
//! restarts, bad files reported once), and the freshness of a new log end to end (dropped into
//! a watched folder → ingested → embedded → answered by `/v1/search/scenes`). The embedding
//! parts need libtorch (`--features torch`); without it the watcher is tested on its own.
#![cfg_attr(not(feature = "torch"), allow(dead_code, unused_imports))]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{channel, Receiver};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::common::*;
use crate::object_store::{http, serve, Moto};

/// How long a test waits for something that should happen in seconds before calling it a bug.
const PATIENCE: Duration = Duration::from_secs(240);

/// Synthetic logs of their own (names unlike the other tests'), small images, 20 s each.
fn logs(name: &str, n: usize, seconds: u32, seed: u32) -> Vec<PathBuf> {
    let out = scratch(name);
    let o = run_mcrl(&[
        "synth",
        "--out",
        out.to_str().unwrap(),
        "--logs",
        &n.to_string(),
        "--seconds",
        &seconds.to_string(),
        "--seed",
        &seed.to_string(),
        "--width",
        "128",
        "--height",
        "68",
    ]);
    assert!(o.status.success(), "synth failed: {}", stderr(&o));
    let mut files: Vec<PathBuf> = std::fs::read_dir(&out)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    assert_eq!(files.len(), n);
    files
}

fn log_id(path: &Path) -> String {
    path.file_stem().unwrap().to_string_lossy().to_string()
}

/// A store with the synth logs and a tiny model `tiny` trained on them (once per run); tests
/// copy the model folder into their own stores.
#[cfg(feature = "torch")]
fn tiny_model() -> &'static PathBuf {
    static STORE: OnceLock<PathBuf> = OnceLock::new();
    STORE.get_or_init(|| {
        let store = scratch("tiny-model-store");
        let (summary, out) = ingest_json(&[synth_logs().as_path()], &store, &[]);
        assert!(out.status.success(), "{}", stderr(&out));
        assert_eq!(summary["ingested"], 3);
        let o = run_mcrl(&tiny_train_args(
            store.to_str().unwrap(),
            "8",
            &["--max-steps", "2", "--no-embed", "--quiet"],
        ));
        assert!(o.status.success(), "train failed: {}", stderr(&o));
        store
    })
}

#[cfg(feature = "torch")]
fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).unwrap();
        }
    }
}

/// A store with the tiny model in it.
#[cfg(feature = "torch")]
fn store_with_model(name: &str) -> PathBuf {
    let store = scratch(name);
    mcrl_store::Store::open(&store).unwrap();
    copy_dir(
        &mcrl_store::Store::at(tiny_model()).model_dir("tiny"),
        &mcrl_store::Store::at(&store).model_dir("tiny"),
    );
    store
}

#[cfg(feature = "torch")]
fn embed(store: &Path, extra: &[&str]) -> (Value, String) {
    let mut args = vec![
        "embed",
        "--store",
        store.to_str().unwrap(),
        "--model-id",
        "tiny",
        "--device",
        "cpu",
    ];
    args.extend(extra);
    let o = run_mcrl(&args);
    assert!(o.status.success(), "embed failed: {}", stderr(&o));
    let json = if extra.contains(&"--json") {
        serde_json::from_slice(&o.stdout).expect("embed --json prints its report")
    } else {
        Value::Null
    };
    (json, stderr(&o))
}

/// `mcrl embed` embeds what is new or changed, and nothing else.
#[cfg(feature = "torch")]
#[test]
fn embed_is_incremental_per_log() {
    let store = store_with_model("embed-incremental");
    let files = logs("embed-incremental-logs", 3, 20, 41);
    let (_, out) = ingest_json(&[files[0].as_path(), files[1].as_path()], &store, &[]);
    assert!(out.status.success(), "{}", stderr(&out));

    let (first, _) = embed(&store, &["--json"]);
    let mut two = vec![log_id(&files[0]), log_id(&files[1])];
    two.sort();
    assert_eq!(first["logs"], json!(two), "{first}");
    let rows = first["rows"].as_u64().unwrap();
    assert!(rows > 0);

    // Unchanged store: nothing to do, and it says so.
    let (_, text) = embed(&store, &[]);
    assert!(text.contains("nothing to embed"), "{text}");
    assert!(text.contains("up to date for all 2 logs"), "{text}");

    // One more log: exactly that one.
    let (_, out) = ingest_json(&[files[2].as_path()], &store, &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    let (third, _) = embed(&store, &["--json"]);
    assert_eq!(third["logs"], json!([log_id(&files[2])]), "{third}");
    assert_eq!(third["up_to_date"], 2);

    // Re-ingesting a log republishes its triplets: it is embedded again, alone.
    let (_, out) = ingest_json(&[files[1].as_path()], &store, &["--force"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let (again, _) = embed(&store, &["--json"]);
    assert_eq!(again["logs"], json!([log_id(&files[1])]), "{again}");

    // --all redoes everything; the SQL table has one partition per log.
    let (all, _) = embed(&store, &["--json", "--all"]);
    assert_eq!(all["logs"].as_array().map(Vec::len), Some(3));
    let o = run_mcrl(&[
        "sql",
        "SELECT count(DISTINCT log) AS logs, count(*) AS n FROM embeddings WHERE model = 'tiny'",
        "--store",
        store.to_str().unwrap(),
        "--format",
        "csv",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let line = stdout(&o).lines().nth(1).unwrap_or_default().to_string();
    let n_triplets: u64 = {
        let o = run_mcrl(&[
            "sql",
            "SELECT count(*) FROM triplets",
            "--store",
            store.to_str().unwrap(),
            "--format",
            "csv",
        ]);
        stdout(&o).lines().nth(1).unwrap().trim().parse().unwrap()
    };
    assert_eq!(line, format!("3,{n_triplets}"));

    // The old single-folder layout: readers refuse it and say how to migrate, embed migrates.
    let legacy = scratch("embed-legacy");
    mcrl_store::Store::open(&legacy).unwrap();
    copy_dir(&store, &legacy);
    let s = mcrl_store::Store::at(&legacy);
    let model_dir = s.embeddings_dir("tiny");
    for (i, log) in s.embedded_logs("tiny").unwrap().iter().enumerate() {
        let dir = s.embeddings_log_dir("tiny", log);
        std::fs::rename(
            dir.join(mcrl_store::part_file_name(0)),
            model_dir.join(mcrl_store::part_file_name(i)),
        )
        .unwrap();
        std::fs::remove_dir(&dir).unwrap();
    }
    let o = run_mcrl(&[
        "eval",
        "retrieval",
        "--store",
        legacy.to_str().unwrap(),
        "--model-id",
        "tiny",
        "--split",
        "train",
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("mcrl embed") && stderr(&o).contains("migrate"),
        "{}",
        stderr(&o)
    );
    let (migrated, _) = embed(&legacy, &["--json"]);
    assert_eq!(migrated["migrated"], 3, "{migrated}");
    assert_eq!(
        migrated["logs"],
        json!([]),
        "migration runs no model: {migrated}"
    );
    assert_eq!(s.embedded_logs("tiny").unwrap().len(), 3);
}

/// A watcher process whose JSON events arrive on a channel; SIGTERM on drop.
struct Watcher {
    child: Option<Child>,
    events: Receiver<Value>,
    seen: Vec<Value>,
}

impl Watcher {
    fn start(
        mut cmd: Command,
        source: impl AsRef<std::ffi::OsStr>,
        store: impl AsRef<std::ffi::OsStr>,
        extra: &[&str],
    ) -> Watcher {
        let mut child = cmd
            .arg("ingest")
            .arg("--watch")
            .arg(source)
            .arg("--store")
            .arg(store)
            .args([
                "--json",
                "--poll-s",
                "0.2",
                "--settle-s",
                "0.5",
                "--jobs",
                "2",
            ])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("the watcher starts");
        let stdout = child.stdout.take().unwrap();
        let (tx, events) = channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if let Ok(v) = serde_json::from_str::<Value>(&line) {
                    if tx.send(v).is_err() {
                        break;
                    }
                }
            }
        });
        Watcher {
            child: Some(child),
            events,
            seen: Vec::new(),
        }
    }

    /// Waits for an event for which `want` holds; returns it.
    fn wait_for(&mut self, what: &str, want: impl Fn(&Value) -> bool) -> Value {
        if let Some(e) = self.seen.iter().find(|e| want(e)) {
            return e.clone();
        }
        let deadline = Instant::now() + PATIENCE;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.events.recv_timeout(left) {
                Ok(e) => {
                    self.seen.push(e.clone());
                    if want(&e) {
                        return e;
                    }
                }
                Err(_) => panic!("no {what} event within {PATIENCE:?}; saw {:#?}", self.seen),
            }
        }
    }

    fn count(&self, event: &str) -> usize {
        self.seen.iter().filter(|e| e["event"] == event).count()
    }

    /// SIGTERM, then the exit status; every event is in `seen` afterwards.
    fn stop(&mut self) -> std::process::ExitStatus {
        let mut child = self.child.take().expect("running");
        let o = Command::new("kill")
            .args(["-TERM", &child.id().to_string()])
            .status()
            .expect("kill runs");
        assert!(o.success());
        let status = child.wait().expect("the watcher exits");
        while let Ok(e) = self.events.recv_timeout(Duration::from_secs(5)) {
            self.seen.push(e);
        }
        status
    }
}

impl Drop for Watcher {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn is(event: &'static str, log: String) -> impl Fn(&Value) -> bool {
    move |e| {
        e["event"] == event
            && (e["log_id"] == log.as_str()
                || e["logs"]
                    .as_array()
                    .is_some_and(|a| a.iter().any(|x| x == log.as_str())))
    }
}

/// A search by one of the log's triplets answers 200.
fn searchable(port: u16, triplet: &str) -> bool {
    let body = serde_json::to_vec(&json!({ "triplet_id": triplet, "k": 3 })).unwrap();
    http(port, "POST", "/v1/search/scenes", &body).is_some_and(|(s, _)| s == 200)
}

/// The log's first triplet id, once its triplets are in the store (asked over `/v1/sql`,
/// which reads the files as they are).
fn first_triplet(port: u16, log: &str) -> Option<String> {
    let q = format!(
        "SELECT triplet_id FROM triplets WHERE log = '{log}' ORDER BY window_index LIMIT 1"
    );
    let body = serde_json::to_vec(&json!({ "query": q })).unwrap();
    let (status, text) = http(port, "POST", "/v1/sql", &body)?;
    if status != 200 {
        return None;
    }
    let v: Value = serde_json::from_str(&text).ok()?;
    v["rows"][0]["triplet_id"].as_str().map(String::from)
}

/// Waits until a search by the first triplet of `log` answers 200; returns that triplet id.
fn wait_searchable(port: u16, log: &str) -> String {
    let started = Instant::now();
    loop {
        if let Some(id) = first_triplet(port, log) {
            if searchable(port, &id) {
                return id;
            }
        }
        assert!(
            started.elapsed() < PATIENCE,
            "log {log} not searchable within {PATIENCE:?}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The done-when of the watcher: two logs dropped while it runs, a half-written file that
/// completes later, a bad file — the good logs land (and, with libtorch, become searchable),
/// the bad one is reported once, the half-written one lands when complete, and a restart
/// re-ingests nothing.
#[test]
fn watch_ingests_complete_logs_once_and_survives_a_restart() {
    let files = logs("watch-logs", 4, 20, 52);
    let dir = scratch("watch-incoming");
    #[cfg(feature = "torch")]
    let store = store_with_model("watch-store");
    #[cfg(not(feature = "torch"))]
    let store = scratch("watch-store");
    #[cfg(feature = "torch")]
    let embed_args: &[&str] = &["--embed-with", "tiny", "--embed-device", "cpu"];
    #[cfg(not(feature = "torch"))]
    let embed_args: &[&str] = &[];
    #[cfg(feature = "torch")]
    let served = serve(mcrl(), store.to_str().unwrap(), &["--reload-s", "1"]);

    let mut w = Watcher::start(mcrl(), &dir, &store, embed_args);
    w.wait_for("watching", |e| e["event"] == "watching");
    // Two logs dropped while it runs.
    for f in &files[..2] {
        std::fs::copy(f, dir.join(f.file_name().unwrap())).unwrap();
    }
    // A half-written one: no MCAP footer yet.
    let third = std::fs::read(&files[2]).unwrap();
    let half = dir.join(files[2].file_name().unwrap());
    std::fs::write(&half, &third[..third.len() / 2]).unwrap();
    // A bad one: both MCAP magics, garbage in between.
    let bad = dir.join("broken_log.mcap");
    let mut junk = b"\x89MCAP0\r\n".to_vec();
    junk.extend((0..4096u32).map(|i| (i * 7 % 251) as u8));
    junk.extend(b"\x89MCAP0\r\n");
    std::fs::write(&bad, junk).unwrap();

    for f in &files[..2] {
        w.wait_for("ingested", is("ingested", log_id(f)));
    }
    w.wait_for("failed", |e| {
        e["event"] == "failed" && e["log_id"] == "broken_log"
    });
    w.wait_for("waiting", |e| {
        e["event"] == "waiting"
            && e["path"]
                .as_str()
                .is_some_and(|p| p.ends_with(".mcap") && p.contains(&log_id(&files[2])))
    });
    assert!(!w
        .seen
        .iter()
        .any(|e| e["event"] == "ingested" && e["log_id"] == log_id(&files[2]).as_str()));
    // The rest of the half-written file arrives.
    {
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(&half)
            .unwrap();
        f.write_all(&third[third.len() / 2..]).unwrap();
    }
    w.wait_for("ingested", is("ingested", log_id(&files[2])));
    #[cfg(feature = "torch")]
    for f in &files[..3] {
        w.wait_for("embedded", is("embedded", log_id(f)));
        wait_searchable(served.port, &log_id(f));
    }
    assert!(w.stop().success(), "the watcher exits cleanly on SIGTERM");
    assert_eq!(
        w.count("failed"),
        1,
        "the bad file is reported once: {:#?}",
        w.seen
    );
    assert_eq!(w.count("ingested"), 3, "{:#?}", w.seen);
    let stopped = w.wait_for("stopped", |e| e["event"] == "stopped");
    assert_eq!(
        (stopped["ingested"].as_u64(), stopped["failed"].as_u64()),
        (Some(3), Some(1))
    );

    let o = run_mcrl(&[
        "sql",
        "SELECT count(*) AS n FROM logs",
        "--store",
        store.to_str().unwrap(),
        "--format",
        "csv",
    ]);
    assert_eq!(stdout(&o).lines().nth(1), Some("3"), "{}", stderr(&o));

    // A restart re-ingests nothing (and hashes nothing: the catalog says they are done), and
    // reports no failure again.
    let mut again = Watcher::start(mcrl(), &dir, &store, embed_args);
    again.wait_for("caught up", |e| e["event"] == "caught_up");
    for event in ["ingesting", "ingested", "skipped", "failed", "embedded"] {
        assert_eq!(
            again.count(event),
            0,
            "{event} after a restart: {:#?}",
            again.seen
        );
    }
    assert_eq!(again.count("known_failures"), 1);

    // SIGTERM while a log is being ingested: it lands whole, then the watcher stops.
    std::fs::copy(&files[3], dir.join(files[3].file_name().unwrap())).unwrap();
    again.wait_for("ingesting", |e| e["event"] == "ingesting");
    assert!(again.stop().success());
    assert_eq!(again.count("ingested"), 1, "{:#?}", again.seen);
    let staging = mcrl_store::Store::at(&store).staging_dir();
    assert_eq!(
        std::fs::read_dir(&staging).map(|d| d.count()).unwrap_or(0),
        0,
        "nothing is left half published"
    );
}

/// Freshness: a new 120 s log dropped into a watched folder is answered by
/// `/v1/search/scenes` (ingest + embed + reload); the time it took and where it went are
/// printed (the benchmark, benches/store/freshness.sh, measures it on a release build).
#[cfg(feature = "torch")]
#[test]
fn a_new_log_becomes_searchable_through_the_watcher() {
    let store = store_with_model("fresh-store");
    let dir = scratch("fresh-incoming");
    let served = serve(mcrl(), store.to_str().unwrap(), &["--reload-s", "1"]);
    let mut w = Watcher::start(
        mcrl(),
        &dir,
        &store,
        &["--embed-with", "tiny", "--embed-device", "cpu"],
    );
    w.wait_for("watching", |e| e["event"] == "watching");
    let log = logs("fresh-log", 1, 120, 63).remove(0);
    let id = log_id(&log);
    // Dropped the way a log shipper does: written beside, renamed in.
    let tmp = dir.join(format!(".{id}.part"));
    std::fs::copy(&log, &tmp).unwrap();
    let dropped = Instant::now();
    std::fs::rename(&tmp, dir.join(log.file_name().unwrap())).unwrap();
    let triplet = wait_searchable(served.port, &id);
    let total = dropped.elapsed().as_secs_f64();
    let answered = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64();
    let ingesting = w.wait_for("ingesting", |e| e["event"] == "ingesting");
    let ingested = w.wait_for("ingested", is("ingested", id.clone()));
    let embedded = w.wait_for("embedded", is("embedded", id.clone()));
    let t = |e: &Value| e["t"].as_f64().unwrap_or(0.0);
    let embed_s = embedded["seconds"].as_f64().unwrap_or(0.0);
    let published = embedded["published_t"].as_f64().unwrap_or(0.0);
    eprintln!(
        "freshness (debug build, tiny model, CPU): {total:.1} s from drop to a search by \
         {triplet}: detected after {:.1} s, ingest {:.1} s, embed process until published \
         {:.1} s (of which the embed itself {:.1} s), server reload {:.1} s; the embed process \
         took {embed_s:.1} s in all",
        total - (answered - t(&ingesting)),
        t(&ingested) - t(&ingesting),
        published - t(&ingested),
        embedded["embed_seconds"].as_f64().unwrap_or(0.0),
        answered - published,
    );
    assert!(
        ingested["triplets"].as_u64().unwrap_or(0) >= 50,
        "{ingested}"
    );
    assert!(w.stop().success());
}

/// Uploads a local file to `bucket/key` on moto (which takes unsigned requests).
fn put_object(moto: &Moto, bucket: &str, key: &str, file: &Path) {
    let body = std::fs::read(file).unwrap();
    let (status, text) =
        http(moto.port(), "PUT", &format!("/{bucket}/{key}"), &body).expect("moto answers");
    assert_eq!(status, 200, "PUT {key}: {text}");
}

/// A bucket prefix watched into an s3:// store: objects are ingested as soon as they are
/// listed, each once (a restart with a fresh work folder ingests nothing: the bucket's catalog
/// says they are done), and with libtorch the new logs' embeddings land in the bucket, one
/// folder per log.
#[test]
fn watch_a_bucket_prefix_into_an_s3_store() {
    let moto = Moto::start();
    let bucket = "mcrl-watch";
    moto.create_bucket(bucket);
    let files = logs("watch-s3-logs", 2, 20, 74);
    let store = format!("s3://{bucket}/store");
    let source = format!("s3://{bucket}/incoming");
    #[cfg(feature = "torch")]
    let extra: &[&str] = &["--embed-with", "tiny", "--embed-device", "cpu"];
    #[cfg(not(feature = "torch"))]
    let extra: &[&str] = &[];
    #[cfg(feature = "torch")]
    {
        // The model, as `mcrl train --store s3://…` would have left it.
        let model = mcrl_store::Store::at(tiny_model()).model_dir("tiny");
        let mut stack = vec![model.clone()];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap().flatten() {
                let p = e.path();
                if p.is_dir() {
                    stack.push(p);
                } else {
                    let rel = p
                        .strip_prefix(&model)
                        .unwrap()
                        .to_string_lossy()
                        .to_string();
                    let key = format!("store/{}/{rel}", mcrl_store::rel::model_dir("tiny"));
                    put_object(&moto, bucket, &key, &p);
                }
            }
        }
    }
    let work = scratch("watch-s3-work");
    let mut work_arg = vec!["--work-dir", work.to_str().unwrap()];
    work_arg.extend(extra);
    let mut w = Watcher::start(moto.mcrl(), &source, &store, &work_arg);
    w.wait_for("watching", |e| e["event"] == "watching");
    for f in &files {
        let name = f.file_name().unwrap().to_string_lossy().to_string();
        put_object(&moto, bucket, &format!("incoming/{name}"), f);
        w.wait_for("ingested", is("ingested", log_id(f)));
    }
    #[cfg(feature = "torch")]
    for f in &files {
        w.wait_for("embedded", is("embedded", log_id(f)));
    }
    assert!(w.stop().success());
    assert_eq!(w.count("ingested"), 2, "{:#?}", w.seen);
    let keys = moto.keys(bucket);
    for f in &files {
        assert!(
            keys.contains(&format!(
                "store/{}",
                mcrl_store::rel::catalog_file(&log_id(f))
            )),
            "{keys:#?}"
        );
        #[cfg(feature = "torch")]
        assert!(
            keys.iter().any(|k| k.starts_with(&format!(
                "store/{}/",
                mcrl_store::rel::embeddings_log_dir("tiny", &log_id(f))
            ))),
            "no embeddings of {} in {keys:#?}",
            log_id(f)
        );
    }
    assert!(keys.iter().all(|k| !k.contains("_staging")), "{keys:#?}");

    // A restart from a fresh work folder: the bucket's catalog says both are done.
    let fresh = scratch("watch-s3-work-2");
    let mut again = Watcher::start(
        moto.mcrl(),
        &source,
        &store,
        &["--work-dir", fresh.to_str().unwrap()],
    );
    again.wait_for("caught up", |e| e["event"] == "caught_up");
    assert!(again.stop().success());
    for event in ["ingesting", "ingested", "failed"] {
        assert_eq!(
            again.count(event),
            0,
            "{event} after a restart: {:#?}",
            again.seen
        );
    }
}
