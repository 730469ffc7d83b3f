//! The loaded, immutable view of the store that requests read: triplet metadata by id and, per
//! model, the locomotion and scene matrices with their id maps (and HNSW graphs when asked).
//! A new `Catalog` is built off to the side on reload and swapped in whole, so a search never
//! sees a half-loaded index.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::SystemTime;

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
    pub ids: Vec<String>,
    pub by_id: HashMap<String, u32>,
    /// Index into [`TripletTable::metas`] per row, when the triplet is in the store.
    pub meta: Vec<Option<u32>>,
    /// Rows whose vector is unusable (null or not finite) in each space.
    pub locomotion_valid: Vec<bool>,
    pub scene_valid: Vec<bool>,
    pub dim: usize,
    pub has_vision: bool,
    pub locomotion: SpaceIndex,
    pub scene: SpaceIndex,
    pub files: Vec<PathBuf>,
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

/// Everything the server answers from, built in one go.
pub struct Catalog {
    pub triplets: TripletTable,
    pub models: BTreeMap<String, ModelIndex>,
    pub default_model: Option<String>,
    pub kind: IndexKind,
    pub loaded_at: SystemTime,
    pub fingerprint: u64,
    pub generation: u64,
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
        }
    }

    /// Reads the store under `root` (blocking; run it off the async runtime).
    pub fn load(
        root: &Path,
        kind: IndexKind,
        default_model: Option<&str>,
        generation: u64,
    ) -> Result<Self, ApiError> {
        let fingerprint = store::fingerprint(root);
        let (mut metas, files) = store::read_triplet_meta(root)?;
        metas.sort_by(|a, b| {
            (
                a.split.as_str(),
                a.log_id.as_str(),
                a.start_frame,
                a.triplet_id.as_str(),
            )
                .cmp(&(
                    b.split.as_str(),
                    b.log_id.as_str(),
                    b.start_frame,
                    b.triplet_id.as_str(),
                ))
        });
        let by_id = metas
            .iter()
            .enumerate()
            .map(|(i, m)| (m.triplet_id.clone(), i as u32))
            .collect::<HashMap<_, _>>();
        let triplets = TripletTable {
            metas,
            by_id,
            files,
        };
        let mut models = BTreeMap::new();
        for (id, files) in store::model_dirs(root) {
            let mut rows = store::read_embeddings(&files)?;
            let dim = rows.dim;
            let by_id = rows
                .ids
                .iter()
                .enumerate()
                .map(|(i, s)| (s.clone(), i as u32))
                .collect::<HashMap<_, _>>();
            let meta = rows
                .ids
                .iter()
                .map(|s| triplets.by_id.get(s).copied())
                .collect();
            let (locomotion, scene) = if dim == 0 {
                let empty = || SpaceIndex {
                    exact: Matrix::from_rows(&[], 1),
                    hnsw: None,
                };
                (empty(), empty())
            } else {
                (
                    SpaceIndex::build(&mut rows.locomotion, dim, kind),
                    SpaceIndex::build(&mut rows.scene, dim, kind),
                )
            };
            models.insert(
                id.clone(),
                ModelIndex {
                    id,
                    ids: rows.ids,
                    by_id,
                    meta,
                    locomotion_valid: rows.locomotion_valid,
                    scene_valid: rows.scene_valid,
                    dim,
                    has_vision: rows.has_vision,
                    locomotion,
                    scene,
                    files,
                },
            );
        }
        // Default: the model named in the config, else the newest (latest file mtime; ties
        // go to the larger id).
        let newest = |m: &ModelIndex| {
            m.files
                .iter()
                .filter_map(|f| f.metadata().and_then(|md| md.modified()).ok())
                .max()
        };
        let default_model = match default_model {
            Some(m) => Some(m.to_string()),
            None => models
                .values()
                .max_by(|a, b| newest(a).cmp(&newest(b)).then(a.id.cmp(&b.id)))
                .map(|m| m.id.clone()),
        };
        Ok(Self {
            triplets,
            models,
            default_model,
            kind,
            loaded_at: SystemTime::now(),
            fingerprint,
            generation,
        })
    }

    /// The model a request names, or the default one.
    pub fn model(&self, requested: Option<&str>) -> Result<&ModelIndex, ApiError> {
        let name = match requested.or(self.default_model.as_deref()) {
            Some(n) => n,
            None => {
                return Err(ApiError::NotFound(
                    "no embeddings in the store yet (embeddings/model=<id>/ is empty)".into(),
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
