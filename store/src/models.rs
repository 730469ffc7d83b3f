//! Model folders (SPEC §5): `models/<model_id>/` of a contrastive model and
//! `dynamics/model=<model_id>/` of a dynamics predictor share one shape, owned here:
//!
//! ```text
//! config.json                  what was trained, on what, how
//! ckpt/weights.safetensors     the live checkpoint (CheckpointFiles)
//! ckpt/optimizer.safetensors
//! ckpt/state.json
//! metrics.json, metrics.csv    one row per finished epoch
//! report.json, retrieval-*.json  evaluation reports
//! export/                      the encoders for other frameworks
//! ```
//!
//! Every file is written durably: small files through a synced temporary file and a rename
//! ([`ModelDir::write`]), a checkpoint into a staging folder from
//! [`ModelDir::begin_checkpoint`] that [`ModelDir::commit_checkpoint`] syncs and swaps in with
//! [`crate::publish::replace_dir_via`] (the previous checkpoint kept aside until the new one is
//! in place, so a killed run or a power cut leaves one of the two). What goes inside the files
//! is the trainer's business.
//!
//! A user of this module (trainer, dynamics, any later model) asks the [`Store`] for
//! [`Store::model`] or, for a dynamics predictor, [`Store::dynamics`], and then only:
//! `checkpoint()` to load, `begin_checkpoint()`/`commit_checkpoint()` to save, `write_json`,
//! `write_metrics` and `read_json` for the small files, `export_dir()` for exports.

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::error::StoreError;
use crate::layout::Store;
use crate::name::{check_name, NameKind};
use crate::publish::{replace_dir_via, sync_dir, sync_file, write_file_synced};

/// The three files of one checkpoint folder.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CheckpointFiles {
    dir: PathBuf,
    /// Every variable of the model, as safetensors.
    pub weights: PathBuf,
    /// The optimiser's moments, as safetensors.
    pub optimizer: PathBuf,
    /// Progress (epochs done, steps, metrics), as JSON.
    pub state: PathBuf,
}

impl CheckpointFiles {
    /// The files of the checkpoint folder `dir`.
    pub fn of(dir: &Path) -> Self {
        Self {
            dir: dir.to_path_buf(),
            weights: dir.join("weights.safetensors"),
            optimizer: dir.join("optimizer.safetensors"),
            state: dir.join("state.json"),
        }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Whether the weights and the state are there (the optimiser is needed to resume only).
    pub fn is_complete(&self) -> bool {
        self.weights.is_file() && self.state.is_file()
    }
}

/// The folder of one model; see the module doc.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ModelDir {
    dir: PathBuf,
}

impl Store {
    /// `models/<model_id>/` (not created); the id must be a plain name ([`crate::PartitionName`]).
    pub fn model(&self, model_id: &str) -> Result<ModelDir, StoreError> {
        check_name(NameKind::Model, model_id)?;
        Ok(ModelDir::at(self.model_dir(model_id)))
    }

    /// `segmentation/model=<model_id>/` (not created), a segmentation model's folder.
    pub fn segmentation(&self, model_id: &str) -> Result<ModelDir, StoreError> {
        check_name(NameKind::Model, model_id)?;
        Ok(ModelDir::at(self.segmentation_dir(model_id)))
    }
}

impl ModelDir {
    /// The model's configuration (`config.json`).
    pub const CONFIG: &'static str = "config.json";
    /// Per-epoch metrics as JSON (`metrics.json`).
    pub const METRICS: &'static str = "metrics.json";
    /// The same metrics as CSV (`metrics.csv`).
    pub const METRICS_CSV: &'static str = "metrics.csv";
    /// The last evaluation report (`report.json`).
    pub const REPORT: &'static str = "report.json";

    /// The model folder at `dir` (a folder the store laid out, found by other means).
    pub fn at(dir: impl Into<PathBuf>) -> ModelDir {
        ModelDir { dir: dir.into() }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The small file `name` of the folder (one of the constants, or a report's name).
    pub fn file(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    pub fn config_file(&self) -> PathBuf {
        self.file(Self::CONFIG)
    }

    /// `export/`: the encoders for other frameworks.
    pub fn export_dir(&self) -> PathBuf {
        self.dir.join("export")
    }

    /// Syncs every file written into [`ModelDir::export_dir`] and the folder itself, once the
    /// exporter is done; returns the folder.
    pub fn sync_export(&self) -> Result<PathBuf, StoreError> {
        let out = self.export_dir();
        sync_files_in(&out)?;
        sync_dir(Some(&out));
        sync_dir(Some(&self.dir));
        Ok(out)
    }

    fn checkpoint_live(&self) -> PathBuf {
        self.dir.join("ckpt")
    }

    /// Where the previous checkpoint waits while a new one is swapped in.
    fn checkpoint_aside(&self) -> PathBuf {
        self.dir.join(".ckpt-old")
    }

    /// Where a new checkpoint is written before it is published.
    fn checkpoint_staging(&self) -> PathBuf {
        self.dir.join(".ckpt-tmp")
    }

    pub fn create(&self) -> Result<(), StoreError> {
        std::fs::create_dir_all(&self.dir).map_err(StoreError::io("cannot create", &self.dir))
    }

    /// The complete live checkpoint, else the one left aside by a swap that was cut short.
    pub fn checkpoint(&self) -> Option<CheckpointFiles> {
        [self.checkpoint_live(), self.checkpoint_aside()]
            .into_iter()
            .map(|d| CheckpointFiles::of(&d))
            .find(CheckpointFiles::is_complete)
    }

    /// An empty staging folder to write the next checkpoint into; publish it with
    /// [`ModelDir::commit_checkpoint`].
    pub fn begin_checkpoint(&self) -> Result<CheckpointFiles, StoreError> {
        let tmp = self.checkpoint_staging();
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(StoreError::io("cannot remove", &tmp))?;
        }
        std::fs::create_dir_all(&tmp).map_err(StoreError::io("cannot create", &tmp))?;
        Ok(CheckpointFiles::of(&tmp))
    }

    /// Syncs every file of the checkpoint from [`ModelDir::begin_checkpoint`] and swaps it in
    /// as the live one.
    pub fn commit_checkpoint(&self, staged: CheckpointFiles) -> Result<(), StoreError> {
        let tmp = self.checkpoint_staging();
        if staged.dir != tmp {
            return Err(StoreError::Invalid(format!(
                "cannot commit {} as a checkpoint of {}: it was not begun there",
                staged.dir.display(),
                self.dir.display()
            )));
        }
        sync_files_in(&tmp)?;
        replace_dir_via(&tmp, &self.checkpoint_live(), &self.checkpoint_aside())
    }

    /// An empty staging folder for the sub-folder `name` of the model folder (a set of files
    /// that is replaced whole, e.g. segmentation's `predictions/`); publish it with
    /// [`ModelDir::commit_folder`].
    pub fn begin_folder(&self, name: &str) -> Result<PathBuf, StoreError> {
        let tmp = self.dir.join(format!(".{name}-tmp"));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(StoreError::io("cannot remove", &tmp))?;
        }
        std::fs::create_dir_all(&tmp).map_err(StoreError::io("cannot create", &tmp))?;
        Ok(tmp)
    }

    /// Syncs every file under the folder from [`ModelDir::begin_folder`] and swaps it in as
    /// `name`, so a reader sees the old set or the new one, never a mix.
    pub fn commit_folder(&self, name: &str) -> Result<PathBuf, StoreError> {
        let tmp = self.dir.join(format!(".{name}-tmp"));
        sync_tree(&tmp)?;
        let live = self.dir.join(name);
        replace_dir_via(&tmp, &live, &self.dir.join(format!(".{name}-old")))?;
        Ok(live)
    }

    /// Publishes a file that a writer of its own (e.g. libtorch's) wrote at `staged` inside the
    /// folder as `name`: synced, renamed into place, the folder synced.
    pub fn publish_file(&self, staged: &Path, name: &str) -> Result<PathBuf, StoreError> {
        sync_file(staged)?;
        let live = self.file(name);
        std::fs::rename(staged, &live)
            .map_err(StoreError::io("cannot rename into place", &live))?;
        sync_dir(Some(&self.dir));
        Ok(live)
    }

    /// Writes the small file `name` durably (a synced temporary file renamed into place).
    pub fn write(&self, name: &str, contents: &[u8]) -> Result<(), StoreError> {
        self.create()?;
        write_file_synced(&self.file(name), contents)
    }

    /// [`ModelDir::write`] of `value` as pretty JSON.
    pub fn write_json<T: Serialize + ?Sized>(
        &self,
        name: &str,
        value: &T,
    ) -> Result<(), StoreError> {
        let text = serde_json::to_string_pretty(value).map_err(|e| {
            StoreError::Invalid(format!(
                "cannot encode {} as JSON: {e}",
                self.file(name).display()
            ))
        })?;
        self.write(name, text.as_bytes())
    }

    /// `metrics.json` from `metrics` and `metrics.csv` from `csv` (the same rows, formatted by
    /// the caller, who knows which columns a reader of the CSV wants).
    pub fn write_metrics<T: Serialize>(&self, metrics: &[T], csv: &str) -> Result<(), StoreError> {
        self.write_json(Self::METRICS, metrics)?;
        self.write(Self::METRICS_CSV, csv.as_bytes())
    }

    /// The small file `name`, as text.
    pub fn read(&self, name: &str) -> Result<String, StoreError> {
        let path = self.file(name);
        std::fs::read_to_string(&path).map_err(StoreError::io("cannot read", &path))
    }

    /// A JSON file of the folder (`config.json`, or a checkpoint's `state.json` by its path).
    pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T, StoreError> {
        let text = std::fs::read_to_string(path).map_err(StoreError::io("cannot read", path))?;
        serde_json::from_str(&text).map_err(|e| {
            StoreError::Invalid(format!("{} is not the JSON expected: {e}", path.display()))
        })
    }
}

/// Syncs every file and folder under `dir`, deepest first.
fn sync_tree(dir: &Path) -> Result<(), StoreError> {
    let entries = std::fs::read_dir(dir).map_err(StoreError::io("cannot list", dir))?;
    for entry in entries {
        let path = entry.map_err(StoreError::io("cannot list", dir))?.path();
        if path.is_dir() {
            sync_tree(&path)?;
        } else if path.is_file() {
            sync_file(&path)?;
        }
    }
    sync_dir(Some(dir));
    Ok(())
}

/// Syncs every file directly in `dir`.
fn sync_files_in(dir: &Path) -> Result<(), StoreError> {
    let entries = std::fs::read_dir(dir).map_err(StoreError::io("cannot list", dir))?;
    for entry in entries {
        let path = entry.map_err(StoreError::io("cannot list", dir))?.path();
        if path.is_file() {
            sync_file(&path)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_checkpoint(m: &ModelDir, state: &str) {
        let staged = m.begin_checkpoint().unwrap();
        std::fs::write(&staged.weights, "w").unwrap();
        std::fs::write(&staged.state, state).unwrap();
        m.commit_checkpoint(staged).unwrap();
    }

    #[test]
    fn checkpoints_swap_and_fall_back_to_the_aside_copy() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let m = store.model("m1").unwrap();
        assert!(m.dir().ends_with("models/m1"));
        assert!(m.checkpoint().is_none());
        for epoch in ["1", "2"] {
            write_checkpoint(&m, epoch);
        }
        let live = m.checkpoint().unwrap();
        assert_eq!(live.dir(), m.checkpoint_live());
        assert_eq!(std::fs::read_to_string(&live.state).unwrap(), "2");
        assert!(!m.checkpoint_aside().exists());
        assert!(!m.checkpoint_staging().exists());
        // A swap cut short between its renames leaves the old checkpoint aside.
        std::fs::rename(m.checkpoint_live(), m.checkpoint_aside()).unwrap();
        assert_eq!(m.checkpoint().unwrap().dir(), m.checkpoint_aside());
        // A checkpoint without weights is not one.
        std::fs::remove_file(CheckpointFiles::of(&m.checkpoint_aside()).weights).unwrap();
        assert!(m.checkpoint().is_none());
    }

    #[test]
    fn ids_are_checked_and_foreign_folders_are_not_committed() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        assert!(store.model("../x").is_err());
        let m = store.model("m").unwrap();
        let other = tempfile::tempdir().unwrap();
        let err = m
            .commit_checkpoint(CheckpointFiles::of(other.path()))
            .unwrap_err();
        assert!(err.to_string().contains("it was not begun there"), "{err}");
    }

    #[test]
    fn small_files_round_trip_durably() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let m = store.model("m").unwrap();
        crate::publish::take_synced();
        m.write_json(ModelDir::CONFIG, &serde_json::json!({"a": 1}))
            .unwrap();
        let synced = crate::publish::take_synced();
        assert!(synced.contains(&m.dir().to_path_buf()), "{synced:?}");
        let back: serde_json::Value = ModelDir::read_json(&m.config_file()).unwrap();
        assert_eq!(back["a"], 1);
        m.write_metrics(&[1, 2], "n\n1\n2\n").unwrap();
        assert_eq!(m.read(ModelDir::METRICS_CSV).unwrap(), "n\n1\n2\n");
        let names: Vec<_> = std::fs::read_dir(m.dir())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        assert!(names.iter().all(|n| !n.ends_with(".tmp")), "{names:?}");
        let err = ModelDir::read_json::<serde_json::Value>(&m.file(ModelDir::METRICS_CSV));
        assert!(err.unwrap_err().to_string().contains("metrics.csv is not"));
    }
}
