//! Which triplets a run reads. A selector is a split name (`train`: every triplet of
//! `triplets/split=train/`) or `<split>:train` / `<split>:test`, the reference code's split
//! (`utils/dataset.py`, paper Table 1): all triplets of `<split>` in sorted log order, then
//! window order, the first ⌊N/4⌋·3 of them for `:train` and the rest for `:test`. A log can
//! straddle the boundary; its file then gets a row range.

use std::ops::Range;
use std::path::Path;

use parquet::file::reader::{FileReader, SerializedFileReader};

use crate::data::{triplet_files, TripletFile};
use crate::error::TrainError;

/// One part of the reference split.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    /// The first ⌊N/4⌋·3 triplets.
    Train,
    /// The remaining N − ⌊N/4⌋·3.
    Test,
}

/// A parsed selector.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Selector {
    pub split: String,
    pub part: Option<Part>,
}

impl std::str::FromStr for Selector {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (split, part) = match s.split_once(':') {
            None => (s, None),
            Some((split, "train")) => (split, Some(Part::Train)),
            Some((split, "test")) => (split, Some(Part::Test)),
            Some((_, other)) => {
                return Err(format!(
                    "`{s}`: the part after `:` must be train or test (the reference split's first ¾ or last ¼), not `{other}`"
                ))
            }
        };
        mcrl_store::check_name(mcrl_store::NameKind::Split, split)
            .map_err(|e| format!("`{s}` does not name a split: {e}"))?;
        Ok(Self {
            split: split.to_string(),
            part,
        })
    }
}

/// Row count of a Parquet file from its footer.
pub fn parquet_rows(path: &Path) -> Result<u64, TrainError> {
    let file = std::fs::File::open(path).map_err(TrainError::io("open", path))?;
    let reader = SerializedFileReader::new(file).map_err(|e| TrainError::Parquet {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    Ok(reader.metadata().file_metadata().num_rows().max(0) as u64)
}

/// Rows a selected file contributes.
pub fn selected_rows(file: &TripletFile) -> Result<u64, TrainError> {
    match &file.rows {
        Some(r) => Ok(r.end.saturating_sub(r.start)),
        None => parquet_rows(&file.path),
    }
}

/// The boundary of the reference split of `n` triplets (`len // 4 * 3` in their code).
pub fn reference_boundary(n: u64) -> u64 {
    n / 4 * 3
}

/// The shards (with row ranges where a log straddles the reference split's boundary) that the
/// selectors name, in a stable order.
pub fn select_triplets(root: &Path, selectors: &[String]) -> Result<Vec<TripletFile>, TrainError> {
    let mut out = Vec::new();
    for s in selectors {
        let sel: Selector = s.parse().map_err(TrainError::Config)?;
        let files = triplet_files(root, std::slice::from_ref(&sel.split))?;
        let Some(part) = sel.part else {
            out.extend(files);
            continue;
        };
        let counts = files
            .iter()
            .map(|f| parquet_rows(&f.path))
            .collect::<Result<Vec<_>, _>>()?;
        let boundary = reference_boundary(counts.iter().sum());
        let mut start = 0u64;
        for (mut f, n) in files.into_iter().zip(counts) {
            let rows: Range<u64> = match part {
                Part::Train => 0..boundary.saturating_sub(start).min(n),
                Part::Test => boundary.saturating_sub(start).min(n)..n,
            };
            start += n;
            if rows.is_empty() {
                continue;
            }
            if rows != (0..n) {
                f.rows = Some(rows);
            }
            out.push(f);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn selectors_parse() {
        let s: Selector = "table1:test".parse().unwrap();
        assert_eq!(s.split, "table1");
        assert_eq!(s.part, Some(Part::Test));
        assert_eq!("train".parse::<Selector>().unwrap().part, None);
        assert!("table1:val".parse::<Selector>().is_err());
        assert!(":train".parse::<Selector>().is_err());
        assert!("a/b".parse::<Selector>().is_err());
    }

    #[test]
    fn the_reference_boundary_matches_their_test_set() {
        // 61,470 triplets (the paper's count) leave the 15,369 test triplets of
        // cross_modal_retrival.py.
        assert_eq!(61_470 - reference_boundary(61_470), 15_369);
        assert_eq!(reference_boundary(7), 3);
    }
}
