//! Batch ingest of drive logs: MCAP and ROS 1 bag files are read as streams, their messages
//! decoded from the definitions they carry, every mapped channel resampled to 400 Hz and
//! averaged to 40 Hz, cut into 6 s triplets, and published atomically into the store
//! (SPEC §1–5).
//!
//! - [`source`] reads containers, [`ros`] decodes messages;
//! - `sync` is the resampler ([`Resampler`]; [`dtw_match`] the reference code's alignment),
//!   [`triplets`] the windowing, [`observation`] the images;
//! - [`ingest_log`] runs one log, and [`ingest_paths`] a batch of them in parallel.

mod background;
/// Read floors for `mcrl bench` (how fast the containers can be read at all); the CLI's
/// benchmark uses them, so they are not a test-only fixture.
pub mod bench;
mod error;
mod frames;
mod inspect;
mod pipeline;
mod split;
mod sync;
mod sync_reference;
// Still public: made private they show unused items (`ros::cache::LayoutCache`,
// `set_lookahead`, `solid_jpeg`, …) that are removed in their own change.
pub mod observation;
pub mod ros;
pub mod source;
pub mod triplets;

use std::path::{Path, PathBuf};

use mcrl_store::Store;
use rayon::prelude::*;
use serde::Serialize;

pub use error::IngestError;
pub use inspect::{inspect_file, render_text, FileReport, MapReport, Problem, TopicReport};
pub use pipeline::{
    content_hash, ingest_log, log_id_of, IngestOptions, LogReport, LogStatus, SkipCheck,
};
pub use split::SplitRule;
pub use sync::{Resampler, StreamSpec, SyncMode, SyncParams, WindowCount};
pub use sync_reference::dtw_match;

/// `--shard i/n`: this worker takes the logs whose stable hash of the log id is `i` modulo `n`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub index: u64,
    pub count: u64,
}

impl std::str::FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Shard, String> {
        let bad = || format!("--shard takes I/N with 0 ≤ I < N, e.g. 0/4; got {s:?}");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let index: u64 = i.trim().parse().map_err(|_| bad())?;
        let count: u64 = n.trim().parse().map_err(|_| bad())?;
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

impl Shard {
    pub fn takes(&self, log_id: &str) -> bool {
        split::stable_bucket(log_id, self.count) == self.index
    }
}

/// The JSON summary of a batch.
#[derive(Clone, Debug, Serialize)]
pub struct IngestSummary {
    pub store: String,
    pub logs: Vec<LogReport>,
    pub ingested: usize,
    pub skipped: usize,
    pub failed: usize,
    pub bytes: u64,
    pub seconds: f64,
    pub mb_per_s: f64,
    pub triplets: u64,
    pub frames: u64,
    /// Logs left to other shards.
    pub not_in_shard: usize,
    /// Staging folders of dead earlier runs that were removed.
    pub stale_staging_removed: usize,
}

/// Log files under the inputs: files as given, directories walked for `.mcap` and `.bag`.
pub fn expand_inputs(inputs: &[PathBuf]) -> Result<Vec<PathBuf>, String> {
    let mut files = Vec::new();
    for input in inputs {
        let meta = std::fs::metadata(input)
            .map_err(|e| format!("cannot read input {}: {e}", input.display()))?;
        if meta.is_dir() {
            walk(input, &mut files).map_err(|e| format!("cannot walk {}: {e}", input.display()))?;
        } else {
            files.push(input.clone());
        }
    }
    files.sort();
    files.dedup();
    Ok(files)
}

fn walk(dir: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    let mut entries: Vec<_> = std::fs::read_dir(dir)?.collect::<Result<_, _>>()?;
    entries.sort_by_key(|e| e.path());
    for entry in entries {
        let path = entry.path();
        let name = entry.file_name();
        if name.to_string_lossy().starts_with('.') {
            continue;
        }
        if entry.file_type()?.is_dir() {
            walk(&path, out)?;
        } else if matches!(
            path.extension().and_then(|e| e.to_str()),
            Some("mcap") | Some("bag")
        ) {
            out.push(path);
        }
    }
    Ok(())
}

/// Ingests every file (in parallel over `jobs` threads). `progress` receives byte counts as
/// they are read. Failed logs are reported, never abort the batch.
pub fn ingest_paths(
    store: &Store,
    files: &[PathBuf],
    opts: &IngestOptions,
    shard: Option<Shard>,
    jobs: usize,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<IngestSummary, String> {
    let started = std::time::Instant::now();
    let stale = mcrl_store::clean_stale_staging(store).map_err(|e| e.to_string())?;
    let ids: Vec<(PathBuf, String)> = files
        .iter()
        .map(|p| (p.clone(), pipeline::log_id_of(p)))
        .collect();
    let mut seen = std::collections::HashMap::new();
    for (path, id) in &ids {
        if let Some(other) = seen.insert(id.clone(), path.clone()) {
            return Err(format!(
                "{} and {} would both be log {id}; log ids come from file names and must be unique",
                other.display(),
                path.display()
            ));
        }
    }
    let mine: Vec<&(PathBuf, String)> = ids
        .iter()
        .filter(|(_, id)| shard.is_none_or(|s| s.takes(id)))
        .collect();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(jobs.max(1))
        .build()
        .map_err(|e| format!("cannot start {jobs} worker threads: {e}"))?;
    let logs: Vec<LogReport> = pool.install(|| {
        mine.par_iter()
            .map(|(path, _)| ingest_log(store, path, opts, progress))
            .collect()
    });
    source::release_idle_buffers();
    let count = |s: LogStatus| logs.iter().filter(|l| l.status == s).count();
    let bytes: u64 = logs.iter().map(|l| l.bytes).sum();
    let seconds = started.elapsed().as_secs_f64();
    Ok(IngestSummary {
        store: store.root().display().to_string(),
        ingested: count(LogStatus::Ingested),
        skipped: count(LogStatus::Skipped),
        failed: count(LogStatus::Failed),
        bytes,
        seconds,
        mb_per_s: if seconds > 0.0 {
            bytes as f64 / 1e6 / seconds
        } else {
            0.0
        },
        triplets: logs.iter().map(|l| l.triplets).sum(),
        frames: logs.iter().map(|l| l.frames).sum(),
        not_in_shard: ids.len() - mine.len(),
        stale_staging_removed: stale,
        logs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_partition_the_logs() {
        let shards: Vec<Shard> = (0..3).map(|i| format!("{i}/3").parse().unwrap()).collect();
        for k in 0..50 {
            let id = format!("2021_{k}");
            assert_eq!(shards.iter().filter(|s| s.takes(&id)).count(), 1);
        }
        assert!("3/3".parse::<Shard>().is_err());
        assert!("x".parse::<Shard>().is_err());
    }
}
