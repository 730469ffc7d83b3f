//! The response types of the API: what each endpoint answers, serialized as is, so that the
//! OpenAPI description (`openapi.rs`) is derived from the same types the handlers return.

use std::collections::BTreeMap;

use mcrl_schemas::tables::SUMMARY_COLUMNS;
use serde::ser::SerializeMap;
use serde::{Serialize, Serializer};
use utoipa::openapi::schema::{
    AdditionalProperties, KnownFormat, ObjectBuilder, Schema, SchemaFormat, SchemaType, Type,
};
use utoipa::openapi::RefOr;
use utoipa::ToSchema;

use crate::catalog::Damage;
use crate::store::TripletMeta;
use crate::util::path_segment;

/// Every error answer.
#[derive(Serialize, ToSchema)]
pub struct ErrorBody {
    /// What was wrong, in a sentence.
    pub error: String,
    /// A machine-readable code (`bad_request`, `not_found`, `busy`, …).
    pub code: String,
}

/// A binary body (an image, an Arrow IPC stream), for the description.
pub struct Binary;

impl utoipa::PartialSchema for Binary {
    fn schema() -> RefOr<Schema> {
        ObjectBuilder::new()
            .schema_type(Type::String)
            .format(Some(SchemaFormat::KnownFormat(KnownFormat::Binary)))
            .into()
    }
}

impl ToSchema for Binary {}

/// The summary statistics of a triplet's window, by column name (SPEC `SUMMARY_COLUMNS`).
pub struct Summary(pub Vec<Option<f32>>);

impl Serialize for Summary {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(SUMMARY_COLUMNS.len()))?;
        for (c, v) in SUMMARY_COLUMNS.iter().zip(&self.0) {
            m.serialize_entry(c, v)?;
        }
        m.end()
    }
}

fn summary_schema() -> Schema {
    let nullable_number =
        || ObjectBuilder::new().schema_type(SchemaType::Array(vec![Type::Number, Type::Null]));
    SUMMARY_COLUMNS
        .iter()
        .fold(ObjectBuilder::new(), |o, c| {
            o.property(*c, nullable_number())
        })
        .additional_properties(Some(AdditionalProperties::FreeForm(false)))
        .into()
}

/// What a search hit and a triplet say about a triplet: all of its metadata when the store
/// has it, else only what its id says (`split` and `image_url` are then null).
#[derive(Serialize, ToSchema)]
pub struct TripletInfo {
    pub triplet_id: String,
    #[schema(required = true)]
    pub log_id: Option<String>,
    #[schema(required = true)]
    pub split: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub window_index: Option<i32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub start_frame: Option<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub t_start_ns: Option<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub t_end_ns: Option<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub image_t_ns: Option<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub time_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub image_width: Option<i32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub image_height: Option<i32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(schema_with = summary_schema)]
    pub summary: Option<Summary>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(nullable = false)]
    pub url: Option<String>,
    #[schema(required = true)]
    pub image_url: Option<String>,
}

impl TripletInfo {
    pub fn stored(m: &TripletMeta) -> Self {
        let seg = path_segment(&m.triplet_id);
        Self {
            triplet_id: m.triplet_id.clone(),
            log_id: Some(m.log_id.clone()),
            split: Some(m.split.clone()),
            window_index: m.window_index,
            start_frame: m.start_frame,
            t_start_ns: m.t_start_ns,
            t_end_ns: m.t_end_ns,
            image_t_ns: m.image_t_ns,
            time_s: m.t_start_ns.map(|t| t as f64 / 1e9),
            image_width: m.image_width,
            image_height: m.image_height,
            summary: Some(Summary(m.summary.clone())),
            url: Some(format!("/v1/triplets/{seg}")),
            image_url: Some(format!("/v1/triplets/{seg}/image")),
        }
    }

    /// An embedding without stored triplet metadata: what the id itself says.
    pub fn bare(id: &str) -> Self {
        Self {
            triplet_id: id.to_string(),
            log_id: mcrl_schemas::tables::parse_triplet_id(id).map(|(l, _)| l.to_string()),
            split: None,
            window_index: None,
            start_frame: None,
            t_start_ns: None,
            t_end_ns: None,
            image_t_ns: None,
            time_s: None,
            image_width: None,
            image_height: None,
            summary: None,
            url: None,
            image_url: None,
        }
    }
}

/// One search result.
#[derive(Serialize, ToSchema)]
pub struct SearchHit {
    #[schema(minimum = 1)]
    pub rank: usize,
    pub score: f32,
    /// The query's own triplet (the true pair).
    pub is_query: bool,
    #[serde(flatten)]
    pub triplet: TripletInfo,
}

#[derive(Serialize, ToSchema, Clone, Copy)]
#[serde(rename_all = "snake_case")]
pub enum Direction {
    LocomotionToScene,
    SceneToLocomotion,
}

/// What the query was: the triplet id, or which raw input (`true`).
#[derive(Serialize, ToSchema, Default)]
pub struct QuerySummary {
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(nullable = false)]
    pub triplet_id: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(nullable = false)]
    pub embedding: Option<bool>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(nullable = false)]
    pub state: Option<bool>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(nullable = false)]
    pub image: Option<bool>,
}

#[derive(Serialize, ToSchema)]
pub struct SearchResponse {
    pub model: String,
    pub direction: Direction,
    #[schema(minimum = 1, maximum = 1000)]
    pub k: usize,
    pub query: QuerySummary,
    /// Best first.
    #[schema(max_items = 1000)]
    pub results: Vec<SearchHit>,
}

/// One line of `GET /v1/triplets`.
#[derive(Serialize, ToSchema)]
pub struct TripletListItem {
    pub triplet_id: String,
    pub log_id: String,
    pub split: String,
    #[schema(required = true)]
    pub window_index: Option<i32>,
}

#[derive(Serialize, ToSchema)]
pub struct TripletList {
    /// Matching triplets in all pages.
    pub total: usize,
    #[schema(max_items = 1000)]
    pub triplets: Vec<TripletListItem>,
}

/// A triplet's 40 Hz window, one array per channel name.
#[derive(Serialize, ToSchema)]
pub struct TripletWindow {
    pub hz: u32,
    pub frames: usize,
    #[schema(required = true)]
    pub t_ns: Option<Vec<i64>>,
    pub channels: BTreeMap<String, Vec<f32>>,
}

/// `GET /v1/triplets/{id}`.
#[derive(Serialize, ToSchema)]
pub struct TripletDetail {
    #[serde(flatten)]
    pub triplet: TripletInfo,
    /// Models with embeddings of this triplet.
    pub models: Vec<String>,
    #[schema(required = true)]
    pub window: Option<TripletWindow>,
}

#[derive(Serialize, ToSchema, Clone, Copy)]
#[serde(rename_all = "snake_case")]
pub enum IndexName {
    Exact,
    Hnsw,
}

#[derive(Serialize, ToSchema)]
pub struct ModelInfo {
    pub id: String,
    pub rows: usize,
    pub dim: usize,
    pub has_vision: bool,
    /// Rows whose triplet metadata is loaded.
    pub with_metadata: usize,
    pub default: bool,
    pub index: IndexName,
}

/// `GET /v1/models`.
#[derive(Serialize, ToSchema)]
pub struct ModelsResponse {
    #[schema(required = true)]
    pub default: Option<String>,
    pub models: Vec<ModelInfo>,
    pub generation: u64,
    /// Seconds since the Unix epoch.
    pub loaded_at: f64,
    /// Whether this build can encode raw windows.
    pub encoders: bool,
}

#[derive(Serialize, ToSchema, Clone, Copy)]
#[serde(rename_all = "snake_case")]
pub enum HealthStatus {
    Ok,
    Degraded,
}

/// `GET /healthz`.
#[derive(Serialize, ToSchema)]
pub struct Health {
    /// `degraded` while damaged logs are left out of the index.
    pub status: HealthStatus,
    pub models: usize,
    pub triplets: usize,
    pub generation: u64,
    pub damaged: Vec<Damage>,
}

/// `POST /v1/admin/reload`.
#[derive(Serialize, ToSchema)]
pub struct Reloaded {
    pub generation: u64,
    pub models: Vec<String>,
    pub triplets: usize,
}

/// One column of a JSON SQL result.
#[derive(Serialize, ToSchema)]
pub struct SqlColumn {
    pub name: String,
    /// The Arrow type.
    #[serde(rename = "type")]
    pub data_type: String,
}

/// A JSON SQL result. The body is streamed by `sql::encode` (rows as they are encoded, within
/// the byte cap); this type describes it and writes its header.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct SqlResult {
    pub columns: Vec<SqlColumn>,
    /// One object per row, by column name.
    pub rows: Vec<BTreeMap<String, serde_json::Value>>,
    pub row_count: usize,
}

/// One pose: x y z (m) qx qy qz qw, in the log's frame.
pub type Pose = [f32; 7];

/// `POST /v1/predict/trajectory`. The fields after `poses` are there when the request named a
/// stored log: the true poses, the path so far and the window's errors.
#[derive(Serialize, ToSchema)]
pub struct Prediction {
    pub model: String,
    pub predictor: String,
    #[schema(required = true)]
    pub encoder: Option<String>,
    pub history_s: f64,
    pub horizon_s: f64,
    /// Seconds after the last history frame, one per predicted pose.
    pub t_s: Vec<f64>,
    #[schema(value_type = Vec<Vec<f32>>)]
    pub poses: Vec<Pose>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(nullable = false)]
    pub log_id: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(nullable = false)]
    pub t0_ns: Option<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(nullable = false)]
    pub t_ns: Option<Vec<i64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(nullable = false, value_type = Option<Vec<Vec<f32>>>)]
    pub truth: Option<Vec<Pose>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(nullable = false, value_type = Option<Vec<Vec<f32>>>)]
    pub history: Option<Vec<Pose>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(nullable = false)]
    pub pos_rmse_m: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(nullable = false)]
    pub combined_rmse: Option<f64>,
}

#[derive(Serialize, ToSchema)]
pub struct DynamicsModel {
    pub id: String,
    pub predictor: String,
    #[schema(required = true)]
    pub encoder: Option<String>,
    pub history_s: f64,
    pub horizon_s: f64,
    pub test_logs: Vec<String>,
}

/// `GET /v1/dynamics/models`.
#[derive(Serialize, ToSchema)]
pub struct DynamicsModels {
    pub models: Vec<DynamicsModel>,
}

/// Table 3's metrics of the traversable class on a segmentation model's testing split
/// (fractions in [0, 1]), as `mcrl segment eval` wrote them in `metrics.json`.
#[derive(Serialize, serde::Deserialize, ToSchema)]
pub struct SegmentationMetrics {
    pub accuracy: f64,
    pub precision: f64,
    pub recall: f64,
    pub f_score: f64,
    pub iou: f64,
    /// Test images the metrics are over.
    pub images: u64,
}

/// A test image published with the model: its input, true mask and predicted mask are at
/// `/v1/segmentation/{model}/examples/{sequence}/{name}/{image|truth|prediction}`.
#[derive(Serialize, ToSchema)]
pub struct SegmentationExample {
    pub sequence: String,
    pub name: String,
}

/// A freespace segmentation model (`mcrl segment train`, evaluated by `mcrl segment eval`).
#[derive(Serialize, ToSchema)]
pub struct SegmentationModel {
    pub id: String,
    pub metrics: SegmentationMetrics,
    pub examples: Vec<SegmentationExample>,
}

/// `GET /v1/segmentation/models`: the evaluated models, by id.
#[derive(Serialize, ToSchema)]
pub struct SegmentationModels {
    pub models: Vec<SegmentationModel>,
}
