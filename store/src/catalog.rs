//! The catalog (`logs/` table): one Parquet file per ingested log, written last when a log is
//! published. It is what makes re-ingest idempotent (content hash) and what tells a reader which
//! logs are complete; its `files` column lists the files published with the log (path, size,
//! BLAKE3, rows), against which `mcrl verify` and ingest check them.

use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, AsArray, Float64Array, Float64Builder, Int64Array, Int64Builder, ListBuilder,
    RecordBatch, StringArray, StringBuilder, StructBuilder,
};
use arrow::datatypes::{Float64Type, Int64Type};
use mcrl_schemas::tables::{file_record_type, logs_schema, topic_stats_type};
use serde::{Deserialize, Serialize};

use crate::error::StoreError;
use crate::layout::{parquet_files, Store};
use crate::publish::{sync_dir, StagedDir};
use crate::writer::{read_file, write_file, TableKind};

/// Statistics of one topic of a log.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TopicStats {
    pub topic: String,
    #[serde(rename = "type")]
    pub type_name: String,
    pub messages: i64,
    pub rate_hz: f64,
}

/// One file published with a log, as the catalog records it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileRecord {
    /// Relative to the store root, `/`-separated (`triplets/split=train/log=a/part-0.parquet`).
    pub path: String,
    pub size: i64,
    /// BLAKE3 of the whole file, hex.
    pub blake3: String,
    pub rows: i64,
}

impl FileRecord {
    /// The record of a file just written at `path` (relative to the root).
    pub fn of(path: String, written: &crate::writer::WrittenFile) -> FileRecord {
        FileRecord {
            path,
            size: written.size as i64,
            blake3: written.blake3.clone(),
            rows: written.rows as i64,
        }
    }
}

/// One row of the catalog.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CatalogEntry {
    pub log_id: String,
    pub source_path: String,
    pub content_hash: String,
    pub size_bytes: i64,
    /// The source file's modification time as ingest saw it before reading, recorded only when
    /// the file was already old enough that a later write would move it (see ingest's skip
    /// decision); `None` in catalogs written before the column existed.
    pub source_mtime_ns: Option<i64>,
    pub format: String,
    pub message_encoding: String,
    pub split: String,
    pub t0_ns: i64,
    pub t1_ns: i64,
    pub duration_s: f64,
    pub n_frames: i64,
    pub n_valid_frames: i64,
    pub n_triplets: i64,
    pub dropped_invalid_windows: i64,
    pub dropped_no_image_windows: i64,
    pub camera_topic: String,
    pub topics: Vec<TopicStats>,
    pub sync_params: String,
    pub ingested_at_ns: i64,
    pub mcrl_version: String,
    /// The frames and triplets files published with this row; `None` in catalogs written
    /// before the column existed (their files are unverified, not damaged).
    pub files: Option<Vec<FileRecord>>,
    /// Channels the topic map left out: null in this log's frames (SPEC §11).
    pub absent_channels: Vec<String>,
}

impl CatalogEntry {
    pub fn to_batch(&self) -> Result<RecordBatch, StoreError> {
        let s = |v: &str| -> ArrayRef { Arc::new(StringArray::from(vec![v.to_string()])) };
        let i = |v: i64| -> ArrayRef { Arc::new(Int64Array::from(vec![v])) };
        let f = |v: f64| -> ArrayRef { Arc::new(Float64Array::from(vec![v])) };
        let topics = self.topics_column()?;
        let files = self.files_column()?;
        let columns: Vec<ArrayRef> = vec![
            s(&self.log_id),
            s(&self.source_path),
            s(&self.content_hash),
            i(self.size_bytes),
            Arc::new(Int64Array::from(vec![self.source_mtime_ns])),
            s(&self.format),
            s(&self.message_encoding),
            s(&self.split),
            i(self.t0_ns),
            i(self.t1_ns),
            f(self.duration_s),
            i(self.n_frames),
            i(self.n_valid_frames),
            i(self.n_triplets),
            i(self.dropped_invalid_windows),
            i(self.dropped_no_image_windows),
            s(&self.camera_topic),
            topics,
            s(&self.sync_params),
            i(self.ingested_at_ns),
            s(&self.mcrl_version),
            files,
            self.absent_channels_column(),
        ];
        RecordBatch::try_new(logs_schema(), columns).map_err(|source| StoreError::Arrow {
            context: format!("building the catalog row of {}", self.log_id),
            source,
        })
    }

    /// The `topics` column of the row: one list of topic statistics.
    fn topics_column(&self) -> Result<ArrayRef, StoreError> {
        let fields = match topic_stats_type() {
            arrow::datatypes::DataType::Struct(fields) => fields,
            _ => {
                return Err(StoreError::Invalid(
                    "topic stats type is not a struct".into(),
                ))
            }
        };
        let mut topics = ListBuilder::new(StructBuilder::new(
            fields,
            vec![
                Box::new(StringBuilder::new()),
                Box::new(StringBuilder::new()),
                Box::new(Int64Builder::new()),
                Box::new(Float64Builder::new()),
            ],
        ))
        .with_field(Arc::new(arrow::datatypes::Field::new(
            "item",
            topic_stats_type(),
            true,
        )));
        for t in &self.topics {
            let st = topics.values();
            if let Some(b) = st.field_builder::<StringBuilder>(0) {
                b.append_value(&t.topic);
            }
            if let Some(b) = st.field_builder::<StringBuilder>(1) {
                b.append_value(&t.type_name);
            }
            if let Some(b) = st.field_builder::<Int64Builder>(2) {
                b.append_value(t.messages);
            }
            if let Some(b) = st.field_builder::<Float64Builder>(3) {
                b.append_value(t.rate_hz);
            }
            st.append(true);
        }
        topics.append(true);
        Ok(Arc::new(topics.finish()))
    }

    /// The `absent_channels` column of the row: the channels its topic map left out.
    fn absent_channels_column(&self) -> ArrayRef {
        let mut absent = ListBuilder::new(StringBuilder::new());
        for channel in &self.absent_channels {
            absent.values().append_value(channel);
        }
        absent.append(true);
        Arc::new(absent.finish())
    }

    /// The `files` column of the row: the list of published files, null when unknown.
    fn files_column(&self) -> Result<ArrayRef, StoreError> {
        let record_fields = match file_record_type() {
            arrow::datatypes::DataType::Struct(fields) => fields,
            _ => {
                return Err(StoreError::Invalid(
                    "file record type is not a struct".into(),
                ))
            }
        };
        let mut files = ListBuilder::new(StructBuilder::new(
            record_fields,
            vec![
                Box::new(StringBuilder::new()),
                Box::new(Int64Builder::new()),
                Box::new(StringBuilder::new()),
                Box::new(Int64Builder::new()),
            ],
        ))
        .with_field(Arc::new(arrow::datatypes::Field::new(
            "item",
            file_record_type(),
            true,
        )));
        match &self.files {
            Some(records) => {
                for r in records {
                    let st = files.values();
                    if let Some(b) = st.field_builder::<StringBuilder>(0) {
                        b.append_value(&r.path);
                    }
                    if let Some(b) = st.field_builder::<Int64Builder>(1) {
                        b.append_value(r.size);
                    }
                    if let Some(b) = st.field_builder::<StringBuilder>(2) {
                        b.append_value(&r.blake3);
                    }
                    if let Some(b) = st.field_builder::<Int64Builder>(3) {
                        b.append_value(r.rows);
                    }
                    st.append(true);
                }
                files.append(true);
            }
            None => files.append(false),
        }
        Ok(Arc::new(files.finish()))
    }

    /// Decodes the rows of a catalog batch (columns looked up by name).
    pub fn from_batch(batch: &RecordBatch) -> Result<Vec<CatalogEntry>, StoreError> {
        let col = |name: &str| {
            batch
                .column_by_name(name)
                .ok_or_else(|| StoreError::Invalid(format!("catalog has no column {name}")))
        };
        let strs = |name: &str| -> Result<StringArray, StoreError> {
            col(name)?
                .as_string_opt::<i32>()
                .cloned()
                .ok_or_else(|| StoreError::Invalid(format!("catalog column {name} is not text")))
        };
        let ints = |name: &str| -> Result<Int64Array, StoreError> {
            col(name)?
                .as_primitive_opt::<Int64Type>()
                .cloned()
                .ok_or_else(|| StoreError::Invalid(format!("catalog column {name} is not Int64")))
        };
        let floats = |name: &str| -> Result<Float64Array, StoreError> {
            col(name)?
                .as_primitive_opt::<Float64Type>()
                .cloned()
                .ok_or_else(|| StoreError::Invalid(format!("catalog column {name} is not Float64")))
        };
        let (log_id, source_path, content_hash, format, enc, split, camera, sync, version) = (
            strs("log_id")?,
            strs("source_path")?,
            strs("content_hash")?,
            strs("format")?,
            strs("message_encoding")?,
            strs("split")?,
            strs("camera_topic")?,
            strs("sync_params")?,
            strs("mcrl_version")?,
        );
        let (size, t0, t1, nf, nvf, nt, dinv, dimg, at) = (
            ints("size_bytes")?,
            ints("t0_ns")?,
            ints("t1_ns")?,
            ints("n_frames")?,
            ints("n_valid_frames")?,
            ints("n_triplets")?,
            ints("dropped_invalid_windows")?,
            ints("dropped_no_image_windows")?,
            ints("ingested_at_ns")?,
        );
        let duration = floats("duration_s")?;
        // Optional: absent from catalogs written before it existed.
        let mtime = match batch.column_by_name("source_mtime_ns") {
            Some(_) => Some(ints("source_mtime_ns")?),
            None => None,
        };
        let files = files_column_of(batch)?;
        let topics = col("topics")?
            .as_list_opt::<i32>()
            .cloned()
            .ok_or_else(|| StoreError::Invalid("catalog column topics is not a list".into()))?;
        let mut out = Vec::with_capacity(batch.num_rows());
        for row in 0..batch.num_rows() {
            let stats = topic_stats_of(&topics, row);
            let records = match &files {
                Some(f) if f.is_valid(row) => Some(file_records(&f.value(row))?),
                _ => None,
            };
            out.push(CatalogEntry {
                log_id: log_id.value(row).to_string(),
                source_path: source_path.value(row).to_string(),
                content_hash: content_hash.value(row).to_string(),
                size_bytes: size.value(row),
                source_mtime_ns: mtime
                    .as_ref()
                    .filter(|m| m.is_valid(row))
                    .map(|m| m.value(row)),
                format: format.value(row).to_string(),
                message_encoding: enc.value(row).to_string(),
                split: split.value(row).to_string(),
                t0_ns: t0.value(row),
                t1_ns: t1.value(row),
                duration_s: duration.value(row),
                n_frames: nf.value(row),
                n_valid_frames: nvf.value(row),
                n_triplets: nt.value(row),
                dropped_invalid_windows: dinv.value(row),
                dropped_no_image_windows: dimg.value(row),
                camera_topic: camera.value(row).to_string(),
                topics: stats,
                sync_params: sync.value(row).to_string(),
                ingested_at_ns: at.value(row),
                mcrl_version: version.value(row).to_string(),
                files: records,
                absent_channels: absent_channels(batch, row)?,
            });
        }
        Ok(out)
    }

    /// Writes this row as a standalone catalog file.
    pub fn write(&self, path: &std::path::Path) -> Result<(), StoreError> {
        let batch = self.to_batch()?;
        write_file(path, logs_schema(), TableKind::Logs, &[], &[batch])?;
        Ok(())
    }
}

/// A row's `absent_channels` (empty in catalogs from before the column).
fn absent_channels(batch: &RecordBatch, row: usize) -> Result<Vec<String>, StoreError> {
    let Some(column) = batch.column_by_name("absent_channels") else {
        return Ok(Vec::new());
    };
    let bad = || StoreError::Invalid("catalog column absent_channels is not a list of text".into());
    let list = column.as_list_opt::<i32>().ok_or_else(bad)?;
    if !list.is_valid(row) {
        return Ok(Vec::new());
    }
    let values = list.value(row);
    let names = values.as_string_opt::<i32>().ok_or_else(bad)?;
    Ok(names.iter().flatten().map(str::to_string).collect())
}

/// Catalog files that cannot be read: `(log id from the file name, what is wrong)`.
pub type UnreadableRows = Vec<(String, crate::integrity::Problem)>;

/// The topic statistics of catalog row `row` (none when the row's list is null).
fn topic_stats_of(topics: &arrow::array::ListArray, row: usize) -> Vec<TopicStats> {
    let mut stats = Vec::new();
    if !topics.is_valid(row) {
        return stats;
    }
    let values = topics.value(row);
    if let Some(st) = values.as_struct_opt() {
        let name = st.column(0).as_string::<i32>();
        let ty = st.column(1).as_string::<i32>();
        let n = st.column(2).as_primitive::<Int64Type>();
        let r = st.column(3).as_primitive::<Float64Type>();
        for k in 0..st.len() {
            stats.push(TopicStats {
                topic: name.value(k).to_string(),
                type_name: ty.value(k).to_string(),
                messages: n.value(k),
                rate_hz: r.value(k),
            });
        }
    }
    stats
}

/// The `files` column of a catalog batch; absent from catalogs written before it existed.
fn files_column_of(batch: &RecordBatch) -> Result<Option<arrow::array::ListArray>, StoreError> {
    match batch.column_by_name("files") {
        Some(c) => Ok(Some(c.as_list_opt::<i32>().cloned().ok_or_else(|| {
            StoreError::Invalid("catalog column files is not a list".into())
        })?)),
        None => Ok(None),
    }
}

/// The file records of one catalog row's `files` list.
fn file_records(values: &ArrayRef) -> Result<Vec<FileRecord>, StoreError> {
    let bad = || StoreError::Invalid("catalog column files does not hold file records".into());
    let st = values.as_struct_opt().ok_or_else(bad)?;
    let path = st
        .column_by_name("path")
        .and_then(|c| c.as_string_opt::<i32>())
        .ok_or_else(bad)?;
    let size = st
        .column_by_name("size")
        .and_then(|c| c.as_primitive_opt::<Int64Type>())
        .ok_or_else(bad)?;
    let hash = st
        .column_by_name("blake3")
        .and_then(|c| c.as_string_opt::<i32>())
        .ok_or_else(bad)?;
    let rows = st
        .column_by_name("rows")
        .and_then(|c| c.as_primitive_opt::<Int64Type>())
        .ok_or_else(bad)?;
    Ok((0..st.len())
        .filter(|&k| st.is_valid(k))
        .map(|k| FileRecord {
            path: path.value(k).to_string(),
            size: size.value(k),
            blake3: hash.value(k).to_string(),
            rows: rows.value(k),
        })
        .collect())
}

impl Store {
    /// Every published log, sorted by id.
    pub fn catalog(&self) -> Result<Vec<CatalogEntry>, StoreError> {
        let mut entries = Vec::new();
        for file in parquet_files(&self.table_dir(mcrl_schemas::tables::LOGS))? {
            for batch in read_file(&file)? {
                entries.extend(CatalogEntry::from_batch(&batch)?);
            }
        }
        entries.sort_by(|a, b| a.log_id.cmp(&b.log_id));
        Ok(entries)
    }

    /// Rewrites a published log's catalog row, by an atomic rename over its file, if the row
    /// is still `expected`. Returns false, and changes nothing, when it is not: another ingest
    /// republished the log meanwhile, and its row must not be overwritten with an older one.
    /// The check comes just before the rename, not with it (the store has no lock), so a
    /// republish in that instant is not excluded, just as two racing publishes of one log
    /// are not.
    pub fn update_catalog_entry(
        &self,
        expected: &CatalogEntry,
        updated: &CatalogEntry,
    ) -> Result<bool, StoreError> {
        if expected.log_id != updated.log_id {
            return Ok(false);
        }
        let staged = StagedDir::new(self, &updated.log_id)?;
        let file = staged.path().join("catalog.parquet");
        updated.write(&file)?;
        if self.catalog_entry(&expected.log_id)?.as_ref() != Some(expected) {
            return Ok(false);
        }
        let target = self.catalog_file(&updated.log_id);
        std::fs::rename(&file, &target).map_err(StoreError::io("cannot publish", &target))?;
        sync_dir(target.parent());
        Ok(true)
    }

    /// Every published log that can be read, sorted by id, and a problem for each catalog file
    /// that cannot (named by path relative to the root), for readers that leave a damaged log
    /// out instead of failing whole.
    pub fn catalog_checked(&self) -> Result<(Vec<CatalogEntry>, UnreadableRows), StoreError> {
        let mut entries = Vec::new();
        let mut damaged = Vec::new();
        let dir = self.table_dir(mcrl_schemas::tables::LOGS);
        for file in parquet_files(&dir)? {
            let name = file
                .file_name()
                .map(|n| n.to_string_lossy().to_string())
                .unwrap_or_default();
            let log_id = name
                .strip_prefix("part-")
                .and_then(|n| n.strip_suffix(".parquet"))
                .unwrap_or(&name)
                .to_string();
            let rows = read_file(&file).and_then(|batches| {
                let mut rows = Vec::new();
                for b in &batches {
                    rows.extend(CatalogEntry::from_batch(b)?);
                }
                Ok(rows)
            });
            match rows {
                Ok(rows) => entries.extend(rows),
                Err(e) => damaged.push((
                    log_id.clone(),
                    crate::integrity::Problem {
                        file: format!("{}/{name}", mcrl_schemas::tables::LOGS),
                        kind: crate::integrity::ProblemKind::Catalog,
                        detail: format!("the catalog row of log {log_id} cannot be read: {e}"),
                    },
                )),
            }
        }
        entries.sort_by(|a, b| a.log_id.cmp(&b.log_id));
        Ok((entries, damaged))
    }

    /// The catalog row of one log, if it is published.
    pub fn catalog_entry(&self, log_id: &str) -> Result<Option<CatalogEntry>, StoreError> {
        let file = self.catalog_file(log_id);
        if !file.exists() {
            return Ok(None);
        }
        let mut rows = Vec::new();
        for batch in read_file(&file)? {
            rows.extend(CatalogEntry::from_batch(&batch)?);
        }
        Ok(rows.into_iter().find(|e| e.log_id == log_id))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn sample_entry(log_id: &str) -> CatalogEntry {
        CatalogEntry {
            log_id: log_id.into(),
            source_path: "/data/x.mcap".into(),
            content_hash: "abc".into(),
            size_bytes: 10,
            source_mtime_ns: Some(1_700_000_000_000_000_000),
            format: "mcap".into(),
            message_encoding: "ros1".into(),
            split: "train".into(),
            t0_ns: 1,
            t1_ns: 2,
            duration_s: 0.5,
            n_frames: 3,
            n_valid_frames: 3,
            n_triplets: 0,
            dropped_invalid_windows: 0,
            dropped_no_image_windows: 1,
            camera_topic: "/cam".into(),
            topics: vec![TopicStats {
                topic: "/imu".into(),
                type_name: "sensor_msgs/Imu".into(),
                messages: 400,
                rate_hz: 399.5,
            }],
            sync_params: "{}".into(),
            ingested_at_ns: 5,
            mcrl_version: "0.1.0".into(),
            files: Some(vec![FileRecord {
                path: "frames/log=x/part-0.parquet".into(),
                size: 1234,
                blake3: "ab".repeat(32),
                rows: 3,
            }]),
            absent_channels: vec!["shock_fl".into()],
        }
    }

    #[test]
    fn catalog_rows_round_trip_through_parquet() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let entry = sample_entry("20210910_13");
        entry.write(&store.catalog_file(&entry.log_id)).unwrap();
        assert_eq!(store.catalog().unwrap(), vec![entry.clone()]);
        assert_eq!(store.catalog_entry("20210910_13").unwrap(), Some(entry));
        assert_eq!(store.catalog_entry("nope").unwrap(), None);
    }

    #[test]
    fn catalogs_from_before_the_mtime_column_still_read() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let entry = sample_entry("old_log");
        let batch = entry.to_batch().unwrap();
        let keep: Vec<usize> = (0..batch.num_columns())
            .filter(|&i| batch.schema().field(i).name() != "source_mtime_ns")
            .collect();
        let old = batch.project(&keep).unwrap();
        write_file(
            &store.catalog_file(&entry.log_id),
            old.schema(),
            TableKind::Logs,
            &[],
            &[old],
        )
        .unwrap();
        let read = store.catalog_entry("old_log").unwrap().unwrap();
        assert_eq!(read.source_mtime_ns, None);
        assert_eq!(
            read.files, entry.files,
            "only the mtime column was left out"
        );
        assert_eq!(read.content_hash, entry.content_hash);
        // SQL over old and new rows side by side: mcrl-sql's tests.
    }

    #[test]
    fn a_catalog_row_is_updated_only_while_it_is_the_one_expected() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let entry = sample_entry("log_a");
        entry.write(&store.catalog_file(&entry.log_id)).unwrap();
        let updated = CatalogEntry {
            source_mtime_ns: Some(1_800_000_000_000_000_000),
            ..entry.clone()
        };
        assert!(store.update_catalog_entry(&entry, &updated).unwrap());
        assert_eq!(store.catalog_entry("log_a").unwrap(), Some(updated.clone()));
        // A row republished meanwhile (here: the first update) is not overwritten with the
        // one read before it.
        let stale = CatalogEntry {
            source_mtime_ns: Some(1),
            ..entry.clone()
        };
        assert!(!store.update_catalog_entry(&entry, &stale).unwrap());
        assert_eq!(store.catalog_entry("log_a").unwrap(), Some(updated));
        // Nothing is left in staging either way.
        assert_eq!(std::fs::read_dir(store.staging_dir()).unwrap().count(), 0);
    }
}
