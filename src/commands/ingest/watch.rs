//! `mcrl ingest --watch DIR|s3://bucket/prefix`: a long-running ingest that picks up logs as
//! they arrive and, with `--embed-with M`, embeds each new log's triplets right after it lands.
//!
//! - Only complete files are taken: an MCAP once it ends with its closing magic (written last,
//!   after the footer), a bag once its size and modification time have not changed for
//!   `--settle-s`, an object in a bucket as soon as it is listed (an S3 put is atomic).
//! - Each file is ingested once: a file is done when the catalog has its log from the same
//!   source with the same size, ingested after the file last changed (so a restart re-ingests
//!   nothing and hashes nothing), and a file that changes is offered to the ingest again (which
//!   skips it when its content hash is unchanged). A file that fails is reported once and not
//!   retried until it changes; failures are remembered in `<store>/_watch/failures.json`, so a
//!   restart does not report them again.
//! - SIGTERM or Ctrl-C lets the logs being ingested finish (and the embed of those that
//!   landed), then stops; a log is published atomically, so a harder kill leaves nothing half
//!   published either, and the next run redoes it.
//! - The embed step runs as a child process, `<this executable> embed --log-id …`: `mcrl embed`
//!   is the one place that loads libtorch and the model (after the binary split, `mcrl embed`
//!   hands over to the torch-enabled binary the same way), so the watcher itself never links
//!   or loads libtorch and a crash in the embed step cannot take the watcher down. Logs whose
//!   embed failed are retried at the next log or after a pause.
//!
//! With `--json`, every event is one JSON object per line on stdout (`watching`, `ingesting`,
//! `ingested`,
//! `skipped`, `failed`, `waiting`, `embedded`, `embed_failed`, `round`, `caught_up`,
//! `stopped`), with timings and the wall-clock time `t` (Unix seconds), for scripts and the
//! freshness benchmark.

use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime};

use anyhow::Context;
use mcrl_ingest::{IngestOptions, LogStatus, Shard};
use mcrl_store::{Remote, StoreUrl};
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::commands::remote::Ingesting;

/// The closing magic of an MCAP file (the MCAP specification): the last 8 bytes once the
/// writer has finished the footer.
const MCAP_MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// How long a failed embed waits before it is tried again when no new log lands.
const EMBED_RETRY: Duration = Duration::from_secs(30);

/// Set by SIGTERM / Ctrl-C.
static STOP: AtomicBool = AtomicBool::new(false);

/// Everything `--watch` needs besides the ingest options.
pub struct WatchOptions {
    pub source: String,
    pub store: String,
    pub work_dir: Option<PathBuf>,
    pub poll: Duration,
    pub settle: Duration,
    pub embed_with: Option<String>,
    pub embed_device: String,
    pub jobs: usize,
    pub shard: Option<Shard>,
    pub json: bool,
    pub quiet: bool,
}

impl WatchOptions {
    /// Seconds between two looks at the source unless told otherwise.
    pub const DEFAULT_POLL_S: f64 = 2.0;
    /// Seconds a bag's size must stay the same unless told otherwise.
    pub const DEFAULT_SETTLE_S: f64 = 5.0;
    /// The longest poll or settle time, in seconds (a day).
    pub const LONGEST_S: f64 = 86_400.0;
    /// The shortest poll: a busier loop would only spend the CPU that ingest needs.
    pub const SHORTEST_POLL: Duration = Duration::from_millis(50);
}

/// What identifies one version of a file: its size and modification time (local) or ETag.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
struct Version {
    len: u64,
    tag: String,
}

/// A log file offered by the source.
struct Candidate {
    /// The path or URL, as reported and remembered.
    key: String,
    /// The file name (its stem is the log id).
    name: String,
    version: Version,
    /// Local sources: the file; bucket sources: the object to download.
    local: Option<PathBuf>,
    object: Option<mcrl_store::ObjectMeta>,
    modified: Option<SystemTime>,
}

enum Source {
    Folder(PathBuf),
    Bucket(Remote),
}

/// A failed file, remembered until it changes.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct Failure {
    version: Version,
    error: String,
}

struct Watcher {
    opts: WatchOptions,
    ingest: IngestOptions,
    target: Ingesting,
    source: Source,
    runtime: tokio::runtime::Runtime,
    /// Files handled (ingested, skipped, failed or left to another shard), by key.
    done: HashMap<String, Version>,
    /// Bags waiting for their size to settle: the version first seen and when.
    settling: HashMap<String, (Version, Instant)>,
    /// Files already reported as waiting (reported once).
    waiting: HashSet<String>,
    failures: BTreeMap<String, Failure>,
    failures_file: PathBuf,
    /// Logs that landed and are not embedded yet.
    to_embed: BTreeSet<String>,
    embed_failed_at: Option<Instant>,
    /// Whether `caught_up` was reported (after the first round with nothing new).
    caught_up: bool,
    ingested: usize,
    failed: usize,
    embedded: usize,
}

fn version_tag(modified: Option<SystemTime>) -> String {
    modified
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map(|d| d.as_nanos().to_string())
        .unwrap_or_default()
}

fn is_log_name(name: &str) -> bool {
    !name.starts_with('.')
        && matches!(
            Path::new(name).extension().and_then(|e| e.to_str()),
            Some("mcap") | Some("bag")
        )
}

/// Whether `path` ends with the MCAP closing magic (and is longer than the two magics).
fn has_mcap_end(path: &Path) -> bool {
    use std::io::{Read, Seek, SeekFrom};
    let Ok(mut f) = std::fs::File::open(path) else {
        return false;
    };
    let Ok(len) = f.metadata().map(|m| m.len()) else {
        return false;
    };
    if len < 16 || f.seek(SeekFrom::Start(len - 8)).is_err() {
        return false;
    }
    let mut tail = [0u8; 8];
    f.read_exact(&mut tail).is_ok() && &tail == MCAP_MAGIC
}

/// Installs the SIGTERM and Ctrl-C handler (a thread that waits for either).
fn install_stop_handler() -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    std::thread::Builder::new()
        .name("mcrl-watch-signals".into())
        .spawn(move || {
            rt.block_on(async {
                let mut term =
                    tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = async {
                        match term.as_mut() {
                            Some(t) => { t.recv().await; }
                            None => std::future::pending::<()>().await,
                        }
                    } => {}
                }
            });
            STOP.store(true, Ordering::SeqCst);
            eprintln!("mcrl ingest --watch: stopping once the logs in progress have landed");
        })?;
    Ok(())
}

fn stopping() -> bool {
    STOP.load(Ordering::SeqCst)
}

/// Runs the watcher until SIGTERM / Ctrl-C.
pub fn run(opts: WatchOptions, ingest: IngestOptions) -> anyhow::Result<()> {
    install_stop_handler()?;
    let mut w = Watcher::open(opts, ingest)?;
    w.announce();
    // Logs that landed in an earlier run but were not embedded (it was stopped in between).
    if w.opts.embed_with.is_some() && !w.target.store.catalog()?.is_empty() {
        w.embed(None)?;
    }
    while !stopping() {
        let started = Instant::now();
        if let Err(e) = w.round() {
            w.say(
                json!({"event": "error", "error": format!("{e:#}")}),
                &format!("watch round failed (retrying at the next poll): {e:#}"),
            );
        }
        let wait = w.opts.poll.saturating_sub(started.elapsed());
        let until = Instant::now() + wait;
        while !stopping() && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(50).min(wait));
        }
    }
    w.say(
        json!({"event": "stopped", "ingested": w.ingested, "failed": w.failed, "embedded": w.embedded}),
        &format!(
            "stopped: {} logs ingested, {} failed, {} embedded",
            w.ingested, w.failed, w.embedded
        ),
    );
    Ok(())
}

impl Watcher {
    /// Opens the store and the source; failures of an earlier run are remembered.
    fn open(opts: WatchOptions, mut ingest: IngestOptions) -> anyhow::Result<Watcher> {
        let target = Ingesting::open(&opts.store, opts.work_dir.as_deref())?;
        ingest.published = target.published.clone();
        let source = match StoreUrl::parse(&opts.source)? {
            StoreUrl::Local(dir) => {
                anyhow::ensure!(
                    dir.is_dir(),
                    "--watch {}: not a folder (give a folder or s3://bucket/prefix)",
                    dir.display()
                );
                Source::Folder(dir)
            }
            remote => Source::Bucket(Remote::from_url(&remote)?),
        };
        let failures_file = target.store.watch_dir().join("failures.json");
        let failures: BTreeMap<String, Failure> = std::fs::read(&failures_file)
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or_default();
        Ok(Watcher {
            runtime: tokio::runtime::Runtime::new()?,
            opts,
            ingest,
            target,
            source,
            done: HashMap::new(),
            settling: HashMap::new(),
            waiting: HashSet::new(),
            failures,
            failures_file,
            to_embed: BTreeSet::new(),
            embed_failed_at: None,
            caught_up: false,
            ingested: 0,
            failed: 0,
            embedded: 0,
        })
    }

    /// Says what is watched, and how many files stay skipped from an earlier run.
    fn announce(&self) {
        self.say(
            json!({"event": "watching", "source": self.opts.source, "store": self.opts.store}),
            &format!(
                "watching {} for new logs (every {:.1} s); ingesting into {}{}",
                self.opts.source,
                self.opts.poll.as_secs_f64(),
                self.opts.store,
                self.opts
                    .embed_with
                    .as_ref()
                    .map(|m| format!(", embedding with {m}"))
                    .unwrap_or_default()
            ),
        );
        if !self.failures.is_empty() {
            let n = self.failures.len();
            self.say(
                json!({"event": "known_failures", "files": n}),
                &format!(
                    "{n} file(s) failed in an earlier run and stay skipped until they change (see {})",
                    self.failures_file.display()
                ),
            );
        }
    }
}

impl Watcher {
    /// Reports an event: a JSON line on stdout with `--json`, a sentence on stderr otherwise.
    fn say(&self, mut event: serde_json::Value, text: &str) {
        if self.opts.json {
            // Wall-clock time of the event (Unix seconds), to line events up with outside ones.
            let t = SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs_f64())
                .unwrap_or(0.0);
            if let Some(o) = event.as_object_mut() {
                o.insert("t".into(), json!(t));
            }
            let mut out = std::io::stdout().lock();
            let _ = writeln!(out, "{event}");
            let _ = out.flush();
        } else if !self.opts.quiet {
            eprintln!("{text}");
        }
    }

    /// The log files the source offers now, sorted by key.
    fn list(&self) -> anyhow::Result<Vec<Candidate>> {
        match &self.source {
            Source::Folder(dir) => {
                let files = mcrl_ingest::expand_inputs(std::slice::from_ref(dir))
                    .map_err(anyhow::Error::msg)?;
                let mut out = Vec::new();
                for path in files {
                    let Ok(md) = std::fs::metadata(&path) else {
                        continue; // gone since the listing
                    };
                    let name = path
                        .file_name()
                        .map(|n| n.to_string_lossy().to_string())
                        .unwrap_or_default();
                    if !is_log_name(&name) {
                        continue;
                    }
                    let modified = md.modified().ok();
                    out.push(Candidate {
                        key: path.display().to_string(),
                        name,
                        version: Version {
                            len: md.len(),
                            tag: version_tag(modified),
                        },
                        local: Some(path),
                        object: None,
                        modified,
                    });
                }
                Ok(out)
            }
            Source::Bucket(remote) => {
                let listed = self.runtime.block_on(remote.list(""))?;
                let mut out = Vec::new();
                for (rel, meta) in listed {
                    let name = rel.rsplit('/').next().unwrap_or(&rel).to_string();
                    if !is_log_name(&name) || rel.split('/').any(|p| p.starts_with(['.', '_'])) {
                        continue;
                    }
                    out.push(Candidate {
                        key: format!("{}/{rel}", remote.url()),
                        name,
                        version: Version {
                            len: meta.size,
                            tag: meta.e_tag.clone().unwrap_or_default(),
                        },
                        local: None,
                        modified: None,
                        object: Some(meta),
                    });
                }
                Ok(out)
            }
        }
    }

    /// Whether the catalog already has this file's log from the same source, unchanged since.
    fn in_catalog(&self, c: &Candidate) -> anyhow::Result<bool> {
        let log_id = mcrl_ingest::log_id_of(Path::new(&c.name));
        let Some(entry) = self.target.store.catalog_entry(&log_id)? else {
            return Ok(false);
        };
        if entry.size_bytes as u64 != c.version.len {
            return Ok(false);
        }
        Ok(match &c.local {
            Some(path) => {
                let same_file = path
                    .canonicalize()
                    .is_ok_and(|p| p.display().to_string() == entry.source_path);
                let changed_after = c
                    .modified
                    .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                    .is_none_or(|d| d.as_nanos() as i64 > entry.ingested_at_ns);
                same_file && !changed_after
            }
            // A bucket's object is downloaded under its own name before it is ingested.
            None => Path::new(&entry.source_path)
                .file_name()
                .is_some_and(|n| n.to_string_lossy() == c.name),
        })
    }

    /// Whether a file is complete; the reason to wait when not.
    fn ready(&mut self, c: &Candidate) -> Result<(), &'static str> {
        let Some(path) = &c.local else {
            return Ok(()); // an object that exists is complete
        };
        if c.name.ends_with(".mcap") {
            return if has_mcap_end(path) {
                Ok(())
            } else {
                Err("no MCAP footer yet")
            };
        }
        match self.settling.get(&c.key) {
            Some((seen, since)) if *seen == c.version => {
                if since.elapsed() >= self.opts.settle {
                    Ok(())
                } else {
                    Err("its size is settling")
                }
            }
            _ => {
                self.settling
                    .insert(c.key.clone(), (c.version.clone(), Instant::now()));
                if self.opts.settle.is_zero() {
                    Ok(())
                } else {
                    Err("its size is settling")
                }
            }
        }
    }

    fn save_failures(&self) {
        let write = || -> std::io::Result<()> {
            if let Some(dir) = self.failures_file.parent() {
                std::fs::create_dir_all(dir)?;
            }
            let tmp = self.failures_file.with_extension("json.tmp");
            std::fs::write(&tmp, serde_json::to_vec_pretty(&self.failures)?)?;
            std::fs::rename(&tmp, &self.failures_file)
        };
        if let Err(e) = write() {
            tracing::warn!(
                "cannot remember failures in {}: {e}",
                self.failures_file.display()
            );
        }
    }

    /// One poll: list, ingest what is complete and new, embed what landed.
    fn round(&mut self) -> anyhow::Result<()> {
        let t_list = Instant::now();
        let ready = self.ready_candidates()?;
        let list_s = t_list.elapsed().as_secs_f64();
        let retry_embed = !self.to_embed.is_empty()
            && self
                .embed_failed_at
                .is_none_or(|t| t.elapsed() >= EMBED_RETRY);
        if ready.is_empty() || stopping() {
            if retry_embed && !stopping() {
                self.embed_pending()?;
            }
            if ready.is_empty() && !self.caught_up {
                self.caught_up = true;
                self.say(
                    json!({"event": "caught_up", "list_s": list_s}),
                    "caught up: every complete log is in the store; watching for new ones",
                );
            }
            return Ok(());
        }

        // Bucket objects are downloaded under their own names first.
        let t_fetch = Instant::now();
        let incoming = self.target.store.watch_dir().join("incoming");
        let (paths, by_path) = self.fetch(&ready, &incoming)?;
        let fetch_s = t_fetch.elapsed().as_secs_f64();

        let keys: Vec<&str> = ready.iter().map(|c| c.key.as_str()).collect();
        self.say(
            json!({"event": "ingesting", "paths": keys}),
            &format!("ingesting {}", keys.join(", ")),
        );
        let t_ingest = Instant::now();
        let store = self.target.store.clone();
        let summary = mcrl_ingest::ingest_paths(
            &store,
            &paths,
            &self.ingest,
            self.opts.shard,
            self.opts.jobs,
            &|_| {},
        )
        .map_err(anyhow::Error::msg)?;
        let ingest_s = t_ingest.elapsed().as_secs_f64();
        let t_push = Instant::now();
        let summary = self.target.finish(summary);
        let push_s = t_push.elapsed().as_secs_f64();

        let landed = self.record(&ready, &by_path, &summary);
        self.save_failures();
        if matches!(self.source, Source::Bucket(_)) {
            let _ = std::fs::remove_dir_all(&incoming);
        }
        self.to_embed.extend(landed.iter().cloned());
        let t_embed = Instant::now();
        // When stopping, the next start embeds what landed (its catch-up embed).
        if !self.to_embed.is_empty() && !stopping() {
            self.embed_pending()?;
        }
        let embed_s = t_embed.elapsed().as_secs_f64();
        self.say(
            json!({"event": "round", "logs": landed, "list_s": list_s, "fetch_s": fetch_s,
                   "ingest_s": ingest_s, "push_s": push_s, "embed_s": embed_s}),
            &format!(
                "round: {} logs landed; list {list_s:.2} s, fetch {fetch_s:.2} s, ingest \
                 {ingest_s:.2} s, upload {push_s:.2} s, embed {embed_s:.2} s",
                landed.len()
            ),
        );
        Ok(())
    }

    /// The files of this poll that are complete and new, one a log id; says which it waits for.
    fn ready_candidates(&mut self) -> anyhow::Result<Vec<Candidate>> {
        let candidates = self.list()?;
        let mut ready: Vec<Candidate> = Vec::new();
        let mut ids = HashSet::new();
        for c in candidates {
            if self.done.get(&c.key) == Some(&c.version) {
                continue;
            }
            if self
                .failures
                .get(&c.key)
                .is_some_and(|f| f.version == c.version)
            {
                self.done.insert(c.key.clone(), c.version.clone());
                continue;
            }
            if self.in_catalog(&c)? {
                self.done.insert(c.key.clone(), c.version.clone());
                continue;
            }
            match self.ready(&c) {
                Ok(()) => {
                    // Two files of one log id wait for separate rounds.
                    let id = mcrl_ingest::log_id_of(Path::new(&c.name));
                    if ids.insert(id) {
                        ready.push(c);
                    }
                }
                Err(why) => {
                    if self.waiting.insert(c.key.clone()) {
                        self.say(
                            json!({"event": "waiting", "path": c.key, "reason": why}),
                            &format!("waiting for {} to complete ({why})", c.key),
                        );
                    }
                }
            }
        }
        Ok(ready)
    }

    /// The local path of each ready file (bucket objects downloaded into `incoming`), and the
    /// index in `ready` of each path.
    fn fetch(
        &self,
        ready: &[Candidate],
        incoming: &Path,
    ) -> anyhow::Result<(Vec<PathBuf>, HashMap<String, usize>)> {
        let mut paths = Vec::with_capacity(ready.len());
        let mut by_path: HashMap<String, usize> = HashMap::new();
        for (i, c) in ready.iter().enumerate() {
            let path = match (&c.local, &c.object, &self.source) {
                (Some(p), _, _) => p.clone(),
                (None, Some(meta), Source::Bucket(remote)) => {
                    let dest = incoming.join(&c.name);
                    self.runtime
                        .block_on(remote.download(meta, &dest))
                        .with_context(|| format!("cannot download {}", c.key))?;
                    dest
                }
                _ => continue,
            };
            by_path.insert(path.display().to_string(), i);
            paths.push(path);
        }
        Ok((paths, by_path))
    }

    /// Records and reports what happened to each ready file; returns the logs that landed.
    fn record(
        &mut self,
        ready: &[Candidate],
        by_path: &HashMap<String, usize>,
        summary: &mcrl_ingest::IngestSummary,
    ) -> Vec<String> {
        let mut landed = Vec::new();
        let mut reported = HashSet::new();
        for log in &summary.logs {
            let Some(&i) = by_path.get(&log.path) else {
                continue;
            };
            reported.insert(i);
            let c = &ready[i];
            self.done.insert(c.key.clone(), c.version.clone());
            self.waiting.remove(&c.key);
            self.settling.remove(&c.key);
            match log.status {
                LogStatus::Ingested => {
                    self.ingested += 1;
                    landed.push(log.log_id.clone());
                    self.failures.remove(&c.key);
                    self.say(
                        json!({"event": "ingested", "path": c.key, "log_id": log.log_id,
                               "split": log.split, "triplets": log.triplets, "seconds": log.seconds}),
                        &format!(
                            "ingested {} → {} ({} triplets, {:.1} s)",
                            c.key, log.log_id, log.triplets, log.seconds
                        ),
                    );
                }
                LogStatus::Skipped => self.say(
                    json!({"event": "skipped", "path": c.key, "log_id": log.log_id}),
                    &format!("skipped {} (unchanged since its last ingest)", c.key),
                ),
                LogStatus::Failed => {
                    self.failed += 1;
                    let error = log.error.clone().unwrap_or_else(|| "unknown error".into());
                    self.say(
                        json!({"event": "failed", "path": c.key, "log_id": log.log_id, "error": error}),
                        &format!("FAILED {}: {error} (skipped until the file changes)", c.key),
                    );
                    self.failures.insert(
                        c.key.clone(),
                        Failure {
                            version: c.version.clone(),
                            error,
                        },
                    );
                }
            }
        }
        // Files left to other shards are done too, for this watcher.
        for (i, c) in ready.iter().enumerate() {
            if !reported.contains(&i) {
                self.done.insert(c.key.clone(), c.version.clone());
            }
        }
        landed
    }

    fn embed_pending(&mut self) -> anyhow::Result<()> {
        if self.opts.embed_with.is_none() {
            self.to_embed.clear();
            return Ok(());
        }
        let logs: Vec<String> = self.to_embed.iter().cloned().collect();
        self.embed(Some(&logs))
    }

    /// Runs `mcrl embed` for `logs` (all stale logs when `None`) in a child process.
    fn embed(&mut self, logs: Option<&[String]>) -> anyhow::Result<()> {
        let Some(model) = self.opts.embed_with.clone() else {
            return Ok(());
        };
        let exe = std::env::current_exe().context("cannot find the mcrl executable to embed")?;
        let mut cmd = Command::new(exe);
        cmd.arg("embed")
            .args(["--store", &self.opts.store, "--model-id", &model])
            .args(["--device", &self.opts.embed_device, "--json"]);
        if let Some(dir) = &self.opts.work_dir {
            cmd.arg("--work-dir").arg(dir);
        } else if StoreUrl::parse(&self.opts.store)?.is_remote() {
            cmd.arg("--work-dir").arg(self.target.store.root());
        }
        for log in logs.unwrap_or_default() {
            cmd.args(["--log-id", log]);
        }
        let started = Instant::now();
        let out = cmd
            .stdin(Stdio::null())
            .output()
            .context("cannot start `mcrl embed`")?;
        let seconds = started.elapsed().as_secs_f64();
        if out.status.success() {
            let report: serde_json::Value =
                serde_json::from_slice(&out.stdout).unwrap_or(serde_json::Value::Null);
            let done: Vec<String> = report["logs"]
                .as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(|v| v.as_str().map(String::from))
                        .collect()
                })
                .unwrap_or_default();
            self.embedded += done.len();
            self.to_embed.clear();
            self.embed_failed_at = None;
            if done.is_empty() {
                return Ok(());
            }
            self.say(
                json!({"event": "embedded", "model_id": model, "logs": done,
                       "rows": report["rows"], "seconds": seconds,
                       "embed_seconds": report["seconds"],
                       "published_t": report["published_unix_s"]}),
                &format!(
                    "embedded {} log(s) with {model} in {seconds:.1} s",
                    done.len()
                ),
            );
        } else {
            let err = String::from_utf8_lossy(&out.stderr);
            let err = err.trim();
            let tail: String = err
                .chars()
                .rev()
                .take(2000)
                .collect::<Vec<_>>()
                .into_iter()
                .rev()
                .collect();
            self.embed_failed_at = Some(Instant::now());
            self.say(
                json!({"event": "embed_failed", "model_id": model, "logs": self.to_embed, "error": tail}),
                &format!(
                    "embedding with {model} failed (retried later): {tail}"
                ),
            );
        }
        Ok(())
    }
}
