//! `mcrl ingest`: drive logs → synchronised frames and triplets in the store, once over the
//! given files, or for as long as it runs over a watched folder or bucket ([`watch`]).

mod watch;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context};
use clap::Args;
use mcrl_ingest::{
    IngestOptions, LogStatus, Shard, SkipCheck, SplitRule, SyncMode, SyncParams, WindowCount,
};
use mcrl_schemas::TopicMap;
use mcrl_store::Store;

/// Ingest MCAP files and ROS 1 bags into the store.
///
/// Every log is read as a stream; each of the 27 channels is resampled to a 400 Hz grid
/// (zero-order hold for commands, linear for sensors, normalised lerp for the orientation),
/// averaged to 40 Hz frames, and cut into 6 s windows every 2 s, each paired with the first
/// camera frame of the window (its lower half, 448×112 JPEG). Logs are published atomically:
/// frames, then triplets, then their catalog row. An unchanged log is skipped: one with the
/// size and modification time recorded in the catalog without being read, otherwise one with
/// the same content hash (BLAKE3); --force redoes it, --rehash always compares hashes.
/// Before a skip, the log's published files are checked against the sizes the catalog
/// recorded (and against their BLAKE3 too whenever the source was hashed): a damaged log is
/// re-ingested, with a warning that names the damaged file. `mcrl verify` checks everything.
///
/// Examples:
///
///   mcrl ingest logs/ --store store/
///
///   mcrl ingest bags/*.bag --store store/ --split-file train.csv --split-file test.csv
///
///   mcrl ingest logs/ --store store/ --shard $JOB_COMPLETION_INDEX/8 --json > summary.json
///
///   mcrl ingest --watch incoming/ --store store/ --embed-with m1
///
///   mcrl ingest --watch s3://fleet/incoming --store s3://fleet/store --embed-with m1
///
///   mcrl ingest bags/ --store table1/ --protocol table1     # the paper's Table 1 as the authors ran it
///
/// The exit code is 1 when any log failed; the other logs still land.
///
/// With --watch the ingest keeps running: complete logs that appear in the folder or bucket
/// (an MCAP once its footer is written, a bag once its size stops changing, an object once it
/// exists) are ingested once each, restarts included (the catalog is the state), and with
/// --embed-with their triplets are embedded right after they land. SIGTERM or Ctrl-C stops it
/// after the logs in progress.
#[derive(Args)]
#[command(verbatim_doc_comment)]
pub struct IngestArgs {
    /// Log files (.mcap, .bag) or folders to walk for them.
    #[arg(required_unless_present = "watch", conflicts_with = "watch")]
    inputs: Vec<PathBuf>,
    /// Keep watching this folder or s3://bucket/prefix for new logs (see above).
    #[arg(long, value_name = "DIR|s3://bucket/prefix")]
    watch: Option<String>,
    /// Seconds between two looks at the watched folder or bucket.
    #[arg(long, default_value_t = watch::WatchOptions::DEFAULT_POLL_S, requires = "watch")]
    poll_s: f64,
    /// Seconds a bag's size must stay the same before it is taken as complete.
    #[arg(long, default_value_t = watch::WatchOptions::DEFAULT_SETTLE_S, requires = "watch")]
    settle_s: f64,
    /// Embed each new log's triplets with this model right after it lands (runs `mcrl embed`,
    /// which needs libtorch).
    #[arg(long, value_name = "MODEL_ID", requires = "watch")]
    embed_with: Option<String>,
    /// Device for --embed-with: auto, cpu, cuda or cuda:N.
    #[arg(long, default_value = "auto", requires = "embed_with")]
    embed_device: String,
    /// Store root: a local folder, a file:// URL or s3://bucket/prefix (credentials and
    /// endpoint from AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_REGION, AWS_ENDPOINT_URL).
    #[arg(long)]
    store: String,
    /// Local work folder for an s3:// store (default: a cache folder named after the URL).
    #[arg(long)]
    work_dir: Option<PathBuf>,
    /// Topic map TOML replacing the built-in TartanDrive map (see schemas/maps/tartandrive.toml).
    #[arg(long)]
    topics: Option<PathBuf>,
    /// Put every log into this split.
    #[arg(long, conflicts_with = "split_file")]
    split: Option<String>,
    /// TartanDrive partition file (bag names separated by ", "); its file stem names the split.
    /// Repeat for several splits. Logs in no file fall back to the hash split.
    #[arg(long)]
    split_file: Vec<PathBuf>,
    /// Share of logs that the stable hash split sends to `train` (the rest go to `test`).
    #[arg(
        long,
        default_value_t = SplitRule::DEFAULT_TRAIN_PERCENT,
        value_parser = clap::value_parser!(u8).range(0..=100)
    )]
    train_percent: u8,
    /// Redo logs that are already in the catalog with the same content hash.
    #[arg(long)]
    force: bool,
    /// Decide skips by the content hash alone. By default a log whose size and modification
    /// time are those in the catalog is skipped without being read; use this after a tool that
    /// rewrites files and restores their mtime.
    #[arg(long, conflicts_with = "force")]
    rehash: bool,
    /// Drop non-finite, duplicate and out-of-order samples with a warning instead of failing the log.
    #[arg(long)]
    lenient: bool,
    /// Logs ingested in parallel (default: the number of cores).
    #[arg(long, short = 'j')]
    jobs: Option<usize>,
    /// Take only this worker's share of the logs: I/N by a stable hash of the log id.
    #[arg(long)]
    shard: Option<Shard>,
    /// Longest interval between two samples that interpolation may bridge, in seconds.
    #[arg(long, default_value_t = SyncParams::DEFAULT_MAX_GAP_S)]
    max_gap_s: f64,
    /// Window stride in seconds (the paper uses 2 s; the reference code 0.25 s).
    #[arg(long, default_value_t = SyncParams::DEFAULT_STRIDE_S)]
    stride_s: f64,
    /// Pick the camera frame this long after the window start (the reference code uses 4 s).
    #[arg(long, default_value_t = SyncParams::DEFAULT_IMAGE_OFFSET_S)]
    image_offset_s: f64,
    /// average: the paper's 400 Hz interpolation and 40 Hz means (SPEC §3); reference: the
    /// authors' code, every stream aligned onto the IMU stamps by a per-second DTW, then every
    /// 10th row, images as that alignment gives them (SPEC §6), and windows counted as their
    /// `utils/dataset.py` counts them: (frames − 240) // stride a log, the last window that fits
    /// left out. Recorded in the catalog and the Parquet metadata.
    #[arg(long)]
    sync: Option<SyncMode>,
    /// table1: the paper's Table 1 as the authors' code ran it: --sync reference (unless
    /// --sync is given), a 0.25 s stride, the image at 4 s, (frames − 240) // 10 windows a log
    /// as their `utils/dataset.py` counts them (the last window that fits left out, whichever
    /// --sync), and every log in split `table1`, which `mcrl train/eval --protocol table1`
    /// divide like their code (first ¾ / last ¼ of the triplets in sorted log order).
    #[arg(long, conflicts_with_all = ["split", "split_file", "stride_s", "image_offset_s"])]
    protocol: Option<Protocol>,
    /// Stored observation size, WIDTHxHEIGHT.
    #[arg(long, default_value_t = default_image_size())]
    image_size: String,
    /// Print the summary as JSON on stdout (for scripts).
    #[arg(long)]
    json: bool,
    /// No progress bar.
    #[arg(long, short = 'q')]
    quiet: bool,
}

/// Settings of a published evaluation protocol.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Protocol {
    /// Paper Table 1 (cross-modal retrieval on TartanDrive) as the reference code ran it.
    Table1,
}

/// Split, stride (s), image offset (s) and sync of `--protocol table1`.
const TABLE1: (&str, f64, f64, SyncMode) = ("table1", 0.25, 4.0, SyncMode::Reference);

/// The stored observation size of [`SyncParams::default`], as `--image-size` writes it.
fn default_image_size() -> String {
    let params = SyncParams::default();
    format!("{}x{}", params.image_width, params.image_height)
}

fn parse_size(s: &str) -> anyhow::Result<(u32, u32)> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .with_context(|| format!("--image-size takes WIDTHxHEIGHT, got {s:?}"))?;
    let (w, h): (u32, u32) = (w.trim().parse()?, h.trim().parse()?);
    let sides = SyncParams::IMAGE_SIDE_PX;
    if !sides.contains(&w) || !sides.contains(&h) {
        bail!(
            "--image-size {s}: each side must be between {} and {} pixels",
            sides.start(),
            sides.end()
        );
    }
    Ok((w, h))
}

pub fn run(mut args: IngestArgs) -> anyhow::Result<ExitCode> {
    let sync = apply_protocol(&mut args);
    let topic_map = match &args.topics {
        Some(path) => TopicMap::from_file(path)?,
        None => TopicMap::tartandrive(),
    };
    let mut opts = IngestOptions {
        topic_map,
        params: sync_params(&args, sync)?,
        split: split_rule(&args)?,
        force: args.force,
        rehash: args.rehash,
        lenient: args.lenient,
        ..IngestOptions::default()
    };
    let jobs = args.jobs.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    if let Some(source) = &args.watch {
        watch::run(watch_options(&args, source, jobs)?, opts)?;
        return Ok(ExitCode::SUCCESS);
    }
    let target = super::remote::Ingesting::open(&args.store, args.work_dir.as_deref())?;
    opts.published = target.published.clone();
    let store: Store = target.store.clone();
    let files = mcrl_ingest::expand_inputs(&args.inputs).map_err(anyhow::Error::msg)?;
    if files.is_empty() {
        bail!("no .mcap or .bag files found under {:?}", args.inputs);
    }
    let total: u64 = files
        .iter()
        .filter_map(|f| std::fs::metadata(f).ok())
        .map(|m| m.len())
        .sum();
    let bar = super::byte_progress(total, args.quiet || args.json, "ingest");
    let summary =
        mcrl_ingest::ingest_paths(&store, &files, &opts, args.shard, jobs, &|n| bar.inc(n))
            .map_err(anyhow::Error::msg)?;
    bar.finish_and_clear();
    let summary = target.finish(summary);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print_summary(&summary);
    }
    Ok(if summary.failed > 0 {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    })
}

/// Sets what `--protocol` implies and returns the sync to run.
fn apply_protocol(args: &mut IngestArgs) -> SyncMode {
    let Some(Protocol::Table1) = args.protocol else {
        return args.sync.unwrap_or_default();
    };
    let (split, stride_s, image_offset_s, protocol_sync) = TABLE1;
    args.split = Some(split.into());
    args.stride_s = stride_s;
    args.image_offset_s = image_offset_s;
    args.sync.unwrap_or(protocol_sync)
}

/// The split rule of `--split`, `--split-file` and `--train-percent`.
fn split_rule(args: &IngestArgs) -> anyhow::Result<SplitRule> {
    Ok(match (&args.split, args.split_file.is_empty()) {
        (Some(name), _) => {
            mcrl_store::check_name(mcrl_store::NameKind::Split, name)
                .map_err(|e| anyhow::anyhow!("--split: {e}"))?;
            SplitRule::Fixed(name.clone())
        }
        (None, false) => {
            match SplitRule::from_files(&args.split_file).map_err(anyhow::Error::msg)? {
                SplitRule::Files { assignment, .. } => SplitRule::Files {
                    assignment,
                    train_percent: args.train_percent,
                },
                other => other,
            }
        }
        (None, true) => SplitRule::Hash {
            train_percent: args.train_percent,
        },
    })
}

/// The synchronisation settings of the command line, each checked against its limits.
fn sync_params(args: &IngestArgs, sync: SyncMode) -> anyhow::Result<SyncParams> {
    let stride_frames = (args.stride_s * SyncParams::FRAME_HZ).round();
    let strides = SyncParams::STRIDE_FRAMES;
    if !(*strides.start() as f64..=*strides.end() as f64).contains(&stride_frames) {
        bail!(
            "--stride-s {}: must be at least one frame (0.025 s)",
            args.stride_s
        );
    }
    if !(args.max_gap_s > 0.0 && args.max_gap_s.is_finite()) {
        bail!(
            "--max-gap-s {}: must be a positive number of seconds",
            args.max_gap_s
        );
    }
    if !(args.image_offset_s >= 0.0 && args.image_offset_s < SyncParams::WINDOW_S) {
        bail!(
            "--image-offset-s {}: must be within the {} s window",
            args.image_offset_s,
            SyncParams::WINDOW_S
        );
    }
    let (image_width, image_height) = parse_size(&args.image_size)?;
    Ok(SyncParams {
        sync,
        max_gap_s: args.max_gap_s,
        stride_frames: stride_frames as usize,
        image_offset_s: args.image_offset_s,
        image_width,
        image_height,
        // The authors' count of windows goes with their data path (SPEC §8); ours, every window
        // that fits, with the paper's.
        window_count: if args.protocol == Some(Protocol::Table1) || sync == SyncMode::Reference {
            WindowCount::Authors
        } else {
            WindowCount::Fit
        },
        ..SyncParams::default()
    })
}

/// What `--watch` needs besides the ingest options.
fn watch_options(
    args: &IngestArgs,
    source: &str,
    jobs: usize,
) -> anyhow::Result<watch::WatchOptions> {
    let seconds = |flag: &str, v: f64| -> anyhow::Result<std::time::Duration> {
        anyhow::ensure!(
            (0.0..watch::WatchOptions::LONGEST_S).contains(&v),
            "{flag} {v}: must be between 0 and {} seconds",
            watch::WatchOptions::LONGEST_S
        );
        Ok(std::time::Duration::from_secs_f64(v))
    };
    Ok(watch::WatchOptions {
        source: source.to_string(),
        store: args.store.clone(),
        work_dir: args.work_dir.clone(),
        poll: seconds("--poll-s", args.poll_s)?.max(watch::WatchOptions::SHORTEST_POLL),
        settle: seconds("--settle-s", args.settle_s)?,
        embed_with: args.embed_with.clone(),
        embed_device: args.embed_device.clone(),
        jobs,
        shard: args.shard,
        json: args.json,
        quiet: args.quiet,
    })
}

/// One line a log on stderr, then the totals.
fn print_summary(summary: &mcrl_ingest::IngestSummary) {
    for log in &summary.logs {
        match log.status {
            LogStatus::Ingested => eprintln!(
                "ingested {} → split={} ({} frames, {} triplets; dropped {} invalid and {} imageless windows)",
                log.log_id, log.split, log.frames, log.triplets,
                log.dropped_invalid_windows, log.dropped_no_image_windows
            ),
            LogStatus::Skipped => eprintln!(
                "skipped {} (unchanged since its last ingest: {}; --force redoes it)",
                log.log_id,
                match log.skip_check {
                    Some(SkipCheck::SizeAndMtime) => "same size and modification time",
                    _ => "same content hash",
                }
            ),
            LogStatus::Failed => eprintln!(
                "FAILED {}: {}",
                log.log_id,
                log.error.as_deref().unwrap_or("unknown error")
            ),
        }
        if !log.absent_channels.is_empty() {
            eprintln!(
                "  absent (null in frames): {}",
                log.absent_channels.join(" ")
            );
        }
        for w in &log.warnings {
            eprintln!("  warning: {w}");
        }
    }
    eprintln!(
        "{} ingested, {} skipped, {} failed; {:.1} MB in {:.1} s ({:.1} MB/s), {} triplets",
        summary.ingested,
        summary.skipped,
        summary.failed,
        summary.bytes as f64 / 1e6,
        summary.seconds,
        summary.mb_per_s,
        summary.triplets
    );
}
