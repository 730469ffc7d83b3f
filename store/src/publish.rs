//! Atomic publication, the one way anything enters the store: a folder is written under
//! `_staging/<unique>/`, its files and the folder itself synced, and it is renamed into place
//! ([`replace_dir`]; an older folder is renamed aside first and removed after), then the parent
//! folder is synced so the rename survives a power cut. A log's frames, then its triplets, then
//! its catalog row last go in this way ([`LogStaging`]), and so do a log's embeddings and a
//! model's checkpoint. A reader therefore sees a folder whole or not at all, and a killed
//! writer leaves only a staging folder (removed by the next run) or a log without catalog row
//! (redone by the next run, which replaces its folders instead of adding to them).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use crate::error::StoreError;
use crate::layout::Store;

static STAGING_COUNTER: AtomicU64 = AtomicU64::new(0);

/// A fresh folder under `_staging/` whose name carries the owning process id, so that a later
/// run can tell leftovers of dead processes from work in progress.
pub struct StagedDir {
    path: PathBuf,
    keep: bool,
}

/// `<pid>.<host>.<nanos>.<n>.<label>`: unique, and tells [`clean_stale_staging`] its owner.
fn staging_name(label: &str) -> String {
    let n = STAGING_COUNTER.fetch_add(1, Ordering::Relaxed);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let safe: String = label
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    format!(
        "{}.{}.{nanos}.{n}.{safe}",
        std::process::id(),
        hostname_tag()
    )
}

impl StagedDir {
    pub fn new(store: &Store, label: &str) -> Result<StagedDir, StoreError> {
        let path = store.staging_dir().join(staging_name(label));
        std::fs::create_dir_all(&path).map_err(StoreError::io("cannot create", &path))?;
        Ok(StagedDir { path, keep: false })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Publishes the staged folder as `target` (replacing a folder there) with [`replace_dir`].
    pub fn publish(mut self, store: &Store, target: &Path) -> Result<(), StoreError> {
        let aside = store.staging_dir().join(staging_name("replaced"));
        replace_dir_via(&self.path, target, &aside)?;
        // The folder has become `target`; there is nothing left to remove.
        self.keep = true;
        Ok(())
    }

    /// Leave the folder on drop (for debugging).
    pub fn keep(&mut self) {
        self.keep = true;
    }
}

impl Drop for StagedDir {
    fn drop(&mut self) {
        if !self.keep {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

fn hostname_tag() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().replace('.', "_"))
        .unwrap_or_else(|_| "host".into())
}

/// Removes staging folders left by processes of this host that are no longer running.
pub fn clean_stale_staging(store: &Store) -> Result<usize, StoreError> {
    let dir = store.staging_dir();
    let entries = match std::fs::read_dir(&dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(StoreError::io("cannot list", &dir)(e)),
    };
    let host = hostname_tag();
    let mut removed = 0;
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().to_string();
        let mut parts = name.splitn(3, '.');
        let (Some(pid), Some(owner)) = (parts.next(), parts.next()) else {
            continue;
        };
        let Ok(pid) = pid.parse::<u32>() else {
            continue;
        };
        let alive = Path::new(&format!("/proc/{pid}")).exists();
        if owner == host && !alive && std::fs::remove_dir_all(entry.path()).is_ok() {
            removed += 1;
        }
    }
    Ok(removed)
}

/// Replaces `target` by `staged` with renames only: an existing target is first moved into the
/// staging area (`graveyard`) and deleted after the new one is in place.
pub fn replace_dir(staged: &Path, target: &Path, graveyard: &Path) -> Result<(), StoreError> {
    std::fs::create_dir_all(graveyard).map_err(StoreError::io("cannot create", graveyard))?;
    let grave = graveyard.join(format!(
        "old-{}",
        STAGING_COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    replace_dir_via(staged, target, &grave)
}

/// The atomic publish: syncs `staged` (its files must be synced already, as
/// [`crate::ParquetSink::finish`] does), moves an existing `target` to `aside` (a path that must
/// not exist; a leftover there is removed), renames `staged` to `target`, syncs the parent, and
/// removes `aside`. A crash between the two renames leaves the old folder at `aside`, which is
/// how a checkpoint keeps a fallback (see [`crate::ModelDir::checkpoint`]).
pub fn replace_dir_via(staged: &Path, target: &Path, aside: &Path) -> Result<(), StoreError> {
    sync_dir(Some(staged));
    if let Some(parent) = target.parent() {
        std::fs::create_dir_all(parent).map_err(StoreError::io("cannot create", parent))?;
    }
    if aside.exists() {
        std::fs::remove_dir_all(aside).map_err(StoreError::io("cannot remove", aside))?;
    }
    let moved = if target.exists() {
        std::fs::rename(target, aside).map_err(StoreError::io("cannot move aside", target))?;
        true
    } else {
        false
    };
    std::fs::rename(staged, target).map_err(StoreError::io("cannot publish", target))?;
    sync_dir(target.parent());
    if moved {
        let _ = std::fs::remove_dir_all(aside).or_else(|_| std::fs::remove_file(aside));
    }
    Ok(())
}

/// Removes a published folder by moving it into the graveyard first (so it vanishes at once).
pub fn retire_dir(target: &Path, graveyard: &Path) -> Result<(), StoreError> {
    if !target.exists() {
        return Ok(());
    }
    std::fs::create_dir_all(graveyard).map_err(StoreError::io("cannot create", graveyard))?;
    let grave = graveyard.join(format!(
        "retired-{}",
        STAGING_COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    std::fs::rename(target, &grave).map_err(StoreError::io("cannot move aside", target))?;
    sync_dir(target.parent());
    let _ = std::fs::remove_dir_all(&grave).or_else(|_| std::fs::remove_file(&grave));
    Ok(())
}

/// Syncs a folder's entries (so renames into or out of it are durable); best effort, since not
/// every file system can sync a directory.
pub fn sync_dir(dir: Option<&Path>) {
    if let Some(dir) = dir {
        if let Ok(f) = std::fs::File::open(dir) {
            if f.sync_all().is_ok() {
                record_sync(dir);
            }
        }
    }
}

/// Syncs a file's contents to disk (unlike [`sync_dir`], a failure here is an error: the file
/// would not survive a power cut).
pub fn sync_file(path: &Path) -> Result<(), StoreError> {
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(StoreError::io("cannot sync", path))?;
    record_sync(path);
    Ok(())
}

/// Writes `contents` to `path` so that a reader or a power cut sees the old file or the new one
/// whole: a synced temporary file beside it, renamed into place, the folder synced.
pub fn write_file_synced(path: &Path, contents: &[u8]) -> Result<(), StoreError> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, contents).map_err(StoreError::io("cannot write", &tmp))?;
    sync_file(&tmp)?;
    std::fs::rename(&tmp, path).map_err(StoreError::io("cannot rename into place", path))?;
    sync_dir(path.parent());
    Ok(())
}

#[cfg(test)]
thread_local! {
    /// What this thread has synced, in order, for tests that a write goes the durable way.
    static SYNCED: std::cell::RefCell<Vec<PathBuf>> = const { std::cell::RefCell::new(Vec::new()) };
}

fn record_sync(_path: &Path) {
    #[cfg(test)]
    SYNCED.with(|s| s.borrow_mut().push(_path.to_path_buf()));
}

/// The paths this thread synced since the last call (tests only).
#[cfg(test)]
pub(crate) fn take_synced() -> Vec<PathBuf> {
    SYNCED.with(|s| std::mem::take(&mut *s.borrow_mut()))
}

/// The staged output of one log: `frames/`, `triplets/` and `catalog.parquet` inside a
/// staging folder, published by [`LogStaging::publish`].
pub struct LogStaging {
    pub dir: StagedDir,
    pub log_id: String,
}

impl LogStaging {
    pub fn new(store: &Store, log_id: &str) -> Result<LogStaging, StoreError> {
        Ok(LogStaging {
            dir: StagedDir::new(store, log_id)?,
            log_id: log_id.to_string(),
        })
    }

    pub fn frames_dir(&self) -> PathBuf {
        self.dir.path().join("frames")
    }

    pub fn triplets_dir(&self) -> PathBuf {
        self.dir.path().join("triplets")
    }

    /// The frames file an ingest writes (one per log).
    pub fn frames_file(&self) -> PathBuf {
        self.frames_dir().join(crate::layout::part_file_name(0))
    }

    /// The triplets file an ingest writes (one per log).
    pub fn triplets_file(&self) -> PathBuf {
        self.triplets_dir().join(crate::layout::part_file_name(0))
    }

    pub fn catalog_file(&self) -> PathBuf {
        self.dir.path().join("catalog.parquet")
    }

    /// Publishes the staged log into `split`: retires the old catalog row and every old folder of
    /// the log (any split), renames the new frames and triplets in, and the catalog row last.
    pub fn publish(self, store: &Store, split: &str) -> Result<(), StoreError> {
        let graveyard = self.dir.path().join("graveyard");
        let catalog = store.catalog_file(&self.log_id);
        // The catalog row goes first, so that a crash from here on leaves a log that the next
        // run sees as not ingested and redoes.
        retire_file(&catalog, &graveyard)?;
        for old in store.triplets_dirs_of_log(&self.log_id)? {
            retire_dir(&old, &graveyard)?;
        }
        replace_dir(
            &self.frames_dir(),
            &store.frames_dir(&self.log_id),
            &graveyard,
        )?;
        let triplets = self.triplets_dir();
        if triplets.exists() {
            replace_dir(
                &triplets,
                &store.triplets_dir(split, &self.log_id),
                &graveyard,
            )?;
        }
        std::fs::rename(self.catalog_file(), &catalog)
            .map_err(StoreError::io("cannot publish", &catalog))?;
        sync_dir(catalog.parent());
        Ok(())
    }
}

fn retire_file(path: &Path, graveyard: &Path) -> Result<(), StoreError> {
    if !path.exists() {
        return Ok(());
    }
    std::fs::create_dir_all(graveyard).map_err(StoreError::io("cannot create", graveyard))?;
    let grave = graveyard.join("old-catalog.parquet");
    std::fs::rename(path, &grave).map_err(StoreError::io("cannot move aside", path))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn publish_replaces_old_folders_and_moves_splits() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        for (split, marker) in [("train", "one"), ("test", "two")] {
            let staging = LogStaging::new(&store, "log_a").unwrap();
            std::fs::create_dir_all(staging.frames_dir()).unwrap();
            std::fs::write(staging.frames_dir().join("part-0.parquet"), marker).unwrap();
            std::fs::create_dir_all(staging.triplets_dir()).unwrap();
            std::fs::write(staging.triplets_dir().join("part-0.parquet"), marker).unwrap();
            std::fs::write(staging.catalog_file(), marker).unwrap();
            staging.publish(&store, split).unwrap();
        }
        let frames = std::fs::read_to_string(store.frames_dir("log_a").join("part-0.parquet"));
        assert_eq!(frames.unwrap(), "two");
        assert!(!store.triplets_dir("train", "log_a").exists());
        assert!(store.triplets_dir("test", "log_a").exists());
        assert_eq!(
            std::fs::read_to_string(store.catalog_file("log_a")).unwrap(),
            "two"
        );
        // Nothing is left in staging once published.
        assert_eq!(std::fs::read_dir(store.staging_dir()).unwrap().count(), 0);
    }

    #[test]
    fn stale_staging_of_dead_processes_is_removed() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let dead = store
            .staging_dir()
            .join(format!("4000000000.{}.1.0.x", hostname_tag()));
        std::fs::create_dir_all(&dead).unwrap();
        let live = StagedDir::new(&store, "live").unwrap();
        assert_eq!(clean_stale_staging(&store).unwrap(), 1);
        assert!(live.path().exists());
        assert!(!dead.exists());
    }
}
