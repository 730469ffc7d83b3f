//! The folder of a dynamics predictor (SPEC §5, §8) and its typed readers and writers:
//!
//! ```text
//! dynamics/model=<id>/config.json                        what was trained, on what, how
//! dynamics/model=<id>/ckpt/{weights.safetensors,optimizer.safetensors,state.json}
//! dynamics/model=<id>/metrics.json, metrics.csv          one row per epoch
//! dynamics/model=<id>/report.json                      the last evaluation report
//! dynamics/model=<id>/predictions/log=<log_id>/part-0.parquet
//!     log_id, t0_ns, step, t_ns, pred FixedSizeList<Float32, 7> (x y z qx qy qz qw)
//! ```
//!
//! The folder is a [`ModelDir`], which writes its checkpoints and small files durably (synced,
//! swapped in by renames). The predictions of all test logs are staged under `_staging/` and
//! replace the old `predictions/` folder in one rename.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, AsArray, FixedSizeListArray, Float32Array, Int32Array, Int64Array,
    RecordBatch, StringArray,
};
use arrow::datatypes::{Float32Type, Int32Type, Int64Type};

use mcrl_schemas::tables::{
    predictions_schema, COL_LOG_ID, COL_PRED, COL_STEP, COL_T0_NS, COL_T_NS, DYNAMICS, PART_LOG,
    PART_MODEL, POSE_DIM,
};

use crate::error::StoreError;
use crate::layout::{parquet_files, part_file_name, partition_values, rel, Store};
use crate::models::ModelDir;
use crate::name::{check_name, NameKind};
use crate::publish::{replace_dir, StagedDir};
use crate::writer::{read_file, write_file, TableKind};

/// One predicted pose: sample `t0_ns` (its last history frame) of `log_id`, horizon `step`
/// (1-based) at frame time `t_ns`.
#[derive(Clone, Debug, PartialEq)]
pub struct PredictionRow {
    pub log_id: String,
    pub t0_ns: i64,
    pub step: i32,
    pub t_ns: i64,
    pub pred: [f32; POSE_DIM],
}

/// The small files of a dynamics model folder.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DynamicsFile {
    Config,
    Metrics,
    MetricsCsv,
    /// The last evaluation report (`report.json`).
    Report,
}

impl DynamicsFile {
    /// The file's name in the model folder ([`ModelDir`]'s names).
    pub fn name(self) -> &'static str {
        match self {
            DynamicsFile::Config => ModelDir::CONFIG,
            DynamicsFile::Metrics => ModelDir::METRICS,
            DynamicsFile::MetricsCsv => ModelDir::METRICS_CSV,
            DynamicsFile::Report => ModelDir::REPORT,
        }
    }
}

/// `dynamics/model=<id>/` of one store: a [`ModelDir`] (checkpoint, config, metrics) with
/// the model's predictions beside.
#[derive(Clone, Debug)]
pub struct DynamicsDir {
    store: Store,
    model_id: String,
    folder: ModelDir,
}

impl Store {
    /// The folder of dynamics model `model_id` (which need not exist yet).
    pub fn dynamics(&self, model_id: &str) -> Result<DynamicsDir, StoreError> {
        check_name(NameKind::Model, model_id)?;
        Ok(DynamicsDir {
            store: self.clone(),
            model_id: model_id.to_string(),
            folder: ModelDir::at(self.dynamics_dir(model_id)),
        })
    }

    /// Dynamics models with a folder in the store, sorted.
    pub fn dynamics_models(&self) -> Result<Vec<String>, StoreError> {
        partition_values(&self.table_dir(DYNAMICS), PART_MODEL)
    }
}

impl DynamicsDir {
    pub fn model_id(&self) -> &str {
        &self.model_id
    }

    pub fn path(&self) -> &Path {
        self.folder.dir()
    }

    /// The model folder: checkpoints ([`ModelDir::checkpoint`], [`ModelDir::begin_checkpoint`],
    /// [`ModelDir::commit_checkpoint`]) and small files.
    pub fn folder(&self) -> &ModelDir {
        &self.folder
    }

    pub fn exists(&self) -> bool {
        self.file(DynamicsFile::Config).is_file()
    }

    pub fn create(&self) -> Result<(), StoreError> {
        self.folder.create()
    }

    pub fn file(&self, f: DynamicsFile) -> PathBuf {
        self.folder.file(f.name())
    }

    /// Writes a small file durably ([`ModelDir::write`]).
    pub fn write(&self, f: DynamicsFile, contents: &[u8]) -> Result<(), StoreError> {
        self.folder.write(f.name(), contents)
    }

    pub fn read(&self, f: DynamicsFile) -> Result<String, StoreError> {
        let path = self.file(f);
        std::fs::read_to_string(&path).map_err(|e| {
            if e.kind() == std::io::ErrorKind::NotFound && f == DynamicsFile::Config {
                StoreError::Invalid(format!(
                    "dynamics model {} does not exist in {} (no {}); train it with `mcrl dynamics train --model-id {}`",
                    self.model_id,
                    self.store.root().display(),
                    path.display(),
                    self.model_id
                ))
            } else {
                StoreError::io("cannot read", &path)(e)
            }
        })
    }

    pub fn predictions_dir(&self) -> PathBuf {
        self.store.predictions_dir(&self.model_id)
    }

    /// Replaces all predictions of the model by `rows`, one file per log, in one rename; every
    /// file carries `metadata` as Parquet key-value metadata.
    pub fn write_predictions(
        &self,
        rows: &[PredictionRow],
        metadata: &[(String, String)],
    ) -> Result<usize, StoreError> {
        let mut by_log: BTreeMap<&str, Vec<&PredictionRow>> = BTreeMap::new();
        for r in rows {
            by_log.entry(r.log_id.as_str()).or_default().push(r);
        }
        let staged = StagedDir::new(&self.store, &format!("dynamics-{}", self.model_id))?;
        let root = staged.path().join("predictions");
        std::fs::create_dir_all(&root).map_err(StoreError::io("cannot create", &root))?;
        for (log_id, rows) in &by_log {
            let batch = predictions_batch(rows)?;
            let path = root
                .join(rel::log_partition(log_id))
                .join(part_file_name(0));
            write_file(
                &path,
                predictions_schema(),
                TableKind::Frames,
                metadata,
                &[batch],
            )?;
        }
        self.create()?;
        replace_dir(
            &root,
            &self.predictions_dir(),
            &staged.path().join("graveyard"),
        )?;
        Ok(rows.len())
    }

    /// Every stored prediction of the model (all logs), in file order.
    pub fn read_predictions(&self) -> Result<Vec<PredictionRow>, StoreError> {
        let dir = self.predictions_dir();
        let logs = partition_values(&dir, PART_LOG)?;
        if logs.is_empty() {
            return Err(StoreError::Invalid(format!(
                "dynamics model {} has no predictions in {}; run `mcrl dynamics train --model-id {}` to write them",
                self.model_id,
                dir.display(),
                self.model_id
            )));
        }
        let mut out = Vec::new();
        for log in logs {
            for path in parquet_files(&dir.join(rel::log_partition(&log)))? {
                for batch in read_file(&path)? {
                    decode_predictions(&batch, &mut out).map_err(|m| StoreError::ReadParquet {
                        path: path.clone(),
                        message: m,
                    })?;
                }
            }
        }
        Ok(out)
    }
}

fn predictions_batch(rows: &[&PredictionRow]) -> Result<RecordBatch, StoreError> {
    let values = Float32Array::from_iter_values(rows.iter().flat_map(|r| r.pred));
    let item = Arc::new(arrow::datatypes::Field::new(
        "item",
        arrow::datatypes::DataType::Float32,
        false,
    ));
    let pred = FixedSizeListArray::try_new(item, POSE_DIM as i32, Arc::new(values), None).map_err(
        |source| StoreError::Arrow {
            context: "building the pred column of the dynamics predictions".into(),
            source,
        },
    )?;
    let columns: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(
            rows.iter().map(|r| r.log_id.as_str()),
        )),
        Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| r.t0_ns))),
        Arc::new(Int32Array::from_iter_values(rows.iter().map(|r| r.step))),
        Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| r.t_ns))),
        Arc::new(pred),
    ];
    RecordBatch::try_new(predictions_schema(), columns).map_err(|source| StoreError::Arrow {
        context: "building a batch of dynamics predictions".into(),
        source,
    })
}

fn decode_predictions(batch: &RecordBatch, out: &mut Vec<PredictionRow>) -> Result<(), String> {
    let col = |name: &str| {
        batch
            .column_by_name(name)
            .ok_or_else(|| format!("no column {name}"))
    };
    let log = col(COL_LOG_ID)?
        .as_string_opt::<i32>()
        .ok_or("log_id is not Utf8")?;
    let t0 = col(COL_T0_NS)?
        .as_primitive_opt::<Int64Type>()
        .ok_or("t0_ns is not Int64")?;
    let step = col(COL_STEP)?
        .as_primitive_opt::<Int32Type>()
        .ok_or("step is not Int32")?;
    let t = col(COL_T_NS)?
        .as_primitive_opt::<Int64Type>()
        .ok_or("t_ns is not Int64")?;
    let pred = col(COL_PRED)?
        .as_fixed_size_list_opt()
        .filter(|l| l.value_length() == POSE_DIM as i32)
        .ok_or("pred is not FixedSizeList<Float32, 7>")?;
    let values = pred
        .values()
        .as_primitive_opt::<Float32Type>()
        .ok_or("pred items are not Float32")?;
    for row in 0..batch.num_rows() {
        if log.is_null(row) || t0.is_null(row) || step.is_null(row) || t.is_null(row) {
            return Err(format!("row {row} has a null key"));
        }
        let mut p = [0f32; POSE_DIM];
        let base = (pred.offset() + row) * POSE_DIM;
        for (k, v) in p.iter_mut().enumerate() {
            *v = values.value(base + k);
        }
        out.push(PredictionRow {
            log_id: log.value(row).to_string(),
            t0_ns: t0.value(row),
            step: step.value(row),
            t_ns: t.value(row),
            pred: p,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(log: &str, t0: i64, step: i32) -> PredictionRow {
        PredictionRow {
            log_id: log.into(),
            t0_ns: t0,
            step,
            t_ns: t0 + step as i64 * 25_000_000,
            pred: [step as f32, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0],
        }
    }

    #[test]
    fn predictions_round_trip_and_replace_atomically() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let d = store.dynamics("kbm-1").unwrap();
        assert!(d.path().ends_with("dynamics/model=kbm-1"));
        let rows = vec![row("b", 10, 1), row("b", 10, 2), row("a", 5, 1)];
        let meta = vec![("mcrl.dynamics.metrics".to_string(), "{}".to_string())];
        assert_eq!(d.write_predictions(&rows, &meta).unwrap(), 3);
        let back = d.read_predictions().unwrap();
        assert_eq!(
            back,
            vec![rows[2].clone(), rows[0].clone(), rows[1].clone()]
        );
        assert!(d
            .predictions_dir()
            .join("log=a")
            .join("part-0.parquet")
            .is_file());
        // A second write replaces every log (b disappears).
        let kv = crate::read::key_value_metadata(&d.predictions_dir().join("log=a/part-0.parquet"))
            .unwrap();
        assert!(kv.contains(&meta[0]), "{kv:?}");
        d.write_predictions(&[row("a", 7, 1)], &[]).unwrap();
        assert_eq!(d.read_predictions().unwrap(), vec![row("a", 7, 1)]);
        assert_eq!(std::fs::read_dir(store.staging_dir()).unwrap().count(), 0);
    }

    #[test]
    fn checkpoints_swap_and_ids_are_checked() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        assert!(store.dynamics("../x").is_err());
        assert!(store.dynamics("").is_err());
        let d = store.dynamics("g").unwrap();
        assert!(d.folder().checkpoint().is_none());
        let err = d.read(DynamicsFile::Config).unwrap_err().to_string();
        assert!(err.contains("dynamics model g does not exist"), "{err}");
        for round in 0..2 {
            let f = d.folder().begin_checkpoint().unwrap();
            std::fs::write(&f.weights, format!("w{round}")).unwrap();
            std::fs::write(&f.state, "{}").unwrap();
            d.folder().commit_checkpoint(f).unwrap();
        }
        let live = d.folder().checkpoint().unwrap();
        assert_eq!(std::fs::read_to_string(&live.weights).unwrap(), "w1");
        d.write(DynamicsFile::Config, b"{\"a\":1}").unwrap();
        assert!(d.exists());
        assert_eq!(store.dynamics_models().unwrap(), vec!["g"]);
        let err = d.read_predictions().unwrap_err().to_string();
        assert!(err.contains("has no predictions"), "{err}");
    }

    /// A dynamics checkpoint is published the durable way: its files synced before the swap,
    /// the model folder synced after the rename (the fsyncs a hand-rolled rename would skip).
    #[test]
    fn a_dynamics_checkpoint_commit_syncs_its_files_and_folder() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let d = store.dynamics("gru").unwrap();
        let f = d.folder().begin_checkpoint().unwrap();
        for path in [&f.weights, &f.optimizer, &f.state] {
            std::fs::write(path, "x").unwrap();
        }
        let staged = [f.weights.clone(), f.optimizer.clone(), f.state.clone()];
        crate::publish::take_synced();
        d.folder().commit_checkpoint(f).unwrap();
        let synced = crate::publish::take_synced();
        for file in &staged {
            assert!(
                synced.contains(file),
                "{} not synced: {synced:?}",
                file.display()
            );
        }
        let folder = d.path().to_path_buf();
        let last_file = synced.iter().rposition(|p| staged.contains(p)).unwrap();
        let folder_at = synced.iter().rposition(|p| *p == folder);
        assert!(
            folder_at.is_some_and(|i| i > last_file),
            "the model folder was not synced after the files: {synced:?}"
        );
        assert!(d.folder().checkpoint().unwrap().is_complete());
    }
}
