//! Embeds the store's triplets with a trained model, one log at a time, into the per-log
//! embeddings table (SPEC §5, written and published by `mcrl-store`), and reads a model's
//! embeddings back.
//!
//! An embed is incremental: each log's embeddings carry a stamp (the digest of the triplets
//! they came from and of the checkpoint that computed them), and only logs whose stamp is
//! missing or differs are embedded again; a log is published whole, so a killed embed leaves
//! every log either as it was or done. Embeddings of logs whose triplets are gone are removed.
//! `all` redoes every log; `shard` takes a stable share of the logs so several workers (GPUs)
//! split one embed; a model still in the old single-folder layout is migrated first, without
//! running the model. A model pretrained with `--objective simclr` is refused: it has a
//! locomotion encoder only (its scene encoder was never trained).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use arrow::array::{ArrayRef, FixedSizeListArray, Float32Array, RecordBatch, StringArray};
use arrow::datatypes::{DataType, Field};
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use mcrl_schemas::channels::EMBED_DIM;
use mcrl_schemas::tables::embeddings_schema;
use mcrl_store::{migrate_legacy, read_embedding_files};
use mcrl_store::{EmbeddingStamp, EmbeddingsWriter, Store, TripletFile};

use crate::checkpoint::{load_model, read_model_file};
use crate::data::{Loader, LoaderConfig};
use crate::error::TrainError;
use crate::model::Objective;
use crate::train::{device_name, parse_device};

/// What an embed run did.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EmbedReport {
    pub model_id: String,
    /// `embeddings/model=<id>` under the store.
    pub path: PathBuf,
    /// Rows written by this run.
    pub rows: usize,
    /// Log folders published by this run.
    pub files: usize,
    pub seconds: f64,
    pub device: String,
    /// The logs embedded by this run.
    #[serde(default)]
    pub logs: Vec<String>,
    /// Logs whose embeddings were already up to date.
    #[serde(default)]
    pub up_to_date: usize,
    /// Logs whose embeddings were removed because their triplets are gone.
    #[serde(default)]
    pub removed: Vec<String>,
    /// Logs rewritten from the old single-folder layout (no model run).
    #[serde(default)]
    pub migrated: usize,
    /// Logs left to other shards.
    #[serde(default)]
    pub not_in_shard: usize,
    /// When the last log was published (Unix seconds): from then on readers see it.
    #[serde(default)]
    pub published_unix_s: Option<f64>,
}

/// How an embed run chooses its logs.
#[derive(Clone, Debug)]
pub struct EmbedOptions {
    /// auto, cpu, cuda or cuda:N.
    pub device: String,
    /// Embed every log again, up to date or not.
    pub all: bool,
    /// This worker's share `(index, count)` of the logs, by a stable hash of the log id.
    pub shard: Option<(u64, u64)>,
    /// Only these logs (all when empty).
    pub logs: Vec<String>,
}

impl EmbedOptions {
    pub fn new(device: &str) -> EmbedOptions {
        EmbedOptions {
            device: device.to_string(),
            all: false,
            shard: None,
            logs: Vec::new(),
        }
    }
}

/// The bucket of a log for `--shard i/n` (the same stable FNV-1a hash as ingest's shards, so
/// one worker embeds the logs it ingested).
pub fn shard_of(log_id: &str, count: u64) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in log_id.as_bytes() {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h % count.max(1)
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

/// A digest of what the model computes with: its checkpoint weights and its configuration.
pub fn model_digest(store: &Path, model_id: &str) -> Result<String, TrainError> {
    let folder = Store::at(store).model(model_id)?;
    let ckpt = folder
        .checkpoint()
        .ok_or_else(|| TrainError::NoCheckpoint {
            model_id: model_id.to_string(),
            dir: folder.dir().to_path_buf(),
        })?;
    let mut hasher = blake3::Hasher::new();
    for file in [ckpt.weights, folder.config_file()] {
        let mut f = std::fs::File::open(&file).map_err(TrainError::io("open", &file))?;
        std::io::copy(&mut f, &mut hasher).map_err(TrainError::io("read", &file))?;
    }
    Ok(hasher.finalize().to_hex().to_string())
}

/// Embeds every log of the store whose embeddings of `model_id` are missing or stale.
pub fn embed(store: &Path, model_id: &str, device: &str) -> Result<EmbedReport, TrainError> {
    embed_with(store, model_id, &EmbedOptions::new(device))
}

/// Embeds the logs chosen by `opts` (see the module documentation).
pub fn embed_with(
    store: &Path,
    model_id: &str,
    opts: &EmbedOptions,
) -> Result<EmbedReport, TrainError> {
    let t0 = Instant::now();
    let dev = parse_device(&opts.device)?;
    let st = Store::at(store);
    let digest = model_digest(store, model_id)?;
    let model_file = read_model_file(store, model_id)?;
    if model_file.model.objective == Objective::Simclr {
        return Err(TrainError::LocomotionOnly {
            model_id: model_id.to_string(),
        });
    }
    // The model's training choice holds for the logs it embeds.
    let fill = serde_json::from_value(model_file.train["fill_absent"].clone()).unwrap_or(None);
    let catalog: HashMap<String, mcrl_store::CatalogEntry> = st
        .catalog()?
        .into_iter()
        .map(|e| (e.log_id.clone(), e))
        .collect();
    let logs = st.triplet_logs()?;
    let what = format!("model {model_id}");
    let chosen = logs.iter().map(|l| l.log_id.as_str());
    crate::absent::check_absent_channels(store, chosen, fill, &what)?;
    if logs.is_empty() {
        return Err(TrainError::NoTriplets {
            root: store.to_path_buf(),
            splits: st.splits()?,
        });
    }
    let job = EmbedJob {
        st: &st,
        model_id,
        digest,
        catalog,
        opts,
    };
    let mut report = EmbedReport {
        model_id: model_id.to_string(),
        path: st.embeddings_dir(model_id),
        rows: 0,
        files: 0,
        seconds: 0.0,
        device: device_name(dev),
        logs: Vec::new(),
        up_to_date: 0,
        removed: Vec::new(),
        migrated: 0,
        not_in_shard: 0,
        published_unix_s: None,
    };
    job.handle_legacy(&logs, &mut report)?;
    let todo = job.select(&logs, &mut report)?;
    if !todo.is_empty() {
        let loaded = load_model(store, model_id, dev)?;
        let _g = tch::no_grad_guard();
        for (log, stamp) in todo {
            report.rows += job.embed_log(&loaded, dev, log, &stamp)?;
            report.published_unix_s = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .ok()
                .map(|d| d.as_secs_f64());
            report.files += 1;
            tracing::info!(model_id, log = log.log_id, "embedded");
            report.logs.push(log.log_id.clone());
        }
    }
    report.seconds = t0.elapsed().as_secs_f64();
    Ok(report)
}

/// One embed run's view of the store and the model.
struct EmbedJob<'a> {
    st: &'a Store,
    model_id: &'a str,
    /// [`model_digest`] of the model.
    digest: String,
    catalog: HashMap<String, mcrl_store::CatalogEntry>,
    opts: &'a EmbedOptions,
}

impl EmbedJob<'_> {
    /// What embeddings of `log` computed now would be stamped with.
    fn stamp_of(
        &self,
        log: &mcrl_store::TripletLog,
    ) -> Result<EmbeddingStamp, mcrl_store::StoreError> {
        Ok(EmbeddingStamp {
            triplets: self
                .st
                .triplets_digest(log, self.catalog.get(&log.log_id))?,
            model: self.digest.clone(),
        })
    }

    /// The share of the logs this worker embeds.
    fn mine(&self, log_id: &str) -> bool {
        self.opts
            .shard
            .is_none_or(|(i, n)| shard_of(log_id, n) == i)
    }

    /// The old single-folder layout: migrated, taken as computed from the store as it is, or
    /// (with `all`, which recomputes everything anyway) removed.
    fn handle_legacy(
        &self,
        logs: &[mcrl_store::TripletLog],
        report: &mut EmbedReport,
    ) -> Result<(), TrainError> {
        let (st, model_id) = (self.st, self.model_id);
        let legacy = st.legacy_embedding_files(model_id)?;
        if legacy.is_empty() {
            return Ok(());
        }
        if self.opts.shard.is_some() {
            // Workers would race on the same folders; one unsharded run migrates.
            return Err(TrainError::Store(mcrl_store::StoreError::Invalid(format!(
                "{} (without --shard: the workers of a sharded run would race on the same \
                 folders)",
                st.legacy_layout_error(model_id)
            ))));
        }
        if self.opts.all {
            for f in &legacy {
                std::fs::remove_file(f).map_err(TrainError::io("remove", f))?;
            }
            return Ok(());
        }
        let by_id: HashMap<&str, &mcrl_store::TripletLog> =
            logs.iter().map(|l| (l.log_id.as_str(), l)).collect();
        let migration = migrate_legacy(st, model_id, &|log_id| match by_id.get(log_id) {
            Some(log) => self.stamp_of(log),
            // Rows of a log that has no triplets any more: stamped so they never match.
            None => Ok(EmbeddingStamp {
                triplets: String::new(),
                model: self.digest.clone(),
            }),
        })?;
        report.migrated = migration.logs;
        tracing::info!(
            model_id,
            logs = migration.logs,
            rows = migration.rows,
            "migrated embeddings from the single-folder layout"
        );
        Ok(())
    }

    /// The logs to embed, with their new stamps; embeddings of logs whose triplets are gone
    /// are removed on the way.
    fn select<'l>(
        &self,
        logs: &'l [mcrl_store::TripletLog],
        report: &mut EmbedReport,
    ) -> Result<Vec<(&'l mcrl_store::TripletLog, EmbeddingStamp)>, TrainError> {
        let (st, model_id, opts) = (self.st, self.model_id, self.opts);
        let mut todo = Vec::new();
        for log in logs {
            if !self.mine(&log.log_id) {
                report.not_in_shard += 1;
                continue;
            }
            if !opts.logs.is_empty() && !opts.logs.contains(&log.log_id) {
                continue;
            }
            let stamp = self.stamp_of(log)?;
            if !opts.all && st.embedding_stamp(model_id, &log.log_id)?.as_ref() == Some(&stamp) {
                report.up_to_date += 1;
            } else {
                todo.push((log, stamp));
            }
        }
        for log_id in st.embedded_logs(model_id)? {
            let selected = opts.logs.is_empty() || opts.logs.contains(&log_id);
            if selected && self.mine(&log_id) && !logs.iter().any(|l| l.log_id == log_id) {
                st.retire_embeddings(model_id, &log_id)?;
                report.removed.push(log_id);
            }
        }
        Ok(todo)
    }

    /// Embeds every triplet of `log` and publishes the log's embeddings; returns the rows.
    fn embed_log(
        &self,
        loaded: &crate::checkpoint::LoadedModel,
        dev: tch::Device,
        log: &mcrl_store::TripletLog,
        stamp: &EmbeddingStamp,
    ) -> Result<usize, TrainError> {
        let cfg = &loaded.config;
        let files = log
            .files
            .iter()
            .map(|path| TripletFile {
                split: log.splits.first().cloned().unwrap_or_default(),
                log: log.log_id.clone(),
                path: path.clone(),
                rows: None,
            })
            .collect();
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
                share: crate::data::Share::WHOLE,
                share_len: None,
            },
        )?;
        let mut out = EmbeddingsWriter::create(self.st, self.model_id, &log.log_id, stamp)?;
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
            out.write(&rb)?;
        }
        Ok(out.publish(self.st)?)
    }
}

/// A model's stored embeddings: triplet id → (locomotion, scene, vision?).
pub struct StoredEmbeddings {
    pub ids: Vec<String>,
    pub locomotion: Vec<f32>,
    pub scene: Vec<f32>,
    pub vision: Option<Vec<f32>>,
    pub index: HashMap<String, usize>,
}

/// Reads every log's embeddings of `model_id` (an empty set when it has none; an error for the
/// old single-folder layout, saying how to migrate). Null or malformed vectors are an error.
pub fn read_embeddings(store: &Path, model_id: &str) -> Result<StoredEmbeddings, TrainError> {
    let st = Store::at(store);
    let files: Vec<PathBuf> = st
        .embedding_files(model_id)?
        .into_iter()
        .flat_map(|(_, f)| f)
        .collect();
    let rows = read_embedding_files(&files, true)?;
    if !rows.ids.is_empty() && rows.dim != EMBED_DIM {
        return Err(TrainError::Input(format!(
            "model {model_id}'s embeddings are {}-d, not {EMBED_DIM}-d",
            rows.dim
        )));
    }
    if let Some(bad) = rows
        .locomotion_valid
        .iter()
        .zip(&rows.scene_valid)
        .position(|(l, s)| !(*l && *s))
    {
        return Err(TrainError::Input(format!(
            "model {model_id}'s embedding of triplet {} is null or not finite",
            rows.ids[bad]
        )));
    }
    let index = rows
        .ids
        .iter()
        .enumerate()
        .map(|(i, id)| (id.clone(), i))
        .collect();
    Ok(StoredEmbeddings {
        ids: rows.ids,
        locomotion: rows.locomotion,
        scene: rows.scene,
        vision: rows.vision,
        index,
    })
}
