//! Test fixtures: 40 Hz frames made straight from `mcrl_synth`'s vehicle simulation (each frame
//! the mean of ten 400 Hz samples, as ingest averages; no MCAP round trip, so tests stay fast),
//! written into a real store with catalog rows, and a tiny MCRL4OR model trained on the
//! trainer's synthetic triplets to serve as the frozen encoder.

#![allow(dead_code)]

use std::path::Path;
use std::sync::Arc;

use arrow::array::{ArrayRef, Float32Array, Int64Array, RecordBatch, StringArray};
use mcrl_schemas::channels::N_CHANNELS;
use mcrl_schemas::tables::frames_schema;
use mcrl_store::CatalogEntry;
use mcrl_store::{write_file, TableKind};
use mcrl_store::{LogFrames, Store};
use mcrl_synth::Sim;
use mcrl_synth::{Terrain, TerrainMap};

pub const FRAME_NS: i64 = 25_000_000;

/// `seconds` of simulated driving as frames (positions relative to the first frame).
pub fn sim_log(log_id: &str, seed: u64, seconds: f64, forced: Option<Terrain>) -> LogFrames {
    let mut sim = Sim::new(seed, TerrainMap::new(seed), forced);
    let n = (seconds * 40.0) as usize;
    let mut values = Vec::with_capacity(n * N_CHANNELS);
    let mut origin: Option<[f64; 3]> = None;
    for _ in 0..n {
        let mut acc = [0f64; N_CHANNELS];
        for _ in 0..10 {
            let s = sim.step().clone();
            let o = *origin.get_or_insert(s.pos);
            let row: [f64; N_CHANNELS] = [
                s.cmd_throttle,
                s.cmd_steer,
                s.gyro[0],
                s.gyro[1],
                s.gyro[2],
                s.accel[0],
                s.accel[1],
                s.accel[2],
                s.ctrl_throttle,
                s.ctrl_brake,
                0.0,
                0.0,
                s.shocks[0],
                s.shocks[1],
                s.shocks[2],
                s.shocks[3],
                s.pos[0] - o[0],
                s.pos[1] - o[1],
                s.pos[2] - o[2],
                s.quat[0],
                s.quat[1],
                s.quat[2],
                s.quat[3],
                s.rpm[0],
                s.rpm[1],
                s.rpm[2],
                s.rpm[3],
            ];
            for (a, v) in acc.iter_mut().zip(row) {
                *a += v / 10.0;
            }
        }
        acc[10] = (acc[9] > 50.0) as i32 as f64;
        acc[11] = (acc[8] > 50.0) as i32 as f64;
        let qn = (19..23).map(|c| acc[c] * acc[c]).sum::<f64>().sqrt();
        for q in &mut acc[19..23] {
            *q /= qn;
        }
        values.extend(acc.iter().map(|v| *v as f32));
    }
    LogFrames {
        log_id: log_id.into(),
        t_ns: (0..n as i64)
            .map(|j| 1_000_000_000 + j * FRAME_NS)
            .collect(),
        valid: vec![true; n],
        values,
    }
}

fn catalog_entry(f: &LogFrames, split: &str) -> CatalogEntry {
    CatalogEntry {
        log_id: f.log_id.clone(),
        source_path: format!("/sim/{}.mcap", f.log_id),
        content_hash: "sim".into(),
        size_bytes: 0,
        source_mtime_ns: None,
        format: "mcap".into(),
        message_encoding: "ros1".into(),
        split: split.into(),
        t0_ns: f.t_ns[0],
        t1_ns: *f.t_ns.last().unwrap(),
        duration_s: f.len() as f64 / 40.0,
        n_frames: f.len() as i64,
        n_valid_frames: f.valid.iter().filter(|v| **v).count() as i64,
        n_triplets: 0,
        dropped_invalid_windows: 0,
        dropped_no_image_windows: 0,
        camera_topic: "/cam".into(),
        topics: vec![],
        sync_params: "{}".into(),
        ingested_at_ns: 0,
        mcrl_version: "test".into(),
        files: None,
        absent_channels: Vec::new(),
    }
}

/// Writes `f` as `frames/log=<id>/part-0.parquet` (invalid frames as nulls) and its catalog row.
pub fn write_log(store: &Store, f: &LogFrames, split: &str, with_frames: bool) {
    if with_frames {
        let mut columns: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(vec![f.log_id.as_str(); f.len()])),
            Arc::new(Int64Array::from(f.t_ns.clone())),
        ];
        for c in 0..N_CHANNELS {
            columns.push(Arc::new(Float32Array::from_iter(
                (0..f.len()).map(|j| f.valid[j].then(|| f.values[j * N_CHANNELS + c])),
            )));
        }
        let batch = RecordBatch::try_new(frames_schema(), columns).unwrap();
        write_file(
            &store.frames_dir(&f.log_id).join("part-0.parquet"),
            frames_schema(),
            TableKind::Frames,
            &[],
            &[batch],
        )
        .unwrap();
    }
    catalog_entry(f, split)
        .write(&store.catalog_file(&f.log_id))
        .unwrap();
}

/// A store with `train` and `test` simulated logs of `seconds` each (mixed terrain).
pub fn sim_store(root: &Path, train: usize, test: usize, seconds: f64) -> Store {
    let store = Store::open(root).unwrap();
    for i in 0..train + test {
        let split = if i < train { "train" } else { "test" };
        let f = sim_log(&format!("sim_{i:02}"), 40 + i as u64, seconds, None);
        write_log(&store, &f, split, true);
    }
    store
}

/// Trains a tiny MCRL4OR model `id` (swin-nano, a few steps) on the trainer's synthetic
/// triplets in the same store, to act as the frozen encoder.
pub fn tiny_encoder_model(root: &Path, id: &str) {
    mcrl_trainer::synthetic::make_store(root, 2, 0, 32).unwrap();
    let mut c = mcrl_trainer::TrainConfig::new(root, id);
    c.device = "cpu".into();
    c.vision = mcrl_trainer::VisionPreset::SwinNano;
    c.batch_size = 16;
    c.epochs = 1;
    c.max_steps = Some(2);
    c.shuffle_buffer = 16;
    c.loader_threads = 1;
    c.progress = false;
    c.embed_after = false;
    mcrl_trainer::train(&c).unwrap();
}
