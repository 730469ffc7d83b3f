//! What the learned predictors see of a sample, as flat f32 arrays (frame-major), and the
//! normalisation statistics measured on the train split.
//!
//! History features per frame (27): the position relative to the anchor in its heading frame
//! (3), the rotation from the anchor (4), gyro, accelerometer, pedal, brake/throttle flags and
//! shock channels (SPEC §2 channels 2–15), wheel rpm (23–26), and the action (0–1). Absolute
//! positions and orientations are left out on purpose: where the log started says nothing
//! about how the vehicle moves.
//!
//! Targets: the future poses relative to the anchor (7 per step). The networks predict the
//! per-step differences of these (paper §5.1) and accumulate them.

use serde::{Deserialize, Serialize};

use mcrl_schemas::channels::{ACTION_CHANNELS, CH_RPM};

use crate::geometry::{frame_pose, Anchor, Pose, IDENTITY, POSE_LEN};
use crate::sample::SampleInput;

/// Features per history frame.
pub const N_FEAT: usize = 27;
/// Sensor channels copied as they are (gyro … shocks).
const SENSORS: std::ops::Range<usize> = 2..16;

/// The 27 features of every history frame, `h × 27`.
pub fn history_features(input: &SampleInput) -> Vec<f32> {
    let anchor = input.anchor();
    let h = input.history_frames();
    let mut out = Vec::with_capacity(h * N_FEAT);
    for j in 0..h {
        let f = input.frame(j);
        let rel = anchor.to_rel(&frame_pose(f));
        out.extend(rel.iter().map(|v| *v as f32));
        out.extend_from_slice(&f[SENSORS]);
        out.extend_from_slice(&f[CH_RPM]);
        out.extend_from_slice(&f[ACTION_CHANNELS]);
    }
    out
}

/// The true future poses relative to the anchor, `f × 7`.
pub fn relative_targets(anchor: &Anchor, truth: &[Pose]) -> Vec<f32> {
    truth
        .iter()
        .flat_map(|p| anchor.to_rel(p).map(|v| v as f32))
        .collect()
}

/// Mean and standard deviation per column of row-major data; a constant column gets std 1.
fn column_stats(data: &[f32], width: usize) -> (Vec<f32>, Vec<f32>) {
    let rows = (data.len() / width).max(1) as f64;
    let mut sum = vec![0f64; width];
    let mut sq = vec![0f64; width];
    for row in data.chunks_exact(width) {
        for (c, v) in row.iter().enumerate() {
            sum[c] += *v as f64;
            sq[c] += (*v as f64) * (*v as f64);
        }
    }
    let mean: Vec<f64> = sum.iter().map(|s| s / rows).collect();
    let std: Vec<f32> = sq
        .iter()
        .zip(&mean)
        .map(|(q, m)| {
            let var = (q / rows - m * m).max(0.0);
            let s = var.sqrt();
            if s > 1e-6 {
                s as f32
            } else {
                1.0
            }
        })
        .collect();
    (mean.iter().map(|m| *m as f32).collect(), std)
}

/// One scale for the three position components and one for the four quaternion components
/// (the root mean of their variances): errors are weighed the same in every direction, as
/// the metric does, and a nearly constant component (q_w ≈ 1) does not get a tiny scale.
fn grouped(std: &[f32]) -> Vec<f32> {
    let rms = |s: &[f32]| {
        let v = (s.iter().map(|x| (x * x) as f64).sum::<f64>() / s.len() as f64).sqrt() as f32;
        if v > 1e-9 {
            v
        } else {
            1.0
        }
    };
    let (p, q) = (rms(&std[..3]), rms(&std[3..POSE_LEN]));
    vec![p, p, p, q, q, q, q]
}

/// Train-split statistics the networks normalise with (stored in the model's config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normaliser {
    /// Per history feature.
    pub feat_mean: Vec<f32>,
    pub feat_std: Vec<f32>,
    /// Per pose component, of the per-step differences of the relative targets (the std is
    /// one value for position, one for the quaternion; see `grouped`).
    pub delta_mean: Vec<f32>,
    pub delta_std: Vec<f32>,
    /// Of the relative targets themselves, grouped the same way (the loss weights).
    pub target_std: Vec<f32>,
}

impl Normaliser {
    /// `features`: `n × h × 27`; `targets`: `n × f × 7`.
    pub fn fit(features: &[f32], targets: &[f32], horizon: usize) -> Self {
        let (feat_mean, feat_std) = column_stats(features, N_FEAT);
        let mut deltas = Vec::with_capacity(targets.len());
        for traj in targets.chunks_exact(horizon * POSE_LEN) {
            let mut prev: [f32; POSE_LEN] = IDENTITY.map(|v| v as f32);
            for step in traj.chunks_exact(POSE_LEN) {
                for c in 0..POSE_LEN {
                    deltas.push(step[c] - prev[c]);
                    prev[c] = step[c];
                }
            }
        }
        let (delta_mean, delta_std) = column_stats(&deltas, POSE_LEN);
        let (_, target_std) = column_stats(targets, POSE_LEN);
        let (delta_std, target_std) = (grouped(&delta_std), grouped(&target_std));
        Self {
            feat_mean,
            feat_std,
            delta_mean,
            delta_std,
            target_std,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_and_deltas() {
        let (m, s) = column_stats(&[1.0, 5.0, 3.0, 5.0], 2);
        assert_eq!(m, vec![2.0, 5.0]);
        assert_eq!(s, vec![1.0, 1.0]);
        // One trajectory of two steps moving +1 m in x per step.
        let mut t = Vec::new();
        for k in 1..=2 {
            t.extend([k as f32, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        }
        let feats = vec![0.0; N_FEAT * 2];
        let n = Normaliser::fit(&feats, &t, 2);
        assert_eq!(n.delta_mean[0], 1.0);
        assert_eq!(n.delta_mean[6], 0.0);
        assert_eq!(n.feat_std.len(), N_FEAT);
    }
}
