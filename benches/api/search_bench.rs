//! `search_bench`: exact top-k search of `mcrl_search` over random unit 128-d vectors
//! against FAISS `IndexFlatIP` on the same data files (`faiss_baseline.py`, run as a
//! subprocess), plus HNSW recall@10 and speed-up over exact search at `--hnsw-n`.
//!
//! Single queries are compared at equal threads per query (`--per-query-threads`, default 1
//! and `--threads`): ours in a rayon pool of that many threads, over which the scan of one
//! query splits; FAISS with `omp_set_num_threads` at that count. FAISS's flat index
//! parallelises over queries, so one query uses one of its threads whatever the count: the
//! 1-thread row is the like-for-like comparison, the 2-thread row shows what splitting one
//! query's scan buys. Batches are compared at `--threads` on both sides.
//!
//! ```text
//! cargo run -p mcrl-search --example search_bench -- [--n 100000,1000000] [--threads N]
//!     [--per-query-threads 1,N] [--k 50]
//!     [--batch 64] [--single 100] [--reps 5] [--no-faiss] [--hnsw-n 1000000] [--dir /tmp/x]
//! ```
//! Build with optimisation (`--release`, or the `--config` overrides in the README).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use mcrl_search::{self as search, HnswIndex, HnswParams, Matrix};
use rayon::prelude::*;

const DIM: usize = 128;

struct Args {
    sizes: Vec<usize>,
    threads: usize,
    /// Thread counts per single query (ours: the scan's rayon pool; FAISS: OpenMP threads).
    per_query_threads: Vec<usize>,
    k: usize,
    batch: usize,
    single: usize,
    reps: usize,
    faiss: bool,
    hnsw_n: Option<usize>,
    hnsw_queries: usize,
    sigma: f32,
    dir: PathBuf,
}

fn args() -> Args {
    let mut a = Args {
        sizes: vec![100_000, 1_000_000],
        threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
        per_query_threads: Vec::new(),
        k: 50,
        batch: 64,
        single: 100,
        reps: 5,
        faiss: true,
        hnsw_n: Some(1_000_000),
        hnsw_queries: 200,
        sigma: 0.6,
        dir: std::env::temp_dir().join("mcrl-search-bench"),
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut val = || it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--n" => {
                a.sizes = val()
                    .split(',')
                    .map(|s| s.parse().expect("--n: numbers"))
                    .collect()
            }
            "--threads" => a.threads = val().parse().expect("--threads"),
            "--per-query-threads" => {
                a.per_query_threads = val()
                    .split(',')
                    .map(|s| s.parse().expect("--per-query-threads: numbers"))
                    .collect()
            }
            "--k" => a.k = val().parse().expect("--k"),
            "--batch" => a.batch = val().parse().expect("--batch"),
            "--single" => a.single = val().parse().expect("--single"),
            "--reps" => a.reps = val().parse().expect("--reps"),
            "--hnsw-n" => {
                let v: usize = val().parse().expect("--hnsw-n");
                a.hnsw_n = (v > 0).then_some(v);
            }
            "--hnsw-queries" => a.hnsw_queries = val().parse().expect("--hnsw-queries"),
            "--sigma" => a.sigma = val().parse().expect("--sigma"),
            "--no-faiss" => a.faiss = false,
            "--dir" => a.dir = PathBuf::from(val()),
            other => panic!("unknown flag {other}"),
        }
    }
    if a.per_query_threads.is_empty() {
        a.per_query_threads = if a.threads > 1 {
            vec![1, a.threads]
        } else {
            vec![1]
        };
    }
    a
}

/// Random unit vectors (Gaussian via Box–Muller on splitmix64), reproducible by seed.
fn random_unit(n: usize, seed: u64) -> Vec<f32> {
    let mut out = vec![0f32; n * DIM];
    out.par_chunks_mut(DIM * 1024)
        .enumerate()
        .for_each(|(c, chunk)| {
            let mut s = seed ^ (c as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
            let mut next = || {
                s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
                let mut z = s;
                z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
                ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
            };
            for v in chunk.chunks_mut(2) {
                let (u1, u2) = (next().max(1e-300), next());
                let r = (-2.0 * u1.ln()).sqrt();
                let t = 2.0 * std::f64::consts::PI * u2;
                v[0] = (r * t.cos()) as f32;
                if v.len() > 1 {
                    v[1] = (r * t.sin()) as f32;
                }
            }
            for row in chunk.chunks_mut(DIM) {
                search::normalize(row);
            }
        });
    out
}

/// Clustered unit vectors (like real embeddings, unlike uniform noise): `normalize(c + σ·u)`
/// with `c` one of `centers` and `u` a random unit vector.
fn clustered(centers: &[f32], n: usize, sigma: f32, seed: u64) -> Vec<f32> {
    let nc = centers.len() / DIM;
    let mut out = random_unit(n, seed);
    out.par_chunks_mut(DIM).enumerate().for_each(|(i, row)| {
        let c = &centers[(i * 7919 % nc) * DIM..][..DIM];
        row.iter_mut().zip(c).for_each(|(x, c)| *x = c + sigma * *x);
        search::normalize(row);
    });
    out
}

fn write_f32(path: &Path, v: &[f32]) {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path).expect("create data file"));
    for x in v {
        f.write_all(&x.to_le_bytes()).expect("write data file");
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

struct Faiss {
    /// Per query, one at a time, at each of `--per-query-threads` (same order).
    single_ms: Vec<f64>,
    batch_ms: f64,
    top_ids: Vec<u64>,
    version: String,
}

fn run_faiss(a: &Args, base: &Path, queries: &Path) -> Option<Faiss> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../benches/api/faiss_baseline.py");
    // The test venv has faiss-cpu; MCRL_PYTHON names it (the Makefile exports it).
    let python = std::env::var("MCRL_PYTHON").unwrap_or_else(|_| "python3".into());
    let per_query: Vec<String> = a.per_query_threads.iter().map(|t| t.to_string()).collect();
    let out = Command::new(python)
        .arg(script)
        .args(["--base", &base.display().to_string()])
        .args(["--queries", &queries.display().to_string()])
        .args(["--dim", &DIM.to_string(), "--k", &a.k.to_string()])
        .args(["--threads", &a.threads.to_string()])
        .args(["--single-threads", &per_query.join(",")])
        .args(["--single", &a.single.to_string()])
        .args([
            "--batch",
            &a.batch.to_string(),
            "--reps",
            &a.reps.to_string(),
        ])
        .env("OMP_NUM_THREADS", a.threads.to_string())
        .output()
        .ok()?;
    if !out.status.success() {
        eprintln!(
            "faiss baseline failed (pip install faiss-cpu numpy?): {}",
            String::from_utf8_lossy(&out.stderr)
        );
        return None;
    }
    let line = String::from_utf8_lossy(&out.stdout);
    parse_faiss_line(line.trim(), &a.per_query_threads)
}

/// Pulls the fields out of the baseline's JSON line (no JSON crate needed here).
fn parse_faiss_line(s: &str, per_query_threads: &[usize]) -> Option<Faiss> {
    let num = |key: &str| -> Option<f64> {
        let i = s.find(&format!("\"{key}\": "))? + key.len() + 4;
        let rest = &s[i..];
        let end = rest.find([',', '}'])?;
        rest[..end].trim().parse().ok()
    };
    let top_ids = {
        let i = s.find("\"top_ids\": [")? + 12;
        let end = s[i..].find(']')? + i;
        s[i..end]
            .split(',')
            .filter_map(|x| x.trim().parse().ok())
            .collect()
    };
    let version = {
        let i = s.find("\"faiss\": \"")? + 10;
        let end = s[i..].find('"')? + i;
        s[i..end].to_string()
    };
    let single_ms = per_query_threads
        .iter()
        .map(|t| num(&format!("single_ms_t{t}")))
        .collect::<Option<Vec<f64>>>()?;
    Some(Faiss {
        single_ms,
        batch_ms: num("batch_ms")?,
        top_ids,
        version,
    })
}

/// Mean ms per query of `a.single` queries run one at a time inside a rayon pool of
/// `threads` threads: the scan splits over the pool's threads, so this is ours at `threads`
/// threads per query.
fn single_query_ms(a: &Args, m: &Matrix, queries: &[f32], threads: usize) -> f64 {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("rayon pool");
    pool.install(|| {
        let _ = search::top_k(m, &queries[..DIM], a.k, None);
        let t = Instant::now();
        for q in queries.chunks(DIM).take(a.single) {
            std::hint::black_box(search::top_k(m, q, a.k, None));
        }
        ms(t) / a.single as f64
    })
}

/// Mean ms per batch of `a.batch` queries, `a.reps` batches, on the global pool.
fn batch_ms(a: &Args, m: &Matrix, queries: &[f32]) -> f64 {
    let _ = search::top_k_batch(m, &queries[..a.batch * DIM], a.k, None);
    let t = Instant::now();
    for r in 0..a.reps {
        let off = r * a.batch * DIM;
        std::hint::black_box(search::top_k_batch(
            m,
            &queries[off..off + a.batch * DIM],
            a.k,
            None,
        ));
    }
    ms(t) / a.reps as f64
}

/// Exact top-k of ours against FAISS at `n` random vectors: single queries at each thread
/// count per query, and batches at `a.threads`.
fn exact_against_faiss(a: &Args, n: usize, queries: &[f32], qpath: &Path) {
    let t = Instant::now();
    let base = random_unit(n, 1000 + n as u64);
    let m = Matrix::from_rows(&base, DIM);
    println!("\n== n = {n} (data {:.0} ms)", ms(t));
    let singles: Vec<f64> = a
        .per_query_threads
        .iter()
        .map(|&th| single_query_ms(a, &m, queries, th))
        .collect();
    let batch = batch_ms(a, &m, queries);
    for (th, s) in a.per_query_threads.iter().zip(&singles) {
        println!("mcrl exact   single query, {th} thread(s) per query {s:8.3} ms");
    }
    println!(
        "mcrl exact   batch of {} {batch:8.2} ms ({:.3} ms/query, {} threads)",
        a.batch,
        batch / a.batch as f64,
        a.threads
    );
    let ours_top: Vec<u64> = search::top_k(&m, &queries[..DIM], a.k, None)
        .iter()
        .map(|h| h.index as u64)
        .collect();
    drop(m);
    if !a.faiss {
        return;
    }
    let bpath = a.dir.join(format!("base_{n}.f32"));
    write_f32(&bpath, &base);
    drop(base);
    match run_faiss(a, &bpath, qpath) {
        Some(f) => {
            for ((th, ours), theirs) in a.per_query_threads.iter().zip(&singles).zip(&f.single_ms) {
                println!(
                    "faiss {} IndexFlatIP single query, {th} OpenMP thread(s) {theirs:8.3} ms   \
                     ratio mcrl/faiss at {th} thread(s) per query: {:.2}×",
                    f.version,
                    ours / theirs
                );
            }
            println!(
                "faiss {} IndexFlatIP batch of {} {:8.2} ms ({:.3} ms/query)   ratio mcrl/faiss: {:.2}×",
                f.version,
                a.batch,
                f.batch_ms,
                f.batch_ms / a.batch as f64,
                batch / f.batch_ms
            );
            println!(
                "top-{} agree: {}/{} (≤ 1.0× is the goal)",
                a.k,
                ours_top.iter().filter(|i| f.top_ids.contains(i)).count(),
                a.k
            );
        }
        None => println!("faiss baseline unavailable"),
    }
    let _ = std::fs::remove_file(&bpath);
}

/// HNSW recall@10 and latency against exact top-10 on `n` clustered vectors.
fn hnsw_against_exact(a: &Args, n: usize) {
    let centers = random_unit((n / 256).max(1), 77);
    let data = clustered(&centers, n, a.sigma, 78);
    let queries = clustered(&centers, a.hnsw_queries, a.sigma, 79);
    let m = Matrix::from_rows(&data, DIM);
    drop(data);
    println!(
        "hnsw data: {n} clustered unit vectors ({} centres, σ {})",
        centers.len() / DIM,
        a.sigma
    );
    let t = Instant::now();
    let idx = HnswIndex::build(&m, HnswParams::default());
    let build_s = ms(t) / 1e3;
    let qs: Vec<&[f32]> = queries.chunks(DIM).take(a.hnsw_queries).collect();
    let exact: Vec<Vec<u32>> = qs
        .iter()
        .map(|q| {
            search::top_k(&m, q, 10, None)
                .iter()
                .map(|h| h.index)
                .collect()
        })
        .collect();
    let t = Instant::now();
    let approx: Vec<Vec<u32>> = qs
        .iter()
        .map(|q| idx.search(q, 10, None).iter().map(|h| h.index).collect())
        .collect();
    let hnsw_ms = ms(t) / qs.len() as f64;
    let found: usize = approx
        .iter()
        .zip(&exact)
        .map(|(a, e)| a.iter().filter(|i| e.contains(i)).count())
        .sum();
    let recall = found as f64 / (10 * qs.len()) as f64;
    let t = Instant::now();
    for q in &qs {
        std::hint::black_box(search::top_k(&m, q, 10, None));
    }
    let exact10_ms = ms(t) / qs.len() as f64;
    println!(
        "hnsw (M {}, ef_construction {}, ef_search {}): build {build_s:.1} s, recall@10 {recall:.3}, \
         {hnsw_ms:.3} ms/query vs exact top-10 {exact10_ms:.3} ms/query ({} threads): speed-up {:.1}×",
        idx.params().m,
        idx.params().ef_construction,
        idx.params().ef_search,
        a.threads,
        exact10_ms / hnsw_ms
    );
}

fn main() {
    let a = args();
    rayon::ThreadPoolBuilder::new()
        .num_threads(a.threads)
        .build_global()
        .expect("rayon pool");
    std::fs::create_dir_all(&a.dir).expect("bench dir");
    println!(
        "search_bench: dim {DIM}, k {}, threads {} (single queries at {:?} per query), batch {}, \
         {} single queries, {} batches; load average {}",
        a.k,
        a.threads,
        a.per_query_threads,
        a.batch,
        a.single,
        a.reps,
        load_average()
    );
    let nq = a.single.max(a.batch * a.reps).max(a.hnsw_queries);
    let queries = random_unit(nq, 42);
    let qpath = a.dir.join("queries.f32");
    write_f32(&qpath, &queries);
    for &n in &a.sizes {
        exact_against_faiss(&a, n, &queries, &qpath);
        if a.hnsw_n == Some(n) {
            hnsw_against_exact(&a, n);
        }
    }
    println!("load average after: {}", load_average());
}

/// The first three fields of /proc/loadavg ("?" where there is none).
fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "?".into())
}
