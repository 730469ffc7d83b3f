//! The embeddings table (SPEC §5): `embeddings/model=<id>/log=<log_id>/part-0.parquet`, one
//! folder per log, each published atomically like a log's triplets, so a new log is embedded
//! without rewriting the others and a reader sees a log's embeddings whole or not at all.
//!
//! Every file carries an [`EmbeddingStamp`] in its key-value metadata: the digest of the
//! triplets it was computed from ([`Store::triplets_digest`]) and of the model checkpoint. An
//! incremental embed compares stamps instead of vectors; a reader never needs them.
//!
//! The layout before per-log embeddings (Parquet files directly under `model=<id>/`) is
//! refused by every reader with an error that says how to migrate; [`migrate_legacy`] does it
//! without running the model.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, RecordBatch, StringArray};
use mcrl_schemas::tables::{
    embeddings_schema, parse_triplet_id, COL_LOCOMOTION, COL_SCENE, COL_TRIPLET_ID, COL_VISION,
    META_MODEL,
};

use crate::catalog::CatalogEntry;
use crate::error::StoreError;
use crate::layout::{parquet_files, part_file_name, Store, TripletLog};
use crate::publish::{retire_dir, StagedDir};
use crate::read::{self, read_err};
use crate::writer::{ParquetSink, TableKind};

/// Key-value metadata: the digest of the triplets a file was computed from.
pub const META_TRIPLETS_DIGEST: &str = "mcrl.triplets_digest";
/// Key-value metadata: the digest of the model checkpoint that computed a file.
pub const META_MODEL_DIGEST: &str = "mcrl.model_digest";

/// What a log's embeddings were computed from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EmbeddingStamp {
    /// [`Store::triplets_digest`] of the log at the time.
    pub triplets: String,
    /// A digest of the model's checkpoint (the trainer decides what it hashes).
    pub model: String,
}

impl Store {
    /// Parquet files directly under `embeddings/model=<id>/`: the layout before per-log
    /// embeddings.
    pub fn legacy_embedding_files(&self, model_id: &str) -> Result<Vec<PathBuf>, StoreError> {
        parquet_files(&self.embeddings_dir(model_id))
    }

    /// The error every reader gives for a model still in the single-folder layout.
    pub fn legacy_layout_error(&self, model_id: &str) -> StoreError {
        StoreError::Invalid(format!(
            "{} holds Parquet files directly: that is the layout before per-log embeddings \
             (now embeddings/model={model_id}/log=<log_id>/). Run `mcrl embed --store {} \
             --model-id {model_id}` once to migrate them without re-embedding, or add --all \
             to compute them again",
            self.embeddings_dir(model_id).display(),
            self.root().display()
        ))
    }

    /// `(log_id, files)` of every log with embeddings of `model_id`, sorted by log id; an error
    /// for the old single-folder layout.
    pub fn embedding_files(
        &self,
        model_id: &str,
    ) -> Result<Vec<(String, Vec<PathBuf>)>, StoreError> {
        if !self.legacy_embedding_files(model_id)?.is_empty() {
            return Err(self.legacy_layout_error(model_id));
        }
        let mut out = Vec::new();
        for log in self.embedded_logs(model_id)? {
            let files = parquet_files(&self.embeddings_log_dir(model_id, &log))?;
            if !files.is_empty() {
                out.push((log, files));
            }
        }
        Ok(out)
    }

    /// The stamp of a log's embeddings, when it has some (read from the footer only). Files
    /// without a stamp (written by other tools) read as an empty stamp, which never matches.
    pub fn embedding_stamp(
        &self,
        model_id: &str,
        log_id: &str,
    ) -> Result<Option<EmbeddingStamp>, StoreError> {
        let files = parquet_files(&self.embeddings_log_dir(model_id, log_id))?;
        let Some(first) = files.first() else {
            return Ok(None);
        };
        let kv: HashMap<String, String> = read::key_value_metadata(first)?.into_iter().collect();
        let get = |k: &str| kv.get(k).cloned().unwrap_or_default();
        Ok(Some(EmbeddingStamp {
            triplets: get(META_TRIPLETS_DIGEST),
            model: get(META_MODEL_DIGEST),
        }))
    }

    /// The digest of a log's triplets, for [`EmbeddingStamp::triplets`]. A log with a catalog
    /// row is identified by its content hash and the time it was published (every re-publish
    /// rewrites its triplets, and the catalog row is the same after a pull from object
    /// storage); triplets without a catalog row (written by other tools) by the BLAKE3 of
    /// their files.
    pub fn triplets_digest(
        &self,
        log: &TripletLog,
        entry: Option<&CatalogEntry>,
    ) -> Result<String, StoreError> {
        if let Some(e) = entry {
            return Ok(catalog_digest(e));
        }
        let mut hasher = blake3::Hasher::new();
        for file in &log.files {
            let name = file.file_name().map(|n| n.to_string_lossy().to_string());
            hasher.update(name.unwrap_or_default().as_bytes());
            let mut f = std::fs::File::open(file).map_err(StoreError::io("cannot open", file))?;
            std::io::copy(&mut f, &mut hasher).map_err(StoreError::io("cannot read", file))?;
        }
        Ok(format!("files:{}", hasher.finalize().to_hex()))
    }

    /// Removes a log's embeddings of `model_id` (its triplets are gone).
    pub fn retire_embeddings(&self, model_id: &str, log_id: &str) -> Result<(), StoreError> {
        let graveyard = StagedDir::new(self, "retire-embeddings")?;
        retire_dir(
            &self.embeddings_log_dir(model_id, log_id),
            &graveyard.path().join("old"),
        )
    }
}

/// The triplets digest of a log with a catalog row: its content hash and the time it was
/// published (see [`Store::triplets_digest`]).
pub fn catalog_digest(entry: &CatalogEntry) -> String {
    format!("{}@{}", entry.content_hash, entry.ingested_at_ns)
}

/// Writes one log's embeddings into a staging folder; [`EmbeddingsWriter::publish`] puts them
/// in place at once.
pub struct EmbeddingsWriter {
    staged: StagedDir,
    sink: ParquetSink,
    model_id: String,
    log_id: String,
}

impl EmbeddingsWriter {
    pub fn create(
        store: &Store,
        model_id: &str,
        log_id: &str,
        stamp: &EmbeddingStamp,
    ) -> Result<EmbeddingsWriter, StoreError> {
        let staged = StagedDir::new(store, &format!("embeddings-{model_id}-{log_id}"))?;
        let metadata = vec![
            (META_MODEL.to_string(), model_id.to_string()),
            (META_TRIPLETS_DIGEST.to_string(), stamp.triplets.clone()),
            (META_MODEL_DIGEST.to_string(), stamp.model.clone()),
        ];
        let sink = ParquetSink::create(
            &staged.path().join(part_file_name(0)),
            embeddings_schema(),
            TableKind::Embeddings,
            &metadata,
        )?;
        Ok(EmbeddingsWriter {
            staged,
            sink,
            model_id: model_id.to_string(),
            log_id: log_id.to_string(),
        })
    }

    /// Appends rows with [`embeddings_schema`].
    pub fn write(&mut self, batch: &RecordBatch) -> Result<(), StoreError> {
        self.sink.write(batch)
    }

    /// Finishes the file and publishes the log's folder; returns the rows written.
    pub fn publish(self, store: &Store) -> Result<usize, StoreError> {
        let rows = self.sink.finish()?;
        let target = store.embeddings_log_dir(&self.model_id, &self.log_id);
        self.staged.publish(store, &target)?;
        Ok(rows)
    }
}

/// Embeddings read back, row-major, with per-row validity (null, malformed or non-finite
/// vectors are kept as zeros and marked invalid, so one bad row does not hide a file).
#[derive(Debug, Default)]
pub struct EmbeddingRows {
    pub ids: Vec<String>,
    pub dim: usize,
    pub locomotion: Vec<f32>,
    pub scene: Vec<f32>,
    pub locomotion_valid: Vec<bool>,
    pub scene_valid: Vec<bool>,
    /// Whether the files have a `vision` column.
    pub has_vision: bool,
    /// The `vision` vectors, when asked for and present in every row.
    pub vision: Option<Vec<f32>>,
}

/// Reads embedding files (columns `triplet_id`, `locomotion`, `scene`; `vision` optional and
/// read only when `with_vision`), tolerating other writers' list and float types.
pub fn read_embedding_files(
    files: &[PathBuf],
    with_vision: bool,
) -> Result<EmbeddingRows, StoreError> {
    let mut rows = EmbeddingRows {
        vision: with_vision.then(Vec::new),
        ..EmbeddingRows::default()
    };
    let (mut dim_l, mut dim_s, mut dim_v) = (None, None, None);
    let mut cols = vec![COL_TRIPLET_ID, COL_LOCOMOTION, COL_SCENE];
    if with_vision {
        cols.push(COL_VISION);
    }
    for path in files {
        let batches = read::read_columns(path, &cols, None)?;
        let has_vision = read::open(path)?.schema().index_of(COL_VISION).is_ok();
        rows.has_vision |= has_vision;
        if !has_vision {
            rows.vision = None;
        }
        for b in batches {
            let ids = read::strings(&b, COL_TRIPLET_ID)
                .ok_or_else(|| read_err(path, "missing column triplet_id"))?;
            let loco = b
                .column_by_name(COL_LOCOMOTION)
                .ok_or_else(|| read_err(path, "missing column locomotion"))?;
            let scene = b
                .column_by_name(COL_SCENE)
                .ok_or_else(|| read_err(path, "missing column scene"))?;
            read::append_vectors(
                loco,
                &mut dim_l,
                &mut rows.locomotion,
                &mut rows.locomotion_valid,
            )
            .map_err(|e| read_err(path, format!("locomotion: {e}")))?;
            read::append_vectors(scene, &mut dim_s, &mut rows.scene, &mut rows.scene_valid)
                .map_err(|e| read_err(path, format!("scene: {e}")))?;
            if let (Some(out), Some(col)) = (rows.vision.as_mut(), b.column_by_name(COL_VISION)) {
                if col.null_count() > 0 {
                    rows.vision = None;
                } else {
                    let mut valid = Vec::new();
                    read::append_vectors(col, &mut dim_v, out, &mut valid)
                        .map_err(|e| read_err(path, format!("vision: {e}")))?;
                }
            }
            rows.ids
                .extend(ids.into_iter().map(|s| s.unwrap_or_default()));
        }
    }
    let (dl, ds) = (dim_l.unwrap_or(0), dim_s.unwrap_or(0));
    if !rows.ids.is_empty() && (dl == 0 || dl != ds) {
        return Err(StoreError::Invalid(format!(
            "embedding dimensions disagree or are empty (locomotion {dl}, scene {ds}) in {}",
            files
                .first()
                .map(|f| f.display().to_string())
                .unwrap_or_default()
        )));
    }
    rows.dim = dl;
    Ok(rows)
}

/// What [`migrate_legacy`] did.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Migration {
    pub logs: usize,
    pub rows: usize,
    pub files_removed: usize,
}

/// Rewrites a model's single-folder embeddings per log, keeping the vectors as they are:
/// rows are grouped by the log id of their triplet id, each log is published with the stamp
/// `stamp_of(log_id)` (the caller decides what the old rows are taken to match), and the old
/// files are removed last. A migration cut short leaves the old files, and running it again
/// finishes it.
pub fn migrate_legacy(
    store: &Store,
    model_id: &str,
    stamp_of: &dyn Fn(&str) -> Result<EmbeddingStamp, StoreError>,
) -> Result<Migration, StoreError> {
    let files = store.legacy_embedding_files(model_id)?;
    if files.is_empty() {
        return Ok(Migration::default());
    }
    // log id -> batches of its rows, in stored order.
    let mut by_log: BTreeMap<String, Vec<RecordBatch>> = BTreeMap::new();
    let mut rows = 0;
    for path in &files {
        for batch in read::read_columns(
            path,
            &[COL_TRIPLET_ID, COL_LOCOMOTION, COL_SCENE, COL_VISION],
            None,
        )? {
            let batch = conform_embeddings(path, &batch)?;
            let ids = batch
                .column(0)
                .as_any()
                .downcast_ref::<StringArray>()
                .ok_or_else(|| read_err(path, "`triplet_id` is not text"))?;
            let mut groups: BTreeMap<String, Vec<u32>> = BTreeMap::new();
            for i in 0..ids.len() {
                let id = ids.value(i);
                let (log, _) = parse_triplet_id(id).ok_or_else(|| {
                    read_err(
                        path,
                        format!("triplet id {id:?} is not <log_id>:<frame>, so its log is unknown"),
                    )
                })?;
                groups.entry(log.to_string()).or_default().push(i as u32);
            }
            for (log, idx) in groups {
                let take = arrow::array::UInt32Array::from(idx);
                let cols = batch
                    .columns()
                    .iter()
                    .map(|c| arrow::compute::take(c, &take, None))
                    .collect::<Result<Vec<ArrayRef>, _>>()
                    .map_err(|source| StoreError::Arrow {
                        context: format!("grouping {} by log", path.display()),
                        source,
                    })?;
                let part = RecordBatch::try_new(batch.schema(), cols).map_err(|source| {
                    StoreError::Arrow {
                        context: format!("grouping {} by log", path.display()),
                        source,
                    }
                })?;
                rows += part.num_rows();
                by_log.entry(log).or_default().push(part);
            }
        }
    }
    let logs = by_log.len();
    for (log, batches) in by_log {
        let mut w = EmbeddingsWriter::create(store, model_id, &log, &stamp_of(&log)?)?;
        for b in &batches {
            w.write(b)?;
        }
        w.publish(store)?;
    }
    for f in &files {
        std::fs::remove_file(f).map_err(StoreError::io("cannot remove", f))?;
    }
    crate::publish::sync_dir(Some(&store.embeddings_dir(model_id)));
    Ok(Migration {
        logs,
        rows,
        files_removed: files.len(),
    })
}

/// A `vision` column of `n` null rows (zeros underneath, as the non-nullable items want).
pub fn null_vectors(n: usize) -> Result<ArrayRef, StoreError> {
    let field = Arc::new(arrow::datatypes::Field::new(
        "item",
        arrow::datatypes::DataType::Float32,
        false,
    ));
    let dim = mcrl_schemas::channels::EMBED_DIM;
    let values = Arc::new(arrow::array::Float32Array::from(vec![0f32; n * dim]));
    arrow::array::FixedSizeListArray::try_new(
        field,
        dim as i32,
        values,
        Some(arrow::buffer::NullBuffer::new_null(n)),
    )
    .map(|a| Arc::new(a) as ArrayRef)
    .map_err(|source| StoreError::Arrow {
        context: "building a null vision column".into(),
        source,
    })
}

/// A batch of an old embeddings file cast to [`embeddings_schema`] (vision null when absent).
fn conform_embeddings(path: &Path, batch: &RecordBatch) -> Result<RecordBatch, StoreError> {
    let schema = embeddings_schema();
    let mut cols: Vec<ArrayRef> = Vec::with_capacity(schema.fields().len());
    for field in schema.fields() {
        let col = match batch.column_by_name(field.name()) {
            Some(c) => arrow::compute::cast(c, field.data_type()).map_err(|e| {
                read_err(
                    path,
                    format!(
                        "column {} cannot be read as {}: {e}",
                        field.name(),
                        field.data_type()
                    ),
                )
            })?,
            None if field.is_nullable() => null_vectors(batch.num_rows())?,
            None => return Err(read_err(path, format!("missing column {}", field.name()))),
        };
        cols.push(col);
    }
    RecordBatch::try_new(Arc::clone(&schema), cols).map_err(|source| StoreError::Arrow {
        context: format!("reading {}", path.display()),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{FixedSizeListArray, Float32Array};
    use arrow::datatypes::{DataType, Field};

    fn batch(ids: &[&str]) -> RecordBatch {
        let n = ids.len();
        let dim = mcrl_schemas::channels::EMBED_DIM;
        let list = |v: f32| -> ArrayRef {
            Arc::new(
                FixedSizeListArray::try_new(
                    Arc::new(Field::new("item", DataType::Float32, false)),
                    dim as i32,
                    Arc::new(Float32Array::from(vec![v; n * dim])),
                    None,
                )
                .unwrap(),
            )
        };
        let vision = null_vectors(n).unwrap();
        RecordBatch::try_new(
            embeddings_schema(),
            vec![
                Arc::new(StringArray::from(ids.to_vec())),
                list(1.0),
                list(0.5),
                vision,
            ],
        )
        .unwrap()
    }

    fn stamp(t: &str) -> EmbeddingStamp {
        EmbeddingStamp {
            triplets: t.into(),
            model: "m".into(),
        }
    }

    #[test]
    fn per_log_embeddings_are_published_whole_and_stamped() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let mut w = EmbeddingsWriter::create(&store, "m1", "a", &stamp("t1")).unwrap();
        w.write(&batch(&["a:0", "a:80"])).unwrap();
        // Nothing is visible before publish.
        assert!(store.embedding_files("m1").unwrap().is_empty());
        assert_eq!(w.publish(&store).unwrap(), 2);
        let files = store.embedding_files("m1").unwrap();
        assert_eq!(files.len(), 1);
        assert_eq!(files[0].0, "a");
        assert!(files[0].1[0].ends_with("embeddings/model=m1/log=a/part-0.parquet"));
        assert_eq!(store.embedding_stamp("m1", "a").unwrap(), Some(stamp("t1")));
        assert_eq!(store.embedding_stamp("m1", "b").unwrap(), None);
        let rows = read_embedding_files(&files[0].1, true).unwrap();
        assert_eq!(rows.ids, vec!["a:0", "a:80"]);
        assert_eq!(rows.dim, 128);
        assert!(
            rows.vision.is_none(),
            "an all-null vision column is no vision"
        );
        // A re-publish replaces the folder.
        let mut w = EmbeddingsWriter::create(&store, "m1", "a", &stamp("t2")).unwrap();
        w.write(&batch(&["a:0"])).unwrap();
        w.publish(&store).unwrap();
        let files = store.embedding_files("m1").unwrap();
        assert_eq!(
            read_embedding_files(&files[0].1, false).unwrap().ids.len(),
            1
        );
        assert_eq!(store.embedding_stamp("m1", "a").unwrap(), Some(stamp("t2")));
        store.retire_embeddings("m1", "a").unwrap();
        assert!(store.embedding_files("m1").unwrap().is_empty());
        assert_eq!(std::fs::read_dir(store.staging_dir()).unwrap().count(), 0);
    }

    #[test]
    fn the_old_layout_is_refused_and_migrated() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let old = store.embeddings_dir("m1").join("part-00000.parquet");
        crate::writer::write_file(
            &old,
            embeddings_schema(),
            TableKind::Embeddings,
            &[],
            &[batch(&["a:0", "b:0", "a:80"])],
        )
        .unwrap();
        let err = store.embedding_files("m1").unwrap_err().to_string();
        assert!(
            err.contains("mcrl embed") && err.contains("--model-id m1") && err.contains("migrate"),
            "{err}"
        );
        let done = migrate_legacy(&store, "m1", &|log| Ok(stamp(&format!("t-{log}")))).unwrap();
        assert_eq!(
            done,
            Migration {
                logs: 2,
                rows: 3,
                files_removed: 1
            }
        );
        let files = store.embedding_files("m1").unwrap();
        let logs: Vec<&str> = files.iter().map(|(l, _)| l.as_str()).collect();
        assert_eq!(logs, vec!["a", "b"]);
        let a = read_embedding_files(&files[0].1, false).unwrap();
        assert_eq!(a.ids, vec!["a:0", "a:80"]);
        assert_eq!(
            store.embedding_stamp("m1", "b").unwrap(),
            Some(stamp("t-b"))
        );
        assert_eq!(
            migrate_legacy(&store, "m1", &|_| Ok(stamp("x")))
                .unwrap()
                .logs,
            0
        );
    }

    #[test]
    fn triplet_digests_follow_the_catalog_or_the_files() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let d = store.triplets_dir("train", "a");
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("part-0.parquet"), b"one").unwrap();
        let log = store.triplet_logs().unwrap().remove(0);
        let files_digest = store.triplets_digest(&log, None).unwrap();
        std::fs::write(d.join("part-0.parquet"), b"two").unwrap();
        assert_ne!(store.triplets_digest(&log, None).unwrap(), files_digest);
        let mut entry = crate::catalog::tests::sample_entry("a");
        let first = store.triplets_digest(&log, Some(&entry)).unwrap();
        entry.ingested_at_ns += 1;
        assert_ne!(store.triplets_digest(&log, Some(&entry)).unwrap(), first);
    }
}
