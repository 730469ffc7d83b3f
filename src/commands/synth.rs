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
///
/// --orfd DIR instead writes a freespace-segmentation dataset in ORFD's layout (images, exact
/// traversability masks, dense depth, intrinsics; docs/guide/segmentation.md):
///
///   mcrl synth --orfd orfd/ --orfd-images 300
#[derive(Args)]
#[command(verbatim_doc_comment)]
pub struct SynthArgs {
    /// Output folder for the logs (created if needed).
    #[arg(long, required_unless_present = "orfd")]
    out: Option<PathBuf>,
    /// Write an ORFD-layout segmentation dataset into this folder instead of logs.
    #[arg(long, conflicts_with = "out")]
    orfd: Option<PathBuf>,
    /// Images of the ORFD dataset over training, validation and testing.
    #[arg(long, default_value_t = 300)]
    orfd_images: usize,
    /// ORFD image size, WIDTHxHEIGHT.
    #[arg(long, default_value = "640x360")]
    orfd_size: String,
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
    if let Some(dir) = &args.orfd {
        return write_orfd(dir, &args);
    }
    let Some(out) = &args.out else {
        anyhow::bail!("mcrl synth needs --out DIR (logs) or --orfd DIR (a segmentation dataset)");
    };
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
    let logs = mcrl_synth::write_logs(out, &cfg, &|n| bar.inc(n))?;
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

fn write_orfd(dir: &std::path::Path, args: &SynthArgs) -> anyhow::Result<ExitCode> {
    let size = args.orfd_size.to_lowercase();
    let (w, h) = size
        .split_once('x')
        .and_then(|(w, h)| Some((w.parse::<u32>().ok()?, h.parse::<u32>().ok()?)))
        .ok_or_else(|| {
            anyhow::anyhow!(
                "--orfd-size takes WIDTHxHEIGHT (e.g. 640x360), not {}",
                args.orfd_size
            )
        })?;
    let cfg = mcrl_synth::OrfdConfig {
        images: args.orfd_images,
        width: w,
        height: h,
        seed: args.seed,
        ..Default::default()
    };
    let r = mcrl_synth::write_orfd(dir, &cfg)?;
    let summary = serde_json::json!({
        "path": dir, "training": r.images[0], "validation": r.images[1], "testing": r.images[2],
        "sequences": r.sequences, "traversable_fraction": r.traversable_fraction,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        eprintln!(
            "wrote {} in ORFD's layout: {} training, {} validation, {} testing images in {} sequences ({:.0} % of pixels traversable)",
            dir.display(), r.images[0], r.images[1], r.images[2], r.sequences,
            100.0 * r.traversable_fraction
        );
    }
    Ok(ExitCode::SUCCESS)
}
