//! Poses of a 40 Hz frame and the anchor frame predictions are made in. A sample's *anchor* is
//! its last history frame: positions are expressed relative to the anchor's position and
//! rotated by minus its yaw (so a model sees the same motion whatever the heading), and
//! orientations as the rotation from the anchor's orientation (`q0⁻¹ ⊗ q`). Both maps are
//! isometries (a rotation of R³, a left multiplication by a unit quaternion on R⁴), so an error
//! measured on relative poses equals the error on the poses in the log's frame.
//!
//! Quaternions are (x, y, z, w), Hamilton product, like the `quat_*` channels.

use mcrl_schemas::channels::{CH_POS, CH_QUAT};

pub type Quat = [f64; 4];
/// x y z qx qy qz qw.
pub type Pose = [f64; 7];
/// Components of a pose.
pub const POSE_LEN: usize = 7;

/// The identity relative pose.
pub const IDENTITY: Pose = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];

pub fn qmul(a: Quat, b: Quat) -> Quat {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

pub fn qconj(q: Quat) -> Quat {
    [-q[0], -q[1], -q[2], q[3]]
}

/// `q / |q|`; a zero quaternion becomes the identity.
pub fn qnormalise(q: Quat) -> Quat {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if n < 1e-12 || !n.is_finite() {
        return [0.0, 0.0, 0.0, 1.0];
    }
    [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
}

/// Heading (rotation about z) of an orientation, in (−π, π].
pub fn yaw_of(q: Quat) -> f64 {
    let [x, y, z, w] = q;
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

/// A rotation by `angle` about z.
pub fn qz(angle: f64) -> Quat {
    let (s, c) = (angle / 2.0).sin_cos();
    [0.0, 0.0, s, c]
}

/// `angle` wrapped into (−π, π].
pub fn wrap(angle: f64) -> f64 {
    let a = angle.rem_euclid(2.0 * std::f64::consts::PI);
    if a > std::f64::consts::PI {
        a - 2.0 * std::f64::consts::PI
    } else {
        a
    }
}

/// Squared distance between two quaternions, invariant to the sign ambiguity (q ≡ −q):
/// `min(|a − b|², |a + b|²)`.
pub fn quat_err2(a: Quat, b: Quat) -> f64 {
    let (mut d, mut s) = (0.0, 0.0);
    for k in 0..4 {
        d += (a[k] - b[k]).powi(2);
        s += (a[k] + b[k]).powi(2);
    }
    d.min(s)
}

/// The rotation angle (rad) between two orientations.
pub fn angle_between(a: Quat, b: Quat) -> f64 {
    let dot: f64 = (0..4).map(|k| a[k] * b[k]).sum::<f64>().abs().min(1.0);
    2.0 * dot.acos()
}

/// Position and orientation channels of a frame (SPEC §2 order).
pub fn frame_pose(frame: &[f32]) -> Pose {
    let p = &frame[CH_POS];
    let q = qnormalise([
        frame[CH_QUAT.start] as f64,
        frame[CH_QUAT.start + 1] as f64,
        frame[CH_QUAT.start + 2] as f64,
        frame[CH_QUAT.start + 3] as f64,
    ]);
    [
        p[0] as f64,
        p[1] as f64,
        p[2] as f64,
        q[0],
        q[1],
        q[2],
        q[3],
    ]
}

pub fn quat(p: &Pose) -> Quat {
    [p[3], p[4], p[5], p[6]]
}

/// The frame a sample's predictions are made in (its last history pose).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Anchor {
    pub pos: [f64; 3],
    pub q: Quat,
    pub yaw: f64,
}

impl Anchor {
    pub fn new(pose: Pose) -> Self {
        let q = quat(&pose);
        Self {
            pos: [pose[0], pose[1], pose[2]],
            q,
            yaw: yaw_of(q),
        }
    }

    /// A world vector in the anchor's heading frame.
    pub fn vec_to_rel(&self, v: [f64; 3]) -> [f64; 3] {
        let (s, c) = self.yaw.sin_cos();
        [c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]]
    }

    /// A vector of the anchor's heading frame in world axes.
    pub fn vec_to_log(&self, v: [f64; 3]) -> [f64; 3] {
        let (s, c) = self.yaw.sin_cos();
        [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]
    }

    /// A pose of the log as a pose relative to the anchor.
    pub fn to_rel(&self, pose: &Pose) -> Pose {
        let d = self.vec_to_rel([
            pose[0] - self.pos[0],
            pose[1] - self.pos[1],
            pose[2] - self.pos[2],
        ]);
        let q = qmul(qconj(self.q), quat(pose));
        [d[0], d[1], d[2], q[0], q[1], q[2], q[3]]
    }

    /// A relative pose back in the log's frame (its quaternion normalised).
    pub fn to_log(&self, rel: &Pose) -> Pose {
        let d = self.vec_to_log([rel[0], rel[1], rel[2]]);
        let q = qnormalise(qmul(self.q, qnormalise(quat(rel))));
        [
            self.pos[0] + d[0],
            self.pos[1] + d[1],
            self.pos[2] + d[2],
            q[0],
            q[1],
            q[2],
            q[3],
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < tol)
    }

    #[test]
    fn anchor_round_trips_and_preserves_errors() {
        let q0 = qnormalise(qmul(qz(2.1), [0.05, -0.03, 0.0, 1.0]));
        let a = Anchor::new([10.0, -4.0, 1.5, q0[0], q0[1], q0[2], q0[3]]);
        assert!((a.yaw - 2.1).abs() < 0.01);
        let q1 = qnormalise(qmul(qz(2.4), [0.02, 0.01, 0.0, 1.0]));
        let p = [12.0, -3.0, 1.6, q1[0], q1[1], q1[2], q1[3]];
        let rel = a.to_rel(&p);
        assert!(close(&a.to_log(&rel), &p, 1e-9));
        // Moving forward along the heading is +x in the anchor frame.
        let (c, s) = (a.yaw.cos(), a.yaw.sin());
        let ahead = [10.0 + c, -4.0 + s, 1.5, q0[0], q0[1], q0[2], q0[3]];
        assert!(close(
            &a.to_rel(&ahead),
            &[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
            1e-9
        ));
        // Errors are the same in both frames.
        let other = [12.3, -2.8, 1.4, q0[0], q0[1], q0[2], q0[3]];
        let (r1, r2) = (a.to_rel(&p), a.to_rel(&other));
        let d_log: f64 = (0..3).map(|k| (p[k] - other[k]).powi(2)).sum();
        let d_rel: f64 = (0..3).map(|k| (r1[k] - r2[k]).powi(2)).sum();
        assert!((d_log - d_rel).abs() < 1e-9);
        let e_log = quat_err2(quat(&p), quat(&other));
        let e_rel = quat_err2(quat(&r1), quat(&r2));
        assert!((e_log - e_rel).abs() < 1e-12);
    }

    #[test]
    fn quaternion_helpers() {
        let q = qz(0.5);
        assert!((yaw_of(q) - 0.5).abs() < 1e-12);
        assert!((angle_between(q, qz(0.2)) - 0.3).abs() < 1e-9);
        let neg = [-q[0], -q[1], -q[2], -q[3]];
        assert!(quat_err2(q, neg) < 1e-15);
        assert!((wrap(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-9);
        assert!((wrap(-0.5 - 2.0 * std::f64::consts::PI) + 0.5).abs() < 1e-9);
        assert!(close(&qmul(q, qconj(q)), &[0.0, 0.0, 0.0, 1.0], 1e-12));
    }
}
