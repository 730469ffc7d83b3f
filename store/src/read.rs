//! Tolerant Parquet reading shared by the typed readers: open a file, read only the named
//! columns (all rows, one row, or streamed batch by batch), and normalise what other writers
//! may produce: missing optional columns become nulls, integer and float widths are cast, and
//! list-typed vectors (FixedSizeList, List or LargeList of any float) become flat `f32` rows.

use std::fs::File;
use std::path::Path;

use arrow::array::{Array, ArrayRef, AsArray, RecordBatch};
use arrow::compute::cast;
use arrow::datatypes::{DataType, Float32Type, Int32Type, Int64Type};
use parquet::arrow::arrow_reader::{
    ParquetRecordBatchReader, ParquetRecordBatchReaderBuilder, RowSelection, RowSelector,
};
use parquet::arrow::ProjectionMask;

use crate::error::StoreError;

pub(crate) fn read_err(path: &Path, e: impl std::fmt::Display) -> StoreError {
    StoreError::ReadParquet {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Opens a Parquet file for reading.
pub fn open(path: &Path) -> Result<ParquetRecordBatchReaderBuilder<File>, StoreError> {
    let f = File::open(path).map_err(StoreError::io("cannot open", path))?;
    ParquetRecordBatchReaderBuilder::try_new(f).map_err(|e| read_err(path, e))
}

/// The key-value metadata of a file's footer (nothing else is read).
pub fn key_value_metadata(path: &Path) -> Result<Vec<(String, String)>, StoreError> {
    let builder = open(path)?;
    Ok(builder
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .map(|kv| {
            kv.iter()
                .map(|k| (k.key.clone(), k.value.clone().unwrap_or_default()))
                .collect()
        })
        .unwrap_or_default())
}

/// A reader of the named top-level columns of `path` that exist, `batch_rows` rows at a time
/// (streamed row group by row group), optionally only row `row`. `required` columns that are
/// missing are an error naming the file.
pub fn column_reader(
    path: &Path,
    wanted: &[&str],
    required: &[&str],
    batch_rows: usize,
    row: Option<usize>,
) -> Result<ParquetRecordBatchReader, StoreError> {
    let builder = open(path)?;
    let schema = builder.schema().clone();
    for r in required {
        if schema.index_of(r).is_err() {
            return Err(read_err(path, format!("it has no `{r}` column")));
        }
    }
    let idx: Vec<usize> = wanted
        .iter()
        .filter_map(|c| schema.index_of(c).ok())
        .collect();
    let mask = ProjectionMask::roots(builder.parquet_schema(), idx);
    let mut builder = builder
        .with_projection(mask)
        .with_batch_size(batch_rows.max(1));
    if let Some(r) = row {
        builder = builder.with_row_selection(RowSelection::from(vec![
            RowSelector::skip(r),
            RowSelector::select(1),
        ]));
    }
    builder.build().map_err(|e| read_err(path, e))
}

/// Reads the named columns of `path` that exist (all rows, or one row).
pub fn read_columns(
    path: &Path,
    wanted: &[&str],
    row: Option<usize>,
) -> Result<Vec<RecordBatch>, StoreError> {
    column_reader(path, wanted, &[], 8192, row)?
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| read_err(path, e))
}

/// A column cast to `ty`, when present and castable.
pub fn column(batch: &RecordBatch, name: &str, ty: &DataType) -> Option<ArrayRef> {
    let col = batch.column_by_name(name)?;
    if col.data_type() == ty {
        Some(col.clone())
    } else {
        cast(col, ty).ok()
    }
}

pub fn strings(batch: &RecordBatch, name: &str) -> Option<Vec<Option<String>>> {
    let col = column(batch, name, &DataType::Utf8)?;
    let a = col.as_string::<i32>();
    Some(
        (0..a.len())
            .map(|i| a.is_valid(i).then(|| a.value(i).to_string()))
            .collect(),
    )
}

pub fn i64s(batch: &RecordBatch, name: &str) -> Vec<Option<i64>> {
    match column(batch, name, &DataType::Int64) {
        Some(c) => c.as_primitive::<Int64Type>().iter().collect(),
        None => vec![None; batch.num_rows()],
    }
}

pub fn i32s(batch: &RecordBatch, name: &str) -> Vec<Option<i32>> {
    match column(batch, name, &DataType::Int32) {
        Some(c) => c.as_primitive::<Int32Type>().iter().collect(),
        None => vec![None; batch.num_rows()],
    }
}

pub fn f32s(batch: &RecordBatch, name: &str) -> Vec<Option<f32>> {
    match column(batch, name, &DataType::Float32) {
        Some(c) => c.as_primitive::<Float32Type>().iter().collect(),
        None => vec![None; batch.num_rows()],
    }
}

/// Appends the vectors of a list-typed column (FixedSizeList / List / LargeList of any float)
/// to `out`, one `dim`-long row each; null, wrong-length or non-finite rows become zeros and
/// are marked invalid. `dim` is fixed by the first non-null row when not yet known.
pub fn append_vectors(
    col: &ArrayRef,
    dim: &mut Option<usize>,
    out: &mut Vec<f32>,
    valid: &mut Vec<bool>,
) -> Result<(), String> {
    let rows: Vec<Option<ArrayRef>> = match col.data_type() {
        DataType::FixedSizeList(_, _) => {
            let a = col.as_fixed_size_list();
            (0..a.len())
                .map(|i| a.is_valid(i).then(|| a.value(i)))
                .collect()
        }
        DataType::List(_) => {
            let a = col.as_list::<i32>();
            (0..a.len())
                .map(|i| a.is_valid(i).then(|| a.value(i)))
                .collect()
        }
        DataType::LargeList(_) => {
            let a = col.as_list::<i64>();
            (0..a.len())
                .map(|i| a.is_valid(i).then(|| a.value(i)))
                .collect()
        }
        other => return Err(format!("expected a list of floats, found {other}")),
    };
    for r in rows {
        let vals = match r {
            Some(v) => {
                let v = cast(&v, &DataType::Float32).map_err(|e| e.to_string())?;
                Some(v.as_primitive::<Float32Type>().clone())
            }
            None => None,
        };
        if dim.is_none() {
            if let Some(v) = &vals {
                *dim = Some(v.len());
            }
        }
        let d = dim.unwrap_or(0);
        match vals {
            Some(v) if v.len() == d && d > 0 && v.null_count() == 0 => {
                let slice = v.values();
                let ok = slice.iter().all(|x| x.is_finite());
                out.extend(slice.iter().map(|x| if ok { *x } else { 0.0 }));
                valid.push(ok);
            }
            _ => {
                out.extend(std::iter::repeat_n(0.0, d));
                valid.push(false);
            }
        }
    }
    Ok(())
}
