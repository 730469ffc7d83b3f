//! Model folders, `models/<model_id>/` (SPEC §5): where a model's configuration, checkpoint and
//! exported encoders live, and how a checkpoint is published (written to a temporary folder
//! beside it, then swapped in with [`crate::publish::replace_dir_via`], the previous one kept
//! aside until the new one is in place, so a killed run leaves one of the two). What goes
//! inside a checkpoint is the trainer's business.

use std::path::{Path, PathBuf};

use crate::error::StoreError;
use crate::layout::Store;
use crate::publish::replace_dir_via;

/// The folder of one model.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ModelFolder {
    dir: PathBuf,
}

impl Store {
    /// The folder of `model_id` (not created).
    pub fn model_folder(&self, model_id: &str) -> ModelFolder {
        ModelFolder {
            dir: self.model_dir(model_id),
        }
    }
}

impl ModelFolder {
    /// The model folder at `dir` (a `models/<id>` folder found by other means).
    pub fn at(dir: impl Into<PathBuf>) -> ModelFolder {
        ModelFolder { dir: dir.into() }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// `config.json`: the model and training configuration.
    pub fn config_file(&self) -> PathBuf {
        self.dir.join("config.json")
    }

    /// `ckpt/`: the live checkpoint.
    pub fn checkpoint_dir(&self) -> PathBuf {
        self.dir.join("ckpt")
    }

    /// Where the previous checkpoint waits while a new one is swapped in.
    pub fn checkpoint_aside(&self) -> PathBuf {
        self.dir.join(".ckpt-old")
    }

    /// Where a new checkpoint is written before it is published.
    pub fn checkpoint_staging(&self) -> PathBuf {
        self.dir.join(".ckpt-tmp")
    }

    /// `export/`: the encoders for other frameworks.
    pub fn export_dir(&self) -> PathBuf {
        self.dir.join("export")
    }

    /// The live checkpoint folder, else the one left aside by a swap that was cut short, the
    /// first for which `complete` holds.
    pub fn checkpoint(&self, complete: impl Fn(&Path) -> bool) -> Option<PathBuf> {
        [self.checkpoint_dir(), self.checkpoint_aside()]
            .into_iter()
            .find(|d| complete(d))
    }

    /// Publishes [`ModelFolder::checkpoint_staging`] as the live checkpoint.
    pub fn publish_checkpoint(&self) -> Result<(), StoreError> {
        replace_dir_via(
            &self.checkpoint_staging(),
            &self.checkpoint_dir(),
            &self.checkpoint_aside(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checkpoints_swap_and_fall_back_to_the_aside_copy() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let m = store.model_folder("m1");
        assert!(m.dir().ends_with("models/m1"));
        let has_state = |d: &Path| d.join("state.json").is_file();
        for epoch in ["1", "2"] {
            std::fs::create_dir_all(m.checkpoint_staging()).unwrap();
            std::fs::write(m.checkpoint_staging().join("state.json"), epoch).unwrap();
            m.publish_checkpoint().unwrap();
        }
        let live = m.checkpoint(has_state).unwrap();
        assert_eq!(live, m.checkpoint_dir());
        assert_eq!(
            std::fs::read_to_string(live.join("state.json")).unwrap(),
            "2"
        );
        assert!(!m.checkpoint_aside().exists());
        // A swap cut short between its renames leaves the old checkpoint aside.
        std::fs::rename(m.checkpoint_dir(), m.checkpoint_aside()).unwrap();
        assert_eq!(m.checkpoint(has_state), Some(m.checkpoint_aside()));
    }
}
