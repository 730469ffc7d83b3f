//! `--sync reference`: the synchronisation of the MCRL4OR authors' code (github 1uciusy/CLIP4OR,
//! branch MCRL4OR, `utils/dtw.py` and `OneBag` in `utils/dataset.py`), reproduced as that code
//! behaves, not as it may have been meant:
//!
//! 1. The IMU (the stream of `gyro_x`) is the reference: one row per IMU sample.
//! 2. Every other stream, and the camera's stamps, is aligned onto the IMU stamps second by
//!    second (whole seconds of the stamp): within second s, a dynamic time warping between the
//!    IMU's and the stream's nanoseconds, cost |Δns|, backtracked from the last pair preferring
//!    the diagonal, then up, then left; each IMU row takes the last stream sample its path
//!    visits. Their backtracking indexes `dp[i-1][j-1]` also at i = 0 or j = 0, where Python
//!    wraps to the last row/column; when that sends the path off the grid early, the IMU rows
//!    not yet visited get no sample. Reproduced.
//! 3. Seconds of the IMU before a stream's first second (after its last) are "padded" in their
//!    code with stamps that match no sample, so those IMU rows get no sample either.
//! 4. The aligned samples are then joined to the IMU rows *by position* (pandas `concat` on a
//!    fresh index): IMU row i gets the i-th aligned sample of each stream. A stream that starts
//!    in a later second than the IMU therefore lands shifted by the number of IMU rows it
//!    missed (a warning says how much); a stream whose aligned samples run out ends the rows
//!    (their NaN rows, dropped).
//! 5. Every 10th row is kept (`iloc[::10]`, IMU at 400 Hz → 40 Hz), with the IMU's stamp; values
//!    are the aligned samples as recorded (no interpolation, no averaging, quaternions as
//!    stored), positions relative to the first odometry sample, `brake_on`/`throttle_on` from
//!    the aligned pedal values (> 50) as their parser computes them.
//!
//! Where their code raises (a second inside a stream's span without a sample of it), the IMU
//! rows of that second are kept with the stream marked missing: the frames are invalid and the
//! windows over them dropped, and a warning names the stream and the second.
//!
//! Streaming: samples are buffered per stream and second; a second is aligned once every
//! stream has passed it (or the log ended), so memory holds a few seconds of samples.

use std::collections::VecDeque;

use mcrl_schemas::channels::{
    CH_BRAKE_ON, CH_CTRL_BRAKE, CH_CTRL_THROTTLE, CH_THROTTLE_ON, N_CHANNELS, ON_THRESHOLD,
};

use crate::sync::{check_sample, Frame, SampleError, StreamSpec};

const NS: i64 = 1_000_000_000;
/// `iloc[::10]`.
const KEEP_EVERY: u64 = 10;
/// Warnings kept per log.
const MAX_WARNINGS: usize = 20;

fn second(t_ns: i64) -> i64 {
    t_ns.div_euclid(NS)
}

/// For each element of `a` (the IMU's nanoseconds within one second), the index into `b` (the
/// stream's) that their `DTWAlign.dtw` assigns it, or None where its backtracking left the grid
/// before visiting the element. `b` is not empty.
pub fn dtw_match(a: &[i64], b: &[i64]) -> Vec<Option<usize>> {
    let (m, n) = (a.len(), b.len());
    if m == 0 || n == 0 {
        return vec![None; m];
    }
    let dis = |i: usize, j: usize| (a[i] - b[j]).abs();
    let mut dp = vec![0i64; m * n];
    let mut acc = 0;
    for (j, cell) in dp.iter_mut().take(n).enumerate() {
        acc += dis(0, j);
        *cell = acc;
    }
    for i in 1..m {
        dp[i * n] = dp[(i - 1) * n] + dis(i, 0);
        for j in 1..n {
            let best = dp[(i - 1) * n + j - 1]
                .min(dp[(i - 1) * n + j])
                .min(dp[i * n + j - 1]);
            dp[i * n + j] = best + dis(i, j);
        }
    }
    // Python's negative indices wrap to the last row/column.
    let at =
        |i: i64, j: i64| dp[i.rem_euclid(m as i64) as usize * n + j.rem_euclid(n as i64) as usize];
    let (mut i, mut j) = (m as i64 - 1, n as i64 - 1);
    let mut out = vec![None; m];
    while i >= 0 && j >= 0 {
        // Walking backwards, the first visit of row i carries its last (largest) j.
        out[i as usize].get_or_insert(j as usize);
        let left = if j >= 1 { at(i, j - 1) } else { i64::MAX };
        let up = if i >= 1 { at(i - 1, j) } else { i64::MAX };
        let diag = at(i - 1, j - 1);
        if diag <= up && diag <= left {
            i -= 1;
            j -= 1;
        } else if up <= left {
            i -= 1;
        } else {
            j -= 1;
        }
    }
    out
}

/// A sample as aligned to one IMU row (None: the stream is missing there).
type Aligned = Option<(i64, Vec<f64>)>;

struct RefStream {
    name: String,
    /// Frame channels of the values (empty for the camera).
    channels: Vec<usize>,
    relative: bool,
    first: Option<Vec<f64>>,
    /// Samples not yet aligned, in stamp order.
    pending: VecDeque<(i64, Vec<f64>)>,
    first_sec: Option<i64>,
    last_t: Option<i64>,
    count: u64,
    /// Aligned samples waiting to be joined to IMU rows (by position).
    aligned: VecDeque<Aligned>,
    /// IMU rows it missed before its first second (the shift of step 4).
    head_rows: u64,
    spec: StreamSpec,
}

impl RefStream {
    fn new(spec: StreamSpec) -> Self {
        Self {
            name: spec.name.clone(),
            channels: spec.channels.clone(),
            relative: spec.relative,
            first: None,
            pending: VecDeque::new(),
            first_sec: None,
            last_t: None,
            count: 0,
            aligned: VecDeque::new(),
            head_rows: 0,
            spec,
        }
    }

    fn add(&mut self, t_ns: i64, values: &[f64]) {
        let mut v = values.to_vec();
        if self.relative {
            let first = self.first.get_or_insert_with(|| v.clone());
            for (x, f) in v.iter_mut().zip(first.iter()) {
                *x -= f;
            }
        }
        self.first_sec.get_or_insert(second(t_ns));
        self.last_t = Some(t_ns);
        self.count += 1;
        self.pending.push_back((t_ns, v));
    }

    /// Whether second `s` of the IMU can be aligned for this stream.
    fn ready_for(&self, s: i64, eof: bool) -> bool {
        eof || self.first_sec.is_some_and(|f| s < f) || self.last_t.is_some_and(|t| second(t) > s)
    }
}

/// The reference synchroniser of one log.
pub struct ReferenceSync {
    /// The IMU: its samples are the rows.
    imu: RefStream,
    imu_index: usize,
    /// The other streams, by their index in the specs; the IMU's slot is None.
    others: Vec<Option<RefStream>>,
    camera: RefStream,
    /// IMU rows (stamp, values) waiting for the other streams' aligned samples.
    rows: VecDeque<(i64, Vec<f64>)>,
    next_row: u64,
    t0: Option<i64>,
    t_last: Option<i64>,
    frames_out: u64,
    frames_valid: u64,
    warnings: Vec<String>,
}

impl ReferenceSync {
    /// The IMU is the stream of `gyro_x` (else the first stream).
    pub fn new(specs: Vec<StreamSpec>) -> Self {
        let gyro = mcrl_schemas::channels::channel_index("gyro_x");
        let imu_index = specs
            .iter()
            .position(|s| gyro.is_some_and(|g| s.channels.contains(&g)))
            .unwrap_or(0);
        let mut imu = None;
        let mut others = Vec::with_capacity(specs.len());
        for (i, spec) in specs.into_iter().enumerate() {
            if i == imu_index {
                imu = Some(RefStream::new(spec));
                others.push(None);
            } else {
                others.push(Some(RefStream::new(spec)));
            }
        }
        let camera_spec = StreamSpec {
            name: "camera".into(),
            channels: Vec::new(),
            upsampling: mcrl_schemas::Upsampling::ZeroOrderHold,
            relative: false,
        };
        Self {
            imu: imu.unwrap_or_else(|| RefStream::new(camera_spec.clone())),
            imu_index,
            others,
            camera: RefStream::new(camera_spec),
            rows: VecDeque::new(),
            next_row: 0,
            t0: None,
            t_last: None,
            frames_out: 0,
            frames_valid: 0,
            warnings: Vec::new(),
        }
    }

    fn stream(&self, i: usize) -> &RefStream {
        match self.others.get(i) {
            Some(Some(s)) => s,
            _ => &self.imu,
        }
    }

    pub fn t0(&self) -> Option<i64> {
        self.t0
    }

    pub fn t1(&self) -> Option<i64> {
        self.t_last
    }

    pub fn frames_emitted(&self) -> (u64, u64) {
        (self.frames_out, self.frames_valid)
    }

    pub fn silent_streams(&self) -> Vec<&str> {
        std::iter::once(&self.imu)
            .chain(self.others.iter().flatten())
            .filter(|s| s.count == 0)
            .map(|s| s.name.as_str())
            .collect()
    }

    /// What the alignment noticed (shifted streams, seconds without samples).
    pub fn take_warnings(&mut self) -> Vec<String> {
        std::mem::take(&mut self.warnings)
    }

    pub fn check(&self, stream: usize, t_ns: i64, values: &[f64]) -> Result<(), SampleError> {
        let s = self.stream(stream);
        check_sample(&s.spec, s.last_t, t_ns, values)
    }

    pub fn push(
        &mut self,
        stream: usize,
        t_ns: i64,
        values: &[f64],
        out: &mut Vec<Frame>,
    ) -> Result<(), SampleError> {
        self.check(stream, t_ns, values)?;
        if stream == self.imu_index {
            self.t0.get_or_insert(t_ns);
            self.imu.add(t_ns, values);
        } else if let Some(Some(s)) = self.others.get_mut(stream) {
            s.add(t_ns, values);
        }
        self.advance(false, out);
        Ok(())
    }

    pub fn push_camera(&mut self, t_ns: i64) {
        if self.camera.last_t.is_some_and(|last| t_ns <= last) {
            return;
        }
        self.camera.add(t_ns, &[]);
    }

    pub fn finish(&mut self, out: &mut Vec<Frame>) {
        self.advance(true, out);
    }

    /// Aligns every IMU second that every stream has passed, then joins what it can.
    fn advance(&mut self, eof: bool, out: &mut Vec<Frame>) {
        while let Some(&(t, _)) = self.imu.pending.front() {
            let s = second(t);
            let imu_done = eof || self.imu.last_t.is_some_and(|l| second(l) > s);
            let camera_used = self.camera.count > 0 || !eof;
            let ready = imu_done
                && self.others.iter().flatten().all(|o| o.ready_for(s, eof))
                && (!camera_used || self.camera.ready_for(s, eof));
            if !ready {
                break;
            }
            let mut imu_rows = Vec::new();
            while self
                .imu
                .pending
                .front()
                .is_some_and(|(t, _)| second(*t) == s)
            {
                if let Some(row) = self.imu.pending.pop_front() {
                    imu_rows.push(row);
                }
            }
            let ns: Vec<i64> = imu_rows.iter().map(|(t, _)| t.rem_euclid(NS)).collect();
            let mut warnings = Vec::new();
            for o in self.others.iter_mut().flatten() {
                align_second(o, s, &ns, eof, &mut warnings);
            }
            if camera_used {
                align_second(&mut self.camera, s, &ns, eof, &mut warnings);
            }
            for w in warnings {
                if self.warnings.len() < MAX_WARNINGS {
                    self.warnings.push(w);
                }
            }
            self.rows.extend(imu_rows);
            self.join(out);
        }
        if eof {
            // Rows left without a sample of some stream are their NaN rows: dropped.
            self.rows.clear();
        }
    }

    /// Joins IMU rows with the streams' aligned samples by position; every 10th row is a frame.
    fn join(&mut self, out: &mut Vec<Frame>) {
        let camera_used = self.camera.count > 0;
        loop {
            if self.rows.is_empty()
                || self.others.iter().flatten().any(|o| o.aligned.is_empty())
                || (camera_used && self.camera.aligned.is_empty())
            {
                return;
            }
            let Some((t_ns, imu_values)) = self.rows.pop_front() else {
                return;
            };
            let mut values = [0f64; N_CHANNELS];
            for (k, &c) in self.imu.channels.iter().enumerate() {
                values[c] = imu_values.get(k).copied().unwrap_or(f64::NAN);
            }
            let mut valid = true;
            for o in self.others.iter_mut().flatten() {
                match o.aligned.pop_front().flatten() {
                    Some((_, v)) => {
                        for (k, &c) in o.channels.iter().enumerate() {
                            values[c] = v.get(k).copied().unwrap_or(f64::NAN);
                        }
                    }
                    None => valid = false,
                }
            }
            let camera_ns = if camera_used {
                match self.camera.aligned.pop_front().flatten() {
                    Some((t, _)) => Some(t),
                    None => {
                        valid = false;
                        None
                    }
                }
            } else {
                None
            };
            let row = self.next_row;
            self.next_row += 1;
            if !row.is_multiple_of(KEEP_EVERY) {
                continue;
            }
            values[CH_BRAKE_ON] =
                f64::from(u8::from(values[CH_CTRL_BRAKE] > f64::from(ON_THRESHOLD)));
            values[CH_THROTTLE_ON] =
                f64::from(u8::from(values[CH_CTRL_THROTTLE] > f64::from(ON_THRESHOLD)));
            out.push(Frame {
                index: row / KEEP_EVERY,
                t_ns,
                values: values.map(|v| v as f32),
                valid,
                camera_ns,
            });
            self.t_last = Some(t_ns);
            self.frames_out += 1;
            self.frames_valid += u64::from(valid);
        }
    }
}

/// Appends `o`'s aligned samples for IMU second `s` (nanoseconds `ns`) to its queue.
fn align_second(o: &mut RefStream, s: i64, ns: &[i64], eof: bool, warnings: &mut Vec<String>) {
    // Their alignment only visits the IMU's seconds: the stream's samples of seconds the IMU
    // does not have are never used.
    while o.pending.front().is_some_and(|(t, _)| second(*t) < s) {
        o.pending.pop_front();
    }
    let Some(first) = o.first_sec else {
        return;
    };
    if s < first {
        if o.head_rows == 0 {
            warnings.push(format!(
                "{} starts in a later second ({first}) than the IMU ({s}): like the reference code, its samples are joined to the IMU rows by position, i.e. shifted earlier by the IMU rows of the seconds before",
                o.name
            ));
        }
        o.head_rows += ns.len() as u64;
        return;
    }
    let mut samples = Vec::new();
    while o.pending.front().is_some_and(|(t, _)| second(*t) == s) {
        if let Some(x) = o.pending.pop_front() {
            samples.push(x);
        }
    }
    if samples.is_empty() {
        let after_end = eof && o.last_t.is_none_or(|t| second(t) < s);
        if !after_end {
            warnings.push(format!(
                "{} has no sample in second {s} of its span (the reference code stops there); the IMU rows of that second are kept with {} missing",
                o.name, o.name
            ));
            o.aligned.extend(std::iter::repeat_n(None, ns.len()));
        }
        return;
    }
    let theirs: Vec<i64> = samples.iter().map(|(t, _)| t.rem_euclid(NS)).collect();
    for j in dtw_match(ns, &theirs).into_iter().flatten() {
        o.aligned.push_back(Some(samples[j].clone()));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mcrl_schemas::channels::channel_index;
    use mcrl_schemas::Upsampling;

    fn spec(name: &str, channels: &[&str]) -> StreamSpec {
        StreamSpec {
            name: name.into(),
            channels: channels.iter().map(|c| channel_index(c).unwrap()).collect(),
            upsampling: Upsampling::Linear,
            relative: false,
        }
    }

    #[test]
    fn dtw_matches_by_hand() {
        // Their docstring case: every row is matched (to one of the equal values).
        assert!(dtw_match(&[0, 1, 2, 3, 4, 5], &[1, 1, 1, 1, 1])
            .iter()
            .all(Option::is_some));
        // Nearest-neighbour-like on a fast and a slow stream.
        let imu: Vec<i64> = (0..8).map(|k| k * 10).collect();
        assert_eq!(
            dtw_match(&imu, &[5, 42, 70]),
            vec![
                Some(0),
                Some(0),
                Some(0),
                Some(1),
                Some(1),
                Some(1),
                Some(2),
                Some(2)
            ]
        );
        // A single sample: the wrapped diagonal (below) already leaves the grid at row 1.
        assert_eq!(dtw_match(&[3, 9], &[4]), vec![None, Some(0)]);
    }

    #[test]
    fn dtw_reproduces_the_wrapped_index_of_their_backtracking() {
        // At j = 0 their `lu` reads dp[i-1][-1], the last column. Here it is cheaper than
        // going up, so the path leaves the grid at row 1 and row 0 gets no sample.
        let a = [0, 1, 2];
        let b = [2];
        // dp (one column) = [2, 3, 3]; at (2, 0): up = 3, left = inf, diag = dp[1][-1] = 3
        // → diag (3 <= 3), i = 1, j = -1: stop. Rows 0 and 1 are never visited.
        assert_eq!(dtw_match(&a, &b), vec![None, None, Some(0)]);
    }

    #[test]
    fn rows_are_imu_stamps_every_tenth_with_position_joined_streams() {
        let mut r = ReferenceSync::new(vec![
            spec(
                "/imu",
                &[
                    "gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z",
                ],
            ),
            spec("/rpm", &["rpm_fl"]),
        ]);
        let mut out = Vec::new();
        // IMU at 400 Hz from 10.0 s to 13.0 s; rpm at 50 Hz from 11.0 s (a later second).
        let mut events: Vec<(i64, usize)> = Vec::new();
        for k in 0..1200 {
            events.push((10 * NS + k * 2_500_000, 0));
        }
        for k in 0..100 {
            events.push((11 * NS + k * 20_000_000, 1));
        }
        events.sort();
        for (t, s) in events {
            let v: Vec<f64> = if s == 0 {
                vec![t as f64 / 1e9; 6]
            } else {
                vec![(t / 1_000_000) as f64]
            };
            r.push(s, t, &v, &mut out).unwrap();
        }
        r.finish(&mut out);
        // Rows 0, 10, 20, … at the IMU's stamps.
        assert!(out.len() > 40);
        assert_eq!(out[0].t_ns, 10 * NS);
        assert_eq!(out[1].t_ns - out[0].t_ns, 25_000_000);
        // rpm starts a second after the IMU: joined by position, row 0 takes the rpm sample
        // aligned to the first IMU row of second 11 (400 rows later): 11.000 s.
        let rpm = channel_index("rpm_fl").unwrap();
        assert_eq!(out[0].values[rpm], 11_000.0);
        assert!(r.take_warnings().iter().any(|w| w.contains("later second")));
        // The rpm samples run out 400 IMU rows before the IMU does: those rows are dropped.
        assert_eq!(out.len(), (1200 - 400) / 10);
        assert!(out.iter().all(|f| f.valid));
    }
}
