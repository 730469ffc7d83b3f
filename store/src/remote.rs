//! Object storage as the store: the same Hive-partitioned tree (SPEC §5) under
//! `s3://bucket/prefix`, reached through the `object_store` crate (the copy DataFusion uses).
//!
//! Every command keeps working on a local folder; this module moves whole logs and folders
//! between that folder and the bucket:
//!
//! - [`Remote::push_log`] uploads a log that a local ingest published under
//!   `<prefix>/_staging/<unique>/`, copies it to its final keys, deletes the log's old keys,
//!   and puts its catalog row `logs/part-<log_id>.parquet` **last**. The catalog is therefore
//!   the list of complete logs: a reader that lists it never sees half a log, and a push that
//!   dies leaves a log without catalog row, which the next ingest redoes.
//! - [`Remote::pull`] mirrors tables into a local cache, skipping files whose size and ETag
//!   match what was downloaded before (serve, train, embed, eval read the cache).
//! - [`Remote::push_dir`] replaces a remote folder (a log's embeddings, a model folder) by a
//!   local one the same way: temporary prefix, final keys, then the old keys go.
//! - `mcrl-sql` opens the tables for SQL directly on the bucket, with no download.
//!
//! Credentials and endpoint come from the usual AWS environment variables
//! (`AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, `AWS_SESSION_TOKEN`, `AWS_REGION`,
//! `AWS_ENDPOINT_URL` for S3-compatible servers, `AWS_ALLOW_HTTP=true` for plain http).

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use ::url::Url;
use futures::{StreamExt, TryStreamExt};
use mcrl_schemas::tables::{EMBEDDINGS, FRAMES, LOGS, MODELS, PART_LOG, TRIPLETS};
use object_store::aws::AmazonS3Builder;
use object_store::buffered::BufWriter;
use object_store::path::Path as ObjectPath;
/// An object as listed by [`Remote::list`].
pub use object_store::ObjectMeta;
use object_store::{ObjectStore, ObjectStoreExt, PutPayload};
use serde::{Deserialize, Serialize};
use tokio::io::AsyncWriteExt;

use crate::error::StoreError;
use crate::layout::{rel, Store, STAGING};
use crate::url::StoreUrl;

/// Every table of the store, in the order a pull fetches them (the catalog last).
pub const ALL_TABLES: [&str; 5] = [FRAMES, TRIPLETS, EMBEDDINGS, MODELS, LOGS];

/// Files above this size are uploaded in parts (S3 parts must be at least 5 MiB).
pub const MULTIPART_THRESHOLD: u64 = 32 * 1024 * 1024;

/// Staging prefixes older than this are taken for leftovers of dead pushes.
pub const STALE_STAGING_AGE: Duration = Duration::from_secs(24 * 3600);

/// The local file, under the cache root, that remembers what a pull downloaded.
const PULL_MANIFEST: &str = "_pull_manifest.json";

static UNIQUE: AtomicU64 = AtomicU64::new(0);

/// A store in object storage: an object store, its URL and the key prefix of the store root.
#[derive(Clone, Debug)]
pub struct Remote {
    store: Arc<dyn ObjectStore>,
    /// The URL the object store is registered under for DataFusion (`s3://bucket`).
    base: Url,
    /// Keys of the store root, without leading or trailing `/` (may be empty).
    prefix: String,
    multipart_threshold: u64,
}

/// What a push moved.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct PushReport {
    pub files: usize,
    pub bytes: u64,
    /// Keys of an earlier version that were deleted.
    pub removed: usize,
}

/// What a pull moved.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct PullReport {
    pub downloaded: usize,
    pub bytes: u64,
    /// Files already in the cache with the same size and ETag.
    pub unchanged: usize,
    /// Local files that are no longer in the bucket and were removed from the cache.
    pub removed: usize,
}

impl Remote {
    /// Connects to the bucket of an `s3://` store with the AWS environment variables.
    pub fn from_url(url: &StoreUrl) -> Result<Remote, StoreError> {
        let StoreUrl::S3 { bucket, prefix } = url else {
            return Err(StoreError::Invalid(format!(
                "store {url} is a local folder, not object storage"
            )));
        };
        let s3 = AmazonS3Builder::from_env()
            .with_bucket_name(bucket)
            .build()
            .map_err(|source| StoreError::Remote {
                action: "cannot set up the S3 client for",
                url: url.to_string(),
                source: Box::new(source),
            })?;
        let base = Url::parse(&format!("s3://{bucket}"))
            .map_err(|e| StoreError::Invalid(format!("store {url}: bad bucket URL: {e}")))?;
        Ok(Remote::with_store(Arc::new(s3), base, prefix))
    }

    /// A store in any object store (tests use `InMemory`); `base` is the URL it answers to,
    /// such as `memory://test`.
    pub fn with_store(store: Arc<dyn ObjectStore>, base: Url, prefix: &str) -> Remote {
        Remote {
            store,
            base,
            prefix: prefix.trim_matches('/').to_string(),
            multipart_threshold: MULTIPART_THRESHOLD,
        }
    }

    /// Uploads files larger than `bytes` in parts (for tests of the multipart path).
    pub fn with_multipart_threshold(mut self, bytes: u64) -> Remote {
        self.multipart_threshold = bytes;
        self
    }

    /// The object store (to list or read keys directly).
    pub fn object_store(&self) -> &Arc<dyn ObjectStore> {
        &self.store
    }

    /// The bucket's URL (`s3://bucket`), under which a DataFusion session registers
    /// [`Remote::object_store`] to read the tables in place.
    pub fn base_url(&self) -> &Url {
        &self.base
    }

    /// `s3://bucket/prefix`.
    pub fn url(&self) -> String {
        self.url_of("")
    }

    pub(crate) fn url_of(&self, rel: &str) -> String {
        let base = self.base.as_str().trim_end_matches('/');
        let key = self.key(rel);
        if key.as_ref().is_empty() {
            base.to_string()
        } else {
            format!("{base}/{key}")
        }
    }

    /// The key of a path relative to the store root.
    pub fn key(&self, rel: &str) -> ObjectPath {
        let rel = rel.trim_matches('/');
        match (self.prefix.is_empty(), rel.is_empty()) {
            (true, _) => ObjectPath::from(rel),
            (false, true) => ObjectPath::from(self.prefix.as_str()),
            (false, false) => ObjectPath::from(format!("{}/{rel}", self.prefix)),
        }
    }

    /// The path relative to the store root of a key under it.
    fn rel_of(&self, key: &ObjectPath) -> Option<String> {
        let key = key.as_ref();
        if self.prefix.is_empty() {
            return Some(key.to_string());
        }
        key.strip_prefix(self.prefix.as_str())?
            .strip_prefix('/')
            .map(str::to_string)
    }

    fn err(
        &self,
        action: &'static str,
        key: &ObjectPath,
    ) -> impl FnOnce(object_store::Error) -> StoreError {
        let url = {
            let base = self.base.as_str().trim_end_matches('/');
            format!("{base}/{key}")
        };
        move |source| StoreError::Remote {
            action,
            url,
            source: Box::new(source),
        }
    }

    /// Every object under `rel` (recursively), keyed by its path relative to the store root.
    pub async fn list(&self, rel: &str) -> Result<BTreeMap<String, ObjectMeta>, StoreError> {
        let key = self.key(rel);
        let metas: Vec<ObjectMeta> = self
            .store
            .list(Some(&key))
            .try_collect()
            .await
            .map_err(self.err("cannot list", &key))?;
        Ok(metas
            .into_iter()
            .filter_map(|m| self.rel_of(&m.location).map(|rel| (rel, m)))
            .collect())
    }

    /// The sub-folders directly under `rel`, relative to the store root.
    async fn list_dirs(&self, rel: &str) -> Result<Vec<String>, StoreError> {
        let key = self.key(rel);
        let listing = self
            .store
            .list_with_delimiter(Some(&key))
            .await
            .map_err(self.err("cannot list", &key))?;
        Ok(listing
            .common_prefixes
            .iter()
            .filter_map(|p| self.rel_of(p))
            .collect())
    }

    async fn upload(&self, file: &Path, key: &ObjectPath) -> Result<u64, StoreError> {
        let len = std::fs::metadata(file)
            .map_err(StoreError::io("cannot read", file))?
            .len();
        if len <= self.multipart_threshold {
            let bytes = tokio::fs::read(file)
                .await
                .map_err(StoreError::io("cannot read", file))?;
            self.store
                .put(key, PutPayload::from(bytes))
                .await
                .map_err(self.err("cannot upload to", key))?;
        } else {
            let part = self
                .multipart_threshold
                .clamp(5 * 1024 * 1024, 64 * 1024 * 1024);
            let mut writer =
                BufWriter::with_capacity(self.store.clone(), key.clone(), part as usize);
            let mut reader = tokio::fs::File::open(file)
                .await
                .map_err(StoreError::io("cannot read", file))?;
            let copied = tokio::io::copy(&mut reader, &mut writer).await;
            let finished = match copied {
                Ok(_) => writer.shutdown().await,
                Err(e) => Err(e),
            };
            if let Err(e) = finished {
                let _ = writer.abort().await;
                return Err(StoreError::Io {
                    action: "cannot upload",
                    path: file.to_path_buf(),
                    source: e,
                });
            }
        }
        Ok(len)
    }

    /// Downloads one object (as listed by [`Remote::list`]) to `dest`, through a temporary file
    /// beside it, so `dest` appears whole. Returns the bytes read.
    pub async fn download(&self, meta: &ObjectMeta, dest: &Path) -> Result<u64, StoreError> {
        let parent = dest.parent().ok_or_else(|| {
            StoreError::Invalid(format!("{} has no parent folder", dest.display()))
        })?;
        std::fs::create_dir_all(parent).map_err(StoreError::io("cannot create", parent))?;
        let name = dest
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        let tmp = parent.join(format!(".{name}.pull-{}", std::process::id()));
        let result = async {
            let mut stream = self
                .store
                .get(&meta.location)
                .await
                .map_err(self.err("cannot download", &meta.location))?
                .into_stream();
            let mut out = tokio::fs::File::create(&tmp)
                .await
                .map_err(StoreError::io("cannot create", &tmp))?;
            let mut bytes = 0u64;
            while let Some(chunk) = stream.next().await {
                let chunk = chunk.map_err(self.err("cannot download", &meta.location))?;
                bytes += chunk.len() as u64;
                out.write_all(&chunk)
                    .await
                    .map_err(StoreError::io("cannot write", &tmp))?;
            }
            out.sync_all()
                .await
                .map_err(StoreError::io("cannot sync", &tmp))?;
            std::fs::rename(&tmp, dest).map_err(StoreError::io("cannot publish", dest))?;
            Ok(bytes)
        }
        .await;
        if result.is_err() {
            let _ = std::fs::remove_file(&tmp);
        }
        result
    }

    async fn delete_keys(&self, keys: Vec<ObjectPath>) -> Result<usize, StoreError> {
        let n = keys.len();
        if n == 0 {
            return Ok(0);
        }
        let first = keys[0].clone();
        let stream = futures::stream::iter(keys.into_iter().map(Ok)).boxed();
        let _: Vec<ObjectPath> = self
            .store
            .delete_stream(stream)
            .try_collect()
            .await
            .map_err(self.err("cannot delete", &first))?;
        Ok(n)
    }

    fn staging_rel(&self, label: &str) -> String {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|h| h.trim().to_string())
            .unwrap_or_else(|_| "host".into());
        let safe = |s: &str| -> String {
            s.chars()
                .map(|c| {
                    if c.is_ascii_alphanumeric() || c == '_' || c == '-' {
                        c
                    } else {
                        '_'
                    }
                })
                .collect()
        };
        format!(
            "{STAGING}/{}.{}.{nanos}.{}.{}",
            safe(&host),
            std::process::id(),
            UNIQUE.fetch_add(1, Ordering::Relaxed),
            safe(label)
        )
    }

    /// Uploads `files` (`(path relative to the root, local file)`) to their final keys through a
    /// staging prefix, then deletes the keys of `old` that the new files did not overwrite.
    async fn replace_through_staging(
        &self,
        label: &str,
        files: &[(String, PathBuf)],
        old: BTreeMap<String, ObjectMeta>,
        before_copy: Option<ObjectPath>,
    ) -> Result<PushReport, StoreError> {
        let staging = self.staging_rel(label);
        let mut report = PushReport::default();
        let mut staged = Vec::with_capacity(files.len());
        let uploaded: Result<(), StoreError> = async {
            for (rel, path) in files {
                let key = self.key(&format!("{staging}/{rel}"));
                staged.push(key.clone());
                report.bytes += self.upload(path, &key).await?;
                report.files += 1;
            }
            if let Some(key) = before_copy {
                self.delete_keys(vec![key]).await?;
            }
            for (rel, _) in files {
                let from = self.key(&format!("{staging}/{rel}"));
                let to = self.key(rel);
                self.store
                    .copy(&from, &to)
                    .await
                    .map_err(self.err("cannot copy into place", &to))?;
            }
            Ok(())
        }
        .await;
        // The staging keys go whatever happened; a failed delete is left to the stale sweep.
        let cleaned = self.delete_keys(staged).await;
        uploaded?;
        cleaned?;
        let new: HashSet<&str> = files.iter().map(|(rel, _)| rel.as_str()).collect();
        let stale: Vec<ObjectPath> = old
            .into_iter()
            .filter(|(rel, _)| !new.contains(rel.as_str()))
            .map(|(_, meta)| meta.location)
            .collect();
        report.removed = self.delete_keys(stale).await?;
        Ok(report)
    }

    /// Pushes one log that a local ingest published in `local`: its frames and triplets, then
    /// its catalog row last (see the module documentation).
    pub async fn push_log(&self, local: &Store, log_id: &str) -> Result<PushReport, StoreError> {
        let entry = local.catalog_entry(log_id)?.ok_or_else(|| {
            StoreError::Invalid(format!(
                "log {log_id} has no catalog row in {}; only published logs can be pushed to {}",
                local.root().display(),
                self.url()
            ))
        })?;
        let mut files = Vec::new();
        for dir in [
            local.frames_dir(log_id),
            local.triplets_dir(&entry.split, log_id),
        ] {
            for file in walk_files(&dir)? {
                files.push((relative(local.root(), &file)?, file));
            }
        }
        let mut old = self.list(&rel::frames_dir(log_id)).await?;
        for split_dir in self.list_dirs(TRIPLETS).await? {
            old.extend(
                self.list(&format!("{split_dir}/{PART_LOG}={log_id}"))
                    .await?,
            );
        }
        let catalog_rel = rel::catalog_file(log_id);
        let catalog_key = self.key(&catalog_rel);
        // The old catalog row goes before any final key changes, so that a push that dies from
        // there on leaves a log that readers skip and the next ingest redoes.
        let mut report = self
            .replace_through_staging(log_id, &files, old, Some(catalog_key.clone()))
            .await?;
        report.bytes += self
            .upload(&local.catalog_file(log_id), &catalog_key)
            .await?;
        report.files += 1;
        Ok(report)
    }

    /// Replaces the remote folder `dest_rel` (relative to the store root, e.g.
    /// `embeddings/model=m1` or `models/m1`) by the files of the local folder `dir`.
    pub async fn push_dir(&self, dir: &Path, dest_rel: &str) -> Result<PushReport, StoreError> {
        let dest_rel = dest_rel.trim_matches('/');
        if dest_rel.is_empty() || dest_rel.split('/').any(|p| p.is_empty() || p == "..") {
            return Err(StoreError::Invalid(format!(
                "cannot push {} to {:?} under {}: the destination must be a folder inside the store",
                dir.display(),
                dest_rel,
                self.url()
            )));
        }
        let mut files = Vec::new();
        for file in walk_files(dir)? {
            let inner = relative(dir, &file)?;
            files.push((format!("{dest_rel}/{inner}"), file));
        }
        if files.is_empty() {
            return Err(StoreError::Invalid(format!(
                "{} holds no files to push to {}",
                dir.display(),
                self.url_of(dest_rel)
            )));
        }
        let old = self.list(dest_rel).await?;
        self.replace_through_staging(dest_rel, &files, old, None)
            .await
    }

    /// Pushes the embeddings of `model_id` for `logs` from the local store, one log folder at
    /// a time (each replaced whole, as locally). A log without local embeddings has its remote
    /// ones deleted (its triplets are gone).
    pub async fn push_embeddings(
        &self,
        local: &Store,
        model_id: &str,
        logs: &[String],
    ) -> Result<PushReport, StoreError> {
        let mut report = PushReport::default();
        for log in logs {
            let dir = local.embeddings_log_dir(model_id, log);
            let dest = rel::embeddings_log_dir(model_id, log);
            let one = if walk_files(&dir)?.is_empty() {
                let old: Vec<ObjectPath> = self
                    .list(&dest)
                    .await?
                    .into_values()
                    .map(|m| m.location)
                    .collect();
                PushReport {
                    removed: self.delete_keys(old).await?,
                    ..PushReport::default()
                }
            } else {
                self.push_dir(&dir, &dest).await?
            };
            report.files += one.files;
            report.bytes += one.bytes;
            report.removed += one.removed;
        }
        // Files directly under the model's folder are the single-folder layout that a local
        // embed migrated; they would come back with the next pull.
        let model_key = self.key(&rel::embeddings_dir(model_id));
        let legacy: Vec<ObjectPath> = self
            .store
            .list_with_delimiter(Some(&model_key))
            .await
            .map_err(self.err("cannot list", &model_key))?
            .objects
            .into_iter()
            .map(|m| m.location)
            .collect();
        report.removed += self.delete_keys(legacy).await?;
        Ok(report)
    }

    /// Pushes the model folder of `model_id` from the local store.
    pub async fn push_model(
        &self,
        local: &Store,
        model_id: &str,
    ) -> Result<PushReport, StoreError> {
        self.push_dir(&local.model_dir(model_id), &rel::model_dir(model_id))
            .await
    }

    /// Mirrors `tables` of the bucket into the local store `local` (the catalog last); files
    /// whose size and ETag match the last download are kept, files gone from the bucket are
    /// removed from the cache.
    pub async fn pull(&self, local: &Store, tables: &[&str]) -> Result<PullReport, StoreError> {
        let mut tables: Vec<&str> = tables.to_vec();
        tables.sort_by_key(|t| *t == LOGS);
        let manifest_path = local.root().join(PULL_MANIFEST);
        let mut manifest = Manifest::load(&manifest_path);
        let mut report = PullReport::default();
        for table in tables {
            let remote: BTreeMap<String, ObjectMeta> = self
                .list(table)
                .await?
                .into_iter()
                .filter(|(rel, _)| !is_hidden(rel))
                .collect();
            for (rel, meta) in &remote {
                let dest = local.root().join(rel);
                let want = Seen {
                    size: meta.size,
                    e_tag: meta.e_tag.clone(),
                };
                let local_size = std::fs::metadata(&dest).map(|m| m.len()).ok();
                if local_size == Some(meta.size) && manifest.files.get(rel) == Some(&want) {
                    report.unchanged += 1;
                    continue;
                }
                report.bytes += self.download(meta, &dest).await?;
                report.downloaded += 1;
                manifest.files.insert(rel.clone(), want);
            }
            let table_dir = local.table_dir(table);
            for file in walk_files(&table_dir)? {
                let rel = relative(local.root(), &file)?;
                if !remote.contains_key(&rel) {
                    std::fs::remove_file(&file).map_err(StoreError::io("cannot remove", &file))?;
                    manifest.files.remove(&rel);
                    report.removed += 1;
                }
            }
            prune_empty_dirs(&table_dir);
        }
        manifest.save(&manifest_path)?;
        Ok(report)
    }

    /// Deletes staging keys older than `max_age` (left by pushes that died).
    pub async fn clean_stale_staging(&self, max_age: Duration) -> Result<usize, StoreError> {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs() as i64)
            .unwrap_or(0);
        let stale: Vec<ObjectPath> = self
            .list(STAGING)
            .await?
            .into_values()
            .filter(|m| now - m.last_modified.timestamp() >= max_age.as_secs() as i64)
            .map(|m| m.location)
            .collect();
        self.delete_keys(stale).await
    }
}

/// Opens the local folder a command works in: the store itself for a local `url`, or a work
/// folder (`work_dir`, else [`default_work_dir`]) for an `s3://` store, returned with the
/// [`Remote`] to pull from and push to. Nothing is pulled yet.
///
/// ```no_run
/// # async fn f() -> Result<(), mcrl_store::StoreError> {
/// let (store, remote) = mcrl_store::prepare_local("s3://fleet/store", None)?;
/// if let Some(remote) = &remote {
///     remote.pull(&store, &mcrl_store::ALL_TABLES).await?;
/// }
/// # Ok(()) }
/// ```
pub fn prepare_local(
    url: &str,
    work_dir: Option<&Path>,
) -> Result<(Store, Option<Remote>), StoreError> {
    match StoreUrl::parse(url)? {
        StoreUrl::Local(path) => Ok((Store::open(path)?, None)),
        parsed => {
            let remote = Remote::from_url(&parsed)?;
            let dir = match work_dir {
                Some(dir) => dir.to_path_buf(),
                None => default_work_dir(&parsed),
            };
            Ok((Store::open(dir)?, Some(remote)))
        }
    }
}

/// `$MCRL_CACHE_DIR`, else `$XDG_CACHE_HOME/mcrl`, else `~/.cache/mcrl`, joined with a folder
/// named after the bucket and a hash of the URL.
pub fn default_work_dir(url: &StoreUrl) -> PathBuf {
    let env = |k: &str| {
        std::env::var_os(k)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    };
    let root = env("MCRL_CACHE_DIR")
        .or_else(|| env("XDG_CACHE_HOME").map(|d| d.join("mcrl")))
        .or_else(|| env("HOME").map(|d| d.join(".cache/mcrl")))
        .unwrap_or_else(|| std::env::temp_dir().join("mcrl-cache"));
    let text = url.to_string();
    let hash = blake3::hash(text.as_bytes()).to_hex();
    let bucket = match url {
        StoreUrl::S3 { bucket, .. } => bucket.as_str(),
        StoreUrl::Local(_) => "local",
    };
    root.join(format!("s3-{bucket}-{}", &hash.as_str()[..16]))
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
struct Seen {
    size: u64,
    e_tag: Option<String>,
}

#[derive(Default, Serialize, Deserialize)]
struct Manifest {
    files: HashMap<String, Seen>,
}

impl Manifest {
    /// A missing or unreadable manifest only costs a fresh download.
    fn load(path: &Path) -> Manifest {
        std::fs::read(path)
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or_default()
    }

    fn save(&self, path: &Path) -> Result<(), StoreError> {
        let tmp = path.with_extension(format!("json.{}", std::process::id()));
        let text = serde_json::to_vec(self)
            .map_err(|e| StoreError::Invalid(format!("cannot encode {}: {e}", path.display())))?;
        std::fs::write(&tmp, text).map_err(StoreError::io("cannot write", &tmp))?;
        std::fs::rename(&tmp, path).map_err(StoreError::io("cannot write", path))
    }
}

/// A path segment starting with `_` or `.` (staging, temporary files) is never data.
fn is_hidden(rel: &str) -> bool {
    rel.split('/')
        .any(|p| p.starts_with('_') || p.starts_with('.'))
}

/// `file` relative to `root`, with `/` separators.
fn relative(root: &Path, file: &Path) -> Result<String, StoreError> {
    let rel = file.strip_prefix(root).map_err(|_| {
        StoreError::Invalid(format!(
            "{} is not inside {}",
            file.display(),
            root.display()
        ))
    })?;
    let parts: Option<Vec<&str>> = rel.iter().map(|p| p.to_str()).collect();
    parts
        .map(|p| p.join("/"))
        .ok_or_else(|| StoreError::Invalid(format!("{} is not a UTF-8 path", file.display())))
}

/// Every regular file under `dir` (recursively, sorted), skipping hidden and underscore names.
fn walk_files(dir: &Path) -> Result<Vec<PathBuf>, StoreError> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let entries = match std::fs::read_dir(&d) {
            Ok(entries) => entries,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
            Err(e) => return Err(StoreError::io("cannot list", &d)(e)),
        };
        for entry in entries {
            let entry = entry.map_err(StoreError::io("cannot list", &d))?;
            let name = entry.file_name();
            let name = name.to_string_lossy();
            if name.starts_with('.') || name.starts_with('_') {
                continue;
            }
            let kind = entry
                .file_type()
                .map_err(StoreError::io("cannot list", &d))?;
            if kind.is_dir() {
                stack.push(entry.path());
            } else if kind.is_file() {
                out.push(entry.path());
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Removes the empty folders under `dir` (not `dir` itself); errors only leave a folder behind.
fn prune_empty_dirs(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        if entry.file_type().is_ok_and(|t| t.is_dir()) {
            let path = entry.path();
            prune_empty_dirs(&path);
            let _ = std::fs::remove_dir(&path);
        }
    }
}

#[cfg(test)]
mod tests;
