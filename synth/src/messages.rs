//! Message encoders for the seven TartanDrive topics, written once against [`Wire`] so the same
//! code produces ROS 1 and CDR bytes. Field order follows the definitions in [`crate::msgdefs`].

use crate::sim::Sample;
use crate::wire::{Stamp, Wire};

/// Covariance diagonal helper for a 3×3 row-major matrix.
fn diag3(v: f64) -> [f64; 9] {
    [v, 0.0, 0.0, 0.0, v, 0.0, 0.0, 0.0, v]
}

/// Covariance diagonal helper for a 6×6 row-major matrix.
fn diag6(lin: f64, ang: f64) -> [f64; 36] {
    let mut m = [0.0; 36];
    for i in 0..6 {
        m[i * 7] = if i < 3 { lin } else { ang };
    }
    m
}

/// sensor_msgs/Imu. The Multisense IMU has no orientation estimate: covariance[0] = −1.
pub fn imu<W: Wire>(w: &mut W, seq: u32, stamp: Stamp, s: &Sample) {
    w.header(seq, stamp, "multisense/imu");
    w.f64_array(&[0.0, 0.0, 0.0, 1.0]);
    let mut oc = [0.0; 9];
    oc[0] = -1.0;
    w.f64_array(&oc);
    w.f64_array(&s.gyro);
    w.f64_array(&diag3(1e-5));
    w.f64_array(&s.accel);
    w.f64_array(&diag3(1e-3));
}

/// nav_msgs/Odometry in `odom`, twist in `base_link`.
pub fn odometry<W: Wire>(w: &mut W, seq: u32, stamp: Stamp, s: &Sample) {
    w.header(seq, stamp, "odom");
    w.string("base_link");
    w.f64_array(&s.pos);
    w.f64_array(&s.quat);
    w.f64_array(&diag6(0.01, 0.001));
    w.f64_array(&s.lin_vel);
    w.f64_array(&s.ang_vel);
    w.f64_array(&diag6(0.01, 0.001));
}

/// geometry_msgs/TwistStamped: linear.x throttle 0..1, angular.z steer −1..1.
pub fn cmd<W: Wire>(w: &mut W, seq: u32, stamp: Stamp, s: &Sample) {
    w.header(seq, stamp, "");
    w.f64_array(&[s.cmd_throttle, 0.0, 0.0]);
    w.f64_array(&[0.0, 0.0, s.cmd_steer]);
}

/// racepak/rp_controls: throttle and brake, 0..100.
pub fn controls<W: Wire>(w: &mut W, seq: u32, stamp: Stamp, s: &Sample) {
    w.header(seq, stamp, "");
    w.f32(s.ctrl_throttle as f32);
    w.f32(s.ctrl_brake as f32);
}

/// racepak/rp_shock_sensors or rp_wheel_encoders: four float32 fields FL, FR, RL, RR.
pub fn four<W: Wire>(w: &mut W, seq: u32, stamp: Stamp, v: &[f64; 4]) {
    w.header(seq, stamp, "");
    for x in v {
        w.f32(*x as f32);
    }
}

/// sensor_msgs/Image, bgr8.
pub fn image<W: Wire>(w: &mut W, seq: u32, stamp: Stamp, width: u32, height: u32, bgr: &[u8]) {
    w.header(seq, stamp, "multisense/left_camera_optical_frame");
    w.u32(height);
    w.u32(width);
    w.string("bgr8");
    w.u8(0);
    w.u32(width * 3);
    w.bytes(bgr);
}

/// sensor_msgs/CompressedImage, jpeg.
pub fn compressed<W: Wire>(w: &mut W, seq: u32, stamp: Stamp, jpeg: &[u8]) {
    w.header(seq, stamp, "multisense/left_camera_optical_frame");
    w.string("jpeg");
    w.bytes(jpeg);
}
