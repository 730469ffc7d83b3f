//! `mcrl synth`: realistic synthetic TartanDrive-like drive logs for demos and tests.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, ValueEnum};
use mcrl_synth::{Compression, Encoding, Format, ImageMode, SynthConfig};

#[derive(Clone, Copy, ValueEnum)]
enum EncodingArg {
    Ros1,
    Cdr,
}

#[derive(Clone, Copy, ValueEnum)]
enum FormatArg {
    Mcap,
    Bag,
}

#[derive(Clone, Copy, ValueEnum)]
enum ImageArg {
    Raw,
    Jpeg,
}

#[derive(Clone, Copy, ValueEnum)]
enum CompressionArg {
    Zstd,
    Lz4,
    Bz2,
    None,
}

/// Write synthetic drive logs with TartanDrive's topics, types and rates.
///
/// A vehicle follows a kinematic bicycle model over a map of terrain patches (packed dirt,
/// grass, gravel, rocks, mud). Each terrain looks different in the camera and feels different
/// in the IMU, shocks and wheels, scaled by speed and action, so locomotion is predictable from
/// image + action but from neither alone. Deterministic by --seed.
///
///   mcrl synth --out logs/ --logs 8 --seconds 120 --seed 1
///
///   mcrl synth --out bags/ --format bag --compression lz4 --image raw
#[derive(Args)]
#[command(verbatim_doc_comment)]
pub struct SynthArgs {
    /// Output folder (created if needed).
    #[arg(long)]
    out: PathBuf,
    /// Number of logs.
    #[arg(long, default_value_t = 1)]
    logs: usize,
    /// Length of each log in seconds.
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Message encoding in MCAP files (bags are always ros1).
    #[arg(long, value_enum, default_value = "ros1")]
    encoding: EncodingArg,
    #[arg(long, value_enum, default_value = "mcap")]
    format: FormatArg,
    /// Camera as raw bgr8 sensor_msgs/Image or jpeg CompressedImage.
    #[arg(long, value_enum, default_value = "jpeg")]
    image: ImageArg,
    /// Chunk compression (zstd and lz4 for MCAP; bz2 and lz4 for bags).
    #[arg(long, value_enum, default_value = "zstd")]
    compression: CompressionArg,
    /// Camera image width.
    #[arg(long, default_value_t = 512)]
    width: u32,
    /// Camera image height.
    #[arg(long, default_value_t = 272)]
    height: u32,
    /// Camera rate in Hz.
    #[arg(long, default_value_t = 10.0)]
    camera_hz: f64,
    /// Print the written logs as JSON on stdout.
    #[arg(long)]
    json: bool,
}

pub fn run(args: SynthArgs) -> anyhow::Result<ExitCode> {
    let cfg = SynthConfig {
        logs: args.logs,
        seconds: args.seconds,
        seed: args.seed,
        encoding: match args.encoding {
            EncodingArg::Ros1 => Encoding::Ros1,
            EncodingArg::Cdr => Encoding::Cdr,
        },
        format: match args.format {
            FormatArg::Mcap => Format::Mcap,
            FormatArg::Bag => Format::Bag,
        },
        image: match args.image {
            ImageArg::Raw => ImageMode::Raw,
            ImageArg::Jpeg => ImageMode::Jpeg,
        },
        compression: match args.compression {
            CompressionArg::Zstd => Compression::Zstd,
            CompressionArg::Lz4 => Compression::Lz4,
            CompressionArg::Bz2 => Compression::Bz2,
            CompressionArg::None => Compression::None,
        },
        width: args.width,
        height: args.height,
        camera_hz: args.camera_hz,
        ..SynthConfig::default()
    };
    let bar = super::byte_progress(0, args.json, "synth");
    let logs = mcrl_synth::write_logs(&args.out, &cfg, &|n| bar.inc(n))?;
    bar.finish_and_clear();
    if args.json {
        let rows: Vec<_> = logs
            .iter()
            .map(|l| {
                serde_json::json!({
                    "path": l.path, "log_id": l.log_id, "seconds": l.seconds,
                    "messages": l.messages, "bytes": l.bytes,
                })
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        for l in &logs {
            eprintln!(
                "wrote {} ({:.0} s, {} messages, {:.1} MB)",
                l.path.display(),
                l.seconds,
                l.messages,
                l.bytes as f64 / 1e6
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
