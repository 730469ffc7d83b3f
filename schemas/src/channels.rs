//! The 27 channels of a synchronised 40 Hz frame (SPEC §2) and the constants of synchronisation
//! and windowing (SPEC §3–4). The order of `CHANNELS` is part of the store's contract.

use std::ops::Range;

/// How a channel is brought from its native rate onto the 400 Hz grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Upsampling {
    /// Hold the last sample (commands are piecewise constant).
    ZeroOrderHold,
    /// Linear interpolation between the two neighbouring samples.
    Linear,
    /// Normalised lerp of a quaternion, flipping sign to stay on one hemisphere.
    Nlerp,
    /// Computed from other channels on the 40 Hz values, never interpolated.
    Derived,
}

/// One column of a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Channel {
    pub name: &'static str,
    pub upsampling: Upsampling,
}

const fn ch(name: &'static str, upsampling: Upsampling) -> Channel {
    Channel { name, upsampling }
}

use Upsampling::{Derived, Linear, Nlerp, ZeroOrderHold};

/// The frame channels in contract order.
pub const CHANNELS: [Channel; N_CHANNELS] = [
    ch("throttle_cmd", ZeroOrderHold),
    ch("steer_cmd", ZeroOrderHold),
    ch("gyro_x", Linear),
    ch("gyro_y", Linear),
    ch("gyro_z", Linear),
    ch("accel_x", Linear),
    ch("accel_y", Linear),
    ch("accel_z", Linear),
    ch("ctrl_throttle", Linear),
    ch("ctrl_brake", Linear),
    ch("brake_on", Derived),
    ch("throttle_on", Derived),
    ch("shock_fl", Linear),
    ch("shock_fr", Linear),
    ch("shock_rl", Linear),
    ch("shock_rr", Linear),
    ch("pos_x", Linear),
    ch("pos_y", Linear),
    ch("pos_z", Linear),
    ch("quat_x", Nlerp),
    ch("quat_y", Nlerp),
    ch("quat_z", Nlerp),
    ch("quat_w", Nlerp),
    ch("rpm_fl", Linear),
    ch("rpm_fr", Linear),
    ch("rpm_rl", Linear),
    ch("rpm_rr", Linear),
];

pub const N_CHANNELS: usize = 27;
/// Channels 0–1: the control action.
pub const ACTION_CHANNELS: Range<usize> = 0..2;
/// Channels 2–26: the locomotion state.
pub const STATE_CHANNELS: Range<usize> = 2..27;
pub const N_ACTION: usize = 2;
pub const N_STATE: usize = 25;

pub const CH_THROTTLE_CMD: usize = 0;
pub const CH_STEER_CMD: usize = 1;
pub const CH_ACCEL_Z: usize = 7;
pub const CH_CTRL_THROTTLE: usize = 8;
pub const CH_CTRL_BRAKE: usize = 9;
pub const CH_BRAKE_ON: usize = 10;
pub const CH_THROTTLE_ON: usize = 11;
pub const CH_POS: Range<usize> = 16..19;
pub const CH_QUAT: Range<usize> = 19..23;
pub const CH_RPM: Range<usize> = 23..27;
/// `brake_on` / `throttle_on` are set where the 40 Hz control value exceeds this.
pub const ON_THRESHOLD: f32 = 50.0;

/// The 400 Hz grid step in nanoseconds.
pub const GRID_STEP_NS: i64 = 2_500_000;
/// Grid samples averaged into one 40 Hz frame.
pub const GRID_PER_FRAME: usize = 10;
/// The 40 Hz frame step in nanoseconds.
pub const FRAME_STEP_NS: i64 = GRID_STEP_NS * GRID_PER_FRAME as i64;
/// Default: interpolation never bridges samples further apart than this.
pub const DEFAULT_MAX_GAP_S: f64 = 0.2;
/// A triplet window: 240 frames = 6 s.
pub const WINDOW_FRAMES: usize = 240;
/// Default stride between windows: 80 frames = 2 s.
pub const DEFAULT_STRIDE_FRAMES: usize = 80;
/// Stored observation size (the reference's Swin-T input, lower half of the image).
pub const IMAGE_WIDTH: u32 = 448;
pub const IMAGE_HEIGHT: u32 = 112;
/// Dimension of every stored embedding.
pub const EMBED_DIM: usize = 128;

/// Index of a channel by its contract name.
pub fn channel_index(name: &str) -> Option<usize> {
    CHANNELS.iter().position(|c| c.name == name)
}

pub fn channel_names() -> impl Iterator<Item = &'static str> {
    CHANNELS.iter().map(|c| c.name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn order_matches_the_contract() {
        assert_eq!(CHANNELS[0].name, "throttle_cmd");
        assert_eq!(CHANNELS[CH_ACCEL_Z].name, "accel_z");
        assert_eq!(CHANNELS[CH_BRAKE_ON].name, "brake_on");
        assert_eq!(CHANNELS[CH_POS.start].name, "pos_x");
        assert_eq!(CHANNELS[CH_QUAT.end - 1].name, "quat_w");
        assert_eq!(CHANNELS[26].name, "rpm_rr");
        assert_eq!(STATE_CHANNELS.len(), N_STATE);
        assert_eq!(ACTION_CHANNELS.len(), N_ACTION);
        let mut names: Vec<_> = channel_names().collect();
        names.dedup();
        assert_eq!(names.len(), N_CHANNELS);
    }
}
