//! Writes one synthetic log: the simulation is sampled topic by topic on each topic's own
//! schedule, messages wait in a queue ordered by their arrival (log) time until no later message
//! can overtake them, and then go to the MCAP or bag writer.
//!
//! The random stream is drawn in one fixed order (map, vehicle, start time, each topic's offset,
//! then per message: latency, next stamp's jitter), so a log is a pure function of the config and
//! its index; keep that order when changing anything here.

use crate::bag::{BagCompression, BagWriter};
use crate::wire::{Cdr, Ros1, Stamp, Wire};
use crate::{
    days_from_civil, messages, msgdefs, render, sim, slot, splitmix, terrain, Compression,
    Encoding, Format, ImageMode, Kind, SynthConfig, SynthError, SynthLog, KINDS, TOPICS,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::cell::Cell;
use std::cmp::Reverse;
use std::collections::{BTreeMap, BinaryHeap};
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::Path;
use std::rc::Rc;

/// Index of the camera in [`TOPICS`] and [`KINDS`].
const CAMERA: usize = 6;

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

fn io_error(path: &Path) -> impl Fn(std::io::Error) -> SynthError + '_ {
    move |source| SynthError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn mcap_error(path: &Path) -> impl Fn(mcap::McapError) -> SynthError + '_ {
    move |source| SynthError::Mcap {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes log number `index` of `cfg` to `path`; `progress` receives byte increments.
pub(crate) fn write(
    path: &Path,
    cfg: &SynthConfig,
    index: usize,
    progress: &dyn Fn(u64),
) -> Result<SynthLog, SynthError> {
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
    let start_ns = start_time_ns(cfg.seed, index, &mut rng);
    let schedules = schedules(cfg, &mut rng);

    let file = File::create(path).map_err(io_error(path))?;
    let written = Rc::new(Cell::new(0u64));
    let writer = Counting {
        inner: BufWriter::with_capacity(1 << 20, file),
        pos: 0,
        high: written.clone(),
    };
    let mut sink = Sink::create(writer, path, cfg, enc, index)?;
    let mut recorder = Recorder {
        enc,
        start_ns,
        seconds: cfg.seconds,
        schedules,
        rng,
        queue: BinaryHeap::new(),
        order: 0,
        messages: 0,
    };

    let steps = (cfg.seconds * sim::SIM_HZ).round() as u64;
    let block = sim::SIM_HZ as u64; // one simulated second per block
    let mut reported = 0u64;
    let mut step = 0u64;
    while step < steps {
        // Simulate one block; camera frames are rendered afterwards, in parallel.
        let end = (step + block).min(steps);
        let mut frames = Vec::new();
        let mut t_now = 0.0;
        while step < end {
            step += 1;
            let sample = simulation.step().clone();
            t_now = sample.t;
            recorder.sample(&sample, &mut frames);
        }
        recorder.render(frames, simulation.map(), cfg)?;
        // Everything older than the largest latency can no longer be overtaken.
        let horizon = start_ns + ((t_now - 0.1).max(0.0) * 1e9) as u64;
        recorder.drain(&mut sink, path, Some(horizon))?;
        let now = written.get();
        progress(now.saturating_sub(reported));
        reported = reported.max(now);
    }
    recorder.drain(&mut sink, path, None)?;
    sink.finish(path)?;
    let bytes = std::fs::metadata(path).map_err(io_error(path))?.len();
    progress(bytes.saturating_sub(reported));
    Ok(SynthLog {
        path: path.to_path_buf(),
        log_id,
        seconds: cfg.seconds,
        messages: recorder.messages,
        bytes,
    })
}

/// The log's start: a TartanDrive-like date and hour for its slot, plus a random offset.
fn start_time_ns(seed: u64, index: usize, rng: &mut ChaCha8Rng) -> u64 {
    let (m, d, h, _) = slot(seed, index);
    let start_s = days_from_civil(2021, m as i64, d as i64) as u64 * 86_400
        + h * 3600
        + rng.gen_range(0..3000);
    start_s * 1_000_000_000 + rng.gen_range(0..1_000_000_000u64)
}

/// Each topic's rate, start offset, stamp jitter and transport latency range.
fn schedules(cfg: &SynthConfig, rng: &mut ChaCha8Rng) -> Vec<Schedule> {
    KINDS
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
        .collect()
}

impl Sink {
    fn create(
        writer: Out,
        path: &Path,
        cfg: &SynthConfig,
        enc: Encoding,
        index: usize,
    ) -> Result<Sink, SynthError> {
        match cfg.format {
            Format::Mcap => Sink::create_mcap(writer, path, cfg, enc, index),
            Format::Bag => Sink::create_bag(writer, path, cfg),
        }
    }

    fn create_mcap(
        writer: Out,
        path: &Path,
        cfg: &SynthConfig,
        enc: Encoding,
        index: usize,
    ) -> Result<Sink, SynthError> {
        let mcap_err = mcap_error(path);
        let compression = match cfg.compression {
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::None | Compression::Bz2 => None,
        };
        let profile = if enc == Encoding::Ros1 {
            "ros1"
        } else {
            "ros2"
        };
        let mut w = mcap::WriteOptions::new()
            .compression(compression)
            .chunk_size(Some(cfg.chunk_size.max(1024)))
            .compression_threads(0)
            .profile(profile)
            .library("mcrl-synth")
            .create(writer)
            .map_err(&mcap_err)?;
        let mut ids = Vec::new();
        for (i, (topic, ty, _)) in TOPICS.iter().enumerate() {
            let ty = if i == CAMERA { camera_type(cfg) } else { ty };
            let (name, schema_encoding, message_encoding, text) = match enc {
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
            let text = text.ok_or_else(|| SynthError::Config(format!("no definition for {ty}")))?;
            let schema = w
                .add_schema(&name, schema_encoding, text.as_bytes())
                .map_err(&mcap_err)?;
            ids.push(
                w.add_channel(schema, topic, message_encoding, &BTreeMap::new())
                    .map_err(&mcap_err)?,
            );
        }
        let metadata = [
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
            metadata,
        })
        .map_err(&mcap_err)?;
        Ok(Sink::Mcap(Box::new(w), ids))
    }

    fn create_bag(writer: Out, path: &Path, cfg: &SynthConfig) -> Result<Sink, SynthError> {
        let compression = match cfg.compression {
            Compression::None => BagCompression::None,
            Compression::Lz4 => BagCompression::Lz4,
            Compression::Bz2 | Compression::Zstd => BagCompression::Bz2,
        };
        let mut w =
            BagWriter::new(writer, compression, cfg.chunk_size as usize).map_err(io_error(path))?;
        let mut ids = Vec::new();
        for (i, (topic, ty, _)) in TOPICS.iter().enumerate() {
            let ty = if i == CAMERA { camera_type(cfg) } else { ty };
            let (Some(md5), Some(text)) = (msgdefs::ros1_md5(ty), msgdefs::ros1_full_text(ty))
            else {
                return Err(SynthError::Config(format!("no definition for {ty}")));
            };
            ids.push(w.add_connection(topic, ty, &md5, &text));
        }
        Ok(Sink::Bag(Box::new(w), ids))
    }

    fn write(&mut self, path: &Path, p: Pending) -> Result<(), SynthError> {
        match self {
            Sink::Mcap(w, ids) => {
                let header = mcap::records::MessageHeader {
                    channel_id: ids[p.topic],
                    sequence: p.seq,
                    log_time: p.log_ns,
                    publish_time: p.stamp_ns,
                };
                w.write_to_known_channel(&header, &p.data)
                    .map_err(mcap_error(path))?;
            }
            Sink::Bag(w, ids) => w
                .write(ids[p.topic], Stamp::from_ns(p.log_ns), &p.data)
                .map_err(io_error(path))?,
        }
        Ok(())
    }

    fn finish(self, path: &Path) -> Result<(), SynthError> {
        match self {
            Sink::Mcap(mut w, _) => {
                w.finish().map_err(mcap_error(path))?;
            }
            Sink::Bag(w, _) => {
                w.finish().map_err(io_error(path))?;
            }
        }
        Ok(())
    }
}

fn camera_type(cfg: &SynthConfig) -> &'static str {
    match cfg.image {
        ImageMode::Raw => "sensor_msgs/Image",
        ImageMode::Jpeg => "sensor_msgs/CompressedImage",
    }
}

/// Turns simulation samples into timed messages and hands them to the sink in arrival order.
struct Recorder {
    enc: Encoding,
    start_ns: u64,
    seconds: f64,
    schedules: Vec<Schedule>,
    rng: ChaCha8Rng,
    queue: BinaryHeap<Reverse<Pending>>,
    /// Tie-break among equal arrival times: the order messages were made in.
    order: u64,
    messages: u64,
}

impl Recorder {
    /// Makes every message due by the sample's time; camera frames go to `frames` for
    /// rendering, the rest to the queue.
    fn sample(&mut self, s: &sim::Sample, frames: &mut Vec<(Pending, render::Pose)>) {
        let enc = self.enc;
        for (ti, kind) in KINDS.iter().enumerate() {
            while self.schedules[ti].next <= s.t && self.schedules[ti].next < self.seconds {
                let sc = &self.schedules[ti];
                let stamp_ns = self.start_ns + (sc.next * 1e9).round() as u64;
                let stamp = Stamp::from_ns(stamp_ns);
                let seq = sc.seq;
                let (lo, hi) = sc.latency;
                let latency = lo + (hi - lo) * self.rng.gen::<f64>().powi(2);
                let data = match kind {
                    Kind::Imu => encode(enc, |w| w.imu(seq, stamp, s)),
                    Kind::Odom => encode(enc, |w| w.odom(seq, stamp, s)),
                    Kind::Cmd => encode(enc, |w| w.cmd(seq, stamp, s)),
                    Kind::Controls => encode(enc, |w| w.controls(seq, stamp, s)),
                    Kind::Shocks => encode(enc, |w| w.four(seq, stamp, &s.shocks)),
                    Kind::Wheels => encode(enc, |w| w.four(seq, stamp, &s.rpm)),
                    Kind::Camera => Vec::new(),
                };
                let p = Pending {
                    log_ns: stamp_ns + (latency * 1e9) as u64,
                    order: self.order,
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
                    self.queue.push(Reverse(p));
                }
                self.order += 1;
                self.schedules[ti].seq += 1;
                self.schedules[ti].advance(&mut self.rng);
            }
        }
    }

    /// Renders and encodes camera frames in parallel, then queues them.
    fn render(
        &mut self,
        frames: Vec<(Pending, render::Pose)>,
        map: &terrain::TerrainMap,
        cfg: &SynthConfig,
    ) -> Result<(), SynthError> {
        let enc = self.enc;
        let raw = cfg.image == ImageMode::Raw;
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
            self.queue.push(Reverse(p?));
        }
        Ok(())
    }

    /// Writes queued messages that arrive by `horizon` (all of them with `None`).
    fn drain(
        &mut self,
        sink: &mut Sink,
        path: &Path,
        horizon: Option<u64>,
    ) -> Result<(), SynthError> {
        while self
            .queue
            .peek()
            .is_some_and(|p| horizon.is_none_or(|h| p.0.log_ns <= h))
        {
            if let Some(Reverse(p)) = self.queue.pop() {
                sink.write(path, p)?;
                self.messages += 1;
            }
        }
        Ok(())
    }
}
