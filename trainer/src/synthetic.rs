//! Synthetic triplet shards for tests, benches and demos (not real driving data): each
//! triplet is on one of two terrains, whose colour the 448×112 JPEG shows and which sets the
//! amplitude of a 10 Hz vibration in the state; the action is a pair of random low-frequency
//! sinusoids that the state mixes linearly (one mixing for the whole store). So (image, action)
//! determines the state: a working model retrieves each triplet's own state, a "mask a" model
//! only its terrain, an untrained one nothing.

use std::f32::consts::PI;
use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{
    ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Int32Array, Int64Array, RecordBatch,
    StringArray,
};
use arrow::datatypes::{DataType, Field};
use parquet::arrow::ArrowWriter;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use mcrl_schemas::channels::{N_ACTION, N_STATE, WINDOW_FRAMES};
use mcrl_schemas::tables::{triplets_schema, SUMMARY_COLUMNS};

use crate::error::TrainError;

fn synth_err(e: impl std::fmt::Display) -> TrainError {
    TrainError::Input(format!("cannot write synthetic triplets ({e})"))
}

/// A FixedSizeList<Float32, len> column of row-major values.
pub fn f32_list(values: Vec<f32>, len: i32) -> FixedSizeListArray {
    FixedSizeListArray::new(
        Arc::new(Field::new("item", DataType::Float32, false)),
        len,
        Arc::new(Float32Array::from(values)),
        None,
    )
}

fn jpeg(rgb: [f32; 3], rng: &mut ChaCha8Rng) -> Result<Vec<u8>, TrainError> {
    let (w, h) = (448u32, 112u32);
    let mut px = Vec::with_capacity((w * h * 3) as usize);
    for _ in 0..w * h {
        for c in rgb {
            let v = c * 255.0 + rng.gen_range(-4.0..4.0);
            px.push(v.clamp(0.0, 255.0) as u8);
        }
    }
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 85)
        .encode(&px, w, h, image::ExtendedColorType::Rgb8)
        .map_err(synth_err)?;
    Ok(out)
}

/// Writes the triplets of `log` in `split` (one shard, small row groups) with `n` triplets; `nan_state`
/// puts a NaN in every state (to test the NaN guard).
pub fn write_log(
    root: &Path,
    split: &str,
    log: &str,
    n: usize,
    seed: u64,
    nan_state: bool,
) -> Result<(), TrainError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // A mixing shared by every log (same seed): state_k = W_k · action + amp(colour)_k · vib.
    let mut mix = ChaCha8Rng::seed_from_u64(12345);
    let w: Vec<[f32; 2]> = (0..N_STATE)
        .map(|_| [mix.gen_range(-0.5..0.5), mix.gen_range(-0.5..0.5)])
        .collect();
    let vib_w: Vec<f32> = (0..N_STATE).map(|_| mix.gen_range(0.5..1.0)).collect();
    let t = WINDOW_FRAMES;
    let (mut ids, mut logs, mut widx, mut start, mut images) =
        (vec![], vec![], vec![], vec![], vec![]);
    let (mut states, mut actions) = (Vec::new(), Vec::new());
    for i in 0..n {
        // Two terrains: smooth (greenish, weak vibration) and rough (brown, strong vibration).
        let rough = rng.gen_bool(0.5);
        let base = if rough {
            [0.55, 0.38, 0.22]
        } else {
            [0.30, 0.62, 0.25]
        };
        let rgb = base.map(|c: f32| c + rng.gen_range(-0.04..0.04));
        let amp = if rough { 0.6 } else { 0.1 };
        images.push(jpeg(rgb, &mut rng)?);
        let f = [rng.gen_range(0.2..1.5f32), rng.gen_range(0.2..1.5f32)];
        let ph = [rng.gen_range(0.0..2.0 * PI), rng.gen_range(0.0..2.0 * PI)];
        let vib_ph = rng.gen_range(0.0..2.0 * PI);
        let mut a = vec![0f32; t * N_ACTION];
        let mut s = vec![0f32; t * N_STATE];
        for j in 0..t {
            let tt = j as f32 / 40.0;
            let a0 = 0.8 * (2.0 * PI * f[0] * tt + ph[0]).sin();
            let a1 = 0.8 * (2.0 * PI * f[1] * tt + ph[1]).sin();
            a[j * 2] = a0;
            a[j * 2 + 1] = a1;
            let vib = (2.0 * PI * 10.0 * tt + vib_ph).sin();
            for k in 0..N_STATE {
                let noise: f32 = rng.gen_range(-0.02..0.02);
                let mut v = w[k][0] * a0 + w[k][1] * a1 + amp * vib_w[k] * vib + noise;
                if nan_state && j == 100 {
                    v = f32::NAN;
                }
                s[j * N_STATE + k] = v;
            }
        }
        states.extend(s);
        actions.extend(a);
        ids.push(format!("{log}:{}", i * 80));
        logs.push(log.to_string());
        widx.push(i as i32);
        start.push((i * 80) as i64);
    }
    let t0: Vec<i64> = start.iter().map(|s| s * 25_000_000).collect();
    let mut cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(ids)),
        Arc::new(StringArray::from(logs)),
        Arc::new(Int32Array::from(widx)),
        Arc::new(Int64Array::from(start)),
        Arc::new(Int64Array::from(t0.clone())),
        Arc::new(Int64Array::from(
            t0.iter().map(|t| t + 6_000_000_000).collect::<Vec<_>>(),
        )),
        Arc::new(Int64Array::from(t0)),
        Arc::new(BinaryArray::from_iter_values(images.iter())),
        Arc::new(Int32Array::from(vec![448; n])),
        Arc::new(Int32Array::from(vec![112; n])),
        Arc::new(f32_list(states, (t * N_STATE) as i32)),
        Arc::new(f32_list(actions, (t * N_ACTION) as i32)),
    ];
    for _ in SUMMARY_COLUMNS {
        cols.push(Arc::new(Float32Array::from(vec![0f32; n])));
    }
    let batch = RecordBatch::try_new(triplets_schema(), cols).map_err(synth_err)?;
    let dir = mcrl_store::Store::at(root).triplets_dir(split, log);
    std::fs::create_dir_all(&dir).map_err(TrainError::io("create", &dir))?;
    let path = dir.join(mcrl_store::part_file_name(0));
    let file = File::create(&path).map_err(TrainError::io("create", &path))?;
    let props = parquet::file::properties::WriterProperties::builder()
        .set_max_row_group_row_count(Some(16))
        .build();
    let mut w = ArrowWriter::try_new(file, triplets_schema(), Some(props)).map_err(synth_err)?;
    w.write(&batch).map_err(synth_err)?;
    w.close().map_err(synth_err)?;
    Ok(())
}

/// `train_logs` + `test_logs` logs of `per_log` triplets each (log ids like TartanDrive's).
pub fn make_store(
    root: &Path,
    train_logs: usize,
    test_logs: usize,
    per_log: usize,
) -> Result<(), TrainError> {
    for l in 0..train_logs {
        let log = format!("20210910_{l:02}");
        write_log(root, "train", &log, per_log, 100 + l as u64, false)?;
    }
    for l in 0..test_logs {
        let log = format!("20211010_{l:02}");
        write_log(root, "test", &log, per_log, 900 + l as u64, false)?;
    }
    Ok(())
}
