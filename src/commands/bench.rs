//! `mcrl bench ingest`: ingest throughput as a ratio over the floor of reading the same files
//! with the `mcap` crate (and over two other read-only floors), on one core and on all cores,
//! measured in one run, with the one-core ceiling that reading and the images leave; and
//! `mcrl bench hash`: the content hash and the skip keys from a cold page cache.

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
    Hash(HashBench),
}

/// Reading and hashing logs from a cold page cache: the content hash as its own pass before
/// the decoding read (how ingest worked before) against the hash computed by the decoding read;
/// then a re-ingest of the same, unchanged logs, skipped by their content hash (--rehash)
/// against skipped by size and modification time.
///
///   mcrl bench hash bench-logs/
///
/// Each file's pages are dropped from the page cache (posix_fadvise DONTNEED) before each pass.
/// The re-ingest goes into a temporary store; the mtime check can only apply to files last
/// written at least 2 s before they were ingested.
#[derive(Args)]
#[command(verbatim_doc_comment)]
struct HashBench {
    /// MCAP or bag files or folders.
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Print JSON on stdout.
    #[arg(long)]
    json: bool,
}

/// Ingest MB/s and triplets/s over the mcap-crate read floor, at 1 job and at N jobs.
///
///   mcrl bench ingest bench-logs/ --jobs 2
///
/// Each configuration ingests into a fresh temporary store (--force semantics), so the content
/// hash, decode, resampling, image and Parquet work are all counted.
///
/// It also prints how long the images (the observations) took in the one-job run, and a
/// one-core ceiling: the floor's time over mcrl's own read plus those images. One core must do
/// both, so that is as far as ingest could get were decoding, resampling and writing free.
///
/// Timings on a shared or virtual machine vary from run to run; --rounds 5 runs every floor and
/// every ingest five times, round by round (so that a slow moment hits all of them alike), and
/// reports each one's median.
#[derive(Args)]
#[command(verbatim_doc_comment)]
struct IngestBench {
    /// MCAP files or folders.
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// The parallel configuration to compare with one job (default: all cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// How many times to measure everything; each figure is the median of its rounds.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=100))]
    rounds: u32,
    /// Print JSON on stdout.
    #[arg(long)]
    json: bool,
}

/// The median of a non-empty list of timings (NaN for an empty one).
fn median(values: &[f64]) -> f64 {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    match sorted.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => sorted[n / 2],
        n => (sorted[n / 2 - 1] + sorted[n / 2]) / 2.0,
    }
}

pub fn run(args: BenchArgs) -> anyhow::Result<ExitCode> {
    match args.what {
        BenchWhat::Ingest(b) => ingest(b),
        BenchWhat::Hash(b) => hash(b),
    }
}

/// Drops the file's pages from the page cache; false when the kernel refused.
fn evict(path: &std::path::Path) -> bool {
    use std::os::fd::AsRawFd;
    let Ok(file) = std::fs::File::open(path) else {
        return false;
    };
    // SAFETY: a plain system call on a file descriptor this function owns.
    unsafe { libc::posix_fadvise(file.as_raw_fd(), 0, 0, libc::POSIX_FADV_DONTNEED) == 0 }
}

/// A benchmark that ingested less than every log would time the wrong work.
fn no_failed_log(summary: &mcrl_ingest::IngestSummary) -> anyhow::Result<()> {
    if let Some(failed) = summary.logs.iter().find(|l| l.status == LogStatus::Failed) {
        bail!(
            "benchmark ingest failed: {}",
            failed.error.as_deref().unwrap_or("?")
        );
    }
    Ok(())
}

fn hash(args: HashBench) -> anyhow::Result<ExitCode> {
    let files = mcrl_ingest::expand_inputs(&args.inputs).map_err(anyhow::Error::msg)?;
    let bytes: u64 = files
        .iter()
        .filter_map(|f| std::fs::metadata(f).ok())
        .map(|m| m.len())
        .sum();
    let (two_pass, one_pass, mut evicted) = time_hash_passes(&files)?;
    let (reingest, by_mtime, evicted_again) = time_reingests(&files)?;
    evicted &= evicted_again;
    let report = serde_json::json!({
        "files": files.len(), "bytes": bytes, "page_cache_evicted": evicted,
        "hash_then_read_s": two_pass, "read_with_hash_s": one_pass,
        "saving": 1.0 - one_pass / two_pass,
        "reingest_by_hash_s": reingest[0], "reingest_by_mtime_s": reingest[1],
        "skipped_by_mtime": by_mtime,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "{} files, {:.1} MB, cold page cache{}: hash pass + read {two_pass:.3} s, read with the hash {one_pass:.3} s ({:.2}× faster)",
            files.len(),
            bytes as f64 / 1e6,
            if evicted { "" } else { " (eviction refused: numbers are warm)" },
            two_pass / one_pass
        );
        println!(
            "re-ingest of the unchanged logs, cold: skipped by content hash {:.3} s, by size and mtime {:.4} s ({:.0}× faster; {by_mtime} of {} by mtime)",
            reingest[0],
            reingest[1],
            reingest[0] / reingest[1],
            files.len()
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// A rayon pool of one thread: each timing runs on one core.
fn one_core() -> anyhow::Result<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .context("one worker thread")
}

/// Seconds of a hash pass then a read against one read that hashes on the way, each from a
/// cold page cache; and whether every eviction was granted.
fn time_hash_passes(files: &[PathBuf]) -> anyhow::Result<(f64, f64, bool)> {
    let one_core = one_core()?;
    let (mut two_pass, mut one_pass) = (0.0, 0.0);
    let mut evicted = true;
    for f in files {
        evicted &= evict(f);
        let started = Instant::now();
        one_core
            .install(|| {
                mcrl_ingest::content_hash(f).map_err(|e| e.to_string())?;
                mcrl_ingest::bench::source_floor(f)
            })
            .map_err(anyhow::Error::msg)?;
        two_pass += started.elapsed().as_secs_f64();
        evicted &= evict(f);
        let started = Instant::now();
        one_core
            .install(|| mcrl_ingest::bench::source_floor(f))
            .map_err(anyhow::Error::msg)?;
        one_pass += started.elapsed().as_secs_f64();
    }
    Ok((two_pass, one_pass, evicted))
}

/// Seconds of a cold re-ingest of unchanged logs skipped by content hash, then by size and
/// mtime; how many the second skipped by mtime; and whether every eviction was granted.
fn time_reingests(files: &[PathBuf]) -> anyhow::Result<([f64; 2], usize, bool)> {
    let dir = tempfile::tempdir().context("temp store")?;
    let store = Store::open(dir.path())?;
    let ingest = |rehash: bool| -> anyhow::Result<(f64, mcrl_ingest::IngestSummary)> {
        let opts = IngestOptions {
            rehash,
            ..IngestOptions::default()
        };
        let started = Instant::now();
        let summary = mcrl_ingest::ingest_paths(&store, files, &opts, None, 1, &|_| {})
            .map_err(anyhow::Error::msg)?;
        no_failed_log(&summary)?;
        Ok((started.elapsed().as_secs_f64(), summary))
    };
    ingest(false)?;
    let mut reingest = [0.0; 2];
    let mut by_mtime = 0;
    let mut evicted = true;
    for (slot, rehash) in [(0, true), (1, false)] {
        for f in files {
            evicted &= evict(f);
        }
        let (seconds, summary) = ingest(rehash)?;
        if summary.skipped != files.len() {
            bail!(
                "the re-ingest redid {} of {} unchanged logs",
                files.len() - summary.skipped,
                files.len()
            );
        }
        reingest[slot] = seconds;
        if !rehash {
            by_mtime = summary
                .logs
                .iter()
                .filter(|l| l.skip_check == Some(mcrl_ingest::SkipCheck::SizeAndMtime))
                .count();
        }
    }
    Ok((reingest, by_mtime, evicted))
}

/// Reads every message of a file on one core.
type Floor = fn(&std::path::Path) -> Result<mcrl_ingest::bench::ReadFloor, String>;

/// The readers that ingest is measured against: key, what it is, the reader. The first is the
/// floor of the ratios.
const FLOORS: [(&str, &str, Floor); 3] = [
    (
        "mcap_stream",
        "mcap::MessageStream over the file read into memory",
        mcrl_ingest::bench::mcap_read_floor,
    ),
    (
        "mcap_linear",
        "mcap::sans_io::LinearReader, streaming, the crate decompressing serially",
        mcrl_ingest::bench::mcap_linear_floor,
    ),
    (
        "mcrl_reader",
        "mcrl's reader (what ingest uses): LinearReader, chunks on the pool, BLAKE3 on the way",
        mcrl_ingest::bench::source_floor,
    ),
];

/// Every round's timings of `mcrl bench ingest`.
struct IngestTimings {
    /// Jobs of each ingest configuration.
    configurations: Vec<usize>,
    /// Per floor of [`FLOORS`], per round.
    floor_seconds: Vec<Vec<f64>>,
    /// Per configuration, per round.
    ingest_seconds: Vec<Vec<f64>>,
    observation_seconds: Vec<Vec<f64>>,
    triplets: Vec<u64>,
    bytes: u64,
    messages: u64,
}

impl IngestTimings {
    fn new(configurations: Vec<usize>) -> IngestTimings {
        let n = configurations.len();
        IngestTimings {
            configurations,
            floor_seconds: vec![Vec::new(); FLOORS.len()],
            ingest_seconds: vec![Vec::new(); n],
            observation_seconds: vec![Vec::new(); n],
            triplets: vec![0; n],
            bytes: 0,
            messages: 0,
        }
    }

    /// One round of every floor, each on one core; they must agree on the messages.
    fn time_floors(&mut self, files: &[PathBuf], pool: &rayon::ThreadPool) -> anyhow::Result<()> {
        for (index, (key, what, floor)) in FLOORS.iter().enumerate() {
            let mut seconds = 0.0;
            let (mut b, mut m) = (0u64, 0u64);
            for f in files {
                let r = pool.install(|| floor(f)).map_err(anyhow::Error::msg)?;
                seconds += r.seconds;
                b += std::fs::metadata(f)
                    .map(|m| m.len())
                    .unwrap_or(r.file_bytes);
                m += r.messages;
            }
            if *key == "mcap_stream" {
                (self.bytes, self.messages) = (b, m);
            } else if m != self.messages {
                bail!("{what} read {m} messages, the mcap crate {}", self.messages);
            }
            self.floor_seconds[index].push(seconds);
        }
        Ok(())
    }

    /// One round of every ingest configuration, each into a fresh store.
    fn time_ingests(&mut self, files: &[PathBuf]) -> anyhow::Result<()> {
        for (index, &j) in self.configurations.iter().enumerate() {
            let dir = tempfile::tempdir().context("temp store")?;
            let store = Store::open(dir.path())?;
            let started = Instant::now();
            let summary = mcrl_ingest::ingest_paths(
                &store,
                files,
                &IngestOptions::default(),
                None,
                j,
                &|_| {},
            )
            .map_err(anyhow::Error::msg)?;
            self.ingest_seconds[index].push(started.elapsed().as_secs_f64());
            no_failed_log(&summary)?;
            self.observation_seconds[index]
                .push(summary.logs.iter().map(|l| l.observation_seconds).sum());
            self.triplets[index] = summary.triplets;
        }
        Ok(())
    }

    /// The report of `--json`: medians over the rounds, and the ratios against the floor.
    fn report(&self, rounds: u32, files: usize) -> serde_json::Value {
        let (bytes, messages) = (self.bytes, self.messages);
        let floor_rows: Vec<serde_json::Value> = FLOORS
            .iter()
            .zip(&self.floor_seconds)
            .map(|((key, what, _), rounds)| {
                let seconds = median(rounds);
                serde_json::json!({
                    "reader": key, "what": what, "seconds": seconds,
                    "mb_per_s": bytes as f64 / 1e6 / seconds, "messages_per_s": messages as f64 / seconds,
                })
            })
            .collect();
        let floor_s = median(&self.floor_seconds[0]);
        let reader_s = median(&self.floor_seconds[2]);
        let runs: Vec<serde_json::Value> = self
            .configurations
            .iter()
            .enumerate()
            .map(|(index, &j)| {
                let secs = median(&self.ingest_seconds[index]);
                serde_json::json!({
                    "jobs": j,
                    "seconds": secs,
                    "observation_seconds": median(&self.observation_seconds[index]),
                    "mb_per_s": bytes as f64 / 1e6 / secs,
                    "messages_per_s": messages as f64 / secs,
                    "triplets_per_s": self.triplets[index] as f64 / secs,
                    "triplets": self.triplets[index],
                    "ratio_over_floor": floor_s / secs,
                })
            })
            .collect();
        let speedup = match runs.as_slice() {
            [one, many] => {
                one["seconds"].as_f64().unwrap_or(0.0) / many["seconds"].as_f64().unwrap_or(1.0)
            }
            _ => 1.0,
        };
        // At one core, ingest reads every message and makes every observation whatever else it
        // does, so the floor over the sum of those two is the most it could reach: the part of
        // the gap to the floor that decoding, resampling and writing could still close.
        let observation_s = runs[0]["observation_seconds"].as_f64().unwrap_or(0.0);
        serde_json::json!({
            "rounds": rounds,
            "files": files,
            "bytes": bytes,
            "messages": messages,
            "floor": {"what": "mcap::MessageStream over every message, one core", "seconds": floor_s, "mb_per_s": bytes as f64 / 1e6 / floor_s},
            "floors": floor_rows,
            "ingest": runs,
            "jobs_speedup": speedup,
            "one_core_ceiling": {
                "what": "the mcap floor over mcrl's read plus the observations of the --jobs 1 run",
                "read_seconds": reader_s,
                "observation_seconds": observation_s,
                "ratio_over_floor": floor_s / (reader_s + observation_s),
            },
        })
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
    let pool = one_core()?;
    let configurations: Vec<usize> = if jobs == 1 { vec![1] } else { vec![1, jobs] };
    let mut timings = IngestTimings::new(configurations);
    for _ in 0..args.rounds {
        timings.time_floors(&files, &pool)?;
        timings.time_ingests(&files)?;
    }
    let report = timings.report(args.rounds, files.len());
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_ingest_report(&report, jobs);
    }
    Ok(ExitCode::SUCCESS)
}

/// The human form of [`IngestTimings::report`].
fn print_ingest_report(report: &serde_json::Value, jobs: usize) {
    let number = |v: &serde_json::Value| v.as_f64().unwrap_or(0.0);
    let rounds = report["rounds"].as_u64().unwrap_or(1);
    let floor_s = number(&report["floor"]["seconds"]);
    println!(
        "{} files, {:.1} MB, {} messages{}",
        report["files"],
        number(&report["bytes"]) / 1e6,
        report["messages"],
        if rounds > 1 {
            format!("; each figure the median of {rounds} rounds")
        } else {
            String::new()
        }
    );
    for r in report["floors"].as_array().into_iter().flatten() {
        println!(
            "floor, 1 core, {}: {:.1} MB/s, {:.0} msgs/s = {:.2}× the mcap crate's",
            r["what"].as_str().unwrap_or("?"),
            number(&r["mb_per_s"]),
            number(&r["messages_per_s"]),
            floor_s / r["seconds"].as_f64().unwrap_or(f64::NAN)
        );
    }
    for r in report["ingest"].as_array().into_iter().flatten() {
        println!(
            "mcrl ingest --jobs {}: {:.1} MB/s, {:.0} msgs/s, {:.1} triplets/s = {:.2}× the mcap floor",
            r["jobs"],
            number(&r["mb_per_s"]),
            number(&r["messages_per_s"]),
            number(&r["triplets_per_s"]),
            number(&r["ratio_over_floor"])
        );
    }
    let one = &report["ingest"][0];
    let triplets = one["triplets"].as_u64().unwrap_or(0);
    let ceiling = &report["one_core_ceiling"];
    let observation_s = number(&ceiling["observation_seconds"]);
    println!(
        "  of which, at --jobs 1, the {triplets} observations (JPEG decode, crop, resize, encode): \
         {observation_s:.3} s, {:.2} ms each, {:.0} % of the run",
        observation_s * 1e3 / triplets.max(1) as f64,
        100.0 * observation_s / one["seconds"].as_f64().unwrap_or(f64::NAN),
    );
    println!(
        "  ceiling at --jobs 1: the floor over mcrl's read ({:.3} s) plus the observations \
         = {:.2}× the mcap floor, were decoding, resampling and writing free",
        number(&ceiling["read_seconds"]),
        number(&ceiling["ratio_over_floor"])
    );
    if let Some(speedup) = report["ingest"]
        .as_array()
        .filter(|runs| runs.len() == 2)
        .map(|_| number(&report["jobs_speedup"]))
    {
        println!("--jobs {jobs} over --jobs 1: {speedup:.2}×");
    }
}

#[cfg(test)]
mod tests {
    use super::median;

    #[test]
    fn the_median_is_the_middle_timing_or_the_mean_of_the_two_middle_ones() {
        assert_eq!(median(&[0.3, 0.1, 0.2]), 0.2);
        assert_eq!(median(&[0.4, 0.1, 0.3, 0.2]), 0.25);
        assert_eq!(median(&[7.0]), 7.0);
        assert!(median(&[]).is_nan());
    }
}
