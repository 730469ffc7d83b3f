//! The metrics of the dynamics task (SPEC §8), computed from poses in the log's frame:
//!
//! - **position RMSE** (m): `sqrt(mean ‖p̂ − p‖²)` over samples (and steps, for the overall
//!   figure): the root mean square of the 3-D position error.
//! - **orientation RMSE**: `sqrt(mean min(‖q̂ − q‖², ‖q̂ + q‖²))` over the quaternion's four
//!   components (unitless; the min makes it blind to the q ≡ −q ambiguity), also given as the
//!   RMS rotation angle in degrees.
//!
//! and three combined figures over the 7 pose components (x y z in m, qx qy qz qw; quaternions
//! compared up to sign in all three), each under its own name because the paper's Table 2
//! mixes them:
//!
//! - **`rmse_pooled`**: `sqrt(mean over samples, steps and the 7 components of the squared
//!   error)`. It weighs metres and quaternion units equally; position dominates it.
//! - **`rmse_tartandrive`**: TartanDrive's `evaluation/eval_prob_world_model.py`, which gave the
//!   paper's KBM and GRU rows: per sample the squared error of the *final* step summed over the
//!   7 components, `sqrt(mean over samples)` (they draw `--N` random samples; we take every
//!   test sample).
//! - **`rmse_authors`**: the MCRL4OR authors' `exp.py` (`finetune_eval`, averaged in `main.py`):
//!   per batch of [`AUTHORS_BATCH`] samples, `sqrt(mean over the batch, steps and 7
//!   components)`, then the mean over batches (the last, partial batch counts as one). Batches
//!   are consecutive samples in the order they are added (the evaluation adds them sorted by
//!   log and `t0_ns`; their DataLoader shuffles, so their figure also depends on the draw).
//!
//! Per step k the same figures (position, orientation, pooled) are taken over the samples at
//! that step only.

use serde::{Deserialize, Serialize};

use crate::geometry::{angle_between, quat, quat_err2, Pose, POSE_LEN};
use crate::sample::FRAME_DT;

/// The authors' evaluation batch (`--finetune_batch`, default 64, in their `main.py`).
pub const AUTHORS_BATCH: usize = 64;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepMetrics {
    pub step: usize,
    pub t_s: f64,
    pub pos_rmse_m: f64,
    pub orient_rmse: f64,
    pub orient_rmse_deg: f64,
    /// Read as `combined_rmse` from reports written before the three figures had names.
    #[serde(alias = "combined_rmse")]
    pub rmse_pooled: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub samples: usize,
    pub steps: usize,
    pub pos_rmse_m: f64,
    pub orient_rmse: f64,
    pub orient_rmse_deg: f64,
    /// See the module doc; read as `combined_rmse` from older reports.
    #[serde(alias = "combined_rmse")]
    pub rmse_pooled: f64,
    pub rmse_tartandrive: f64,
    pub rmse_authors: f64,
    /// The batches `rmse_authors` averages (of [`AUTHORS_BATCH`] samples, the last partial).
    pub authors_batches: usize,
    /// Position RMSE at the last step (the end of the horizon).
    pub final_pos_rmse_m: f64,
    pub per_step: Vec<StepMetrics>,
}

/// Running sums of squared errors per horizon step, and the batches of `rmse_authors`.
#[derive(Clone, Debug)]
pub struct Accum {
    pos2: Vec<f64>,
    q2: Vec<f64>,
    ang2: Vec<f64>,
    n: Vec<usize>,
    /// Squared error summed over the steps and components of the open batch's samples.
    batch_se: f64,
    /// Squared terms (steps × 7) and samples in the open batch.
    batch_terms: usize,
    batch_samples: usize,
    /// `sqrt(mean)` of every closed batch.
    batch_rmse: Vec<f64>,
}

impl Accum {
    pub fn new(horizon: usize) -> Self {
        Self {
            pos2: vec![0.0; horizon],
            q2: vec![0.0; horizon],
            ang2: vec![0.0; horizon],
            n: vec![0; horizon],
            batch_se: 0.0,
            batch_terms: 0,
            batch_samples: 0,
            batch_rmse: Vec::new(),
        }
    }

    /// Adds the error of one prediction at 0-based step `k`; returns its squared error summed
    /// over the 7 components.
    fn add(&mut self, k: usize, pred: &Pose, truth: &Pose) -> f64 {
        let p: f64 = (0..3).map(|i| (pred[i] - truth[i]).powi(2)).sum();
        let q = quat_err2(quat(pred), quat(truth));
        self.pos2[k] += p;
        self.q2[k] += q;
        self.ang2[k] += angle_between(quat(pred), quat(truth)).powi(2);
        self.n[k] += 1;
        p + q
    }

    /// Adds one sample: its predicted and true poses at steps 1, 2, … (one batch slot of
    /// `rmse_authors`).
    pub fn add_trajectory(&mut self, pred: &[Pose], truth: &[Pose]) {
        let mut se = 0.0;
        let mut terms = 0;
        for (k, (p, t)) in pred.iter().zip(truth).enumerate().take(self.n.len()) {
            se += self.add(k, p, t);
            terms += POSE_LEN;
        }
        self.batch_se += se;
        self.batch_terms += terms;
        self.batch_samples += 1;
        if self.batch_samples == AUTHORS_BATCH {
            self.batch_rmse.push(rms(self.batch_se, self.batch_terms));
            self.batch_se = 0.0;
            self.batch_terms = 0;
            self.batch_samples = 0;
        }
    }

    pub fn finish(&self) -> Metrics {
        let per_step: Vec<StepMetrics> = (0..self.n.len())
            .map(|k| StepMetrics {
                step: k + 1,
                t_s: (k + 1) as f64 * FRAME_DT,
                pos_rmse_m: rms(self.pos2[k], self.n[k]),
                orient_rmse: rms(self.q2[k], self.n[k]),
                orient_rmse_deg: rms(self.ang2[k], self.n[k]).to_degrees(),
                rmse_pooled: rms(self.pos2[k] + self.q2[k], self.n[k] * POSE_LEN),
            })
            .collect();
        let n: usize = self.n.iter().sum();
        let (p, q, a) = (
            self.pos2.iter().sum::<f64>(),
            self.q2.iter().sum::<f64>(),
            self.ang2.iter().sum::<f64>(),
        );
        let last = self.n.len().checked_sub(1);
        let rmse_tartandrive = last.map_or(f64::NAN, |k| rms(self.pos2[k] + self.q2[k], self.n[k]));
        let mut batches = self.batch_rmse.clone();
        if self.batch_samples > 0 {
            batches.push(rms(self.batch_se, self.batch_terms));
        }
        let rmse_authors = if batches.is_empty() {
            f64::NAN
        } else {
            batches.iter().sum::<f64>() / batches.len() as f64
        };
        Metrics {
            samples: self.n.first().copied().unwrap_or(0),
            steps: self.n.len(),
            pos_rmse_m: rms(p, n),
            orient_rmse: rms(q, n),
            orient_rmse_deg: rms(a, n).to_degrees(),
            rmse_pooled: rms(p + q, n * POSE_LEN),
            rmse_tartandrive,
            rmse_authors,
            authors_batches: batches.len(),
            final_pos_rmse_m: per_step.last().map_or(f64::NAN, |s| s.pos_rmse_m),
            per_step,
        }
    }
}

/// `sqrt(sum / n)`, NaN for no terms.
fn rms(sum: f64, n: usize) -> f64 {
    if n > 0 {
        (sum / n as f64).sqrt()
    } else {
        f64::NAN
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const STILL: Pose = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];

    #[test]
    fn rmse_by_hand() {
        let mut a = Accum::new(2);
        let t = [STILL; 2];
        // Step 1: 3 m off; step 2: 4 m off and the quaternion sign flipped (no error).
        a.add_trajectory(
            &[
                [3.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
                [0.0, 4.0, 0.0, 0.0, 0.0, 0.0, -1.0],
            ],
            &t,
        );
        let m = a.finish();
        assert!((m.pos_rmse_m - (12.5f64).sqrt()).abs() < 1e-12);
        assert_eq!(m.orient_rmse, 0.0);
        assert!((m.rmse_pooled - (25.0f64 / 14.0).sqrt()).abs() < 1e-12);
        // TartanDrive: the final step's error summed over the components, 4² = 16.
        assert!((m.rmse_tartandrive - 4.0).abs() < 1e-12);
        // One batch: the same as pooled.
        assert_eq!(m.authors_batches, 1);
        assert!((m.rmse_authors - m.rmse_pooled).abs() < 1e-12);
        assert_eq!(m.per_step[1].pos_rmse_m, 4.0);
        assert_eq!(m.final_pos_rmse_m, 4.0);
        assert_eq!(m.samples, 1);
    }

    /// 130 one-step samples: sample i is off by e_i in x, so the three figures have closed
    /// forms; the batches are 64 + 64 + 2 samples.
    #[test]
    fn the_three_figures_differ_as_their_definitions_say() {
        let e = |i: usize| 0.01 * (i % 7) as f64 + if i >= 128 { 5.0 } else { 0.0 };
        let mut a = Accum::new(1);
        let n = 130;
        for i in 0..n {
            let mut p = STILL;
            p[0] = e(i);
            // A small orientation error, its sign flipped on odd samples.
            let s = if i % 2 == 1 { -1.0 } else { 1.0 };
            let (sn, cs) = (0.01f64.sin(), 0.01f64.cos());
            p[3..].copy_from_slice(&[s * sn, 0.0, 0.0, s * cs]);
            a.add_trajectory(&[p], &[STILL]);
        }
        let m = a.finish();
        let q2 = 0.01f64.sin().powi(2) + (1.0 - 0.01f64.cos()).powi(2);
        let se = |i: usize| e(i).powi(2) + q2;
        let pooled = ((0..n).map(se).sum::<f64>() / (7 * n) as f64).sqrt();
        let td = ((0..n).map(se).sum::<f64>() / n as f64).sqrt();
        let batch = |r: std::ops::Range<usize>| {
            let k = r.len();
            (r.map(se).sum::<f64>() / (7 * k) as f64).sqrt()
        };
        let authors = (batch(0..64) + batch(64..128) + batch(128..130)) / 3.0;
        assert_eq!(m.authors_batches, 3);
        assert!((m.rmse_pooled - pooled).abs() < 1e-12, "{m:?}");
        assert!((m.rmse_tartandrive - td).abs() < 1e-12);
        assert!((m.rmse_authors - authors).abs() < 1e-12);
        // The two outliers weigh one batch in three for the authors, 2 samples in 130 pooled.
        assert!(m.rmse_authors > 2.0 * m.rmse_pooled);
        assert!((m.rmse_tartandrive / m.rmse_pooled - 7f64.sqrt()).abs() < 1e-9);
    }
}
