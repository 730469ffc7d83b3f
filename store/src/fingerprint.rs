//! Cheap change detection for readers that reload (the server): a fingerprint of the listing of
//! the triplets and embeddings tables, and the identity of one file (size and modification
//! time), by which a reloading reader keeps what it already decoded from files that did not
//! change.

use std::collections::hash_map::DefaultHasher;
use std::hash::{Hash, Hasher};
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use mcrl_schemas::tables::{EMBEDDINGS, TRIPLETS};

use crate::layout::Store;

/// Size and modification time of a file: a rewrite (atomic publish included) changes it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct FileStamp {
    pub len: u64,
    pub modified: Option<SystemTime>,
}

impl FileStamp {
    /// The stamp of `path`, `None` when it cannot be read.
    pub fn of(path: &Path) -> Option<FileStamp> {
        let md = path.metadata().ok()?;
        Some(FileStamp {
            len: md.len(),
            modified: md.modified().ok(),
        })
    }
}

impl Store {
    /// A fingerprint of the embeddings and triplets folders (paths, sizes, mtimes): it changes
    /// whenever a file is added, removed or rewritten. Only directories are listed.
    pub fn change_fingerprint(&self) -> u64 {
        fn walk(dir: &Path, h: &mut DefaultHasher, depth: usize) {
            let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
                .into_iter()
                .flatten()
                .flatten()
                .map(|e| e.path())
                .collect();
            entries.sort();
            for p in entries {
                if p.is_dir() && depth < 4 {
                    walk(&p, h, depth + 1);
                } else if let Some(stamp) = FileStamp::of(&p) {
                    p.hash(h);
                    stamp.hash(h);
                }
            }
        }
        let mut h = DefaultHasher::new();
        walk(&self.table_dir(EMBEDDINGS), &mut h, 0);
        walk(&self.table_dir(TRIPLETS), &mut h, 0);
        h.finish()
    }
}
