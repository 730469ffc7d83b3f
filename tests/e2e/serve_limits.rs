//! `mcrl serve` survives its clients: the real binary on loopback, over a store ingested from
//! `mcrl synth` logs plus a model of random embeddings, is
//!
//! - stormed for 30 s by memory- and CPU-hungry SQL of many shapes together with ordinary
//!   searches and reads, without a token and again after a restart with `--token`: the process
//!   never dies, its peak RSS (`VmHWM`) stays under the bound it reports (the README's formula),
//!   `/healthz` answers every second, every bomb gets a clear 4xx/429, and the ordinary requests
//!   all succeed;
//! - shown to stop using CPU once a query timed out (its CPU time from `/proc/<pid>/stat`);
//! - checked by Schemathesis (`st run … --checks all`, from the test venv) against its own
//!   OpenAPI description, with and without a token, with zero failures.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use arrow::array::{Array, ArrayRef, FixedSizeListArray, Float32Array, RecordBatch, StringArray};
use arrow::datatypes::{DataType, Field};
use serde_json::{json, Value};

use crate::common::*;

/// Rows of the random model (more than the store's triplets: the rest have no metadata).
const EXTRA_EMBEDDINGS: usize = 5000;

/// The store, ingested once per run: synth logs + a random-embedding model "e2e".
fn store() -> &'static (PathBuf, Vec<String>) {
    static STORE: OnceLock<(PathBuf, Vec<String>)> = OnceLock::new();
    STORE.get_or_init(|| {
        let root = scratch("serve-limits-store");
        let (report, out) = ingest_json(&[synth_logs().as_path()], &root, &[]);
        assert!(out.status.success(), "ingest: {}", stderr(&out));
        assert!(report["ingested"].as_u64().unwrap_or(0) > 0, "{report}");
        let store = mcrl_store::Store::open(&root).expect("store");
        let triplets = read_parquet_dir(&store.table_dir(mcrl_schemas::tables::TRIPLETS));
        let mut ids: Vec<String> = triplets
            .iter()
            .flat_map(|b| {
                let c = b
                    .column_by_name("triplet_id")
                    .expect("triplet_id")
                    .as_any()
                    .downcast_ref::<StringArray>()
                    .expect("utf8")
                    .clone();
                (0..c.len()).map(move |i| c.value(i).to_string())
            })
            .collect();
        assert!(!ids.is_empty());
        let stored = ids.clone();
        ids.extend((0..EXTRA_EMBEDDINGS).map(|i| format!("ghost:{i}")));
        let dim = mcrl_schemas::channels::EMBED_DIM;
        let mut s = 7u64;
        let mut rnd = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        };
        let list = |n: usize, rnd: &mut dyn FnMut() -> f32| -> ArrayRef {
            let f = Arc::new(Field::new("item", DataType::Float32, false));
            let v: Vec<f32> = (0..n * dim).map(|_| rnd()).collect();
            Arc::new(
                FixedSizeListArray::try_new(f, dim as i32, Arc::new(Float32Array::from(v)), None)
                    .expect("list"),
            )
        };
        let schema = Arc::new(arrow::datatypes::Schema::new(vec![
            Field::new("triplet_id", DataType::Utf8, false),
            Field::new("locomotion", mcrl_schemas::tables::embedding_type(), false),
            Field::new("scene", mcrl_schemas::tables::embedding_type(), false),
        ]));
        let n = ids.len();
        let batch = RecordBatch::try_new(
            schema.clone(),
            vec![
                Arc::new(StringArray::from(ids)),
                list(n, &mut rnd),
                list(n, &mut rnd),
            ],
        )
        .expect("batch");
        // Per-log layout (SPEC §5); the ghosts ride along in the first log's file.
        let first_log = triplets
            .first()
            .and_then(|b| b.column_by_name("log_id"))
            .and_then(|c| c.as_any().downcast_ref::<StringArray>())
            .map(|c| c.value(0).to_string())
            .expect("log_id");
        let dir = store.embeddings_log_dir("e2e", &first_log);
        std::fs::create_dir_all(&dir).expect("mkdir");
        let f = std::fs::File::create(dir.join("random.parquet")).expect("create");
        let mut w = parquet::arrow::ArrowWriter::try_new(f, schema, None).expect("writer");
        w.write(&batch).expect("write");
        w.close().expect("close");
        (root, stored)
    })
}

/// One HTTP answer.
struct Resp {
    status: u16,
    headers: Vec<(String, String)>,
    body: Vec<u8>,
}

impl Resp {
    fn json(&self) -> Value {
        serde_json::from_slice(&self.body).unwrap_or(Value::Null)
    }
    fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }
}

/// One request on a fresh connection; `None` when the server did not answer within `timeout`.
fn http(
    port: u16,
    method: &str,
    path: &str,
    body: Option<&Value>,
    token: Option<&str>,
    timeout: Duration,
) -> Option<Resp> {
    let mut s = TcpStream::connect(("127.0.0.1", port)).ok()?;
    s.set_read_timeout(Some(timeout)).ok()?;
    s.set_write_timeout(Some(timeout)).ok()?;
    let body = body.map(|b| serde_json::to_vec(b).expect("json"));
    let mut req = format!("{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n");
    if let Some(t) = token {
        req.push_str(&format!("Authorization: Bearer {t}\r\n"));
    }
    if let Some(b) = &body {
        req.push_str(&format!(
            "Content-Type: application/json\r\nContent-Length: {}\r\n",
            b.len()
        ));
    }
    req.push_str("\r\n");
    let mut bytes = req.into_bytes();
    bytes.extend(body.unwrap_or_default());
    s.write_all(&bytes).ok()?;
    let started = Instant::now();
    let mut buf = Vec::new();
    let mut chunk = [0u8; 65536];
    loop {
        match s.read(&mut chunk) {
            Ok(0) => break,
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
            Err(_) => return None,
        }
        if started.elapsed() > timeout {
            return None;
        }
    }
    let end = buf.windows(4).position(|w| w == b"\r\n\r\n")?;
    let head = String::from_utf8_lossy(&buf[..end]).to_string();
    let mut lines = head.split("\r\n");
    let status = lines.next()?.split_whitespace().nth(1)?.parse().ok()?;
    let headers = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
        .collect();
    Some(Resp {
        status,
        headers,
        body: buf[end + 4..].to_vec(),
    })
}

/// `mcrl serve` as a child process on a free loopback port, killed on drop.
struct Serve {
    child: Child,
    port: u16,
    token: Option<String>,
}

impl Serve {
    fn start(root: &Path, token: Option<&str>, extra: &[&str]) -> Serve {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .map(|a| a.port())
            .expect("a free loopback port");
        let mut cmd = mcrl();
        cmd.arg("serve")
            .arg("--store")
            .arg(root)
            .args(["--addr", &format!("127.0.0.1:{port}"), "--reload-s", "0"])
            .args(extra)
            .env_remove("MCRL_TOKEN")
            .stdout(Stdio::null())
            .stderr(Stdio::null());
        if let Some(t) = token {
            cmd.args(["--token", t]);
        }
        let mut child = cmd.spawn().expect("mcrl serve starts");
        let started = Instant::now();
        loop {
            if let Some(r) = http(port, "GET", "/healthz", None, None, Duration::from_secs(2)) {
                if r.status == 200 {
                    break;
                }
            }
            if let Ok(Some(status)) = child.try_wait() {
                panic!("mcrl serve exited at start: {status}");
            }
            assert!(
                started.elapsed() < Duration::from_secs(120),
                "mcrl serve did not answer /healthz"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        Serve {
            child,
            port,
            token: token.map(String::from),
        }
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }

    fn req(&self, method: &str, path: &str, body: Option<&Value>, timeout: Duration) -> Resp {
        http(
            self.port,
            method,
            path,
            body,
            self.token.as_deref(),
            timeout,
        )
        .unwrap_or_else(|| panic!("{method} {path}: no answer within {timeout:?}"))
    }

    fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// A `/metrics` gauge.
    fn gauge(&self, name: &str) -> f64 {
        let r = self.req("GET", "/metrics", None, Duration::from_secs(10));
        String::from_utf8_lossy(&r.body)
            .lines()
            .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
            .unwrap_or_else(|| panic!("{name} not in /metrics"))
    }
}

impl Drop for Serve {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A `kB` field of `/proc/<pid>/status` (VmRSS, VmHWM), in bytes.
fn proc_status_bytes(pid: u32, key: &str) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("proc status");
    s.lines()
        .find_map(|l| l.strip_prefix(key)?.strip_prefix(':'))
        .and_then(|v| v.split_whitespace().next()?.parse::<u64>().ok())
        .map(|kb| kb * 1024)
        .unwrap_or_else(|| panic!("{key} missing from /proc/{pid}/status"))
}

/// User + system CPU time of a process, in seconds (`/proc/<pid>/stat` fields 14 and 15).
fn cpu_seconds(pid: u32) -> f64 {
    static HZ: OnceLock<f64> = OnceLock::new();
    let hz = *HZ.get_or_init(|| {
        Command::new("getconf")
            .arg("CLK_TCK")
            .output()
            .ok()
            .and_then(|o| String::from_utf8_lossy(&o.stdout).trim().parse().ok())
            .unwrap_or(100.0)
    });
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).expect("proc stat");
    // The command name is in parentheses and may hold spaces: count fields after it.
    let rest = &s[s.rfind(')').expect("stat") + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f[11].parse::<f64>().expect("utime") + f[12].parse::<f64>().expect("stime");
    ticks / hz
}

/// Memory-hungry queries of different shapes: each must be refused by a cap or the pool.
const MEMORY_BOMBS: &[&str] = &[
    "SELECT repeat('x', 1500000000) AS a",
    "SELECT lpad('x', 1000000000, 'yz') AS a",
    "SELECT array_repeat(1, 1000000000) AS a",
    "SELECT range(1, 10000000000) AS a",
    "SELECT regexp_replace(repeat('ab', 100000), '', 'xyzxyz', 'g') AS a",
    "SELECT string_agg(repeat('x', 1000), ',') AS s FROM generate_series(1, 100000000)",
    "SELECT array_agg(a.value) AS v FROM generate_series(1, 100000000) a",
    "WITH RECURSIVE t(s, n) AS (SELECT 'x', 1 UNION ALL SELECT s || s, n + 1 FROM t WHERE n < 64) SELECT max(length(s)) FROM t",
    "SELECT count(*) FROM generate_series(1, 40000000) a JOIN generate_series(1, 40000000) b ON a.value = b.value",
    "SELECT a.value FROM generate_series(1, 200000000) a ORDER BY a.value DESC",
    "SELECT repeat(f.log_id, 2000) AS r FROM frames f",
    "SELECT * FROM triplets CROSS JOIN generate_series(1, 100)",
];

/// CPU-hungry queries of different shapes: each must hit the time limit (or a cap).
const CPU_BOMBS: &[&str] = &[
    "SELECT sum(a.value * b.value + c.value) AS s FROM generate_series(1, 3000) a, generate_series(1, 3000) b, generate_series(1, 3000) c",
    "SELECT count(*) FROM generate_series(1, 100000000000)",
    "SELECT count(*) FROM generate_series(1, 1000000000) g WHERE regexp_like(CAST(g.value AS VARCHAR), '^(1|2|3)+7$')",
    "SELECT count(DISTINCT a.value % 1000003) FROM generate_series(1, 10000000000) a",
    "SELECT count(*) FROM generate_series(1, 300000) a JOIN generate_series(1, 300000) b ON a.value < b.value",
    "SELECT sum(length(upper(repeat(CAST(value AS VARCHAR), 20)))) FROM generate_series(1, 1000000000)",
    "WITH RECURSIVE t(n) AS (SELECT 1 UNION ALL SELECT n + 1 FROM t) SELECT count(*) FROM t",
    "SELECT sum(a.t_ns % 7 + b.t_ns % 5 + c.t_ns % 3) FROM frames a, frames b, frames c",
    "SELECT max(a.value * b.value) FROM generate_series(1, 100000) a, generate_series(1, 100000) b",
];

/// What a bomb may be answered: a clear client error or "busy".
const BOMB_CODES: &[&str] = &[
    "value_too_large",
    "sql_memory_limit",
    "result_too_large",
    "row_limit_exceeded",
    "sql_timeout",
    "cancelled",
    "busy",
];

/// Flags of the storm servers: small limits so that a small machine feels them.
const STORM_FLAGS: &[&str] = &[
    "--sql-timeout-s",
    "2",
    "--sql-concurrency",
    "2",
    "--sql-threads",
    "2",
    "--sql-memory-mb",
    "128",
    "--sql-spill-mb",
    "64",
    "--sql-max-bytes",
    "4000000",
];

fn storm_seconds() -> u64 {
    std::env::var("MCRL_STORM_S")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(30)
}

/// Fires the bombs, ordinary traffic and a health probe at `srv` for `secs` seconds.
fn storm(srv: &mut Serve, ids: &[String], secs: u64) {
    let bound = srv.gauge("mcrl_memory_bound_bytes");
    let rss_before = proc_status_bytes(srv.pid(), "VmRSS");
    assert!(
        bound < 4.0 * (1u64 << 30) as f64,
        "the stated bound ({bound}) is not a useful bound"
    );
    let until = Instant::now() + Duration::from_secs(secs);
    let stop = Arc::new(AtomicBool::new(false));
    let port = srv.port;
    let token = srv.token.clone();
    let failures = Arc::new(Mutex::new(Vec::<String>::new()));

    let mut bombs = Vec::new();
    for (i, q) in MEMORY_BOMBS.iter().chain(CPU_BOMBS).enumerate() {
        let (token, failures) = (token.clone(), failures.clone());
        let q = q.to_string();
        bombs.push(std::thread::spawn(move || {
            let mut answers: Vec<(u16, String)> = Vec::new();
            // Spread the start so that the bombs do not arrive in the same order every time.
            std::thread::sleep(Duration::from_millis(37 * i as u64));
            while Instant::now() < until {
                let r = http(
                    port,
                    "POST",
                    "/v1/sql",
                    Some(&json!({ "query": q })),
                    token.as_deref(),
                    Duration::from_secs(60),
                );
                let Some(r) = r else {
                    failures.lock().unwrap().push(format!("no answer to {q}"));
                    break;
                };
                let code = r.json()["code"].as_str().unwrap_or("").to_string();
                let clear = (400..500).contains(&r.status)
                    && r.json()["error"].as_str().is_some_and(|e| !e.is_empty())
                    && BOMB_CODES.contains(&code.as_str());
                if !clear {
                    failures.lock().unwrap().push(format!(
                        "{q}: {} {}",
                        r.status,
                        String::from_utf8_lossy(&r.body[..r.body.len().min(300)])
                    ));
                }
                if r.status == 429 {
                    assert_eq!(r.header("retry-after"), Some("1"), "{q}");
                    // Bombs not admitted yet knock more often, so that every shape gets in.
                    let wait = if answers.is_empty() { 40 } else { 600 };
                    std::thread::sleep(Duration::from_millis(wait + 7 * i as u64 % 50));
                    continue;
                }
                answers.push((r.status, code));
                std::thread::sleep(Duration::from_millis(800));
            }
            (q, answers)
        }));
    }

    // Ordinary traffic: searches both ways, listing, metadata, images.
    let mut normal = Vec::new();
    for t in 0..2u64 {
        let (stop, token, failures) = (stop.clone(), token.clone(), failures.clone());
        let ids = ids.to_vec();
        normal.push(std::thread::spawn(move || {
            let mut n = 0usize;
            let mut s = 99 + t;
            while !stop.load(Ordering::Relaxed) {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
                let id = &ids[(s >> 33) as usize % ids.len()];
                let seg = id.replace(':', "%3A");
                let reqs: [(&str, String, Option<Value>); 4] = [
                    (
                        "POST",
                        "/v1/search/scenes".into(),
                        Some(json!({"triplet_id": id, "k": 10})),
                    ),
                    (
                        "POST",
                        "/v1/search/locomotion".into(),
                        Some(json!({"triplet_id": id, "k": 5, "split": ["train", "test", "val"]})),
                    ),
                    (
                        "GET",
                        format!("/v1/triplets?limit=5&offset={}", n % 7),
                        None,
                    ),
                    (
                        "GET",
                        if n.is_multiple_of(2) {
                            format!("/v1/triplets/{seg}")
                        } else {
                            format!("/v1/triplets/{seg}/image")
                        },
                        None,
                    ),
                ];
                for (m, p, b) in reqs {
                    match http(
                        port,
                        m,
                        &p,
                        b.as_ref(),
                        token.as_deref(),
                        Duration::from_secs(20),
                    ) {
                        Some(r) if r.status == 200 => {}
                        Some(r) => failures.lock().unwrap().push(format!(
                            "ordinary {m} {p}: {} {}",
                            r.status,
                            String::from_utf8_lossy(&r.body)
                        )),
                        None => failures
                            .lock()
                            .unwrap()
                            .push(format!("ordinary {m} {p}: no answer in 20 s")),
                    }
                }
                n += 1;
            }
            n
        }));
    }

    // The health probe: once a second, answered within the second.
    let mut missed = Vec::new();
    let mut probes = 0;
    let mut peak_rss = 0u64;
    while Instant::now() < until {
        let t = Instant::now();
        match http(port, "GET", "/healthz", None, None, Duration::from_secs(1)) {
            Some(r) if r.status == 200 && t.elapsed() < Duration::from_secs(1) => {}
            other => missed.push(format!(
                "{:.1}s: {:?} after {:?}",
                (until - Duration::from_secs(secs)).elapsed().as_secs_f64(),
                other.map(|r| r.status),
                t.elapsed()
            )),
        }
        probes += 1;
        peak_rss = peak_rss.max(proc_status_bytes(srv.pid(), "VmRSS"));
        assert!(srv.alive(), "mcrl serve died during the storm");
        if let Some(rest) = Duration::from_secs(1).checked_sub(t.elapsed()) {
            std::thread::sleep(rest);
        }
    }
    let mut admitted = Vec::new();
    for b in bombs {
        admitted.push(b.join().expect("bomb thread"));
    }
    stop.store(true, Ordering::Relaxed);
    let rounds: usize = normal.into_iter().map(|h| h.join().expect("client")).sum();
    assert!(srv.alive(), "mcrl serve died");
    let hwm = proc_status_bytes(srv.pid(), "VmHWM");

    eprintln!(
        "storm: {secs} s, bound {:.0} MiB, RSS before {:.0} MiB, peak (VmHWM) {:.0} MiB, \
         {probes} health probes, {rounds} rounds of ordinary requests",
        bound / 1048576.0,
        rss_before as f64 / 1048576.0,
        hwm as f64 / 1048576.0
    );
    for (q, answers) in &admitted {
        let mut codes: Vec<String> = answers.iter().map(|(s, c)| format!("{s} {c}")).collect();
        codes.sort();
        codes.dedup();
        eprintln!("  {:>3}× {codes:?}  {q}", answers.len());
    }
    let failures = failures.lock().unwrap().clone();
    assert!(
        failures.is_empty(),
        "{} failures: {failures:#?}",
        failures.len()
    );
    assert!(missed.is_empty(), "/healthz missed: {missed:#?}");
    // On a small machine the gate may have refused a shape for the whole storm (each 429 is
    // correct): those are sent once more, alone, and must get a clear refusal in bounded time.
    for (q, answers) in &admitted {
        if !answers.is_empty() {
            continue;
        }
        let give_up = Instant::now() + Duration::from_secs(60);
        loop {
            let r = http(
                port,
                "POST",
                "/v1/sql",
                Some(&json!({ "query": q })),
                token.as_deref(),
                Duration::from_secs(60),
            )
            .unwrap_or_else(|| panic!("no answer, alone after the storm: {q}"));
            if r.status == 429 && Instant::now() < give_up {
                std::thread::sleep(Duration::from_millis(500));
                continue;
            }
            let code = r.json()["code"].as_str().unwrap_or("").to_string();
            eprintln!("  alone after the storm: {} {code}  {q}", r.status);
            assert!(
                BOMB_CODES.contains(&code.as_str()) && r.status != 429,
                "{q}: {} {}",
                r.status,
                String::from_utf8_lossy(&r.body[..r.body.len().min(300)])
            );
            break;
        }
    }
    assert!(rounds > 0, "no ordinary request went through");
    assert!(
        (hwm as f64) < bound,
        "peak RSS {hwm} over the stated bound {bound}"
    );
    // Afterwards, plain SQL and a search answer at once.
    let r = srv.req(
        "POST",
        "/v1/sql",
        Some(&json!({"query": "SELECT count(*) AS n FROM triplets"})),
        Duration::from_secs(30),
    );
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(r.json()["rows"][0]["n"], json!(ids.len()));
    let r = srv.req(
        "POST",
        "/v1/search/scenes",
        Some(&json!({"triplet_id": ids[0], "k": 3})),
        Duration::from_secs(30),
    );
    assert_eq!(r.status, 200);
    assert_eq!(r.json()["results"].as_array().map(Vec::len), Some(3));
}

#[test]
fn serve_survives_a_storm_of_bombs_with_and_without_a_token() {
    let (root, ids) = store();
    let secs = storm_seconds();
    let mut open = Serve::start(root, None, STORM_FLAGS);
    storm(&mut open, ids, secs);
    drop(open);

    let mut closed = Serve::start(root, Some("storm-token"), STORM_FLAGS);
    // Without the token a bomb never reaches the SQL engine.
    let r = http(
        closed.port,
        "POST",
        "/v1/sql",
        Some(&json!({"query": MEMORY_BOMBS[0]})),
        None,
        Duration::from_secs(10),
    )
    .expect("answer");
    assert_eq!(r.status, 401);
    storm(&mut closed, ids, secs);
}

#[test]
fn a_timed_out_query_stops_using_cpu() {
    let (root, _) = store();
    let srv = Serve::start(root, None, &["--sql-timeout-s", "2", "--sql-threads", "2"]);
    for q in [
        "SELECT max(a.value * b.value) AS m FROM generate_series(1, 100000) a, generate_series(1, 100000) b",
        "SELECT a.value % 1000 AS g, count(*) AS n FROM generate_series(1, 3000) a, generate_series(1, 3000) b, generate_series(1, 3000) c GROUP BY 1",
        "SELECT count(*) FROM generate_series(1, 300000) a JOIN generate_series(1, 300000) b ON a.value < b.value",
    ] {
        let before = cpu_seconds(srv.pid());
        let r = srv.req(
            "POST",
            "/v1/sql",
            Some(&json!({ "query": q })),
            Duration::from_secs(30),
        );
        assert_eq!(r.status, 408, "{}", String::from_utf8_lossy(&r.body));
        let at_408 = cpu_seconds(srv.pid());
        // Let an abort that waits for the next yield point arrive, then watch for 2 s.
        std::thread::sleep(Duration::from_millis(500));
        let settled = cpu_seconds(srv.pid());
        std::thread::sleep(Duration::from_secs(2));
        let after = cpu_seconds(srv.pid());
        eprintln!(
            "cpu: {:.2} s during the query, {:.2} s in the 0.5 s after its 408, {:.2} s in the 2 s after that: {q}",
            at_408 - before,
            settled - at_408,
            after - settled
        );
        // On a loaded machine the niced SQL threads get little CPU: any is proof that it ran.
        assert!(
            at_408 - before > 0.01,
            "the query did not run ({:.2} s of CPU)",
            at_408 - before
        );
        assert!(
            after - settled < 0.1,
            "the server kept using CPU after the 408: {:.2} s in 2 s",
            after - settled
        );
    }
}

/// `st` from the test venv, with its config (SQL's validity is not expressible in JSON Schema).
fn schemathesis(port: u16, token: Option<&str>) {
    let st = python()
        .parent()
        .map(|d| d.join("st"))
        .filter(|p| p.exists())
        .expect("schemathesis is missing from the test venv: run `make venv`");
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/e2e/schemathesis.toml");
    let mut cmd = Command::new(st);
    cmd.arg("--config-file")
        .arg(&config)
        .arg("run")
        .arg(format!("http://127.0.0.1:{port}/v1/openapi.json"))
        .args([
            "--checks",
            "all",
            "--max-examples",
            "25",
            "--seed",
            "20261216",
            // One worker: with two, hypothesis describes strategies from two threads at once,
            // and CPython 3.11's `ast.parse` is not safe for that ("SystemError: AST
            // constructor recursion depth mismatch", seen once in this suite).
            "--workers",
            "1",
            "--request-timeout",
            "30",
            "--no-color",
        ])
        .env("SCHEMATHESIS_HOOKS", "")
        .env_remove("HTTP_PROXY")
        .env_remove("HTTPS_PROXY");
    if let Some(t) = token {
        cmd.args(["--header", &format!("Authorization: Bearer {t}")]);
    }
    let out = cmd.output().expect("st runs");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let tail: String = text
        .lines()
        .rev()
        .take(60)
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect::<Vec<_>>()
        .join("\n");
    eprintln!("schemathesis (token: {}):\n{tail}", token.is_some());
    assert!(out.status.success(), "schemathesis failed:\n{text}");
}

#[test]
fn schemathesis_finds_no_difference_between_the_description_and_the_server() {
    let (root, _) = store();
    let open = Serve::start(root, None, &[]);
    let spec = open
        .req("GET", "/v1/openapi.json", None, Duration::from_secs(10))
        .json();
    assert!(spec.get("security").is_none(), "no token, no security");
    schemathesis(open.port, None);
    drop(open);
    let closed = Serve::start(root, Some("fuzz-token"), &[]);
    let spec = closed
        .req("GET", "/v1/openapi.json", None, Duration::from_secs(10))
        .json();
    assert_eq!(spec["security"], json!([{"bearer": []}]));
    schemathesis(closed.port, Some("fuzz-token"));
}
