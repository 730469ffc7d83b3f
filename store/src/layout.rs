//! Where things live under a store root: table folders, partition folders, model folders and
//! the staging area that makes publication atomic. This file (with `mcrl-schemas` for the
//! names) is the only place that spells the layout of SPEC §5; every other crate asks a
//! [`Store`] for a path, locally, or [`rel`] for the same path relative to a bucket prefix.

use std::path::{Path, PathBuf};

use mcrl_schemas::tables::{
    DYNAMICS, EMBEDDINGS, FRAMES, LOGS, MODELS, PART_LOG, PART_MODEL, PART_SPLIT, TRIPLETS,
};

use crate::error::StoreError;

/// Name of the folder (under the root) where work in progress is written before it is renamed
/// into place. Its leading underscore keeps Parquet engines from listing it.
pub const STAGING: &str = "_staging";

/// Name of the folder (under the root) where `mcrl ingest --watch` keeps its own state; like
/// [`STAGING`], its underscore hides it from Parquet engines.
pub const WATCH: &str = "_watch";

/// A store rooted at a local folder.
#[derive(Clone, Debug)]
pub struct Store {
    root: PathBuf,
}

impl Store {
    /// Opens (and creates, if needed) a store at `root`. A `file://` prefix is accepted.
    pub fn open(root: impl AsRef<Path>) -> Result<Store, StoreError> {
        let root = root.as_ref();
        let root = match root.to_str().and_then(|s| s.strip_prefix("file://")) {
            Some(stripped) => PathBuf::from(stripped),
            None => root.to_path_buf(),
        };
        if let Some(s) = root.to_str() {
            if s.contains("://") {
                return Err(StoreError::Invalid(format!(
                    "store {s}: Store::open takes a local folder; open object storage with \
                     mcrl_store::prepare_local (a local work folder and the remote)"
                )));
            }
        }
        for dir in [LOGS, FRAMES, TRIPLETS, EMBEDDINGS, MODELS, STAGING] {
            let path = root.join(dir);
            std::fs::create_dir_all(&path).map_err(StoreError::io("cannot create", &path))?;
        }
        Ok(Store { root })
    }

    /// A store rooted at `root`, without touching the disk (readers that must not create
    /// folders, and stores that tests or other tools wrote).
    pub fn at(root: impl AsRef<Path>) -> Store {
        Store {
            root: root.as_ref().to_path_buf(),
        }
    }

    /// Opens an existing store without creating anything (for readers).
    pub fn open_existing(root: impl AsRef<Path>) -> Result<Store, StoreError> {
        let root = root.as_ref();
        if !root.join(LOGS).is_dir() && !root.join(EMBEDDINGS).is_dir() {
            return Err(StoreError::Invalid(format!(
                "{} is not an mcrl store (no logs/ or embeddings/ folder); run `mcrl ingest --store {}` first",
                root.display(),
                root.display()
            )));
        }
        Ok(Store {
            root: root.to_path_buf(),
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn table_dir(&self, table: &str) -> PathBuf {
        self.root.join(table)
    }

    pub fn staging_dir(&self) -> PathBuf {
        self.root.join(STAGING)
    }

    /// The local path of a path relative to the root (`/`-separated, as [`rel`] makes them).
    fn local(&self, rel: String) -> PathBuf {
        self.root.join(rel)
    }

    /// `logs/part-<log_id>.parquet`: the catalog row of one log.
    pub fn catalog_file(&self, log_id: &str) -> PathBuf {
        self.local(rel::catalog_file(log_id))
    }

    pub fn frames_dir(&self, log_id: &str) -> PathBuf {
        self.local(rel::frames_dir(log_id))
    }

    pub fn triplets_split_dir(&self, split: &str) -> PathBuf {
        self.local(rel::triplets_split_dir(split))
    }

    pub fn triplets_dir(&self, split: &str, log_id: &str) -> PathBuf {
        self.local(rel::triplets_dir(split, log_id))
    }

    /// `embeddings/model=<model_id>`: one folder per log below it (SPEC §5).
    pub fn embeddings_dir(&self, model_id: &str) -> PathBuf {
        self.local(rel::embeddings_dir(model_id))
    }

    /// `embeddings/model=<model_id>/log=<log_id>`: one log's embeddings, published whole.
    pub fn embeddings_log_dir(&self, model_id: &str, log_id: &str) -> PathBuf {
        self.local(rel::embeddings_log_dir(model_id, log_id))
    }

    pub fn model_dir(&self, model_id: &str) -> PathBuf {
        self.local(rel::model_dir(model_id))
    }

    /// `dynamics/model=<model_id>`; see [`Store::dynamics`] for the folder's files.
    pub fn dynamics_dir(&self, model_id: &str) -> PathBuf {
        self.local(rel::dynamics_dir(model_id))
    }

    /// `dynamics/model=<model_id>/predictions`, one `log=<id>` folder per test log.
    pub fn predictions_dir(&self, model_id: &str) -> PathBuf {
        self.local(rel::predictions_dir(model_id))
    }

    /// `_watch/`: where `mcrl ingest --watch` keeps its failures and incoming copies.
    /// `segmentation/model=<id>/`: a freespace segmentation model (SPEC §9).
    pub fn segmentation_dir(&self, model_id: &str) -> PathBuf {
        self.root.join(rel::segmentation_dir(model_id))
    }

    pub fn watch_dir(&self) -> PathBuf {
        self.local(rel::watch_dir())
    }

    /// The splits present in the triplets table.
    pub fn splits(&self) -> Result<Vec<String>, StoreError> {
        partition_values(&self.table_dir(TRIPLETS), PART_SPLIT)
    }

    /// Every triplets folder of a log, whatever its split (a log changes split when a split file
    /// changes, and its old folder must go).
    pub fn triplets_dirs_of_log(&self, log_id: &str) -> Result<Vec<PathBuf>, StoreError> {
        let mut dirs = Vec::new();
        for split in self.splits()? {
            let dir = self.triplets_dir(&split, log_id);
            if dir.is_dir() {
                dirs.push(dir);
            }
        }
        Ok(dirs)
    }

    /// `(split, log_id, parquet file)` for every triplet shard, in a stable order. `splits`
    /// empty means all splits.
    pub fn triplet_files(
        &self,
        splits: &[String],
    ) -> Result<Vec<(String, String, PathBuf)>, StoreError> {
        let mut out = Vec::new();
        for split in self.splits()? {
            if !splits.is_empty() && !splits.contains(&split) {
                continue;
            }
            let split_dir = self.triplets_split_dir(&split);
            for log_id in partition_values(&split_dir, PART_LOG)? {
                for file in parquet_files(&self.triplets_dir(&split, &log_id))? {
                    out.push((split.clone(), log_id.clone(), file));
                }
            }
        }
        Ok(out)
    }

    /// Models that have embeddings in the store.
    pub fn embedding_models(&self) -> Result<Vec<String>, StoreError> {
        partition_values(&self.table_dir(EMBEDDINGS), PART_MODEL)
    }

    /// Logs that have embeddings of `model_id`.
    pub fn embedded_logs(&self, model_id: &str) -> Result<Vec<String>, StoreError> {
        partition_values(&self.embeddings_dir(model_id), PART_LOG)
    }

    /// Every log with triplets, with its split(s) and shards, sorted by log id. (A log is in
    /// one split; two only when a publish that moved it was cut short.)
    pub fn triplet_logs(&self) -> Result<Vec<TripletLog>, StoreError> {
        let mut logs: std::collections::BTreeMap<String, TripletLog> = Default::default();
        for split in self.splits()? {
            for log_id in partition_values(&self.triplets_split_dir(&split), PART_LOG)? {
                let files = parquet_files(&self.triplets_dir(&split, &log_id))?;
                if files.is_empty() {
                    continue;
                }
                let log = logs.entry(log_id.clone()).or_insert_with(|| TripletLog {
                    log_id,
                    splits: Vec::new(),
                    files: Vec::new(),
                });
                log.splits.push(split.clone());
                log.files.extend(files);
            }
        }
        Ok(logs.into_values().collect())
    }
}

/// The triplet shards of one log.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TripletLog {
    pub log_id: String,
    pub splits: Vec<String>,
    pub files: Vec<PathBuf>,
}

/// The name of the `n`-th Parquet part file of a partition folder.
pub fn part_file_name(n: usize) -> String {
    format!("part-{n}.parquet")
}

/// Paths relative to the store root, `/`-separated: the keys under an object-store prefix and,
/// joined to a local root, the local paths.
pub mod rel {
    use super::*;

    pub fn catalog_file(log_id: &str) -> String {
        format!("{LOGS}/part-{log_id}.parquet")
    }

    pub fn frames_dir(log_id: &str) -> String {
        format!("{FRAMES}/{PART_LOG}={log_id}")
    }

    pub fn triplets_split_dir(split: &str) -> String {
        format!("{TRIPLETS}/{PART_SPLIT}={split}")
    }

    pub fn triplets_dir(split: &str, log_id: &str) -> String {
        format!("{TRIPLETS}/{PART_SPLIT}={split}/{PART_LOG}={log_id}")
    }

    pub fn embeddings_dir(model_id: &str) -> String {
        format!("{EMBEDDINGS}/{PART_MODEL}={model_id}")
    }

    pub fn embeddings_log_dir(model_id: &str, log_id: &str) -> String {
        format!("{EMBEDDINGS}/{PART_MODEL}={model_id}/{PART_LOG}={log_id}")
    }

    pub fn model_dir(model_id: &str) -> String {
        format!("{MODELS}/{model_id}")
    }

    /// `models/<model_id>/config.json`: the file whose presence makes a model folder a model.
    pub fn model_config_file(model_id: &str) -> String {
        format!("{}/{}", model_dir(model_id), crate::ModelDir::CONFIG)
    }

    /// `dynamics/model=<model_id>`: a dynamics predictor's model folder.
    pub fn dynamics_dir(model_id: &str) -> String {
        format!("{DYNAMICS}/{PART_MODEL}={model_id}")
    }

    /// `dynamics/model=<model_id>/predictions`: the predicted poses, one folder per log.
    pub fn predictions_dir(model_id: &str) -> String {
        format!("{}/predictions", dynamics_dir(model_id))
    }

    /// `log=<log_id>`: the partition folder of one log inside a per-log table folder.
    pub fn log_partition(log_id: &str) -> String {
        format!("{PART_LOG}={log_id}")
    }

    /// `_watch`: the state of `mcrl ingest --watch` (its failures and its incoming copies).
    pub fn segmentation_dir(model_id: &str) -> String {
        format!("segmentation/model={model_id}")
    }

    pub fn watch_dir() -> String {
        WATCH.to_string()
    }

    /// The value of a `key=value` path segment, if `segment` is one.
    pub fn partition_value<'a>(segment: &'a str, key: &str) -> Option<&'a str> {
        segment.strip_prefix(key)?.strip_prefix('=')
    }
}

/// The values `v` of the sub-folders `key=v` of `dir`, sorted. A missing folder has none.
pub fn partition_values(dir: &Path, key: &str) -> Result<Vec<String>, StoreError> {
    let prefix = format!("{key}=");
    let entries = match std::fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(StoreError::io("cannot list", dir)(e)),
    };
    let mut values = Vec::new();
    for entry in entries {
        let entry = entry.map_err(StoreError::io("cannot list", dir))?;
        let name = entry.file_name();
        if let Some(value) = name.to_str().and_then(|n| n.strip_prefix(&prefix)) {
            if entry.path().is_dir() {
                values.push(value.to_string());
            }
        }
    }
    values.sort();
    Ok(values)
}

/// The `*.parquet` files directly in `dir`, sorted; hidden and underscore files are skipped.
pub fn parquet_files(dir: &Path) -> Result<Vec<PathBuf>, StoreError> {
    let entries = match std::fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(StoreError::io("cannot list", dir)(e)),
    };
    let mut files = Vec::new();
    for entry in entries {
        let entry = entry.map_err(StoreError::io("cannot list", dir))?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if name.ends_with(".parquet") && !name.starts_with('.') && !name.starts_with('_') {
            files.push(entry.path());
        }
    }
    files.sort();
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_follows_the_contract() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        assert!(store
            .triplets_dir("train", "20210910_13")
            .ends_with("triplets/split=train/log=20210910_13"));
        assert!(store.frames_dir("x").ends_with("frames/log=x"));
        assert!(store.embeddings_dir("m1").ends_with("embeddings/model=m1"));
        std::fs::create_dir_all(store.triplets_dir("test", "b")).unwrap();
        std::fs::create_dir_all(store.triplets_dir("train", "a")).unwrap();
        std::fs::write(store.triplets_dir("train", "a").join("part-0.parquet"), b"").unwrap();
        assert_eq!(store.splits().unwrap(), vec!["test", "train"]);
        let files = store.triplet_files(&["train".into()]).unwrap();
        assert_eq!(files.len(), 1);
        assert_eq!(files[0].1, "a");
        assert!(Store::open("s3://bucket/x").is_err());
    }
}
