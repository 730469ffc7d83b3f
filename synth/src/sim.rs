//! Vehicle simulation at 400 Hz: a smooth random driving policy (throttle/steer Ornstein–Uhlenbeck
//! processes with braking episodes), actuator lag, a kinematic bicycle model with per-terrain
//! rolling resistance, grip and wheel slip, and a sprung body whose IMU vibration, shock travel and
//! attitude respond to the terrain under each wheel, the speed and the driver's action.
//!
//! Sign conventions are ROS REP 103 (x forward, y left, z up; roll about x, pitch about y, so a
//! nose-up attitude is a negative pitch). The accelerometer reports specific force (≈ +g on z at
//! rest).

use crate::terrain::{Props, Terrain, TerrainMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

/// Gravity (m/s²).
pub const G: f64 = 9.81;
/// Simulation rate (Hz); the IMU rate.
pub const SIM_HZ: f64 = 400.0;
/// Simulation step (s).
pub const DT: f64 = 1.0 / SIM_HZ;
/// Wheelbase (m).
pub const WHEELBASE: f64 = 2.0;
/// Track width (m).
pub const TRACK: f64 = 1.3;
/// Wheel radius (m).
pub const WHEEL_RADIUS: f64 = 0.3;

/// A standard normal draw (Box–Muller; one value per call keeps the RNG stream simple).
fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.gen::<f64>().max(1e-300);
    let u2: f64 = rng.gen::<f64>();
    (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
}

/// A resonant second-order (AR(2)) noise process with unit steady-state standard deviation.
#[derive(Debug, Clone, Default)]
struct Resonator {
    y1: f64,
    y2: f64,
}

impl Resonator {
    fn step(&mut self, freq_hz: f64, zeta: f64, e: f64) -> f64 {
        let w = 2.0 * PI * freq_hz.clamp(0.2, 0.45 * SIM_HZ);
        let zeta = zeta.clamp(0.02, 0.98);
        let r = (-zeta * w * DT).exp();
        let a1 = 2.0 * r * (w * DT * (1.0 - zeta * zeta).sqrt()).cos();
        let a2 = -r * r;
        let var = (1.0 - a2) / ((1.0 + a2) * ((1.0 - a2).powi(2) - a1 * a1));
        let gain = if var.is_finite() && var > 0.0 {
            1.0 / var.sqrt()
        } else {
            0.0
        };
        let y = a1 * self.y1 + a2 * self.y2 + gain * e;
        self.y2 = self.y1;
        self.y1 = y;
        y
    }
}

/// Everything the topics publish, at one instant.
#[derive(Debug, Clone, Default)]
pub struct Sample {
    /// Simulation time (s since the start of the log).
    pub t: f64,
    /// Terrain under the vehicle.
    pub terrain: Option<Terrain>,
    /// /cmd: throttle 0..1 and steer −1..1.
    pub cmd_throttle: f64,
    pub cmd_steer: f64,
    /// /controls: throttle and brake, 0..100.
    pub ctrl_throttle: f64,
    pub ctrl_brake: f64,
    /// IMU specific force (m/s²) and angular rate (rad/s), body frame.
    pub accel: [f64; 3],
    pub gyro: [f64; 3],
    /// Odometry: position (m), orientation quaternion (x, y, z, w), body linear and angular velocity.
    pub pos: [f64; 3],
    pub quat: [f64; 4],
    pub lin_vel: [f64; 3],
    pub ang_vel: [f64; 3],
    /// Attitude (rad).
    pub roll: f64,
    pub pitch: f64,
    pub yaw: f64,
    /// Forward speed (m/s).
    pub speed: f64,
    /// Shock travel (mm; compression positive): FL, FR, RL, RR.
    pub shocks: [f64; 4],
    /// Wheel speed (rpm): FL, FR, RL, RR.
    pub rpm: [f64; 4],
}

/// The driving policy: smooth random throttle and steering with braking episodes.
#[derive(Debug, Clone)]
struct Policy {
    thr: f64,
    steer: f64,
    steer_f: f64,
    brake_left: f64,
    brake_level: f64,
}

impl Policy {
    fn step(&mut self, rng: &mut ChaCha8Rng, speed: f64) -> (f64, f64, f64) {
        let (tau_t, sig_t, mu_t) = (4.0, 0.25, 0.5);
        self.thr += (mu_t - self.thr) * DT / tau_t + sig_t * (2.0 * DT / tau_t).sqrt() * gauss(rng);
        let (tau_s, sig_s) = (2.0, 0.45);
        self.steer += -self.steer * DT / tau_s + sig_s * (2.0 * DT / tau_s).sqrt() * gauss(rng);
        self.steer_f += (self.steer.clamp(-1.0, 1.0) - self.steer_f) * DT / 0.25;
        if self.brake_left > 0.0 {
            self.brake_left -= DT;
        } else if speed > 2.0 && rng.gen::<f64>() < DT / 14.0 {
            self.brake_left = rng.gen_range(0.8..2.5);
            self.brake_level = rng.gen_range(55.0..95.0);
        }
        let braking = self.brake_left > 0.0;
        let thr = if braking {
            0.0
        } else {
            self.thr.clamp(0.0, 1.0)
        };
        let brake = if braking { self.brake_level } else { 0.0 };
        (thr, self.steer_f.clamp(-1.0, 1.0), brake)
    }
}

/// The vehicle simulation of one log.
#[derive(Debug, Clone)]
pub struct Sim {
    map: TerrainMap,
    forced: Option<Terrain>,
    rng: ChaCha8Rng,
    policy: Policy,
    t: f64,
    x: f64,
    y: f64,
    yaw: f64,
    v: f64,
    steer_act: f64,
    ctrl_thr: f64,
    ctrl_brake: f64,
    sink: f64,
    pitch_osc: [f64; 2],
    roll_osc: [f64; 2],
    vib: [Resonator; 2],
    vib_rear: [Resonator; 2],
    rough: [Resonator; 4],
    front_hist: Vec<[f64; 2]>,
    hist_pos: usize,
    slip_burst: f64,
    prev_roll: f64,
    prev_pitch: f64,
    gyro_bias: [f64; 3],
    sample: Sample,
}

impl Sim {
    /// A simulation seeded by `seed` on `map`; `forced` drives on a single class everywhere.
    pub fn new(seed: u64, map: TerrainMap, forced: Option<Terrain>) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let x = rng.gen_range(-500.0..500.0);
        let y = rng.gen_range(-500.0..500.0);
        let yaw = rng.gen_range(-PI..PI);
        let gyro_bias = [
            0.002 * gauss(&mut rng),
            0.002 * gauss(&mut rng),
            0.002 * gauss(&mut rng),
        ];
        Sim {
            map,
            forced,
            policy: Policy {
                thr: 0.5,
                steer: 0.0,
                steer_f: 0.0,
                brake_left: 0.0,
                brake_level: 0.0,
            },
            rng,
            t: 0.0,
            x,
            y,
            yaw,
            v: 0.0,
            steer_act: 0.0,
            ctrl_thr: 0.0,
            ctrl_brake: 0.0,
            sink: 0.0,
            pitch_osc: [0.0; 2],
            roll_osc: [0.0; 2],
            vib: Default::default(),
            vib_rear: Default::default(),
            rough: Default::default(),
            front_hist: vec![[0.0; 2]; SIM_HZ as usize],
            hist_pos: 0,
            slip_burst: 0.0,
            prev_roll: 0.0,
            prev_pitch: 0.0,
            gyro_bias,
            sample: Sample::default(),
        }
    }

    /// The terrain map.
    pub fn map(&self) -> &TerrainMap {
        &self.map
    }

    /// The latest sample.
    pub fn sample(&self) -> &Sample {
        &self.sample
    }

    /// Advance one step (1/400 s) and return the new sample.
    ///
    /// The noise draws happen in one fixed order (policy, wheel vibration, ground roughness,
    /// IMU, shocks, wheels, controls): a log is a pure function of its seed.
    pub fn step(&mut self) -> &Sample {
        let (cmd_thr, cmd_steer, brake_target) = self.policy.step(&mut self.rng, self.v);
        let (thr, brk) = self.actuate(cmd_thr, cmd_steer, brake_target);
        let terrain = self
            .forced
            .unwrap_or_else(|| self.map.class_at(self.x, self.y));
        let p: Props = terrain.props();
        self.sink += (p.sink_mm - self.sink) * DT / 0.5;

        // Ground slope along and across the heading.
        let (cy, sy) = (self.yaw.cos(), self.yaw.sin());
        let h = |dx: f64, dy: f64| self.map.height(self.x + dx, self.y + dy);
        let slope_up = ((h(cy, sy) - h(-cy, -sy)) / 2.0).atan();
        let slope_roll = ((h(-sy, cy) - h(sy, -cy)) / 2.0).atan();
        let z = h(0.0, 0.0);

        let a_long = self.drive(&p, thr, brk, slope_up);
        let (yaw_rate, a_lat) = self.turn(&p);
        // Vibration and roughness scale with speed.
        let speed_factor = (self.v / 5.0).powf(0.6).min(2.0);
        let vib = self.wheel_vibration(&p, thr, speed_factor);
        let rough = self.ground_roughness(&p, speed_factor);
        let body = self.attitude(a_long, a_lat, &rough, slope_up, slope_roll);
        let (accel, gyro) = self.imu(&vib, &body, a_long, a_lat, yaw_rate);
        let shocks = self.shocks(&vib, &rough, a_long, a_lat);
        let rpm = self.wheels(&p, thr, brk, yaw_rate);

        let rng = &mut self.rng;
        let ctrl_throttle = (self.ctrl_thr + 0.2 * gauss(rng)).clamp(0.0, 100.0);
        let ctrl_brake =
            (self.ctrl_brake + if brk > 0.01 { 0.5 * gauss(rng) } else { 0.0 }).clamp(0.0, 100.0);

        self.sample = Sample {
            t: self.t,
            terrain: Some(terrain),
            cmd_throttle: cmd_thr,
            cmd_steer,
            ctrl_throttle,
            ctrl_brake,
            accel,
            gyro,
            pos: [self.x, self.y, z],
            quat: quaternion(body.roll, body.pitch, self.yaw),
            lin_vel: [self.v, 0.0, 0.0],
            ang_vel: [body.roll_rate, body.pitch_rate, yaw_rate],
            roll: body.roll,
            pitch: body.pitch,
            yaw: self.yaw,
            speed: self.v,
            shocks,
            rpm,
        };
        &self.sample
    }

    /// Actuators: pedal and steering lag. Returns throttle and brake in [0, 1].
    fn actuate(&mut self, cmd_thr: f64, cmd_steer: f64, brake_target: f64) -> (f64, f64) {
        self.ctrl_thr += (cmd_thr * 100.0 - self.ctrl_thr) * DT / 0.15;
        self.ctrl_brake += (brake_target - self.ctrl_brake) * DT / 0.08;
        self.steer_act += (cmd_steer - self.steer_act) * DT / 0.12;
        let thr = (self.ctrl_thr / 100.0).clamp(0.0, 1.0);
        let brk = (self.ctrl_brake / 100.0).clamp(0.0, 1.0);
        (thr, brk)
    }

    /// Longitudinal dynamics; returns the longitudinal acceleration.
    fn drive(&mut self, p: &Props, thr: f64, brk: f64, slope_up: f64) -> f64 {
        let v0 = self.v;
        // Spinning wheels transmit less of the drive: traction falls with the terrain's slip.
        let traction = 1.0 - 0.5 * p.slip;
        let drive = 3.2 * thr * traction * (1.0 - v0 / 13.0).max(0.0);
        let brake = 7.0 * brk * (v0 / 0.5).tanh();
        let rolling = G * p.rolling * (v0 / 0.3).tanh();
        let drag = 0.012 * v0 * v0;
        let grade = G * slope_up.sin();
        let a = drive - brake - rolling - drag - grade;
        self.v = (v0 + a * DT).max(0.0);
        (self.v - v0) / DT
    }

    /// Kinematic bicycle with understeer on low grip; moves the vehicle and the clock.
    /// Returns the yaw rate and the lateral acceleration.
    fn turn(&mut self, p: &Props) -> (f64, f64) {
        let delta = 0.45 * self.steer_act;
        let grip = p.grip / (1.0 + (self.v / 12.0).powi(2));
        let yaw_rate = self.v * delta.tan() / WHEELBASE * grip;
        let a_lat = self.v * yaw_rate;
        self.yaw += yaw_rate * DT;
        if self.yaw > PI {
            self.yaw -= 2.0 * PI;
        } else if self.yaw < -PI {
            self.yaw += 2.0 * PI;
        }
        self.x += self.v * self.yaw.cos() * DT;
        self.y += self.v * self.yaw.sin() * DT;
        self.t += DT;
        (yaw_rate, a_lat)
    }

    /// Vibration under the four wheels (FL, FR, RL, RR): amplitude and frequency scale with
    /// speed and throttle, and the rear wheels meet the same ground a wheelbase later.
    fn wheel_vibration(&mut self, p: &Props, thr: f64, speed_factor: f64) -> [f64; 4] {
        let amp = p.vib_amp * speed_factor * (1.0 + 0.25 * thr);
        let freq = p.vib_freq * (0.55 + 0.45 * (self.v / 5.0).min(2.5));
        let mut front = [0.0; 2];
        for (k, f) in front.iter_mut().enumerate() {
            let e = gauss(&mut self.rng);
            *f = amp * self.vib[k].step(freq, p.vib_zeta, e);
        }
        let n = self.front_hist.len();
        self.front_hist[self.hist_pos] = front;
        let delay = ((WHEELBASE / self.v.max(0.5)) * SIM_HZ).round() as usize;
        let delayed = self.front_hist[(self.hist_pos + n - delay.min(n - 1)) % n];
        self.hist_pos = (self.hist_pos + 1) % n;
        let mut rear = [0.0; 2];
        for (k, r) in rear.iter_mut().enumerate() {
            let e = gauss(&mut self.rng);
            *r = 0.85 * delayed[k] + 0.35 * amp * self.vib_rear[k].step(freq, p.vib_zeta, e);
        }
        [front[0], front[1], rear[0], rear[1]]
    }

    /// Low-frequency ground roughness seen by the shocks (mm).
    fn ground_roughness(&mut self, p: &Props, speed_factor: f64) -> [f64; 4] {
        let mut rough = [0.0; 4];
        for (k, r) in rough.iter_mut().enumerate() {
            let e = gauss(&mut self.rng);
            *r = p.rough_mm
                * speed_factor.sqrt()
                * self.rough[k].step(2.2 * (0.5 + 0.5 * speed_factor), 0.5, e);
        }
        rough
    }

    /// Sprung body: pitch and roll settle toward load-transfer targets (1.6 Hz, ζ 0.4) on top
    /// of the ground's slope.
    fn attitude(
        &mut self,
        a_long: f64,
        a_lat: f64,
        rough: &[f64; 4],
        slope_up: f64,
        slope_roll: f64,
    ) -> Attitude {
        let w = 2.0 * PI * 1.6;
        let z_b = 0.4;
        let pitch_target =
            -0.012 * a_long + (rough[0] + rough[1] - rough[2] - rough[3]) / 2000.0 / WHEELBASE;
        let roll_target =
            0.015 * a_lat + (rough[0] + rough[2] - rough[1] - rough[3]) / 2000.0 / TRACK;
        for (osc, target) in [
            (&mut self.pitch_osc, pitch_target),
            (&mut self.roll_osc, roll_target),
        ] {
            let acc = w * w * (target - osc[0]) - 2.0 * z_b * w * osc[1];
            osc[1] += acc * DT;
            osc[0] += osc[1] * DT;
        }
        let pitch = -slope_up + self.pitch_osc[0];
        let roll = slope_roll + self.roll_osc[0];
        let (pitch_rate, roll_rate) = if self.t > 1.5 * DT {
            ((pitch - self.prev_pitch) / DT, (roll - self.prev_roll) / DT)
        } else {
            (0.0, 0.0)
        };
        self.prev_pitch = pitch;
        self.prev_roll = roll;
        Attitude {
            pitch,
            roll,
            pitch_rate,
            roll_rate,
        }
    }

    /// IMU: specific force and rates in the body frame.
    fn imu(
        &mut self,
        vib: &[f64; 4],
        body: &Attitude,
        a_long: f64,
        a_lat: f64,
        yaw_rate: f64,
    ) -> ([f64; 3], [f64; 3]) {
        // Engine idle buzz so that a stopped vehicle is not perfectly still.
        let idle = 0.04 * (2.0 * PI * 31.0 * self.t).sin();
        let vib_mean = vib.iter().sum::<f64>() / 4.0;
        let vib_fr = (vib[0] + vib[1] - vib[2] - vib[3]) / 2.0;
        let vib_lr = (vib[0] + vib[2] - vib[1] - vib[3]) / 2.0;
        let (pitch, roll) = (body.pitch, body.roll);
        let rng = &mut self.rng;
        let accel = [
            a_long - G * pitch.sin() + 0.25 * vib_fr + 0.03 * gauss(rng),
            a_lat + G * pitch.cos() * roll.sin() + 0.2 * vib_lr + 0.03 * gauss(rng),
            G * pitch.cos() * roll.cos() + vib_mean + idle + 0.03 * gauss(rng),
        ];
        let gyro = [
            body.roll_rate + 0.03 * vib_lr + self.gyro_bias[0] + 0.003 * gauss(rng),
            body.pitch_rate - 0.03 * vib_fr + self.gyro_bias[1] + 0.003 * gauss(rng),
            yaw_rate + self.gyro_bias[2] + 0.002 * gauss(rng),
        ];
        (accel, gyro)
    }

    /// Shock travel (mm, compression positive).
    fn shocks(&mut self, vib: &[f64; 4], rough: &[f64; 4], a_long: f64, a_lat: f64) -> [f64; 4] {
        let base = [95.0, 95.0, 102.0, 102.0];
        let long = [-5.0 * a_long, -5.0 * a_long, 5.0 * a_long, 5.0 * a_long];
        let lat = [-4.0 * a_lat, 4.0 * a_lat, -4.0 * a_lat, 4.0 * a_lat];
        let mut shocks = [0.0; 4];
        for k in 0..4 {
            shocks[k] = (base[k]
                + self.sink
                + long[k]
                + lat[k]
                + rough[k]
                + 1.5 * vib[k]
                + 0.3 * gauss(&mut self.rng))
            .clamp(5.0, 200.0);
        }
        shocks
    }

    /// Wheel RPM: differential speed in turns, drive slip (bursty on mud), lock under braking.
    fn wheels(&mut self, p: &Props, thr: f64, brk: f64, yaw_rate: f64) -> [f64; 4] {
        let rng = &mut self.rng;
        self.slip_burst += -self.slip_burst * DT / 0.5 + 0.3 * (2.0 * DT / 0.5).sqrt() * gauss(rng);
        let s = p.slip * thr * (1.0 + self.slip_burst.max(0.0));
        let lock = brk * (0.1 + 0.5 * p.slip);
        let side = [
            self.v - yaw_rate * TRACK / 2.0,
            self.v + yaw_rate * TRACK / 2.0,
        ];
        let mut rpm = [0.0; 4];
        for k in 0..4 {
            let sk = if k < 2 { 0.8 * s } else { 1.2 * s };
            let surface = side[k % 2] * (1.0 + sk) * (1.0 - lock) + 0.8 * sk;
            rpm[k] = (surface / (2.0 * PI * WHEEL_RADIUS) * 60.0 + 1.0 * gauss(rng)).max(0.0);
        }
        rpm
    }
}

/// The sprung body's attitude after a step.
struct Attitude {
    pitch: f64,
    roll: f64,
    pitch_rate: f64,
    roll_rate: f64,
}

/// The quaternion (x, y, z, w) of intrinsic Z-Y-X (yaw, pitch, roll) Euler angles.
pub fn quaternion(roll: f64, pitch: f64, yaw: f64) -> [f64; 4] {
    let (sr, cr) = (roll / 2.0).sin_cos();
    let (sp, cp) = (pitch / 2.0).sin_cos();
    let (sy, cy) = (yaw / 2.0).sin_cos();
    [
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn drive(t: Terrain, seconds: f64, seed: u64) -> (f64, f64, f64) {
        let mut sim = Sim::new(seed, TerrainMap::new(3), Some(t));
        let n = (seconds * SIM_HZ) as usize;
        let (mut s1, mut s2, mut v, mut ratio, mut cnt) = (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0f64);
        for _ in 0..n {
            let s = sim.step().clone();
            if s.t < 5.0 {
                continue;
            }
            s1 += s.accel[2];
            s2 += s.accel[2] * s.accel[2];
            v += s.speed;
            if s.speed > 1.0 {
                let free = s.speed / (2.0 * PI * WHEEL_RADIUS) * 60.0;
                ratio += s.rpm[2] / free;
                cnt += 1.0;
            }
        }
        let m = n as f64 - 5.0 * SIM_HZ;
        let std = (s2 / m - (s1 / m).powi(2)).sqrt();
        (std, v / m, ratio / cnt.max(1.0))
    }

    #[test]
    fn terrains_feel_distinct() {
        // Averaged over two policy seeds so that one lucky drive cannot decide.
        let r: Vec<_> = Terrain::ALL
            .iter()
            .map(|t| {
                let (a, b) = (drive(*t, 60.0, 7), drive(*t, 60.0, 8));
                (
                    *t,
                    ((a.0 + b.0) / 2.0, (a.1 + b.1) / 2.0, (a.2 + b.2) / 2.0),
                )
            })
            .collect();
        for (t, (std, v, ratio)) in &r {
            eprintln!(
                "{:7} accel_z std {std:.3} speed {v:.2} rpm/free {ratio:.3}",
                t.name()
            );
        }
        let std: Vec<f64> = r.iter().map(|x| x.1 .0).collect();
        // Dirt < grass < mud < gravel < rocks, each at least 20 % apart.
        for (i, j) in [(0, 1), (1, 4), (4, 2), (2, 3)] {
            assert!(
                std[j] > 1.2 * std[i],
                "{:?} vs {:?}: {std:?}",
                r[i].0,
                r[j].0
            );
        }
        // Mud is slow and slips; dirt is fast and does not.
        assert!(r[4].1 .1 < 0.7 * r[0].1 .1);
        assert!(r[4].1 .2 > 1.15 && r[0].1 .2 < 1.05);
    }

    #[test]
    fn quaternion_is_unit_and_yaw_only_matches() {
        let q = quaternion(0.1, -0.2, 2.0);
        let n: f64 = q.iter().map(|x| x * x).sum();
        assert!((n - 1.0).abs() < 1e-12);
        let q = quaternion(0.0, 0.0, 1.0);
        assert!((q[2] - 0.5f64.sin()).abs() < 1e-12 && (q[3] - 0.5f64.cos()).abs() < 1e-12);
    }
}
