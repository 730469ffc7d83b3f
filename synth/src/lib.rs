//! mcrl-synth: realistic synthetic TartanDrive-like drive logs.
//!
//! A vehicle ([`Sim`]) drives over a procedural terrain map ([`TerrainMap`]) under a smooth
//! random policy; every TartanDrive topic is sampled from the 400 Hz simulation at its own rate,
//! start offset and timing jitter, encoded as ROS 1 or CDR (`wire`, `messages`) with the message
//! definitions ROS ships (`msgdefs`), and written as MCAP (the `mcap` crate) or as a ROS 1
//! bag v2.0 (`bag`). The camera ([`render()`]) shows the terrain ahead, so locomotion is
//! predictable from image + action together. Output is a pure function of the configuration.

mod bag;
mod log_writer;
mod md5;
mod messages;
mod msgdefs;
mod orfd;
mod render;
mod sim;
mod terrain;
mod wire;

pub use orfd::{traversable, write_orfd, OrfdConfig, OrfdReport};
pub use render::{render, Pose};
pub use sim::Sim;
pub use terrain::{Terrain, TerrainMap};

use rayon::prelude::*;
use std::path::{Path, PathBuf};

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
            log_writer::write(&path, cfg, i, progress)
        })
        .collect()
}

/// Write log number `log_index` of `cfg` to `path` (whatever its name; the log id is its stem).
pub fn write_log(path: &Path, cfg: &SynthConfig, log_index: usize) -> Result<SynthLog, SynthError> {
    validate(cfg)?;
    log_writer::write(path, cfg, log_index, &|_| {})
}
