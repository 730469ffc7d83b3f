//! The request types of the API: what each endpoint deserializes, with the bounds the handlers
//! enforce written on the fields, so that the OpenAPI description (`openapi.rs`) is derived
//! from the same types the server parses. Arrays are bounded while they are parsed, so that a
//! large body cannot become a much larger parsed value.

use std::collections::HashSet;

use mcrl_schemas::channels::{N_ACTION, N_STATE, WINDOW_FRAMES};
use serde::de::{Error, SeqAccess, Visitor};
use serde::{Deserialize, Deserializer};
use utoipa::openapi::schema::{ArrayBuilder, ObjectBuilder, OneOfBuilder, Schema, Type};
use utoipa::{IntoParams, ToSchema};

pub const MAX_K: i64 = 1000;
pub const DEFAULT_K: i64 = 10;
/// Most ids one `GET /v1/triplets` page returns.
pub const MAX_LIST_LIMIT: usize = 1000;
/// Largest `offset` of `GET /v1/triplets`.
pub const MAX_OFFSET: usize = 1_000_000_000;
/// Longest raw embedding accepted while parsing (far above any model's dimension).
pub const MAX_EMBEDDING_NUMBERS: usize = 4096;

/// The largest finite f32: numbers beyond it are refused (they are stored as f32).
const F32_MAX: f64 = f32::MAX as f64;

/// A JSON number that fits a finite f32.
fn f32_number() -> ObjectBuilder {
    ObjectBuilder::new()
        .schema_type(Type::Number)
        .minimum(Some(-F32_MAX))
        .maximum(Some(F32_MAX))
}

/// One frame: exactly `channels` numbers.
fn frame_schema(channels: usize) -> ArrayBuilder {
    ArrayBuilder::new()
        .items(f32_number())
        .min_items(Some(channels))
        .max_items(Some(channels))
}

/// Reads an array of numbers, refusing it past `max` elements.
struct BoundedNumbers {
    max: usize,
    what: &'static str,
}

impl<'de> Visitor<'de> for BoundedNumbers {
    type Value = Vec<f64>;
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "an array of at most {} numbers", self.max)
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<f64>, A::Error> {
        let mut v = Vec::new();
        while let Some(x) = seq.next_element::<f64>()? {
            if v.len() == self.max {
                return Err(A::Error::custom(format!(
                    "{} has at most {} numbers",
                    self.what, self.max
                )));
            }
            v.push(x);
        }
        Ok(v)
    }
}

/// Most numbers a frame of a trajectory request is read with. Frames have at most 25; wider
/// ones up to this are read so that the handler's error can name the frame, and beyond it the
/// body is refused while parsed.
const MAX_FRAME_NUMBERS: usize = 64;

/// One frame of a trajectory request.
struct Frame(Vec<f64>);

impl<'de> Deserialize<'de> for Frame {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_seq(BoundedNumbers {
            max: MAX_FRAME_NUMBERS,
            what: "a frame",
        })
        .map(Frame)
    }
}

/// Most numbers a window may have (240 frames × 25 state channels); a longer array is refused
/// while it is parsed.
const MAX_WINDOW_NUMBERS: usize = WINDOW_FRAMES * N_STATE;

/// A search window of `C` channels: 240 frames given flat (frame-major) or one array per frame.
pub enum Window<const C: usize> {
    Flat(Vec<f64>),
    Nested(Vec<Vec<f64>>),
}

impl<'de, const C: usize> Deserialize<'de> for Window<C> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        /// One element: a number (flat window) or a frame (nested window).
        enum Elem {
            Num(f64),
            Row(Vec<f64>),
        }
        impl<'de> Deserialize<'de> for Elem {
            fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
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
                    fn visit_seq<A: SeqAccess<'de>>(self, seq: A) -> Result<Elem, A::Error> {
                        // Rows up to the widest window parse, so that a row of the wrong
                        // width is refused with the shape the handler names.
                        let what = "a frame";
                        BoundedNumbers { max: N_STATE, what }
                            .visit_seq(seq)
                            .map(Elem::Row)
                    }
                }
                d.deserialize_any(V)
            }
        }

        struct W<const C: usize>;
        impl<'de, const C: usize> Visitor<'de> for W<C> {
            type Value = Window<C>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("an array of numbers or an array of arrays of numbers")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Window<C>, A::Error> {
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
                    // The widest window's bound for every window, so that one of the
                    // wrong length is refused with the shape the handler names.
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
        d.deserialize_seq(W::<C>)
    }
}

impl<const C: usize> Window<C> {
    /// Both forms of the window: 240 × C numbers frame-major, or 240 arrays of C.
    pub fn schema() -> Schema {
        let n = WINDOW_FRAMES * C;
        OneOfBuilder::new()
            .item(
                ArrayBuilder::new()
                    .items(f32_number())
                    .min_items(Some(n))
                    .max_items(Some(n))
                    .description(Some(format!("{n} numbers, frame-major"))),
            )
            .item(
                ArrayBuilder::new()
                    .items(frame_schema(C))
                    .min_items(Some(WINDOW_FRAMES))
                    .max_items(Some(WINDOW_FRAMES))
                    .description(Some(format!("{WINDOW_FRAMES} frames of {C} numbers"))),
            )
            .into()
    }
}

fn state_window() -> Schema {
    Window::<N_STATE>::schema()
}

fn action_window() -> Schema {
    Window::<N_ACTION>::schema()
}

/// Frames of `C` channels, one array per frame, any number of frames up to one window (the
/// length a dynamics model needs is the model's: a wrong one is a 400 that names it).
pub struct Frames<const C: usize>(pub Vec<Vec<f64>>);

impl<'de, const C: usize> Deserialize<'de> for Frames<C> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V<const C: usize>;
        impl<'de, const C: usize> Visitor<'de> for V<C> {
            type Value = Frames<C>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                write!(f, "an array of frames, each an array of {C} numbers")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Frames<C>, A::Error> {
                let mut rows = Vec::new();
                while let Some(Frame(r)) = seq.next_element()? {
                    if rows.len() == WINDOW_FRAMES {
                        return Err(A::Error::custom(format!("at most {WINDOW_FRAMES} frames")));
                    }
                    rows.push(r);
                }
                Ok(Frames(rows))
            }
        }
        d.deserialize_seq(V::<C>)
    }
}

impl<const C: usize> Frames<C> {
    pub fn schema(description: &str) -> Schema {
        ArrayBuilder::new()
            .items(frame_schema(C))
            .min_items(Some(1))
            .max_items(Some(WINDOW_FRAMES))
            .description(Some(description))
            .into()
    }
}

fn history_state() -> Schema {
    Frames::<N_STATE>::schema(
        "the model's history length in frames, each the 25 state channels (SPEC channels 2–26)",
    )
}

fn history_action() -> Schema {
    Frames::<N_ACTION>::schema("the same frames, each [throttle, steer]")
}

fn future_action() -> Schema {
    Frames::<N_ACTION>::schema(
        "planned frames, each [throttle, steer], at most the model's horizon",
    )
}

/// A raw embedding: numbers, refused while parsed past [`MAX_EMBEDDING_NUMBERS`]. Its length
/// in the description is the loaded models' dimension (set per server by `openapi.rs`).
fn bounded_embedding<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Vec<f64>>, D::Error> {
    d.deserialize_seq(BoundedNumbers {
        max: MAX_EMBEDDING_NUMBERS,
        what: "an embedding",
    })
    .map(Some)
}

fn embedding_schema() -> Schema {
    ArrayBuilder::new()
        .items(f32_number())
        .max_items(Some(MAX_EMBEDDING_NUMBERS))
        .description(Some(
            "a raw embedding of the model's dimension; normalised by the server, so it must \
             not be all zeros",
        ))
        .into()
}

/// An optional integer that, when given, is a JSON number with no fractional part (`595.0`
/// is the integer 595, as JSON Schema's `integer` says; `2.5` is refused).
fn present_integer<'de, D: Deserializer<'de>>(d: D) -> Result<Option<i64>, D::Error> {
    struct V;
    impl<'de> Visitor<'de> for V {
        type Value = i64;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("an integer")
        }
        fn visit_i64<E: Error>(self, v: i64) -> Result<i64, E> {
            Ok(v)
        }
        fn visit_u64<E: Error>(self, v: u64) -> Result<i64, E> {
            i64::try_from(v).map_err(|_| E::custom(format!("{v} is too large")))
        }
        fn visit_f64<E: Error>(self, v: f64) -> Result<i64, E> {
            // Beyond ±2^63 an f64 cannot be an i64; within it, integral values convert exactly.
            if v.fract() == 0.0 && v.abs() < 9.223_372_036_854_775e18 {
                Ok(v as i64)
            } else {
                Err(E::invalid_type(serde::de::Unexpected::Float(v), &self))
            }
        }
    }
    d.deserialize_any(V).map(Some)
}

/// An optional field that, when given, must not be `null`.
fn present<'de, D: Deserializer<'de>, T: Deserialize<'de>>(d: D) -> Result<Option<T>, D::Error> {
    T::deserialize(d).map(Some)
}

/// `split` / `log` filters: one name or a list.
#[derive(Deserialize, ToSchema)]
#[serde(untagged)]
pub enum StringOrList {
    One(String),
    Many(Vec<String>),
}

impl StringOrList {
    pub fn into_set(self) -> HashSet<String> {
        match self {
            StringOrList::One(s) => [s].into(),
            StringOrList::Many(v) => v.into_iter().collect(),
        }
    }
}

/// A search body: exactly one query form (see [`SearchRequest::FORMS`]) plus the common
/// fields. A field that is there must have a value: `null` is refused like any other wrong
/// type.
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SearchRequest {
    /// A stored triplet: its own embedding is the query.
    #[serde(default, deserialize_with = "present")]
    #[schema(nullable = false, min_length = 1)]
    pub triplet_id: Option<String>,
    #[serde(default, deserialize_with = "bounded_embedding")]
    #[schema(nullable = false, schema_with = embedding_schema)]
    pub embedding: Option<Vec<f64>>,
    /// A raw locomotion window (240 × 25), scene search only.
    #[serde(default, deserialize_with = "present")]
    #[schema(nullable = false, schema_with = state_window)]
    pub state: Option<Window<N_STATE>>,
    /// Base64 JPEG, with `action`: locomotion search only.
    #[serde(default, deserialize_with = "present")]
    #[schema(nullable = false, format = Byte, min_length = 4)]
    pub image: Option<String>,
    /// The action window (240 × 2) that goes with `image`.
    #[serde(default, deserialize_with = "present")]
    #[schema(nullable = false, schema_with = action_window)]
    pub action: Option<Window<N_ACTION>>,
    /// Results to return (more than 100 at once are limited, 429).
    #[serde(default, deserialize_with = "present_integer")]
    #[schema(nullable = false, minimum = 1, maximum = 1000, default = 10)]
    pub k: Option<i64>,
    /// Model id (default: the server's default model).
    #[serde(default, deserialize_with = "present")]
    #[schema(nullable = false)]
    pub model: Option<String>,
    #[serde(default, deserialize_with = "present")]
    #[schema(nullable = false)]
    pub split: Option<StringOrList>,
    #[serde(default, deserialize_with = "present")]
    #[schema(nullable = false)]
    pub log: Option<StringOrList>,
}

/// One way to say what a search is about: the fields it needs (all of them required), and
/// whether it needs the query encoders.
pub struct QueryForm {
    pub title: &'static str,
    pub fields: &'static [&'static str],
    pub needs_encoders: bool,
}

impl SearchRequest {
    /// Fields every form may carry.
    pub const COMMON: [&'static str; 4] = ["k", "model", "split", "log"];
    /// The query forms of locomotion → scene search.
    pub const SCENE_FORMS: [QueryForm; 3] = [
        QueryForm::stored("by triplet_id", &["triplet_id"]),
        QueryForm::stored("by embedding", &["embedding"]),
        QueryForm::raw("by state window", &["state"]),
    ];
    /// The query forms of scene → locomotion search.
    pub const LOCOMOTION_FORMS: [QueryForm; 3] = [
        QueryForm::stored("by triplet_id", &["triplet_id"]),
        QueryForm::stored("by embedding", &["embedding"]),
        QueryForm::raw("by image and action", &["image", "action"]),
    ];
}

impl QueryForm {
    const fn stored(title: &'static str, fields: &'static [&'static str]) -> Self {
        Self {
            title,
            fields,
            needs_encoders: false,
        }
    }
    const fn raw(title: &'static str, fields: &'static [&'static str]) -> Self {
        Self {
            title,
            fields,
            needs_encoders: true,
        }
    }
}

/// `GET /v1/triplets` query parameters.
#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct ListParams {
    /// Only this split.
    pub split: Option<String>,
    /// Only this log.
    pub log: Option<String>,
    /// Only ids starting with this.
    pub prefix: Option<String>,
    #[param(minimum = 1, maximum = 1000, default = 100)]
    pub limit: Option<usize>,
    #[param(minimum = 0, maximum = 1_000_000_000, default = 0)]
    pub offset: Option<usize>,
}

/// `format` of a SQL request (`arrow-ipc` and `ipc` are other names for `arrow`).
#[derive(Deserialize, ToSchema, Clone, Copy)]
#[serde(rename_all = "kebab-case")]
pub enum SqlFormat {
    Json,
    Arrow,
    ArrowIpc,
    Ipc,
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SqlRequest {
    /// One SELECT or WITH query.
    #[schema(
        pattern = r"\S",
        examples("SELECT split, count(*) AS n FROM triplets GROUP BY split")
    )]
    pub query: String,
    #[serde(default, deserialize_with = "present")]
    #[schema(nullable = false, default = "json")]
    pub format: Option<SqlFormat>,
}

/// A history of frames: `state` frames × 25 and `action` the same frames × 2.
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct History {
    #[schema(schema_with = history_state)]
    pub state: Frames<N_STATE>,
    #[schema(schema_with = history_action)]
    pub action: Frames<N_ACTION>,
}

/// `POST /v1/predict/trajectory`: `model` and either `history` + `future_action` (form 1) or
/// `log_id` + `t_ns` (form 2, see [`PredictRequest::FORMS`]).
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PredictRequest {
    /// A dynamics model id (`dynamics/model=<id>/`, see GET /v1/dynamics/models).
    pub model: String,
    #[serde(default, deserialize_with = "present")]
    #[schema(nullable = false)]
    pub history: Option<History>,
    #[serde(default, deserialize_with = "present")]
    #[schema(nullable = false, schema_with = future_action)]
    pub future_action: Option<Frames<N_ACTION>>,
    /// A stored log.
    #[serde(default, deserialize_with = "present")]
    #[schema(nullable = false)]
    pub log_id: Option<String>,
    /// `t_ns` of the last history frame (the nearest frame within 12.5 ms).
    #[serde(default, deserialize_with = "present_integer")]
    #[schema(nullable = false)]
    pub t_ns: Option<i64>,
}

impl PredictRequest {
    pub const COMMON: [&'static str; 1] = ["model"];
    pub const FORMS: [QueryForm; 2] = [
        QueryForm::stored("by history", &["history", "future_action"]),
        QueryForm::stored("by stored log", &["log_id", "t_ns"]),
    ];
}

/// Which picture of a segmentation example `GET /v1/segmentation/{model}/examples/...` answers.
#[derive(Clone, Copy, Debug, ToSchema)]
#[schema(rename_all = "lowercase")]
pub enum ExamplePicture {
    /// The input image.
    Image,
    /// The true mask (traversable white).
    Truth,
    /// The predicted mask (traversable white).
    Prediction,
}

impl ExamplePicture {
    pub const NAMES: [&'static str; 3] = ["image", "truth", "prediction"];

    /// The picture a path segment names; anything else is the request's fault.
    pub fn parse(kind: &str) -> Result<Self, crate::error::ApiError> {
        match kind {
            "image" => Ok(Self::Image),
            "truth" => Ok(Self::Truth),
            "prediction" => Ok(Self::Prediction),
            other => Err(crate::error::ApiError::bad(format!(
                "an example has no picture {other:?}: ask for one of {}",
                Self::NAMES.join(", ")
            ))),
        }
    }
}
