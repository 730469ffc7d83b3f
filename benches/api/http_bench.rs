//! `http_bench`: `POST /v1/search/scenes` by triplet id against a real `mcrl serve` (in this
//! process, on a loopback port) over a generated store of `--n` embeddings, driven by a small
//! keep-alive load generator (`--conns` connections for `--secs` seconds, random ids). Prints
//! p50 / p90 / p99 latency, requests/s and the error count.
//!
//! ```text
//! cargo run -p mcrl-api --example http_bench -- [--n 100000] [--conns 8] [--secs 10] [--k 10]
//! ```

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use arrow::array::{
    ArrayRef, FixedSizeListArray, Float32Array, Int64Array, RecordBatch, StringArray,
};
use arrow::datatypes::{DataType, Field, Schema};
use mcrl_api::ServeConfig;
use mcrl_search as search;
use parquet::arrow::ArrowWriter;

const DIM: usize = 128;

fn arg(name: &str, default: usize) -> usize {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map(|v| v.parse().expect("number"))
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
                .join(mcrl_store::layout::part_file_name(0)),
            &batch,
        );
    }
    let mut s = 12345u64;
    let mut rnd = || {
        s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = s;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32 - 0.5
    };
    let mut loco: Vec<f32> = (0..n * DIM).map(|_| rnd()).collect();
    let mut scene: Vec<f32> = (0..n * DIM).map(|_| rnd()).collect();
    loco.chunks_mut(DIM).for_each(|r| {
        search::normalize(r);
    });
    scene.chunks_mut(DIM).for_each(|r| {
        search::normalize(r);
    });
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
        let rows: Vec<u32> = (0..ids.len() as u32)
            .filter(|&i| ids[i as usize].starts_with(&format!("{log}:")))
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
                .join(mcrl_store::layout::part_file_name(0)),
            &part,
        );
    }
    ids
}

/// One keep-alive connection sending requests until `until`; returns latencies (µs), errors.
fn client(
    addr: SocketAddr,
    ids: Arc<Vec<String>>,
    k: usize,
    until: Instant,
    seed: u64,
) -> (Vec<u32>, usize) {
    let mut lat = Vec::new();
    let mut errors = 0;
    let mut s = seed;
    let connect = || {
        let c = TcpStream::connect(addr).expect("connect");
        c.set_nodelay(true).expect("nodelay");
        BufReader::new(c)
    };
    let mut conn = connect();
    while Instant::now() < until {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let id = &ids[(s >> 33) as usize % ids.len()];
        let body = format!("{{\"triplet_id\":\"{id}\",\"k\":{k}}}");
        let req = format!(
            "POST /v1/search/scenes HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
            body.len()
        );
        let t = Instant::now();
        let ok = (|| -> std::io::Result<bool> {
            conn.get_mut().write_all(req.as_bytes())?;
            let mut line = String::new();
            conn.read_line(&mut line)?;
            let status_ok = line.split_whitespace().nth(1) == Some("200");
            let mut len = 0usize;
            loop {
                line.clear();
                conn.read_line(&mut line)?;
                if line == "\r\n" || line.is_empty() {
                    break;
                }
                if let Some((k, v)) = line.split_once(':') {
                    if k.eq_ignore_ascii_case("content-length") {
                        len = v.trim().parse().unwrap_or(0);
                    }
                }
            }
            let mut buf = vec![0u8; len];
            conn.read_exact(&mut buf)?;
            Ok(status_ok)
        })();
        match ok {
            Ok(true) => lat.push(t.elapsed().as_micros() as u32),
            Ok(false) => errors += 1,
            Err(_) => {
                errors += 1;
                conn = connect();
            }
        }
    }
    (lat, errors)
}

fn main() {
    let n = arg("--n", 100_000);
    let conns = arg("--conns", 8);
    let secs = arg("--secs", 10);
    let k = arg("--k", 10);
    let dir = tempfile::tempdir().expect("tempdir");
    let t = Instant::now();
    let ids = Arc::new(make_store(dir.path(), n));
    println!(
        "http_bench: store of {n} embeddings written in {:.1} s",
        t.elapsed().as_secs_f64()
    );

    let mut cfg = ServeConfig::new(dir.path());
    cfg.addr = "127.0.0.1:0".parse().expect("addr");
    cfg.reload_interval = None;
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
    let addr = rx.recv().expect("server address");
    println!("server on {addr} (load {:.1} s)", t.elapsed().as_secs_f64());

    // Warm-up.
    let _ = client(
        addr,
        ids.clone(),
        k,
        Instant::now() + Duration::from_millis(500),
        1,
    );
    let until = Instant::now() + Duration::from_secs(secs as u64);
    let t0 = Instant::now();
    let handles: Vec<_> = (0..conns)
        .map(|c| {
            let ids = ids.clone();
            std::thread::spawn(move || client(addr, ids, k, until, 1000 + c as u64))
        })
        .collect();
    let mut lat = Vec::new();
    let mut errors = 0;
    for h in handles {
        let (l, e) = h.join().expect("client");
        lat.extend(l);
        errors += e;
    }
    let wall = t0.elapsed().as_secs_f64();
    lat.sort_unstable();
    let pct = |p: f64| {
        lat.get(((lat.len() as f64 * p) as usize).min(lat.len().saturating_sub(1)))
            .copied()
            .unwrap_or(0) as f64
            / 1e3
    };
    println!(
        "POST /v1/search/scenes by id, k {k}, {n} embeddings, {conns} connections, {secs} s: \
         {} ok, {errors} errors, {:.0} req/s, latency p50 {:.2} ms, p90 {:.2} ms, p99 {:.2} ms",
        lat.len(),
        lat.len() as f64 / wall,
        pct(0.5),
        pct(0.9),
        pct(0.99)
    );
    // Where the tail is: the server's own latency histogram (handler entry to response,
    // /metrics) against what the clients saw, and the slowest client requests.
    if let Some(text) = get(addr, "/metrics") {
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
            "server-side (handler) latency: p50 <= {} ms, p90 <= {} ms, p99 <= {} ms \
             ({total} requests incl. warm-up; bucket bounds)",
            within(0.5),
            within(0.9),
            within(0.99)
        );
    }
    println!(
        "client latency: p99.9 {:.2} ms, max {:.2} ms",
        pct(0.999),
        lat.last().copied().unwrap_or(0) as f64 / 1e3
    );
    let _ = stop_tx.send(());
    let _ = server.join();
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
