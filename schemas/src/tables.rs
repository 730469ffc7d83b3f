//! Arrow schemas of the store's tables (SPEC §5) and the names of their columns, partition
//! keys and Parquet key-value metadata. Readers and writers in every crate use these, so a
//! column is spelled in exactly one place.

use std::sync::Arc;

use arrow_schema::{DataType, Field, Schema, SchemaRef};

use crate::channels::{channel_names, EMBED_DIM, N_ACTION, N_STATE, WINDOW_FRAMES};

pub const LOGS: &str = "logs";
pub const FRAMES: &str = "frames";
pub const TRIPLETS: &str = "triplets";
pub const EMBEDDINGS: &str = "embeddings";
pub const MODELS: &str = "models";
/// Dynamics predictors (SPEC §8): `dynamics/model=<id>/`.
pub const DYNAMICS: &str = "dynamics";
pub const TABLES: [&str; 4] = [LOGS, FRAMES, TRIPLETS, EMBEDDINGS];

/// Hive partition keys (folder names `split=…`, `log=…`, `model=…`); `log` partitions the
/// frames, triplets and embeddings tables.
pub const PART_SPLIT: &str = "split";
pub const PART_LOG: &str = "log";
pub const PART_MODEL: &str = "model";

pub const COL_LOG_ID: &str = "log_id";
pub const COL_T_NS: &str = "t_ns";
pub const COL_TRIPLET_ID: &str = "triplet_id";
pub const COL_WINDOW_INDEX: &str = "window_index";
pub const COL_START_FRAME: &str = "start_frame";
pub const COL_T_START_NS: &str = "t_start_ns";
pub const COL_T_END_NS: &str = "t_end_ns";
pub const COL_IMAGE_T_NS: &str = "image_t_ns";
pub const COL_IMAGE: &str = "image";
pub const COL_IMAGE_WIDTH: &str = "image_width";
pub const COL_IMAGE_HEIGHT: &str = "image_height";
pub const COL_STATE: &str = "state";
pub const COL_ACTION: &str = "action";
pub const COL_LOCOMOTION: &str = "locomotion";
pub const COL_SCENE: &str = "scene";
pub const COL_VISION: &str = "vision";
/// Dynamics predictions (SPEC §8): the last history frame, the horizon step (1-based), the
/// predicted frame's time and the predicted pose.
pub const COL_T0_NS: &str = "t0_ns";
pub const COL_STEP: &str = "step";
pub const COL_PRED: &str = "pred";
/// A predicted pose: x y z qx qy qz qw in the log's frame (like `pos_*`, `quat_*`).
pub const POSE_DIM: usize = 7;

/// Summary columns of a triplet, for SQL (all Float32).
pub const SUMMARY_COLUMNS: [&str; 8] = [
    "speed_mean",
    "speed_max",
    "accel_z_std",
    "gyro_mag_mean",
    "shock_travel_std",
    "throttle_mean",
    "steer_abs_mean",
    "brake_frac",
];

/// Parquet key-value metadata keys.
pub const META_CHANNELS: &str = "mcrl.channels";
pub const META_SYNC: &str = "mcrl.sync";
pub const META_TOPIC_MAP: &str = "mcrl.topic_map";
pub const META_VERSION: &str = "mcrl.version";
pub const META_MODEL: &str = "mcrl.model";

pub fn state_len() -> i32 {
    (WINDOW_FRAMES * N_STATE) as i32
}

pub fn action_len() -> i32 {
    (WINDOW_FRAMES * N_ACTION) as i32
}

fn f32_list(len: i32) -> DataType {
    DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, false)), len)
}

/// The embedding vector type: FixedSizeList<Float32, 128>.
pub fn embedding_type() -> DataType {
    f32_list(EMBED_DIM as i32)
}

/// `frames/log=<id>/part-*.parquet`: one row per 40 Hz frame. Invalid frames (SPEC §3.4) are
/// kept as rows whose channel values are null, so row j is frame j of the log.
pub fn frames_schema() -> SchemaRef {
    let mut fields = vec![
        Field::new(COL_LOG_ID, DataType::Utf8, false),
        Field::new(COL_T_NS, DataType::Int64, false),
    ];
    fields.extend(channel_names().map(|n| Field::new(n, DataType::Float32, true)));
    Arc::new(Schema::new(fields))
}

/// `triplets/split=<s>/log=<id>/part-*.parquet`.
pub fn triplets_schema() -> SchemaRef {
    let mut fields = vec![
        Field::new(COL_TRIPLET_ID, DataType::Utf8, false),
        Field::new(COL_LOG_ID, DataType::Utf8, false),
        Field::new(COL_WINDOW_INDEX, DataType::Int32, false),
        Field::new(COL_START_FRAME, DataType::Int64, false),
        Field::new(COL_T_START_NS, DataType::Int64, false),
        Field::new(COL_T_END_NS, DataType::Int64, false),
        Field::new(COL_IMAGE_T_NS, DataType::Int64, false),
        Field::new(COL_IMAGE, DataType::Binary, false),
        Field::new(COL_IMAGE_WIDTH, DataType::Int32, false),
        Field::new(COL_IMAGE_HEIGHT, DataType::Int32, false),
        Field::new(COL_STATE, f32_list(state_len()), false),
        Field::new(COL_ACTION, f32_list(action_len()), false),
    ];
    fields.extend(
        SUMMARY_COLUMNS
            .iter()
            .map(|n| Field::new(*n, DataType::Float32, false)),
    );
    Arc::new(Schema::new(fields))
}

/// One topic's statistics in the catalog.
pub fn topic_stats_type() -> DataType {
    DataType::Struct(
        vec![
            Field::new("topic", DataType::Utf8, false),
            Field::new("type", DataType::Utf8, false),
            Field::new("messages", DataType::Int64, false),
            Field::new("rate_hz", DataType::Float64, false),
        ]
        .into(),
    )
}

/// One published file of a log in the catalog's `files` column: its path relative to the store
/// root (`/`-separated), size in bytes, BLAKE3 of the whole file (hex) and row count.
pub fn file_record_type() -> DataType {
    DataType::Struct(
        vec![
            Field::new("path", DataType::Utf8, false),
            Field::new("size", DataType::Int64, false),
            Field::new("blake3", DataType::Utf8, false),
            Field::new("rows", DataType::Int64, false),
        ]
        .into(),
    )
}

/// `logs/part-<log_id>.parquet`: the catalog, one row per ingested log.
pub fn logs_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new(COL_LOG_ID, DataType::Utf8, false),
        Field::new("source_path", DataType::Utf8, false),
        Field::new("content_hash", DataType::Utf8, false),
        Field::new("size_bytes", DataType::Int64, false),
        // The file's modification time when it was read, kept only where it was at least
        // `mtime` seconds old then (ingest's cheap skip key); null otherwise, and in catalogs
        // written before the column existed.
        Field::new("source_mtime_ns", DataType::Int64, true),
        Field::new("format", DataType::Utf8, false),
        Field::new("message_encoding", DataType::Utf8, false),
        Field::new(PART_SPLIT, DataType::Utf8, false),
        Field::new("t0_ns", DataType::Int64, false),
        Field::new("t1_ns", DataType::Int64, false),
        Field::new("duration_s", DataType::Float64, false),
        Field::new("n_frames", DataType::Int64, false),
        Field::new("n_valid_frames", DataType::Int64, false),
        Field::new("n_triplets", DataType::Int64, false),
        Field::new("dropped_invalid_windows", DataType::Int64, false),
        Field::new("dropped_no_image_windows", DataType::Int64, false),
        Field::new("camera_topic", DataType::Utf8, false),
        Field::new(
            "topics",
            DataType::List(Arc::new(Field::new("item", topic_stats_type(), true))),
            false,
        ),
        Field::new("sync_params", DataType::Utf8, false),
        Field::new("ingested_at_ns", DataType::Int64, false),
        Field::new("mcrl_version", DataType::Utf8, false),
        // The frames and triplets files published with the row (see `file_record_type`), which
        // `mcrl verify` and ingest's skip decision check; null in catalogs written before the
        // column existed, whose files are then "unverified".
        Field::new(
            "files",
            DataType::List(Arc::new(Field::new("item", file_record_type(), true))),
            true,
        ),
        // The channels the topic map left out (null in `frames`, SPEC §11); null in catalogs
        // written before the column existed, whose maps had every channel.
        Field::new(
            "absent_channels",
            DataType::List(Arc::new(Field::new("item", DataType::Utf8, true))),
            true,
        ),
    ]))
}

/// `embeddings/model=<id>/log=<log_id>/part-*.parquet` (one folder per log, SPEC §5).
/// `vision` is null when a model has no separate vision embedding.
pub fn embeddings_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new(COL_TRIPLET_ID, DataType::Utf8, false),
        Field::new(COL_LOCOMOTION, embedding_type(), false),
        Field::new(COL_SCENE, embedding_type(), false),
        Field::new(COL_VISION, embedding_type(), true),
    ]))
}

/// `dynamics/model=<id>/predictions/log=<log_id>/part-*.parquet` (SPEC §8): one row per
/// test sample and horizon step.
pub fn predictions_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new(COL_LOG_ID, DataType::Utf8, false),
        Field::new(COL_T0_NS, DataType::Int64, false),
        Field::new(COL_STEP, DataType::Int32, false),
        Field::new(COL_T_NS, DataType::Int64, false),
        Field::new(COL_PRED, f32_list(POSE_DIM as i32), false),
    ]))
}

/// `triplet_id = <log_id>:<start frame index>` (SPEC §4).
pub fn triplet_id(log_id: &str, start_frame: usize) -> String {
    format!("{log_id}:{start_frame}")
}

/// Splits a triplet id into its log id and start frame; log ids may themselves hold colons.
pub fn parse_triplet_id(id: &str) -> Option<(&str, u64)> {
    let (log, frame) = id.rsplit_once(':')?;
    Some((log, frame.parse().ok()?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schemas_have_the_contract_columns() {
        let frames = frames_schema();
        assert_eq!(frames.fields().len(), 29);
        assert_eq!(frames.field(2).name(), "throttle_cmd");
        let triplets = triplets_schema();
        assert_eq!(
            triplets.field_with_name(COL_STATE).unwrap().data_type(),
            &f32_list(6000)
        );
        assert_eq!(
            triplets.field_with_name(COL_ACTION).unwrap().data_type(),
            &f32_list(480)
        );
        assert!(embeddings_schema().field_with_name(COL_SCENE).is_ok());
        assert!(logs_schema().field_with_name("content_hash").is_ok());
        let preds = predictions_schema();
        assert_eq!(
            preds.field_with_name(COL_PRED).unwrap().data_type(),
            &f32_list(7)
        );
    }

    #[test]
    fn triplet_ids_round_trip() {
        let id = triplet_id("20210910_13", 160);
        assert_eq!(id, "20210910_13:160");
        assert_eq!(parse_triplet_id(&id), Some(("20210910_13", 160)));
        assert_eq!(parse_triplet_id("a:b:80"), Some(("a:b", 80)));
        assert_eq!(parse_triplet_id("nope"), None);
    }
}
