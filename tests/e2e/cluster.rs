//! SQL on an Apache DataFusion Ballista cluster (`--features ballista`): the test starts a real
//! scheduler and executor with `mcrl cluster scheduler|executor` on free loopback ports, ingests
//! the synthetic logs into a local store, and checks that `mcrl sql --cluster df://…` answers
//! exactly what the in-process `mcrl sql` answers over the same store. Without the feature, the
//! test checks that `--cluster` says how to build with it.
#![cfg_attr(not(feature = "ballista"), allow(dead_code, unused_imports))]

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use crate::common::*;
use crate::object_store::{ingest_s3, Moto};

/// A process started by the test, killed on drop.
struct Killed(Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A scheduler and one executor on loopback, both killed on drop.
struct Cluster {
    _executor: Killed,
    _scheduler: Killed,
    port: u16,
    executor_log: PathBuf,
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

/// Status code of `GET path` on the loopback port, or None when nothing answers.
fn http_status(port: u16, path: &str) -> Option<u16> {
    let mut stream = TcpStream::connect(("127.0.0.1", port)).ok()?;
    stream.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    let head =
        format!("GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n\r\n");
    stream.write_all(head.as_bytes()).ok()?;
    let mut response = Vec::new();
    stream.read_to_end(&mut response).ok()?;
    String::from_utf8_lossy(&response)
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

impl Cluster {
    /// A cluster whose processes reach object storage through `moto` when given.
    fn start(moto: Option<&Moto>) -> Cluster {
        let logs = scratch("ballista");
        let port = free_port();
        let log = |name: &str| {
            std::fs::File::create(logs.join(format!("{name}-{port}.log"))).expect("a log file")
        };
        let cmd = || {
            let mut c = mcrl();
            if let Some(m) = moto {
                m.apply(&mut c);
            }
            c
        };
        let scheduler = Killed(
            cmd()
                .args(["--log", "info", "cluster", "scheduler", "--bind"])
                .arg(format!("127.0.0.1:{port}"))
                .stdout(Stdio::null())
                .stderr(log("scheduler"))
                .spawn()
                .expect("the scheduler starts"),
        );
        let flight = free_port();
        let executor = Killed(
            cmd()
                .args(["--log", "info", "cluster", "executor", "--scheduler"])
                .arg(format!("127.0.0.1:{port}"))
                .arg("--bind")
                .arg(format!("127.0.0.1:{flight}"))
                .args(["--concurrent-tasks", "2", "--work-dir"])
                .arg(scratch("ballista-executor-work"))
                .stdout(Stdio::null())
                .stderr(log("executor"))
                .spawn()
                .expect("the executor starts"),
        );
        let cluster = Cluster {
            _executor: executor,
            _scheduler: scheduler,
            port,
            executor_log: logs.join(format!("executor-{port}.log")),
        };
        // /readyz answers 200 once an executor has registered with the scheduler.
        let started = Instant::now();
        while http_status(port, "/readyz") != Some(200) {
            assert!(
                started.elapsed() < Duration::from_secs(60),
                "the Ballista scheduler on 127.0.0.1:{port} had no executor within 60 s \
                 (logs in {})",
                logs.display()
            );
            std::thread::sleep(Duration::from_millis(200));
        }
        cluster
    }

    fn url(&self) -> String {
        format!("df://127.0.0.1:{}", self.port)
    }
}

/// CSV lines of a query (header first, rows sorted), in process or on `cluster`.
fn sql_lines(query: &str, store: &Path, cluster: Option<&str>) -> Vec<String> {
    sql_lines_with(
        mcrl(),
        query,
        store.to_str().expect("a UTF-8 path"),
        cluster,
    )
}

/// [`sql_lines`] with a prepared command (environment) and any `--store`.
fn sql_lines_with(
    mut cmd: std::process::Command,
    query: &str,
    store: &str,
    cluster: Option<&str>,
) -> Vec<String> {
    cmd.args(["sql", query, "--format", "csv", "--store"])
        .arg(store);
    if let Some(url) = cluster {
        cmd.args(["--cluster", url]);
    }
    let o = cmd.output().expect("mcrl runs");
    assert!(
        o.status.success(),
        "{query} failed (cluster {cluster:?}): {}",
        stderr(&o)
    );
    let text = stdout(&o);
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    assert!(!lines.is_empty(), "{query} printed no header");
    lines[1..].sort();
    lines
}

#[cfg(not(feature = "ballista"))]
#[test]
fn cluster_without_the_feature_says_how_to_build_it() {
    let store = scratch("no-ballista-store");
    let (_, out) = ingest_json(&[synth_logs().as_path()], &store, &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    let o = mcrl()
        .args(["sql", "SELECT 1", "--store"])
        .arg(&store)
        .args(["--cluster", "df://127.0.0.1:50050"])
        .output()
        .expect("mcrl runs");
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(
        err.contains("df://127.0.0.1:50050") && err.contains("--features ballista"),
        "{err}"
    );
    let o = run_mcrl(&["cluster", "scheduler"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--features ballista"), "{}", stderr(&o));
}

#[cfg(feature = "ballista")]
#[test]
fn sql_on_a_ballista_cluster_matches_local_sql() {
    let store = scratch("ballista-store");
    let (summary, out) = ingest_json(&[synth_logs().as_path()], &store, &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(summary["ingested"], 3, "{summary}");
    let cluster = Cluster::start(None);
    let url = cluster.url();

    let first_log = sql_lines("SELECT min(log_id) AS id FROM logs", &store, None);
    let first_log = first_log[1].clone();
    let queries = cluster_queries(&first_log);
    for q in &queries {
        let local = sql_lines(q, &store, None);
        assert!(local.len() > 1, "{q} found no rows locally: {local:?}");
        let remote = sql_lines(q, &store, Some(&url));
        assert_eq!(remote, local, "{q}");
    }

    // The executor ran the tasks (its log is at info level).
    let log = std::fs::read_to_string(&cluster.executor_log).unwrap_or_default();
    assert!(
        log.matches("Finished task").count() >= queries.len(),
        "the executor log shows too few tasks:\n{log}"
    );

    // The join agrees with the catalog: every log's triplets are all there.
    for line in &sql_lines(&queries[3], &store, Some(&url))[1..] {
        let cols: Vec<&str> = line.split(',').collect();
        assert_eq!(cols[2], cols[3], "{line}");
    }

    // A scheduler without executors is refused up front (a job would wait in its queue).
    let lone = free_port();
    let _lone = Killed(
        mcrl()
            .args(["cluster", "scheduler", "--bind"])
            .arg(format!("127.0.0.1:{lone}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("the scheduler starts"),
    );
    let started = Instant::now();
    while http_status(lone, "/readyz").is_none() {
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "no scheduler on {lone}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let o = mcrl()
        .args(["sql", "SELECT 1", "--store"])
        .arg(&store)
        .args(["--cluster", &format!("df://127.0.0.1:{lone}")])
        .output()
        .expect("mcrl runs");
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("no executor registered"),
        "{}",
        stderr(&o)
    );

    // A scheduler that is not there is named in the error.
    let gone = format!("df://127.0.0.1:{}", free_port());
    let o = mcrl()
        .args(["sql", "SELECT 1", "--store"])
        .arg(&store)
        .args(["--cluster", &gone])
        .output()
        .expect("mcrl runs");
    assert!(!o.status.success());
    assert!(stderr(&o).contains(&gone), "{}", stderr(&o));
}

/// The queries both cluster tests compare with in-process SQL.
#[cfg(feature = "ballista")]
fn cluster_queries(first_log: &str) -> Vec<String> {
    vec![
        "SELECT split, count(*) AS n FROM triplets GROUP BY split".to_string(),
        // Rounded: partial aggregates may be summed in another order across executor tasks.
        "SELECT split, log, round(avg(accel_z_std), 9) AS a, round(max(speed_max), 9) AS m, \
         count(*) AS n FROM triplets GROUP BY split, log"
            .to_string(),
        format!(
            "SELECT triplet_id, window_index, log FROM triplets WHERE log = '{first_log}' \
             AND window_index < 5"
        ),
        "SELECT l.log_id, l.split, l.n_triplets, count(t.triplet_id) AS n \
         FROM logs l JOIN triplets t ON t.log_id = l.log_id \
         GROUP BY l.log_id, l.split, l.n_triplets"
            .to_string(),
        "SELECT log, count(*) AS n FROM frames GROUP BY log".to_string(),
    ]
}

/// Ballista on object storage: the scheduler and the executor get the same AWS_* variables
/// (pointing at moto) and read an s3:// store themselves; every query answers what the
/// in-process SQL answers on the same bucket, and what it answers on a local ingest of the
/// same logs.
#[cfg(feature = "ballista")]
#[test]
fn sql_on_a_ballista_cluster_reads_an_s3_store() {
    let moto = Moto::start();
    moto.create_bucket("mcrl-ballista");
    let url = "s3://mcrl-ballista/fleet";
    let first = ingest_s3(&moto, synth_logs(), url, &scratch("ballista-s3-work"));
    assert_eq!(first["ingested"], 3, "{first}");
    let local = scratch("ballista-s3-local");
    let (_, out) = ingest_json(&[synth_logs().as_path()], &local, &[]);
    assert!(out.status.success(), "{}", stderr(&out));

    let cluster = Cluster::start(Some(&moto));
    let first_log = sql_lines_with(moto.mcrl(), "SELECT min(log_id) AS id FROM logs", url, None);
    for q in cluster_queries(&first_log[1]) {
        let in_process = sql_lines_with(moto.mcrl(), &q, url, None);
        assert!(in_process.len() > 1, "{q} found no rows: {in_process:?}");
        let on_cluster = sql_lines_with(moto.mcrl(), &q, url, Some(&cluster.url()));
        assert_eq!(on_cluster, in_process, "{q}");
        assert_eq!(sql_lines(&q, &local, None), in_process, "{q} (local store)");
    }
    let log = std::fs::read_to_string(&cluster.executor_log).unwrap_or_default();
    assert!(
        log.matches("Finished task").count() >= 5,
        "the executor log shows too few tasks:\n{log}"
    );
}
