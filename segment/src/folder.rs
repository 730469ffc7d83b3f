//! `<store>/segmentation/model=<id>/`: a segmentation model's files (SPEC §9).
//!
//! ```text
//! config.json           the network (SegNetConfig) and how it was trained
//! weights.safetensors   every variable, by name
//! train.json            the training report (loss and validation metrics per epoch)
//! metrics.json          `mcrl segment eval`'s report on the testing split
//! predictions/<sequence>/<name>.png   each test image's mask, traversable white, else black
//! ```
//!
//! Files are written beside their final name and renamed into place, and the predictions
//! folder is swapped whole, so a reader never sees half a file or a mix of two evaluations.

use std::path::{Path, PathBuf};

use crate::error::SegError;

pub struct SegFolder {
    dir: PathBuf,
}

impl SegFolder {
    pub fn new(store: &Path, model_id: &str) -> Result<Self, SegError> {
        mcrl_store::dynamics::check_model_id(model_id)?;
        Ok(Self {
            dir: store.join("segmentation").join(format!("model={model_id}")),
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn config_file(&self) -> PathBuf {
        self.dir.join("config.json")
    }

    pub fn weights_file(&self) -> PathBuf {
        self.dir.join("weights.safetensors")
    }

    pub fn train_report_file(&self) -> PathBuf {
        self.dir.join("train.json")
    }

    pub fn metrics_file(&self) -> PathBuf {
        self.dir.join("metrics.json")
    }

    pub fn predictions_dir(&self) -> PathBuf {
        self.dir.join("predictions")
    }

    /// Where a new set of predictions is written before [`Self::publish_predictions`].
    pub fn predictions_staging(&self) -> PathBuf {
        self.dir.join(".predictions.staging")
    }

    /// Replaces `predictions/` by the staging folder.
    pub fn publish_predictions(&self) -> Result<(), SegError> {
        let live = self.predictions_dir();
        let old = self.dir.join(".predictions.old");
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(SegError::write(&old))?;
        }
        if live.exists() {
            std::fs::rename(&live, &old).map_err(SegError::write(&live))?;
        }
        std::fs::rename(self.predictions_staging(), &live).map_err(SegError::write(&live))?;
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(SegError::write(&old))?;
        }
        Ok(())
    }
}

/// Writes `bytes` to `path` through a temporary file beside it.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), SegError> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(SegError::write(parent))?;
    }
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, bytes).map_err(SegError::write(&tmp))?;
    std::fs::rename(&tmp, path).map_err(SegError::write(path))
}

/// Reads a JSON file of the folder.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, SegError> {
    let bytes = std::fs::read(path).map_err(SegError::read(path))?;
    serde_json::from_slice(&bytes).map_err(|e| SegError::Read {
        path: path.to_path_buf(),
        reason: format!("it is not the JSON mcrl wrote ({e})"),
    })
}
