//! `<store>/segmentation/model=<id>/`: a segmentation model's files (SPEC §9).
//!
//! ```text
//! config.json           the network (SegNetConfig) and how it was trained
//! weights.safetensors   every variable, by name
//! train.json            the training report (loss and validation metrics per epoch)
//! metrics.json          `mcrl segment eval`'s report on the testing split
//! predictions/<sequence>/<name>.png   each test image's mask, traversable white, else black
//! examples/<sequence>/<name>.png      the first test images, copied from the dataset, with
//! examples/<sequence>/<name>_fillcolor.png   their true masks, so the server can show them
//! ```
//!
//! The folder is the store's [`ModelDir`]: files are synced beside their final name and
//! renamed into place, and the predictions and examples folders are swapped whole, so a reader never sees half
//! a file or a mix of two evaluations, even after a power loss.

use std::path::{Path, PathBuf};

use mcrl_store::{ModelDir, Store};
use serde::Serialize;

use crate::error::SegError;

pub struct SegFolder {
    folder: ModelDir,
}

impl SegFolder {
    pub const WEIGHTS: &'static str = "weights.safetensors";
    pub const TRAIN_REPORT: &'static str = "train.json";
    pub const METRICS: &'static str = "metrics.json";
    pub const PREDICTIONS: &'static str = "predictions";
    pub const EXAMPLES: &'static str = "examples";
    /// How many test images (the first, in the testing split's sorted order) are copied into
    /// `examples/`.
    pub const EXAMPLE_COUNT: usize = 3;

    pub fn new(store: &Path, model_id: &str) -> Result<Self, SegError> {
        Ok(Self {
            folder: Store::at(store).segmentation(model_id)?,
        })
    }

    pub fn dir(&self) -> &Path {
        self.folder.dir()
    }

    pub fn config_file(&self) -> PathBuf {
        self.folder.config_file()
    }

    pub fn weights_file(&self) -> PathBuf {
        self.folder.file(Self::WEIGHTS)
    }

    pub fn train_report_file(&self) -> PathBuf {
        self.folder.file(Self::TRAIN_REPORT)
    }

    pub fn metrics_file(&self) -> PathBuf {
        self.folder.file(Self::METRICS)
    }

    pub fn predictions_dir(&self) -> PathBuf {
        self.folder.file(Self::PREDICTIONS)
    }

    /// An empty folder to write a new set of predictions into before
    /// [`Self::publish_predictions`].
    pub fn begin_predictions(&self) -> Result<PathBuf, SegError> {
        Ok(self.folder.begin_folder(Self::PREDICTIONS)?)
    }

    /// Replaces `predictions/` by the folder from [`Self::begin_predictions`].
    pub fn publish_predictions(&self) -> Result<(), SegError> {
        self.folder.commit_folder(Self::PREDICTIONS)?;
        Ok(())
    }

    /// An empty folder to copy the examples into before [`Self::publish_examples`].
    pub fn begin_examples(&self) -> Result<PathBuf, SegError> {
        Ok(self.folder.begin_folder(Self::EXAMPLES)?)
    }

    /// Replaces `examples/` by the folder from [`Self::begin_examples`].
    pub fn publish_examples(&self) -> Result<(), SegError> {
        self.folder.commit_folder(Self::EXAMPLES)?;
        Ok(())
    }

    /// Writes the small file `name` (`config.json`, `train.json`, `metrics.json`) durably as
    /// pretty JSON.
    pub fn write_json<T: Serialize + ?Sized>(&self, name: &str, value: &T) -> Result<(), SegError> {
        Ok(self.folder.write_json(name, value)?)
    }

    /// Writes the weights: synced, then renamed into place.
    pub fn write_weights(&self, vs: &tch::nn::VarStore) -> Result<(), SegError> {
        self.folder.create()?;
        // The extension tells tch to write safetensors.
        let staged = self.folder.file(".weights.tmp.safetensors");
        vs.save(&staged)
            .map_err(SegError::torch("saving the weights"))?;
        self.folder.publish_file(&staged, Self::WEIGHTS)?;
        Ok(())
    }
}

/// Reads a JSON file of the folder.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, SegError> {
    Ok(ModelDir::read_json(path)?)
}
