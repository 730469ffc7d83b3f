//! HTTP handlers: each validates its input, asks the catalog / search / SQL modules, and
//! shapes the JSON answer. No handler panics or answers 5xx on client input.

use std::collections::HashSet;
use std::hash::{Hash, Hasher};
use std::time::UNIX_EPOCH;

use axum::body::Body;
use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{Html, IntoResponse, Response};
use axum::Json;
use mcrl_schemas::channels::{CHANNELS, FRAME_STEP_NS, N_ACTION, N_STATE, WINDOW_FRAMES};
use mcrl_schemas::tables::SUMMARY_COLUMNS;
use serde::Deserialize;
use serde_json::{json, Value};

use crate::catalog::{Catalog, Filters, ModelIndex, Space};
use crate::error::ApiError;
use crate::search::{self, Hit};
use crate::sql;
use crate::state::AppState;
use crate::store::{self, TripletMeta};
use crate::util::{base64_decode, path_segment, ApiJson, ApiQuery};

pub const MAX_K: i64 = 1000;
pub const DEFAULT_K: i64 = 10;
/// Most ids one `GET /v1/triplets` page returns.
pub const MAX_LIST_LIMIT: usize = 1000;
/// Largest `offset` of `GET /v1/triplets`.
pub const MAX_OFFSET: usize = 1_000_000_000;

const INDEX_HTML: &str = include_str!("../static/index.html");

/// A window given either flat (frame-major) or as one array per frame.
pub enum Window {
    Flat(Vec<f64>),
    Nested(Vec<Vec<f64>>),
}

/// Most numbers a window may have (240 frames × 25 state channels); a longer array is refused
/// while it is parsed, so that a large body cannot become a much larger parsed value.
const MAX_WINDOW_NUMBERS: usize = WINDOW_FRAMES * N_STATE;

impl<'de> Deserialize<'de> for Window {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::{Error, SeqAccess, Visitor};

        /// One element: a number (flat window) or a frame (nested window).
        enum Elem {
            Num(f64),
            Row(Vec<f64>),
        }
        impl<'de> Deserialize<'de> for Elem {
            fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                struct V;
                impl<'de> Visitor<'de> for V {
                    type Value = Elem;
                    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                        f.write_str("a number or an array of numbers")
                    }
                    fn visit_f64<E: Error>(self, v: f64) -> Result<Elem, E> {
                        Ok(Elem::Num(v))
                    }
                    fn visit_i64<E: Error>(self, v: i64) -> Result<Elem, E> {
                        Ok(Elem::Num(v as f64))
                    }
                    fn visit_u64<E: Error>(self, v: u64) -> Result<Elem, E> {
                        Ok(Elem::Num(v as f64))
                    }
                    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Elem, A::Error> {
                        let mut row = Vec::new();
                        while let Some(x) = seq.next_element::<f64>()? {
                            if row.len() == N_STATE {
                                return Err(A::Error::custom(format!(
                                    "a frame has at most {N_STATE} numbers"
                                )));
                            }
                            row.push(x);
                        }
                        Ok(Elem::Row(row))
                    }
                }
                d.deserialize_any(V)
            }
        }

        struct W;
        impl<'de> Visitor<'de> for W {
            type Value = Window;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("an array of numbers or an array of arrays of numbers")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Window, A::Error> {
                let (mut flat, mut rows) = (Vec::new(), Vec::new());
                while let Some(e) = seq.next_element::<Elem>()? {
                    match e {
                        Elem::Num(x) if rows.is_empty() => flat.push(x),
                        Elem::Row(r) if flat.is_empty() => rows.push(r),
                        _ => {
                            return Err(A::Error::custom(
                                "a window is all numbers or all arrays, not a mix",
                            ))
                        }
                    }
                    if flat.len() > MAX_WINDOW_NUMBERS || rows.len() > WINDOW_FRAMES {
                        return Err(A::Error::custom(format!(
                            "a window has at most {WINDOW_FRAMES} frames \
                             ({MAX_WINDOW_NUMBERS} numbers)"
                        )));
                    }
                }
                Ok(if rows.is_empty() {
                    Window::Flat(flat)
                } else {
                    Window::Nested(rows)
                })
            }
        }
        d.deserialize_seq(W)
    }
}

/// Longest raw embedding accepted while parsing (far above any model's dimension).
const MAX_EMBEDDING_NUMBERS: usize = 4096;

/// `embedding`: an array of numbers, refused while parsed past [`MAX_EMBEDDING_NUMBERS`].
fn bounded_numbers<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<Vec<f64>>, D::Error> {
    use serde::de::{Error, SeqAccess, Visitor};
    struct V;
    impl<'de> Visitor<'de> for V {
        type Value = Option<Vec<f64>>;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("an array of numbers")
        }
        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
            let mut v = Vec::new();
            while let Some(x) = seq.next_element::<f64>()? {
                if v.len() == MAX_EMBEDDING_NUMBERS {
                    return Err(A::Error::custom(format!(
                        "an embedding has at most {MAX_EMBEDDING_NUMBERS} numbers"
                    )));
                }
                v.push(x);
            }
            Ok(Some(v))
        }
    }
    d.deserialize_seq(V)
}

#[derive(Deserialize)]
#[serde(untagged)]
pub enum OneOrMany {
    One(String),
    Many(Vec<String>),
}

impl OneOrMany {
    fn into_set(self) -> HashSet<String> {
        match self {
            OneOrMany::One(s) => [s].into(),
            OneOrMany::Many(v) => v.into_iter().collect(),
        }
    }
}

/// A search body. A field that is there must have a value: `null` is refused like any other
/// wrong type (the OpenAPI description declares none of them nullable).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SearchRequest {
    #[serde(default, deserialize_with = "present")]
    triplet_id: Option<String>,
    #[serde(default, deserialize_with = "bounded_numbers")]
    embedding: Option<Vec<f64>>,
    #[serde(default, deserialize_with = "present")]
    state: Option<Window>,
    #[serde(default, deserialize_with = "present")]
    image: Option<String>,
    #[serde(default, deserialize_with = "present")]
    action: Option<Window>,
    #[serde(default, deserialize_with = "present")]
    k: Option<i64>,
    #[serde(default, deserialize_with = "present")]
    model: Option<String>,
    #[serde(default, deserialize_with = "present")]
    split: Option<OneOrMany>,
    #[serde(default, deserialize_with = "present")]
    log: Option<OneOrMany>,
}

/// An optional field that, when given, must not be `null`.
fn present<'de, D: serde::Deserializer<'de>, T: Deserialize<'de>>(
    d: D,
) -> Result<Option<T>, D::Error> {
    T::deserialize(d).map(Some)
}

/// Checks a window's shape (`frames × channels`) and that every number is a finite f32.
fn window(w: Window, channels: usize, what: &str) -> Result<Vec<f32>, ApiError> {
    let flat: Vec<f64> = match w {
        Window::Flat(v) => v,
        Window::Nested(rows) => {
            if rows.len() != WINDOW_FRAMES || rows.iter().any(|r| r.len() != channels) {
                return Err(ApiError::bad(format!(
                    "{what} must be {WINDOW_FRAMES} frames × {channels} channels \
                     (or {} numbers frame-major)",
                    WINDOW_FRAMES * channels
                )));
            }
            rows.into_iter().flatten().collect()
        }
    };
    if flat.len() != WINDOW_FRAMES * channels {
        return Err(ApiError::bad(format!(
            "{what} must have {} numbers ({WINDOW_FRAMES} frames × {channels} channels), got {}",
            WINDOW_FRAMES * channels,
            flat.len()
        )));
    }
    finite(&flat, what)
}

fn finite(v: &[f64], what: &str) -> Result<Vec<f32>, ApiError> {
    v.iter()
        .enumerate()
        .map(|(i, x)| {
            let f = *x as f32;
            if f.is_finite() {
                Ok(f)
            } else {
                Err(ApiError::bad(format!(
                    "{what}[{i}] = {x} is not a finite 32-bit number"
                )))
            }
        })
        .collect()
}

/// Locomotion → scene (`Space::Scene` is ranked) or scene → locomotion.
pub async fn search(
    st: AppState,
    ranked: Space,
    req: SearchRequest,
) -> Result<Json<Value>, ApiError> {
    let k = req.k.unwrap_or(DEFAULT_K);
    if !(1..=MAX_K).contains(&k) {
        return Err(ApiError::bad(format!(
            "k must be between 1 and {MAX_K}, got {k}"
        )));
    }
    let k = k as usize;
    // Large answers cost memory and JSON time: only a few at once.
    let _permit = if k > crate::limits::LARGE_K {
        Some(st.limits.large_search.enter()?)
    } else {
        None
    };
    let query_space = match ranked {
        Space::Scene => Space::Locomotion,
        Space::Locomotion => Space::Scene,
    };
    let given = [
        req.triplet_id.is_some(),
        req.embedding.is_some(),
        req.state.is_some(),
        req.image.is_some() || req.action.is_some(),
    ];
    let expected = match ranked {
        Space::Scene => "`triplet_id`, `embedding` or `state`",
        Space::Locomotion => "`triplet_id`, `embedding` or `image` + `action`",
    };
    if given.iter().filter(|g| **g).count() != 1 {
        return Err(ApiError::bad(format!("give exactly one of {expected}")));
    }
    if ranked == Space::Scene && given[3] {
        return Err(ApiError::bad(
            "image + action queries search scene → locomotion: POST /v1/search/locomotion",
        ));
    }
    if ranked == Space::Locomotion && given[2] {
        return Err(ApiError::bad(
            "state queries search locomotion → scene: POST /v1/search/scenes",
        ));
    }
    let catalog = st.catalog();
    let model = catalog.model(req.model.as_deref())?;
    let model_id = model.id.clone();

    let (mut q, query_desc) = if let Some(id) = &req.triplet_id {
        let v = model.vector(id, query_space).ok_or_else(|| {
            if model.by_id.contains_key(id) {
                ApiError::NotFound(format!(
                    "triplet '{id}' has no usable {} embedding in model '{model_id}'",
                    query_space.name()
                ))
            } else if catalog.triplets.get(id).is_some() {
                ApiError::NotFound(format!(
                    "triplet '{id}' has no embeddings in model '{model_id}'"
                ))
            } else {
                ApiError::NotFound(format!("unknown triplet_id '{id}'"))
            }
        })?;
        (v, json!({ "triplet_id": id }))
    } else if let Some(e) = &req.embedding {
        if e.len() != model.dim {
            return Err(ApiError::bad(format!(
                "embedding must have {} numbers (model '{model_id}'), got {}",
                model.dim,
                e.len()
            )));
        }
        (finite(e, "embedding")?, json!({ "embedding": true }))
    } else if let Some(w) = req.state {
        let state = window(w, N_STATE, "state")?;
        let enc_st = st.clone();
        let m = model_id.clone();
        let v = tokio::task::spawn_blocking(move || enc_st.encoders.encode_state(&m, &state))
            .await
            .map_err(|e| ApiError::Internal(format!("encoder task: {e}")))??;
        (v, json!({ "state": true }))
    } else {
        let (Some(image), Some(action)) = (req.image, req.action) else {
            return Err(ApiError::bad(
                "a scene query needs both `image` (base64 JPEG) and `action` (240 × 2)",
            ));
        };
        let jpeg = base64_decode(&image)
            .filter(|b| !b.is_empty())
            .ok_or_else(|| ApiError::bad("`image` must be a non-empty base64-encoded JPEG"))?;
        let action = window(action, N_ACTION, "action")?;
        let enc_st = st.clone();
        let m = model_id.clone();
        let v =
            tokio::task::spawn_blocking(move || enc_st.encoders.encode_scene(&m, &jpeg, &action))
                .await
                .map_err(|e| ApiError::Internal(format!("encoder task: {e}")))??;
        (v, json!({ "image": true }))
    };
    if q.len() != model.dim {
        return Err(ApiError::Internal(format!(
            "encoder returned {} numbers, the model's embeddings have {}",
            q.len(),
            model.dim
        )));
    }
    if !search::normalize(&mut q) {
        return Err(ApiError::bad("the query vector has zero length"));
    }
    let filters = Filters {
        splits: req.split.map(OneOrMany::into_set).unwrap_or_default(),
        logs: req.log.map(OneOrMany::into_set).unwrap_or_default(),
    };
    let cat = catalog.clone();
    let hits = tokio::task::spawn_blocking(move || {
        let model = cat.model(Some(&model_id))?;
        let filter = cat.row_filter(model, ranked, &filters);
        Ok::<_, ApiError>(model.space(ranked).search(&q, k, filter.as_deref()))
    })
    .await
    .map_err(|e| ApiError::Internal(format!("search task: {e}")))??;
    let query_id = req.triplet_id.as_deref();
    let results: Vec<Value> = hits
        .iter()
        .enumerate()
        .map(|(rank, h)| hit_json(&catalog, model, rank, h, query_id))
        .collect();
    Ok(Json(json!({
        "model": model.id,
        "direction": match ranked {
            Space::Scene => "locomotion_to_scene",
            Space::Locomotion => "scene_to_locomotion",
        },
        "k": k,
        "query": query_desc,
        "results": results,
    })))
}

fn summary_json(m: &TripletMeta) -> Value {
    SUMMARY_COLUMNS
        .iter()
        .zip(&m.summary)
        .map(|(c, v)| (c.to_string(), json!(v)))
        .collect::<serde_json::Map<_, _>>()
        .into()
}

fn meta_json(m: &TripletMeta) -> serde_json::Map<String, Value> {
    let seg = path_segment(&m.triplet_id);
    let mut o = serde_json::Map::new();
    o.insert("triplet_id".into(), json!(m.triplet_id));
    o.insert("log_id".into(), json!(m.log_id));
    o.insert("split".into(), json!(m.split));
    o.insert("window_index".into(), json!(m.window_index));
    o.insert("start_frame".into(), json!(m.start_frame));
    o.insert("t_start_ns".into(), json!(m.t_start_ns));
    o.insert("t_end_ns".into(), json!(m.t_end_ns));
    o.insert("image_t_ns".into(), json!(m.image_t_ns));
    o.insert("time_s".into(), json!(m.t_start_ns.map(|t| t as f64 / 1e9)));
    o.insert("image_width".into(), json!(m.image_width));
    o.insert("image_height".into(), json!(m.image_height));
    o.insert("summary".into(), summary_json(m));
    o.insert("url".into(), json!(format!("/v1/triplets/{seg}")));
    o.insert(
        "image_url".into(),
        json!(format!("/v1/triplets/{seg}/image")),
    );
    o
}

fn hit_json(
    catalog: &Catalog,
    model: &ModelIndex,
    rank: usize,
    h: &Hit,
    query_id: Option<&str>,
) -> Value {
    let row = h.index as usize;
    let id = &model.ids[row];
    let mut o = match model.meta[row] {
        Some(i) => meta_json(&catalog.triplets.metas[i as usize]),
        None => {
            // Embeddings without stored triplet metadata: what the id itself says.
            let mut o = serde_json::Map::new();
            o.insert("triplet_id".into(), json!(id));
            o.insert(
                "log_id".into(),
                json!(mcrl_schemas::tables::parse_triplet_id(id).map(|(l, _)| l)),
            );
            o.insert("split".into(), Value::Null);
            o.insert("image_url".into(), Value::Null);
            o
        }
    };
    o.insert("rank".into(), json!(rank + 1));
    o.insert("score".into(), json!(h.score));
    o.insert("is_query".into(), json!(query_id == Some(id.as_str())));
    o.into()
}

pub async fn search_scenes(
    State(st): State<AppState>,
    ApiJson(req): ApiJson<SearchRequest>,
) -> Result<Json<Value>, ApiError> {
    search(st, Space::Scene, req).await
}

pub async fn search_locomotion(
    State(st): State<AppState>,
    ApiJson(req): ApiJson<SearchRequest>,
) -> Result<Json<Value>, ApiError> {
    search(st, Space::Locomotion, req).await
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ListParams {
    split: Option<String>,
    log: Option<String>,
    prefix: Option<String>,
    limit: Option<usize>,
    offset: Option<usize>,
}

/// `GET /v1/triplets`: ids and basic metadata, filterable, paged.
pub async fn list_triplets(
    State(st): State<AppState>,
    ApiQuery(p): ApiQuery<ListParams>,
) -> Result<Json<Value>, ApiError> {
    let limit = p.limit.unwrap_or(100);
    if !(1..=MAX_LIST_LIMIT).contains(&limit) {
        return Err(ApiError::bad(format!(
            "limit must be between 1 and {MAX_LIST_LIMIT}, got {limit}"
        )));
    }
    let offset = p.offset.unwrap_or(0);
    if offset > MAX_OFFSET {
        return Err(ApiError::bad(format!(
            "offset must be at most {MAX_OFFSET}, got {offset}"
        )));
    }
    let catalog = st.catalog();
    let matching: Vec<&TripletMeta> = catalog
        .triplets
        .metas
        .iter()
        .filter(|m| p.split.as_ref().is_none_or(|s| &m.split == s))
        .filter(|m| p.log.as_ref().is_none_or(|l| &m.log_id == l))
        .filter(|m| {
            p.prefix
                .as_ref()
                .is_none_or(|x| m.triplet_id.starts_with(x.as_str()))
        })
        .collect();
    let items: Vec<Value> = matching
        .iter()
        .skip(offset)
        .take(limit)
        .map(|m| {
            json!({
                "triplet_id": m.triplet_id, "log_id": m.log_id, "split": m.split,
                "window_index": m.window_index,
            })
        })
        .collect();
    Ok(Json(json!({ "total": matching.len(), "triplets": items })))
}

/// `GET /v1/triplets/{id}`: metadata and the 40 Hz window, one array per channel.
pub async fn get_triplet(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<Value>, ApiError> {
    let catalog = st.catalog();
    let meta = catalog
        .triplets
        .get(&id)
        .ok_or_else(|| ApiError::NotFound(format!("unknown triplet_id '{id}'")))?
        .clone();
    let path = catalog.triplets.file(&meta).to_path_buf();
    let row = meta.row;
    let _permit = st.limits.download.enter()?;
    let store::WindowData { state, action } =
        tokio::task::spawn_blocking(move || store::read_window(&path, row))
            .await
            .map_err(|e| ApiError::Internal(format!("read task: {e}")))??;
    let mut o = meta_json(&meta);
    let models: Vec<&str> = catalog
        .models
        .values()
        .filter(|m| m.by_id.contains_key(&id))
        .map(|m| m.id.as_str())
        .collect();
    o.insert("models".into(), json!(models));
    let window = match (&state, &action) {
        (None, None) => Value::Null,
        _ => {
            let mut channels = serde_json::Map::new();
            for (c, ch) in CHANNELS.iter().enumerate() {
                let (src, width, off) = if c < N_ACTION {
                    (&action, N_ACTION, c)
                } else {
                    (&state, N_STATE, c - N_ACTION)
                };
                if let Some(v) = src {
                    let series: Vec<f32> = (0..WINDOW_FRAMES).map(|f| v[f * width + off]).collect();
                    channels.insert(ch.name.to_string(), json!(series));
                }
            }
            let t_ns: Option<Vec<i64>> = meta.t_start_ns.map(|t0| {
                (0..WINDOW_FRAMES as i64)
                    .map(|j| t0 + j * FRAME_STEP_NS)
                    .collect()
            });
            json!({ "hz": 40, "frames": WINDOW_FRAMES, "t_ns": t_ns, "channels": channels })
        }
    };
    o.insert("window".into(), window);
    Ok(Json(o.into()))
}

/// `GET /v1/triplets/{id}/image`: the stored JPEG with an ETag and cache headers.
pub async fn get_image(
    State(st): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let catalog = st.catalog();
    let meta = catalog
        .triplets
        .get(&id)
        .ok_or_else(|| ApiError::NotFound(format!("unknown triplet_id '{id}'")))?;
    let path = catalog.triplets.file(meta).to_path_buf();
    let row = meta.row;
    let _permit = st.limits.download.enter()?;
    let bytes = tokio::task::spawn_blocking(move || store::read_image(&path, row))
        .await
        .map_err(|e| ApiError::Internal(format!("read task: {e}")))??
        .ok_or_else(|| ApiError::NotFound(format!("triplet '{id}' has no stored image")))?;
    let mut h = std::collections::hash_map::DefaultHasher::new();
    bytes.hash(&mut h);
    let etag = format!("\"{:016x}\"", h.finish());
    let etag_value =
        HeaderValue::from_str(&etag).map_err(|e| ApiError::Internal(format!("etag: {e}")))?;
    let cache = HeaderValue::from_static("public, max-age=3600");
    if headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(',').any(|t| t.trim() == etag || t.trim() == "*"))
    {
        return Ok((
            StatusCode::NOT_MODIFIED,
            [(header::ETAG, etag_value), (header::CACHE_CONTROL, cache)],
        )
            .into_response());
    }
    let mime = if bytes.starts_with(b"\x89PNG") {
        "image/png"
    } else {
        "image/jpeg"
    };
    Ok((
        [
            (header::CONTENT_TYPE, HeaderValue::from_static(mime)),
            (header::ETAG, etag_value),
            (header::CACHE_CONTROL, cache),
        ],
        Body::from(bytes),
    )
        .into_response())
}

fn secs(t: std::time::SystemTime) -> f64 {
    t.duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// `GET /v1/models`.
pub async fn models(State(st): State<AppState>) -> Json<Value> {
    let c = st.catalog();
    let list: Vec<Value> = c
        .models
        .values()
        .map(|m| {
            json!({
                "id": m.id,
                "rows": m.ids.len(),
                "dim": m.dim,
                "has_vision": m.has_vision,
                "with_metadata": m.meta.iter().filter(|x| x.is_some()).count(),
                "default": c.default_model.as_deref() == Some(m.id.as_str()),
                "index": if m.scene.hnsw.is_some() { "hnsw" } else { "exact" },
            })
        })
        .collect();
    Json(json!({
        "default": c.default_model,
        "models": list,
        "generation": c.generation,
        "loaded_at": secs(c.loaded_at),
        "encoders": crate::encoder::Encoders::available(),
    }))
}

/// `GET /healthz` (never needs the token).
/// `status` is `degraded` while damaged logs are left out of the index (`damaged` lists them:
/// log, file, problem, what was left out); the server still answers.
pub async fn healthz(State(st): State<AppState>) -> Json<Value> {
    let c = st.catalog();
    Json(json!({
        "status": if c.damaged.is_empty() { "ok" } else { "degraded" },
        "models": c.models.len(),
        "triplets": c.triplets.metas.len(),
        "generation": c.generation,
        "damaged": c.damaged,
    }))
}

/// `GET /metrics`: Prometheus text.
pub async fn metrics(State(st): State<AppState>) -> impl IntoResponse {
    use std::fmt::Write;
    let mut body = st.metrics.render(&st.catalog());
    let l = &st.limits;
    body.push_str("# HELP mcrl_admitted Expensive requests running now, by gate.\n");
    body.push_str("# TYPE mcrl_admitted gauge\n");
    for (gate, g) in [
        ("sql", &l.sql),
        ("large_search", &l.large_search),
        ("download", &l.download),
    ] {
        let _ = writeln!(body, "mcrl_admitted{{gate=\"{gate}\"}} {}", g.in_use());
        let _ = writeln!(body, "mcrl_admitted_max{{gate=\"{gate}\"}} {}", g.size());
    }
    body.push_str("# HELP mcrl_memory_bound_bytes What resident memory stays under (README).\n");
    body.push_str("# TYPE mcrl_memory_bound_bytes gauge\n");
    let _ = writeln!(body, "mcrl_memory_bound_bytes {}", st.memory_bound());
    body.push_str("# HELP mcrl_resident_bytes Resident memory now.\n");
    body.push_str("# TYPE mcrl_resident_bytes gauge\n");
    let _ = writeln!(
        body,
        "mcrl_resident_bytes {}",
        crate::limits::rss_bytes().unwrap_or(0)
    );
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8"),
        )],
        body,
    )
}

/// `format` of a SQL request (`arrow-ipc` and `ipc` are other names for `arrow`).
#[derive(Deserialize, Clone, Copy)]
#[serde(rename_all = "kebab-case")]
pub enum SqlFormat {
    Json,
    Arrow,
    ArrowIpc,
    Ipc,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SqlRequest {
    pub(crate) query: String,
    #[serde(default, deserialize_with = "present")]
    pub(crate) format: Option<SqlFormat>,
}

/// Cancels a query's job when the request ends early (timeout, or the client went away): the
/// task is aborted at its next await and every capped function refuses to run on.
struct CancelOnDrop {
    caps: std::sync::Arc<sql::Caps>,
    abort: tokio::task::AbortHandle,
}

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.caps.cancel();
        self.abort.abort();
    }
}

/// `POST /v1/sql`: one read-only query; JSON or Arrow IPC by `format` or the Accept header.
/// Runs on the SQL runtime under the SQL gate (429 when full); the time limit covers parse,
/// plan, execution and encoding.
pub async fn sql(
    State(st): State<AppState>,
    headers: HeaderMap,
    ApiJson(req): ApiJson<SqlRequest>,
) -> Result<Response, ApiError> {
    let accept = headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    let format = match req.format {
        Some(SqlFormat::Json) => sql::Format::Json,
        Some(SqlFormat::Arrow | SqlFormat::ArrowIpc | SqlFormat::Ipc) => sql::Format::Arrow,
        None if accept.contains(sql::ARROW_STREAM_MIME) => sql::Format::Arrow,
        None => sql::Format::Json,
    };
    if req.query.trim().is_empty() {
        return Err(ApiError::bad("the query is empty"));
    }
    let permit = st.limits.sql.enter()?;
    let cfg = &st.cfg;
    let caps = sql::Caps::new(
        cfg.sql_value_bytes,
        cfg.sql_value_bytes.saturating_mul(sql::CALL_VALUES),
        std::time::Instant::now() + cfg.sql_timeout,
    );
    let limits = sql::SqlLimits {
        row_limit: cfg.sql_row_limit,
        timeout: cfg.sql_timeout,
        memory_bytes: cfg.sql_memory_bytes,
        spill_bytes: cfg.sql_spill_bytes,
        spill_dir: cfg.sql_spill_dir.clone(),
        max_bytes: cfg.sql_max_bytes,
        batch_rows: cfg.sql_batch_rows,
        partitions: cfg.sql_threads,
    };
    let job = st.sql_runtime.spawn({
        let (root, query, caps) = (cfg.store.clone(), req.query, caps.clone());
        async move {
            let _permit = permit;
            sql::execute(root, query, format, limits, caps).await
        }
    })?;
    let _cancel = CancelOnDrop {
        caps,
        abort: job.abort_handle(),
    };
    let encoded = match tokio::time::timeout(cfg.sql_timeout, job).await {
        Ok(Ok(r)) => r?,
        Ok(Err(e)) if e.is_cancelled() => return Err(ApiError::Cancelled),
        Ok(Err(e)) => return Err(ApiError::Internal(format!("SQL task failed: {e}"))),
        Err(_) => return Err(ApiError::SqlTimeout(cfg.sql_timeout)),
    };
    Ok((
        [
            (header::CONTENT_TYPE, HeaderValue::from_static(encoded.mime)),
            (
                header::HeaderName::from_static("x-row-count"),
                HeaderValue::from(encoded.rows),
            ),
        ],
        Body::from(encoded.body),
    )
        .into_response())
}

/// `POST /v1/admin/reload`: rebuild the index now.
pub async fn reload(State(st): State<AppState>) -> Result<Json<Value>, ApiError> {
    let c = st.reload().await?;
    Ok(Json(json!({
        "generation": c.generation,
        "models": c.models.keys().collect::<Vec<_>>(),
        "triplets": c.triplets.metas.len(),
    })))
}

pub async fn index_page() -> Html<&'static str> {
    Html(INDEX_HTML)
}

/// `GET /v1/openapi.json`: generated for this server (see [`crate::openapi`]).
pub async fn openapi(State(st): State<AppState>) -> Json<Value> {
    Json(crate::openapi::document(&st))
}

pub async fn not_found() -> ApiError {
    ApiError::NotFound("no such endpoint; see /v1/openapi.json".into())
}

pub async fn method_not_allowed() -> ApiError {
    ApiError::MethodNotAllowed
}
