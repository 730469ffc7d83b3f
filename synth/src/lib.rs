//! mcrl-synth: realistic synthetic TartanDrive-like drive logs.
//!
//! A vehicle ([`Sim`]) drives over a procedural terrain map ([`TerrainMap`]) under a smooth
//! random policy; every TartanDrive topic is sampled from the 400 Hz simulation at its own rate,
//! start offset and timing jitter, encoded as ROS 1 or CDR (`wire`, `messages`) with the message
//! definitions ROS ships (`msgdefs`), and written as MCAP (the `mcap` crate) or as a ROS 1
//! bag v2.0 (`bag`). The camera ([`render()`]) shows the terrain ahead, so locomotion is
//! predictable from image + action together. Output is a pure function of the configuration.

mod bag;
mod md5;
mod messages;
mod msgdefs;
mod render;
mod sim;
mod terrain;
mod wire;

pub use render::{render, Pose};
pub use sim::Sim;
pub use terrain::{Terrain, TerrainMap};

use bag::{BagCompression, BagWriter};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::cell::Cell;
use std::cmp::Reverse;
use std::collections::{BTreeMap, BinaryHeap};
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::rc::Rc;
use wire::{Cdr, Ros1, Stamp, Wire};

/// Message wire encoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    /// ROS 1 serialization, `ros1msg` schemas.
    Ros1,
    /// CDR (ROS 2), `ros2msg` schemas.
    Cdr,
}

/// Container format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Mcap,
    /// ROS 1 bag v2.0; always ROS 1 encoded (the `encoding` setting is ignored).
    Bag,
}

/// Camera message type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageMode {
    /// `sensor_msgs/Image`, bgr8.
    Raw,
    /// `sensor_msgs/CompressedImage`, jpeg.
    Jpeg,
}

/// Chunk compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    /// MCAP only; a bag has no zstd chunks, so a bag written with `Zstd` uses bz2 instead.
    Zstd,
    Lz4,
    /// Bag only.
    Bz2,
    None,
}

/// Parses the CLI spellings: `ros1|cdr`, `mcap|bag`, `raw|jpeg`, `zstd|lz4|bz2|none`.
macro_rules! from_str {
    ($t:ty, $what:literal, $($name:literal => $v:expr),+) => {
        impl std::str::FromStr for $t {
            type Err = SynthError;
            fn from_str(s: &str) -> Result<Self, SynthError> {
                match s.to_ascii_lowercase().as_str() {
                    $($name => Ok($v),)+
                    _ => Err(SynthError::Config(format!(
                        concat!("unknown ", $what, " {:?}; expected one of: ", $($name, " "),+), s
                    ))),
                }
            }
        }
    };
}
from_str!(Encoding, "encoding", "ros1" => Encoding::Ros1, "cdr" => Encoding::Cdr);
from_str!(Format, "format", "mcap" => Format::Mcap, "bag" => Format::Bag);
from_str!(ImageMode, "image mode", "raw" => ImageMode::Raw, "jpeg" => ImageMode::Jpeg);
from_str!(Compression, "compression", "zstd" => Compression::Zstd, "lz4" => Compression::Lz4, "bz2" => Compression::Bz2, "none" => Compression::None);

/// What to generate.
#[derive(Debug, Clone)]
pub struct SynthConfig {
    pub logs: usize,
    pub seconds: f64,
    pub seed: u64,
    pub encoding: Encoding,
    pub format: Format,
    pub image: ImageMode,
    pub width: u32,
    pub height: u32,
    pub compression: Compression,
    /// Target uncompressed chunk size (bytes).
    pub chunk_size: u64,
    pub camera_hz: f64,
    /// IMU rate (Hz), at most the simulation rate of 400 Hz.
    pub imu_hz: f64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            logs: 1,
            seconds: 60.0,
            seed: 0,
            encoding: Encoding::Ros1,
            format: Format::Mcap,
            image: ImageMode::Jpeg,
            width: 512,
            height: 272,
            compression: Compression::Zstd,
            chunk_size: 1024 * 1024,
            camera_hz: 10.0,
            imu_hz: 400.0,
        }
    }
}

/// One written log.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthLog {
    pub path: PathBuf,
    /// The file stem, e.g. `20210910_13`.
    pub log_id: String,
    pub seconds: f64,
    pub messages: u64,
    pub bytes: u64,
}

/// Why a log could not be written.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error("the synth configuration is invalid: {0}")]
    Config(String),
    #[error("could not create the output directory {path}: {source}")]
    CreateDir {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("could not write {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("the MCAP writer failed on {path}: {source}")]
    Mcap {
        path: PathBuf,
        source: mcap::McapError,
    },
    #[error("could not encode a camera frame as JPEG: {0}")]
    Jpeg(#[from] image::ImageError),
}

/// The seven topics: (topic, ROS 1 type, nominal rate in Hz). The camera type is the raw one;
/// [`ImageMode::Jpeg`] uses `sensor_msgs/CompressedImage`, and rates come from the config.
pub const TOPICS: [(&str, &str, f64); 7] = [
    ("/multisense/imu/imu_data", "sensor_msgs/Imu", 400.0),
    ("/odometry/filtered_odom", "nav_msgs/Odometry", 50.0),
    ("/cmd", "geometry_msgs/TwistStamped", 100.0),
    ("/controls", "racepak/rp_controls", 50.0),
    ("/shock_pos", "racepak/rp_shock_sensors", 50.0),
    ("/wheel_rpm", "racepak/rp_wheel_encoders", 50.0),
    (
        "/multisense/left/image_rect_color",
        "sensor_msgs/Image",
        10.0,
    ),
];

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Imu,
    Odom,
    Cmd,
    Controls,
    Shocks,
    Wheels,
    Camera,
}

const KINDS: [Kind; 7] = [
    Kind::Imu,
    Kind::Odom,
    Kind::Cmd,
    Kind::Controls,
    Kind::Shocks,
    Kind::Wheels,
    Kind::Camera,
];

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Days since 1970-01-01 of a civil date (proleptic Gregorian).
fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

const SLOTS: u64 = 8 * 28 * 12;

fn slot(seed: u64, index: usize) -> (u64, u64, u64, u64) {
    let base = splitmix(seed) % SLOTS;
    let s = (base + (index as u64 % SLOTS) * 65) % SLOTS;
    let month = 3 + s / (28 * 12);
    let day = 1 + (s / 12) % 28;
    let hour = 8 + s % 12;
    (month, day, hour, index as u64 / SLOTS)
}

/// The TartanDrive-style log id of log `index` under `seed`, e.g. `20210910_13`: a date in
/// March–October 2021 and an hour 08–19; unique for the first 2688 indices, after which a
/// `_<n>` suffix keeps it unique.
pub fn log_name(seed: u64, index: usize) -> String {
    let (m, d, h, rep) = slot(seed, index);
    if rep == 0 {
        format!("2021{m:02}{d:02}_{h:02}")
    } else {
        format!("2021{m:02}{d:02}_{h:02}_{rep}")
    }
}

fn validate(cfg: &SynthConfig) -> Result<(), SynthError> {
    let bad = |m: String| Err(SynthError::Config(m));
    if !(cfg.seconds.is_finite() && cfg.seconds > 0.0 && cfg.seconds <= 86_400.0) {
        return bad(format!(
            "seconds must be in (0, 86400], not {}",
            cfg.seconds
        ));
    }
    if !(8..=8192).contains(&cfg.width) || !(8..=8192).contains(&cfg.height) {
        return bad(format!(
            "the image size must be 8..=8192 on each side, not {}x{}",
            cfg.width, cfg.height
        ));
    }
    if !(cfg.camera_hz.is_finite() && cfg.camera_hz > 0.0 && cfg.camera_hz <= 100.0) {
        return bad(format!(
            "camera_hz must be in (0, 100], not {}",
            cfg.camera_hz
        ));
    }
    if !(cfg.imu_hz.is_finite() && cfg.imu_hz > 0.0 && cfg.imu_hz <= sim::SIM_HZ) {
        return bad(format!("imu_hz must be in (0, 400], not {}", cfg.imu_hz));
    }
    if cfg.format == Format::Mcap && cfg.compression == Compression::Bz2 {
        return bad("MCAP has no bz2 chunk compression; use zstd, lz4 or none".to_string());
    }
    Ok(())
}

/// Write `cfg.logs` logs into `out_dir` (created if missing), several at a time on the rayon
/// pool: each log is written serially (simulation, message encoding, chunk compression) but
/// for its camera frames, so one log at a time left cores idle. Every log depends only on
/// `cfg` and its index, so the files are the same at any thread count. `progress` receives byte
/// increments about once per simulated second; over a log they sum to its file size.
pub fn write_logs(
    out_dir: &Path,
    cfg: &SynthConfig,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Vec<SynthLog>, SynthError> {
    validate(cfg)?;
    std::fs::create_dir_all(out_dir).map_err(|source| SynthError::CreateDir {
        path: out_dir.to_path_buf(),
        source,
    })?;
    let ext = match cfg.format {
        Format::Mcap => "mcap",
        Format::Bag => "bag",
    };
    (0..cfg.logs)
        .into_par_iter()
        .map(|i| {
            let path = out_dir.join(format!("{}.{ext}", log_name(cfg.seed, i)));
            write_log_inner(&path, cfg, i, progress)
        })
        .collect()
}

/// Write log number `log_index` of `cfg` to `path` (whatever its name; the log id is its stem).
pub fn write_log(path: &Path, cfg: &SynthConfig, log_index: usize) -> Result<SynthLog, SynthError> {
    validate(cfg)?;
    write_log_inner(path, cfg, log_index, &|_| {})
}

/// A writer that remembers the furthest byte written (the file size so far), for progress.
struct Counting<W> {
    inner: W,
    pos: u64,
    high: Rc<Cell<u64>>,
}

impl<W: Write> Write for Counting<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.pos += n as u64;
        self.high.set(self.high.get().max(self.pos));
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

impl<W: Seek> Seek for Counting<W> {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        self.pos = self.inner.seek(to)?;
        Ok(self.pos)
    }
}

type Out = Counting<BufWriter<File>>;

/// The output container.
enum Sink {
    Mcap(Box<mcap::Writer<Out>>, Vec<u16>),
    Bag(Box<BagWriter<Out>>, Vec<u32>),
}

struct Pending {
    log_ns: u64,
    order: u64,
    topic: usize,
    seq: u32,
    stamp_ns: u64,
    data: Vec<u8>,
}

impl PartialEq for Pending {
    fn eq(&self, o: &Self) -> bool {
        (self.log_ns, self.order) == (o.log_ns, o.order)
    }
}
impl Eq for Pending {}
impl PartialOrd for Pending {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Pending {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        (self.log_ns, self.order).cmp(&(o.log_ns, o.order))
    }
}

/// Per-topic timing: rate, start offset, stamp jitter and transport latency.
struct Schedule {
    hz: f64,
    offset: f64,
    jitter: f64,
    latency: (f64, f64),
    k: u64,
    next: f64,
    seq: u32,
}

impl Schedule {
    fn advance(&mut self, rng: &mut ChaCha8Rng) {
        self.k += 1;
        let j = self.jitter * (rng.gen::<f64>() * 2.0 - 1.0);
        self.next = self.offset + self.k as f64 / self.hz + j.clamp(-0.3 / self.hz, 0.3 / self.hz);
    }
}

fn encode(enc: Encoding, f: impl Fn(&mut dyn WireDyn)) -> Vec<u8> {
    match enc {
        Encoding::Ros1 => {
            let mut w = Ros1::with_capacity(512);
            f(&mut w);
            w.finish()
        }
        Encoding::Cdr => {
            let mut w = Cdr::with_capacity(512);
            f(&mut w);
            w.finish()
        }
    }
}

/// Object-safe view of [`Wire`] so that one closure serves both encoders.
trait WireDyn {
    fn imu(&mut self, seq: u32, st: Stamp, s: &sim::Sample);
    fn odom(&mut self, seq: u32, st: Stamp, s: &sim::Sample);
    fn cmd(&mut self, seq: u32, st: Stamp, s: &sim::Sample);
    fn controls(&mut self, seq: u32, st: Stamp, s: &sim::Sample);
    fn four(&mut self, seq: u32, st: Stamp, v: &[f64; 4]);
    fn image(&mut self, seq: u32, st: Stamp, w: u32, h: u32, bgr: &[u8]);
    fn compressed(&mut self, seq: u32, st: Stamp, jpeg: &[u8]);
}

impl<W: Wire> WireDyn for W {
    fn imu(&mut self, seq: u32, st: Stamp, s: &sim::Sample) {
        messages::imu(self, seq, st, s)
    }
    fn odom(&mut self, seq: u32, st: Stamp, s: &sim::Sample) {
        messages::odometry(self, seq, st, s)
    }
    fn cmd(&mut self, seq: u32, st: Stamp, s: &sim::Sample) {
        messages::cmd(self, seq, st, s)
    }
    fn controls(&mut self, seq: u32, st: Stamp, s: &sim::Sample) {
        messages::controls(self, seq, st, s)
    }
    fn four(&mut self, seq: u32, st: Stamp, v: &[f64; 4]) {
        messages::four(self, seq, st, v)
    }
    fn image(&mut self, seq: u32, st: Stamp, w: u32, h: u32, bgr: &[u8]) {
        messages::image(self, seq, st, w, h, bgr)
    }
    fn compressed(&mut self, seq: u32, st: Stamp, jpeg: &[u8]) {
        messages::compressed(self, seq, st, jpeg)
    }
}

fn write_log_inner(
    path: &Path,
    cfg: &SynthConfig,
    index: usize,
    progress: &dyn Fn(u64),
) -> Result<SynthLog, SynthError> {
    let io_err = |source| SynthError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mcap_err = |source| SynthError::Mcap {
        path: path.to_path_buf(),
        source,
    };
    let log_id = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let enc = if cfg.format == Format::Bag {
        Encoding::Ros1
    } else {
        cfg.encoding
    };

    let mut rng =
        ChaCha8Rng::seed_from_u64(splitmix(cfg.seed) ^ splitmix(0x5EED_0000 + index as u64));
    let map = terrain::TerrainMap::new(rng.gen());
    let mut simulation = sim::Sim::new(rng.gen(), map, None);
    let (m, d, h, _) = slot(cfg.seed, index);
    let start_s = days_from_civil(2021, m as i64, d as i64) as u64 * 86_400
        + h * 3600
        + rng.gen_range(0..3000);
    let start_ns = start_s * 1_000_000_000 + rng.gen_range(0..1_000_000_000u64);

    // Topic table for this config.
    let cam_type = match cfg.image {
        ImageMode::Raw => "sensor_msgs/Image",
        ImageMode::Jpeg => "sensor_msgs/CompressedImage",
    };
    let mut sched: Vec<Schedule> = KINDS
        .iter()
        .map(|k| {
            let (hz, jitter, latency) = match k {
                Kind::Imu => (cfg.imu_hz, 0.00005, (0.0004, 0.0015)),
                Kind::Camera => (cfg.camera_hz, 0.002, (0.025, 0.045)),
                Kind::Odom => (50.0, 0.0008, (0.001, 0.006)),
                Kind::Cmd => (100.0, 0.0005, (0.0005, 0.003)),
                _ => (50.0, 0.0008, (0.001, 0.005)),
            };
            let offset = match k {
                Kind::Camera => rng.gen_range(0.05..0.4),
                _ => rng.gen_range(0.0..0.25),
            };
            Schedule {
                hz,
                offset,
                jitter,
                latency,
                k: 0,
                next: offset,
                seq: 0,
            }
        })
        .collect();

    let file = File::create(path).map_err(io_err)?;
    let written = Rc::new(Cell::new(0u64));
    let writer = Counting {
        inner: BufWriter::with_capacity(1 << 20, file),
        pos: 0,
        high: written.clone(),
    };
    let mut sink = match cfg.format {
        Format::Mcap => {
            let compression = match cfg.compression {
                Compression::Zstd => Some(mcap::Compression::Zstd),
                Compression::Lz4 => Some(mcap::Compression::Lz4),
                Compression::None | Compression::Bz2 => None,
            };
            let mut w = mcap::WriteOptions::new()
                .compression(compression)
                .chunk_size(Some(cfg.chunk_size.max(1024)))
                .compression_threads(0)
                .profile(if enc == Encoding::Ros1 {
                    "ros1"
                } else {
                    "ros2"
                })
                .library("mcrl-synth")
                .create(writer)
                .map_err(mcap_err)?;
            let mut ids = Vec::new();
            for (i, (topic, ty, _)) in TOPICS.iter().enumerate() {
                let ty = if i == 6 { cam_type } else { ty };
                let (name, senc, menc, text) = match enc {
                    Encoding::Ros1 => (
                        ty.to_string(),
                        "ros1msg",
                        "ros1",
                        msgdefs::ros1_full_text(ty),
                    ),
                    Encoding::Cdr => (
                        msgdefs::ros2_name(ty).unwrap_or(ty).to_string(),
                        "ros2msg",
                        "cdr",
                        msgdefs::ros2_full_text(ty),
                    ),
                };
                let text =
                    text.ok_or_else(|| SynthError::Config(format!("no definition for {ty}")))?;
                let sid = w
                    .add_schema(&name, senc, text.as_bytes())
                    .map_err(mcap_err)?;
                ids.push(
                    w.add_channel(sid, topic, menc, &BTreeMap::new())
                        .map_err(mcap_err)?,
                );
            }
            let meta: BTreeMap<String, String> = [
                ("generator", "mcrl-synth".to_string()),
                ("seed", cfg.seed.to_string()),
                ("log_index", index.to_string()),
                ("seconds", cfg.seconds.to_string()),
            ]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect();
            w.write_metadata(&mcap::records::Metadata {
                name: "mcrl.synth".into(),
                metadata: meta,
            })
            .map_err(mcap_err)?;
            Sink::Mcap(Box::new(w), ids)
        }
        Format::Bag => {
            let c = match cfg.compression {
                Compression::None => BagCompression::None,
                Compression::Lz4 => BagCompression::Lz4,
                Compression::Bz2 | Compression::Zstd => BagCompression::Bz2,
            };
            let mut w = BagWriter::new(writer, c, cfg.chunk_size as usize).map_err(io_err)?;
            let mut ids = Vec::new();
            for (i, (topic, ty, _)) in TOPICS.iter().enumerate() {
                let ty = if i == 6 { cam_type } else { ty };
                let md5 = msgdefs::ros1_md5(ty);
                let text = msgdefs::ros1_full_text(ty);
                let (Some(md5), Some(text)) = (md5, text) else {
                    return Err(SynthError::Config(format!("no definition for {ty}")));
                };
                ids.push(w.add_connection(topic, ty, &md5, &text));
            }
            Sink::Bag(Box::new(w), ids)
        }
    };

    let mut heap: BinaryHeap<Reverse<Pending>> = BinaryHeap::new();
    let mut order = 0u64;
    let mut messages = 0u64;
    let mut reported = 0u64;
    let steps = (cfg.seconds * sim::SIM_HZ).round() as u64;
    let block = sim::SIM_HZ as u64; // one simulated second per block
    let raw = cfg.image == ImageMode::Raw;

    let emit = |sink: &mut Sink, p: Pending| -> Result<(), SynthError> {
        match sink {
            Sink::Mcap(w, ids) => {
                let header = mcap::records::MessageHeader {
                    channel_id: ids[p.topic],
                    sequence: p.seq,
                    log_time: p.log_ns,
                    publish_time: p.stamp_ns,
                };
                w.write_to_known_channel(&header, &p.data)
                    .map_err(mcap_err)?;
            }
            Sink::Bag(w, ids) => w
                .write(ids[p.topic], Stamp::from_ns(p.log_ns), &p.data)
                .map_err(io_err)?,
        }
        Ok(())
    };

    let mut step = 0u64;
    while step < steps {
        // Simulate one block; camera frames are rendered afterwards, in parallel.
        let mut frames: Vec<(Pending, render::Pose)> = Vec::new();
        let end = (step + block).min(steps);
        let mut t_now = 0.0;
        while step < end {
            step += 1;
            let s = simulation.step().clone();
            t_now = s.t;
            for (ti, kind) in KINDS.iter().enumerate() {
                while sched[ti].next <= s.t && sched[ti].next < cfg.seconds {
                    let sc = &sched[ti];
                    let stamp_ns = start_ns + (sc.next * 1e9).round() as u64;
                    let stamp = Stamp::from_ns(stamp_ns);
                    let seq = sc.seq;
                    let (lo, hi) = sc.latency;
                    let lat = lo + (hi - lo) * rng.gen::<f64>().powi(2);
                    let data = match kind {
                        Kind::Imu => encode(enc, |w| w.imu(seq, stamp, &s)),
                        Kind::Odom => encode(enc, |w| w.odom(seq, stamp, &s)),
                        Kind::Cmd => encode(enc, |w| w.cmd(seq, stamp, &s)),
                        Kind::Controls => encode(enc, |w| w.controls(seq, stamp, &s)),
                        Kind::Shocks => encode(enc, |w| w.four(seq, stamp, &s.shocks)),
                        Kind::Wheels => encode(enc, |w| w.four(seq, stamp, &s.rpm)),
                        Kind::Camera => Vec::new(),
                    };
                    let p = Pending {
                        log_ns: stamp_ns + (lat * 1e9) as u64,
                        order,
                        topic: ti,
                        seq,
                        stamp_ns,
                        data,
                    };
                    if *kind == Kind::Camera {
                        let pose = render::Pose {
                            x: s.pos[0],
                            y: s.pos[1],
                            roll: s.roll,
                            pitch: s.pitch,
                            yaw: s.yaw,
                        };
                        frames.push((p, pose));
                    } else {
                        heap.push(Reverse(p));
                    }
                    order += 1;
                    sched[ti].seq += 1;
                    sched[ti].advance(&mut rng);
                }
            }
        }
        let map = simulation.map();
        let rendered: Vec<Result<Pending, SynthError>> = frames
            .into_par_iter()
            .map(|(mut p, pose)| {
                let mut img = Vec::new();
                render::render(map, &pose, cfg.width, cfg.height, raw, &mut img);
                let stamp = Stamp::from_ns(p.stamp_ns);
                p.data = if raw {
                    encode(enc, |w| w.image(p.seq, stamp, cfg.width, cfg.height, &img))
                } else {
                    let mut jpeg = Vec::with_capacity(img.len() / 8);
                    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90).encode(
                        &img,
                        cfg.width,
                        cfg.height,
                        image::ExtendedColorType::Rgb8,
                    )?;
                    encode(enc, |w| w.compressed(p.seq, stamp, &jpeg))
                };
                Ok(p)
            })
            .collect();
        for p in rendered {
            heap.push(Reverse(p?));
        }
        // Everything older than the largest latency can no longer be overtaken.
        let horizon = start_ns + ((t_now - 0.1).max(0.0) * 1e9) as u64;
        while heap.peek().is_some_and(|p| p.0.log_ns <= horizon) {
            if let Some(Reverse(p)) = heap.pop() {
                emit(&mut sink, p)?;
                messages += 1;
            }
        }
        let now = written.get();
        progress(now.saturating_sub(reported));
        reported = reported.max(now);
    }
    while let Some(Reverse(p)) = heap.pop() {
        emit(&mut sink, p)?;
        messages += 1;
    }
    match sink {
        Sink::Mcap(mut w, _) => {
            w.finish().map_err(mcap_err)?;
        }
        Sink::Bag(w, _) => {
            w.finish().map_err(io_err)?;
        }
    }
    let bytes = std::fs::metadata(path).map_err(io_err)?.len();
    progress(bytes.saturating_sub(reported));
    Ok(SynthLog {
        path: path.to_path_buf(),
        log_id,
        seconds: cfg.seconds,
        messages,
        bytes,
    })
}
