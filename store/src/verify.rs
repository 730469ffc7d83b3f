//! The store's `fsck` (`mcrl verify`): every file of the four tables is checked against what was
//! recorded when it was published, and damage is reported by log and file; a damaged log can
//! then be quarantined out of the tables with a record of what was moved.
//!
//! What is checked, per file:
//! - the catalog row (`logs/part-<id>.parquet`): it reads, holds the row of `<id>`, and the
//!   bytes before its footer hash to what the footer records;
//! - each frames and triplets file the row lists (its `files` column): present, with the size,
//!   row count and BLAKE3 recorded, and a readable Parquet footer; a Parquet file in the log's
//!   folders that the row does not list is reported too (SQL would read it);
//! - each embeddings file: a readable footer, the hash its footer records, and as many rows as
//!   the log has triplets when it was computed from the log's current triplets;
//! - the rows of all frames and of all triplets against the catalog's `n_frames`, `n_triplets`.
//!
//! Files of a catalog row from before the `files` column, and files of other writers, carry no
//! recorded checksum: they are counted as *unverified* and only their footers and rows are
//! checked. Files of a log without a catalog row are *orphans*. The same code checks a local
//! folder and an `s3://` prefix: both are reached as a [`Remote`] ([`Remote::local`] for a
//! folder), reading only footers and, at [`Level::Checksums`], every byte once.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::sync::Arc;
use std::time::Instant;

use bytes::Bytes;
use futures::StreamExt;
use mcrl_schemas::tables::{
    EMBEDDINGS, FRAMES, LOGS, META_TOPIC_MAP, PART_LOG, PART_MODEL, PART_SPLIT, TRIPLETS,
};
use object_store::{GetOptions, ObjectStoreExt, PutPayload};
use parquet::file::metadata::ParquetMetaDataReader;
use serde::Serialize;

use crate::catalog::{CatalogEntry, FileRecord};
use crate::embeddings::{catalog_digest, META_TRIPLETS_DIGEST};
use crate::error::StoreError;
use crate::integrity::{Problem, ProblemKind};
use crate::layout::rel;
use crate::remote::Remote;
use crate::writer::{META_BODY_BLAKE3, META_BODY_BYTES};

/// The folder (under the root) that quarantined logs are moved into. Its leading underscore
/// keeps Parquet engines, SQL and pulls from reading it.
pub const QUARANTINE: &str = "_quarantine";

/// How deep a verify reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Level {
    /// Sizes, footers and row counts: a few kilobytes per file.
    Footers,
    /// Also every file's BLAKE3: every byte of the tables is read once.
    Checksums,
}

/// The verdict on one log that something is wrong with.
#[derive(Clone, Debug, Serialize)]
pub struct LogVerdict {
    pub log_id: String,
    /// The split and source file its catalog row records (none for an orphan or an
    /// unreadable row).
    pub split: Option<String>,
    pub source_path: Option<String>,
    pub problems: Vec<Problem>,
    /// Models that have embeddings of this log.
    pub embedded_by: Vec<String>,
    /// Of those, the models whose embeddings of this log are damaged.
    pub damaged_models: Vec<String>,
    /// Every file of the log in the tables (the catalog row included), relative to the root:
    /// what a quarantine of the whole log moves.
    pub files: Vec<String>,
    #[serde(skip)]
    pub entry: Option<CatalogEntry>,
    /// The topic map the log was ingested with, as its frames or triplets footer records it
    /// (what a re-ingest needs), when one of them could be read.
    #[serde(skip)]
    pub topic_map: Option<String>,
}

impl LogVerdict {
    /// Whether only embeddings are damaged (the catalog row, frames and triplets are sound).
    pub fn only_embeddings_damaged(&self) -> bool {
        self.problems
            .iter()
            .all(|p| p.file.starts_with(&format!("{EMBEDDINGS}/")))
    }

    /// The files of this log's embeddings of `model`.
    pub fn embedding_files(&self, model: &str) -> Vec<String> {
        let dir = format!("{}/", rel::embeddings_log_dir(model, &self.log_id));
        self.files
            .iter()
            .filter(|f| f.starts_with(&dir))
            .cloned()
            .collect()
    }
}

/// What a verify found.
#[derive(Clone, Debug, Serialize)]
pub struct VerifyReport {
    pub store: String,
    pub level: Level,
    /// Catalog rows checked (readable or not).
    pub logs: usize,
    /// Files checked, catalog rows included.
    pub files: usize,
    /// Their total size.
    pub bytes: u64,
    /// Bytes read to compute checksums.
    pub bytes_hashed: u64,
    /// Files that no recorded checksum covers (catalog rows from before the `files` column,
    /// files of other writers): their footers and rows were checked, their bytes could not be.
    pub unverified: usize,
    /// The logs with damage, sorted by id; empty when the store is sound.
    pub damaged: Vec<LogVerdict>,
    pub seconds: f64,
}

impl VerifyReport {
    pub fn is_sound(&self) -> bool {
        self.damaged.is_empty()
    }

    /// Every problem, one line each (`<file>: <what is wrong>`).
    pub fn problem_lines(&self) -> Vec<String> {
        self.damaged
            .iter()
            .flat_map(|v| v.problems.iter().map(|p| p.to_string()))
            .collect()
    }
}

/// Which table a data file belongs to, parsed from its path.
#[derive(Clone, Debug, PartialEq, Eq)]
enum Part {
    Frames,
    Triplets { split: String },
    Embeddings { model: String },
}

/// `(part, log id)` of a data file's path relative to the root, if it is one in the layout.
fn parse_data_path(rel_path: &str) -> Option<(Part, String)> {
    let segments: Vec<&str> = rel_path.split('/').collect();
    let log_of = |s: &str| rel::partition_value(s, PART_LOG).map(str::to_string);
    match segments.as_slice() {
        [t, log, _file] if *t == FRAMES => Some((Part::Frames, log_of(log)?)),
        [t, split, log, _file] if *t == TRIPLETS => Some((
            Part::Triplets {
                split: rel::partition_value(split, PART_SPLIT)?.to_string(),
            },
            log_of(log)?,
        )),
        [t, model, log, _file] if *t == EMBEDDINGS => Some((
            Part::Embeddings {
                model: rel::partition_value(model, PART_MODEL)?.to_string(),
            },
            log_of(log)?,
        )),
        _ => None,
    }
}

/// A data file to check, with what it must match.
#[derive(Clone)]
struct Job {
    rel: String,
    size: u64,
    record: Option<FileRecord>,
}

/// What checking one file found.
#[derive(Default)]
struct Outcome {
    problems: Vec<Problem>,
    rows: Option<i64>,
    kv: HashMap<String, String>,
    verified: bool,
    bytes_hashed: u64,
}

fn problem(file: &str, kind: ProblemKind, detail: String) -> Problem {
    Problem {
        file: file.to_string(),
        kind,
        detail,
    }
}

/// The decoded footer of a file: rows and key-value metadata.
fn decode_footer(
    file: &str,
    size: u64,
    tail: &[u8],
    footer: impl FnOnce(u64, u64) -> Option<Bytes>,
) -> Result<(i64, HashMap<String, String>), Problem> {
    let unreadable = |why: String| {
        problem(
            file,
            ProblemKind::Unreadable,
            format!("its Parquet footer cannot be read: {why}"),
        )
    };
    if size < 12 || tail.len() < 8 {
        return Err(unreadable(format!(
            "the file has {size} bytes, too few for a Parquet file"
        )));
    }
    let tail = &tail[tail.len() - 8..];
    if &tail[4..] != b"PAR1" {
        return Err(unreadable(
            "it does not end with the PAR1 magic (truncated or overwritten)".into(),
        ));
    }
    let len = u64::from(u32::from_le_bytes([tail[0], tail[1], tail[2], tail[3]]));
    if len + 12 > size {
        return Err(unreadable(format!(
            "the footer claims {len} bytes of a {size}-byte file"
        )));
    }
    let bytes = footer(size - 8 - len, size - 8)
        .ok_or_else(|| unreadable("its footer could not be fetched".into()))?;
    let meta =
        ParquetMetaDataReader::decode_metadata(&bytes).map_err(|e| unreadable(e.to_string()))?;
    let fm = meta.file_metadata();
    let kv = fm
        .key_value_metadata()
        .map(|kv| {
            kv.iter()
                .map(|k| (k.key.clone(), k.value.clone().unwrap_or_default()))
                .collect()
        })
        .unwrap_or_default();
    Ok((fm.num_rows(), kv))
}

/// The body hash and length a footer records, when it does.
fn body_of(kv: &HashMap<String, String>) -> Option<(String, u64)> {
    let hash = kv.get(META_BODY_BLAKE3)?.clone();
    let bytes = kv.get(META_BODY_BYTES)?.parse().ok()?;
    Some((hash, bytes))
}

impl Remote {
    /// A local store folder reached as object storage (what [`verify`] and [`quarantine`] work
    /// on, so that one code path serves both).
    pub fn local(root: &std::path::Path) -> Result<Remote, StoreError> {
        let fs = object_store::local::LocalFileSystem::new_with_prefix(root).map_err(|source| {
            StoreError::Remote {
                action: "cannot open the store folder",
                url: root.display().to_string(),
                source: Box::new(source),
            }
        })?;
        let abs = std::path::absolute(root).map_err(StoreError::io("cannot resolve", root))?;
        let base = ::url::Url::from_directory_path(&abs).map_err(|_| {
            StoreError::Invalid(format!("store {} is not an absolute path", abs.display()))
        })?;
        Ok(Remote::with_store(Arc::new(fs), base, ""))
    }

    fn remote_err(
        &self,
        action: &'static str,
        rel: &str,
    ) -> impl FnOnce(object_store::Error) -> StoreError {
        let url = self.url_of(rel);
        move |source| StoreError::Remote {
            action,
            url,
            source: Box::new(source),
        }
    }

    async fn range(&self, rel: &str, start: u64, end: u64) -> Result<Bytes, StoreError> {
        self.object_store()
            .get_range(&self.key(rel), start..end)
            .await
            .map_err(self.remote_err("cannot read", rel))
    }

    /// The BLAKE3 of bytes `0..len` of `rel` (the whole object when `len` is None), streamed.
    async fn blake3_of(&self, rel: &str, len: Option<u64>) -> Result<(String, u64), StoreError> {
        let opts = GetOptions::default().with_range(len.map(|n| 0..n));
        let mut stream = self
            .object_store()
            .get_opts(&self.key(rel), opts)
            .await
            .map_err(self.remote_err("cannot read", rel))?
            .into_stream();
        let mut hasher = blake3::Hasher::new();
        let mut n = 0u64;
        while let Some(chunk) = stream.next().await {
            let chunk = chunk.map_err(self.remote_err("cannot read", rel))?;
            n += chunk.len() as u64;
            hasher.update(&chunk);
        }
        Ok((hasher.finalize().to_hex().to_string(), n))
    }

    /// The rows and key-value metadata of a data file's footer, fetched with two ranged reads
    /// (its length, then the footer itself).
    async fn read_footer(&self, job: &Job) -> Result<(i64, HashMap<String, String>), Problem> {
        if job.size < 12 {
            // Too short for a Parquet file; nothing worth fetching.
            return decode_footer(&job.rel, job.size, &[], |_, _| None);
        }
        let start = job.size - 8;
        let tail = self
            .range(&job.rel, start, job.size)
            .await
            .map_err(|e| problem(&job.rel, ProblemKind::Unreadable, e.to_string()))?;
        // The footer is fetched only once its length is known.
        let footer_range = {
            let len = if tail.len() >= 8 {
                u64::from(u32::from_le_bytes([tail[0], tail[1], tail[2], tail[3]]))
            } else {
                0
            };
            (len + 12 <= job.size).then(|| (job.size - 8 - len, job.size - 8))
        };
        let footer = match footer_range {
            Some((a, b)) => self.range(&job.rel, a, b).await.ok(),
            None => None,
        };
        decode_footer(&job.rel, job.size, &tail, |_, _| footer)
    }

    /// Checks one data file (see the module documentation).
    async fn check_file(&self, job: &Job, level: Level) -> Outcome {
        let mut out = Outcome {
            // A file the catalog records is verified, whatever else is wrong with it.
            verified: job.record.is_some(),
            ..Outcome::default()
        };
        if let Some(r) = &job.record {
            if job.size != r.size as u64 {
                out.problems.push(problem(
                    &job.rel,
                    ProblemKind::Size,
                    format!(
                        "the file has {} bytes where the catalog recorded {}",
                        job.size, r.size
                    ),
                ));
                return out;
            }
        }
        match self.read_footer(job).await {
            Ok((rows, kv)) => {
                out.rows = Some(rows);
                out.kv = kv;
            }
            Err(p) => {
                out.problems.push(p);
                return out;
            }
        }
        if let (Some(r), Some(rows)) = (&job.record, out.rows) {
            if rows != r.rows {
                out.problems.push(problem(
                    &job.rel,
                    ProblemKind::Rows,
                    format!(
                        "its footer counts {rows} rows where the catalog recorded {}",
                        r.rows
                    ),
                ));
            }
        }
        let want = match (&job.record, body_of(&out.kv)) {
            (Some(r), _) => Some((r.blake3.clone(), None, "the catalog recorded")),
            (None, Some((h, n))) => Some((h, Some(n), "its footer records")),
            (None, None) => None,
        };
        let Some((expected, len, whose)) = want else {
            return out;
        };
        out.verified = true;
        if level == Level::Checksums {
            match self.blake3_of(&job.rel, len).await {
                Ok((h, n)) => {
                    out.bytes_hashed = n;
                    if h != expected {
                        let what = if len.is_some() {
                            "the bytes before its footer hash"
                        } else {
                            "the file's BLAKE3 is"
                        };
                        out.problems.push(problem(
                            &job.rel,
                            ProblemKind::Checksum,
                            format!("{what} {h} where {whose} {expected}"),
                        ));
                    }
                }
                Err(e) => {
                    out.problems
                        .push(problem(&job.rel, ProblemKind::Unreadable, e.to_string()))
                }
            }
        }
        out
    }

    /// Reads and checks one catalog file (small: read whole).
    async fn check_catalog_file(
        &self,
        rel_path: &str,
        log_id: &str,
        level: Level,
    ) -> (Result<CatalogEntry, Problem>, bool, u64) {
        let bytes = match self
            .object_store()
            .get(&self.key(rel_path))
            .await
            .map_err(self.remote_err("cannot read", rel_path))
        {
            Ok(r) => match r.bytes().await {
                Ok(b) => b,
                Err(e) => {
                    return (
                        Err(problem(rel_path, ProblemKind::Catalog, e.to_string())),
                        false,
                        0,
                    )
                }
            },
            Err(e) => {
                return (
                    Err(problem(rel_path, ProblemKind::Catalog, e.to_string())),
                    false,
                    0,
                )
            }
        };
        let size = bytes.len() as u64;
        let kv = match decode_footer(rel_path, size, &bytes, |a, b| {
            Some(bytes.slice(a as usize..b as usize))
        }) {
            Ok((_, kv)) => kv,
            Err(mut p) => {
                p.kind = ProblemKind::Catalog;
                return (Err(p), false, 0);
            }
        };
        let mut verified = false;
        let mut hashed = 0;
        if let Some((h, n)) = body_of(&kv) {
            verified = true;
            if level == Level::Checksums {
                hashed = n.min(size);
                let got = blake3::hash(&bytes[..hashed as usize]).to_hex().to_string();
                if got != h {
                    let p = problem(
                        rel_path,
                        ProblemKind::Catalog,
                        format!(
                            "the bytes before its footer hash {got} where its footer records {h}"
                        ),
                    );
                    return (Err(p), verified, hashed);
                }
            }
        }
        let decoded = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(bytes)
            .and_then(|b| b.build())
            .map_err(|e| e.to_string())
            .and_then(|reader| {
                let mut rows = Vec::new();
                for batch in reader {
                    let batch = batch.map_err(|e| e.to_string())?;
                    rows.extend(CatalogEntry::from_batch(&batch).map_err(|e| e.to_string())?);
                }
                Ok(rows)
            });
        let result = match decoded {
            Err(e) => Err(problem(
                rel_path,
                ProblemKind::Catalog,
                format!("the catalog row cannot be read: {e}"),
            )),
            Ok(rows) => match rows.into_iter().find(|e| e.log_id == log_id) {
                Some(e) => Ok(e),
                None => Err(problem(
                    rel_path,
                    ProblemKind::Catalog,
                    format!("the file holds no catalog row of log {log_id}"),
                )),
            },
        };
        (result, verified, hashed)
    }
}

/// A path segment starting with `_` or `.` (staging, quarantine, temporary files) is never data.
fn hidden(rel_path: &str) -> bool {
    rel_path
        .split('/')
        .any(|p| p.starts_with('_') || p.starts_with('.'))
}

/// Checks every file of the store's tables (see the module documentation). `store` names the
/// store in the report. `concurrency` files are checked at once.
pub async fn verify(
    remote: &Remote,
    store: &str,
    level: Level,
    concurrency: usize,
) -> Result<VerifyReport, StoreError> {
    let started = Instant::now();
    let listed = list_table_files(remote).await?;
    let catalog_files = catalog_files_of(&listed);
    let mut report = VerifyReport {
        store: store.to_string(),
        level,
        logs: catalog_files.len(),
        files: 0,
        bytes: listed.values().sum(),
        bytes_hashed: 0,
        unverified: 0,
        damaged: Vec::new(),
        seconds: 0.0,
    };
    let rows = check_catalog_rows(remote, catalog_files, level, concurrency, &mut report).await;
    let mut by_log: BTreeMap<String, Vec<(Part, String)>> = BTreeMap::new();
    for p in listed.keys() {
        if let Some((part, log)) = parse_data_path(p) {
            by_log.entry(log).or_default().push((part, p.clone()));
        }
    }
    let logs: BTreeSet<String> = rows.keys().chain(by_log.keys()).cloned().collect();
    let mut jobs: Vec<(String, Part, Job)> = Vec::new();
    let mut verdicts: BTreeMap<String, LogVerdict> = BTreeMap::new();
    for log in &logs {
        let parts = by_log.get(log).cloned().unwrap_or_default();
        let v = plan_log(log, &parts, rows.get(log), &listed, &mut jobs);
        verdicts.insert(log.clone(), v);
    }
    let outcomes = check_files(remote, &jobs, level, concurrency).await;
    let sums = tally_outcomes(&jobs, outcomes, &mut verdicts, &mut report);
    compare_rows(&sums, &mut verdicts);
    report.damaged = verdicts
        .into_values()
        .filter(|v| !v.problems.is_empty())
        .collect();
    report.seconds = started.elapsed().as_secs_f64();
    Ok(report)
}

/// Every Parquet file of the four tables, by path relative to the root, with its size.
async fn list_table_files(remote: &Remote) -> Result<BTreeMap<String, u64>, StoreError> {
    let mut listed = BTreeMap::new();
    for table in [LOGS, FRAMES, TRIPLETS, EMBEDDINGS] {
        for (rel_path, meta) in remote.list(table).await? {
            if !hidden(&rel_path) && rel_path.ends_with(".parquet") {
                listed.insert(rel_path, meta.size);
            }
        }
    }
    Ok(listed)
}

/// `(log id, path)` of every catalog row (the id from the file name, `logs/part-<id>.parquet`).
fn catalog_files_of(listed: &BTreeMap<String, u64>) -> Vec<(String, String)> {
    listed
        .keys()
        .filter_map(|p| {
            let name = p.strip_prefix(&format!("{LOGS}/"))?;
            let id = name.strip_prefix("part-")?.strip_suffix(".parquet")?;
            (!name.contains('/')).then(|| (id.to_string(), p.clone()))
        })
        .collect()
}

/// A log's catalog row as read (or why it could not be), with the row's own path.
struct CatalogRow {
    row: Result<CatalogEntry, Problem>,
    path: String,
}

/// Reads and checks every catalog row, `concurrency` at a time, counting them in `report`.
async fn check_catalog_rows(
    remote: &Remote,
    catalog_files: Vec<(String, String)>,
    level: Level,
    concurrency: usize,
    report: &mut VerifyReport,
) -> BTreeMap<String, CatalogRow> {
    let checked: Vec<_> = futures::stream::iter(catalog_files)
        .map(|(id, p)| async move {
            let row = remote.check_catalog_file(&p, &id, level).await;
            (id, p, row)
        })
        .buffer_unordered(concurrency.max(1))
        .collect()
        .await;
    let mut rows = BTreeMap::new();
    for (id, path, (row, verified, hashed)) in checked {
        report.files += 1;
        report.bytes_hashed += hashed;
        if !verified && row.is_ok() {
            report.unverified += 1;
        }
        rows.insert(id, CatalogRow { row, path });
    }
    rows
}

/// The verdict on `log` from the listing alone, and the file checks it needs (into `jobs`).
fn plan_log(
    log: &str,
    parts: &[(Part, String)],
    row: Option<&CatalogRow>,
    listed: &BTreeMap<String, u64>,
    jobs: &mut Vec<(String, Part, Job)>,
) -> LogVerdict {
    let mut v = LogVerdict {
        log_id: log.to_string(),
        split: None,
        source_path: None,
        problems: Vec::new(),
        embedded_by: Vec::new(),
        damaged_models: Vec::new(),
        files: row.map(|r| r.path.clone()).into_iter().collect(),
        entry: None,
        topic_map: None,
    };
    v.files.extend(parts.iter().map(|(_, p)| p.clone()));
    for (part, _) in parts {
        if let Part::Embeddings { model } = part {
            if !v.embedded_by.contains(model) {
                v.embedded_by.push(model.clone());
            }
        }
    }
    match row.map(|r| &r.row) {
        None => {
            let catalog_rel = rel::catalog_file(log);
            for (_, p) in parts {
                v.problems.push(problem(
                    p,
                    ProblemKind::Orphan,
                    format!("log {log} has no catalog row ({catalog_rel}): nothing vouches for this file"),
                ));
            }
        }
        Some(Err(p)) => v.problems.push(p.clone()),
        Some(Ok(entry)) => {
            v.split = Some(entry.split.clone());
            v.source_path = Some(entry.source_path.clone());
            v.entry = Some(entry.clone());
            for (part, p) in parts {
                if let Some(job) = job_for(log, entry, part, p, listed, &mut v.problems) {
                    jobs.push((log.to_string(), part.clone(), job));
                }
            }
            v.problems.extend(missing_files(log, entry, parts, listed));
        }
    }
    v
}

/// The check of data file `p` of a catalogued log, or the problem (into `problems`) that makes
/// it a file the row does not vouch for.
fn job_for(
    log: &str,
    entry: &CatalogEntry,
    part: &Part,
    p: &str,
    listed: &BTreeMap<String, u64>,
    problems: &mut Vec<Problem>,
) -> Option<Job> {
    let job = |record: Option<FileRecord>| Job {
        rel: p.to_string(),
        size: listed.get(p).copied().unwrap_or(0),
        record,
    };
    match part {
        Part::Embeddings { .. } => Some(job(None)),
        _ if entry.files.is_some() => {
            let record = entry.files.iter().flatten().find(|r| r.path == p);
            if record.is_none() {
                problems.push(problem(
                    p,
                    ProblemKind::Unexpected,
                    format!(
                        "the catalog row of log {log} does not list this file, \
                         which SQL reads as part of the log"
                    ),
                ));
            }
            record.map(|r| job(Some(r.clone())))
        }
        Part::Triplets { split } if *split != entry.split => {
            problems.push(problem(
                p,
                ProblemKind::Unexpected,
                format!(
                    "the file is in split={split} while the catalog row of log \
                     {log} says split={}",
                    entry.split
                ),
            ));
            None
        }
        _ => Some(job(None)),
    }
}

/// Files that the catalog row of `log` lists (or, for a row without a `files` column,
/// implies) and that the listing lacks.
fn missing_files(
    log: &str,
    entry: &CatalogEntry,
    parts: &[(Part, String)],
    listed: &BTreeMap<String, u64>,
) -> Vec<Problem> {
    let mut problems = Vec::new();
    if let Some(files) = &entry.files {
        for r in files.iter().filter(|r| !listed.contains_key(&r.path)) {
            problems.push(problem(
                &r.path,
                ProblemKind::Missing,
                format!(
                    "the file is missing; the catalog row of log {log} lists \
                     it ({} bytes, {} rows)",
                    r.size, r.rows
                ),
            ));
        }
        return problems;
    }
    let has = |want: &dyn Fn(&Part) -> bool| parts.iter().any(|(p, _)| want(p));
    if !has(&|p| *p == Part::Frames) {
        problems.push(problem(
            &format!("{}/", rel::frames_dir(log)),
            ProblemKind::Missing,
            format!("log {log} has a catalog row but no frames file"),
        ));
    }
    let split = entry.split.clone();
    if entry.n_triplets > 0 && !has(&|p| matches!(p, Part::Triplets { split: s } if *s == split)) {
        problems.push(problem(
            &format!("{}/", rel::triplets_dir(&entry.split, log)),
            ProblemKind::Missing,
            format!(
                "log {log} has a catalog row counting {} triplets but no \
                 triplets file",
                entry.n_triplets
            ),
        ));
    }
    problems
}

/// Runs the file checks, `concurrency` at a time; the outcomes in the order of `jobs`.
async fn check_files(
    remote: &Remote,
    jobs: &[(String, Part, Job)],
    level: Level,
    concurrency: usize,
) -> Vec<Option<Outcome>> {
    // Owned items: a stream of borrowed ones would not be `Send` for every lifetime, which a
    // caller that spawns this future (the server's SQL runtime) needs.
    let owned: Vec<(usize, Job)> = jobs
        .iter()
        .map(|(_, _, job)| job.clone())
        .enumerate()
        .collect();
    let outcomes: Vec<(usize, Outcome)> = futures::stream::iter(owned)
        .map(|(i, job)| async move { (i, remote.check_file(&job, level).await) })
        .buffer_unordered(concurrency.max(1))
        .collect()
        .await;
    let mut ordered: Vec<Option<Outcome>> = (0..jobs.len()).map(|_| None).collect();
    for (i, o) in outcomes {
        ordered[i] = Some(o);
    }
    ordered
}

/// The rows of one table (or one model's embeddings) of one log, summed over its files;
/// `complete` is false when a file could not be counted or must not be compared.
struct RowSum {
    sum: i64,
    complete: bool,
}

/// Which row count of the catalog a file's rows add up to.
#[derive(Clone, PartialEq, Eq, Hash)]
enum Counted {
    Frames,
    Triplets,
    Embeddings(String),
}

/// Adds each outcome to the report and to its log's verdict; returns the row sums per log.
fn tally_outcomes(
    jobs: &[(String, Part, Job)],
    mut outcomes: Vec<Option<Outcome>>,
    verdicts: &mut BTreeMap<String, LogVerdict>,
    report: &mut VerifyReport,
) -> HashMap<(String, Counted), RowSum> {
    let mut sums: HashMap<(String, Counted), RowSum> = HashMap::new();
    for (i, (log, part, _)) in jobs.iter().enumerate() {
        let Some(o) = outcomes[i].take() else {
            continue;
        };
        report.files += 1;
        report.bytes_hashed += o.bytes_hashed;
        if !o.verified && o.problems.is_empty() {
            report.unverified += 1;
        }
        let Some(v) = verdicts.get_mut(log) else {
            continue;
        };
        if v.topic_map.is_none() && !matches!(part, Part::Embeddings { .. }) {
            v.topic_map = o.kv.get(META_TOPIC_MAP).cloned();
        }
        let counted = match part {
            Part::Frames => Counted::Frames,
            Part::Triplets { .. } => Counted::Triplets,
            Part::Embeddings { model } => Counted::Embeddings(model.clone()),
        };
        let r = sums.entry((log.clone(), counted)).or_insert(RowSum {
            sum: 0,
            complete: true,
        });
        match o.rows {
            Some(n) if o.problems.is_empty() => r.sum += n,
            _ => r.complete = false,
        }
        if let Part::Embeddings { model } = part {
            if !o.problems.is_empty() && !v.damaged_models.contains(model) {
                v.damaged_models.push(model.clone());
            }
            // Rows are compared only with embeddings computed from the current triplets.
            if let Some(entry) = &v.entry {
                let current = catalog_digest(entry);
                if o.kv.get(META_TRIPLETS_DIGEST) != Some(&current) {
                    r.complete = false;
                }
            }
        }
        v.problems.extend(o.problems);
    }
    sums
}

/// Compares each complete row sum with the count in its log's catalog row.
fn compare_rows(
    sums: &HashMap<(String, Counted), RowSum>,
    verdicts: &mut BTreeMap<String, LogVerdict>,
) {
    for ((log, counted), r) in sums {
        let Some(v) = verdicts.get_mut(log) else {
            continue;
        };
        let Some(entry) = v.entry.clone() else {
            continue;
        };
        if !r.complete {
            continue;
        }
        let (want, what, file) = match counted {
            Counted::Frames => (entry.n_frames, "frames", rel::frames_dir(log)),
            Counted::Triplets => (
                entry.n_triplets,
                "triplets",
                rel::triplets_dir(&entry.split, log),
            ),
            Counted::Embeddings(model) => (
                entry.n_triplets,
                "embeddings",
                rel::embeddings_log_dir(model, log),
            ),
        };
        if r.sum == want {
            continue;
        }
        v.problems.push(problem(
            &format!("{file}/"),
            ProblemKind::Rows,
            format!(
                "the files hold {} {what} rows where the catalog row of log {log} counts {want}",
                r.sum
            ),
        ));
        if let Counted::Embeddings(model) = counted {
            if !v.damaged_models.contains(model) {
                v.damaged_models.push(model.clone());
            }
        }
    }
}

/// One file moved by a quarantine.
#[derive(Clone, Debug, Serialize)]
pub struct Moved {
    pub from: String,
    pub to: String,
}

/// The record a quarantine writes beside the files it moved (`quarantine.json`).
#[derive(Clone, Debug, Serialize)]
pub struct QuarantineRecord {
    pub log_id: String,
    /// The folder, relative to the root, that holds the moved files and this record.
    pub folder: String,
    pub quarantined_at_unix_s: u64,
    /// Why (the problems verify found).
    pub problems: Vec<Problem>,
    pub moved: Vec<Moved>,
    /// The catalog row that was removed, when it could be read.
    pub catalog_row: Option<CatalogEntry>,
    /// How to put the files back.
    pub restore: String,
}

/// Moves `files` (paths relative to the root, the log's catalog row first when among them) of
/// `verdict`'s log under `_quarantine/<log_id>/<time>/` with their paths kept, and writes
/// `quarantine.json` there. The tables no longer see them: SQL, serve, train and ingest take
/// the log as never ingested (or, for embeddings alone, as not embedded).
pub async fn quarantine(
    remote: &Remote,
    verdict: &LogVerdict,
    files: &[String],
) -> Result<QuarantineRecord, StoreError> {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    let folder = format!(
        "{QUARANTINE}/{}/{}-{:09}",
        verdict.log_id,
        now.as_secs(),
        now.subsec_nanos()
    );
    let catalog_rel = rel::catalog_file(&verdict.log_id);
    let mut ordered: Vec<&String> = files.iter().filter(|f| **f == catalog_rel).collect();
    ordered.extend(files.iter().filter(|f| **f != catalog_rel));
    let mut moved = Vec::new();
    for from in ordered {
        let to = format!("{folder}/{from}");
        let (a, b) = (remote.key(from), remote.key(&to));
        match remote.object_store().rename(&a, &b).await {
            Ok(()) => {}
            // Gone meanwhile (or never there: a missing file): nothing to move.
            Err(object_store::Error::NotFound { .. }) => continue,
            Err(e) => return Err(remote.remote_err("cannot move into quarantine", from)(e)),
        }
        moved.push(Moved {
            from: from.clone(),
            to,
        });
    }
    let removed_catalog = moved.iter().any(|m| m.from == catalog_rel);
    let record = QuarantineRecord {
        log_id: verdict.log_id.clone(),
        folder: folder.clone(),
        quarantined_at_unix_s: now.as_secs(),
        problems: verdict.problems.clone(),
        moved,
        catalog_row: if removed_catalog {
            verdict.entry.clone()
        } else {
            None
        },
        restore: format!(
            "move each file of {folder}/ back to the same path under the store root (the \
             catalog row, {catalog_rel}, last), or re-ingest the log's source file with \
             `mcrl ingest --force`"
        ),
    };
    let json = serde_json::to_vec_pretty(&record).map_err(|e| {
        StoreError::Invalid(format!(
            "cannot encode the quarantine record of {folder}: {e}"
        ))
    })?;
    let record_rel = format!("{folder}/quarantine.json");
    remote
        .object_store()
        .put(&remote.key(&record_rel), PutPayload::from(json))
        .await
        .map_err(remote.remote_err("cannot write", &record_rel))?;
    Ok(record)
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use arrow::array::{Int64Array, RecordBatch};
    use arrow::datatypes::{DataType, Field, Schema};

    use super::*;
    use crate::catalog::tests::sample_entry;
    use crate::layout::Store;
    use crate::writer::{ParquetSink, TableKind};

    /// A Parquet file of `n` rows at `rel_path` under the store, and its record.
    fn write_rows(store: &Store, rel_path: &str, n: i64) -> FileRecord {
        let schema = Arc::new(Schema::new(vec![Field::new("x", DataType::Int64, false)]));
        let batch = RecordBatch::try_new(
            schema.clone(),
            vec![Arc::new(Int64Array::from_iter_values(0..n))],
        )
        .unwrap();
        let mut sink =
            ParquetSink::create(&store.root().join(rel_path), schema, TableKind::Frames, &[])
                .unwrap();
        sink.write(&batch).unwrap();
        FileRecord::of(rel_path.to_string(), &sink.finish_file().unwrap())
    }

    /// A published log `id` (20 frames, 3 triplets) with its catalog row.
    fn publish(store: &Store, id: &str, with_files: bool) -> CatalogEntry {
        let frames = write_rows(
            store,
            &format!("{}/part-0.parquet", rel::frames_dir(id)),
            20,
        );
        let triplets = write_rows(
            store,
            &format!("{}/part-0.parquet", rel::triplets_dir("train", id)),
            3,
        );
        let entry = CatalogEntry {
            n_frames: 20,
            n_triplets: 3,
            files: with_files.then(|| vec![frames, triplets]),
            ..sample_entry(id)
        };
        entry.write(&store.catalog_file(id)).unwrap();
        entry
    }

    async fn run(store: &Store, level: Level) -> VerifyReport {
        let remote = Remote::local(store.root()).unwrap();
        verify(&remote, "test", level, 4).await.unwrap()
    }

    fn flip(path: &std::path::Path, at: usize) {
        let mut b = std::fs::read(path).unwrap();
        b[at] ^= 0xff;
        std::fs::write(path, b).unwrap();
    }

    #[tokio::test]
    async fn a_sound_store_verifies_and_each_kind_of_damage_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        for id in ["a", "b", "c", "d"] {
            publish(&store, id, true);
        }
        let r = run(&store, Level::Checksums).await;
        assert!(r.is_sound(), "{:?}", r.problem_lines());
        assert_eq!((r.logs, r.files, r.unverified), (4, 12, 0));
        assert!(r.bytes_hashed > 0);

        // a: truncated triplets; b: a flipped byte inside a data page; c: frames gone;
        // d: a catalog row without its files.
        let trip = |id| store.triplets_dir("train", id).join("part-0.parquet");
        let len = std::fs::metadata(trip("a")).unwrap().len();
        std::fs::OpenOptions::new()
            .write(true)
            .open(trip("a"))
            .unwrap()
            .set_len(len / 2)
            .unwrap();
        flip(&trip("b"), 20);
        std::fs::remove_file(store.frames_dir("c").join("part-0.parquet")).unwrap();
        std::fs::remove_dir_all(store.frames_dir("d")).unwrap();
        std::fs::remove_dir_all(store.triplets_dir("train", "d")).unwrap();

        let r = run(&store, Level::Checksums).await;
        let by_log: HashMap<&str, &LogVerdict> =
            r.damaged.iter().map(|v| (v.log_id.as_str(), v)).collect();
        assert_eq!(by_log.len(), 4, "{:?}", r.problem_lines());
        let kinds = |id: &str| -> Vec<(String, ProblemKind)> {
            by_log[id]
                .problems
                .iter()
                .map(|p| (p.file.clone(), p.kind))
                .collect()
        };
        assert_eq!(
            kinds("a"),
            vec![(
                "triplets/split=train/log=a/part-0.parquet".to_string(),
                ProblemKind::Size
            )]
        );
        assert_eq!(
            kinds("b"),
            vec![(
                "triplets/split=train/log=b/part-0.parquet".to_string(),
                ProblemKind::Checksum
            )]
        );
        assert_eq!(
            kinds("c"),
            vec![(
                "frames/log=c/part-0.parquet".to_string(),
                ProblemKind::Missing
            )]
        );
        assert_eq!(kinds("d").len(), 2);
        assert!(kinds("d").iter().all(|(_, k)| *k == ProblemKind::Missing));
        assert_eq!(by_log["a"].source_path.as_deref(), Some("/data/x.mcap"));

        // Footers alone miss the flipped byte, and read no data.
        let quick = run(&store, Level::Footers).await;
        assert_eq!(quick.damaged.len(), 3);
        assert_eq!(quick.bytes_hashed, 0);
    }

    #[tokio::test]
    async fn old_rows_are_unverified_not_damaged_and_orphans_are_reported() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        publish(&store, "old", false);
        let r = run(&store, Level::Checksums).await;
        assert!(r.is_sound(), "{:?}", r.problem_lines());
        // The catalog row and both data files carry a footer hash: verified on their own.
        assert_eq!(r.unverified, 0);

        // Rows that disagree with the catalog; a stray file in another split; an orphan.
        write_rows(
            &store,
            &format!("{}/part-1.parquet", rel::frames_dir("old")),
            1,
        );
        write_rows(
            &store,
            &format!("{}/part-0.parquet", rel::triplets_dir("test", "old")),
            1,
        );
        write_rows(
            &store,
            &format!("{}/part-0.parquet", rel::triplets_dir("train", "ghost")),
            1,
        );
        // An empty file among the log's (old rows list no files: it is checked as found).
        std::fs::write(
            store.triplets_dir("train", "old").join("part-9.parquet"),
            b"",
        )
        .unwrap();
        let r = run(&store, Level::Footers).await;
        let lines = r.problem_lines();
        assert_eq!(r.damaged.len(), 2, "{lines:?}");
        let old = &r
            .damaged
            .iter()
            .find(|v| v.log_id == "old")
            .unwrap()
            .problems;
        assert!(old
            .iter()
            .any(|p| p.kind == ProblemKind::Rows && p.detail.contains("21 frames rows")));
        assert!(old.iter().any(|p| p.kind == ProblemKind::Unexpected
            && p.file == "triplets/split=test/log=old/part-0.parquet"));
        assert!(old.iter().any(|p| p.kind == ProblemKind::Unreadable
            && p.file == "triplets/split=train/log=old/part-9.parquet"
            && p.detail.contains("0 bytes")));
        let ghost = r.damaged.iter().find(|v| v.log_id == "ghost").unwrap();
        assert_eq!(ghost.problems[0].kind, ProblemKind::Orphan);
        assert!(ghost.entry.is_none());
    }

    #[tokio::test]
    async fn damaged_embeddings_and_catalog_rows_are_found() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let entry = publish(&store, "a", true);
        publish(&store, "b", true);
        let stamp = crate::EmbeddingStamp {
            triplets: catalog_digest(&entry),
            model: "m".into(),
        };
        let mut w = crate::EmbeddingsWriter::create(&store, "m1", "a", &stamp).unwrap();
        let n = 3;
        let vectors = |v: f32| -> arrow::array::ArrayRef {
            Arc::new(
                arrow::array::FixedSizeListArray::try_new(
                    Arc::new(Field::new("item", DataType::Float32, false)),
                    128,
                    Arc::new(arrow::array::Float32Array::from(vec![v; n * 128])),
                    None,
                )
                .unwrap(),
            )
        };
        let batch = RecordBatch::try_new(
            mcrl_schemas::tables::embeddings_schema(),
            vec![
                Arc::new(arrow::array::StringArray::from(vec![
                    "a:0", "a:80", "a:160",
                ])),
                vectors(1.0),
                vectors(0.5),
                crate::embeddings::null_vectors(n).unwrap(),
            ],
        )
        .unwrap();
        w.write(&batch).unwrap();
        w.publish(&store).unwrap();
        assert!(run(&store, Level::Checksums).await.is_sound());

        let emb = store.embeddings_log_dir("m1", "a").join("part-0.parquet");
        flip(&emb, 10);
        std::fs::write(store.catalog_file("b"), b"not parquet").unwrap();
        let r = run(&store, Level::Checksums).await;
        let a = r.damaged.iter().find(|v| v.log_id == "a").unwrap();
        assert_eq!(a.damaged_models, vec!["m1"]);
        assert!(a.only_embeddings_damaged());
        assert_eq!(
            a.embedding_files("m1"),
            vec!["embeddings/model=m1/log=a/part-0.parquet"]
        );
        let b = r.damaged.iter().find(|v| v.log_id == "b").unwrap();
        assert_eq!(b.problems[0].kind, ProblemKind::Catalog);
        assert_eq!(b.problems[0].file, "logs/part-b.parquet");
        assert!(!b.only_embeddings_damaged());
    }

    #[tokio::test]
    async fn a_quarantine_moves_the_log_out_and_records_it() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        publish(&store, "a", true);
        publish(&store, "b", true);
        let trip = store.triplets_dir("train", "a").join("part-0.parquet");
        flip(&trip, 30);
        let remote = Remote::local(store.root()).unwrap();
        let r = verify(&remote, "test", Level::Checksums, 2).await.unwrap();
        let v = &r.damaged[0];
        assert_eq!(v.files.len(), 3);
        let record = quarantine(&remote, v, &v.files).await.unwrap();
        assert_eq!(record.moved.len(), 3);
        assert_eq!(
            record.moved[0].from, "logs/part-a.parquet",
            "the catalog row first"
        );
        assert!(record.catalog_row.is_some());
        let folder = store.root().join(&record.folder);
        assert!(folder.starts_with(store.root().join("_quarantine/a")));
        assert!(folder
            .join("triplets/split=train/log=a/part-0.parquet")
            .is_file());
        let json: serde_json::Value =
            serde_json::from_slice(&std::fs::read(folder.join("quarantine.json")).unwrap())
                .unwrap();
        assert_eq!(json["log_id"], "a");
        assert_eq!(json["problems"][0]["kind"], "checksum");
        assert!(store.catalog_entry("a").unwrap().is_none());
        let after = verify(&remote, "test", Level::Checksums, 2).await.unwrap();
        assert!(after.is_sound(), "{:?}", after.problem_lines());
        assert_eq!(after.logs, 1);
    }
}
