//! HTTP handlers: each validates its input, asks the catalog / search / SQL modules, and
//! answers one of the `responses` types. No handler panics or answers 5xx on client input.
//! Each carries its OpenAPI operation (`utoipa::path`), which `openapi.rs` collects.

use std::collections::{BTreeMap, HashSet};
use std::hash::{Hash, Hasher};
use std::time::UNIX_EPOCH;

use axum::body::Body;
use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{Html, IntoResponse, Response};
use axum::Json;
use mcrl_schemas::channels::{CHANNELS, FRAME_STEP_NS, N_ACTION, N_STATE, WINDOW_FRAMES};

use crate::catalog::{Catalog, Filters, ModelIndex, Space};
use crate::error::ApiError;
use crate::requests::{
    ListParams, SearchRequest, SqlFormat, SqlRequest, StringOrList, Window, DEFAULT_K, MAX_K,
    MAX_LIST_LIMIT, MAX_OFFSET,
};
#[allow(unused_imports)] // named by the OpenAPI attributes only
use crate::responses::{Binary, SqlResult};
use crate::responses::{
    Direction, Health, HealthStatus, IndexName, ModelInfo, ModelsResponse, QuerySummary, Reloaded,
    SearchHit, SearchResponse, TripletDetail, TripletInfo, TripletList, TripletListItem,
    TripletWindow,
};
use crate::search::{self, Hit};
use crate::sql;
use crate::state::AppState;
use crate::store::{self, TripletMeta};
use crate::util::{base64_decode, blocking, ApiJson, ApiQuery};

const INDEX_HTML: &str = include_str!("../static/index.html");

/// Checks a window's shape (`frames × channels`) and that every number is a finite f32.
fn window<const C: usize>(w: Window<C>, what: &str) -> Result<Vec<f32>, ApiError> {
    let channels = C;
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
    mut req: SearchRequest,
) -> Result<Json<SearchResponse>, ApiError> {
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
    check_query_form(ranked, &req)?;
    let catalog = st.catalog();
    let model = catalog.model(req.model.as_deref())?;
    let query_id = req.triplet_id.clone();
    let filters = Filters {
        splits: req.split.take_set(),
        logs: req.log.take_set(),
    };
    let (mut q, query) = query_vector(&st, &catalog, model, ranked, req).await?;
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
    let (cat, model_id) = (catalog.clone(), model.id.clone());
    let hits = blocking(move || {
        let model = cat.model(Some(&model_id))?;
        let filter = cat.row_filter(model, ranked, &filters);
        Ok(model.space(ranked).search(&q, k, filter.as_deref()))
    })
    .await?;
    let results = hits
        .iter()
        .enumerate()
        .map(|(rank, h)| search_hit(&catalog, model, rank, h, query_id.as_deref()))
        .collect();
    Ok(Json(SearchResponse {
        model: model.id.clone(),
        direction: match ranked {
            Space::Scene => Direction::LocomotionToScene,
            Space::Locomotion => Direction::SceneToLocomotion,
        },
        k,
        query,
        results,
    }))
}

/// Filters taken out of the request (an absent one allows everything).
trait TakeSet {
    fn take_set(&mut self) -> HashSet<String>;
}

impl TakeSet for Option<StringOrList> {
    fn take_set(&mut self) -> HashSet<String> {
        self.take().map(StringOrList::into_set).unwrap_or_default()
    }
}

/// Exactly one query form, and one that searches in the `ranked` direction.
fn check_query_form(ranked: Space, req: &SearchRequest) -> Result<(), ApiError> {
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
    Ok(())
}

/// The query vector of a request whose form was checked, and what it was.
async fn query_vector(
    st: &AppState,
    catalog: &Catalog,
    model: &ModelIndex,
    ranked: Space,
    req: SearchRequest,
) -> Result<(Vec<f32>, QuerySummary), ApiError> {
    let query_space = match ranked {
        Space::Scene => Space::Locomotion,
        Space::Locomotion => Space::Scene,
    };
    let model_id = model.id.clone();
    if let Some(id) = req.triplet_id {
        let v = stored_vector(catalog, model, &id, query_space)?;
        let query = QuerySummary {
            triplet_id: Some(id),
            ..Default::default()
        };
        return Ok((v, query));
    }
    if let Some(e) = req.embedding {
        if e.len() != model.dim {
            return Err(ApiError::bad(format!(
                "embedding must have {} numbers (model '{model_id}'), got {}",
                model.dim,
                e.len()
            )));
        }
        let query = QuerySummary {
            embedding: Some(true),
            ..Default::default()
        };
        return Ok((finite(&e, "embedding")?, query));
    }
    if let Some(w) = req.state {
        let state = window(w, "state")?;
        let st = st.clone();
        let v = blocking(move || st.encoders.encode_state(&model_id, &state)).await?;
        let query = QuerySummary {
            state: Some(true),
            ..Default::default()
        };
        return Ok((v, query));
    }
    let (Some(image), Some(action)) = (req.image, req.action) else {
        return Err(ApiError::bad(
            "a scene query needs both `image` (base64 JPEG) and `action` (240 × 2)",
        ));
    };
    let jpeg = base64_decode(&image)
        .filter(|b| !b.is_empty())
        .ok_or_else(|| ApiError::bad("`image` must be a non-empty base64-encoded JPEG"))?;
    let action = window(action, "action")?;
    let st = st.clone();
    let v = blocking(move || st.encoders.encode_scene(&model_id, &jpeg, &action)).await?;
    let query = QuerySummary {
        image: Some(true),
        ..Default::default()
    };
    Ok((v, query))
}

/// A stored triplet's embedding in `space`, or a 404 that says what is missing.
fn stored_vector(
    catalog: &Catalog,
    model: &ModelIndex,
    id: &str,
    space: Space,
) -> Result<Vec<f32>, ApiError> {
    model.vector(id, space).ok_or_else(|| {
        let model_id = &model.id;
        if model.by_id.contains_key(id) {
            ApiError::NotFound(format!(
                "triplet '{id}' has no usable {} embedding in model '{model_id}'",
                space.name()
            ))
        } else if catalog.triplets.get(id).is_some() {
            ApiError::NotFound(format!(
                "triplet '{id}' has no embeddings in model '{model_id}'"
            ))
        } else {
            ApiError::NotFound(format!("unknown triplet_id '{id}'"))
        }
    })
}

fn search_hit(
    catalog: &Catalog,
    model: &ModelIndex,
    rank: usize,
    h: &Hit,
    query_id: Option<&str>,
) -> SearchHit {
    let row = h.index as usize;
    let id = &model.ids[row];
    let triplet = match model.meta[row] {
        Some(i) => TripletInfo::stored(&catalog.triplets.metas[i as usize]),
        None => TripletInfo::bare(id),
    };
    SearchHit {
        rank: rank + 1,
        score: h.score,
        is_query: query_id == Some(id.as_str()),
        triplet,
    }
}

#[utoipa::path(
    post,
    path = "/v1/search/scenes",
    summary = "Locomotion -> scene: rank scene embeddings by cosine to a locomotion query",
    description = "Query by `triplet_id` (its stored locomotion embedding), a raw `embedding` or a raw `state` window (240 x 25).",
    request_body = SearchRequest,
    responses((status = 200, description = "Top-k results, best first", body = SearchResponse)),
)]
pub async fn search_scenes(
    State(st): State<AppState>,
    ApiJson(req): ApiJson<SearchRequest>,
) -> Result<Json<SearchResponse>, ApiError> {
    search(st, Space::Scene, req).await
}

#[utoipa::path(
    post,
    path = "/v1/search/locomotion",
    summary = "Scene -> locomotion: rank locomotion embeddings by cosine to a scene query",
    description = "Query by `triplet_id` (its stored scene embedding), a raw `embedding` or `image` (base64 JPEG) + `action` (240 x 2).",
    request_body = SearchRequest,
    responses((status = 200, description = "Top-k results, best first", body = SearchResponse)),
)]
pub async fn search_locomotion(
    State(st): State<AppState>,
    ApiJson(req): ApiJson<SearchRequest>,
) -> Result<Json<SearchResponse>, ApiError> {
    search(st, Space::Locomotion, req).await
}

/// `GET /v1/triplets`: ids and basic metadata, filterable, paged.
#[utoipa::path(
    get,
    path = "/v1/triplets",
    summary = "List triplet ids (paged, filterable)",
    params(ListParams),
    responses((status = 200, description = "Matching triplets", body = TripletList)),
)]
pub async fn list_triplets(
    State(st): State<AppState>,
    ApiQuery(p): ApiQuery<ListParams>,
) -> Result<Json<TripletList>, ApiError> {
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
    let triplets = matching
        .iter()
        .skip(offset)
        .take(limit)
        .map(|m| TripletListItem {
            triplet_id: m.triplet_id.clone(),
            log_id: m.log_id.clone(),
            split: m.split.clone(),
            window_index: m.window_index,
        })
        .collect();
    Ok(Json(TripletList {
        total: matching.len(),
        triplets,
    }))
}

/// `GET /v1/triplets/{id}`: metadata and the 40 Hz window, one array per channel.
#[utoipa::path(
    get,
    path = "/v1/triplets/{id}",
    summary = "Triplet metadata and its 40 Hz window, one array per channel name",
    params(("id" = String, Path, min_length = 1, description = "a triplet id")),
    responses((status = 200, description = "The triplet", body = TripletDetail)),
)]
pub async fn get_triplet(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<TripletDetail>, ApiError> {
    let catalog = st.catalog();
    let meta = catalog
        .triplets
        .get(&id)
        .ok_or_else(|| ApiError::NotFound(format!("unknown triplet_id '{id}'")))?
        .clone();
    let path = catalog.triplets.file(&meta).to_path_buf();
    let row = meta.row;
    let _permit = st.limits.download.enter()?;
    let data = blocking(move || store::read_window(&path, row)).await?;
    let models = catalog
        .models
        .values()
        .filter(|m| m.by_id.contains_key(&id))
        .map(|m| m.id.clone())
        .collect();
    Ok(Json(TripletDetail {
        triplet: TripletInfo::stored(&meta),
        models,
        window: triplet_window(&meta, data),
    }))
}

/// The stored window by channel name (`None` when the triplet has neither state nor action).
fn triplet_window(meta: &TripletMeta, data: store::WindowData) -> Option<TripletWindow> {
    let store::WindowData { state, action } = data;
    if state.is_none() && action.is_none() {
        return None;
    }
    let mut channels = BTreeMap::new();
    for (c, ch) in CHANNELS.iter().enumerate() {
        let (src, width, off) = if c < N_ACTION {
            (&action, N_ACTION, c)
        } else {
            (&state, N_STATE, c - N_ACTION)
        };
        if let Some(v) = src {
            let series: Vec<f32> = (0..WINDOW_FRAMES).map(|f| v[f * width + off]).collect();
            channels.insert(ch.name.to_string(), series);
        }
    }
    let t_ns = meta.t_start_ns.map(|t0| {
        (0..WINDOW_FRAMES as i64)
            .map(|j| t0 + j * FRAME_STEP_NS)
            .collect()
    });
    Some(TripletWindow {
        hz: 40,
        frames: WINDOW_FRAMES,
        t_ns,
        channels,
    })
}

/// `GET /v1/triplets/{id}/image`: the stored JPEG with an ETag and cache headers.
#[utoipa::path(
    get,
    path = "/v1/triplets/{id}/image",
    summary = "The stored scene JPEG (ETag, Cache-Control; If-None-Match gives 304)",
    params(
        ("id" = String, Path, min_length = 1, description = "a triplet id"),
        ("If-None-Match" = Option<String>, Header, description = "an ETag of this image"),
    ),
    responses(
        (status = 200, description = "The stored image",
            content((Binary = "image/jpeg"), (Binary = "image/png")),
            headers(("ETag" = String), ("Cache-Control" = String))),
        (status = 304, description = "Not modified (If-None-Match)"),
    ),
)]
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
    let bytes = blocking(move || store::read_image(&path, row))
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("triplet '{id}' has no stored image")))?;
    let mut h = std::collections::hash_map::DefaultHasher::new();
    bytes.hash(&mut h);
    let etag = format!("\"{:016x}\"", h.finish());
    let etag_value = HeaderValue::from_str(&etag)?;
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
#[utoipa::path(
    get,
    path = "/v1/models",
    summary = "Loaded models",
    responses((status = 200, description = "Models", body = ModelsResponse)),
)]
pub async fn models(State(st): State<AppState>) -> Json<ModelsResponse> {
    let c = st.catalog();
    let models = c
        .models
        .values()
        .map(|m| ModelInfo {
            id: m.id.clone(),
            rows: m.ids.len(),
            dim: m.dim,
            has_vision: m.has_vision,
            with_metadata: m.meta.iter().filter(|x| x.is_some()).count(),
            default: c.default_model.as_deref() == Some(m.id.as_str()),
            index: if m.scene.hnsw.is_some() {
                IndexName::Hnsw
            } else {
                IndexName::Exact
            },
        })
        .collect();
    Json(ModelsResponse {
        default: c.default_model.clone(),
        models,
        generation: c.generation,
        loaded_at: secs(c.loaded_at),
        encoders: crate::encoder::Encoders::available(),
    })
}

/// `GET /healthz` (never needs the token).
/// `status` is `degraded` while damaged logs are left out of the index (`damaged` lists them:
/// log, file, problem, what was left out); the server still answers.
#[utoipa::path(
    get,
    path = "/healthz",
    summary = "Liveness (never needs the token, never waits behind other requests); degraded while damaged logs are left out",
    responses((status = 200, description = "Alive", body = Health)),
)]
pub async fn healthz(State(st): State<AppState>) -> Json<Health> {
    let c = st.catalog();
    Json(Health {
        status: if c.damaged.is_empty() {
            HealthStatus::Ok
        } else {
            HealthStatus::Degraded
        },
        models: c.models.len(),
        triplets: c.triplets.metas.len(),
        generation: c.generation,
        damaged: c.damaged.clone(),
    })
}

/// `GET /metrics`: Prometheus text.
#[utoipa::path(
    get,
    path = "/metrics",
    summary = "Prometheus text: request counts, latencies, index size",
    responses((status = 200, description = "Prometheus text format 0.0.4", body = String, content_type = "text/plain")),
)]
pub async fn metrics(State(st): State<AppState>) -> impl IntoResponse {
    let body = st
        .metrics
        .render(&st.catalog(), &st.limits, st.memory_bound());
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8"),
        )],
        body,
    )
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
#[utoipa::path(
    post,
    path = "/v1/sql",
    summary = "One read-only SELECT / WITH query over logs, frames, triplets, embeddings",
    request_body = SqlRequest,
    responses((status = 200, description = "The rows",
        content((SqlResult = "application/json"), (Binary = "application/vnd.apache.arrow.stream")),
        headers(("X-Row-Count" = usize))),
    ),
)]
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
    let job = st.sql_runtime.spawn({
        let (root, query, caps) = (cfg.store.clone(), req.query, caps.clone());
        let limits = sql::SqlLimits::of(cfg);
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
        Ok(Err(e)) => return Err(e.into()),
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
#[utoipa::path(
    post,
    path = "/v1/admin/reload",
    summary = "Rebuild the index from the store now (it is also rebuilt when files change)",
    responses((status = 200, description = "The new index", body = Reloaded)),
)]
pub async fn reload(State(st): State<AppState>) -> Result<Json<Reloaded>, ApiError> {
    let c = st.reload().await?;
    Ok(Json(Reloaded {
        generation: c.generation,
        models: c.models.keys().cloned().collect(),
        triplets: c.triplets.metas.len(),
    }))
}

#[utoipa::path(
    get,
    path = "/",
    summary = "The web page (open /?token=... once when the server has a token)",
    responses((status = 200, description = "HTML", body = String, content_type = "text/html")),
)]
pub async fn index_page() -> Html<&'static str> {
    Html(INDEX_HTML)
}

/// `GET /v1/openapi.json`: generated for this server (see [`crate::openapi`]).
#[utoipa::path(
    get,
    path = "/v1/openapi.json",
    summary = "This document",
    responses((status = 200, description = "OpenAPI 3.1", body = Object)),
)]
pub async fn openapi(State(st): State<AppState>) -> Json<serde_json::Value> {
    Json(crate::openapi::document(&st))
}

pub async fn not_found() -> ApiError {
    ApiError::NotFound("no such endpoint; see /v1/openapi.json".into())
}

pub async fn method_not_allowed() -> ApiError {
    ApiError::MethodNotAllowed
}
