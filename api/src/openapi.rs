//! The OpenAPI description. Its schemas and operations are derived (utoipa) from the request
//! and response types and the handlers' `utoipa::path` attributes; this module then states what
//! only the running server knows: the embedding length of the loaded models, whether raw-window
//! queries can be encoded, the SQL limits it was started with, a stored triplet id as an
//! example, the error answers of each operation and, when a token is configured, bearer auth.
//! A search body is one type with exactly one query form: the forms (`SearchRequest::*_FORMS`)
//! become a `oneOf` here, built from the type's own property schemas. Schemathesis runs against
//! the result in the tests.

use serde_json::{json, Map, Value};
use utoipa::OpenApi;

use crate::handlers;
use crate::predict;
use crate::requests::{ExamplePicture, PredictRequest, QueryForm, SearchRequest, StringOrList};
use crate::responses::ErrorBody;
use crate::segmentation;
use crate::state::AppState;

/// Below this, every number of an embedding may round to zero as an f32: at least one must be
/// larger for the vector to have a direction.
const MIN_NONZERO: f64 = 1e-30;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "mcrl serve",
        description = "Cross-modal retrieval (locomotion <-> scene, cosine similarity on L2-normalised embeddings) and read-only SQL over an mcrl store. Errors are JSON {error, code}. Expensive requests (SQL, searches with k > 100, image and window downloads) are admitted up to a fixed number at once; more get 429 with Retry-After."
    ),
    paths(
        handlers::search_scenes,
        handlers::search_locomotion,
        handlers::list_triplets,
        handlers::get_triplet,
        handlers::get_image,
        handlers::models,
        handlers::sql,
        handlers::reload,
        predict::predict_trajectory,
        predict::list_models,
        segmentation::list_models,
        segmentation::get_example,
        handlers::openapi,
        handlers::healthz,
        handlers::metrics,
        handlers::index_page,
    ),
    components(schemas(ErrorBody, StringOrList, ExamplePicture))
)]
struct Derived;

/// The error statuses each operation can answer (besides 401 with a token).
const ERRORS: [(&str, &str, &[u16]); 16] = [
    ("/v1/search/scenes", "post", &[400, 404, 413, 415, 422, 429]),
    (
        "/v1/search/locomotion",
        "post",
        &[400, 404, 413, 415, 422, 429],
    ),
    ("/v1/triplets", "get", &[400]),
    ("/v1/triplets/{id}", "get", &[404, 429, 503]),
    ("/v1/triplets/{id}/image", "get", &[404, 429, 503]),
    ("/v1/models", "get", &[]),
    (
        "/v1/sql",
        "post",
        &[400, 403, 406, 408, 413, 415, 422, 429, 503],
    ),
    ("/v1/admin/reload", "post", &[503]),
    (
        "/v1/predict/trajectory",
        "post",
        &[400, 404, 413, 415, 422, 429, 501, 503],
    ),
    ("/v1/dynamics/models", "get", &[501, 503]),
    ("/v1/segmentation/models", "get", &[]),
    (
        "/v1/segmentation/{model}/examples/{sequence}/{name}/{kind}",
        "get",
        &[400, 404, 429, 503],
    ),
    ("/v1/openapi.json", "get", &[]),
    ("/healthz", "get", &[]),
    ("/metrics", "get", &[]),
    ("/", "get", &[]),
];

/// What the description says about the server it is served by.
struct Facts {
    /// Smallest and largest embedding dimension of the loaded models.
    dims: (usize, usize),
    /// Whether raw windows can be encoded (libtorch and a trained default model).
    encoders: bool,
    /// A triplet that has embeddings in the default model.
    example_id: Option<String>,
    token: bool,
}

impl Facts {
    fn of(st: &AppState) -> Self {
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
        let default = catalog
            .default_model
            .as_deref()
            .and_then(|m| catalog.models.get(m));
        let example_id = default.and_then(|m| {
            m.meta
                .iter()
                .position(Option::is_some)
                .map(|row| m.ids[row].clone())
        });
        let encoders = catalog
            .default_model
            .as_deref()
            .is_some_and(|m| st.encoders.can_encode(m));
        Self {
            dims,
            encoders,
            example_id,
            token: st.cfg.token.is_some(),
        }
    }
}

/// The description for this server as it is now.
pub fn document(st: &AppState) -> Value {
    let facts = Facts::of(st);
    let mut doc = match serde_json::to_value(Derived::openapi()) {
        Ok(d) => d,
        Err(e) => return json!({"error": format!("the OpenAPI description failed: {e}")}),
    };
    search_forms(&mut doc, &facts);
    predict_forms(&mut doc);
    refuse_nulls_in_parameters(&mut doc);
    describe_server(&mut doc, st, &facts);
    error_responses(&mut doc, facts.token);
    if facts.token {
        doc["security"] = json!([{"bearer": []}]);
        doc["components"]["securitySchemes"] =
            json!({"bearer": {"type": "http", "scheme": "bearer"}});
        doc["paths"]["/healthz"]["get"]["security"] = json!([]);
    }
    doc
}

/// One form of a request type, from its `properties`: the form's `fields` and the `common`
/// ones, of which the form's and those the type itself requires (`always`) are required.
fn form(
    properties: &Map<String, Value>,
    always: &[Value],
    common: &[&str],
    f: &QueryForm,
) -> Value {
    let props: Map<String, Value> = common
        .iter()
        .chain(f.fields)
        .filter_map(|k| properties.get(*k).map(|v| (k.to_string(), v.clone())))
        .collect();
    let required: Vec<&str> = common
        .iter()
        .filter(|c| always.iter().any(|a| a == **c))
        .chain(f.fields)
        .copied()
        .collect();
    json!({
        "title": f.title,
        "type": "object",
        "additionalProperties": false,
        "required": required,
        "properties": props,
    })
}

/// The fields a request type's schema requires.
fn required_of(schema: &Value) -> Vec<Value> {
    schema["required"].as_array().cloned().unwrap_or_default()
}

/// `SearchRequest` becomes the two directions' `oneOf`s, with this server's embedding length
/// and only the forms it can encode.
fn search_forms(doc: &mut Value, facts: &Facts) {
    let removed = doc["components"]["schemas"]
        .as_object_mut()
        .and_then(|s| s.remove("SearchRequest"));
    let Some(Value::Object(mut request)) = removed else {
        return;
    };
    let always = required_of(&Value::Object(request.clone()));
    let Some(Value::Object(mut props)) = request.remove("properties") else {
        return;
    };
    if let Some(e) = props.get_mut("embedding") {
        e["minItems"] = json!(facts.dims.0);
        e["maxItems"] = json!(facts.dims.1);
        e["not"] = json!({"items": {"minimum": -MIN_NONZERO, "maximum": MIN_NONZERO}});
    }
    if let (Some(t), Some(id)) = (props.get_mut("triplet_id"), &facts.example_id) {
        t["example"] = json!(id);
    }
    for (name, forms, path) in [
        (
            "SceneSearchRequest",
            &SearchRequest::SCENE_FORMS,
            "/v1/search/scenes",
        ),
        (
            "LocomotionSearchRequest",
            &SearchRequest::LOCOMOTION_FORMS,
            "/v1/search/locomotion",
        ),
    ] {
        let one_of: Vec<Value> = forms
            .iter()
            .filter(|f| facts.encoders || !f.needs_encoders)
            .map(|f| form(&props, &always, &SearchRequest::COMMON, f))
            .collect();
        doc["components"]["schemas"][name] = json!({"oneOf": one_of});
        doc["paths"][path]["post"]["requestBody"]["content"]["application/json"]["schema"] =
            json!({"$ref": format!("#/components/schemas/{name}")});
    }
}

/// `PredictRequest` becomes the `oneOf` of its two forms.
fn predict_forms(doc: &mut Value) {
    let request = &mut doc["components"]["schemas"]["PredictRequest"];
    let Some(Value::Object(props)) = request.get("properties").cloned() else {
        return;
    };
    let always = required_of(request);
    let one_of: Vec<Value> = PredictRequest::FORMS
        .iter()
        .map(|f| form(&props, &always, &PredictRequest::COMMON, f))
        .collect();
    *request = json!({"oneOf": one_of});
}

/// A query parameter is given or left out: it is never `null`.
fn refuse_nulls_in_parameters(doc: &mut Value) {
    let Some(paths) = doc["paths"].as_object_mut() else {
        return;
    };
    for op in paths
        .values_mut()
        .filter_map(Value::as_object_mut)
        .flat_map(|p| p.values_mut())
    {
        let Some(params) = op.get_mut("parameters").and_then(Value::as_array_mut) else {
            continue;
        };
        for p in params {
            if let Some(types) = p["schema"]["type"].as_array() {
                let kept: Vec<Value> = types.iter().filter(|t| *t != "null").cloned().collect();
                p["schema"]["type"] = match kept.as_slice() {
                    [one] => one.clone(),
                    _ => Value::Array(kept),
                };
            }
        }
    }
}

/// What depends on how this server was built and started: SQL limits, encoders, libtorch.
fn describe_server(doc: &mut Value, st: &AppState, facts: &Facts) {
    let cfg = &st.cfg;
    doc["paths"]["/v1/sql"]["post"]["description"] = json!(format!(
        "DDL, DML, COPY, SET, EXPLAIN, external tables, several statements and table functions that read paths are refused (403). \
         Bounded: at most {} queries at once (429 with Retry-After), {} rows (422 row_limit_exceeded), {} MiB of encoded result \
         (422 result_too_large), {} MiB of working memory per query (422 sql_memory_limit), {} KiB per computed value \
         (422 value_too_large) and {} s for parse, plan, execution and encoding together (408). \
         JSON by default; Arrow IPC stream with format=arrow or Accept: application/vnd.apache.arrow.stream.",
        cfg.sql_concurrency, cfg.sql_row_limit, cfg.sql_max_bytes >> 20,
        cfg.sql_memory_bytes >> 20, cfg.sql_value_bytes >> 10, cfg.sql_timeout.as_secs_f64()));
    let result = &mut doc["components"]["schemas"]["SqlResult"]["properties"];
    result["rows"]["maxItems"] = json!(cfg.sql_row_limit);
    result["row_count"]["maximum"] = json!(cfg.sql_row_limit);
    if !facts.encoders {
        let note = " Queries by raw windows are not offered: this server cannot encode them (it needs a build with libtorch and a trained model in the store).";
        for path in ["/v1/search/scenes", "/v1/search/locomotion"] {
            let d = &mut doc["paths"][path]["post"]["description"];
            *d = json!(format!("Query by `triplet_id` or a raw `embedding`.{note}"));
        }
    }
    let predict = &mut doc["paths"]["/v1/predict/trajectory"]["post"]["description"];
    let text = format!(
        "{} At most {} predictions at once (429 with Retry-After).",
        predict.as_str().unwrap_or_default(),
        cfg.large_search_concurrency
    );
    *predict = json!(text);
    if !cfg!(feature = "torch") {
        let unbuilt = " This server was built without libtorch: it answers 501.";
        for (path, method) in [
            ("/v1/predict/trajectory", "post"),
            ("/v1/dynamics/models", "get"),
        ] {
            let d = &mut doc["paths"][path][method]["description"];
            *d = json!(format!("{}{unbuilt}", d.as_str().unwrap_or_default()));
        }
    }
    if let Some(id) = &facts.example_id {
        for path in ["/v1/triplets/{id}", "/v1/triplets/{id}/image"] {
            if let Some(params) = doc["paths"][path]["get"]["parameters"].as_array_mut() {
                params
                    .iter_mut()
                    .filter(|p| p["name"] == "id")
                    .for_each(|p| p["example"] = json!(id));
            }
        }
    }
}

fn error_description(status: u16) -> &'static str {
    match status {
        400 => "Invalid request (malformed JSON, bad value, bad SQL)",
        401 => "Missing or invalid bearer token",
        403 => "SQL that is not one read-only query",
        404 => "Unknown triplet, model, example or endpoint",
        406 => "A result column cannot be written as JSON",
        408 => "The query ran past the SQL time limit",
        413 => "Request body larger than the server's limit",
        415 => "Missing or wrong Content-Type",
        422 => {
            "Wrong field types or unknown fields; for SQL: over the row, byte, value or memory cap"
        }
        429 => "Too many requests of this kind at once; retry after Retry-After seconds",
        501 => "This build lacks the feature (libtorch)",
        503 => "Temporarily unavailable (store unreadable, request timed out)",
        _ => "Error",
    }
}

/// The error answers of every operation: JSON [`ErrorBody`], with `Retry-After` on a 429 and
/// `WWW-Authenticate` on a 401.
fn error_responses(doc: &mut Value, token: bool) {
    for (path, method, statuses) in ERRORS {
        let responses = &mut doc["paths"][path][method]["responses"];
        let with_token = (token && path != "/healthz").then_some(401);
        for status in statuses.iter().copied().chain(with_token) {
            let mut r = json!({
                "description": error_description(status),
                "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}
            });
            match status {
                429 => {
                    r["headers"] = json!({"Retry-After": {"required": true, "schema": {"type": "integer", "minimum": 1}}})
                }
                401 => {
                    r["headers"] = json!({"WWW-Authenticate": {"required": true, "schema": {"type": "string"}}})
                }
                _ => {}
            }
            responses[status.to_string()] = r;
        }
    }
}

#[cfg(test)]
mod tests {
    //! The request schemas against the request types: every field serde accepts is described,
    //! and nothing else (`additionalProperties: false` matches `deny_unknown_fields`).
    use std::collections::BTreeSet;

    use serde::de::{self, Deserializer, Visitor};
    use serde::forward_to_deserialize_any;

    use mcrl_schemas::channels::{N_ACTION, N_STATE, WINDOW_FRAMES};

    use super::*;
    use crate::requests::{
        History, ListParams, SqlFormat, SqlRequest, DEFAULT_K, MAX_K, MAX_LIST_LIMIT, MAX_OFFSET,
    };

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

    /// The derived document with the search forms of a server that can encode raw windows.
    fn with_encoders(dims: (usize, usize)) -> Value {
        let mut doc = serde_json::to_value(Derived::openapi()).expect("document");
        let facts = Facts {
            dims,
            encoders: true,
            example_id: None,
            token: false,
        };
        search_forms(&mut doc, &facts);
        doc
    }

    #[test]
    fn search_forms_cover_exactly_the_request_fields() {
        let fields = names::<SearchRequest>();
        assert!(
            fields.contains("triplet_id") && fields.contains("k"),
            "{fields:?}"
        );
        let d = with_encoders((128, 128));
        let mut described = BTreeSet::new();
        for name in ["SceneSearchRequest", "LocomotionSearchRequest"] {
            let forms = d["components"]["schemas"][name]["oneOf"]
                .as_array()
                .expect("forms");
            assert_eq!(forms.len(), 3, "{name}");
            for f in forms {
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
        assert!(d["components"]["schemas"].get("SearchRequest").is_none());
    }

    #[test]
    fn bounds_are_the_handlers_constants() {
        let d = with_encoders((96, 128));
        let scenes = &d["components"]["schemas"]["SceneSearchRequest"]["oneOf"];
        let k = &scenes[0]["properties"]["k"];
        assert_eq!(k["minimum"], json!(1));
        assert_eq!(k["maximum"], json!(MAX_K));
        assert_eq!(k["default"], json!(DEFAULT_K));
        let e = &scenes[1]["properties"]["embedding"];
        assert_eq!(
            (e["minItems"].clone(), e["maxItems"].clone()),
            (json!(96), json!(128))
        );
        let s = &scenes[2]["properties"]["state"]["oneOf"];
        assert_eq!(s[0]["minItems"], json!(WINDOW_FRAMES * N_STATE));
        assert_eq!(s[1]["items"]["maxItems"], json!(N_STATE));
        let locomotion = &d["components"]["schemas"]["LocomotionSearchRequest"]["oneOf"];
        let a = &locomotion[2]["properties"]["action"]["oneOf"];
        assert_eq!(a[0]["maxItems"], json!(WINDOW_FRAMES * N_ACTION));
        let list = &served(None)["paths"]["/v1/triplets"]["get"]["parameters"];
        let param = |name: &str| {
            list.as_array()
                .and_then(|p| p.iter().find(|p| p["name"] == name))
                .expect("parameter")
                .clone()
        };
        let limit = param("limit");
        assert_eq!(limit["schema"]["minimum"], json!(1));
        assert_eq!(limit["schema"]["maximum"], json!(MAX_LIST_LIMIT));
        assert_eq!(param("offset")["schema"]["maximum"], json!(MAX_OFFSET));
        assert_eq!(param("split")["schema"]["type"], json!("string"));
    }

    #[test]
    fn sql_and_list_schemas_match_their_types() {
        let d = served(None);
        let schemas = &d["components"]["schemas"];
        let sql = &schemas["SqlRequest"];
        assert_eq!(keys(&sql["properties"]), names::<SqlRequest>());
        assert_eq!(sql["additionalProperties"], json!(false));
        let formats: BTreeSet<String> = schemas["SqlFormat"]["enum"]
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
        let schemas = &d["components"]["schemas"];
        let forms = schemas["PredictRequest"]["oneOf"]
            .as_array()
            .expect("forms")
            .clone();
        let mut described = BTreeSet::new();
        for f in &forms {
            assert_eq!(f["additionalProperties"], json!(false));
            assert!(f["required"]
                .as_array()
                .is_some_and(|r| r.contains(&json!("model"))));
            described.extend(keys(&f["properties"]));
        }
        assert_eq!(described, names::<PredictRequest>());
        let history = &schemas["History"];
        assert_eq!(keys(&history["properties"]), names::<History>());
        // One array of 25 numbers per frame: the shape JSON Schema can state.
        let state = &history["properties"]["state"];
        assert_eq!(state["type"], json!("array"));
        assert_eq!(state["items"]["minItems"], json!(N_STATE));
        assert_eq!(state["items"]["maxItems"], json!(N_STATE));
        assert!(d["paths"]["/v1/predict/trajectory"]["post"].is_object());
        assert!(d["paths"]["/v1/dynamics/models"]["get"].is_object());
    }

    #[test]
    fn every_listed_operation_exists_and_answers_errors_as_json() {
        let derived = serde_json::to_value(Derived::openapi()).expect("document");
        for (path, method, _) in ERRORS {
            assert!(
                derived["paths"][path][method].is_object(),
                "{method} {path} is not a derived operation"
            );
        }
        let d = served(None);
        let r429 = &d["paths"]["/v1/sql"]["post"]["responses"]["429"];
        assert_eq!(r429["headers"]["Retry-After"]["required"], json!(true));
        assert_eq!(
            r429["content"]["application/json"]["schema"]["$ref"],
            json!("#/components/schemas/ErrorBody")
        );
        assert!(d["components"]["schemas"]["ErrorBody"]["properties"]["code"].is_object());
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
        assert!(closed["paths"]["/healthz"]["get"]["responses"]
            .get("401")
            .is_none());
    }
}
