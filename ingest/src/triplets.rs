//! Triplets (SPEC §4): 240-frame windows every `stride` frames, each paired with the first camera
//! frame at or after its start (plus `image_offset_s`) and no more than one camera period later.
//! Under `--sync reference` the frames carry the camera stamp the reference alignment gave them,
//! and a window takes the image of its frame at `image_offset_s` (the reference code's
//! `data.iloc[n_his]`, 4 s) instead. Windows with an invalid frame or without an image are
//! dropped and counted. Camera frames are held undecoded only while a window that may choose
//! them is still open.
//!
//! Under [`WindowCount::Authors`] a window is settled (kept or dropped, and counted) only once
//! the next window has completed too, so the last window that fits is never settled: a log
//! gives `(F − 240) // stride` windows as the authors' `OneBag` counts them.

use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;

use arrow::array::{
    ArrayRef, BinaryBuilder, FixedSizeListArray, Float32Array, Int32Array, Int64Array, RecordBatch,
    StringArray,
};
use arrow::datatypes::{DataType, Field};
use mcrl_schemas::channels::{
    ACTION_CHANNELS, CH_ACCEL_Z, CH_BRAKE_ON, CH_POS, CH_STEER_CMD, CH_THROTTLE_CMD, FRAME_STEP_NS,
    N_CHANNELS, STATE_CHANNELS,
};
use mcrl_schemas::tables::{triplet_id, triplets_schema, SUMMARY_COLUMNS};

use crate::observation::CameraFrame;
use crate::sync::{Frame, SyncMode, SyncParams, WindowCount};

/// A complete window: its place in the log and its frames, what its triplet row stores
/// besides the image.
pub struct Window {
    pub index: u64,
    pub start_frame: u64,
    pub t_start_ns: i64,
    /// The last frame's stamp plus one frame period.
    pub t_end_ns: i64,
    pub image_target_ns: i64,
    /// `window_frames × 27` values, frame-major.
    pub values: Vec<f32>,
}

/// A complete window and the camera frame chosen for it, before the image is made.
///
/// They part once the image is made: the frame's bytes are a slice of a decompressed chunk
/// of about 1 MB, which stays in memory as long as any slice of it does, and a triplet row
/// waits for a batch of 32.
pub struct CompleteWindow {
    pub window: Window,
    pub camera: Arc<CameraFrame>,
}

/// Counts of what the assembler dropped.
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct WindowCounts {
    pub complete: u64,
    pub dropped_invalid: u64,
    pub dropped_no_image: u64,
}

/// Turns the stream of 40 Hz frames and camera frames into complete windows.
pub struct WindowAssembler {
    window: usize,
    stride: usize,
    offset_ns: i64,
    t0: Option<i64>,
    frames: VecDeque<Frame>,
    early_camera: VecDeque<Arc<CameraFrame>>,
    assigned: BTreeMap<u64, Arc<CameraFrame>>,
    next_unassigned: u64,
    last_camera_ns: Option<i64>,
    intervals: Vec<i64>,
    /// Reference sync: images chosen by the stamp their frame carries.
    by_stamp: bool,
    offset_frames: usize,
    by_stamp_camera: BTreeMap<i64, Arc<CameraFrame>>,
    /// [`WindowCount::Authors`]: the last complete window, settled when the next completes.
    hold_last: bool,
    pending: Option<Outcome>,
    pub counts: WindowCounts,
}

/// What became of a window, before it is counted.
enum Outcome {
    Kept(Box<CompleteWindow>),
    DroppedInvalid,
    DroppedNoImage,
}

/// Camera frames held before the grid start is known.
const EARLY_CAMERA_CAP: usize = 64;
/// Intervals kept to estimate the camera period.
const INTERVAL_SAMPLES: usize = 256;
/// Reference sync: camera frames older than the newest by this much are forgotten.
const CAMERA_HORIZON_NS: i64 = 8_000_000_000;

impl WindowAssembler {
    pub fn new(params: &SyncParams) -> WindowAssembler {
        WindowAssembler {
            window: params.window_frames,
            stride: params.stride_frames.max(1),
            offset_ns: (params.image_offset_s * 1e9).round() as i64,
            t0: None,
            frames: VecDeque::with_capacity(params.window_frames + 1),
            early_camera: VecDeque::new(),
            assigned: BTreeMap::new(),
            next_unassigned: 0,
            last_camera_ns: None,
            intervals: Vec::new(),
            by_stamp: params.sync == SyncMode::Reference,
            offset_frames: ((params.image_offset_s * 40.0).round() as usize)
                .min(params.window_frames.saturating_sub(1)),
            by_stamp_camera: BTreeMap::new(),
            hold_last: params.window_count == WindowCount::Authors,
            pending: None,
            counts: WindowCounts::default(),
        }
    }

    fn target_ns(&self, t0: i64, w: u64) -> i64 {
        t0 + w as i64 * self.stride as i64 * FRAME_STEP_NS + self.offset_ns
    }

    /// The estimated camera period: the median interval between camera stamps.
    pub fn camera_period_ns(&self) -> Option<i64> {
        if self.intervals.is_empty() {
            return None;
        }
        let mut sorted = self.intervals.clone();
        sorted.sort_unstable();
        Some(sorted[sorted.len() / 2])
    }

    /// Sets the grid start once the resampler knows it.
    pub fn set_t0(&mut self, t0: i64) {
        if self.t0.is_some() {
            return;
        }
        self.t0 = Some(t0);
        for frame in std::mem::take(&mut self.early_camera) {
            self.assign(frame);
        }
    }

    /// Offers a camera frame (in stamp order).
    pub fn push_camera(&mut self, frame: CameraFrame) {
        if let Some(last) = self.last_camera_ns {
            if frame.stamp_ns > last && self.intervals.len() < INTERVAL_SAMPLES {
                self.intervals.push(frame.stamp_ns - last);
            }
        }
        self.last_camera_ns = Some(frame.stamp_ns);
        let frame = Arc::new(frame);
        if self.by_stamp {
            // Frames trail the camera by the reference alignment's lag (about a second); a
            // camera frame this much older than the newest can no longer be chosen unless a
            // stream has not started, and holding it then would grow with the log.
            let horizon = frame.stamp_ns - CAMERA_HORIZON_NS;
            self.by_stamp_camera.insert(frame.stamp_ns, frame);
            if self
                .by_stamp_camera
                .first_key_value()
                .is_some_and(|(&t, _)| t < horizon)
            {
                self.by_stamp_camera = self.by_stamp_camera.split_off(&horizon);
            }
            return;
        }
        if self.t0.is_none() {
            if self.early_camera.len() == EARLY_CAMERA_CAP {
                self.early_camera.pop_front();
            }
            self.early_camera.push_back(frame);
        } else {
            self.assign(frame);
        }
    }

    fn assign(&mut self, frame: Arc<CameraFrame>) {
        let Some(t0) = self.t0 else { return };
        while self.target_ns(t0, self.next_unassigned) <= frame.stamp_ns {
            self.assigned
                .insert(self.next_unassigned, Arc::clone(&frame));
            self.next_unassigned += 1;
        }
    }

    /// Adds the next frame; returns the window it settles as kept, if any: the one it
    /// completes, or under [`WindowCount::Authors`] the one before.
    pub fn push_frame(&mut self, frame: Frame) -> Option<CompleteWindow> {
        let outcome = self.judge_frame(frame)?;
        let outcome = if self.hold_last {
            self.pending.replace(outcome)?
        } else {
            outcome
        };
        match outcome {
            Outcome::Kept(w) => {
                self.counts.complete += 1;
                Some(*w)
            }
            Outcome::DroppedInvalid => {
                self.counts.dropped_invalid += 1;
                None
            }
            Outcome::DroppedNoImage => {
                self.counts.dropped_no_image += 1;
                None
            }
        }
    }

    /// Adds the next frame; what became of the window it completes, if any (uncounted).
    fn judge_frame(&mut self, frame: Frame) -> Option<Outcome> {
        if self.frames.len() == self.window {
            self.frames.pop_front();
        }
        let end = frame.index + 1;
        self.frames.push_back(frame);
        if (end as usize) < self.window || !(end as usize - self.window).is_multiple_of(self.stride)
        {
            if self.by_stamp {
                self.forget_old_cameras();
            }
            return None;
        }
        let start_frame = end - self.window as u64;
        let w = start_frame / self.stride as u64;
        if self.by_stamp {
            return self.window_by_stamp(w, start_frame);
        }
        let camera = self.assigned.remove(&w);
        // Windows before this one can no longer complete; forget their images.
        self.assigned.retain(|&k, _| k > w);
        if self.frames.iter().any(|f| !f.valid) {
            return Some(Outcome::DroppedInvalid);
        }
        let t0 = self.t0.unwrap_or(self.frames[0].t_ns);
        let target = self.target_ns(t0, w);
        let period = self.camera_period_ns().unwrap_or(100_000_000);
        let camera = match camera {
            Some(c) if c.stamp_ns - target <= period => c,
            _ => return Some(Outcome::DroppedNoImage),
        };
        Some(self.complete_window(w, start_frame, target, camera))
    }

    /// The window over the frames held now, with its image.
    fn complete_window(
        &self,
        index: u64,
        start_frame: u64,
        image_target_ns: i64,
        camera: Arc<CameraFrame>,
    ) -> Outcome {
        let mut values = Vec::with_capacity(self.window * N_CHANNELS);
        for f in &self.frames {
            values.extend_from_slice(&f.values);
        }
        let window = Window {
            index,
            start_frame,
            t_start_ns: self.frames[0].t_ns,
            t_end_ns: self.frames[self.frames.len() - 1].t_ns + FRAME_STEP_NS,
            image_target_ns,
            values,
        };
        Outcome::Kept(Box::new(CompleteWindow { window, camera }))
    }

    /// Camera frames no open window can still choose under the reference sync: stamps below
    /// the one aligned to the image frame of the oldest window that may still complete (the
    /// aligned stamps never decrease).
    fn forget_old_cameras(&mut self) {
        let keep_from = self
            .frames
            .get(self.offset_frames)
            .or(self.frames.back())
            .and_then(|f| f.camera_ns);
        if let Some(t) = keep_from {
            self.by_stamp_camera = self.by_stamp_camera.split_off(&t);
        }
    }

    /// A complete window under the reference sync: its image is the camera frame aligned to
    /// its frame at the image offset.
    fn window_by_stamp(&mut self, w: u64, start_frame: u64) -> Option<Outcome> {
        let wanted = self
            .frames
            .get(self.offset_frames)
            .and_then(|f| f.camera_ns);
        let camera = wanted.and_then(|t| self.by_stamp_camera.get(&t).cloned());
        self.forget_old_cameras();
        if self.frames.iter().any(|f| !f.valid) {
            return Some(Outcome::DroppedInvalid);
        }
        let Some(camera) = camera else {
            return Some(Outcome::DroppedNoImage);
        };
        Some(self.complete_window(w, start_frame, camera.stamp_ns, camera))
    }
}

/// The SQL summary columns of a window, in `SUMMARY_COLUMNS` order.
pub fn summarize(values: &[f32], frames: usize) -> [f32; SUMMARY_COLUMNS.len()] {
    let ch = |f: usize, c: usize| f64::from(values[f * N_CHANNELS + c]);
    let mean = |c: usize| (0..frames).map(|f| ch(f, c)).sum::<f64>() / frames as f64;
    let std = |c: usize| {
        let m = mean(c);
        ((0..frames).map(|f| (ch(f, c) - m).powi(2)).sum::<f64>() / frames as f64).sqrt()
    };
    let dt = FRAME_STEP_NS as f64 / 1e9;
    let speeds: Vec<f64> = (1..frames)
        .map(|f| {
            CH_POS
                .map(|c| (ch(f, c) - ch(f - 1, c)).powi(2))
                .sum::<f64>()
                .sqrt()
                / dt
        })
        .collect();
    let speed_mean = speeds.iter().sum::<f64>() / speeds.len().max(1) as f64;
    let speed_max = speeds.iter().cloned().fold(0.0, f64::max);
    let gyro_mag_mean = (0..frames)
        .map(|f| (2..5).map(|c| ch(f, c).powi(2)).sum::<f64>().sqrt())
        .sum::<f64>()
        / frames as f64;
    let shock_std = (12..16).map(std).sum::<f64>() / 4.0;
    let steer_abs = (0..frames).map(|f| ch(f, CH_STEER_CMD).abs()).sum::<f64>() / frames as f64;
    [
        speed_mean,
        speed_max,
        std(CH_ACCEL_Z),
        gyro_mag_mean,
        shock_std,
        mean(CH_THROTTLE_CMD),
        steer_abs,
        mean(CH_BRAKE_ON),
    ]
    .map(|v| v as f32)
}

/// A triplet ready to be written.
pub struct TripletRow {
    pub window: Window,
    pub image_t_ns: i64,
    pub jpeg: Vec<u8>,
    pub width: u32,
    pub height: u32,
}

fn fixed_list(values: Vec<f32>, len: i32) -> Result<ArrayRef, arrow::error::ArrowError> {
    let field = Arc::new(Field::new("item", DataType::Float32, false));
    Ok(Arc::new(FixedSizeListArray::try_new(
        field,
        len,
        Arc::new(Float32Array::from(values)),
        None,
    )?))
}

/// Builds a triplets batch (contract schema) from rows.
pub fn triplets_batch(
    log_id: &str,
    rows: &[TripletRow],
    window_frames: usize,
) -> Result<RecordBatch, arrow::error::ArrowError> {
    let n = rows.len();
    let mut state = Vec::with_capacity(n * window_frames * STATE_CHANNELS.len());
    let mut action = Vec::with_capacity(n * window_frames * ACTION_CHANNELS.len());
    let mut images = BinaryBuilder::with_capacity(n, rows.iter().map(|r| r.jpeg.len()).sum());
    let mut summaries: Vec<Vec<f32>> = vec![Vec::with_capacity(n); SUMMARY_COLUMNS.len()];
    for row in rows {
        for f in 0..window_frames {
            let frame = &row.window.values[f * N_CHANNELS..(f + 1) * N_CHANNELS];
            state.extend_from_slice(&frame[STATE_CHANNELS]);
            action.extend_from_slice(&frame[ACTION_CHANNELS]);
        }
        images.append_value(&row.jpeg);
        for (k, v) in summarize(&row.window.values, window_frames)
            .iter()
            .enumerate()
        {
            summaries[k].push(*v);
        }
    }
    let mut columns: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(
            rows.iter()
                .map(|r| triplet_id(log_id, r.window.start_frame as usize)),
        )),
        Arc::new(StringArray::from_iter_values(rows.iter().map(|_| log_id))),
        Arc::new(Int32Array::from_iter_values(
            rows.iter().map(|r| r.window.index as i32),
        )),
        Arc::new(Int64Array::from_iter_values(
            rows.iter().map(|r| r.window.start_frame as i64),
        )),
        Arc::new(Int64Array::from_iter_values(
            rows.iter().map(|r| r.window.t_start_ns),
        )),
        Arc::new(Int64Array::from_iter_values(
            rows.iter().map(|r| r.window.t_end_ns),
        )),
        Arc::new(Int64Array::from_iter_values(
            rows.iter().map(|r| r.image_t_ns),
        )),
        Arc::new(images.finish()),
        Arc::new(Int32Array::from_iter_values(
            rows.iter().map(|r| r.width as i32),
        )),
        Arc::new(Int32Array::from_iter_values(
            rows.iter().map(|r| r.height as i32),
        )),
        fixed_list(state, (window_frames * STATE_CHANNELS.len()) as i32)?,
        fixed_list(action, (window_frames * ACTION_CHANNELS.len()) as i32)?,
    ];
    for values in summaries {
        columns.push(Arc::new(Float32Array::from(values)));
    }
    RecordBatch::try_new(triplets_schema(), columns)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(index: u64, valid: bool) -> Frame {
        let mut values = [0.0; N_CHANNELS];
        values[CH_POS.start] = index as f32 * 0.025; // 1 m/s along x
        values[CH_THROTTLE_CMD] = 0.5;
        Frame {
            index,
            t_ns: index as i64 * FRAME_STEP_NS,
            values,
            valid,
            camera_ns: None,
        }
    }

    fn camera(stamp_ns: i64) -> CameraFrame {
        CameraFrame {
            stamp_ns,
            offset: 0,
            width: None,
            height: None,
            step: None,
            encoding: None,
            format: Some("jpeg".into()),
            data: bytes::Bytes::new(),
        }
    }

    #[test]
    fn windows_every_stride_with_the_first_image_at_or_after_the_start() {
        let mut a = WindowAssembler::new(&SyncParams::default());
        a.set_t0(0);
        let mut windows = Vec::new();
        let mut next_cam = 30_000_000i64; // 10 Hz camera, offset by 30 ms
        for f in 0..(240 + 80 * 3) {
            let t = f as i64 * FRAME_STEP_NS;
            while next_cam <= t {
                a.push_camera(camera(next_cam));
                next_cam += 100_000_000;
            }
            windows.extend(a.push_frame(frame(f, true)));
        }
        assert_eq!(windows.len(), 4);
        assert_eq!(windows[1].window.start_frame, 80);
        assert_eq!(windows[1].window.t_start_ns, 80 * FRAME_STEP_NS);
        // Window 1 starts at 2.0 s; the first camera stamp ≥ 2.0 s is 2.03 s.
        assert_eq!(windows[1].camera.stamp_ns, 2_030_000_000);
        let s = summarize(&windows[0].window.values, 240);
        assert!((s[0] - 1.0).abs() < 1e-3, "speed {}", s[0]);
        assert!((s[5] - 0.5).abs() < 1e-6);
    }

    #[test]
    fn invalid_frames_and_missing_images_drop_windows() {
        let mut a = WindowAssembler::new(&SyncParams::default());
        a.set_t0(0);
        for t in (0..3_000_000_000i64).step_by(100_000_000) {
            a.push_camera(camera(t));
        }
        let mut kept = 0;
        for f in 0..(240 + 80 * 4) {
            // A bad frame at 250 kills windows 1, 2 and 3 (start 80, 160, 240).
            kept += a.push_frame(frame(f, f != 250)).is_some() as u32;
        }
        assert_eq!(a.counts.dropped_invalid, 3);
        // The camera stopped at 2.9 s: window 4 (start 8 s) has no image... and window 0 does.
        assert_eq!(kept, 1);
        assert_eq!(a.counts.dropped_no_image, 1);
    }

    #[test]
    fn the_reference_sync_picks_the_image_aligned_to_the_frame_at_the_offset() {
        let params = SyncParams {
            sync: SyncMode::Reference,
            stride_frames: 10,
            image_offset_s: 4.0,
            ..SyncParams::default()
        };
        let mut a = WindowAssembler::new(&params);
        a.set_t0(0);
        let mut windows = Vec::new();
        let cam = |f: u64| (f / 4) as i64 * 100_000_000 + 7; // a camera stamp per 4 frames
        for f in 0..300u64 {
            if f % 4 == 0 {
                a.push_camera(camera(cam(f)));
            }
            let mut fr = frame(f, true);
            fr.camera_ns = Some(cam(f));
            windows.extend(a.push_frame(fr));
        }
        // Windows at 0, 10, …, 60 (ending at 239 … 299).
        assert_eq!(windows.len(), 7);
        for CompleteWindow { window: w, camera } in &windows {
            assert_eq!(
                camera.stamp_ns,
                cam(w.start_frame + 160),
                "window {}",
                w.index
            );
            assert_eq!(w.t_end_ns, (w.start_frame as i64 + 240) * FRAME_STEP_NS);
        }
        // Only the cameras that open windows may still choose are held.
        assert!(a.by_stamp_camera.len() < 30, "{}", a.by_stamp_camera.len());
    }

    /// Runs `frames` frames (frame `bad` invalid) through an assembler with a 10 Hz camera;
    /// returns the windows kept and the counts.
    fn run_log(params: &SyncParams, frames: u64, bad: Option<u64>) -> (Vec<u64>, WindowCounts) {
        let mut a = WindowAssembler::new(params);
        a.set_t0(0);
        let mut next_cam = 0i64;
        let mut kept = Vec::new();
        for f in 0..frames {
            let t = f as i64 * FRAME_STEP_NS;
            while next_cam <= t + 7 * FRAME_STEP_NS {
                a.push_camera(camera(next_cam));
                next_cam += 100_000_000;
            }
            if let Some(w) = a.push_frame(frame(f, Some(f) != bad)) {
                kept.push(w.window.start_frame);
            }
        }
        (kept, a.counts.clone())
    }

    #[test]
    fn the_authors_count_leaves_out_the_last_window_that_fits() {
        let fit = SyncParams {
            stride_frames: 10,
            ..SyncParams::default()
        };
        let authors = SyncParams {
            window_count: WindowCount::Authors,
            ..fit.clone()
        };
        // F − 240 divisible by 10 (250, 300, 240) and not (255, 249, 299); 239 is too short.
        for (frames, ours, theirs) in [
            (250u64, 2u64, 1u64),
            (255, 2, 1),
            (300, 7, 6),
            (299, 6, 5),
            (249, 1, 0),
            (240, 1, 0),
            (239, 0, 0),
        ] {
            // The authors' utils/dataset.py: (rows − n_his − n_future) // sparse_factor.
            let formula = (frames as i64 - 160 - 80).div_euclid(10).max(0) as u64;
            assert_eq!(theirs, formula, "F = {frames}");
            let n = |p: &SyncParams| p.window_count.windows(frames as usize, 240, 10) as u64;
            assert_eq!((n(&fit), n(&authors)), (ours, theirs), "F = {frames}");
            let (kept, counts) = run_log(&fit, frames, None);
            assert_eq!(kept.len() as u64, ours, "F = {frames}: {kept:?}");
            assert_eq!(counts.complete, ours);
            let (kept, counts) = run_log(&authors, frames, None);
            assert_eq!(kept.len() as u64, theirs, "F = {frames}: {kept:?}");
            assert_eq!(counts.complete, theirs);
            // The windows kept are the first ones, in order.
            assert_eq!(kept, (0..theirs).map(|w| w * 10).collect::<Vec<_>>());
        }
        // Dropped windows count as windows: a bad frame at 285 is in the windows starting at 50
        // and 60 (F = 300); the authors' count settles only those starting at 0 … 50, so one
        // of them is dropped.
        let (kept, counts) = run_log(&authors, 300, Some(285));
        assert_eq!(kept.len(), 5);
        assert_eq!(counts.dropped_invalid, 1);
        assert_eq!(
            counts.complete + counts.dropped_invalid + counts.dropped_no_image,
            (300 - 240) / 10
        );
        let (kept, counts) = run_log(&fit, 300, Some(285));
        assert_eq!((kept.len(), counts.dropped_invalid), (5, 2));
        // The last window alone bad: left out by the authors' count, so not counted at all.
        let (kept, counts) = run_log(&authors, 300, Some(60 + 239));
        assert_eq!((kept.len(), counts.dropped_invalid), (6, 0));
    }

    #[test]
    fn batches_follow_the_contract_schema() {
        let mut a = WindowAssembler::new(&SyncParams::default());
        a.set_t0(0);
        a.push_camera(camera(0));
        a.push_camera(camera(100_000_000));
        let mut window = None;
        for f in 0..240 {
            window = window.or(a.push_frame(frame(f, true)));
        }
        let row = TripletRow {
            window: window.unwrap().window,
            image_t_ns: 0,
            jpeg: vec![1, 2, 3],
            width: 448,
            height: 112,
        };
        let batch = triplets_batch("20210910_13", &[row], 240).unwrap();
        assert_eq!(batch.num_rows(), 1);
        assert_eq!(batch.schema(), triplets_schema());
        let ids = batch
            .column(0)
            .as_any()
            .downcast_ref::<StringArray>()
            .unwrap();
        assert_eq!(ids.value(0), "20210910_13:0");
    }
}
