//! Writes `embeddings/model=<id>/part-*.parquet` (SPEC §5, `embeddings_schema()`) for every
//! triplet of every split, and reads it back. The table is written under
//! `<store>/_staging/<unique>/` and renamed into place; an older table is renamed aside first
//! and removed after, so readers see either the old or the new table, never a mix.

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use arrow::array::{
    Array, ArrayRef, AsArray, FixedSizeListArray, Float32Array, RecordBatch, StringArray,
};
use arrow::datatypes::{DataType, Field};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use parquet::file::properties::WriterProperties;
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use mcrl_schemas::channels::EMBED_DIM;
use mcrl_schemas::tables::{
    embeddings_schema, COL_LOCOMOTION, COL_SCENE, COL_TRIPLET_ID, COL_VISION, EMBEDDINGS,
    META_MODEL, PART_MODEL,
};

use crate::checkpoint::load_model;
use crate::data::{triplet_files, Loader, LoaderConfig};
use crate::error::TrainError;
use crate::train::{device_name, parse_device};

/// Rows per embeddings part file.
const ROWS_PER_PART: usize = 65_536;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EmbedReport {
    pub model_id: String,
    pub path: PathBuf,
    pub rows: usize,
    pub files: usize,
    pub seconds: f64,
    pub device: String,
}

/// `<store>/embeddings/model=<id>`.
pub fn embeddings_dir(store: &Path, model_id: &str) -> PathBuf {
    store
        .join(EMBEDDINGS)
        .join(format!("{PART_MODEL}={model_id}"))
}

fn to_rows(t: &Tensor) -> Result<Vec<f32>, TrainError> {
    let t = t
        .to_device(tch::Device::Cpu)
        .to_kind(Kind::Float)
        .contiguous()
        .view([-1]);
    Vec::<f32>::try_from(&t).map_err(TrainError::torch("copying embeddings to the host"))
}

fn list_array(values: Vec<f32>) -> Result<FixedSizeListArray, TrainError> {
    let field = Arc::new(Field::new("item", DataType::Float32, false));
    FixedSizeListArray::try_new(
        field,
        EMBED_DIM as i32,
        Arc::new(Float32Array::from(values)),
        None,
    )
    .map_err(|e| TrainError::Input(format!("embedding rows do not form 128-d lists ({e})")))
}

struct PartWriter {
    dir: PathBuf,
    model_id: String,
    writer: Option<ArrowWriter<File>>,
    rows_in_part: usize,
    parts: usize,
}

impl PartWriter {
    fn write(&mut self, batch: RecordBatch) -> Result<(), TrainError> {
        let perr = |path: &Path, e: &dyn std::fmt::Display| TrainError::Parquet {
            path: path.to_path_buf(),
            reason: e.to_string(),
        };
        if self.writer.is_none() {
            let path = self.dir.join(format!("part-{:05}.parquet", self.parts));
            let file = File::create(&path).map_err(TrainError::io("create", &path))?;
            let props = WriterProperties::builder()
                .set_key_value_metadata(Some(vec![parquet::file::metadata::KeyValue::new(
                    META_MODEL.to_string(),
                    self.model_id.clone(),
                )]))
                .build();
            let w = ArrowWriter::try_new(file, embeddings_schema(), Some(props))
                .map_err(|e| perr(&path, &e))?;
            self.writer = Some(w);
            self.parts += 1;
            self.rows_in_part = 0;
        }
        let n = batch.num_rows();
        if let Some(w) = self.writer.as_mut() {
            w.write(&batch).map_err(|e| perr(&self.dir, &e))?;
        }
        self.rows_in_part += n;
        if self.rows_in_part >= ROWS_PER_PART {
            self.close()?;
        }
        Ok(())
    }

    fn close(&mut self) -> Result<(), TrainError> {
        if let Some(w) = self.writer.take() {
            w.close().map_err(|e| TrainError::Parquet {
                path: self.dir.clone(),
                reason: e.to_string(),
            })?;
        }
        Ok(())
    }
}

/// Replaces `target` by the folder `staged` with two renames.
pub(crate) fn swap_into_place(staged: &Path, target: &Path) -> Result<(), TrainError> {
    if let Some(parent) = target.parent() {
        std::fs::create_dir_all(parent).map_err(TrainError::io("create", parent))?;
    }
    let aside = target.with_file_name(format!(
        ".{}.old-{}",
        target
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("table"),
        unique()
    ));
    let had_old = target.exists();
    if had_old {
        std::fs::rename(target, &aside).map_err(TrainError::io("rename aside", target))?;
    }
    std::fs::rename(staged, target).map_err(TrainError::io("rename into place", staged))?;
    if had_old {
        std::fs::remove_dir_all(&aside).map_err(TrainError::io("remove", &aside))?;
    }
    Ok(())
}

fn unique() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    format!("{}-{nanos}", std::process::id())
}

/// Embeds every triplet of the store with `model_id`'s last checkpoint.
pub fn embed(store: &Path, model_id: &str, device: &str) -> Result<EmbedReport, TrainError> {
    let t0 = Instant::now();
    let dev = parse_device(device)?;
    let loaded = load_model(store, model_id, dev)?;
    let splits: Vec<String> = list_splits(store)?;
    let files = triplet_files(store, &splits)?;
    if files.is_empty() {
        return Err(TrainError::NoTriplets {
            root: store.to_path_buf(),
            splits,
        });
    }
    let staging = store
        .join("_staging")
        .join(format!("embeddings-{model_id}-{}", unique()));
    std::fs::create_dir_all(&staging).map_err(TrainError::io("create", &staging))?;
    let result = (|| {
        let cfg = &loaded.config;
        let loader = Loader::start(
            files,
            LoaderConfig {
                batch_size: 64,
                shuffle_buffer: 0,
                seed: 0,
                epoch: 0,
                drop_last: false,
                threads: rayon::current_num_threads().max(1),
                prefetch: 2,
                image_height: cfg.vision.image_height as u32,
                image_width: cfg.vision.image_width as u32,
            },
        )?;
        let mut out = PartWriter {
            dir: staging.clone(),
            model_id: model_id.to_string(),
            writer: None,
            rows_in_part: 0,
            parts: 0,
        };
        let mut rows = 0usize;
        let _g = tch::no_grad_guard();
        for batch in loader {
            let batch = batch?;
            let e = loaded.model.forward(
                &batch.images.to_device(dev),
                &batch.state.to_device(dev),
                &batch.action.to_device(dev),
                false,
            );
            let cols: Vec<ArrayRef> = vec![
                Arc::new(StringArray::from(batch.ids.clone())),
                Arc::new(list_array(to_rows(&e.locomotion)?)?),
                Arc::new(list_array(to_rows(&e.scene)?)?),
                Arc::new(list_array(to_rows(&e.vision)?)?),
            ];
            let rb = RecordBatch::try_new(embeddings_schema(), cols)
                .map_err(|e| TrainError::Input(format!("embedding batch: {e}")))?;
            rows += rb.num_rows();
            out.write(rb)?;
        }
        out.close()?;
        Ok::<_, TrainError>((rows, out.parts))
    })();
    let (rows, parts) = match result {
        Ok(v) => v,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&staging);
            return Err(e);
        }
    };
    let target = embeddings_dir(store, model_id);
    swap_into_place(&staging, &target)?;
    Ok(EmbedReport {
        model_id: model_id.to_string(),
        path: target,
        rows,
        files: parts,
        seconds: t0.elapsed().as_secs_f64(),
        device: device_name(dev),
    })
}

/// The `split=<s>` folders under `triplets/`, sorted.
pub fn list_splits(store: &Path) -> Result<Vec<String>, TrainError> {
    let dir = store.join(mcrl_schemas::tables::TRIPLETS);
    let mut out = Vec::new();
    if !dir.is_dir() {
        return Ok(out);
    }
    for e in std::fs::read_dir(&dir).map_err(TrainError::io("list", &dir))? {
        let e = e.map_err(TrainError::io("list", &dir))?;
        if let Some(s) = e
            .file_name()
            .to_str()
            .and_then(|n| n.strip_prefix("split="))
        {
            out.push(s.to_string());
        }
    }
    out.sort();
    Ok(out)
}

/// A model's stored embeddings: triplet id → (locomotion, scene, vision?).
pub struct StoredEmbeddings {
    pub ids: Vec<String>,
    pub locomotion: Vec<f32>,
    pub scene: Vec<f32>,
    pub vision: Option<Vec<f32>>,
    pub index: HashMap<String, usize>,
}

fn f32_list_values(col: &ArrayRef, name: &str, path: &Path) -> Result<Vec<f32>, TrainError> {
    let perr = |reason: String| TrainError::Parquet {
        path: path.to_path_buf(),
        reason,
    };
    let list = col
        .as_fixed_size_list_opt()
        .ok_or_else(|| perr(format!("`{name}` is not a FixedSizeList")))?;
    if list.value_length() as usize != EMBED_DIM {
        return Err(perr(format!("`{name}` is not {EMBED_DIM}-d")));
    }
    let mut out = Vec::with_capacity(list.len() * EMBED_DIM);
    for i in 0..list.len() {
        if list.is_null(i) {
            return Err(perr(format!("`{name}` has a null row")));
        }
        let v = list.value(i);
        let v = v
            .as_any()
            .downcast_ref::<Float32Array>()
            .ok_or_else(|| perr(format!("`{name}` is not Float32")))?;
        out.extend_from_slice(v.values());
    }
    Ok(out)
}

/// Reads `embeddings/model=<id>/part-*.parquet`.
pub fn read_embeddings(store: &Path, model_id: &str) -> Result<StoredEmbeddings, TrainError> {
    let dir = embeddings_dir(store, model_id);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map_err(TrainError::io("list", &dir))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.ends_with(".parquet") && !n.starts_with(['.', '_']))
        })
        .collect();
    files.sort();
    let mut out = StoredEmbeddings {
        ids: Vec::new(),
        locomotion: Vec::new(),
        scene: Vec::new(),
        vision: Some(Vec::new()),
        index: HashMap::new(),
    };
    for path in &files {
        let perr = |e: &dyn std::fmt::Display| TrainError::Parquet {
            path: path.clone(),
            reason: e.to_string(),
        };
        let file = File::open(path).map_err(TrainError::io("open", path))?;
        let reader = ParquetRecordBatchReaderBuilder::try_new(file)
            .and_then(|b| b.build())
            .map_err(|e| perr(&e))?;
        for batch in reader {
            let batch = batch.map_err(|e| perr(&e))?;
            let col = |n: &str| {
                batch
                    .column_by_name(n)
                    .cloned()
                    .ok_or_else(|| perr(&format!("it has no `{n}` column")))
            };
            let ids = col(COL_TRIPLET_ID)?;
            let ids = ids
                .as_any()
                .downcast_ref::<StringArray>()
                .ok_or_else(|| perr(&"`triplet_id` is not Utf8"))?;
            for i in 0..ids.len() {
                out.index.insert(ids.value(i).to_string(), out.ids.len());
                out.ids.push(ids.value(i).to_string());
            }
            out.locomotion.extend(f32_list_values(
                &col(COL_LOCOMOTION)?,
                COL_LOCOMOTION,
                path,
            )?);
            out.scene
                .extend(f32_list_values(&col(COL_SCENE)?, COL_SCENE, path)?);
            let vision = col(COL_VISION)?;
            match (&mut out.vision, vision.null_count() == vision.len()) {
                (Some(v), false) => v.extend(f32_list_values(&vision, COL_VISION, path)?),
                (slot, _) => *slot = None,
            }
        }
    }
    Ok(out)
}
