//! Typed readers of the triplets table (SPEC §5): the training rows (id, JPEG, state and action
//! windows) streamed a batch at a time from each row group, so a trainer holds one batch of a
//! shard and never the whole file; the light metadata of every triplet (everything but the
//! big `image`/`state`/`action` columns) for the API; one triplet's image or windows by row;
//! and the ids of a shard.

use std::path::{Path, PathBuf};

use arrow::array::{Array, AsArray, BinaryArray, FixedSizeListArray, Float32Array, StringArray};
use arrow::datatypes::DataType;
use mcrl_schemas::tables::{
    action_len, state_len, COL_ACTION, COL_IMAGE, COL_IMAGE_HEIGHT, COL_IMAGE_T_NS,
    COL_IMAGE_WIDTH, COL_LOG_ID, COL_START_FRAME, COL_STATE, COL_TRIPLET_ID, COL_T_END_NS,
    COL_T_START_NS, COL_WINDOW_INDEX, SUMMARY_COLUMNS,
};
use parquet::arrow::arrow_reader::ParquetRecordBatchReader;

use crate::error::StoreError;
use crate::layout::Store;
use crate::read::{self, read_err};

/// One triplet shard of the store.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TripletFile {
    pub split: String,
    pub log: String,
    pub path: PathBuf,
    /// Only these rows of the file (a selection such as the reference split's first ¾, made by
    /// the trainer); None: all. The store's listing always says None.
    pub rows: Option<std::ops::Range<u64>>,
}

impl Store {
    /// The triplet shards of `splits` (all splits when empty) in a stable order: split, log,
    /// file name. Hidden and underscore-prefixed names (staging, `_SUCCESS`) are skipped.
    pub fn triplet_shards(&self, splits: &[String]) -> Result<Vec<TripletFile>, StoreError> {
        Ok(self
            .triplet_files(splits)?
            .into_iter()
            .map(|(split, log, path)| TripletFile {
                split,
                log,
                path,
                rows: None,
            })
            .collect())
    }
}

/// A triplet as the trainer reads it: the stored JPEG and the raw state/action windows
/// (frame-major, 240·25 and 240·2 values).
#[derive(Clone, Debug)]
pub struct TrainingRow {
    pub id: String,
    pub jpeg: Vec<u8>,
    pub state: Vec<f32>,
    pub action: Vec<f32>,
}

/// Streams the training rows of one shard, `batch_rows` at a time (row group by row group).
pub struct TrainingRows {
    path: PathBuf,
    reader: ParquetRecordBatchReader,
}

/// Opens the training rows of the shard at `path`; the four columns must be there.
pub fn training_rows(path: &Path, batch_rows: usize) -> Result<TrainingRows, StoreError> {
    let cols = [COL_TRIPLET_ID, COL_IMAGE, COL_STATE, COL_ACTION];
    let reader = read::column_reader(path, &cols, &cols, batch_rows, None)?;
    Ok(TrainingRows {
        path: path.to_path_buf(),
        reader,
    })
}

fn f32_row(list: &FixedSizeListArray, row: usize, want: usize) -> Result<Vec<f32>, String> {
    if list.value_length() as usize != want {
        return Err(format!(
            "it has {} values per window where {want} are expected",
            list.value_length()
        ));
    }
    if list.is_null(row) {
        return Err("its window is null".into());
    }
    let v = list.value(row);
    let v = v
        .as_any()
        .downcast_ref::<Float32Array>()
        .ok_or("its window is not Float32")?;
    Ok(v.values().to_vec())
}

impl TrainingRows {
    fn decode(&self, batch: arrow::array::RecordBatch) -> Result<Vec<TrainingRow>, StoreError> {
        let path = &self.path;
        let col = |name: &str| {
            batch
                .column_by_name(name)
                .ok_or_else(|| read_err(path, format!("it has no `{name}` column")))
        };
        let ids = col(COL_TRIPLET_ID)?
            .as_any()
            .downcast_ref::<StringArray>()
            .ok_or_else(|| read_err(path, "`triplet_id` is not Utf8"))?
            .clone();
        let images = col(COL_IMAGE)?
            .as_any()
            .downcast_ref::<BinaryArray>()
            .ok_or_else(|| read_err(path, "`image` is not Binary"))?
            .clone();
        let states = col(COL_STATE)?
            .as_fixed_size_list_opt()
            .ok_or_else(|| read_err(path, "`state` is not a FixedSizeList"))?
            .clone();
        let actions = col(COL_ACTION)?
            .as_fixed_size_list_opt()
            .ok_or_else(|| read_err(path, "`action` is not a FixedSizeList"))?
            .clone();
        let mut rows = Vec::with_capacity(batch.num_rows());
        for r in 0..batch.num_rows() {
            let id = ids.value(r).to_string();
            let bad = |reason: String| StoreError::BadRow {
                path: path.clone(),
                triplet_id: id.clone(),
                reason,
            };
            let state = f32_row(&states, r, state_len() as usize)
                .map_err(|e| bad(format!("state: {e}")))?;
            let action = f32_row(&actions, r, action_len() as usize)
                .map_err(|e| bad(format!("action: {e}")))?;
            if images.is_null(r) {
                return Err(bad("its image is null".into()));
            }
            rows.push(TrainingRow {
                id,
                jpeg: images.value(r).to_vec(),
                state,
                action,
            });
        }
        Ok(rows)
    }
}

impl Iterator for TrainingRows {
    type Item = Result<Vec<TrainingRow>, StoreError>;

    fn next(&mut self) -> Option<Self::Item> {
        let batch = self.reader.next()?;
        Some(
            batch
                .map_err(|e| read_err(&self.path, e))
                .and_then(|b| self.decode(b)),
        )
    }
}

/// The triplet ids of one shard, in stored order.
pub fn read_triplet_ids(path: &Path) -> Result<Vec<String>, StoreError> {
    let mut ids = Vec::new();
    for batch in read::column_reader(path, &[COL_TRIPLET_ID], &[COL_TRIPLET_ID], 8192, None)? {
        let batch = batch.map_err(|e| read_err(path, e))?;
        let col = read::strings(&batch, COL_TRIPLET_ID)
            .ok_or_else(|| read_err(path, "`triplet_id` is not text"))?;
        ids.extend(col.into_iter().map(Option::unwrap_or_default));
    }
    Ok(ids)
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
    /// Index of the file in the caller's file list (see [`read_triplet_meta`]).
    pub file: u32,
    /// Row of the triplet in its file.
    pub row: u32,
}

/// Reads the metadata of the triplets of one shard of `split`/`log` (the log id column wins
/// over the folder name when present); `file` is stored in every row.
pub fn read_triplet_meta_file(
    path: &Path,
    split: &str,
    log: &str,
    file: u32,
) -> Result<Vec<TripletMeta>, StoreError> {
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
    let mut metas = Vec::new();
    let mut row = 0u32;
    for b in read::read_columns(path, &wanted, None)? {
        let n = b.num_rows();
        let ids = read::strings(&b, COL_TRIPLET_ID)
            .ok_or_else(|| read_err(path, "it has no `triplet_id` column"))?;
        let logs = read::strings(&b, COL_LOG_ID).unwrap_or_else(|| vec![None; n]);
        let (wi, sf) = (
            read::i32s(&b, COL_WINDOW_INDEX),
            read::i64s(&b, COL_START_FRAME),
        );
        let (ts, te) = (read::i64s(&b, COL_T_START_NS), read::i64s(&b, COL_T_END_NS));
        let it = read::i64s(&b, COL_IMAGE_T_NS);
        let (iw, ih) = (
            read::i32s(&b, COL_IMAGE_WIDTH),
            read::i32s(&b, COL_IMAGE_HEIGHT),
        );
        let summary: Vec<Vec<Option<f32>>> =
            SUMMARY_COLUMNS.iter().map(|c| read::f32s(&b, c)).collect();
        for i in 0..n {
            let Some(id) = ids[i].clone() else {
                row += 1;
                continue;
            };
            metas.push(TripletMeta {
                triplet_id: id,
                log_id: logs[i].clone().unwrap_or_else(|| log.to_string()),
                split: split.to_string(),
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
    Ok(metas)
}

/// Reads the metadata of every triplet of the store. Returns the metadata and the files they
/// came from (`TripletMeta::file` indexes it).
pub fn read_triplet_meta(store: &Store) -> Result<(Vec<TripletMeta>, Vec<PathBuf>), StoreError> {
    let mut metas = Vec::new();
    let mut files = Vec::new();
    for shard in store.triplet_shards(&[])? {
        let file = files.len() as u32;
        metas.extend(read_triplet_meta_file(
            &shard.path,
            &shard.split,
            &shard.log,
            file,
        )?);
        files.push(shard.path);
    }
    Ok((metas, files))
}

/// The stored JPEG of one triplet (`None` when the file has no image column).
pub fn read_image(path: &Path, row: u32) -> Result<Option<Vec<u8>>, StoreError> {
    let batches = read::read_columns(path, &[COL_IMAGE], Some(row as usize))?;
    let Some(b) = batches.iter().find(|b| b.num_rows() > 0) else {
        return Ok(None);
    };
    let Some(col) = read::column(b, COL_IMAGE, &DataType::Binary) else {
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

pub fn read_window(path: &Path, row: u32) -> Result<WindowData, StoreError> {
    let batches = read::read_columns(path, &[COL_STATE, COL_ACTION], Some(row as usize))?;
    let Some(b) = batches.iter().find(|b| b.num_rows() > 0) else {
        return Ok(WindowData {
            state: None,
            action: None,
        });
    };
    let get = |name: &str| -> Option<Vec<f32>> {
        let col = b.column_by_name(name)?;
        let (mut dim, mut out, mut valid) = (None, Vec::new(), Vec::new());
        read::append_vectors(col, &mut dim, &mut out, &mut valid).ok()?;
        valid.first().copied().unwrap_or(false).then_some(out)
    };
    Ok(WindowData {
        state: get(COL_STATE),
        action: get(COL_ACTION),
    })
}

/// Publishes `batches` as the whole triplets folder of `log` in `split` (replacing it), with
/// no catalog row: for tools and tests that make triplets without an ingest. Returns the file.
pub fn write_triplets(
    store: &Store,
    split: &str,
    log: &str,
    batches: &[arrow::array::RecordBatch],
) -> Result<PathBuf, StoreError> {
    let schema = match batches.first() {
        Some(b) => b.schema(),
        None => mcrl_schemas::tables::triplets_schema(),
    };
    let staged = crate::publish::StagedDir::new(store, log)?;
    let name = crate::layout::part_file_name(0);
    crate::writer::write_file(
        &staged.path().join(&name),
        schema,
        crate::writer::TableKind::Triplets,
        &[],
        batches,
    )?;
    let target = store.triplets_dir(split, log);
    staged.publish(store, &target)?;
    Ok(target.join(name))
}
