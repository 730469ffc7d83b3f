//! The loaded, immutable view of the store that requests read: triplet metadata by id and, per
//! model, the locomotion and scene matrices with their id maps (and HNSW graphs when asked).
//! A new `Catalog` is built off to the side on reload and swapped in whole, so a search never
//! sees a half-loaded index.
//!
//! A reload reads only what changed: every triplet shard and every log's embeddings file is
//! decoded once and kept (by path, size and modification time) in the catalog's
//! [`LoadCache`], so a reload after one new log decodes that log's files and reuses the rest;
//! a model none of whose files changed keeps its matrices (and HNSW graphs) as they are.
//!
//! A damaged log does not stop the server: a log whose catalog row cannot be read, whose
//! published files do not have the sizes its catalog row recorded, or whose triplets cannot be
//! read is left out (its triplets and embeddings), and a damaged embeddings file leaves out
//! that model's rows of the log; each is listed in [`Catalog::damaged`], which `/healthz` and
//! `/metrics` report. Checksums are not computed here (`mcrl verify` does).

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::SystemTime;

use mcrl_store::read_triplet_meta_file;
use mcrl_store::FileStamp;
use mcrl_store::Store;
use mcrl_store::{read_embedding_files, EmbeddingRows};
use serde::Serialize;

use crate::error::ApiError;
use crate::search::{self, Hit, HnswIndex, HnswParams, Matrix};
use crate::store::{self, TripletMeta};

/// Which search structure serves queries.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum IndexKind {
    /// Blocked multi-threaded exact scan (the default).
    #[default]
    Exact,
    /// HNSW graph (approximate), with exact fallback for filters that leave too few hits.
    Hnsw,
}

/// Which embedding space a search ranks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Space {
    Locomotion,
    Scene,
}

impl Space {
    pub fn name(self) -> &'static str {
        match self {
            Space::Locomotion => "locomotion",
            Space::Scene => "scene",
        }
    }
}

/// One embedding space of one model.
pub struct SpaceIndex {
    pub exact: Matrix,
    pub hnsw: Option<HnswIndex>,
}

impl SpaceIndex {
    fn build(rows: &mut [f32], dim: usize, kind: IndexKind) -> Self {
        // Stored vectors should be unit length already; normalise again so cosine = dot.
        rows.chunks_mut(dim).for_each(|r| {
            search::normalize(r);
        });
        let exact = Matrix::from_rows(rows, dim);
        let hnsw = (kind == IndexKind::Hnsw && !exact.is_empty())
            .then(|| HnswIndex::build(&exact, HnswParams::default()));
        Self { exact, hnsw }
    }

    /// Top `k` rows allowed by `filter`. HNSW answers when it can return `k` filtered hits.
    pub fn search(&self, query: &[f32], k: usize, filter: Option<&[bool]>) -> Vec<Hit> {
        if let Some(h) = &self.hnsw {
            if k <= h.params().ef_search {
                let hits = h.search(query, k, filter);
                if hits.len() >= k.min(self.exact.len()) {
                    return hits;
                }
            }
        }
        search::top_k(&self.exact, query, k, filter)
    }
}

/// One model's embeddings.
pub struct ModelIndex {
    pub id: String,
    pub ids: Arc<Vec<String>>,
    pub by_id: Arc<HashMap<String, u32>>,
    /// Index into [`TripletTable::metas`] per row, when the triplet is in the store.
    pub meta: Vec<Option<u32>>,
    /// Rows whose vector is unusable (null or not finite) in each space.
    pub locomotion_valid: Arc<Vec<bool>>,
    pub scene_valid: Arc<Vec<bool>>,
    pub dim: usize,
    pub has_vision: bool,
    pub locomotion: Arc<SpaceIndex>,
    pub scene: Arc<SpaceIndex>,
    /// Its files, one or more per log, with their stamps when loaded.
    pub files: Vec<PathBuf>,
    stamps: Vec<Option<FileStamp>>,
    /// Its files that could not be read, whose rows are left out.
    pub left_out: Vec<Damage>,
}

/// A damaged file that a load left out, with what it took out of the index.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, utoipa::ToSchema)]
pub struct Damage {
    pub log_id: String,
    /// Relative to the store root.
    pub file: String,
    /// What is wrong with it, in a sentence.
    pub problem: String,
    /// `log` (its triplets and every model's embeddings of it) or `embeddings of <model>`.
    pub left_out: String,
}

impl ModelIndex {
    pub fn space(&self, s: Space) -> &SpaceIndex {
        match s {
            Space::Locomotion => &self.locomotion,
            Space::Scene => &self.scene,
        }
    }

    fn valid(&self, s: Space) -> &[bool] {
        match s {
            Space::Locomotion => &self.locomotion_valid,
            Space::Scene => &self.scene_valid,
        }
    }

    /// The stored vector of triplet `id` in space `s`.
    pub fn vector(&self, id: &str, s: Space) -> Option<Vec<f32>> {
        let row = *self.by_id.get(id)? as usize;
        self.valid(s)[row].then(|| self.space(s).exact.row(row))
    }
}

/// All triplet metadata, by id.
#[derive(Default)]
pub struct TripletTable {
    pub metas: Vec<TripletMeta>,
    pub by_id: HashMap<String, u32>,
    pub files: Vec<PathBuf>,
}

impl TripletTable {
    pub fn get(&self, id: &str) -> Option<&TripletMeta> {
        self.by_id.get(id).map(|i| &self.metas[*i as usize])
    }

    pub fn file(&self, m: &TripletMeta) -> &Path {
        &self.files[m.file as usize]
    }
}

/// Split and log filters of a search (empty set: no filter on that key).
#[derive(Default, Debug)]
pub struct Filters {
    pub splits: HashSet<String>,
    pub logs: HashSet<String>,
}

impl Filters {
    pub fn is_empty(&self) -> bool {
        self.splits.is_empty() && self.logs.is_empty()
    }
}

/// What a catalog decoded from each file, kept for the next reload.
#[derive(Default)]
pub struct LoadCache {
    triplets: HashMap<PathBuf, (FileStamp, Arc<Vec<TripletMeta>>)>,
    embeddings: HashMap<PathBuf, (FileStamp, Arc<EmbeddingRows>)>,
}

impl LoadCache {
    /// How many files the cache holds (triplet shards, embedding files).
    pub fn files(&self) -> (usize, usize) {
        (self.triplets.len(), self.embeddings.len())
    }
}

/// Everything the server answers from, built in one go.
pub struct Catalog {
    pub triplets: TripletTable,
    pub models: BTreeMap<String, ModelIndex>,
    pub default_model: Option<String>,
    pub kind: IndexKind,
    pub loaded_at: SystemTime,
    pub fingerprint: u64,
    pub generation: u64,
    /// Decoded files, reused by [`Catalog::reload`].
    pub cache: LoadCache,
    /// Files decoded by the load that built this catalog (the rest came from the cache).
    pub decoded_files: usize,
    /// Damaged files and what they left out, sorted by log and file.
    pub damaged: Vec<Damage>,
}

impl Catalog {
    /// An empty catalog (nothing loaded yet).
    pub fn empty(kind: IndexKind) -> Self {
        Self {
            triplets: TripletTable::default(),
            models: BTreeMap::new(),
            default_model: None,
            kind,
            loaded_at: SystemTime::now(),
            fingerprint: 0,
            generation: 0,
            cache: LoadCache::default(),
            decoded_files: 0,
            damaged: Vec::new(),
        }
    }

    /// Reads the store under `root` (blocking; run it off the async runtime).
    pub fn load(
        root: &Path,
        kind: IndexKind,
        default_model: Option<&str>,
        generation: u64,
    ) -> Result<Self, ApiError> {
        Self::build(root, kind, default_model, generation, None)
    }

    /// Reads the store again, decoding only the files that changed since `prev` was built.
    pub fn reload(
        prev: &Catalog,
        root: &Path,
        kind: IndexKind,
        default_model: Option<&str>,
        generation: u64,
    ) -> Result<Self, ApiError> {
        Self::build(root, kind, default_model, generation, Some(prev))
    }

    fn build(
        root: &Path,
        kind: IndexKind,
        default_model: Option<&str>,
        generation: u64,
        prev: Option<&Catalog>,
    ) -> Result<Self, ApiError> {
        let fingerprint = store::fingerprint(root);
        let empty_cache = LoadCache::default();
        let mut load = Load {
            root,
            st: Store::at(root),
            old: prev.map(|p| &p.cache).unwrap_or(&empty_cache),
            cache: LoadCache::default(),
            decoded: 0,
            damaged: Vec::new(),
            excluded: HashSet::new(),
        };
        load.leave_out_damaged_logs()?;
        let triplets = load.triplets()?;
        // A model index can be kept only if it was built the same way.
        let prev_models = prev.filter(|p| p.kind == kind).map(|p| &p.models);
        let mut models = BTreeMap::new();
        for id in load.st.embedding_models()? {
            let kept = prev_models.and_then(|m| m.get(&id));
            if let Some(index) = load.model(&id, kept, kind, &triplets)? {
                load.damaged.extend(index.left_out.iter().cloned());
                models.insert(id, index);
            }
        }
        let mut damaged = load.damaged;
        damaged.sort_by(|a, b| (&a.log_id, &a.file).cmp(&(&b.log_id, &b.file)));
        Ok(Self {
            triplets,
            default_model: pick_default_model(&models, default_model),
            models,
            kind,
            loaded_at: SystemTime::now(),
            fingerprint,
            generation,
            cache: load.cache,
            decoded_files: load.decoded,
            damaged,
        })
    }

    /// The model a request names, or the default one.
    pub fn model(&self, requested: Option<&str>) -> Result<&ModelIndex, ApiError> {
        let name = match requested.or(self.default_model.as_deref()) {
            Some(n) => n,
            None => {
                return Err(ApiError::NotFound(
                    "no embeddings in the store yet; compute them with `mcrl embed`".into(),
                ))
            }
        };
        self.models.get(name).ok_or_else(|| {
            let known: Vec<&str> = self.models.keys().map(String::as_str).collect();
            ApiError::NotFound(format!(
                "unknown model '{name}'; available: [{}]",
                known.join(", ")
            ))
        })
    }

    /// The allowed-rows mask of `filters` over `model`'s rows (also excludes unusable vectors
    /// of space `s`); `None` when every row is allowed.
    pub fn row_filter(&self, model: &ModelIndex, s: Space, filters: &Filters) -> Option<Vec<bool>> {
        let valid = model.valid(s);
        let all_valid = valid.iter().all(|v| *v);
        if filters.is_empty() && all_valid {
            return None;
        }
        Some(
            (0..model.ids.len())
                .map(|r| {
                    if !valid[r] {
                        return false;
                    }
                    let meta = model.meta[r].map(|i| &self.triplets.metas[i as usize]);
                    let split_ok = filters.splits.is_empty()
                        || meta.is_some_and(|m| filters.splits.contains(&m.split));
                    let log_ok = filters.logs.is_empty() || {
                        let log = meta.map(|m| m.log_id.as_str()).or_else(|| {
                            mcrl_schemas::tables::parse_triplet_id(&model.ids[r]).map(|(l, _)| l)
                        });
                        log.is_some_and(|l| filters.logs.contains(l))
                    };
                    split_ok && log_ok
                })
                .collect(),
        )
    }

    /// Total vectors over all models and spaces (for metrics).
    pub fn vectors(&self) -> usize {
        self.models.values().map(|m| 2 * m.ids.len()).sum()
    }
}

/// The model configured, else the newest (latest file mtime; ties go to the larger id).
fn pick_default_model(
    models: &BTreeMap<String, ModelIndex>,
    configured: Option<&str>,
) -> Option<String> {
    if let Some(m) = configured {
        return Some(m.to_string());
    }
    let newest = |m: &ModelIndex| {
        m.stamps
            .iter()
            .filter_map(|s| s.and_then(|s| s.modified))
            .max()
    };
    models
        .values()
        .max_by(|a, b| newest(a).cmp(&newest(b)).then(a.id.cmp(&b.id)))
        .map(|m| m.id.clone())
}

/// One load of the store in progress: what it decoded, cached and left out so far.
struct Load<'a> {
    root: &'a Path,
    st: Store,
    /// What the previous catalog decoded.
    old: &'a LoadCache,
    cache: LoadCache,
    decoded: usize,
    damaged: Vec<Damage>,
    /// Logs left out whole.
    excluded: HashSet<String>,
}

impl Load<'_> {
    fn relative(&self, p: &Path) -> String {
        p.strip_prefix(self.root)
            .unwrap_or(p)
            .to_string_lossy()
            .replace('\\', "/")
    }

    fn leave_out(&mut self, log: &str, file: String, problem: String) {
        self.excluded.insert(log.to_string());
        self.damaged.push(Damage {
            log_id: log.to_string(),
            file,
            problem,
            left_out: "log".into(),
        });
    }

    /// Logs left out whole: unreadable catalog rows, and rows whose files are not the size
    /// recorded (a stat each).
    fn leave_out_damaged_logs(&mut self) -> Result<(), ApiError> {
        let (entries, bad_rows) = self.st.catalog_checked()?;
        for (log, p) in bad_rows {
            self.leave_out(&log, p.file, p.detail);
        }
        for e in &entries {
            let problems = self.st.check_log_files(e, None, false);
            for p in problems {
                self.leave_out(&e.log_id, p.file, p.detail);
            }
        }
        Ok(())
    }

    /// Every readable triplet shard's metadata (a log with one unreadable shard is left out
    /// whole), sorted by split, log, start frame and id.
    fn triplets(&mut self) -> Result<TripletTable, ApiError> {
        let mut loaded = Vec::new();
        for shard in self.st.triplet_shards(&[])? {
            if self.excluded.contains(&shard.log) {
                continue;
            }
            let stamp = FileStamp::of(&shard.path);
            let rows = match (stamp, self.old.triplets.get(&shard.path)) {
                (Some(s), Some((was, rows))) if *was == s => rows.clone(),
                _ => {
                    self.decoded += 1;
                    match read_triplet_meta_file(&shard.path, &shard.split, &shard.log, 0) {
                        Ok(rows) => Arc::new(rows),
                        Err(e) => {
                            let file = self.relative(&shard.path);
                            self.leave_out(&shard.log, file, e.to_string());
                            continue;
                        }
                    }
                }
            };
            loaded.push((shard, stamp, rows));
        }
        let mut metas = Vec::new();
        let mut files = Vec::new();
        for (shard, stamp, rows) in loaded {
            if self.excluded.contains(&shard.log) {
                continue;
            }
            let file = files.len() as u32;
            metas.extend(rows.iter().map(|m| TripletMeta { file, ..m.clone() }));
            if let Some(s) = stamp {
                self.cache.triplets.insert(shard.path.clone(), (s, rows));
            }
            files.push(shard.path);
        }
        fn order(m: &TripletMeta) -> (&str, &str, Option<i64>, &str) {
            (&m.split, &m.log_id, m.start_frame, &m.triplet_id)
        }
        metas.sort_by(|a, b| order(a).cmp(&order(b)));
        let by_id = metas
            .iter()
            .enumerate()
            .map(|(i, m)| (m.triplet_id.clone(), i as u32))
            .collect::<HashMap<_, _>>();
        Ok(TripletTable {
            metas,
            by_id,
            files,
        })
    }

    /// Model `id`'s index: `prev`'s when none of its files changed, else built from its files
    /// (decoding only those that changed). `None` when it has no files outside left-out logs.
    fn model(
        &mut self,
        id: &str,
        prev: Option<&ModelIndex>,
        kind: IndexKind,
        triplets: &TripletTable,
    ) -> Result<Option<ModelIndex>, ApiError> {
        let files: Vec<PathBuf> = self
            .st
            .embedding_files(id)?
            .into_iter()
            .filter(|(log, _)| !self.excluded.contains(log))
            .flat_map(|(_, f)| f)
            .collect();
        if files.is_empty() {
            return Ok(None);
        }
        let stamps: Vec<Option<FileStamp>> = files.iter().map(|f| FileStamp::of(f)).collect();
        let unchanged = prev.filter(|m| {
            m.files == files && m.stamps == stamps && stamps.iter().all(Option::is_some)
        });
        for (f, s) in files.iter().zip(&stamps) {
            if let (Some(s), Some((was, rows))) = (s, self.old.embeddings.get(f)) {
                if was == s {
                    self.cache.embeddings.insert(f.clone(), (*s, rows.clone()));
                }
            }
        }
        if let Some(m) = unchanged {
            return Ok(Some(m.kept(files, stamps, triplets)));
        }
        let (parts, left_out) = self.embedding_parts(id, &files, &stamps);
        let mut index = build_model(id, &parts, files, stamps, kind, triplets)?;
        index.left_out = left_out;
        Ok(Some(index))
    }

    /// The decoded rows of each readable embeddings file of model `id` (from the cache when
    /// unchanged), and the files that could not be read.
    fn embedding_parts(
        &mut self,
        id: &str,
        files: &[PathBuf],
        stamps: &[Option<FileStamp>],
    ) -> (Vec<Arc<EmbeddingRows>>, Vec<Damage>) {
        let mut parts = Vec::with_capacity(files.len());
        let mut left_out = Vec::new();
        for (f, s) in files.iter().zip(stamps) {
            if let Some((_, rows)) = self.cache.embeddings.get(f) {
                parts.push(rows.clone());
                continue;
            }
            self.decoded += 1;
            match read_embedding_files(std::slice::from_ref(f), false) {
                Ok(rows) => {
                    let rows = Arc::new(rows);
                    if let Some(s) = s {
                        self.cache.embeddings.insert(f.clone(), (*s, rows.clone()));
                    }
                    parts.push(rows);
                }
                Err(e) => {
                    let log = f
                        .parent()
                        .and_then(|d| d.file_name())
                        .map(|n| n.to_string_lossy().to_string())
                        .unwrap_or_default();
                    left_out.push(Damage {
                        log_id: log.strip_prefix("log=").unwrap_or(&log).to_string(),
                        file: self.relative(f),
                        problem: e.to_string(),
                        left_out: format!("embeddings of {id}"),
                    });
                }
            }
        }
        (parts, left_out)
    }
}

impl ModelIndex {
    /// This index, kept for a reload in which none of its files changed (its rows' metadata
    /// is looked up again in the new triplet table).
    fn kept(
        &self,
        files: Vec<PathBuf>,
        stamps: Vec<Option<FileStamp>>,
        triplets: &TripletTable,
    ) -> ModelIndex {
        ModelIndex {
            id: self.id.clone(),
            ids: self.ids.clone(),
            by_id: self.by_id.clone(),
            meta: self
                .ids
                .iter()
                .map(|s| triplets.by_id.get(s).copied())
                .collect(),
            locomotion_valid: self.locomotion_valid.clone(),
            scene_valid: self.scene_valid.clone(),
            dim: self.dim,
            has_vision: self.has_vision,
            locomotion: self.locomotion.clone(),
            scene: self.scene.clone(),
            files,
            stamps,
            left_out: self.left_out.clone(),
        }
    }
}

/// Builds one model's index from its files' rows (in file order).
fn build_model(
    id: &str,
    parts: &[Arc<EmbeddingRows>],
    files: Vec<PathBuf>,
    stamps: Vec<Option<FileStamp>>,
    kind: IndexKind,
    triplets: &TripletTable,
) -> Result<ModelIndex, ApiError> {
    let dim = parts.iter().map(|p| p.dim).find(|d| *d > 0).unwrap_or(0);
    if let Some(p) = parts.iter().find(|p| !p.ids.is_empty() && p.dim != dim) {
        return Err(ApiError::Store(format!(
            "model {id}: embedding files disagree on the dimension ({} and {dim}; first: {})",
            p.dim,
            files
                .first()
                .map(|f| f.display().to_string())
                .unwrap_or_default()
        )));
    }
    let n: usize = parts.iter().map(|p| p.ids.len()).sum();
    let mut ids = Vec::with_capacity(n);
    let (mut loco, mut scene) = (Vec::with_capacity(n * dim), Vec::with_capacity(n * dim));
    let (mut loco_ok, mut scene_ok) = (Vec::with_capacity(n), Vec::with_capacity(n));
    let mut has_vision = false;
    for p in parts {
        ids.extend(p.ids.iter().cloned());
        loco.extend_from_slice(&p.locomotion);
        scene.extend_from_slice(&p.scene);
        loco_ok.extend_from_slice(&p.locomotion_valid);
        scene_ok.extend_from_slice(&p.scene_valid);
        has_vision |= p.has_vision;
    }
    let by_id = ids
        .iter()
        .enumerate()
        .map(|(i, s)| (s.clone(), i as u32))
        .collect::<HashMap<_, _>>();
    let meta = ids.iter().map(|s| triplets.by_id.get(s).copied()).collect();
    let (locomotion, scene) = if dim == 0 {
        let empty = || SpaceIndex {
            exact: Matrix::from_rows(&[], 1),
            hnsw: None,
        };
        (empty(), empty())
    } else {
        (
            SpaceIndex::build(&mut loco, dim, kind),
            SpaceIndex::build(&mut scene, dim, kind),
        )
    };
    Ok(ModelIndex {
        id: id.to_string(),
        ids: Arc::new(ids),
        by_id: Arc::new(by_id),
        meta,
        locomotion_valid: Arc::new(loco_ok),
        scene_valid: Arc::new(scene_ok),
        dim,
        has_vision,
        locomotion: Arc::new(locomotion),
        scene: Arc::new(scene),
        files,
        stamps,
        left_out: Vec::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{ArrayRef, FixedSizeListArray, Float32Array, RecordBatch, StringArray};
    use arrow::datatypes::{DataType, Field, Schema};
    use mcrl_schemas::channels::EMBED_DIM;
    use mcrl_schemas::tables::embeddings_schema;
    use mcrl_store::{EmbeddingStamp, EmbeddingsWriter};

    /// Publishes `n` triplets (ids and log only) and their embeddings for `log`.
    fn add_log(store: &Store, log: &str, n: usize) {
        let ids: Vec<String> = (0..n).map(|i| format!("{log}:{}", i * 80)).collect();
        let schema = Arc::new(Schema::new(vec![
            Field::new("triplet_id", DataType::Utf8, false),
            Field::new("log_id", DataType::Utf8, false),
        ]));
        let meta = RecordBatch::try_new(
            schema,
            vec![
                Arc::new(StringArray::from(ids.clone())),
                Arc::new(StringArray::from(vec![log; n])),
            ],
        )
        .unwrap();
        mcrl_store::write_triplets(store, "train", log, &[meta]).unwrap();
        let vectors = |v: f32| -> ArrayRef {
            let mut values = vec![0f32; n * EMBED_DIM];
            for (i, row) in values.chunks_mut(EMBED_DIM).enumerate() {
                row[i % EMBED_DIM] = v;
            }
            Arc::new(
                FixedSizeListArray::try_new(
                    Arc::new(Field::new("item", DataType::Float32, false)),
                    EMBED_DIM as i32,
                    Arc::new(Float32Array::from(values)),
                    None,
                )
                .unwrap(),
            )
        };
        let batch = RecordBatch::try_new(
            embeddings_schema(),
            vec![
                Arc::new(StringArray::from(ids)),
                vectors(1.0),
                vectors(2.0),
                mcrl_store::null_vectors(n).unwrap(),
            ],
        )
        .unwrap();
        let stamp = EmbeddingStamp {
            triplets: "t".into(),
            model: "m".into(),
        };
        let mut w = EmbeddingsWriter::create(store, "m1", log, &stamp).unwrap();
        w.write(&batch).unwrap();
        w.publish(store).unwrap();
    }

    #[test]
    fn a_reload_decodes_only_the_new_logs_files() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        add_log(&store, "a", 3);
        add_log(&store, "b", 2);
        let first = Catalog::load(dir.path(), IndexKind::Exact, None, 1).unwrap();
        assert_eq!(
            first.decoded_files, 4,
            "two triplet shards, two embedding files"
        );
        assert_eq!(first.models["m1"].ids.len(), 5);

        // Nothing changed: nothing is decoded and the model's matrices are kept as they are.
        let same = Catalog::reload(&first, dir.path(), IndexKind::Exact, None, 2).unwrap();
        assert_eq!(same.decoded_files, 0);
        assert!(Arc::ptr_eq(
            &same.models["m1"].scene,
            &first.models["m1"].scene
        ));

        // One more log: only its two files are read; every row is searchable.
        add_log(&store, "c", 4);
        let more = Catalog::reload(&same, dir.path(), IndexKind::Exact, None, 3).unwrap();
        assert_eq!(more.decoded_files, 2);
        let m = &more.models["m1"];
        assert_eq!(m.ids.len(), 9);
        assert_eq!(more.cache.files(), (3, 3));
        let id = "c:80";
        let row = m.by_id[id] as usize;
        assert_eq!(
            m.meta[row].map(|i| more.triplets.metas[i as usize].log_id.as_str()),
            Some("c")
        );
        let hits = m
            .scene
            .search(&m.vector(id, Space::Locomotion).unwrap(), 1, None);
        assert_eq!(
            m.ids[hits[0].index as usize], "a:80",
            "rows of several logs share one index"
        );

        // A rewritten log is decoded again (its file stamp changed).
        add_log(&store, "a", 1);
        let again = Catalog::reload(&more, dir.path(), IndexKind::Exact, None, 4).unwrap();
        assert_eq!(again.decoded_files, 2);
        assert_eq!(again.models["m1"].ids.len(), 7);
    }

    #[test]
    fn a_damaged_log_is_left_out_and_reported() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        add_log(&store, "a", 3);
        add_log(&store, "b", 2);
        add_log(&store, "c", 4);
        // b: truncated triplets; c: a damaged embeddings file.
        let shard = store.triplets_dir("train", "b").join("part-0.parquet");
        let len = std::fs::metadata(&shard).unwrap().len();
        std::fs::OpenOptions::new()
            .write(true)
            .open(&shard)
            .unwrap()
            .set_len(len / 2)
            .unwrap();
        std::fs::write(
            store.embeddings_log_dir("m1", "c").join("part-0.parquet"),
            b"not parquet",
        )
        .unwrap();
        let c = Catalog::load(dir.path(), IndexKind::Exact, None, 1).unwrap();
        assert_eq!(c.triplets.metas.len(), 7, "a and c");
        assert!(c.triplets.get("b:0").is_none());
        assert_eq!(c.models["m1"].ids.len(), 3, "only a's embeddings");
        let damaged: Vec<(&str, &str, &str)> = c
            .damaged
            .iter()
            .map(|d| (d.log_id.as_str(), d.file.as_str(), d.left_out.as_str()))
            .collect();
        assert_eq!(
            damaged,
            vec![
                ("b", "triplets/split=train/log=b/part-0.parquet", "log"),
                (
                    "c",
                    "embeddings/model=m1/log=c/part-0.parquet",
                    "embeddings of m1"
                ),
            ]
        );
        assert!(
            c.damaged[0].problem.contains("part-0.parquet"),
            "{:?}",
            c.damaged[0]
        );
        // A reload that reuses the model keeps reporting its damage.
        let again = Catalog::reload(&c, dir.path(), IndexKind::Exact, None, 2).unwrap();
        assert_eq!(again.damaged.len(), 2);
    }
}
