//! The OpenAPI description, generated per request from the server's own types, limits and
//! configuration, so that it says exactly what this server accepts and answers:
//! request schemas list exactly the fields the request types deserialize (checked by the tests
//! below against serde's own field lists), bounds are the constants the handlers enforce, the
//! query forms of a search are a `oneOf` with their required fields, raw-window queries appear
//! only when this server can encode them, the embedding length is the loaded models', and bearer
//! auth is declared only when a token is configured. Schemathesis runs against it in the tests.

use serde_json::{json, Map, Value};

use crate::handlers::{DEFAULT_K, MAX_K, MAX_LIST_LIMIT, MAX_OFFSET};
use crate::state::AppState;
use mcrl_schemas::channels::{N_ACTION, N_STATE, WINDOW_FRAMES};
use mcrl_schemas::tables::SUMMARY_COLUMNS;

/// The largest finite f32: numbers beyond it are refused (they are stored as f32).
const F32_MAX: f64 = f32::MAX as f64;

/// Below this, every number of an embedding may round to zero as an f32: at least one must be
/// larger for the vector to have a direction.
const MIN_NONZERO: f64 = 1e-30;

fn number() -> Value {
    json!({"type": "number", "minimum": -F32_MAX, "maximum": F32_MAX})
}

fn nullable(mut schema: Value) -> Value {
    if let Some(o) = schema.as_object_mut() {
        o.insert("nullable".into(), json!(true));
    }
    schema
}

/// A window of `channels` numbers per frame, flat (frame-major) or one array per frame.
fn window(channels: usize) -> Value {
    json!({
        "oneOf": [
            {"type": "array", "items": number(),
             "minItems": WINDOW_FRAMES * channels, "maxItems": WINDOW_FRAMES * channels,
             "description": format!("{} numbers, frame-major", WINDOW_FRAMES * channels)},
            {"type": "array", "minItems": WINDOW_FRAMES, "maxItems": WINDOW_FRAMES,
             "items": {"type": "array", "items": number(), "minItems": channels, "maxItems": channels},
             "description": format!("{WINDOW_FRAMES} frames of {channels} numbers")}
        ]
    })
}

fn error_response(description: &str) -> Value {
    json!({
        "description": description,
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}
    })
}

/// Frames of `channels` numbers, any number of frames up to the parser's cap (the length a
/// dynamics model needs is the model's: a wrong one is a 400 that names it).
fn frames(channels: usize, what: &str) -> Value {
    let max_frames = WINDOW_FRAMES * N_STATE / channels;
    json!({
        "description": what,
        "oneOf": [
            {"type": "array", "items": number(), "minItems": channels,
             "maxItems": max_frames * channels,
             "description": format!("frames × {channels} numbers, frame-major")},
            {"type": "array", "minItems": 1, "maxItems": WINDOW_FRAMES,
             "items": {"type": "array", "items": number(), "minItems": channels, "maxItems": channels},
             "description": format!("one array of {channels} numbers per frame")}
        ]
    })
}

/// `POST /v1/predict/trajectory`'s two request forms.
fn predict_request() -> Value {
    let model = json!({"type": "string", "description": "a dynamics model id (`dynamics/model=<id>/`, see GET /v1/dynamics/models)"});
    json!({"oneOf": [
        {"type": "object", "additionalProperties": false,
         "required": ["model", "history", "future_action"],
         "properties": {
            "model": model,
            "history": {"type": "object", "additionalProperties": false,
                "required": ["state", "action"],
                "properties": {
                    "state": frames(N_STATE, "the model's history length in frames × 25 state channels (SPEC channels 2–26)"),
                    "action": frames(N_ACTION, "the same frames × 2 (throttle, steer)")
                }},
            "future_action": frames(N_ACTION, "planned frames × 2 (throttle, steer), at most the model's horizon")
         }},
        {"type": "object", "additionalProperties": false,
         "required": ["model", "log_id", "t_ns"],
         "properties": {
            "model": model,
            "log_id": {"type": "string", "description": "a stored log"},
            "t_ns": {"type": "integer", "format": "int64",
                     "description": "t_ns of the last history frame (the nearest frame within 12.5 ms)"}
         }}
    ]})
}

/// Responses of an operation: `ok` plus the listed error statuses.
fn responses(ok: Value, errors: &[u16], token: bool) -> Value {
    let mut r = Map::new();
    if let Some(o) = ok.as_object() {
        for (k, v) in o {
            r.insert(k.clone(), v.clone());
        }
    }
    for s in errors {
        let v = match s {
            429 => json!({
                "description": "Too many requests of this kind at once; retry after Retry-After seconds",
                "headers": {"Retry-After": {"required": true, "schema": {"type": "integer", "minimum": 1}}},
                "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}
            }),
            s => error_response(match s {
                400 => "Invalid request (malformed JSON, bad value, bad SQL)",
                403 => "SQL that is not one read-only query",
                404 => "Unknown triplet, model or endpoint",
                406 => "A result column cannot be written as JSON",
                408 => "The query ran past the SQL time limit",
                413 => "Request body larger than the server's limit",
                415 => "Missing or wrong Content-Type",
                422 => "Wrong field types or unknown fields; for SQL: over the row, byte, value or memory cap",
                503 => "Temporarily unavailable (store unreadable, request timed out)",
                _ => "Error",
            }),
        };
        r.insert(s.to_string(), v);
    }
    if token {
        r.insert(
            "401".into(),
            json!({
                "description": "Missing or invalid bearer token",
                "headers": {"WWW-Authenticate": {"required": true, "schema": {"type": "string"}}},
                "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}
            }),
        );
    }
    Value::Object(r)
}

fn json_body(schema: Value) -> Value {
    json!({"required": true, "content": {"application/json": {"schema": schema}}})
}

fn ok_json(description: &str, schema: Value) -> Value {
    json!({"200": {"description": description, "content": {"application/json": {"schema": schema}}}})
}

/// Fields every search form may carry.
fn common_search_fields() -> Map<String, Value> {
    let mut m = Map::new();
    m.insert(
        "k".into(),
        json!({"type": "integer", "minimum": 1, "maximum": MAX_K, "default": DEFAULT_K,
               "description": "results to return (more than 100 at once are limited, 429)"}),
    );
    m.insert(
        "model".into(),
        json!({"type": "string", "description": "model id (default: the server's default model)"}),
    );
    m.insert(
        "split".into(),
        json!({"$ref": "#/components/schemas/StringOrList"}),
    );
    m.insert(
        "log".into(),
        json!({"$ref": "#/components/schemas/StringOrList"}),
    );
    m
}

/// One search form: its own fields (all required) plus the common ones.
fn form(title: &str, own: &[(&str, Value)]) -> Value {
    let mut props = common_search_fields();
    for (k, v) in own {
        props.insert(k.to_string(), v.clone());
    }
    json!({
        "title": title,
        "type": "object",
        "additionalProperties": false,
        "required": own.iter().map(|(k, _)| *k).collect::<Vec<_>>(),
        "properties": props,
    })
}

/// The embedding field for the loaded models' dimension(s).
fn embedding(dims: (usize, usize)) -> Value {
    json!({
        "type": "array", "items": number(), "minItems": dims.0, "maxItems": dims.1,
        "not": {"items": {"minimum": -MIN_NONZERO, "maximum": MIN_NONZERO}},
        "description": "a raw embedding of the model's dimension; normalised by the server, so it must not be all zeros"
    })
}

/// The forms of one search direction (`example`: a stored triplet id, so that clients such
/// as Schemathesis can make a request that finds something).
fn search_request(
    scenes: bool,
    dims: (usize, usize),
    encoders: bool,
    example: Option<&str>,
) -> Value {
    let mut id = json!({"type": "string", "description": "a stored triplet: its own embedding is the query"});
    if let Some(e) = example {
        id["example"] = json!(e);
    }
    let mut forms = vec![
        form("by triplet_id", &[("triplet_id", id)]),
        form("by embedding", &[("embedding", embedding(dims))]),
    ];
    if encoders {
        if scenes {
            forms.push(form("by state window", &[("state", window(N_STATE))]));
        } else {
            forms.push(form(
                "by image and action",
                &[
                    (
                        "image",
                        json!({"type": "string", "format": "byte", "minLength": 4,
                               "description": "base64 JPEG"}),
                    ),
                    ("action", window(N_ACTION)),
                ],
            ));
        }
    }
    json!({"oneOf": forms})
}

fn search_result() -> Value {
    let int = || nullable(json!({"type": "integer"}));
    let summary: Map<String, Value> = SUMMARY_COLUMNS
        .iter()
        .map(|c| (c.to_string(), nullable(json!({"type": "number"}))))
        .collect();
    json!({
        "type": "object",
        "required": ["rank", "triplet_id", "score", "is_query", "log_id", "split", "image_url"],
        "properties": {
            "rank": {"type": "integer", "minimum": 1},
            "triplet_id": {"type": "string"},
            "score": {"type": "number"},
            "is_query": {"type": "boolean", "description": "the query's own triplet (the true pair)"},
            "log_id": nullable(json!({"type": "string"})),
            "split": nullable(json!({"type": "string"})),
            "window_index": int(),
            "start_frame": int(),
            "t_start_ns": int(),
            "t_end_ns": int(),
            "image_t_ns": int(),
            "time_s": nullable(json!({"type": "number"})),
            "image_width": int(),
            "image_height": int(),
            "summary": {"type": "object", "properties": summary, "additionalProperties": false},
            "url": {"type": "string"},
            "image_url": nullable(json!({"type": "string"}))
        }
    })
}

fn search_response() -> Value {
    json!({
        "type": "object",
        "required": ["model", "direction", "k", "query", "results"],
        "properties": {
            "model": {"type": "string"},
            "direction": {"type": "string", "enum": ["locomotion_to_scene", "scene_to_locomotion"]},
            "k": {"type": "integer", "minimum": 1, "maximum": MAX_K},
            "query": {"type": "object"},
            "results": {"type": "array", "maxItems": MAX_K, "items": {"$ref": "#/components/schemas/SearchResult"}}
        }
    })
}

fn triplet() -> Value {
    let mut t = search_result();
    t["required"] = json!([
        "triplet_id",
        "log_id",
        "split",
        "models",
        "window",
        "url",
        "image_url",
        "summary"
    ]);
    if let Some(props) = t["properties"].as_object_mut() {
        for k in ["rank", "score", "is_query"] {
            props.remove(k);
        }
        props.insert(
            "models".into(),
            json!({"type": "array", "items": {"type": "string"}}),
        );
        props.insert(
            "window".into(),
            nullable(json!({
                "type": "object",
                "required": ["hz", "frames", "t_ns", "channels"],
                "properties": {
                    "hz": {"type": "integer"},
                    "frames": {"type": "integer"},
                    "t_ns": nullable(json!({"type": "array", "items": {"type": "integer"}})),
                    "channels": {"type": "object", "additionalProperties": {
                        "type": "array", "items": {"type": "number"}}}
                }
            })),
        );
    }
    t
}

/// The description for this server as it is now.
pub fn document(st: &AppState) -> Value {
    let cfg = &st.cfg;
    let token = cfg.token.is_some();
    let catalog = st.catalog();
    let dims = catalog
        .models
        .values()
        .map(|m| m.dim)
        .fold(None, |acc: Option<(usize, usize)>, d| {
            Some(acc.map_or((d, d), |(lo, hi)| (lo.min(d), hi.max(d))))
        })
        .unwrap_or((
            mcrl_schemas::channels::EMBED_DIM,
            mcrl_schemas::channels::EMBED_DIM,
        ));
    // A triplet that has embeddings in the default model, as an example id.
    let example_id = catalog
        .default_model
        .as_deref()
        .and_then(|m| catalog.models.get(m))
        .and_then(|m| {
            m.meta
                .iter()
                .position(Option::is_some)
                .map(|row| m.ids[row].clone())
        });
    let encoders = catalog
        .default_model
        .as_deref()
        .is_some_and(|m| st.encoders.can_encode(m));
    let search_errors = [400, 404, 413, 415, 422, 429];
    let search_op = |scenes: bool, summary: &str, description: &str| {
        json!({
            "post": {
                "summary": summary,
                "description": description,
                "requestBody": json_body(json!({"$ref": if scenes {
                    "#/components/schemas/SceneSearchRequest"
                } else {
                    "#/components/schemas/LocomotionSearchRequest"
                }})),
                "responses": responses(
                    ok_json("Top-k results, best first",
                            json!({"$ref": "#/components/schemas/SearchResponse"})),
                    &search_errors, token),
            }
        })
    };
    let raw_note = if encoders {
        ""
    } else {
        " Queries by raw windows are not offered: this server cannot encode them (it needs a build with libtorch and a trained model in the store)."
    };
    let mut paths = Map::new();
    paths.insert(
        "/v1/search/scenes".into(),
        search_op(
            true,
            "Locomotion -> scene: rank scene embeddings by cosine to a locomotion query",
            &format!("Query by `triplet_id` (its stored locomotion embedding), a raw `embedding`{}.{raw_note}",
                if encoders { " or a raw `state` window (240 x 25)" } else { "" }),
        ),
    );
    paths.insert(
        "/v1/search/locomotion".into(),
        search_op(
            false,
            "Scene -> locomotion: rank locomotion embeddings by cosine to a scene query",
            &format!("Query by `triplet_id` (its stored scene embedding), a raw `embedding`{}.{raw_note}",
                if encoders { " or `image` (base64 JPEG) + `action` (240 x 2)" } else { "" }),
        ),
    );
    let string_param = |name: &str, what: &str| json!({"name": name, "in": "query", "required": false, "schema": {"type": "string"}, "description": what});
    paths.insert(
        "/v1/triplets".into(),
        json!({"get": {
            "summary": "List triplet ids (paged, filterable)",
            "parameters": [
                string_param("split", "only this split"),
                string_param("log", "only this log"),
                string_param("prefix", "only ids starting with this"),
                {"name": "limit", "in": "query", "required": false,
                 "schema": {"type": "integer", "minimum": 1, "maximum": MAX_LIST_LIMIT, "default": 100}},
                {"name": "offset", "in": "query", "required": false,
                 "schema": {"type": "integer", "minimum": 0, "maximum": MAX_OFFSET, "default": 0}}
            ],
            "responses": responses(ok_json("Matching triplets", json!({
                "type": "object", "required": ["total", "triplets"],
                "properties": {
                    "total": {"type": "integer", "minimum": 0},
                    "triplets": {"type": "array", "maxItems": MAX_LIST_LIMIT, "items": {
                        "type": "object",
                        "required": ["triplet_id", "log_id", "split", "window_index"],
                        "properties": {
                            "triplet_id": {"type": "string"},
                            "log_id": {"type": "string"},
                            "split": {"type": "string"},
                            "window_index": nullable(json!({"type": "integer"}))
                        }}}
                }})), &[400], token)
        }}),
    );
    let mut id_param = json!({"name": "id", "in": "path", "required": true,
                              "schema": {"type": "string", "minLength": 1}});
    if let Some(e) = &example_id {
        id_param["example"] = json!(e);
    }
    paths.insert(
        "/v1/triplets/{id}".into(),
        json!({"get": {
            "summary": "Triplet metadata and its 40 Hz window, one array per channel name",
            "parameters": [id_param.clone()],
            "responses": responses(ok_json("The triplet",
                json!({"$ref": "#/components/schemas/Triplet"})), &[404, 429, 503], token)
        }}),
    );
    let mut image_ok = Map::new();
    image_ok.insert(
        "200".into(),
        json!({
            "description": "The stored image",
            "headers": {
                "ETag": {"required": true, "schema": {"type": "string"}},
                "Cache-Control": {"required": true, "schema": {"type": "string"}}
            },
            "content": {
                "image/jpeg": {"schema": {"type": "string", "format": "binary"}},
                "image/png": {"schema": {"type": "string", "format": "binary"}}
            }
        }),
    );
    image_ok.insert(
        "304".into(),
        json!({"description": "Not modified (If-None-Match)"}),
    );
    paths.insert(
        "/v1/triplets/{id}/image".into(),
        json!({"get": {
            "summary": "The stored scene JPEG (ETag, Cache-Control; If-None-Match gives 304)",
            "parameters": [id_param,
                {"name": "If-None-Match", "in": "header", "required": false, "schema": {"type": "string"}}],
            "responses": responses(Value::Object(image_ok), &[404, 429, 503], token)
        }}),
    );
    paths.insert(
        "/v1/models".into(),
        json!({"get": {
            "summary": "Loaded models",
            "responses": responses(ok_json("Models", json!({
                "type": "object",
                "required": ["default", "models", "generation", "loaded_at", "encoders"],
                "properties": {
                    "default": nullable(json!({"type": "string"})),
                    "generation": {"type": "integer"},
                    "loaded_at": {"type": "number"},
                    "encoders": {"type": "boolean"},
                    "models": {"type": "array", "items": {
                        "type": "object",
                        "required": ["id", "rows", "dim", "has_vision", "with_metadata", "default", "index"],
                        "properties": {
                            "id": {"type": "string"}, "rows": {"type": "integer"},
                            "dim": {"type": "integer"}, "has_vision": {"type": "boolean"},
                            "with_metadata": {"type": "integer"}, "default": {"type": "boolean"},
                            "index": {"type": "string", "enum": ["exact", "hnsw"]}
                        }}}
                }})), &[], token)
        }}),
    );
    paths.insert(
        "/v1/sql".into(),
        json!({"post": {
            "summary": "One read-only SELECT / WITH query over logs, frames, triplets, embeddings",
            "description": format!(
                "DDL, DML, COPY, SET, EXPLAIN, external tables, several statements and table functions that read paths are refused (403). \
                 Bounded: at most {} queries at once (429 with Retry-After), {} rows (422 row_limit_exceeded), {} MiB of encoded result \
                 (422 result_too_large), {} MiB of working memory per query (422 sql_memory_limit), {} KiB per computed value \
                 (422 value_too_large) and {} s for parse, plan, execution and encoding together (408). \
                 JSON by default; Arrow IPC stream with format=arrow or Accept: application/vnd.apache.arrow.stream.",
                cfg.sql_concurrency, cfg.sql_row_limit, cfg.sql_max_bytes >> 20,
                cfg.sql_memory_bytes >> 20, cfg.sql_value_bytes >> 10, cfg.sql_timeout.as_secs_f64()),
            "requestBody": json_body(json!({"$ref": "#/components/schemas/SqlRequest"})),
            "responses": responses(json!({"200": {
                "description": "The rows",
                "headers": {"X-Row-Count": {"required": true, "schema": {"type": "integer", "minimum": 0}}},
                "content": {
                    "application/json": {"schema": {
                        "type": "object", "required": ["columns", "rows", "row_count"],
                        "properties": {
                            "columns": {"type": "array", "items": {
                                "type": "object", "required": ["name", "type"],
                                "properties": {"name": {"type": "string"}, "type": {"type": "string"}}}},
                            "rows": {"type": "array", "maxItems": cfg.sql_row_limit, "items": {"type": "object"}},
                            "row_count": {"type": "integer", "minimum": 0, "maximum": cfg.sql_row_limit}
                        }}},
                    "application/vnd.apache.arrow.stream": {"schema": {"type": "string", "format": "binary"}}
                }}}), &[400, 403, 406, 408, 413, 415, 422, 429, 503], token)
        }}),
    );
    paths.insert(
        "/v1/admin/reload".into(),
        json!({"post": {
            "summary": "Rebuild the index from the store now (it is also rebuilt when files change)",
            "responses": responses(ok_json("The new index", json!({
                "type": "object", "required": ["generation", "models", "triplets"],
                "properties": {
                    "generation": {"type": "integer"},
                    "models": {"type": "array", "items": {"type": "string"}},
                    "triplets": {"type": "integer"}
                }})), &[503], token)
        }}),
    );
    let unbuilt = if cfg!(feature = "torch") {
        ""
    } else {
        " This server was built without libtorch: it answers 501."
    };
    paths.insert(
        "/v1/predict/trajectory".into(),
        json!({"post": {
            "summary": "Dynamics prediction (the paper's Task 2): future poses from a history and planned controls",
            "description": format!(
                "Predicts the next poses (x y z qx qy qz qw in the log's frame, one per 40 Hz frame) with a model trained by \
                 `mcrl dynamics train`. Either `history` (exactly the model's history length) and `future_action` (at most its \
                 horizon), or `log_id` + `t_ns` of a stored log's last history frame (the answer then has the true poses and the \
                 path so far). Lengths that do not fit the model are a 400 that names them. At most {} predictions at once \
                 (429 with Retry-After).{unbuilt}", cfg.large_search_concurrency),
            "requestBody": json_body(json!({"$ref": "#/components/schemas/PredictRequest"})),
            "responses": responses(ok_json("The predicted poses", json!({"type": "object"})),
                &[400, 404, 413, 415, 422, 429, 501, 503], token)
        }}),
    );
    paths.insert(
        "/v1/dynamics/models".into(),
        json!({"get": {
            "summary": "The store's dynamics models",
            "description": format!("Each with its predictor, encoder, history and horizon, and test logs.{unbuilt}"),
            "responses": responses(ok_json("{models: [{id, predictor, encoder, history_s, horizon_s, test_logs}]}", json!({
                "type": "object", "required": ["models"],
                "properties": {"models": {"type": "array", "items": {"type": "object"}}}})),
                &[501, 503], token)
        }}),
    );
    paths.insert(
        "/v1/openapi.json".into(),
        json!({"get": {"summary": "This document",
            "responses": responses(ok_json("OpenAPI 3", json!({"type": "object"})), &[], token)}}),
    );
    paths.insert(
        "/healthz".into(),
        json!({"get": {
            "summary": "Liveness (never needs the token, never waits behind other requests); degraded while damaged logs are left out",
            "security": [],
            "responses": ok_json("Alive", json!({
                "type": "object", "required": ["status", "models", "triplets", "generation", "damaged"],
                "properties": {
                    "status": {"type": "string", "enum": ["ok", "degraded"]},
                    "models": {"type": "integer"}, "triplets": {"type": "integer"},
                    "generation": {"type": "integer"},
                    "damaged": {"type": "array", "items": {"type": "object",
                        "required": ["log_id", "file", "problem", "left_out"],
                        "properties": {
                            "log_id": {"type": "string"}, "file": {"type": "string"},
                            "problem": {"type": "string"}, "left_out": {"type": "string"}
                        }}}
                }}))
        }}),
    );
    paths.insert(
        "/metrics".into(),
        json!({"get": {"summary": "Prometheus text: request counts, latencies, index size",
            "responses": responses(json!({"200": {"description": "Prometheus text format 0.0.4",
                "content": {"text/plain": {"schema": {"type": "string"}}}}}), &[], token)}}),
    );
    paths.insert(
        "/".into(),
        json!({"get": {"summary": "The web page (open /?token=... once when the server has a token)",
            "responses": responses(json!({"200": {"description": "HTML",
                "content": {"text/html": {"schema": {"type": "string"}}}}}), &[], token)}}),
    );

    let mut doc = json!({
        "openapi": "3.0.3",
        "info": {
            "title": "mcrl serve",
            "version": env!("CARGO_PKG_VERSION"),
            "description": "Cross-modal retrieval (locomotion <-> scene, cosine similarity on L2-normalised embeddings) and read-only SQL over an mcrl store. Errors are JSON {error, code}. Expensive requests (SQL, searches with k > 100, image and window downloads) are admitted up to a fixed number at once; more get 429 with Retry-After."
        },
        "paths": paths,
        "components": {
            "schemas": {
                "Error": {
                    "type": "object", "required": ["error", "code"],
                    "properties": {"error": {"type": "string"}, "code": {"type": "string"}}
                },
                "StringOrList": {"oneOf": [{"type": "string"}, {"type": "array", "items": {"type": "string"}}]},
                "SceneSearchRequest": search_request(true, dims, encoders, example_id.as_deref()),
                "LocomotionSearchRequest": search_request(false, dims, encoders, example_id.as_deref()),
                "SearchResult": search_result(),
                "SearchResponse": search_response(),
                "Triplet": triplet(),
                "PredictRequest": predict_request(),
                "SqlRequest": {
                    "type": "object", "additionalProperties": false, "required": ["query"],
                    "properties": {
                        "query": {"type": "string", "pattern": "\\S", "description": "one SELECT or WITH query",
                                  "example": "SELECT split, count(*) AS n FROM triplets GROUP BY split"},
                        "format": {"type": "string", "enum": ["json", "arrow", "arrow-ipc", "ipc"], "default": "json"}
                    }
                }
            }
        }
    });
    if token {
        doc["security"] = json!([{"bearer": []}]);
        doc["components"]["securitySchemes"] =
            json!({"bearer": {"type": "http", "scheme": "bearer"}});
    }
    doc
}

#[cfg(test)]
mod tests {
    //! The request schemas against the request types: every field serde accepts is described,
    //! and nothing else (`additionalProperties: false` matches `deny_unknown_fields`).
    use std::collections::BTreeSet;

    use serde::de::{self, Deserializer, Visitor};
    use serde::forward_to_deserialize_any;

    use super::*;
    use crate::handlers::{ListParams, SearchRequest, SqlFormat, SqlRequest};

    /// A deserializer that only records the field (or variant) names it is asked for.
    struct Names<'a>(&'a mut Vec<&'static str>);

    impl<'de> Deserializer<'de> for Names<'_> {
        type Error = de::value::Error;
        fn deserialize_any<V: Visitor<'de>>(self, _: V) -> Result<V::Value, Self::Error> {
            Err(de::Error::custom("not a struct"))
        }
        fn deserialize_struct<V: Visitor<'de>>(
            self,
            _: &'static str,
            fields: &'static [&'static str],
            _: V,
        ) -> Result<V::Value, Self::Error> {
            self.0.extend_from_slice(fields);
            Err(de::Error::custom("names recorded"))
        }
        fn deserialize_enum<V: Visitor<'de>>(
            self,
            _: &'static str,
            variants: &'static [&'static str],
            _: V,
        ) -> Result<V::Value, Self::Error> {
            self.0.extend_from_slice(variants);
            Err(de::Error::custom("names recorded"))
        }
        forward_to_deserialize_any! {
            bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes
            byte_buf option unit unit_struct newtype_struct seq tuple tuple_struct map
            identifier ignored_any
        }
    }

    fn names<T: de::DeserializeOwned>() -> BTreeSet<String> {
        let mut v = Vec::new();
        let _ = T::deserialize(Names(&mut v));
        v.into_iter().map(String::from).collect()
    }

    fn keys(v: &Value) -> BTreeSet<String> {
        v.as_object()
            .map(|o| o.keys().cloned().collect())
            .unwrap_or_default()
    }

    /// The document of a server on an empty store.
    fn served(token: Option<&str>) -> Value {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut cfg = crate::ServeConfig::new(dir.path());
        cfg.token = token.map(String::from);
        cfg.reload_interval = None;
        let st = AppState::load(cfg).expect("state");
        document(&st)
    }

    #[test]
    fn search_forms_cover_exactly_the_request_fields() {
        let fields = names::<SearchRequest>();
        assert!(
            fields.contains("triplet_id") && fields.contains("k"),
            "{fields:?}"
        );
        let mut described = BTreeSet::new();
        for scenes in [true, false] {
            let forms = search_request(scenes, (128, 128), true, None);
            for f in forms["oneOf"].as_array().expect("forms") {
                assert_eq!(f["additionalProperties"], json!(false));
                let props = keys(&f["properties"]);
                for r in f["required"].as_array().expect("required") {
                    assert!(
                        props.contains(r.as_str().expect("name")),
                        "{r} not a property"
                    );
                }
                for p in &props {
                    assert!(fields.contains(p), "{p} is described but not a field");
                }
                described.extend(props);
            }
        }
        assert_eq!(
            described, fields,
            "every field of SearchRequest is described"
        );
        // A server that cannot encode raw windows does not offer those forms.
        let d = served(None);
        for name in ["SceneSearchRequest", "LocomotionSearchRequest"] {
            let forms = d["components"]["schemas"][name]["oneOf"]
                .as_array()
                .expect("forms");
            assert_eq!(forms.len(), 2, "{name}");
            assert!(forms.iter().all(|f| f["properties"].get("state").is_none()
                && f["properties"].get("image").is_none()));
        }
    }

    #[test]
    fn bounds_are_the_handlers_constants() {
        let d = json!({
            "scenes": search_request(true, (128, 128), true, None),
            "locomotion": search_request(false, (128, 128), true, None),
        });
        let k = &d["scenes"]["oneOf"][0]["properties"]["k"];
        assert_eq!(k["minimum"], json!(1));
        assert_eq!(k["maximum"], json!(MAX_K));
        assert_eq!(k["default"], json!(DEFAULT_K));
        let e = &d["scenes"]["oneOf"][1]["properties"]["embedding"];
        assert_eq!(
            (e["minItems"].clone(), e["maxItems"].clone()),
            (json!(128), json!(128))
        );
        let s = &d["scenes"]["oneOf"][2]["properties"]["state"]["oneOf"];
        assert_eq!(s[0]["minItems"], json!(WINDOW_FRAMES * N_STATE));
        assert_eq!(s[1]["items"]["maxItems"], json!(N_STATE));
        let a = &d["locomotion"]["oneOf"][2]["properties"]["action"]["oneOf"];
        assert_eq!(a[0]["maxItems"], json!(WINDOW_FRAMES * N_ACTION));
        let list = &served(None)["paths"]["/v1/triplets"]["get"]["parameters"];
        let limit = list
            .as_array()
            .and_then(|p| p.iter().find(|p| p["name"] == "limit"))
            .expect("limit");
        assert_eq!(limit["schema"]["minimum"], json!(1));
        assert_eq!(limit["schema"]["maximum"], json!(MAX_LIST_LIMIT));
    }

    #[test]
    fn sql_and_list_schemas_match_their_types() {
        let d = served(None);
        let sql = &d["components"]["schemas"]["SqlRequest"];
        assert_eq!(keys(&sql["properties"]), names::<SqlRequest>());
        assert_eq!(sql["additionalProperties"], json!(false));
        let formats: BTreeSet<String> = sql["properties"]["format"]["enum"]
            .as_array()
            .expect("enum")
            .iter()
            .filter_map(|v| v.as_str().map(String::from))
            .collect();
        assert_eq!(formats, names::<SqlFormat>());
        let params: BTreeSet<String> = d["paths"]["/v1/triplets"]["get"]["parameters"]
            .as_array()
            .expect("parameters")
            .iter()
            .filter_map(|p| p["name"].as_str().map(String::from))
            .collect();
        assert_eq!(params, names::<ListParams>());
    }

    #[test]
    fn predict_forms_cover_exactly_the_request_fields() {
        let d = served(None);
        let forms = d["components"]["schemas"]["PredictRequest"]["oneOf"]
            .as_array()
            .expect("forms")
            .clone();
        let mut described = BTreeSet::new();
        for f in &forms {
            assert_eq!(f["additionalProperties"], json!(false));
            described.extend(keys(&f["properties"]));
        }
        assert_eq!(described, names::<crate::predict::PredictRequest>());
        assert_eq!(
            keys(&forms[0]["properties"]["history"]["properties"]),
            names::<crate::predict::History>()
        );
        assert!(d["paths"]["/v1/predict/trajectory"]["post"].is_object());
        assert!(d["paths"]["/v1/dynamics/models"]["get"].is_object());
    }

    #[test]
    fn bearer_auth_only_with_a_token() {
        let open = served(None);
        assert!(open.get("security").is_none());
        assert!(open["components"].get("securitySchemes").is_none());
        assert!(open["paths"]["/v1/models"]["get"]["responses"]
            .get("401")
            .is_none());
        let closed = served(Some("t"));
        assert_eq!(closed["security"], json!([{"bearer": []}]));
        assert_eq!(closed["paths"]["/healthz"]["get"]["security"], json!([]));
        assert!(closed["paths"]["/v1/models"]["get"]["responses"]["401"].is_object());
    }
}
