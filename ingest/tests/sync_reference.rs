//! `--sync reference` against the golden fixture of tests/parity/make_golden.py: the authors'
//! synchronisation described in Python (tests/parity/reference_sync.py, itself checked against
//! their `OneBag` on the same streams), applied to ~5 s of synthetic TartanDrive-like streams,
//! and 300 random per-second DTW cases. Every frame must match exactly: the IMU stamp, the
//! aligned sample of every stream (positions relative to the first), the aligned camera stamp.

use std::collections::HashMap;
use std::path::PathBuf;

use mcrl_ingest::dtw_match;
use mcrl_ingest::{Resampler, StreamSpec, SyncMode, SyncParams};
use mcrl_schemas::channels::channel_index;
use mcrl_schemas::Upsampling;

/// A safetensors tensor as raw little-endian values.
enum Values {
    I64(Vec<i64>),
    F32(Vec<f32>),
}

struct Fixture(HashMap<String, (Vec<usize>, Values)>);

impl Fixture {
    fn load() -> Fixture {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../tests/parity/fixtures/sync_reference.safetensors");
        let raw = std::fs::read(&path).unwrap_or_else(|e| {
            panic!(
                "cannot read {} ({e}); run `make parity-fixtures`",
                path.display()
            )
        });
        let n = u64::from_le_bytes(raw[..8].try_into().expect("header length")) as usize;
        let header: serde_json::Value = serde_json::from_slice(&raw[8..8 + n]).expect("header");
        let base = 8 + n;
        let mut out = HashMap::new();
        for (name, info) in header.as_object().expect("object") {
            if name == "__metadata__" {
                continue;
            }
            let shape: Vec<usize> = info["shape"]
                .as_array()
                .expect("shape")
                .iter()
                .map(|x| x.as_u64().unwrap_or(0) as usize)
                .collect();
            let a = info["data_offsets"][0].as_u64().unwrap_or(0) as usize + base;
            let b = info["data_offsets"][1].as_u64().unwrap_or(0) as usize + base;
            let bytes = &raw[a..b];
            let values = match info["dtype"].as_str() {
                Some("I64") => Values::I64(
                    bytes
                        .chunks_exact(8)
                        .map(|c| i64::from_le_bytes(c.try_into().unwrap_or_default()))
                        .collect(),
                ),
                Some("F32") => Values::F32(
                    bytes
                        .chunks_exact(4)
                        .map(|c| f32::from_le_bytes(c.try_into().unwrap_or_default()))
                        .collect(),
                ),
                other => panic!("{name}: unexpected dtype {other:?}"),
            };
            out.insert(name.clone(), (shape, values));
        }
        Fixture(out)
    }

    fn i64(&self, name: &str) -> &[i64] {
        match self.0.get(name) {
            Some((_, Values::I64(v))) => v,
            _ => panic!("fixture has no I64 `{name}`"),
        }
    }

    /// Rows of an (n, c) F32 tensor.
    fn rows(&self, name: &str) -> Vec<Vec<f64>> {
        match self.0.get(name) {
            Some((shape, Values::F32(v))) => {
                let c = shape.get(1).copied().unwrap_or(0);
                (0..shape[0])
                    .map(|i| {
                        v[i * c..(i + 1) * c]
                            .iter()
                            .map(|&x| f64::from(x))
                            .collect()
                    })
                    .collect()
            }
            _ => panic!("fixture has no F32 `{name}`"),
        }
    }
}

#[test]
fn per_second_dtw_matches_the_reference_on_random_cases() {
    let f = Fixture::load();
    let (a, b, want) = (f.i64("dtw.a"), f.i64("dtw.b"), f.i64("dtw.match"));
    let (mut ia, mut ib) = (0, 0);
    let mut unvisited = 0;
    for (&m, &n) in f.i64("dtw.a_len").iter().zip(f.i64("dtw.b_len")) {
        let (m, n) = (m as usize, n as usize);
        let got = dtw_match(&a[ia..ia + m], &b[ib..ib + n]);
        let got: Vec<i64> = got.iter().map(|j| j.map_or(-1, |j| j as i64)).collect();
        assert_eq!(got, want[ia..ia + m], "case at offset {ia}");
        unvisited += got.iter().filter(|&&j| j < 0).count();
        ia += m;
        ib += n;
    }
    assert!(
        unvisited > 0,
        "the cases include the early stop of their backtracking"
    );
}

fn spec(name: &str, channels: &[&str], upsampling: Upsampling, relative: bool) -> StreamSpec {
    StreamSpec {
        name: name.into(),
        channels: channels
            .iter()
            .map(|c| channel_index(c).expect("channel"))
            .collect(),
        upsampling,
        relative,
    }
}

#[test]
fn reference_frames_match_the_reference_code() {
    let f = Fixture::load();
    // Stream name in the fixture → its spec (as build_plans makes them from the topic map).
    let streams = [
        (
            "imu",
            spec(
                "/multisense/imu/imu_data",
                &[
                    "gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z",
                ],
                Upsampling::Linear,
                false,
            ),
        ),
        (
            "cmd",
            spec(
                "/cmd",
                &["throttle_cmd", "steer_cmd"],
                Upsampling::ZeroOrderHold,
                false,
            ),
        ),
        (
            "controls",
            spec(
                "/controls",
                &["ctrl_throttle", "ctrl_brake"],
                Upsampling::Linear,
                false,
            ),
        ),
        (
            "shock",
            spec(
                "/shock_pos",
                &["shock_fl", "shock_fr", "shock_rl", "shock_rr"],
                Upsampling::Linear,
                false,
            ),
        ),
        (
            "odom_pos",
            spec(
                "/odometry/filtered_odom",
                &["pos_x", "pos_y", "pos_z"],
                Upsampling::Linear,
                true,
            ),
        ),
        (
            "odom_quat",
            spec(
                "/odometry/filtered_odom",
                &["quat_x", "quat_y", "quat_z", "quat_w"],
                Upsampling::Nlerp,
                false,
            ),
        ),
        (
            "rpm",
            spec(
                "/wheel_rpm",
                &["rpm_fl", "rpm_fr", "rpm_rl", "rpm_rr"],
                Upsampling::Linear,
                false,
            ),
        ),
    ];
    let params = SyncParams {
        sync: SyncMode::Reference,
        ..SyncParams::default()
    };
    let mut r = Resampler::new(streams.iter().map(|(_, s)| s.clone()).collect(), &params);
    // Every sample and camera stamp in time order, as a log delivers them.
    let mut events: Vec<(i64, usize, usize)> = Vec::new();
    for (k, (name, _)) in streams.iter().enumerate() {
        for (i, &t) in f.i64(&format!("{name}.t")).iter().enumerate() {
            events.push((t, k, i));
        }
    }
    for (i, &t) in f.i64("camera.t").iter().enumerate() {
        events.push((t, usize::MAX, i));
    }
    events.sort();
    let values: Vec<Vec<Vec<f64>>> = streams
        .iter()
        .map(|(n, _)| f.rows(&format!("{n}.v")))
        .collect();
    let mut frames = Vec::new();
    for (t, k, i) in events {
        if k == usize::MAX {
            r.push_camera(t);
        } else {
            r.push(k, t, &values[k][i], &mut frames)
                .expect("a valid sample");
        }
    }
    r.finish(&mut frames);

    let imu_rows = f.i64("rows.imu");
    assert_eq!(frames.len(), imu_rows.len(), "number of frames");
    let imu_t = f.i64("imu.t");
    let camera_t = f.i64("camera.t");
    for (n, frame) in frames.iter().enumerate() {
        let row = imu_rows[n] as usize;
        assert_eq!(frame.t_ns, imu_t[row], "frame {n}: stamp");
        assert_eq!(frame.index, row as u64 / 10, "frame {n}: index");
        assert!(frame.valid, "frame {n}");
        assert_eq!(
            frame.camera_ns,
            Some(camera_t[f.i64("rows.camera")[n] as usize]),
            "frame {n}: camera"
        );
        for (k, (name, s)) in streams.iter().enumerate() {
            let i = if *name == "imu" {
                row
            } else {
                f.i64(&format!("rows.{name}"))[n] as usize
            };
            for (c, &ch) in s.channels.iter().enumerate() {
                let mut want = values[k][i][c];
                if s.relative {
                    want -= values[k][0][c];
                }
                assert_eq!(
                    frame.values[ch], want as f32,
                    "frame {n}: {name} channel {ch}"
                );
            }
        }
        let brake = channel_index("brake_on").expect("brake_on");
        let ctrl = channel_index("ctrl_brake").expect("ctrl_brake");
        assert_eq!(
            frame.values[brake],
            f32::from(u8::from(frame.values[ctrl] > 50.0))
        );
    }
    assert_eq!(
        r.frames_emitted(),
        (frames.len() as u64, frames.len() as u64)
    );
}
