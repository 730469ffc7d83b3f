//! Synchronisation (SPEC §3): every channel is interpolated onto a 400 Hz grid that starts at the
//! latest first sample and ends at the earliest last sample, without bridging gaps, and each 10
//! grid samples are averaged into one 40 Hz frame ([`SyncMode::Average`], the paper).
//! [`SyncMode::Reference`] is the authors' code instead (module [`crate::sync_reference`]).
//! [`Resampler`] runs whichever the parameters name.
//!
//! The averaging resampler is streaming: samples are pushed topic by topic as the log is read,
//! and a grid point is evaluated as soon as every stream has a sample at or after it. It keeps
//! only the samples that later grid points can still need, so memory does not grow with the log.

use std::collections::VecDeque;

use mcrl_schemas::channels::{
    Upsampling, CH_BRAKE_ON, CH_CTRL_BRAKE, CH_CTRL_THROTTLE, CH_THROTTLE_ON, GRID_PER_FRAME,
    GRID_STEP_NS, N_CHANNELS, ON_THRESHOLD,
};
use serde::Serialize;

/// How the streams of a log become 40 Hz frames.
#[derive(Clone, Copy, Debug, Default, Serialize, serde::Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum SyncMode {
    /// The paper: every stream interpolated onto a 400 Hz grid, averaged to 40 Hz.
    #[default]
    Average,
    /// The reference code (`utils/dtw.py`, `utils/dataset.py`): every stream aligned onto the
    /// IMU stamps by a per-second DTW, then every 10th IMU row (`iloc[::10]`).
    Reference,
}

impl std::str::FromStr for SyncMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "average" => Ok(Self::Average),
            "reference" => Ok(Self::Reference),
            o => Err(format!(
                "unknown sync `{o}` (expected average or reference)"
            )),
        }
    }
}

/// How many windows a log of F frames gives (window W, stride S), kept and dropped together.
#[derive(Clone, Copy, Debug, Default, Serialize, serde::Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum WindowCount {
    /// Every window that fits: ⌊(F − W) / S⌋ + 1 (SPEC §4).
    #[default]
    Fit,
    /// The authors' `OneBag` (`utils/dataset.py`): `(rows − n_his − n_future) // sparse_factor`
    /// = (F − W) // S, which leaves out the last window that fits (SPEC §8, `--protocol
    /// table1` and `--sync reference`).
    Authors,
}

impl WindowCount {
    /// The number of windows a log of `frames` frames gives, kept and dropped together.
    pub fn windows(self, frames: usize, window: usize, stride: usize) -> usize {
        let stride = stride.max(1);
        if frames < window {
            return 0;
        }
        let fit = (frames - window) / stride + 1;
        match self {
            WindowCount::Fit => fit,
            WindowCount::Authors => fit - 1,
        }
    }

    fn is_fit(&self) -> bool {
        *self == WindowCount::Fit
    }
}

/// Parameters of synchronisation, stored in the Parquet metadata of every table and in the
/// catalog (so both say which sync made a log's tables).
#[derive(Clone, Debug, Serialize, serde::Deserialize, PartialEq)]
pub struct SyncParams {
    /// Absent in tables written before the reference sync existed: those averaged.
    #[serde(default)]
    pub sync: SyncMode,
    pub grid_hz: f64,
    pub frame_hz: f64,
    pub max_gap_s: f64,
    pub window_frames: usize,
    pub stride_frames: usize,
    pub image_offset_s: f64,
    pub image_width: u32,
    pub image_height: u32,
    /// Absent (the default, every window that fits) in tables written before it existed.
    #[serde(default, skip_serializing_if = "WindowCount::is_fit")]
    pub window_count: WindowCount,
}

impl Default for SyncParams {
    fn default() -> Self {
        SyncParams {
            sync: SyncMode::Average,
            grid_hz: 400.0,
            frame_hz: Self::FRAME_HZ,
            max_gap_s: Self::DEFAULT_MAX_GAP_S,
            window_frames: mcrl_schemas::channels::WINDOW_FRAMES,
            stride_frames: mcrl_schemas::channels::DEFAULT_STRIDE_FRAMES,
            image_offset_s: Self::DEFAULT_IMAGE_OFFSET_S,
            image_width: mcrl_schemas::channels::IMAGE_WIDTH,
            image_height: mcrl_schemas::channels::IMAGE_HEIGHT,
            window_count: WindowCount::Fit,
        }
    }
}

/// The defaults and limits of the settings a user chooses (`mcrl ingest` reads them from here).
impl SyncParams {
    /// Frames a second (the paper's 40 Hz).
    pub const FRAME_HZ: f64 = 40.0;
    pub const DEFAULT_MAX_GAP_S: f64 = mcrl_schemas::channels::DEFAULT_MAX_GAP_S;
    /// The paper's stride (2 s).
    pub const DEFAULT_STRIDE_S: f64 =
        mcrl_schemas::channels::DEFAULT_STRIDE_FRAMES as f64 / Self::FRAME_HZ;
    pub const DEFAULT_IMAGE_OFFSET_S: f64 = 0.0;
    /// The window's length; the image is picked inside it.
    pub const WINDOW_S: f64 = mcrl_schemas::channels::WINDOW_FRAMES as f64 / Self::FRAME_HZ;
    /// Strides from one frame to the longest that the frame index can step.
    pub const STRIDE_FRAMES: std::ops::RangeInclusive<usize> = 1..=100_000;
    /// Either side of the stored observation, in pixels.
    pub const IMAGE_SIDE_PX: std::ops::RangeInclusive<u32> = 8..=4096;

    pub fn max_gap_ns(&self) -> i64 {
        (self.max_gap_s * 1e9).round() as i64
    }
}

/// What one stream of samples feeds: some frame channels, all with one upsampling.
#[derive(Clone, Debug)]
pub struct StreamSpec {
    /// A name for messages (the topic).
    pub name: String,
    /// Frame channel index of each value of a sample.
    pub channels: Vec<usize>,
    pub upsampling: Upsampling,
    /// Subtract the stream's first sample (positions relative to the log's start).
    pub relative: bool,
}

/// A sample that cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SampleError {
    #[error("value {value} of channel {channel} at t={t_ns} ns is not finite")]
    NotFinite {
        channel: &'static str,
        value: f64,
        t_ns: i64,
    },
    #[error("timestamp {t_ns} ns repeats the previous sample's")]
    Duplicate { t_ns: i64 },
    #[error("timestamp {t_ns} ns is earlier than the previous sample's ({previous_ns} ns)")]
    OutOfOrder { t_ns: i64, previous_ns: i64 },
}

/// One 40 Hz frame. `valid` is false when any of its grid samples was invalid.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub index: u64,
    pub t_ns: i64,
    pub values: [f32; N_CHANNELS],
    pub valid: bool,
    /// The reference sync's camera stamp aligned to this frame (None: average sync, which
    /// picks images by time in the window assembler).
    pub camera_ns: Option<i64>,
}

struct Sample {
    t_ns: i64,
    values: Values,
}

/// A sample's values (as many as its stream has channels), held inline: a heap vector was an
/// allocation and a free per message, and another per grid point for quaternions.
#[derive(Clone, Copy)]
struct Values {
    len: usize,
    data: [f64; N_CHANNELS],
}

impl Values {
    /// The first `N_CHANNELS` of `values`: a stream's channels are distinct channels of the
    /// frame, so it has no more.
    fn new(values: &[f64]) -> Values {
        let len = values.len().min(N_CHANNELS);
        let mut data = [0.0; N_CHANNELS];
        data[..len].copy_from_slice(&values[..len]);
        Values { len, data }
    }
}

impl std::ops::Deref for Values {
    type Target = [f64];
    fn deref(&self) -> &[f64] {
        &self.data[..self.len]
    }
}

impl std::ops::DerefMut for Values {
    fn deref_mut(&mut self) -> &mut [f64] {
        &mut self.data[..self.len]
    }
}

/// A sample is refused when a value is not finite or its stamp does not follow the stream's
/// previous one (both synchronisers).
pub(crate) fn check_sample(
    spec: &StreamSpec,
    last_t: Option<i64>,
    t_ns: i64,
    values: &[f64],
) -> Result<(), SampleError> {
    for (k, v) in values.iter().enumerate() {
        if !v.is_finite() {
            let channel = spec
                .channels
                .get(k)
                .map(|&c| mcrl_schemas::CHANNELS[c].name)
                .unwrap_or("?");
            return Err(SampleError::NotFinite {
                channel,
                value: *v,
                t_ns,
            });
        }
    }
    match last_t {
        Some(last) if t_ns == last => Err(SampleError::Duplicate { t_ns }),
        Some(last) if t_ns < last => Err(SampleError::OutOfOrder {
            t_ns,
            previous_ns: last,
        }),
        _ => Ok(()),
    }
}

struct Stream {
    spec: StreamSpec,
    samples: VecDeque<Sample>,
    first: Option<Values>,
    first_t: Option<i64>,
    last_t: Option<i64>,
    count: u64,
}

/// The synchroniser of one log: the averaging resampler or the reference alignment.
// One per log, so the variants' sizes do not matter.
#[allow(clippy::large_enum_variant)]
pub enum Resampler {
    Average(AveragingResampler),
    Reference(crate::sync_reference::ReferenceSync),
}

impl Resampler {
    /// The synchroniser that `params.sync` names.
    pub fn new(specs: Vec<StreamSpec>, params: &SyncParams) -> Resampler {
        match params.sync {
            SyncMode::Average => Resampler::Average(AveragingResampler::new(specs, params)),
            SyncMode::Reference => {
                Resampler::Reference(crate::sync_reference::ReferenceSync::new(specs))
            }
        }
    }

    /// The first frame's time base, once known.
    pub fn t0(&self) -> Option<i64> {
        match self {
            Resampler::Average(r) => r.t0(),
            Resampler::Reference(r) => r.t0(),
        }
    }

    /// The end of the synchronised span so far.
    pub fn t1(&self) -> Option<i64> {
        match self {
            Resampler::Average(r) => r.t1(),
            Resampler::Reference(r) => r.t1(),
        }
    }

    /// (frames emitted, valid frames emitted).
    pub fn frames_emitted(&self) -> (u64, u64) {
        match self {
            Resampler::Average(r) => r.frames_emitted(),
            Resampler::Reference(r) => r.frames_emitted(),
        }
    }

    /// Streams that have received no sample yet.
    pub fn silent_streams(&self) -> Vec<&str> {
        match self {
            Resampler::Average(r) => r.silent_streams(),
            Resampler::Reference(r) => r.silent_streams(),
        }
    }

    /// Checks a sample before it is pushed, without changing anything.
    pub fn check(&self, stream: usize, t_ns: i64, values: &[f64]) -> Result<(), SampleError> {
        match self {
            Resampler::Average(r) => r.check(stream, t_ns, values),
            Resampler::Reference(r) => r.check(stream, t_ns, values),
        }
    }

    /// Adds one sample of `stream` and appends every frame that became complete to `out`.
    pub fn push(
        &mut self,
        stream: usize,
        t_ns: i64,
        values: &[f64],
        out: &mut Vec<Frame>,
    ) -> Result<(), SampleError> {
        match self {
            Resampler::Average(r) => r.push(stream, t_ns, values, out),
            Resampler::Reference(r) => r.push(stream, t_ns, values, out),
        }
    }

    /// The stamp of a frame of the chosen camera topic (only the reference sync uses it; a
    /// stamp out of order is ignored there, as the window assembler ignores the frame).
    pub fn push_camera(&mut self, t_ns: i64) {
        if let Resampler::Reference(r) = self {
            r.push_camera(t_ns);
        }
    }

    /// Notes on the alignment for the log's report (reference sync: shifted streams, seconds
    /// without samples).
    pub fn take_warnings(&mut self) -> Vec<String> {
        match self {
            Resampler::Average(_) => Vec::new(),
            Resampler::Reference(r) => r.take_warnings(),
        }
    }

    /// At the end of the log: appends the frames still held (the reference sync aligns a
    /// second only once every stream has passed it; the averaging resampler holds none).
    pub fn finish(&mut self, out: &mut Vec<Frame>) {
        if let Resampler::Reference(r) = self {
            r.finish(out);
        }
    }
}

/// The streaming 400 Hz → 40 Hz resampler of one log.
pub struct AveragingResampler {
    streams: Vec<Stream>,
    max_gap_ns: i64,
    t0: Option<i64>,
    next_grid: u64,
    acc: [f64; N_CHANNELS],
    acc_valid: bool,
    acc_len: usize,
    frames_out: u64,
    frames_valid: u64,
}

impl AveragingResampler {
    pub fn new(specs: Vec<StreamSpec>, params: &SyncParams) -> AveragingResampler {
        let streams = specs
            .into_iter()
            .map(|spec| Stream {
                spec,
                samples: VecDeque::new(),
                first: None,
                first_t: None,
                last_t: None,
                count: 0,
            })
            .collect();
        AveragingResampler {
            streams,
            max_gap_ns: params.max_gap_ns(),
            t0: None,
            next_grid: 0,
            acc: [0.0; N_CHANNELS],
            acc_valid: true,
            acc_len: 0,
            frames_out: 0,
            frames_valid: 0,
        }
    }

    /// The grid start, once every stream has begun.
    pub fn t0(&self) -> Option<i64> {
        self.t0
    }

    /// The earliest last sample over the streams (the grid end), if all have samples.
    pub fn t1(&self) -> Option<i64> {
        self.streams.iter().map(|s| s.last_t).min().flatten()
    }

    pub fn frames_emitted(&self) -> (u64, u64) {
        (self.frames_out, self.frames_valid)
    }

    /// Streams that have received no sample yet.
    pub fn silent_streams(&self) -> Vec<&str> {
        self.streams
            .iter()
            .filter(|s| s.count == 0)
            .map(|s| s.spec.name.as_str())
            .collect()
    }

    /// Checks a sample before it is pushed, without changing anything.
    pub fn check(&self, stream: usize, t_ns: i64, values: &[f64]) -> Result<(), SampleError> {
        let s = &self.streams[stream];
        check_sample(&s.spec, s.last_t, t_ns, values)
    }

    /// Adds one sample of `stream` (values in the order of its spec's channels) and appends
    /// every frame that became complete to `out`.
    pub fn push(
        &mut self,
        stream: usize,
        t_ns: i64,
        values: &[f64],
        out: &mut Vec<Frame>,
    ) -> Result<(), SampleError> {
        self.check(stream, t_ns, values)?;
        let s = &mut self.streams[stream];
        let mut values = Values::new(values);
        if s.spec.relative {
            let first = s.first.get_or_insert(values);
            for (v, f) in values.iter_mut().zip(first.iter()) {
                *v -= f;
            }
        }
        if s.spec.upsampling == Upsampling::Nlerp {
            if let Some(prev) = s.samples.back() {
                // q and -q are one rotation; keep the stream on one hemisphere so that
                // interpolation and averaging take the short way.
                let dot: f64 = prev
                    .values
                    .iter()
                    .zip(values.iter())
                    .map(|(a, b)| a * b)
                    .sum();
                if dot < 0.0 {
                    values.iter_mut().for_each(|v| *v = -*v);
                }
            }
        }
        s.first_t.get_or_insert(t_ns);
        s.last_t = Some(t_ns);
        s.count += 1;
        s.samples.push_back(Sample { t_ns, values });
        if self.t0.is_none() {
            if self.streams.iter().all(|s| s.first_t.is_some()) {
                self.t0 = self.streams.iter().filter_map(|s| s.first_t).max();
            } else {
                // The grid cannot start before the latest first sample seen so far, so each
                // stream needs only its samples from the last one at or before that time.
                let start_bound = self.streams.iter().filter_map(|s| s.first_t).max();
                if let Some(bound) = start_bound {
                    for s in &mut self.streams {
                        while s.samples.len() > 1 && s.samples[1].t_ns <= bound {
                            s.samples.pop_front();
                        }
                    }
                }
                return Ok(());
            }
        }
        self.advance(out);
        Ok(())
    }

    fn advance(&mut self, out: &mut Vec<Frame>) {
        let Some(t0) = self.t0 else { return };
        let Some(t1) = self.t1() else { return };
        loop {
            let g = t0 + self.next_grid as i64 * GRID_STEP_NS;
            if g > t1 {
                break;
            }
            let mut point = [0.0f64; N_CHANNELS];
            let mut valid = true;
            for s in &mut self.streams {
                valid &= s.evaluate(g, self.max_gap_ns, &mut point);
            }
            self.accumulate(g, &point, valid, out);
            self.next_grid += 1;
        }
    }

    fn accumulate(&mut self, g: i64, point: &[f64; N_CHANNELS], valid: bool, out: &mut Vec<Frame>) {
        if self.acc_len == 0 {
            self.acc = [0.0; N_CHANNELS];
            self.acc_valid = true;
        }
        for (a, p) in self.acc.iter_mut().zip(point) {
            *a += p;
        }
        self.acc_valid &= valid;
        self.acc_len += 1;
        if self.acc_len < GRID_PER_FRAME {
            return;
        }
        let t0 = self.t0.unwrap_or(0);
        let frame_t = g - (GRID_PER_FRAME as i64 - 1) * GRID_STEP_NS;
        let mut mean = self.acc.map(|v| v / GRID_PER_FRAME as f64);
        for s in &self.streams {
            if s.spec.upsampling == Upsampling::Nlerp {
                let norm = s
                    .spec
                    .channels
                    .iter()
                    .map(|&c| mean[c] * mean[c])
                    .sum::<f64>()
                    .sqrt();
                if norm > 0.0 {
                    s.spec.channels.iter().for_each(|&c| mean[c] /= norm);
                }
            }
        }
        mean[CH_BRAKE_ON] = f64::from(u8::from(mean[CH_CTRL_BRAKE] > f64::from(ON_THRESHOLD)));
        mean[CH_THROTTLE_ON] =
            f64::from(u8::from(mean[CH_CTRL_THROTTLE] > f64::from(ON_THRESHOLD)));
        let valid = self.acc_valid;
        out.push(Frame {
            index: ((frame_t - t0) / (GRID_STEP_NS * GRID_PER_FRAME as i64)) as u64,
            t_ns: frame_t,
            values: mean.map(|v| v as f32),
            valid,
            camera_ns: None,
        });
        self.frames_out += 1;
        self.frames_valid += u64::from(valid);
        self.acc_len = 0;
    }
}

impl Stream {
    /// Writes this stream's channels at grid time `g` into `point`; false when the neighbouring
    /// samples are too far apart. Needs a sample at or after `g` (the caller ensures it).
    fn evaluate(&mut self, g: i64, max_gap_ns: i64, point: &mut [f64; N_CHANNELS]) -> bool {
        while self.samples.len() > 1 && self.samples[1].t_ns <= g {
            self.samples.pop_front();
        }
        let Some(a) = self.samples.front() else {
            return false;
        };
        let b = if a.t_ns >= g {
            a
        } else {
            self.samples.get(1).unwrap_or(a)
        };
        let valid = b.t_ns - a.t_ns <= max_gap_ns && a.t_ns <= g && b.t_ns >= g;
        let frac = if b.t_ns > a.t_ns {
            (g - a.t_ns) as f64 / (b.t_ns - a.t_ns) as f64
        } else {
            0.0
        };
        match self.spec.upsampling {
            Upsampling::ZeroOrderHold | Upsampling::Derived => {
                for (k, &c) in self.spec.channels.iter().enumerate() {
                    point[c] = a.values[k];
                }
            }
            Upsampling::Linear => {
                for (k, &c) in self.spec.channels.iter().enumerate() {
                    point[c] = a.values[k] + (b.values[k] - a.values[k]) * frac;
                }
            }
            Upsampling::Nlerp => {
                let mut q = a.values;
                for (x, y) in q.iter_mut().zip(b.values.iter()) {
                    *x += (y - *x) * frac;
                }
                let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
                if norm > 0.0 {
                    q.iter_mut().for_each(|v| *v /= norm);
                }
                for (k, &c) in self.spec.channels.iter().enumerate() {
                    point[c] = q[k];
                }
            }
        }
        valid
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mcrl_schemas::channels::{channel_index, FRAME_STEP_NS};

    const S: i64 = 1_000_000_000;

    fn spec(name: &str, channels: &[&str], upsampling: Upsampling) -> StreamSpec {
        StreamSpec {
            name: name.into(),
            channels: channels.iter().map(|c| channel_index(c).unwrap()).collect(),
            upsampling,
            relative: false,
        }
    }

    /// A sampled signal: first and last stamp, step (ns), and its values at a time in seconds.
    type Signal = (i64, i64, i64, Box<dyn Fn(f64) -> Vec<f64>>);

    /// Pushes samples of two streams interleaved by time, like a log would.
    fn run(specs: Vec<StreamSpec>, signals: Vec<Signal>) -> Vec<Frame> {
        let mut r = Resampler::new(specs, &SyncParams::default());
        let mut events: Vec<(i64, usize)> = Vec::new();
        for (k, (start, end, step, _)) in signals.iter().enumerate() {
            let mut t = *start;
            while t <= *end {
                events.push((t, k));
                t += step;
            }
        }
        events.sort();
        let mut out = Vec::new();
        for (t, k) in events {
            let values = (signals[k].3)(t as f64 / 1e9);
            r.push(k, t, &values, &mut out).unwrap();
        }
        out
    }

    #[test]
    fn grid_spans_latest_start_to_earliest_end_and_averages() {
        let ramp = |t: f64| vec![2.0 * t, 1.0, 9.81];
        let frames = run(
            vec![
                spec(
                    "/imu",
                    &["accel_x", "accel_y", "accel_z"],
                    Upsampling::Linear,
                ),
                spec("/cmd", &["throttle_cmd"], Upsampling::ZeroOrderHold),
            ],
            vec![
                (0, 10 * S, S / 400, Box::new(ramp)),
                (S / 2, 9 * S, S / 100, Box::new(|_| vec![0.5])),
            ],
        );
        // t0 = 0.5 s, t1 = 9.0 s → 3401 grid points → 340 whole frames.
        assert_eq!(frames.len(), 340);
        assert_eq!(frames[0].t_ns, S / 2);
        assert_eq!(frames[1].t_ns - frames[0].t_ns, FRAME_STEP_NS);
        assert!(frames.iter().all(|f| f.valid));
        // A ramp averages to its value at the middle of the 10 grid samples.
        let ax = channel_index("accel_x").unwrap();
        let mid = 0.5 + 4.5 * 0.0025;
        assert!((frames[0].values[ax] as f64 - 2.0 * mid).abs() < 1e-5);
        assert_eq!(
            frames[7].values[channel_index("throttle_cmd").unwrap()],
            0.5
        );
    }

    #[test]
    fn a_40hz_vibration_averages_out() {
        let vib = |t: f64| vec![9.81 + 3.0 * (2.0 * std::f64::consts::PI * 40.0 * t).sin()];
        let frames = run(
            vec![spec("/imu", &["accel_z"], Upsampling::Linear)],
            vec![(0, 5 * S, S / 400, Box::new(vib))],
        );
        let az = channel_index("accel_z").unwrap();
        for f in &frames {
            assert!((f.values[az] - 9.81).abs() < 1e-3, "{}", f.values[az]);
        }
        // Decimation would have kept the vibration: the grid samples themselves swing by ±3.
    }

    #[test]
    fn linear_and_zero_order_hold_interpolate_between_slow_samples() {
        // 50 Hz samples of a line; ZOH holds, linear follows.
        let frames = run(
            vec![
                spec("/a", &["shock_fl"], Upsampling::Linear),
                spec("/b", &["steer_cmd"], Upsampling::ZeroOrderHold),
            ],
            vec![
                (0, 2 * S, S / 50, Box::new(|t| vec![t])),
                (0, 2 * S, S / 50, Box::new(|t| vec![t])),
            ],
        );
        let f = &frames[3]; // grid samples 30..39 → t = 75 ms … 97.5 ms
        let mean_t: f64 = (30..40).map(|k| k as f64 * 0.0025).sum::<f64>() / 10.0;
        assert!((f.values[channel_index("shock_fl").unwrap()] as f64 - mean_t).abs() < 1e-6);
        let zoh: f64 = (30..40)
            .map(|k| ((k as f64 * 0.0025) / 0.02).floor() * 0.02)
            .sum::<f64>()
            / 10.0;
        assert!((f.values[channel_index("steer_cmd").unwrap()] as f64 - zoh).abs() < 1e-6);
    }

    #[test]
    fn gaps_longer_than_max_gap_invalidate_frames_and_are_not_bridged() {
        let mut r = Resampler::new(
            vec![spec("/a", &["rpm_fl"], Upsampling::Linear)],
            &SyncParams::default(),
        );
        let mut out = Vec::new();
        let mut t = 0;
        while t <= 3 * S {
            // A 0.5 s hole from 1.0 to 1.5 s.
            if !(t > S && t < S + S / 2) {
                r.push(0, t, &[1.0], &mut out).unwrap();
            }
            t += S / 50;
        }
        let invalid: Vec<_> = out.iter().filter(|f| !f.valid).collect();
        assert!(!invalid.is_empty());
        assert!(invalid
            .iter()
            .all(|f| f.t_ns >= S - FRAME_STEP_NS && f.t_ns < S + S / 2));
        assert_eq!(r.frames_emitted().0, out.len() as u64);
    }

    #[test]
    fn quaternions_take_the_short_way_and_stay_unit() {
        // Yaw sweeps through 180° while the sign of the stored quaternion flips every sample.
        let quat = |t: f64| {
            let yaw = t * std::f64::consts::PI / 2.0;
            let sign = if ((t * 50.0).round() as i64) % 2 == 0 {
                1.0
            } else {
                -1.0
            };
            vec![0.0, 0.0, sign * (yaw / 2.0).sin(), sign * (yaw / 2.0).cos()]
        };
        let frames = run(
            vec![spec(
                "/odom",
                &["quat_x", "quat_y", "quat_z", "quat_w"],
                Upsampling::Nlerp,
            )],
            vec![(0, 2 * S, S / 50, Box::new(quat))],
        );
        let qz = channel_index("quat_z").unwrap();
        for f in &frames {
            let q = &f.values[19..23];
            let norm: f32 = q.iter().map(|v| v * v).sum::<f32>().sqrt();
            assert!((norm - 1.0).abs() < 1e-5);
            let t = f.t_ns as f64 / 1e9 + 0.01125;
            let expected = (t * std::f64::consts::PI / 4.0).sin();
            assert!((f.values[qz].abs() as f64 - expected).abs() < 2e-3, "{t}");
        }
    }

    #[test]
    fn relative_streams_start_at_zero_and_flags_are_derived() {
        let mut pos = spec("/odom", &["pos_x"], Upsampling::Linear);
        pos.relative = true;
        let frames = run(
            vec![
                pos,
                spec(
                    "/controls",
                    &["ctrl_throttle", "ctrl_brake"],
                    Upsampling::Linear,
                ),
            ],
            vec![
                (0, S, S / 50, Box::new(|t| vec![100.0 + t])),
                (
                    0,
                    S,
                    S / 50,
                    Box::new(|t| vec![if t < 0.5 { 80.0 } else { 10.0 }, 60.0]),
                ),
            ],
        );
        assert!(frames[0].values[channel_index("pos_x").unwrap()] < 0.02);
        assert_eq!(frames[0].values[CH_THROTTLE_ON], 1.0);
        assert_eq!(frames.last().unwrap().values[CH_THROTTLE_ON], 0.0);
        assert!(frames.iter().all(|f| f.values[CH_BRAKE_ON] == 1.0));
    }

    #[test]
    fn samples_after_the_start_that_arrive_before_the_last_topic_begins_are_kept() {
        // /a runs from 0; /b's first sample (stamp 1.0 s) arrives after /a's samples up to 1.1 s,
        // as happens when /b's messages are logged with more latency.
        let mut r = Resampler::new(
            vec![
                spec("/a", &["rpm_fl"], Upsampling::Linear),
                spec("/b", &["rpm_fr"], Upsampling::Linear),
            ],
            &SyncParams::default(),
        );
        let mut out = Vec::new();
        for k in 0..=55 {
            r.push(0, k * S / 50, &[1.0], &mut out).unwrap();
        }
        for k in 0..=60 {
            r.push(1, S + k * S / 50, &[2.0], &mut out).unwrap();
        }
        for k in 56..=120 {
            r.push(0, k * S / 50, &[1.0], &mut out).unwrap();
        }
        assert_eq!(r.t0(), Some(S));
        assert!(!out.is_empty());
        assert!(out.iter().all(|f| f.valid), "the first frame is valid too");
    }

    #[test]
    fn bad_samples_are_refused() {
        let mut r = Resampler::new(
            vec![spec("/a", &["rpm_fl"], Upsampling::Linear)],
            &SyncParams::default(),
        );
        let mut out = Vec::new();
        r.push(0, 10, &[1.0], &mut out).unwrap();
        assert!(matches!(
            r.push(0, 10, &[1.0], &mut out),
            Err(SampleError::Duplicate { .. })
        ));
        assert!(matches!(
            r.push(0, 5, &[1.0], &mut out),
            Err(SampleError::OutOfOrder { .. })
        ));
        let err = r.push(0, 20, &[f64::NAN], &mut out).unwrap_err();
        assert!(err.to_string().contains("rpm_fl"), "{err}");
        assert!(r.push(0, 20, &[2.0], &mut out).is_ok());
    }
}
