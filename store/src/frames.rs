//! Typed reader of the `frames` table (SPEC §2, §5): the 40 Hz frames of one log, in time
//! order, with a validity flag per frame (ingest keeps invalid frames as rows of nulls, so row
//! j is frame j of the log). Downstream jobs (dynamics prediction) cut their samples from this
//! without knowing where or how the table is stored.

use std::fs::File;

use arrow::array::{Array, AsArray, RecordBatch};
use arrow::datatypes::{Float32Type, Int64Type};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use mcrl_schemas::channels::{channel_names, N_CHANNELS};
use mcrl_schemas::tables::{COL_T_NS, FRAMES, PART_LOG};

use crate::error::StoreError;
use crate::layout::{parquet_files, partition_values, Store};

/// The frames of one log: `t_ns[j]`, `valid[j]` and the 27 channel values of frame j at
/// `values[j * 27 .. (j + 1) * 27]` (zeros where the frame is invalid).
#[derive(Clone, Debug, PartialEq)]
pub struct LogFrames {
    pub log_id: String,
    pub t_ns: Vec<i64>,
    pub valid: Vec<bool>,
    pub values: Vec<f32>,
}

impl LogFrames {
    pub fn len(&self) -> usize {
        self.t_ns.len()
    }

    pub fn is_empty(&self) -> bool {
        self.t_ns.is_empty()
    }

    /// The 27 channels of frame `j` (SPEC §2 order).
    pub fn frame(&self, j: usize) -> &[f32] {
        &self.values[j * N_CHANNELS..(j + 1) * N_CHANNELS]
    }

    /// Frames `start..end` are all valid.
    pub fn all_valid(&self, start: usize, end: usize) -> bool {
        end <= self.valid.len() && self.valid[start..end].iter().all(|v| *v)
    }

    /// The index of the frame stamped exactly `t_ns`, if any.
    pub fn index_of(&self, t_ns: i64) -> Option<usize> {
        self.t_ns.binary_search(&t_ns).ok()
    }
}

impl Store {
    /// Logs that have a `frames/log=<id>/` folder, sorted.
    pub fn frame_logs(&self) -> Result<Vec<String>, StoreError> {
        partition_values(&self.table_dir(FRAMES), PART_LOG)
    }

    /// Reads every frame of `log_id`. A log without frames is an error that says so.
    pub fn read_frames(&self, log_id: &str) -> Result<LogFrames, StoreError> {
        let dir = self.frames_dir(log_id);
        let files = parquet_files(&dir)?;
        if files.is_empty() {
            return Err(StoreError::Invalid(format!(
                "log {log_id} has no frames in the store ({} holds no Parquet file); ingest it with `mcrl ingest`",
                dir.display()
            )));
        }
        let mut out = LogFrames {
            log_id: log_id.to_string(),
            t_ns: Vec::new(),
            valid: Vec::new(),
            values: Vec::new(),
        };
        for path in &files {
            let file = File::open(path).map_err(StoreError::io("cannot open", path))?;
            let reader = ParquetRecordBatchReaderBuilder::try_new(file)
                .and_then(|b| b.build())
                .map_err(|e| StoreError::ReadParquet {
                    path: path.clone(),
                    message: e.to_string(),
                })?;
            for batch in reader {
                let batch = batch.map_err(|e| StoreError::ReadParquet {
                    path: path.clone(),
                    message: e.to_string(),
                })?;
                append_batch(&mut out, &batch).map_err(|m| StoreError::ReadParquet {
                    path: path.clone(),
                    message: m,
                })?;
            }
        }
        if out.t_ns.windows(2).any(|w| w[1] <= w[0]) {
            return Err(StoreError::Invalid(format!(
                "the frames of log {log_id} in {} are not in strictly increasing t_ns order",
                dir.display()
            )));
        }
        Ok(out)
    }
}

fn append_batch(out: &mut LogFrames, batch: &RecordBatch) -> Result<(), String> {
    let t = batch
        .column_by_name(COL_T_NS)
        .and_then(|c| c.as_primitive_opt::<Int64Type>())
        .ok_or_else(|| format!("no Int64 column {COL_T_NS}"))?;
    let mut cols = Vec::with_capacity(N_CHANNELS);
    for name in channel_names() {
        let c = batch
            .column_by_name(name)
            .and_then(|c| c.as_primitive_opt::<Float32Type>())
            .ok_or_else(|| format!("no Float32 column {name}"))?;
        cols.push(c);
    }
    let n = batch.num_rows();
    out.t_ns.reserve(n);
    out.valid.reserve(n);
    out.values.reserve(n * N_CHANNELS);
    for row in 0..n {
        if t.is_null(row) {
            return Err(format!("{COL_T_NS} is null in row {row}"));
        }
        out.t_ns.push(t.value(row));
        let valid = cols
            .iter()
            .all(|c| c.is_valid(row) && c.value(row).is_finite());
        out.valid.push(valid);
        for c in &cols {
            out.values.push(if valid { c.value(row) } else { 0.0 });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use arrow::array::{ArrayRef, Float32Array, Int64Array, StringArray};
    use mcrl_schemas::tables::frames_schema;

    use super::*;
    use crate::writer::{write_file, TableKind};

    #[test]
    fn frames_round_trip_with_invalid_rows() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let n = 5;
        let mut columns: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(vec!["a"; n])),
            Arc::new(Int64Array::from_iter_values(
                (0..n as i64).map(|j| j * 25_000_000),
            )),
        ];
        for c in 0..N_CHANNELS {
            columns.push(Arc::new(Float32Array::from_iter(
                (0..n).map(|j| (j != 2).then_some(j as f32 + c as f32 / 100.0)),
            )));
        }
        let batch = RecordBatch::try_new(frames_schema(), columns).unwrap();
        write_file(
            &store.frames_dir("a").join("part-0.parquet"),
            frames_schema(),
            TableKind::Frames,
            &[],
            &[batch],
        )
        .unwrap();
        assert_eq!(store.frame_logs().unwrap(), vec!["a"]);
        let f = store.read_frames("a").unwrap();
        assert_eq!(f.len(), 5);
        assert_eq!(f.valid, vec![true, true, false, true, true]);
        assert_eq!(f.frame(3)[1], 3.01);
        assert!(f.all_valid(3, 5) && !f.all_valid(1, 4));
        assert_eq!(f.index_of(75_000_000), Some(3));
        let err = store.read_frames("nope").unwrap_err().to_string();
        assert!(err.contains("log nope has no frames"), "{err}");
    }
}
