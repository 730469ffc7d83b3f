//! The kinematic bicycle model (KBM), TartanDrive's mathematical baseline (SPEC §8), and its
//! fit to the train logs.
//!
//! State (x, y, ψ, v) in the anchor's heading frame (the sample starts at x = y = ψ = 0 and
//! v = the forward speed of its last 0.1 s of history); action (throttle u, steer s):
//!
//! ```text
//! ẋ = v cos ψ      ẏ = v sin ψ      ψ̇ = v tan δ / L,  δ = clamp(K_s · s, −δ_max, δ_max)
//! v̇ = k_u · u − k_v · v − k_0      (v is kept ≥ 0)
//! ```
//!
//! integrated with RK4 at `dt` (a whole fraction of the 25 ms frame; the action is held over a
//! frame). Height, roll and pitch are held at the anchor's; the orientation turns about the
//! vertical by ψ.
//!
//! **Fitting** (least squares on every frame of the train logs whose neighbours ±2 frames
//! are valid): the speed `v_j` is the central difference of the position along the heading,
//! `a_j` the central difference of `v`, the yaw rate `r_j` that of the heading.
//! - Longitudinal: ordinary least squares of `a_j = k_u u_j − k_v v_j − k_0` over frames with
//!   `v_j > 0.5 m/s` (a stopped vehicle says nothing about drag).
//! - Lateral: over frames with `v_j > 1 m/s`, `r_j = (1/L) · v_j tan(clamp(K_s s_j, ±δ_max))`.
//!   For fixed (K_s, δ_max) the best 1/L is closed-form (`Σ r g / Σ g²` with `g = v tan δ`);
//!   (K_s, δ_max) are found by a grid search in 0.2–1.2 rad (steps of 0.05, then 0.005 around
//!   the best) minimising the squared yaw-rate error. For small angles only K_s / L matters,
//!   so K_s and L are weakly separable: the pair is what the data fits, not a measurement of
//!   the wheelbase (hence the bounded range).

use serde::{Deserialize, Serialize};

use mcrl_schemas::channels::{CH_STEER_CMD, CH_THROTTLE_CMD};
use mcrl_store::LogFrames;

use crate::error::DynError;
use crate::geometry::{frame_pose, qconj, qmul, qz, wrap, yaw_of, Pose};
use crate::sample::{contiguous, SampleInput, FRAME_DT};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct KbmParams {
    /// L (m).
    pub wheelbase_m: f64,
    /// K_s: road-wheel angle (rad) per unit steer command.
    pub steer_gain_rad: f64,
    /// δ_max (rad).
    pub steer_limit_rad: f64,
    /// k_u: acceleration (m/s²) at full throttle.
    pub accel_per_throttle: f64,
    /// k_v: speed-proportional deceleration (1/s).
    pub drag_per_speed: f64,
    /// k_0: constant resistance (m/s²) while moving.
    pub resistance: f64,
}

/// What the fit found and how well it explains the train frames.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KbmFit {
    pub params: KbmParams,
    pub frames_longitudinal: usize,
    pub frames_lateral: usize,
    /// R² of the acceleration and yaw-rate fits.
    pub r2_longitudinal: f64,
    pub r2_lateral: f64,
}

impl KbmParams {
    fn deriv(&self, s: [f64; 4], u: f64, steer: f64) -> [f64; 4] {
        let [_, _, psi, v] = s;
        let delta =
            (self.steer_gain_rad * steer).clamp(-self.steer_limit_rad, self.steer_limit_rad);
        let mut a = self.accel_per_throttle * u - self.drag_per_speed * v - self.resistance;
        if v <= 0.0 && a < 0.0 {
            a = 0.0;
        }
        [
            v * psi.cos(),
            v * psi.sin(),
            v * delta.tan() / self.wheelbase_m,
            a,
        ]
    }

    /// One RK4 step of `dt` seconds with the action held.
    pub fn step(&self, s: [f64; 4], u: f64, steer: f64, dt: f64) -> [f64; 4] {
        let add = |a: [f64; 4], b: [f64; 4], h: f64| {
            [
                a[0] + h * b[0],
                a[1] + h * b[1],
                a[2] + h * b[2],
                a[3] + h * b[3],
            ]
        };
        let k1 = self.deriv(s, u, steer);
        let k2 = self.deriv(add(s, k1, dt / 2.0), u, steer);
        let k3 = self.deriv(add(s, k2, dt / 2.0), u, steer);
        let k4 = self.deriv(add(s, k3, dt), u, steer);
        let mut n = [0.0; 4];
        for i in 0..4 {
            n[i] = s[i] + dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
        n[3] = n[3].max(0.0);
        n
    }

    /// Substeps of `dt` per 25 ms frame (`dt` must divide the frame).
    pub fn substeps(dt: f64) -> Result<usize, DynError> {
        let n = FRAME_DT / dt;
        if dt.is_nan()
            || dt <= 0.0
            || !n.is_finite()
            || n < 1.0 - 1e-9
            || (n - n.round()).abs() > 1e-6
        {
            return Err(DynError::Config(format!(
                "--dt {dt} must be a whole fraction of the 40 Hz frame ({FRAME_DT} s, e.g. 0.025, 0.0125, 0.005)"
            )));
        }
        Ok(n.round() as usize)
    }

    /// Predicted poses relative to the sample's anchor (see [`crate::geometry`]).
    pub fn rollout(&self, input: &SampleInput, dt: f64) -> Result<Vec<Pose>, DynError> {
        let sub = Self::substeps(dt)?;
        let h = dt;
        let v0 = input.velocity()[0].max(0.0);
        let q0 = input.anchor().q;
        let mut s = [0.0, 0.0, 0.0, v0];
        let mut out = Vec::with_capacity(input.horizon());
        for k in 0..input.horizon() {
            let [u, steer] = input.action(k);
            for _ in 0..sub {
                s = self.step(s, u as f64, steer as f64, h);
            }
            // Turning about the world's vertical by ψ: q = qz(ψ) ⊗ q0, relative q0⁻¹ ⊗ q.
            let q = qmul(qconj(q0), qmul(qz(s[2]), q0));
            out.push([s[0], s[1], 0.0, q[0], q[1], q[2], q[3]]);
        }
        Ok(out)
    }
}

/// Solves the normal equations of a small least-squares problem (Gaussian elimination with
/// partial pivoting). `None` when they are singular.
fn lstsq<const N: usize>(rows: &[([f64; N], f64)]) -> Option<[f64; N]> {
    let mut a = [[0.0; N]; N];
    let mut b = [0.0; N];
    for (x, y) in rows {
        for i in 0..N {
            b[i] += x[i] * y;
            for j in 0..N {
                a[i][j] += x[i] * x[j];
            }
        }
    }
    for col in 0..N {
        let piv = (col..N).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[piv][col].abs() < 1e-12 {
            return None;
        }
        a.swap(col, piv);
        b.swap(col, piv);
        let (pivot, pb) = (a[col], b[col]);
        for (r, (row, br)) in a.iter_mut().zip(b.iter_mut()).enumerate() {
            if r != col {
                let f = row[col] / pivot[col];
                for (x, p) in row.iter_mut().zip(pivot) {
                    *x -= f * p;
                }
                *br -= f * pb;
            }
        }
    }
    let mut x = [0.0; N];
    for i in 0..N {
        x[i] = b[i] / a[i][i];
    }
    Some(x)
}

/// Per-frame kinematics of a log: (speed along the heading, yaw) with central differences.
struct Kinematics {
    v: Vec<f64>,
    yaw_rate: Vec<f64>,
    ok: Vec<bool>,
}

fn kinematics(f: &LogFrames) -> Kinematics {
    let n = f.len();
    let mut k = Kinematics {
        v: vec![0.0; n],
        yaw_rate: vec![0.0; n],
        ok: vec![false; n],
    };
    for j in 1..n.saturating_sub(1) {
        if !contiguous(f, j - 1, j + 2) {
            continue;
        }
        let (a, c, b) = (
            frame_pose(f.frame(j - 1)),
            frame_pose(f.frame(j)),
            frame_pose(f.frame(j + 1)),
        );
        let psi = yaw_of([c[3], c[4], c[5], c[6]]);
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        k.v[j] = (dx * psi.cos() + dy * psi.sin()) / (2.0 * FRAME_DT);
        let (ya, yb) = (
            yaw_of([a[3], a[4], a[5], a[6]]),
            yaw_of([b[3], b[4], b[5], b[6]]),
        );
        k.yaw_rate[j] = wrap(yb - ya) / (2.0 * FRAME_DT);
        k.ok[j] = true;
    }
    k
}

fn r2(sse: f64, ys: impl Iterator<Item = f64> + Clone) -> f64 {
    let n = ys.clone().count() as f64;
    let mean = ys.clone().sum::<f64>() / n.max(1.0);
    let sst: f64 = ys.map(|y| (y - mean).powi(2)).sum();
    if sst > 0.0 {
        1.0 - sse / sst
    } else {
        0.0
    }
}

/// A longitudinal fit row: `([throttle, −v, −1], dv/dt)`.
type LongRow = ([f64; 3], f64);
/// A lateral fit row: `(v, steer, yaw rate)`.
type LatRow = (f64, f64, f64);

/// Longitudinal rows of the moving frames (v > 0.5 m/s) and lateral rows of the frames above
/// 1 m/s, from every log.
fn fit_rows(logs: &[LogFrames]) -> (Vec<LongRow>, Vec<LatRow>) {
    let mut long: Vec<LongRow> = Vec::new();
    let mut lat: Vec<LatRow> = Vec::new();
    for f in logs {
        let k = kinematics(f);
        for j in 1..f.len().saturating_sub(1) {
            if !k.ok[j] {
                continue;
            }
            let fr = f.frame(j);
            let (u, s) = (fr[CH_THROTTLE_CMD] as f64, fr[CH_STEER_CMD] as f64);
            let v = k.v[j];
            if k.ok[j - 1] && k.ok[j + 1] && v > 0.5 {
                let a = (k.v[j + 1] - k.v[j - 1]) / (2.0 * FRAME_DT);
                long.push(([u, -v, -1.0], a));
            }
            if v > 1.0 {
                lat.push((v, s, k.yaw_rate[j]));
            }
        }
    }
    (long, lat)
}

/// The lateral fit's squared error and closed-form `1/L` at steering gain `ks` and limit `lim`.
fn lateral_sse(lat: &[LatRow], ks: f64, lim: f64) -> (f64, f64) {
    let (mut rg, mut gg, mut rr) = (0.0, 0.0, 0.0);
    for &(v, s, r) in lat {
        let g = v * (ks * s).clamp(-lim, lim).tan();
        rg += r * g;
        gg += g * g;
        rr += r * r;
    }
    if gg <= 0.0 {
        return (f64::INFINITY, 0.0);
    }
    let c = rg / gg;
    (rr - c * rg, c)
}

/// The lateral fit: `(sse, K_s, δ_max, 1/L)` of the best (K_s, δ_max) on a coarse grid (0.05
/// rad) and then a fine one (0.005 rad) around it.
fn fit_lateral(lat: &[LatRow]) -> (f64, f64, f64, f64) {
    // Only K_s / L is identifiable at small angles, so K_s and δ_max are kept in a plausible
    // range (0.2–1.2 rad, 11–69°) instead of letting the grid wander to a 3 cm wheelbase.
    let (lo, hi) = (0.2, 1.2);
    let mut best = (f64::INFINITY, 0.5, 0.6, 0.0); // (sse, ks, lim, 1/L)
    let try_point = |ks: f64, lim: f64, best: &mut (f64, f64, f64, f64)| {
        let (sse, c) = lateral_sse(lat, ks, lim);
        if sse < best.0 - 1e-12 {
            *best = (sse, ks, lim, c);
        }
    };
    for i in 0..=20 {
        for j in 0..=20 {
            try_point(lo + 0.05 * i as f64, lo + 0.05 * j as f64, &mut best);
        }
    }
    let (_, ks0, lim0, _) = best;
    for i in -10..=10 {
        let ks = ks0 + 0.005 * i as f64;
        for j in -10..=10 {
            let lim = lim0 + 0.005 * j as f64;
            if (lo..=hi).contains(&ks) && (lo..=hi).contains(&lim) {
                try_point(ks, lim, &mut best);
            }
        }
    }
    best
}

/// Fits the KBM to the frames of `logs` (see the module doc).
pub fn fit(logs: &[LogFrames]) -> Result<KbmFit, DynError> {
    let (long, lat) = fit_rows(logs);
    if long.len() < 10 || lat.len() < 10 {
        return Err(DynError::NoData {
            root: "the train logs".into(),
            reason: format!(
                "too few moving frames to fit the KBM ({} longitudinal, {} lateral; at least 10 of each)",
                long.len(),
                lat.len()
            ),
        });
    }
    let [ku, kv, k0] = lstsq(&long).ok_or_else(|| {
        DynError::Config("the longitudinal KBM fit is singular (throttle never varies?)".into())
    })?;
    let sse_long: f64 = long
        .iter()
        .map(|(x, y)| (ku * x[0] + kv * x[1] + k0 * x[2] - y).powi(2))
        .sum();
    let (sse_lat, ks, lim, inv_l) = fit_lateral(&lat);
    if inv_l.is_nan() || inv_l <= 0.0 {
        return Err(DynError::Config(
            "the lateral KBM fit found no positive wheelbase (does steering turn the vehicle?)"
                .into(),
        ));
    }
    Ok(KbmFit {
        params: KbmParams {
            wheelbase_m: 1.0 / inv_l,
            steer_gain_rad: ks,
            steer_limit_rad: lim,
            accel_per_throttle: ku,
            drag_per_speed: kv,
            resistance: k0,
        },
        frames_longitudinal: long.len(),
        frames_lateral: lat.len(),
        r2_longitudinal: r2(sse_long, long.iter().map(|(_, y)| *y)),
        r2_lateral: r2(sse_lat, lat.iter().map(|(_, _, r)| *r)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::qz;
    use mcrl_schemas::channels::{CH_POS, CH_QUAT, N_CHANNELS};

    pub(crate) fn known() -> KbmParams {
        KbmParams {
            wheelbase_m: 2.0,
            steer_gain_rad: 0.45,
            steer_limit_rad: 0.6,
            accel_per_throttle: 3.0,
            drag_per_speed: 0.2,
            resistance: 0.3,
        }
    }

    fn frame(x: f64, y: f64, yaw: f64, u: f32, s: f32) -> Vec<f32> {
        let mut f = vec![0f32; N_CHANNELS];
        f[CH_THROTTLE_CMD] = u;
        f[CH_STEER_CMD] = s;
        f[CH_POS.start] = x as f32;
        f[CH_POS.start + 1] = y as f32;
        let q = qz(yaw);
        for k in 0..4 {
            f[CH_QUAT.start + k] = q[k] as f32;
        }
        f
    }

    #[test]
    fn known_parameters_drive_a_circle() {
        // Steady state: k_u u = k_v v + k_0 at v = 5 m/s; steer 0.5 → δ = 0.225 rad,
        // radius L / tan δ; the vehicle starts at (R, 0) heading +y (counter-clockwise).
        let p = known();
        let v = 5.0;
        let u = ((p.drag_per_speed * v + p.resistance) / p.accel_per_throttle) as f32;
        let s = 0.5f32;
        let radius = p.wheelbase_m / (p.steer_gain_rad * s as f64).tan();
        let omega = v / radius;
        let h = 8;
        let mut history = Vec::new();
        for j in 0..h {
            let th = omega * FRAME_DT * (j as f64 - (h - 1) as f64);
            history.extend(frame(
                radius * th.cos(),
                radius * th.sin(),
                th + std::f64::consts::FRAC_PI_2,
                u,
                s,
            ));
        }
        let steps = 80;
        let input = SampleInput {
            history,
            future_action: [u, s].repeat(steps),
        };
        let rel = p.rollout(&input, 0.025).unwrap();
        let anchor = input.anchor();
        let mut worst: f64 = 0.0;
        for (k, r) in rel.iter().enumerate() {
            let th = omega * FRAME_DT * (k + 1) as f64;
            let want = [radius * th.cos(), radius * th.sin()];
            let got = anchor.to_log(r);
            worst = worst.max(((got[0] - want[0]).powi(2) + (got[1] - want[1]).powi(2)).sqrt());
            let yaw = yaw_of([got[3], got[4], got[5], got[6]]);
            assert!(wrap(yaw - (th + std::f64::consts::FRAC_PI_2)).abs() < 1e-3);
        }
        // The start speed comes from a 0.1 s chord of the circle (≈ v · (1 − (ωΔ)²/24)).
        assert!(
            worst < 0.01,
            "worst position error {worst} m on a {radius:.2} m circle"
        );
        assert!(KbmParams::substeps(0.01).is_err());
        assert_eq!(KbmParams::substeps(0.005).unwrap(), 5);
    }

    #[test]
    fn the_fit_recovers_known_parameters() {
        // Frames simulated by the KBM itself under varying throttle and steer.
        let p = known();
        let mut frames = Vec::new();
        let mut st = [0.0, 0.0, 0.3, 2.0];
        let n = 4000;
        for j in 0..n {
            let t = j as f64 * FRAME_DT;
            let u = (0.5 + 0.4 * (0.37 * t).sin() * (0.11 * t).cos()) as f32;
            let s = (0.9 * (0.23 * t).sin() + 0.2 * (1.3 * t).sin()) as f32;
            frames.extend(frame(st[0], st[1], st[2], u, s));
            for _ in 0..10 {
                st = p.step(st, u as f64, s as f64, FRAME_DT / 10.0);
            }
        }
        let log = LogFrames {
            log_id: "kbm".into(),
            t_ns: (0..n as i64).map(|j| j * 25_000_000).collect(),
            valid: vec![true; n],
            values: frames,
        };
        let fit = fit(&[log]).unwrap();
        let q = fit.params;
        assert!(
            fit.r2_longitudinal > 0.95 && fit.r2_lateral > 0.95,
            "{fit:?}"
        );
        assert!((q.accel_per_throttle - 3.0).abs() < 0.15, "{q:?}");
        assert!((q.drag_per_speed - 0.2).abs() < 0.05, "{q:?}");
        assert!((q.resistance - 0.3).abs() < 0.1, "{q:?}");
        let ratio = q.steer_gain_rad / q.wheelbase_m;
        assert!((ratio - 0.225).abs() < 0.02, "K_s/L = {ratio} ({q:?})");
    }
}
