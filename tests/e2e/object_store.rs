//! Object storage as the store, against a real S3-compatible server: the test starts PyPI's
//! `moto[server]` (from the test venv) on loopback, creates a bucket, and runs `mcrl ingest`,
//! `mcrl sql` and `mcrl serve` with `--store s3://…`, comparing with a local ingest.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::*;

/// A moto S3 server on a free loopback port, killed on drop.
pub(crate) struct Moto {
    child: Child,
    port: u16,
}

impl Moto {
    pub(crate) fn start() -> Moto {
        let bin = python()
            .parent()
            .map(|d| d.join("moto_server"))
            .unwrap_or_else(|| PathBuf::from("moto_server"));
        assert!(
            bin.exists(),
            "{} is missing: run `make venv` (requirements-test.txt installs moto[server])",
            bin.display()
        );
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .map(|a| a.port())
            .expect("a free loopback port");
        let log = std::fs::File::create(scratch("moto").join(format!("moto-{port}.log")))
            .expect("moto log file");
        let child = Command::new(&bin)
            .args(["-H", "127.0.0.1", "-p", &port.to_string()])
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("moto_server starts");
        let moto = Moto { child, port };
        let started = Instant::now();
        while http(port, "GET", "/moto-api/", b"").is_none() {
            assert!(
                started.elapsed() < Duration::from_secs(60),
                "moto_server did not answer on 127.0.0.1:{port} within 60 s"
            );
            std::thread::sleep(Duration::from_millis(200));
        }
        moto
    }

    pub(crate) fn port(&self) -> u16 {
        self.port
    }

    fn endpoint(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    pub(crate) fn create_bucket(&self, bucket: &str) {
        let (status, body) =
            http(self.port, "PUT", &format!("/{bucket}"), b"").expect("PUT bucket");
        assert_eq!(status, 200, "cannot create bucket {bucket}: {body}");
    }

    /// Every key of the bucket (moto answers unsigned requests).
    pub(crate) fn keys(&self, bucket: &str) -> Vec<String> {
        let (status, body) = http(
            self.port,
            "GET",
            &format!("/{bucket}?list-type=2&max-keys=1000"),
            b"",
        )
        .expect("list bucket");
        assert_eq!(status, 200, "{body}");
        assert!(
            !body.contains("<IsTruncated>true"),
            "more keys than one listing page"
        );
        let mut keys: Vec<String> = body
            .split("<Key>")
            .skip(1)
            .filter_map(|s| s.split("</Key>").next())
            .map(str::to_string)
            .collect();
        keys.sort();
        keys
    }

    /// `mcrl` with the AWS variables pointing at this server.
    pub(crate) fn mcrl(&self) -> Command {
        let mut cmd = mcrl();
        self.apply(&mut cmd);
        cmd
    }

    /// Points `cmd` at this server with the usual AWS variables (and no proxy).
    pub(crate) fn apply(&self, cmd: &mut Command) {
        for var in [
            "HTTP_PROXY",
            "HTTPS_PROXY",
            "ALL_PROXY",
            "http_proxy",
            "https_proxy",
            "all_proxy",
        ] {
            cmd.env_remove(var);
        }
        cmd.env("AWS_ACCESS_KEY_ID", "test")
            .env("AWS_SECRET_ACCESS_KEY", "test")
            .env("AWS_REGION", "us-east-1")
            .env("AWS_ENDPOINT_URL", self.endpoint())
            .env("AWS_ALLOW_HTTP", "true")
            .env("MCRL_CACHE_DIR", scratch("s3-default-cache"));
    }
}

impl Drop for Moto {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// One HTTP/1.1 request on loopback; `(status, body)` or None when nothing answers.
pub(crate) fn http(port: u16, method: &str, path: &str, body: &[u8]) -> Option<(u16, String)> {
    let mut stream = TcpStream::connect(("127.0.0.1", port)).ok()?;
    stream
        .set_read_timeout(Some(Duration::from_secs(30)))
        .ok()?;
    let head = format!(
        "{method} {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n\
         Content-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    );
    stream.write_all(head.as_bytes()).ok()?;
    stream.write_all(body).ok()?;
    let mut response = Vec::new();
    stream.read_to_end(&mut response).ok()?;
    let text = String::from_utf8_lossy(&response).to_string();
    let status = text.split_whitespace().nth(1)?.parse().ok()?;
    let body = text
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_string())
        .unwrap_or_default();
    Some((status, body))
}

pub(crate) fn ingest_s3(moto: &Moto, logs: &Path, url: &str, work: &Path) -> serde_json::Value {
    let o = moto
        .mcrl()
        .arg("ingest")
        .arg(logs)
        .args(["--store", url, "--json", "--jobs", "2", "--work-dir"])
        .arg(work)
        .output()
        .expect("mcrl runs");
    assert!(
        o.status.success(),
        "ingest into {url} failed: {}",
        stderr(&o)
    );
    serde_json::from_slice(&o.stdout).expect("ingest prints a JSON summary")
}

fn sql_count(cmd: &mut Command, query: &str, store: &str) -> i64 {
    let o = cmd
        .args(["sql", query, "--store", store, "--format", "csv"])
        .output()
        .expect("mcrl runs");
    assert!(o.status.success(), "sql on {store} failed: {}", stderr(&o));
    stdout(&o)
        .lines()
        .nth(1)
        .and_then(|l| l.trim().parse().ok())
        .unwrap_or_else(|| panic!("no count in {:?}", stdout(&o)))
}

/// Relative paths of every file under `root` (sorted, `/`-separated).
fn local_files(root: &Path) -> Vec<String> {
    fn walk(dir: &Path, root: &Path, out: &mut Vec<String>) {
        for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, root, out);
            } else if let Ok(rel) = p.strip_prefix(root) {
                out.push(rel.to_string_lossy().replace('\\', "/"));
            }
        }
    }
    let mut out = Vec::new();
    walk(root, root, &mut out);
    out.sort();
    out
}

#[test]
fn ingest_sql_and_serve_on_an_s3_compatible_server() {
    let moto = Moto::start();
    let bucket = "mcrl-e2e";
    moto.create_bucket(bucket);
    let logs = synth_logs();
    let url = format!("s3://{bucket}/fleet/store");

    let first = ingest_s3(&moto, logs, &url, &scratch("s3-work-1"));
    assert_eq!(first["ingested"], 3, "{first}");
    assert_eq!(first["store"], url.as_str());

    // A second ingest from a fresh work folder skips everything: the bucket's catalog decides.
    let again = ingest_s3(&moto, logs, &url, &scratch("s3-work-2"));
    assert_eq!(
        (again["ingested"].as_u64(), again["skipped"].as_u64()),
        (Some(0), Some(3)),
        "{again}"
    );

    // The bucket holds exactly what a local ingest writes, and no staging leftovers.
    let local = scratch("s3-local-reference");
    let (reference, out) = ingest_json(&[logs.as_path()], &local, &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    let keys = moto.keys(bucket);
    assert!(keys.iter().all(|k| !k.contains("_staging")), "{keys:#?}");
    let remote: Vec<String> = keys
        .iter()
        .map(|k| {
            k.strip_prefix("fleet/store/")
                .unwrap_or_else(|| panic!("{k} outside the prefix"))
                .to_string()
        })
        .collect();
    let expected: Vec<String> = local_files(&local)
        .into_iter()
        .filter(|f| !f.starts_with("_staging/"))
        .collect();
    assert_eq!(remote, expected);
    assert_eq!(remote.iter().filter(|k| k.starts_with("logs/")).count(), 3);

    // SQL on the bucket, in place, agrees with SQL on the local store.
    let q = "SELECT count(*) AS n FROM triplets";
    let local_count = sql_count(&mut mcrl(), q, local.to_str().unwrap());
    assert_eq!(local_count, reference["triplets"].as_i64().unwrap_or(-1));
    assert!(local_count > 0);
    assert_eq!(sql_count(&mut moto.mcrl(), q, &url), local_count);
    assert_eq!(
        sql_count(
            &mut moto.mcrl(),
            "SELECT count(*) FROM logs WHERE split = 'train' OR split <> 'train'",
            &url
        ),
        3
    );
    let o = moto
        .mcrl()
        .args(["sql", q, "--store", "s3://no-such-bucket/x"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(stderr(&o).contains("no-such-bucket"), "{}", stderr(&o));

    // serve pulls the bucket into its work folder and answers from it.
    let work = scratch("s3-serve");
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .unwrap();
    let child = moto
        .mcrl()
        .args([
            "serve",
            "--store",
            &url,
            "--addr",
            &format!("127.0.0.1:{port}"),
            "--work-dir",
        ])
        .arg(&work)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let _serve = KillOnDrop(child);
    let started = Instant::now();
    while http(port, "GET", "/healthz", b"").map(|r| r.0) != Some(200) {
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "serve did not start"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let (status, body) = http(
        port,
        "POST",
        "/v1/sql",
        br#"{"query": "SELECT count(*) AS n FROM triplets"}"#,
    )
    .expect("serve answers");
    assert_eq!(status, 200, "{body}");
    assert!(body.contains(&local_count.to_string()), "{body}");
    let pulled: Vec<String> = local_files(&work)
        .into_iter()
        .filter(|f| !f.starts_with('_') && !f.starts_with('.'))
        .collect();
    assert_eq!(pulled, expected);
}

pub(crate) struct KillOnDrop(pub(crate) Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The training worker on an `s3://` store: `mcrl train` pulls the tables into its work folder,
/// trains, and pushes `models/<id>/` and `embeddings/model=<id>/` back; `mcrl eval` from a
/// fresh work folder then finds them in the bucket.
#[cfg(feature = "torch")]
#[test]
fn train_and_eval_on_an_s3_compatible_server() {
    let moto = Moto::start();
    let bucket = "mcrl-e2e-train";
    moto.create_bucket(bucket);
    let url = format!("s3://{bucket}/store");
    let first = ingest_s3(&moto, synth_logs(), &url, &scratch("s3-train-ingest"));
    assert_eq!(first["ingested"], 3, "{first}");

    let o = moto
        .mcrl()
        .args(tiny_train_args(&url, "8", &["--json", "--work-dir"]))
        .arg(scratch("s3-train-work"))
        .output()
        .expect("mcrl runs");
    assert!(o.status.success(), "train on {url} failed: {}", stderr(&o));
    let report: serde_json::Value =
        serde_json::from_slice(&o.stdout).expect("train --json prints its report");
    assert_eq!(report["epochs_done"], 1, "{report}");

    let keys = moto.keys(bucket);
    for wanted in [
        "store/models/tiny/config.json",
        "store/models/tiny/ckpt/weights.safetensors",
        "store/models/tiny/export/vision_encoder.safetensors",
    ] {
        assert!(
            keys.iter().any(|k| k == wanted),
            "{wanted} not in {keys:#?}"
        );
    }
    assert!(
        keys.iter().any(|k| k.starts_with(&format!(
            "store/{}/",
            mcrl_store::rel::embeddings_dir("tiny")
        )) && k.ends_with(".parquet")),
        "no embeddings in {keys:#?}"
    );
    assert!(keys.iter().all(|k| !k.contains("_staging")), "{keys:#?}");

    let o = moto
        .mcrl()
        .args([
            "eval",
            "retrieval",
            "--store",
            &url,
            "--model-id",
            "tiny",
            "--split",
            "train",
            "--json",
            "--work-dir",
        ])
        .arg(scratch("s3-eval-work"))
        .output()
        .expect("mcrl runs");
    assert!(o.status.success(), "eval on {url} failed: {}", stderr(&o));
    let eval: serde_json::Value =
        serde_json::from_slice(&o.stdout).expect("eval --json prints its report");
    let train_triplets = sql_count(
        &mut moto.mcrl(),
        "SELECT count(*) FROM triplets WHERE split = 'train'",
        &url,
    );
    assert_eq!(eval["n"], train_triplets, "{eval}");
}

/// A `mcrl serve` on a free loopback port (killed on drop), answering once `/healthz` does.
pub(crate) struct Served {
    _child: KillOnDrop,
    pub(crate) port: u16,
}

pub(crate) fn serve(mut cmd: Command, store: &str, extra: &[&str]) -> Served {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port");
    let child = cmd
        .args([
            "serve",
            "--store",
            store,
            "--addr",
            &format!("127.0.0.1:{port}"),
        ])
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("serve starts");
    let served = Served {
        _child: KillOnDrop(child),
        port,
    };
    let started = Instant::now();
    while http(port, "GET", "/healthz", b"").map(|r| r.0) != Some(200) {
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "serve --store {store} did not start"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    served
}

/// The rows of `query` from `mcrl sql --format json` (an empty result is `[]`).
fn cli_rows(mut cmd: Command, store: &str, query: &str) -> serde_json::Value {
    let o = cmd
        .args(["sql", query, "--store", store, "--format", "json"])
        .output()
        .expect("mcrl runs");
    assert!(o.status.success(), "{query} on {store}: {}", stderr(&o));
    serde_json::from_str(stdout(&o).trim())
        .unwrap_or_else(|e| panic!("{query}: mcrl sql printed no JSON ({e}): {}", stdout(&o)))
}

/// The rows of `query` from `POST /v1/sql`.
fn http_rows(port: u16, query: &str) -> serde_json::Value {
    let body = serde_json::to_vec(&serde_json::json!({ "query": query })).unwrap();
    let (status, text) = http(port, "POST", "/v1/sql", &body).expect("serve answers");
    assert_eq!(status, 200, "{query}: {text}");
    let mut v: serde_json::Value = serde_json::from_str(&text).expect("JSON");
    v["rows"].take()
}

/// `mcrl sql` and `/v1/sql` register the tables the same way (one function in the store
/// crate): the same queries give the same rows on an empty store, a populated one and an S3
/// one, including the tables that have no files yet.
#[test]
fn mcrl_sql_and_http_sql_answer_alike_on_empty_local_and_s3_stores() {
    let queries = [
        "SELECT count(*) AS n FROM triplets",
        "SELECT count(*) AS n FROM embeddings",
        "SELECT count(*) AS n, count(DISTINCT log) AS logs FROM frames",
        "SELECT split, count(*) AS n, round(avg(speed_mean), 6) AS v FROM triplets GROUP BY split ORDER BY split",
        "SELECT log_id, split, n_triplets, n_frames FROM logs ORDER BY log_id",
        "SELECT l.log_id, count(t.triplet_id) AS n FROM logs l JOIN triplets t ON t.log = l.log_id GROUP BY l.log_id ORDER BY 1",
        "SELECT triplet_id, window_index, log FROM triplets ORDER BY triplet_id LIMIT 5",
        "SELECT model, log, count(*) AS n FROM embeddings GROUP BY model, log ORDER BY 1, 2",
    ];
    let empty = scratch("sql-eq-empty");
    mcrl_store::Store::open(&empty).expect("an empty store");
    let local = scratch("sql-eq-local");
    let (summary, out) = ingest_json(&[synth_logs().as_path()], &local, &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(summary["ingested"], 3, "{summary}");

    let moto = Moto::start();
    moto.create_bucket("mcrl-sql-eq");
    let url = "s3://mcrl-sql-eq/store";
    let first = ingest_s3(&moto, synth_logs(), url, &scratch("sql-eq-s3-work"));
    assert_eq!(first["ingested"], 3, "{first}");

    let mut answers = Vec::new();
    for (name, store, on_s3) in [
        ("empty", empty.to_str().unwrap().to_string(), false),
        ("local", local.to_str().unwrap().to_string(), false),
        ("s3", url.to_string(), true),
    ] {
        let cmd = || if on_s3 { moto.mcrl() } else { mcrl() };
        let work = scratch(&format!("sql-eq-serve-{name}"));
        let served = serve(cmd(), &store, &["--work-dir", work.to_str().unwrap()]);
        let mut rows = Vec::new();
        for q in queries {
            let from_cli = cli_rows(cmd(), &store, q);
            let from_http = http_rows(served.port, q);
            assert_eq!(from_cli, from_http, "{name} store, {q}");
            rows.push(from_cli);
        }
        answers.push(rows);
    }
    // The empty store answers with zeros and no rows; the local and S3 stores alike.
    assert_eq!(answers[0][0], serde_json::json!([{"n": 0}]));
    assert_eq!(answers[0][3], serde_json::json!([]));
    assert_eq!(answers[1], answers[2]);
    assert!(answers[1][0][0]["n"].as_i64().unwrap_or(0) > 0);
}
