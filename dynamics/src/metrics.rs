//! The metrics of the dynamics task (SPEC §8), computed from poses in the log's frame:
//!
//! - **position RMSE** (m): `sqrt(mean ‖p̂ − p‖²)` over samples (and steps, for the overall
//!   figure): the root mean square of the 3-D position error.
//! - **orientation RMSE**: `sqrt(mean min(‖q̂ − q‖², ‖q̂ + q‖²))` over the quaternion's four
//!   components (unitless; the min makes it blind to the q ≡ −q ambiguity), also given as the
//!   RMS rotation angle in degrees.
//! - **combined RMSE** (the paper's single "RMSE of the predicted x-y-z coordinates and
//!   quaternion", Table 2): the plain RMSE over all seven pose components,
//!   `sqrt(mean over samples, steps and the 7 components of the squared error)`
//!   `= sqrt((‖p̂ − p‖² + ‖q̂ ∓ q‖²) / 7)` averaged. It weighs metres and quaternion units
//!   equally, as an RMSE over the concatenated state does; position dominates it.
//!
//! Per step k the same figures are taken over the samples at that step only.

use serde::{Deserialize, Serialize};

use crate::geometry::{angle_between, quat, quat_err2, Pose, POSE_LEN};
use crate::sample::FRAME_DT;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepMetrics {
    pub step: usize,
    pub t_s: f64,
    pub pos_rmse_m: f64,
    pub orient_rmse: f64,
    pub orient_rmse_deg: f64,
    pub combined_rmse: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub samples: usize,
    pub steps: usize,
    pub pos_rmse_m: f64,
    pub orient_rmse: f64,
    pub orient_rmse_deg: f64,
    pub combined_rmse: f64,
    /// Position RMSE at the last step (the end of the horizon).
    pub final_pos_rmse_m: f64,
    pub per_step: Vec<StepMetrics>,
}

/// Running sums of squared errors per horizon step.
#[derive(Clone, Debug)]
pub struct Accum {
    pos2: Vec<f64>,
    q2: Vec<f64>,
    ang2: Vec<f64>,
    n: Vec<usize>,
}

impl Accum {
    pub fn new(horizon: usize) -> Self {
        Self {
            pos2: vec![0.0; horizon],
            q2: vec![0.0; horizon],
            ang2: vec![0.0; horizon],
            n: vec![0; horizon],
        }
    }

    /// Adds the error of one prediction at 0-based step `k`.
    pub fn add(&mut self, k: usize, pred: &Pose, truth: &Pose) {
        let p: f64 = (0..3).map(|i| (pred[i] - truth[i]).powi(2)).sum();
        self.pos2[k] += p;
        self.q2[k] += quat_err2(quat(pred), quat(truth));
        self.ang2[k] += angle_between(quat(pred), quat(truth)).powi(2);
        self.n[k] += 1;
    }

    pub fn add_trajectory(&mut self, pred: &[Pose], truth: &[Pose]) {
        for (k, (p, t)) in pred.iter().zip(truth).enumerate() {
            self.add(k, p, t);
        }
    }

    pub fn finish(&self) -> Metrics {
        let rms = |sum: f64, n: usize| {
            if n > 0 {
                (sum / n as f64).sqrt()
            } else {
                f64::NAN
            }
        };
        let per_step: Vec<StepMetrics> = (0..self.n.len())
            .map(|k| StepMetrics {
                step: k + 1,
                t_s: (k + 1) as f64 * FRAME_DT,
                pos_rmse_m: rms(self.pos2[k], self.n[k]),
                orient_rmse: rms(self.q2[k], self.n[k]),
                orient_rmse_deg: rms(self.ang2[k], self.n[k]).to_degrees(),
                combined_rmse: rms(self.pos2[k] + self.q2[k], self.n[k] * POSE_LEN),
            })
            .collect();
        let n: usize = self.n.iter().sum();
        let (p, q, a) = (
            self.pos2.iter().sum::<f64>(),
            self.q2.iter().sum::<f64>(),
            self.ang2.iter().sum::<f64>(),
        );
        Metrics {
            samples: self.n.first().copied().unwrap_or(0),
            steps: self.n.len(),
            pos_rmse_m: rms(p, n),
            orient_rmse: rms(q, n),
            orient_rmse_deg: rms(a, n).to_degrees(),
            combined_rmse: rms(p + q, n * POSE_LEN),
            final_pos_rmse_m: per_step.last().map_or(f64::NAN, |s| s.pos_rmse_m),
            per_step,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rmse_by_hand() {
        let mut a = Accum::new(2);
        let t = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        // Step 1: 3 m off; step 2: 4 m off and the quaternion sign flipped (no error).
        a.add(0, &[3.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], &t);
        a.add(1, &[0.0, 4.0, 0.0, 0.0, 0.0, 0.0, -1.0], &t);
        let m = a.finish();
        assert!((m.pos_rmse_m - (12.5f64).sqrt()).abs() < 1e-12);
        assert_eq!(m.orient_rmse, 0.0);
        assert!((m.combined_rmse - (25.0f64 / 14.0).sqrt()).abs() < 1e-12);
        assert_eq!(m.per_step[1].pos_rmse_m, 4.0);
        assert_eq!(m.final_pos_rmse_m, 4.0);
        assert_eq!(m.samples, 1);
    }
}
