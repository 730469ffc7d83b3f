//! Which split a log belongs to: a fixed name, TartanDrive partition files (`train.csv`: bag
//! names separated by `, `; the file's stem names the split), or a stable hash of the log id.

use std::collections::HashMap;
use std::path::Path;

#[derive(Clone, Debug, PartialEq)]
pub enum SplitRule {
    /// Every log goes to this split.
    Fixed(String),
    /// Logs named in a partition file go to its split; others fall back to the hash rule.
    Files {
        assignment: HashMap<String, String>,
        train_percent: u8,
    },
    /// `train` for `train_percent` % of log ids (by a stable hash), `test` for the rest.
    Hash { train_percent: u8 },
}

impl Default for SplitRule {
    fn default() -> Self {
        SplitRule::Hash {
            train_percent: Self::DEFAULT_TRAIN_PERCENT,
        }
    }
}

impl SplitRule {
    /// Share of logs that the hash split sends to `train` unless told otherwise.
    pub const DEFAULT_TRAIN_PERCENT: u8 = 75;

    pub fn split_of(&self, log_id: &str) -> String {
        match self {
            SplitRule::Fixed(name) => name.clone(),
            SplitRule::Files {
                assignment,
                train_percent,
            } => assignment
                .get(log_id)
                .cloned()
                .unwrap_or_else(|| hash_split(log_id, *train_percent)),
            SplitRule::Hash { train_percent } => hash_split(log_id, *train_percent),
        }
    }

    /// Reads TartanDrive-style partition files.
    pub fn from_files(paths: &[impl AsRef<Path>]) -> Result<SplitRule, String> {
        let mut assignment = HashMap::new();
        for path in paths {
            let path = path.as_ref();
            let split = path
                .file_stem()
                .map(|s| s.to_string_lossy().to_string())
                .filter(|s| !s.is_empty())
                .ok_or_else(|| {
                    format!(
                        "split file {} has no name to use as the split",
                        path.display()
                    )
                })?;
            let text = std::fs::read_to_string(path)
                .map_err(|e| format!("cannot read split file {}: {e}", path.display()))?;
            for name in text.split([',', '\n', '\r']) {
                let name = name.trim();
                if name.is_empty() {
                    continue;
                }
                // Entries may carry an extension or a folder (`bags/20210910_13.bag`).
                let id = crate::pipeline::log_id_of(Path::new(name));
                if let Some(previous) = assignment.insert(id.clone(), split.clone()) {
                    if previous != split {
                        return Err(format!(
                            "log {id} is listed in split {previous} and in split {split} ({})",
                            path.display()
                        ));
                    }
                }
            }
        }
        Ok(SplitRule::Files {
            assignment,
            train_percent: 75,
        })
    }
}

/// A stable hash split (FNV-1a of the log id, so every version and machine agrees).
pub fn hash_split(log_id: &str, train_percent: u8) -> String {
    if stable_bucket(log_id, 100) < u64::from(train_percent) {
        "train".into()
    } else {
        "test".into()
    }
}

/// FNV-1a of `key` modulo `n`: the same on every machine and version.
pub fn stable_bucket(key: &str, n: u64) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in key.as_bytes() {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h % n.max(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn partition_files_assign_by_stem_and_hash_is_stable() {
        let dir = tempfile::tempdir().unwrap();
        let train = dir.path().join("train.csv");
        std::fs::write(&train, "20210910_13, 20210910_14.bag, \n").unwrap();
        let test = dir.path().join("test.csv");
        std::fs::write(&test, "20210911_1").unwrap();
        let rule = SplitRule::from_files(&[&train, &test]).unwrap();
        assert_eq!(rule.split_of("20210910_13"), "train");
        assert_eq!(rule.split_of("20210910_14"), "train");
        assert_eq!(rule.split_of("20210911_1"), "test");
        assert_eq!(hash_split("x", 75), hash_split("x", 75));
        let trains = (0..1000)
            .filter(|i| hash_split(&format!("log{i}"), 75) == "train")
            .count();
        assert!((650..850).contains(&trains), "{trains}");
        std::fs::write(&test, "20210910_13").unwrap();
        assert!(SplitRule::from_files(&[&train, &test]).is_err());
    }
}
