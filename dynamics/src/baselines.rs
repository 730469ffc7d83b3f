//! The two reference points every report carries (SPEC §8): "hold still" (the vehicle stays at
//! its last history pose) and "constant velocity" (it keeps the velocity of its last 0.1 s of
//! history, in the heading frame, and its orientation). A learned model that does not beat
//! these has learned nothing about the dynamics.

use crate::geometry::{Pose, IDENTITY};
use crate::sample::{SampleInput, FRAME_DT};

/// Relative poses of "hold still": the identity at every step.
pub fn hold_still(input: &SampleInput) -> Vec<Pose> {
    vec![IDENTITY; input.horizon()]
}

/// Relative poses of "constant velocity".
pub fn constant_velocity(input: &SampleInput) -> Vec<Pose> {
    let v = input.velocity();
    (1..=input.horizon())
        .map(|k| {
            let t = k as f64 * FRAME_DT;
            [v[0] * t, v[1] * t, v[2] * t, 0.0, 0.0, 0.0, 1.0]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use mcrl_schemas::channels::{CH_POS, CH_QUAT, N_CHANNELS};

    #[test]
    fn constant_velocity_extrapolates_a_straight_line() {
        let mut history = Vec::new();
        for j in 0..6 {
            let mut f = vec![0f32; N_CHANNELS];
            // Heading +y (yaw 90°), moving 0.1 m per frame = 4 m/s.
            f[CH_POS.start + 1] = 0.1 * j as f32;
            f[CH_QUAT.start + 2] = std::f32::consts::FRAC_1_SQRT_2;
            f[CH_QUAT.start + 3] = std::f32::consts::FRAC_1_SQRT_2;
            history.extend(f);
        }
        let input = SampleInput {
            history,
            future_action: vec![0.0; 8],
        };
        let cv = constant_velocity(&input);
        assert_eq!(cv.len(), 4);
        assert!(
            (cv[3][0] - 0.4).abs() < 1e-5 && cv[3][1].abs() < 1e-5,
            "{:?}",
            cv[3]
        );
        let log = input.anchor().to_log(&cv[3]);
        assert!((log[1] - 0.9).abs() < 1e-5, "{log:?}");
        assert_eq!(hold_still(&input), vec![IDENTITY; 4]);
    }
}
