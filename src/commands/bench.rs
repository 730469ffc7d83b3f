//! `mcrl bench ingest`: ingest throughput as a ratio over the floor of reading the same files
//! with the `mcap` crate, on one core and on all cores, measured in one run.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use mcrl_ingest::{IngestOptions, LogStatus};
use mcrl_store::Store;

#[derive(Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    what: BenchWhat,
}

#[derive(Subcommand)]
enum BenchWhat {
    Ingest(IngestBench),
}

/// Ingest MB/s and triplets/s over the mcap-crate read floor, at 1 job and at N jobs.
///
///   mcrl bench ingest bench-logs/ --jobs 2
///
/// Each configuration ingests into a fresh temporary store (--force semantics), so the content
/// hash, decode, resampling, image and Parquet work are all counted.
#[derive(Args)]
#[command(verbatim_doc_comment)]
struct IngestBench {
    /// MCAP files or folders.
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// The parallel configuration to compare with one job (default: all cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// Print JSON on stdout.
    #[arg(long)]
    json: bool,
}

pub fn run(args: BenchArgs) -> anyhow::Result<ExitCode> {
    match args.what {
        BenchWhat::Ingest(b) => ingest(b),
    }
}

fn ingest(args: IngestBench) -> anyhow::Result<ExitCode> {
    let files = mcrl_ingest::expand_inputs(&args.inputs).map_err(anyhow::Error::msg)?;
    let files: Vec<PathBuf> = files
        .into_iter()
        .filter(|f| f.extension().is_some_and(|e| e == "mcap"))
        .collect();
    if files.is_empty() {
        bail!("no .mcap files under {:?}", args.inputs);
    }
    let jobs = args.jobs.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    // Warm the page cache so that neither side pays for the disk.
    for f in &files {
        let _ = std::fs::read(f);
    }
    let mut floor_s = 0.0;
    let mut bytes = 0u64;
    let mut messages = 0u64;
    for f in &files {
        let r = mcrl_ingest::bench::mcap_read_floor(f).map_err(anyhow::Error::msg)?;
        floor_s += r.seconds;
        bytes += r.file_bytes;
        messages += r.messages;
    }
    let floor_mb_s = bytes as f64 / 1e6 / floor_s;
    let mut runs = Vec::new();
    for j in [1, jobs] {
        let dir = tempfile::tempdir().context("temp store")?;
        let store = Store::open(dir.path())?;
        let started = Instant::now();
        let summary =
            mcrl_ingest::ingest_paths(&store, &files, &IngestOptions::default(), None, j, &|_| {})
                .map_err(anyhow::Error::msg)?;
        let secs = started.elapsed().as_secs_f64();
        if let Some(failed) = summary.logs.iter().find(|l| l.status == LogStatus::Failed) {
            bail!(
                "benchmark ingest failed: {}",
                failed.error.as_deref().unwrap_or("?")
            );
        }
        runs.push(serde_json::json!({
            "jobs": j,
            "seconds": secs,
            "mb_per_s": bytes as f64 / 1e6 / secs,
            "triplets_per_s": summary.triplets as f64 / secs,
            "triplets": summary.triplets,
            "ratio_over_floor": (bytes as f64 / 1e6 / secs) / floor_mb_s,
        }));
        if j == jobs {
            break;
        }
    }
    let report = serde_json::json!({
        "files": files.len(),
        "bytes": bytes,
        "messages": messages,
        "floor": {"what": "mcap::MessageStream over every message, one core", "seconds": floor_s, "mb_per_s": floor_mb_s},
        "ingest": runs,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "{} files, {:.1} MB, {} messages",
            files.len(),
            bytes as f64 / 1e6,
            messages
        );
        println!("floor (mcap crate, read every message, 1 core): {floor_mb_s:.1} MB/s");
        for r in report["ingest"].as_array().into_iter().flatten() {
            println!(
                "mcrl ingest --jobs {}: {:.1} MB/s, {:.1} triplets/s = {:.2}× the floor",
                r["jobs"],
                r["mb_per_s"].as_f64().unwrap_or(0.0),
                r["triplets_per_s"].as_f64().unwrap_or(0.0),
                r["ratio_over_floor"].as_f64().unwrap_or(0.0)
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
