//! Samples of the dynamics task cut from the 40 Hz `frames` of the store (SPEC §8): `history`
//! frames of state and action, then `horizon` frames of future action whose poses are the
//! target. A sample never crosses an invalid frame, a gap in the frame clock or a log
//! boundary; consecutive samples start `stride` frames apart.
//!
//! [`SampleInput`] is what every predictor sees: the history as whole 27-channel frames (SPEC
//! §2 order: action 0–1, state 2–26) and the future actions. The API builds the same thing
//! from a request, so training, evaluation and serving share one code path.

use serde::{Deserialize, Serialize};

use mcrl_schemas::channels::{
    ACTION_CHANNELS, FRAME_STEP_NS, N_ACTION, N_CHANNELS, N_STATE, STATE_CHANNELS,
};
use mcrl_store::LogFrames;

use crate::error::DynError;
use crate::geometry::{frame_pose, Anchor, Pose};

/// Seconds per 40 Hz frame.
pub const FRAME_DT: f64 = FRAME_STEP_NS as f64 * 1e-9;

/// Sample geometry in frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Window {
    pub history: usize,
    pub horizon: usize,
    pub stride: usize,
}

fn frames_of(seconds: f64, what: &str) -> Result<usize, DynError> {
    let n = seconds / FRAME_DT;
    if !n.is_finite() || n < 1.0 - 1e-6 {
        return Err(DynError::Config(format!(
            "{what} must be at least one frame ({FRAME_DT} s), got {seconds} s"
        )));
    }
    if (n - n.round()).abs() > 1e-6 {
        return Err(DynError::Config(format!(
            "{what} = {seconds} s is not a whole number of 40 Hz frames ({FRAME_DT} s each)"
        )));
    }
    Ok(n.round() as usize)
}

impl Window {
    pub fn from_seconds(history_s: f64, horizon_s: f64, stride_s: f64) -> Result<Self, DynError> {
        let w = Self {
            history: frames_of(history_s, "--history-s")?,
            horizon: frames_of(horizon_s, "--horizon-s")?,
            stride: frames_of(stride_s, "--stride-s")?,
        };
        if w.history < 2 {
            return Err(DynError::Config(format!(
                "--history-s must cover at least 2 frames ({} s) to estimate the speed, got {history_s} s",
                2.0 * FRAME_DT
            )));
        }
        Ok(w)
    }

    pub fn len(&self) -> usize {
        self.history + self.horizon
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn history_s(&self) -> f64 {
        self.history as f64 * FRAME_DT
    }

    pub fn horizon_s(&self) -> f64 {
        self.horizon as f64 * FRAME_DT
    }
}

/// What a predictor is given for one sample.
#[derive(Clone, Debug, PartialEq)]
pub struct SampleInput {
    /// `history × 27` values, frame-major, SPEC §2 channel order.
    pub history: Vec<f32>,
    /// `horizon × 2` values (throttle, steer), frame-major.
    pub future_action: Vec<f32>,
}

impl SampleInput {
    /// Builds an input from separate state (`h × 25`) and action (`h × 2`) histories.
    pub fn from_parts(
        state: &[f32],
        action: &[f32],
        future_action: Vec<f32>,
    ) -> Result<Self, DynError> {
        if !state.len().is_multiple_of(N_STATE) || !action.len().is_multiple_of(N_ACTION) {
            return Err(DynError::Input(format!(
                "the history state must be frames × {N_STATE} numbers and the action frames × {N_ACTION}, got {} and {}",
                state.len(),
                action.len()
            )));
        }
        let h = state.len() / N_STATE;
        if action.len() / N_ACTION != h {
            return Err(DynError::Input(format!(
                "the history has {h} state frames but {} action frames",
                action.len() / N_ACTION
            )));
        }
        if !future_action.len().is_multiple_of(N_ACTION) {
            return Err(DynError::Input(format!(
                "the future actions must be frames × {N_ACTION} numbers, got {}",
                future_action.len()
            )));
        }
        let mut history = Vec::with_capacity(h * N_CHANNELS);
        for j in 0..h {
            history.extend_from_slice(&action[j * N_ACTION..(j + 1) * N_ACTION]);
            history.extend_from_slice(&state[j * N_STATE..(j + 1) * N_STATE]);
        }
        let s = Self {
            history,
            future_action,
        };
        s.check()?;
        Ok(s)
    }

    pub fn history_frames(&self) -> usize {
        self.history.len() / N_CHANNELS
    }

    pub fn horizon(&self) -> usize {
        self.future_action.len() / N_ACTION
    }

    pub fn frame(&self, j: usize) -> &[f32] {
        &self.history[j * N_CHANNELS..(j + 1) * N_CHANNELS]
    }

    pub fn last_frame(&self) -> &[f32] {
        self.frame(self.history_frames() - 1)
    }

    /// The sample's anchor: its last history pose.
    pub fn anchor(&self) -> Anchor {
        Anchor::new(frame_pose(self.last_frame()))
    }

    pub fn action(&self, k: usize) -> [f32; 2] {
        [self.future_action[2 * k], self.future_action[2 * k + 1]]
    }

    /// The history's state channels (`h × 25`), for the locomotion encoder.
    pub fn history_state(&self) -> impl Iterator<Item = f32> + '_ {
        (0..self.history_frames()).flat_map(move |j| self.frame(j)[STATE_CHANNELS].to_vec())
    }

    /// Forward, lateral and vertical speed (m/s) in the anchor's heading frame, from the last
    /// `min(4, h − 1)` frames (0.1 s): a finite difference over a few frames keeps the
    /// estimate smooth.
    pub fn velocity(&self) -> [f64; 3] {
        let h = self.history_frames();
        let k = 4.min(h - 1).max(1);
        let a = frame_pose(self.frame(h - 1));
        let b = frame_pose(self.frame(h - 1 - k));
        let anchor = Anchor::new(a);
        let d = anchor.vec_to_rel([a[0] - b[0], a[1] - b[1], a[2] - b[2]]);
        let dt = k as f64 * FRAME_DT;
        [d[0] / dt, d[1] / dt, d[2] / dt]
    }

    /// Finite numbers and the shapes a predictor needs.
    pub fn check(&self) -> Result<(), DynError> {
        if !self.history.len().is_multiple_of(N_CHANNELS) || self.history_frames() < 2 {
            return Err(DynError::Input(format!(
                "the history must hold at least 2 whole frames of {N_CHANNELS} channels, got {} numbers",
                self.history.len()
            )));
        }
        if self.horizon() == 0 || !self.future_action.len().is_multiple_of(N_ACTION) {
            return Err(DynError::Input(
                "at least one future action (throttle, steer) is needed".into(),
            ));
        }
        if let Some(i) = self.history.iter().position(|v| !v.is_finite()) {
            return Err(DynError::Input(format!(
                "history frame {} channel {} is not a finite number",
                i / N_CHANNELS,
                i % N_CHANNELS
            )));
        }
        if let Some(i) = self.future_action.iter().position(|v| !v.is_finite()) {
            return Err(DynError::Input(format!(
                "future action {} is not a finite number",
                i / N_ACTION
            )));
        }
        Ok(())
    }
}

/// A sample: log `log` of a [`Dataset`], frames `start .. start + window.len()`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SampleRef {
    pub log: usize,
    pub start: usize,
}

/// The frames of some logs and the samples cut from them.
#[derive(Clone, Debug)]
pub struct Dataset {
    pub logs: Vec<LogFrames>,
    pub samples: Vec<SampleRef>,
    pub window: Window,
}

/// Frames `a..b` are valid and evenly spaced one frame apart.
pub fn contiguous(f: &LogFrames, a: usize, b: usize) -> bool {
    f.all_valid(a, b)
        && f.t_ns[a..b]
            .windows(2)
            .all(|w| (w[1] - w[0] - FRAME_STEP_NS).abs() < FRAME_STEP_NS / 10)
}

impl Dataset {
    /// Every sample on the stride grid (starts 0, stride, 2·stride, … of each log) whose
    /// frames are all valid and contiguous.
    pub fn cut(logs: Vec<LogFrames>, window: Window) -> Self {
        let mut samples = Vec::new();
        let n = window.len();
        for (li, f) in logs.iter().enumerate() {
            // Candidates stay on the log's stride grid, so that samples of two runs with the
            // same window are the same samples.
            let mut start = 0;
            while start + n <= f.len() {
                if contiguous(f, start, start + n) {
                    samples.push(SampleRef { log: li, start });
                }
                start += window.stride;
            }
        }
        Self {
            logs,
            samples,
            window,
        }
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Frame index of sample `i`'s anchor (its last history frame).
    pub fn anchor_frame(&self, i: usize) -> usize {
        self.samples[i].start + self.window.history - 1
    }

    pub fn log_id(&self, i: usize) -> &str {
        &self.logs[self.samples[i].log].log_id
    }

    /// `t_ns` of the anchor frame.
    pub fn t0_ns(&self, i: usize) -> i64 {
        self.logs[self.samples[i].log].t_ns[self.anchor_frame(i)]
    }

    /// `t_ns` of horizon step `k` (1-based).
    pub fn t_ns(&self, i: usize, k: usize) -> i64 {
        self.logs[self.samples[i].log].t_ns[self.anchor_frame(i) + k]
    }

    pub fn input(&self, i: usize) -> SampleInput {
        let s = self.samples[i];
        let f = &self.logs[s.log];
        let h = self.window.history;
        let mut history = Vec::with_capacity(h * N_CHANNELS);
        for j in s.start..s.start + h {
            history.extend_from_slice(f.frame(j));
        }
        let mut future_action = Vec::with_capacity(self.window.horizon * N_ACTION);
        for j in s.start + h..s.start + self.window.len() {
            future_action.extend_from_slice(&f.frame(j)[ACTION_CHANNELS]);
        }
        SampleInput {
            history,
            future_action,
        }
    }

    /// The true future poses (steps 1..=horizon) in the log's frame.
    pub fn truth(&self, i: usize) -> Vec<Pose> {
        let s = self.samples[i];
        let f = &self.logs[s.log];
        let e = self.anchor_frame(i);
        (1..=self.window.horizon)
            .map(|k| frame_pose(f.frame(e + k)))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn log(n: usize, bad: &[usize]) -> LogFrames {
        let mut f = LogFrames {
            log_id: "l".into(),
            t_ns: (0..n as i64).map(|j| 1_000 + j * FRAME_STEP_NS).collect(),
            valid: vec![true; n],
            values: vec![0.0; n * N_CHANNELS],
        };
        for j in 0..n {
            f.values[j * N_CHANNELS + 16] = j as f32; // pos_x
            f.values[j * N_CHANNELS + 22] = 1.0; // quat_w
        }
        for &b in bad {
            f.valid[b] = false;
        }
        f
    }

    #[test]
    fn windows_parse_from_seconds() {
        let w = Window::from_seconds(2.0, 2.0, 0.5).unwrap();
        assert_eq!((w.history, w.horizon, w.stride), (80, 80, 20));
        assert!(Window::from_seconds(2.01, 2.0, 0.5).is_err());
        assert!(Window::from_seconds(0.025, 2.0, 0.5).is_err());
        assert!(Window::from_seconds(2.0, 0.0, 0.5).is_err());
    }

    #[test]
    fn samples_never_cross_invalid_frames_or_logs() {
        let w = Window {
            history: 4,
            horizon: 3,
            stride: 2,
        };
        let d = Dataset::cut(vec![log(20, &[9]), log(6, &[])], w);
        // Log 0: starts 0 and 2 end before frame 9, 4–8 contain it, 10 and 12 are clean;
        // log 1 is shorter than one sample.
        let starts: Vec<(usize, usize)> = d.samples.iter().map(|s| (s.log, s.start)).collect();
        assert_eq!(starts, vec![(0, 0), (0, 2), (0, 10), (0, 12)]);
        for i in 0..d.len() {
            let s = d.samples[i];
            assert!(contiguous(&d.logs[s.log], s.start, s.start + w.len()));
        }
        let inp = d.input(1);
        assert_eq!(inp.history_frames(), 4);
        assert_eq!(inp.horizon(), 3);
        assert_eq!(d.anchor_frame(1), 5);
        assert_eq!(d.truth(1)[0][0], 6.0);
        assert_eq!(d.t_ns(1, 1) - d.t0_ns(1), FRAME_STEP_NS);
        // pos_x rises one metre per frame: 40 m/s forward.
        let v = inp.velocity();
        assert!((v[0] - 40.0).abs() < 1e-3 && v[1].abs() < 1e-6, "{v:?}");
    }

    #[test]
    fn inputs_from_parts_interleave_action_and_state() {
        let state: Vec<f32> = (0..2 * N_STATE).map(|v| v as f32).collect();
        let action = vec![0.5, -0.1, 0.6, -0.2];
        let s = SampleInput::from_parts(&state, &action, vec![0.1, 0.0]).unwrap();
        assert_eq!(s.frame(1)[0], 0.6);
        assert_eq!(s.frame(1)[2], N_STATE as f32);
        assert!(SampleInput::from_parts(&state, &action[..2], vec![0.1, 0.0]).is_err());
        assert!(SampleInput::from_parts(&state, &action, vec![f32::NAN, 0.0]).is_err());
    }
}
