//! What a damaged store looks like, and the cheap checks that readers and ingest run before
//! trusting a log's files: each file the catalog lists for a log (its `files` column) must be
//! there with the size recorded, and, when asked, the BLAKE3 recorded. `mcrl verify` (the
//! [`crate::verify`] module) runs the full check over every table, local or in object storage;
//! this module is the part that needs no more than a `stat` per file.
//!
//! A catalog row written before the `files` column existed records no sizes or checksums: its
//! files are *unverified*, never *damaged*, and only their presence is checked here.

use std::collections::HashMap;
use std::path::Path;
use std::sync::RwLock;

use serde::Serialize;

use crate::catalog::CatalogEntry;
use crate::error::StoreError;
use crate::layout::{parquet_files, rel, Store};

/// What is wrong with one file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ProblemKind {
    /// A file the catalog lists (or a table folder the log needs) is not there.
    Missing,
    /// The file's size is not the one recorded.
    Size,
    /// Its Parquet footer cannot be read (a truncated or overwritten file).
    Unreadable,
    /// Its BLAKE3 is not the one recorded (a flipped byte).
    Checksum,
    /// Its rows disagree with the catalog or with its own footer.
    Rows,
    /// A Parquet file in the log's folders that its catalog row does not list (SQL would read
    /// it).
    Unexpected,
    /// The log's catalog row itself cannot be read.
    Catalog,
    /// Files of a log that has no catalog row (SQL reads them, nothing vouches for them).
    Orphan,
}

impl ProblemKind {
    pub fn name(self) -> &'static str {
        match self {
            ProblemKind::Missing => "missing",
            ProblemKind::Size => "size",
            ProblemKind::Unreadable => "unreadable",
            ProblemKind::Checksum => "checksum",
            ProblemKind::Rows => "rows",
            ProblemKind::Unexpected => "unexpected",
            ProblemKind::Catalog => "catalog",
            ProblemKind::Orphan => "orphan",
        }
    }
}

/// One damaged file: its path relative to the store root, what is wrong, and a sentence that
/// says how it differs from what was recorded.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct Problem {
    pub file: String,
    pub kind: ProblemKind,
    pub detail: String,
}

impl std::fmt::Display for Problem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.file, self.detail)
    }
}

/// The sizes of the published files of a store whose files are not on this machine (an
/// `s3://` store, listed once by the ingest that writes to it), by path relative to the root.
/// Ingest checks a log against it instead of the local work folder, which holds only the
/// catalog; [`PublishedFiles::record`] keeps it current as logs are pushed.
#[derive(Debug, Default)]
pub struct PublishedFiles {
    sizes: RwLock<HashMap<String, u64>>,
}

impl PublishedFiles {
    pub fn new(sizes: HashMap<String, u64>) -> PublishedFiles {
        PublishedFiles {
            sizes: RwLock::new(sizes),
        }
    }

    /// The size of the file at `rel`, if it is published.
    pub fn size(&self, rel: &str) -> Option<u64> {
        let sizes = self.sizes.read().unwrap_or_else(|p| p.into_inner());
        sizes.get(rel).copied()
    }

    /// Whether any file is published under the folder `rel_dir`.
    pub fn any_under(&self, rel_dir: &str) -> bool {
        let prefix = format!("{}/", rel_dir.trim_end_matches('/'));
        let sizes = self.sizes.read().unwrap_or_else(|p| p.into_inner());
        sizes
            .keys()
            .any(|k| k.starts_with(&prefix) && k.ends_with(".parquet"))
    }

    /// Records the files of a log just published (its catalog row's `files`).
    pub fn record(&self, entry: &CatalogEntry) {
        let mut sizes = self.sizes.write().unwrap_or_else(|p| p.into_inner());
        for f in entry.files.iter().flatten() {
            sizes.insert(f.path.clone(), f.size as u64);
        }
    }
}

/// The BLAKE3 (hex) of a local file.
pub fn blake3_of_file(path: &Path) -> Result<String, StoreError> {
    let mut hasher = blake3::Hasher::new();
    let file = std::fs::File::open(path).map_err(StoreError::io("cannot open", path))?;
    hasher
        .update_reader(file)
        .map_err(StoreError::io("cannot read", path))?;
    Ok(hasher.finalize().to_hex().to_string())
}

impl Store {
    /// The published files of a log against its catalog row, without reading them: every file
    /// the row lists must exist with the size recorded (and, with `hash`, the BLAKE3 recorded,
    /// which reads them). A row from before the `files` column only needs a frames file and,
    /// when it counts triplets, a triplets file. `published` checks sizes against a listing of
    /// object storage instead of this folder (hashes are then not checked). Returns what is
    /// wrong; empty when nothing is.
    pub fn check_log_files(
        &self,
        entry: &CatalogEntry,
        published: Option<&PublishedFiles>,
        hash: bool,
    ) -> Vec<Problem> {
        let mut problems = Vec::new();
        let Some(files) = &entry.files else {
            let frames = rel::frames_dir(&entry.log_id);
            let triplets = rel::triplets_dir(&entry.split, &entry.log_id);
            let mut needed = vec![frames];
            if entry.n_triplets > 0 {
                needed.push(triplets);
            }
            for dir in needed {
                let present = match published {
                    Some(p) => p.any_under(&dir),
                    None => parquet_files(&self.root().join(&dir)).is_ok_and(|f| !f.is_empty()),
                };
                if !present {
                    problems.push(Problem {
                        file: format!("{dir}/"),
                        kind: ProblemKind::Missing,
                        detail: format!(
                            "the catalog row of log {} has its files in {dir}/, which holds no \
                             Parquet file",
                            entry.log_id
                        ),
                    });
                }
            }
            return problems;
        };
        for f in files {
            let size = match published {
                Some(p) => p.size(&f.path),
                None => std::fs::metadata(self.root().join(&f.path))
                    .ok()
                    .filter(|m| m.is_file())
                    .map(|m| m.len()),
            };
            let Some(size) = size else {
                problems.push(Problem {
                    file: f.path.clone(),
                    kind: ProblemKind::Missing,
                    detail: format!(
                        "the file is missing; the catalog row of log {} lists it ({} bytes)",
                        entry.log_id, f.size
                    ),
                });
                continue;
            };
            if size != f.size as u64 {
                problems.push(Problem {
                    file: f.path.clone(),
                    kind: ProblemKind::Size,
                    detail: format!(
                        "the file has {size} bytes where the catalog recorded {}",
                        f.size
                    ),
                });
                continue;
            }
            if hash && published.is_none() {
                match blake3_of_file(&self.root().join(&f.path)) {
                    Ok(h) if h == f.blake3 => {}
                    Ok(h) => problems.push(Problem {
                        file: f.path.clone(),
                        kind: ProblemKind::Checksum,
                        detail: format!(
                            "the file's BLAKE3 is {h} where the catalog recorded {}",
                            f.blake3
                        ),
                    }),
                    Err(e) => problems.push(Problem {
                        file: f.path.clone(),
                        kind: ProblemKind::Unreadable,
                        detail: e.to_string(),
                    }),
                }
            }
        }
        problems
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::catalog::FileRecord;

    fn entry_with(store: &Store, files: &[(&str, &[u8])]) -> CatalogEntry {
        let mut records = Vec::new();
        for (path, bytes) in files {
            let full = store.root().join(path);
            std::fs::create_dir_all(full.parent().unwrap()).unwrap();
            std::fs::write(&full, bytes).unwrap();
            records.push(FileRecord {
                path: path.to_string(),
                size: bytes.len() as i64,
                blake3: blake3::hash(bytes).to_hex().to_string(),
                rows: 1,
            });
        }
        CatalogEntry {
            files: Some(records),
            ..crate::catalog::tests::sample_entry("a")
        }
    }

    #[test]
    fn sizes_are_checked_always_and_hashes_when_asked() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let frames = "frames/log=a/part-0.parquet";
        let triplets = "triplets/split=train/log=a/part-0.parquet";
        let entry = entry_with(&store, &[(frames, b"frames!"), (triplets, b"triplets!")]);
        assert!(store.check_log_files(&entry, None, true).is_empty());

        // A flipped byte: same size, so only the hash sees it.
        std::fs::write(dir.path().join(triplets), b"triplets?").unwrap();
        assert!(store.check_log_files(&entry, None, false).is_empty());
        let p = store.check_log_files(&entry, None, true);
        assert_eq!(p.len(), 1);
        assert_eq!(
            (p[0].file.as_str(), p[0].kind),
            (triplets, ProblemKind::Checksum)
        );

        // Truncated, then missing.
        std::fs::write(dir.path().join(triplets), b"trip").unwrap();
        let p = store.check_log_files(&entry, None, false);
        assert_eq!(p[0].kind, ProblemKind::Size);
        assert!(p[0].detail.contains("4 bytes"), "{}", p[0].detail);
        std::fs::remove_file(dir.path().join(frames)).unwrap();
        let p = store.check_log_files(&entry, None, false);
        assert_eq!(p.len(), 2);
        assert_eq!(
            (p[0].file.as_str(), p[0].kind),
            (frames, ProblemKind::Missing)
        );
    }

    #[test]
    fn rows_without_a_manifest_only_need_their_folders() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let entry = CatalogEntry {
            files: None,
            n_triplets: 2,
            ..crate::catalog::tests::sample_entry("a")
        };
        let p = store.check_log_files(&entry, None, true);
        assert_eq!(p.len(), 2, "{p:?}");
        assert!(p.iter().all(|p| p.kind == ProblemKind::Missing));
        for d in [store.frames_dir("a"), store.triplets_dir("train", "a")] {
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join("part-0.parquet"), b"x").unwrap();
        }
        assert!(store.check_log_files(&entry, None, true).is_empty());
    }

    #[test]
    fn a_listing_of_object_storage_stands_in_for_the_folder() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let entry = entry_with(&store, &[("frames/log=a/part-0.parquet", b"12345")]);
        let listing = PublishedFiles::default();
        let p = store.check_log_files(&entry, Some(&listing), true);
        assert_eq!(
            p[0].kind,
            ProblemKind::Missing,
            "the local file does not count"
        );
        listing.record(&entry);
        assert!(store
            .check_log_files(&entry, Some(&listing), true)
            .is_empty());
    }
}
