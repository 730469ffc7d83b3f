//! Test helpers: a small store written directly with arrow/parquet (triplets with tiny JPEGs
//! and synthetic windows, embeddings whose true pairs are nearest), a real server on a
//! loopback port in its own thread, and a minimal blocking HTTP/1.1 client (so malformed
//! requests can be sent exactly as written).

#![allow(dead_code)]

use std::fs::File;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use arrow::array::{
    ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Int32Array, Int64Array, ListArray,
    RecordBatch, StringArray,
};
use arrow::buffer::{NullBuffer, OffsetBuffer};
use arrow::datatypes::{DataType, Field, Schema};
use mcrl_api::{ServeConfig, Server};
use mcrl_schemas::channels::{channel_index, EMBED_DIM, N_ACTION, N_STATE, WINDOW_FRAMES};
use mcrl_schemas::tables::{embeddings_schema, triplets_schema, SUMMARY_COLUMNS};
use mcrl_store::part_file_name;
use parquet::arrow::ArrowWriter;

pub const DIM: usize = EMBED_DIM;

/// splitmix64-based uniform floats in [-0.5, 0.5).
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }
    pub fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32 - 0.5
    }
}

pub fn unit(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    v.iter_mut().for_each(|x| *x /= n);
}

/// What [`write_store`] wrote.
pub struct Fixture {
    /// (triplet_id, log_id, split)
    pub triplets: Vec<(String, String, String)>,
    /// Locomotion and scene vectors of model `m1`, by triplet (same order).
    pub locomotion: Vec<Vec<f32>>,
    pub scene: Vec<Vec<f32>>,
}

pub const LOGS: [(&str, &str); 2] = [("20210910_13", "train"), ("20210910_14", "test")];
pub const PER_LOG: usize = 12;

fn jpeg(i: usize) -> Vec<u8> {
    let (w, h) = (112u32, 28u32);
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        let t = (i * 37 % 255) as u8;
        image::Rgb([
            t.wrapping_add((x * 2) as u8),
            (255 - t).wrapping_add((y * 4) as u8),
            ((x + y) * 3) as u8,
        ])
    });
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 80)
        .encode_image(&img)
        .expect("encode jpeg");
    out
}

fn f32_list(values: Vec<f32>, len: i32) -> ArrayRef {
    let field = Arc::new(Field::new("item", DataType::Float32, false));
    Arc::new(
        FixedSizeListArray::try_new(field, len, Arc::new(Float32Array::from(values)), None)
            .expect("fixed size list"),
    )
}

fn write_parquet(path: &Path, batch: &RecordBatch) {
    std::fs::create_dir_all(path.parent().expect("parent")).expect("mkdir");
    let f = File::create(path).expect("create parquet");
    let mut w = ArrowWriter::try_new(f, batch.schema(), None).expect("writer");
    w.write(batch).expect("write");
    w.close().expect("close");
}

/// Writes `triplets/` (2 logs × 12) and `embeddings/model=m1/` under `root`.
pub fn write_store(root: &Path) -> Fixture {
    let mut fx = Fixture {
        triplets: Vec::new(),
        locomotion: Vec::new(),
        scene: Vec::new(),
    };
    let ax = channel_index("accel_x").expect("accel_x") - N_ACTION;
    let mut n = 0usize;
    for (log, split) in LOGS {
        let ids: Vec<String> = (0..PER_LOG).map(|w| format!("{log}:{}", w * 80)).collect();
        let rows = ids.len();
        let mut state = vec![0f32; rows * WINDOW_FRAMES * N_STATE];
        let mut action = vec![0f32; rows * WINDOW_FRAMES * N_ACTION];
        for r in 0..rows {
            for f in 0..WINDOW_FRAMES {
                let t = f as f32 / 40.0;
                let base = (r * WINDOW_FRAMES + f) * N_STATE;
                let w = 1.0 + (n + r) as f32 * 0.3;
                state[base + ax] = (w * t).sin();
                state[base + ax + 1] = 0.5 * (w * t).cos();
                state[base + ax + 2] = 9.8 + 0.8 * (2.0 * w * t).sin();
                let a = (r * WINDOW_FRAMES + f) * N_ACTION;
                action[a] = 0.5;
                action[a + 1] = (t / 6.0) - 0.5;
            }
        }
        let images: Vec<Vec<u8>> = (0..rows).map(|r| jpeg(n + r)).collect();
        let schema = triplets_schema();
        let mut cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(ids.clone())),
            Arc::new(StringArray::from(vec![log; rows])),
            Arc::new(Int32Array::from((0..rows as i32).collect::<Vec<_>>())),
            Arc::new(Int64Array::from(
                (0..rows as i64).map(|w| w * 80).collect::<Vec<_>>(),
            )),
            Arc::new(Int64Array::from(
                (0..rows as i64)
                    .map(|w| w * 2_000_000_000)
                    .collect::<Vec<_>>(),
            )),
            Arc::new(Int64Array::from(
                (0..rows as i64)
                    .map(|w| w * 2_000_000_000 + 6_000_000_000)
                    .collect::<Vec<_>>(),
            )),
            Arc::new(Int64Array::from(
                (0..rows as i64)
                    .map(|w| w * 2_000_000_000)
                    .collect::<Vec<_>>(),
            )),
            Arc::new(BinaryArray::from_iter_values(images.iter())),
            Arc::new(Int32Array::from(vec![112; rows])),
            Arc::new(Int32Array::from(vec![28; rows])),
            f32_list(state, (WINDOW_FRAMES * N_STATE) as i32),
            f32_list(action, (WINDOW_FRAMES * N_ACTION) as i32),
        ];
        for (c, _) in SUMMARY_COLUMNS.iter().enumerate() {
            cols.push(Arc::new(Float32Array::from(
                (0..rows)
                    .map(|r| (c * 10 + r) as f32 * 0.1)
                    .collect::<Vec<_>>(),
            )));
        }
        let batch = RecordBatch::try_new(schema, cols).expect("triplets batch");
        write_parquet(
            &mcrl_store::Store::at(root)
                .triplets_dir(split, log)
                .join(part_file_name(0)),
            &batch,
        );
        for id in ids {
            fx.triplets.push((id, log.to_string(), split.to_string()));
        }
        n += rows;
    }
    let mut rng = Rng::new(7);
    for _ in 0..fx.triplets.len() {
        let mut l: Vec<f32> = (0..DIM).map(|_| rng.next()).collect();
        unit(&mut l);
        let mut s: Vec<f32> = l.iter().map(|x| x + 0.02 * rng.next()).collect();
        unit(&mut s);
        fx.locomotion.push(l);
        fx.scene.push(s);
    }
    write_embeddings(root, "m1", &fx, true);
    fx
}

/// The embeddings of `model`, one file per log (SPEC §5), with the contract schema (`full`) or
/// just triplet_id + List<Float32> locomotion/scene (what other writers may produce).
pub fn write_embeddings(root: &Path, model: &str, fx: &Fixture, full: bool) {
    let mut logs: Vec<&str> = fx.triplets.iter().map(|t| t.1.as_str()).collect();
    logs.sort();
    logs.dedup();
    for log in logs {
        let rows: Vec<usize> = (0..fx.triplets.len())
            .filter(|&i| fx.triplets[i].1 == log)
            .collect();
        let part = Fixture {
            triplets: rows.iter().map(|&i| fx.triplets[i].clone()).collect(),
            locomotion: rows.iter().map(|&i| fx.locomotion[i].clone()).collect(),
            scene: rows.iter().map(|&i| fx.scene[i].clone()).collect(),
        };
        write_log_embeddings(root, model, log, &part, full);
    }
}

fn write_log_embeddings(root: &Path, model: &str, log: &str, fx: &Fixture, full: bool) {
    let ids: Vec<&str> = fx.triplets.iter().map(|t| t.0.as_str()).collect();
    let rows = ids.len();
    let flat = |v: &[Vec<f32>]| v.iter().flatten().copied().collect::<Vec<f32>>();
    let batch = if full {
        let field = Arc::new(Field::new("item", DataType::Float32, false));
        let vision = FixedSizeListArray::try_new(
            field,
            DIM as i32,
            Arc::new(Float32Array::from(vec![0f32; rows * DIM])),
            Some(NullBuffer::new_null(rows)),
        )
        .expect("vision");
        RecordBatch::try_new(
            embeddings_schema(),
            vec![
                Arc::new(StringArray::from(ids)),
                f32_list(flat(&fx.locomotion), DIM as i32),
                f32_list(flat(&fx.scene), DIM as i32),
                Arc::new(vision),
            ],
        )
        .expect("embeddings batch")
    } else {
        let list = |v: Vec<f32>| -> ArrayRef {
            let field = Arc::new(Field::new("item", DataType::Float32, true));
            Arc::new(ListArray::new(
                field,
                OffsetBuffer::from_lengths(std::iter::repeat_n(DIM, rows)),
                Arc::new(Float32Array::from(v)),
                None,
            ))
        };
        let schema = Arc::new(Schema::new(vec![
            Field::new("triplet_id", DataType::Utf8, false),
            Field::new(
                "locomotion",
                DataType::List(Arc::new(Field::new("item", DataType::Float32, true))),
                false,
            ),
            Field::new(
                "scene",
                DataType::List(Arc::new(Field::new("item", DataType::Float32, true))),
                false,
            ),
        ]));
        RecordBatch::try_new(
            schema,
            vec![
                Arc::new(StringArray::from(ids)),
                list(flat(&fx.locomotion)),
                list(flat(&fx.scene)),
            ],
        )
        .expect("embeddings batch")
    };
    write_parquet(
        &mcrl_store::Store::at(root)
            .embeddings_log_dir(model, log)
            .join(part_file_name(0)),
        &batch,
    );
}

/// A server running on its own runtime thread; stopped (gracefully) on drop.
pub struct TestServer {
    pub addr: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<Result<(), String>>>,
}

impl TestServer {
    pub fn start(mut cfg: ServeConfig) -> Self {
        cfg.addr = "127.0.0.1:0".parse().expect("addr");
        let (tx_addr, rx_addr) = std::sync::mpsc::channel();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()
                .map_err(|e| e.to_string())?;
            rt.block_on(async move {
                let server: Server = match mcrl_api::bind(cfg).await {
                    Ok(s) => s,
                    Err(e) => {
                        let _ = tx_addr.send(Err(e.to_string()));
                        return Err(e.to_string());
                    }
                };
                let _ = tx_addr.send(server.local_addr().map_err(|e| e.to_string()));
                server
                    .run(async move {
                        let _ = stopped.await;
                    })
                    .await
                    .map_err(|e| e.to_string())
            })
        });
        let addr = rx_addr
            .recv_timeout(Duration::from_secs(60))
            .expect("server start")
            .expect("server bind");
        Self {
            addr,
            stop: Some(stop),
            thread: Some(thread),
        }
    }

    pub fn get(&self, path: &str) -> Resp {
        request(self.addr, "GET", path, &[], None)
    }

    pub fn post_json(&self, path: &str, body: &serde_json::Value) -> Resp {
        let b = serde_json::to_vec(body).expect("json");
        request(
            self.addr,
            "POST",
            path,
            &[("Content-Type", "application/json")],
            Some(&b),
        )
    }

    /// Stops the server and returns what `run` returned.
    pub fn stop(mut self) -> Result<(), String> {
        self.shutdown()
    }

    fn shutdown(&mut self) -> Result<(), String> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        match self.thread.take() {
            Some(t) => t.join().map_err(|_| "server thread panicked".to_string())?,
            None => Ok(()),
        }
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        let _ = self.shutdown();
    }
}

#[derive(Debug)]
pub struct Resp {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Resp {
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }

    pub fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body).unwrap_or_else(|e| {
            panic!(
                "status {}: body is not JSON ({e}): {}",
                self.status,
                String::from_utf8_lossy(&self.body)
            )
        })
    }

    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }

    /// Asserts a JSON error with this status and returns its `code`.
    pub fn error(&self, status: u16) -> String {
        assert_eq!(self.status, status, "body: {}", self.text());
        let j = self.json();
        assert!(j["error"].as_str().is_some_and(|e| !e.is_empty()), "{j}");
        j["code"].as_str().expect("code").to_string()
    }
}

/// One HTTP/1.1 request on a fresh connection (`Connection: close`).
pub fn request(
    addr: SocketAddr,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: Option<&[u8]>,
) -> Resp {
    let mut raw = format!("{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n");
    for (k, v) in headers {
        raw.push_str(&format!("{k}: {v}\r\n"));
    }
    if let Some(b) = body {
        raw.push_str(&format!("Content-Length: {}\r\n", b.len()));
    }
    raw.push_str("\r\n");
    let mut bytes = raw.into_bytes();
    if let Some(b) = body {
        bytes.extend_from_slice(b);
    }
    raw_request(addr, &bytes)
}

/// Sends raw bytes and parses the response (tolerating a reset after the response arrived).
pub fn raw_request(addr: SocketAddr, bytes: &[u8]) -> Resp {
    let mut s = TcpStream::connect(addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(60)))
        .expect("timeout");
    let _ = s.write_all(bytes);
    let mut buf = Vec::new();
    let mut chunk = [0u8; 65536];
    loop {
        match s.read(&mut chunk) {
            Ok(0) => break,
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
            Err(_) => break,
        }
    }
    parse_response(&buf)
}

fn parse_response(buf: &[u8]) -> Resp {
    let end = buf
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .unwrap_or_else(|| panic!("no response head in {:?}", String::from_utf8_lossy(buf)));
    let head = String::from_utf8_lossy(&buf[..end]).into_owned();
    let mut lines = head.split("\r\n");
    let status: u16 = lines
        .next()
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|s| s.parse().ok())
        .expect("status line");
    let headers: Vec<(String, String)> = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
        .collect();
    let mut body = buf[end + 4..].to_vec();
    let chunked = headers
        .iter()
        .any(|(k, v)| k.eq_ignore_ascii_case("transfer-encoding") && v.contains("chunked"));
    if chunked {
        let mut out = Vec::new();
        let mut rest = &body[..];
        while let Some(p) = rest.windows(2).position(|w| w == b"\r\n") {
            let size = usize::from_str_radix(
                String::from_utf8_lossy(&rest[..p])
                    .split(';')
                    .next()
                    .unwrap_or("0")
                    .trim(),
                16,
            )
            .unwrap_or(0);
            if size == 0 {
                break;
            }
            out.extend_from_slice(&rest[p + 2..p + 2 + size]);
            rest = &rest[p + 2 + size + 2..];
        }
        body = out;
    }
    Resp {
        status,
        headers,
        body,
    }
}

/// A store in a fresh temp dir.
pub fn store() -> (tempfile::TempDir, Fixture) {
    let dir = tempfile::tempdir().expect("tempdir");
    let fx = write_store(dir.path());
    (dir, fx)
}

pub fn config(root: &Path) -> ServeConfig {
    let mut cfg = ServeConfig::new(root);
    cfg.reload_interval = None;
    cfg
}
