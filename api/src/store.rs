//! Everything that touches the store's files, in one module so it can move onto `mcrl-store`
//! when that crate lands: listing the Hive folders, reading embeddings and triplet metadata
//! (without the big `state`/`image`/`action` columns), fetching one triplet's blobs, a cheap
//! change fingerprint for hot reload, and registering the tables for SQL. Readers are tolerant:
//! missing optional columns become nulls, list types and float widths are normalised.

use std::collections::hash_map::DefaultHasher;
use std::fs::File;
use std::hash::{Hash, Hasher};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, RecordBatch};
use arrow::compute::cast;
use arrow::datatypes::{DataType, Float32Type, Int32Type, Int64Type};
use datafusion::datasource::file_format::parquet::ParquetFormat;
use datafusion::datasource::listing::ListingOptions;
use datafusion::prelude::SessionContext;
use mcrl_schemas::tables::{
    COL_ACTION, COL_IMAGE, COL_IMAGE_HEIGHT, COL_IMAGE_T_NS, COL_IMAGE_WIDTH, COL_LOCOMOTION,
    COL_LOG_ID, COL_SCENE, COL_START_FRAME, COL_STATE, COL_TRIPLET_ID, COL_T_END_NS,
    COL_T_START_NS, COL_VISION, COL_WINDOW_INDEX, EMBEDDINGS, FRAMES, LOGS, PART_LOG, PART_MODEL,
    PART_SPLIT, SUMMARY_COLUMNS, TRIPLETS,
};
use parquet::arrow::arrow_reader::{ParquetRecordBatchReaderBuilder, RowSelection, RowSelector};
use parquet::arrow::ProjectionMask;

use crate::error::ApiError;

type Result<T> = std::result::Result<T, ApiError>;

fn store_err(path: &Path, e: impl std::fmt::Display) -> ApiError {
    ApiError::Store(format!("{}: {e}", path.display()))
}

/// Decodes `%XX` escapes in a Hive partition value.
fn unescape(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%' && i + 2 < b.len() {
            let hex = |c: u8| (c as char).to_digit(16);
            if let (Some(h), Some(l)) = (hex(b[i + 1]), hex(b[i + 2])) {
                out.push((h * 16 + l) as u8);
                i += 3;
                continue;
            }
        }
        out.push(b[i]);
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// `(value, path)` of each `<key>=<value>` folder under `dir`, sorted by value.
fn hive_dirs(dir: &Path, key: &str) -> Vec<(String, PathBuf)> {
    let prefix = format!("{key}=");
    let mut out: Vec<(String, PathBuf)> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.path().is_dir())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            name.strip_prefix(&prefix).map(|v| (unescape(v), e.path()))
        })
        .collect();
    out.sort();
    out
}

/// The `*.parquet` files directly in `dir`, sorted (hidden and temporary files skipped).
fn parquet_files(dir: &Path) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.is_file()
                && p.extension().is_some_and(|x| x == "parquet")
                && !p
                    .file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with(['.', '_']))
        })
        .collect();
    out.sort();
    out
}

/// `embeddings/model=<id>/` folders with at least one Parquet file.
pub fn model_dirs(root: &Path) -> Vec<(String, Vec<PathBuf>)> {
    hive_dirs(&root.join(EMBEDDINGS), PART_MODEL)
        .into_iter()
        .map(|(m, d)| (m, parquet_files(&d)))
        .filter(|(_, f)| !f.is_empty())
        .collect()
}

/// A fingerprint of the embeddings and triplets folders (paths, sizes, mtimes): it changes
/// whenever a file is added, removed or rewritten.
pub fn fingerprint(root: &Path) -> u64 {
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
            } else if let Ok(md) = p.metadata() {
                p.hash(h);
                md.len().hash(h);
                if let Ok(t) = md.modified() {
                    t.hash(h);
                }
            }
        }
    }
    let mut h = DefaultHasher::new();
    walk(&root.join(EMBEDDINGS), &mut h, 0);
    walk(&root.join(TRIPLETS), &mut h, 0);
    h.finish()
}

fn open(path: &Path) -> Result<ParquetRecordBatchReaderBuilder<File>> {
    let f = File::open(path).map_err(|e| store_err(path, e))?;
    ParquetRecordBatchReaderBuilder::try_new(f).map_err(|e| store_err(path, e))
}

/// Reads the named top-level columns of `path` that exist (all rows, or one row).
fn read_columns(path: &Path, wanted: &[&str], row: Option<usize>) -> Result<Vec<RecordBatch>> {
    let builder = open(path)?;
    let schema = builder.schema().clone();
    let idx: Vec<usize> = wanted
        .iter()
        .filter_map(|c| schema.index_of(c).ok())
        .collect();
    let mask = ProjectionMask::roots(builder.parquet_schema(), idx);
    let mut builder = builder.with_projection(mask).with_batch_size(8192);
    if let Some(r) = row {
        builder = builder.with_row_selection(RowSelection::from(vec![
            RowSelector::skip(r),
            RowSelector::select(1),
        ]));
    }
    let reader = builder.build().map_err(|e| store_err(path, e))?;
    reader
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| store_err(path, e))
}

fn column(batch: &RecordBatch, name: &str, ty: &DataType) -> Option<ArrayRef> {
    let col = batch.column_by_name(name)?;
    if col.data_type() == ty {
        Some(col.clone())
    } else {
        cast(col, ty).ok()
    }
}

fn strings(batch: &RecordBatch, name: &str) -> Option<Vec<Option<String>>> {
    let col = column(batch, name, &DataType::Utf8)?;
    let a = col.as_string::<i32>();
    Some(
        (0..a.len())
            .map(|i| a.is_valid(i).then(|| a.value(i).to_string()))
            .collect(),
    )
}

fn i64s(batch: &RecordBatch, name: &str) -> Vec<Option<i64>> {
    match column(batch, name, &DataType::Int64) {
        Some(c) => c.as_primitive::<Int64Type>().iter().collect(),
        None => vec![None; batch.num_rows()],
    }
}

fn i32s(batch: &RecordBatch, name: &str) -> Vec<Option<i32>> {
    match column(batch, name, &DataType::Int32) {
        Some(c) => c.as_primitive::<Int32Type>().iter().collect(),
        None => vec![None; batch.num_rows()],
    }
}

fn f32s(batch: &RecordBatch, name: &str) -> Vec<Option<f32>> {
    match column(batch, name, &DataType::Float32) {
        Some(c) => c.as_primitive::<Float32Type>().iter().collect(),
        None => vec![None; batch.num_rows()],
    }
}

/// Appends the vectors of a list-typed column (FixedSizeList / List / LargeList of any float)
/// to `out`, one `dim`-long row each; null or wrong-length rows become zeros and are marked
/// invalid. `dim` is fixed by the first non-null row when not yet known.
fn append_vectors(
    col: &ArrayRef,
    dim: &mut Option<usize>,
    out: &mut Vec<f32>,
    valid: &mut Vec<bool>,
) -> std::result::Result<(), String> {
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

/// One model's embeddings, row-major.
#[derive(Debug, Default)]
pub struct EmbeddingRows {
    pub ids: Vec<String>,
    pub dim: usize,
    pub locomotion: Vec<f32>,
    pub scene: Vec<f32>,
    /// Rows whose locomotion / scene vectors were null, malformed or not finite (kept as zeros).
    pub locomotion_valid: Vec<bool>,
    pub scene_valid: Vec<bool>,
    pub has_vision: bool,
}

/// Reads `embeddings/model=<id>/*.parquet` (columns `triplet_id`, `locomotion`, `scene`;
/// `vision` optional and not loaded).
pub fn read_embeddings(files: &[PathBuf]) -> Result<EmbeddingRows> {
    let mut rows = EmbeddingRows::default();
    let (mut dim_l, mut dim_s) = (None, None);
    for path in files {
        let batches = read_columns(path, &[COL_TRIPLET_ID, COL_LOCOMOTION, COL_SCENE], None)?;
        if let Ok(b) = open(path) {
            rows.has_vision |= b.schema().index_of(COL_VISION).is_ok();
        }
        for b in batches {
            let ids = strings(&b, COL_TRIPLET_ID)
                .ok_or_else(|| store_err(path, "missing column triplet_id"))?;
            let loco = b
                .column_by_name(COL_LOCOMOTION)
                .ok_or_else(|| store_err(path, "missing column locomotion"))?;
            let scene = b
                .column_by_name(COL_SCENE)
                .ok_or_else(|| store_err(path, "missing column scene"))?;
            append_vectors(
                loco,
                &mut dim_l,
                &mut rows.locomotion,
                &mut rows.locomotion_valid,
            )
            .map_err(|e| store_err(path, format!("locomotion: {e}")))?;
            append_vectors(scene, &mut dim_s, &mut rows.scene, &mut rows.scene_valid)
                .map_err(|e| store_err(path, format!("scene: {e}")))?;
            rows.ids
                .extend(ids.into_iter().map(|s| s.unwrap_or_default()));
        }
    }
    let (dl, ds) = (dim_l.unwrap_or(0), dim_s.unwrap_or(0));
    if !rows.ids.is_empty() && (dl == 0 || dl != ds) {
        return Err(ApiError::Store(format!(
            "embedding dimensions disagree or are empty (locomotion {dl}, scene {ds})"
        )));
    }
    rows.dim = dl;
    Ok(rows)
}

/// Metadata of one triplet (everything but the big columns), with where it is stored.
#[derive(Clone, Debug, Default)]
pub struct TripletMeta {
    pub triplet_id: String,
    pub log_id: String,
    pub split: String,
    pub window_index: Option<i32>,
    pub start_frame: Option<i64>,
    pub t_start_ns: Option<i64>,
    pub t_end_ns: Option<i64>,
    pub image_t_ns: Option<i64>,
    pub image_width: Option<i32>,
    pub image_height: Option<i32>,
    /// Values of [`SUMMARY_COLUMNS`], in that order.
    pub summary: Vec<Option<f32>>,
    pub file: u32,
    pub row: u32,
}

/// Reads the metadata of every triplet under `triplets/split=*/log=*/`. Returns the metadata
/// and the files they came from (`TripletMeta::file` indexes it).
pub fn read_triplet_meta(root: &Path) -> Result<(Vec<TripletMeta>, Vec<PathBuf>)> {
    let mut metas = Vec::new();
    let mut files = Vec::new();
    let mut wanted = vec![
        COL_TRIPLET_ID,
        COL_LOG_ID,
        COL_WINDOW_INDEX,
        COL_START_FRAME,
        COL_T_START_NS,
        COL_T_END_NS,
        COL_IMAGE_T_NS,
        COL_IMAGE_WIDTH,
        COL_IMAGE_HEIGHT,
    ];
    wanted.extend(SUMMARY_COLUMNS);
    for (split, sdir) in hive_dirs(&root.join(TRIPLETS), PART_SPLIT) {
        for (log, ldir) in hive_dirs(&sdir, PART_LOG) {
            for path in parquet_files(&ldir) {
                let file = files.len() as u32;
                let mut row = 0u32;
                for b in read_columns(&path, &wanted, None)? {
                    let n = b.num_rows();
                    let ids = strings(&b, COL_TRIPLET_ID)
                        .ok_or_else(|| store_err(&path, "missing column triplet_id"))?;
                    let logs = strings(&b, COL_LOG_ID).unwrap_or_else(|| vec![None; n]);
                    let (wi, sf) = (i32s(&b, COL_WINDOW_INDEX), i64s(&b, COL_START_FRAME));
                    let (ts, te) = (i64s(&b, COL_T_START_NS), i64s(&b, COL_T_END_NS));
                    let it = i64s(&b, COL_IMAGE_T_NS);
                    let (iw, ih) = (i32s(&b, COL_IMAGE_WIDTH), i32s(&b, COL_IMAGE_HEIGHT));
                    let summary: Vec<Vec<Option<f32>>> =
                        SUMMARY_COLUMNS.iter().map(|c| f32s(&b, c)).collect();
                    for i in 0..n {
                        let Some(id) = ids[i].clone() else {
                            row += 1;
                            continue;
                        };
                        metas.push(TripletMeta {
                            triplet_id: id,
                            log_id: logs[i].clone().unwrap_or_else(|| log.clone()),
                            split: split.clone(),
                            window_index: wi[i],
                            start_frame: sf[i],
                            t_start_ns: ts[i],
                            t_end_ns: te[i],
                            image_t_ns: it[i],
                            image_width: iw[i],
                            image_height: ih[i],
                            summary: summary.iter().map(|s| s[i]).collect(),
                            file,
                            row,
                        });
                        row += 1;
                    }
                }
                files.push(path);
            }
        }
    }
    Ok((metas, files))
}

/// The stored JPEG of one triplet (`None` when the file has no image column).
pub fn read_image(path: &Path, row: u32) -> Result<Option<Vec<u8>>> {
    let batches = read_columns(path, &[COL_IMAGE], Some(row as usize))?;
    let Some(b) = batches.iter().find(|b| b.num_rows() > 0) else {
        return Ok(None);
    };
    let Some(col) = column(b, COL_IMAGE, &DataType::Binary) else {
        return Ok(None);
    };
    let a = col.as_binary::<i32>();
    Ok(a.is_valid(0).then(|| a.value(0).to_vec()))
}

/// The `state` (240·25) and `action` (240·2) windows of one triplet, frame-major, when stored.
pub struct WindowData {
    pub state: Option<Vec<f32>>,
    pub action: Option<Vec<f32>>,
}

pub fn read_window(path: &Path, row: u32) -> Result<WindowData> {
    let batches = read_columns(path, &[COL_STATE, COL_ACTION], Some(row as usize))?;
    let Some(b) = batches.iter().find(|b| b.num_rows() > 0) else {
        return Ok(WindowData {
            state: None,
            action: None,
        });
    };
    let get = |name: &str| -> Option<Vec<f32>> {
        let col = b.column_by_name(name)?;
        let (mut dim, mut out, mut valid) = (None, Vec::new(), Vec::new());
        append_vectors(col, &mut dim, &mut out, &mut valid).ok()?;
        valid.first().copied().unwrap_or(false).then_some(out)
    };
    Ok(WindowData {
        state: get(COL_STATE),
        action: get(COL_ACTION),
    })
}

/// Registers the store's tables (those whose folders exist) on a DataFusion context, with
/// their Hive partition columns: `logs`, `frames` (log), `triplets` (split, log),
/// `embeddings` (model).
pub async fn register_tables(ctx: &SessionContext, root: &Path) -> Result<Vec<String>> {
    let tables: [(&str, &[&str]); 4] = [
        (LOGS, &[]),
        (FRAMES, &[PART_LOG]),
        (TRIPLETS, &[PART_SPLIT, PART_LOG]),
        (EMBEDDINGS, &[PART_MODEL]),
    ];
    let mut registered = Vec::new();
    for (name, parts) in tables {
        let dir = root.join(name);
        if !dir.is_dir() {
            continue;
        }
        let options = ListingOptions::new(Arc::new(ParquetFormat::default()))
            .with_file_extension(".parquet")
            .with_table_partition_cols(
                parts
                    .iter()
                    .map(|p| (p.to_string(), DataType::Utf8))
                    .collect(),
            );
        let url = format!("{}/", dir.display());
        match ctx
            .register_listing_table(name, &url, options, None, None)
            .await
        {
            Ok(()) => registered.push(name.to_string()),
            // An empty folder has no schema to infer; leave the table out.
            Err(e) => tracing::debug!(table = name, error = %e, "table not registered"),
        }
    }
    Ok(registered)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hive_values_are_unescaped() {
        assert_eq!(unescape("a%3Ab"), "a:b");
        assert_eq!(unescape("plain"), "plain");
        assert_eq!(unescape("bad%zz"), "bad%zz");
        assert_eq!(unescape("end%"), "end%");
    }
}
