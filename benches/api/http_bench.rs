//! `http_bench`: `POST /v1/search/scenes` by triplet id against a real `mcrl serve` (in this
//! process, on a loopback port) over a generated store of `--n` clustered unit embeddings,
//! searched exactly or through HNSW (`--index`).
//!
//! Two measurements:
//! - **latency at fixed offered loads** (`--rates`, requests/s, open loop): request `i` is due
//!   at `t0 + i / rate` whatever happened before; latency runs from that scheduled time to the
//!   end of the response, so a request that waits for a free connection or a slow server is
//!   counted with its wait (no coordinated omission). p50 / p90 / p99 / p99.9 per rate.
//! - **saturation throughput** (closed loop): `--conns` keep-alive connections, each sending
//!   its next request as soon as the last one is answered, for `--secs` seconds.
//!
//! The load generator shares the machine's cores with the server, so it is built not to take
//! them: every request is formatted before the clock starts; the open-loop connections are
//! plain threads that block in `sleep` until a request is due and in `read` while the server
//! works (no spinning, no async runtime of its own); a connection takes the next due request
//! only when its last one is answered (`--open-conns` of them, so at most that many are in
//! flight). Requests sent more than 1 ms after their scheduled time — every connection busy,
//! or a thread woken late — are counted as "late"; their wait is in their latency, so a slow
//! generator makes the server look slower, never faster.
//!
//! ```text
//! cargo run -p mcrl-api --example http_bench -- [--n 100000] [--index exact|hnsw]
//!     [--rates 50,100,200] [--rate-secs 10] [--open-conns 16] [--conns 8] [--secs 10] [--k 10]
//! ```

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use arrow::array::{
    ArrayRef, FixedSizeListArray, Float32Array, Int64Array, RecordBatch, StringArray,
};
use arrow::datatypes::{DataType, Field, Schema};
use mcrl_api::{IndexKind, ServeConfig};
use mcrl_search as search;
use parquet::arrow::ArrowWriter;

const DIM: usize = 128;

fn arg_text(name: &str) -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .cloned()
}

fn arg(name: &str, default: usize) -> usize {
    arg_text(name)
        .map(|v| {
            v.parse()
                .unwrap_or_else(|_| panic!("{name} takes a number, not {v}"))
        })
        .unwrap_or(default)
}

fn write(path: &Path, batch: &RecordBatch) {
    std::fs::create_dir_all(path.parent().expect("parent")).expect("mkdir");
    let mut w = ArrowWriter::try_new(
        std::fs::File::create(path).expect("create"),
        batch.schema(),
        None,
    )
    .expect("writer");
    w.write(batch).expect("write");
    w.close().expect("close");
}

fn list(values: Vec<f32>) -> ArrayRef {
    let f = Arc::new(Field::new("item", DataType::Float32, false));
    Arc::new(
        FixedSizeListArray::try_new(f, DIM as i32, Arc::new(Float32Array::from(values)), None)
            .expect("list"),
    )
}

/// `n` unit vectors around `n / 256` random centres, `normalize(c + 0.6·u)` with `u` a random
/// unit vector: clustered like real embeddings (uniform noise is the worst case for a graph
/// index, and what an exact scan costs does not depend on the data).
fn clustered(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed;
    let mut rnd = || {
        s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = s;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32 - 0.5
    };
    let mut unit = |out: &mut [f32]| {
        out.iter_mut().for_each(|v| *v = rnd());
        search::normalize(out);
    };
    let n_centres = (n / 256).max(1);
    let mut centres = vec![0f32; n_centres * DIM];
    centres.chunks_mut(DIM).for_each(&mut unit);
    let mut out = vec![0f32; n * DIM];
    for (i, row) in out.chunks_mut(DIM).enumerate() {
        unit(row);
        let c = &centres[(i * 7919 % n_centres) * DIM..][..DIM];
        row.iter_mut().zip(c).for_each(|(x, c)| *x = c + 0.6 * *x);
        search::normalize(row);
    }
    out
}

/// Metadata-only triplets (10 logs, split by log) and one model of random unit embeddings.
fn make_store(root: &Path, n: usize) -> Vec<String> {
    let logs = 10;
    let ids: Vec<String> = (0..n)
        .map(|i| format!("log{:02}:{}", i % logs, (i / logs) * 80))
        .collect();
    for l in 0..logs {
        let rows: Vec<&String> = ids.iter().skip(l).step_by(logs).collect();
        let schema = Arc::new(Schema::new(vec![
            Field::new("triplet_id", DataType::Utf8, false),
            Field::new("log_id", DataType::Utf8, false),
            Field::new("t_start_ns", DataType::Int64, false),
            Field::new("speed_mean", DataType::Float32, false),
        ]));
        let batch = RecordBatch::try_new(
            schema,
            vec![
                Arc::new(StringArray::from_iter_values(
                    rows.iter().map(|s| s.as_str()),
                )),
                Arc::new(StringArray::from(vec![format!("log{l:02}"); rows.len()])),
                Arc::new(Int64Array::from_iter_values(
                    (0..rows.len() as i64).map(|i| i * 2_000_000_000),
                )),
                Arc::new(Float32Array::from_iter_values(
                    (0..rows.len()).map(|i| i as f32 * 0.01),
                )),
            ],
        )
        .expect("batch");
        let split = if l < 8 { "train" } else { "test" };
        write(
            &mcrl_store::Store::at(root)
                .triplets_dir(split, &format!("log{l:02}"))
                .join(mcrl_store::part_file_name(0)),
            &batch,
        );
    }
    let loco = clustered(n, 12345);
    let scene = clustered(n, 54321);
    let schema = Arc::new(Schema::new(vec![
        Field::new("triplet_id", DataType::Utf8, false),
        Field::new("locomotion", mcrl_schemas::tables::embedding_type(), false),
        Field::new("scene", mcrl_schemas::tables::embedding_type(), false),
    ]));
    let batch = RecordBatch::try_new(
        schema,
        vec![
            Arc::new(StringArray::from(ids.clone())),
            list(loco),
            list(scene),
        ],
    )
    .expect("batch");
    // Per-log embeddings (SPEC §5): the rows of log NN go to its own folder.
    for l in 0..logs {
        let log = format!("log{l:02}");
        let prefix = format!("{log}:");
        let rows: Vec<u32> = (0..ids.len() as u32)
            .filter(|&i| ids[i as usize].starts_with(&prefix))
            .collect();
        if rows.is_empty() {
            continue;
        }
        let take = arrow::array::UInt32Array::from(rows);
        let cols = batch
            .columns()
            .iter()
            .map(|c| arrow::compute::take(c, &take, None).expect("take"))
            .collect();
        let part = RecordBatch::try_new(batch.schema(), cols).expect("batch");
        write(
            &mcrl_store::Store::at(root)
                .embeddings_log_dir("bench", &log)
                .join(mcrl_store::part_file_name(0)),
            &part,
        );
    }
    ids
}

/// The request bytes of a search by a random triplet id (an LCG on `seed`), `count` of them.
fn requests(addr: SocketAddr, ids: &[String], k: usize, count: usize, seed: u64) -> Vec<Vec<u8>> {
    let mut s = seed;
    (0..count)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let id = &ids[(s >> 33) as usize % ids.len()];
            let body = format!("{{\"triplet_id\":\"{id}\",\"k\":{k}}}");
            format!(
                "POST /v1/search/scenes HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
                body.len()
            )
            .into_bytes()
        })
        .collect()
}

fn connect(addr: SocketAddr) -> BufReader<TcpStream> {
    let c = TcpStream::connect(addr).expect("connect to the bench server");
    c.set_nodelay(true).expect("nodelay");
    BufReader::new(c)
}

/// Sends one request and reads its whole response; whether the status was 200.
fn exchange(
    conn: &mut BufReader<TcpStream>,
    req: &[u8],
    line: &mut String,
    body: &mut Vec<u8>,
) -> std::io::Result<bool> {
    conn.get_mut().write_all(req)?;
    line.clear();
    conn.read_line(line)?;
    let status_ok = line.split_whitespace().nth(1) == Some("200");
    let mut len = 0usize;
    loop {
        line.clear();
        conn.read_line(line)?;
        if line == "\r\n" || line.is_empty() {
            break;
        }
        if let Some((k, v)) = line.split_once(':') {
            if k.eq_ignore_ascii_case("content-length") {
                len = v.trim().parse().unwrap_or(0);
            }
        }
    }
    body.resize(len, 0);
    conn.read_exact(body)?;
    Ok(status_ok)
}

/// Latencies (µs) of the answered requests, the error count and the late sends of one run.
#[derive(Default)]
struct Run {
    lat: Vec<u32>,
    errors: usize,
    late: usize,
}

impl Run {
    fn merge(&mut self, other: Run) {
        self.lat.extend(other.lat);
        self.errors += other.errors;
        self.late += other.late;
    }

    /// The `p` quantile in ms (of sorted latencies).
    fn pct(&self, p: f64) -> f64 {
        let i = ((self.lat.len() as f64 * p) as usize).min(self.lat.len().saturating_sub(1));
        self.lat.get(i).copied().unwrap_or(0) as f64 / 1e3
    }
}

/// Closed loop: one keep-alive connection sending `reqs` in turn until `until`.
fn closed_loop_client(addr: SocketAddr, reqs: &[Vec<u8>], until: Instant) -> Run {
    let mut run = Run::default();
    let (mut line, mut body) = (String::new(), Vec::new());
    let mut conn = connect(addr);
    for req in reqs.iter().cycle() {
        if Instant::now() >= until {
            break;
        }
        let t = Instant::now();
        match exchange(&mut conn, req, &mut line, &mut body) {
            Ok(true) => run.lat.push(t.elapsed().as_micros() as u32),
            Ok(false) => run.errors += 1,
            Err(_) => {
                run.errors += 1;
                conn = connect(addr);
            }
        }
    }
    run
}

/// Open loop: request `i` of `reqs` is due at `t0 + i / rate`; each connection takes the next
/// due request when it is free, sleeps until it is due, and measures from the due time.
fn open_loop_client(
    addr: SocketAddr,
    reqs: &[Vec<u8>],
    next: &AtomicUsize,
    t0: Instant,
    rate: f64,
) -> Run {
    let mut run = Run::default();
    let (mut line, mut body) = (String::new(), Vec::new());
    let mut conn = connect(addr);
    loop {
        let i = next.fetch_add(1, Ordering::Relaxed);
        let Some(req) = reqs.get(i) else { break };
        let due = t0 + Duration::from_secs_f64(i as f64 / rate);
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        } else if now - due > Duration::from_millis(1) {
            run.late += 1;
        }
        match exchange(&mut conn, req, &mut line, &mut body) {
            Ok(true) => run.lat.push(due.elapsed().as_micros() as u32),
            Ok(false) => run.errors += 1,
            Err(_) => {
                run.errors += 1;
                conn = connect(addr);
            }
        }
    }
    run
}

/// Offered load `rate` for `secs` seconds over `conns` connections.
fn open_loop(
    addr: SocketAddr,
    ids: &[String],
    k: usize,
    rate: f64,
    secs: f64,
    conns: usize,
) -> Run {
    let reqs = Arc::new(requests(
        addr,
        ids,
        k,
        (rate * secs).round() as usize,
        rate as u64,
    ));
    let next = Arc::new(AtomicUsize::new(0));
    let t0 = Instant::now() + Duration::from_millis(50);
    let handles: Vec<_> = (0..conns)
        .map(|_| {
            let (reqs, next) = (reqs.clone(), next.clone());
            std::thread::spawn(move || open_loop_client(addr, &reqs, &next, t0, rate))
        })
        .collect();
    let mut run = Run::default();
    for h in handles {
        run.merge(h.join().expect("load generator thread"));
    }
    run.lat.sort_unstable();
    run
}

/// Saturation: `conns` closed-loop connections for `secs` seconds; the run and its wall time.
fn closed_loop(addr: SocketAddr, ids: &[String], k: usize, secs: f64, conns: usize) -> (Run, f64) {
    let until = Instant::now() + Duration::from_secs_f64(secs);
    let t0 = Instant::now();
    let handles: Vec<_> = (0..conns)
        .map(|c| {
            let reqs = requests(addr, ids, k, 4096, 1000 + c as u64);
            std::thread::spawn(move || closed_loop_client(addr, &reqs, until))
        })
        .collect();
    let mut run = Run::default();
    for h in handles {
        run.merge(h.join().expect("load generator thread"));
    }
    run.lat.sort_unstable();
    (run, t0.elapsed().as_secs_f64())
}

/// Starts the server on a loopback port in its own thread (a multi-threaded tokio runtime, as
/// `mcrl serve` has); its address, the stop signal and the thread.
fn start_server(
    store: &Path,
    index: IndexKind,
) -> (
    SocketAddr,
    tokio::sync::oneshot::Sender<()>,
    std::thread::JoinHandle<()>,
) {
    let mut cfg = ServeConfig::new(store);
    cfg.addr = "127.0.0.1:0".parse().expect("addr");
    cfg.reload_interval = None;
    cfg.index = index;
    let (tx, rx) = std::sync::mpsc::channel();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = std::thread::spawn(move || {
        let rt = tokio::runtime::Runtime::new().expect("runtime");
        rt.block_on(async move {
            let s = mcrl_api::bind(cfg).await.expect("bind");
            tx.send(s.local_addr().expect("addr")).expect("send");
            s.run(async move {
                let _ = stop_rx.await;
            })
            .await
            .expect("serve");
        });
    });
    (rx.recv().expect("server address"), stop_tx, server)
}

/// The first three fields of /proc/loadavg ("?" where there is none).
fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "?".into())
}

fn main() {
    let n = arg("--n", 100_000);
    let conns = arg("--conns", 8);
    let secs = arg("--secs", 10) as f64;
    let rate_secs = arg("--rate-secs", 10) as f64;
    let open_conns = arg("--open-conns", 16);
    let k = arg("--k", 10);
    let index = match arg_text("--index").as_deref() {
        None | Some("exact") => IndexKind::Exact,
        Some("hnsw") => IndexKind::Hnsw,
        Some(other) => panic!("--index takes exact or hnsw, not {other}"),
    };
    let rates: Vec<f64> = arg_text("--rates")
        .unwrap_or_else(|| "50,100,200".into())
        .split(',')
        .map(|r| {
            r.parse()
                .expect("--rates: requests per second, comma-separated")
        })
        .collect();
    println!(
        "http_bench: load average {} on {} cores",
        load_average(),
        std::thread::available_parallelism().map_or(1, |c| c.get())
    );
    let dir = tempfile::tempdir().expect("tempdir");
    let t = Instant::now();
    let ids = make_store(dir.path(), n);
    println!(
        "store of {n} clustered embeddings written in {:.1} s",
        t.elapsed().as_secs_f64()
    );
    let t = Instant::now();
    let (addr, stop, server) = start_server(dir.path(), index);
    println!(
        "server on {addr}, {index:?} index, loaded in {:.1} s",
        t.elapsed().as_secs_f64()
    );
    let _ = closed_loop(addr, &ids, k, 1.0, 2); // warm-up
    let label = format!("POST /v1/search/scenes by id, k {k}, {n} embeddings, {index:?}");
    for &rate in &rates {
        let run = open_loop(addr, &ids, k, rate, rate_secs, open_conns);
        println!(
            "{label}, open loop {rate:.0} req/s offered for {rate_secs} s ({open_conns} connections): \
             {} ok, {} errors, {} late sends; latency from the scheduled send p50 {:.2} ms, p90 {:.2} ms, \
             p99 {:.2} ms, p99.9 {:.2} ms, max {:.2} ms",
            run.lat.len(), run.errors, run.late, run.pct(0.5), run.pct(0.9), run.pct(0.99), run.pct(0.999),
            run.lat.last().copied().unwrap_or(0) as f64 / 1e3
        );
    }
    let (run, wall) = closed_loop(addr, &ids, k, secs, conns);
    println!(
        "{label}, saturation (closed loop, {conns} connections, {secs} s): {:.0} req/s, {} ok, {} errors, \
         latency p50 {:.2} ms, p99 {:.2} ms",
        run.lat.len() as f64 / wall, run.lat.len(), run.errors, run.pct(0.5), run.pct(0.99)
    );
    print_server_histogram(addr);
    println!("load average after: {}", load_average());
    let _ = stop.send(());
    let _ = server.join();
}

/// The server's own latency histogram (handler entry to response, `/metrics`), over every
/// request of the run: where the tail is, against what the clients saw.
fn print_server_histogram(addr: SocketAddr) {
    let Some(text) = get(addr, "/metrics") else {
        return;
    };
    let buckets: Vec<(f64, f64)> = text
        .lines()
        .filter_map(|l| {
            let rest = l.strip_prefix(
                "mcrl_http_request_duration_seconds_bucket{route=\"/v1/search/scenes\",le=\"",
            )?;
            let (le, count) = rest.split_once("\"} ")?;
            Some((
                le.parse().unwrap_or(f64::INFINITY),
                count.trim().parse().ok()?,
            ))
        })
        .collect();
    let total = buckets.last().map_or(0.0, |b| b.1);
    let within = |p: f64| {
        buckets
            .iter()
            .find(|(_, c)| *c >= p * total)
            .map_or(f64::INFINITY, |(le, _)| *le * 1e3)
    };
    println!(
        "server-side (handler) latency over the whole run: p50 <= {} ms, p90 <= {} ms, p99 <= {} ms \
         ({total} requests; bucket bounds)",
        within(0.5),
        within(0.9),
        within(0.99)
    );
}

/// One GET on a fresh connection; the body as text.
fn get(addr: SocketAddr, path: &str) -> Option<String> {
    let mut c = TcpStream::connect(addr).ok()?;
    write!(
        c,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .ok()?;
    let mut out = String::new();
    c.read_to_string(&mut out).ok()?;
    out.split_once("\r\n\r\n").map(|(_, b)| b.to_string())
}
