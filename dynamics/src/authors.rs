//! The MCRL4OR authors' Task-2 sampling (issue 26 item 4), as their code does it rather than as
//! the paper's text describes it: `exp.py` `EXP.data_preprocess` in github 1uciusy/CLIP4OR,
//! branch MCRL4OR, read there and written here from its description (SPEC §8).
//!
//! Their sample is one whole 6 s triplet window, 240 frames at 40 Hz (`utils/dataset.py`:
//! `n_his=160, n_future=80`), in SPEC §2 channel order (the same as theirs after the two time
//! stamp columns). They then:
//! 1. "down-sample to 10 Hz by averaging every 4 frames" with `s.reshape((b, 4, -1, n))
//!    .mean(1)`. That reshape does not group 4 *neighbouring* frames: it cuts the window into 4
//!    consecutive blocks of 60 frames and averages across blocks, so step `j` (0..60) is the
//!    mean of frames `j, j + 60, j + 120, j + 180` — frames 1.5 s apart. [`ten_hz`] does
//!    exactly that.
//! 2. difference the position channels (16–18) along the 60 steps, step 0 becoming 0;
//! 3. standardise every channel by the mean and the unbiased std of the first 40 steps (the
//!    "history"), the std floored at 1;
//! 4. take the history (steps 0..40, of which the Informer's encoder reads 20..40), the decoder
//!    actions (steps 39..59, channels 0–1) and the target (steps 40..60, the 7 pose channels
//!    16–22).
//!
//! Because of step 1 every "history" step already averages frames of the future (step 39 takes
//! frame 219 of 240), and the frozen encoder of their fine-tuning sees the whole 6 s window
//! (`pretrain(data, finetune=True)` feeds `data[0]` entire, with the image, and returns the
//! pre-projector features). The paper's text, which `mcrl dynamics` follows by default, gives
//! the predictor and the encoder the history only.

use std::ops::Range;

use crate::error::DynError;

/// Frames of one sample: the 6 s triplet window (their `n_his + n_future` = 160 + 80).
pub const WINDOW_FRAMES: usize = 240;
/// Blocks the reshape cuts the window into (their `reshape((b, 4, -1, n))`).
pub const BLOCKS: usize = 4;
/// 10 Hz steps of a window.
pub const STEPS: usize = WINDOW_FRAMES / BLOCKS;
/// Steps of "history" (their `s[:, :40]`).
pub const HISTORY_STEPS: usize = 40;
/// Steps predicted (their `s[:, 40:]`).
pub const FUTURE_STEPS: usize = STEPS - HISTORY_STEPS;
/// History steps the Informer's encoder reads in their fine-tuning (`s_train[:, 20:40]`).
pub const ENCODER_STEPS: Range<usize> = 20..HISTORY_STEPS;
/// Channels of a frame (SPEC §2).
pub const CHANNELS: usize = mcrl_schemas::channels::N_CHANNELS;
/// The position channels they difference (`16:19`).
const POSITION: Range<usize> = 16..19;
/// The pose channels of the target (`16:16 + 7`: x y z qx qy qz qw).
const POSE: Range<usize> = 16..23;
/// The action channels (throttle, steer).
const ACTION: Range<usize> = 0..2;

/// `window.reshape((BLOCKS, rows / BLOCKS, channels)).mean(0)` of a row-major `rows ×
/// channels` window: step `j` is the mean of rows `j + b · rows / BLOCKS` for `b` in 0..4.
pub fn ten_hz(window: &[f32], channels: usize) -> Result<Vec<f32>, DynError> {
    if channels == 0 || !window.len().is_multiple_of(channels * BLOCKS) {
        return Err(DynError::Input(format!(
            "the authors' 10 Hz sampling needs a whole number of {BLOCKS}-block windows of {channels} channels, got {} numbers",
            window.len()
        )));
    }
    let steps = window.len() / channels / BLOCKS;
    let block = steps * channels;
    let out = (0..block)
        .map(|i| {
            let sum: f64 = (0..BLOCKS).map(|b| window[b * block + i] as f64).sum();
            (sum / BLOCKS as f64) as f32
        })
        .collect();
    Ok(out)
}

/// One window as the authors' `data_preprocess` leaves it (all standardised by the history's
/// statistics, row-major).
#[derive(Clone, Debug, PartialEq)]
pub struct AuthorsSample {
    /// `HISTORY_STEPS × CHANNELS` (their `s_train`; the encoder reads [`ENCODER_STEPS`]).
    pub history: Vec<f32>,
    /// `FUTURE_STEPS × 2`: steps 39..59 of the action channels (their `action`).
    pub decoder_action: Vec<f32>,
    /// `FUTURE_STEPS × 7`: steps 40..60 of the pose channels, positions differenced (their
    /// `traj_gt`).
    pub target: Vec<f32>,
    /// Per channel: the history's mean and std (floored at 1) that standardised the rest.
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

/// The 60 steps of a 240-frame window after [`ten_hz`] and the position differencing.
pub fn steps(window: &[f32]) -> Result<Vec<f32>, DynError> {
    if window.len() != WINDOW_FRAMES * CHANNELS {
        return Err(DynError::Input(format!(
            "the authors' protocol takes one {WINDOW_FRAMES}-frame window of {CHANNELS} channels, got {} numbers",
            window.len()
        )));
    }
    let mut s = ten_hz(window, CHANNELS)?;
    // From the last step back, so that each difference reads the undifferenced step before.
    for j in (1..STEPS).rev() {
        for c in POSITION {
            s[j * CHANNELS + c] -= s[(j - 1) * CHANNELS + c];
        }
    }
    for c in POSITION {
        s[c] = 0.0;
    }
    Ok(s)
}

/// Mean and unbiased std (floored at 1) per channel over the first `HISTORY_STEPS` steps.
fn history_stats(s: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let n = HISTORY_STEPS as f64;
    (0..CHANNELS)
        .map(|c| {
            let column = || (0..HISTORY_STEPS).map(|j| s[j * CHANNELS + c] as f64);
            let mean = column().sum::<f64>() / n;
            let var = column().map(|v| (v - mean) * (v - mean)).sum::<f64>() / (n - 1.0);
            (mean as f32, var.sqrt().max(1.0) as f32)
        })
        .unzip()
}

/// Rows `rows` of channels `cols` of the 60 steps, standardised by `mean` and `std`.
fn standardised(
    s: &[f32],
    rows: Range<usize>,
    cols: Range<usize>,
    mean: &[f32],
    std: &[f32],
) -> Vec<f32> {
    rows.flat_map(|j| cols.clone().map(move |c| (j, c)))
        .map(|(j, c)| (s[j * CHANNELS + c] - mean[c]) / std[c])
        .collect()
}

/// The authors' `data_preprocess` of one 240-frame window (`240 × 27`, SPEC §2 order).
pub fn preprocess(window: &[f32]) -> Result<AuthorsSample, DynError> {
    let s = steps(window)?;
    if let Some(i) = s.iter().position(|v| !v.is_finite()) {
        return Err(DynError::Input(format!(
            "10 Hz step {} channel {} of the window is not a finite number",
            i / CHANNELS,
            i % CHANNELS
        )));
    }
    let (mean, std) = history_stats(&s);
    Ok(AuthorsSample {
        history: standardised(&s, 0..HISTORY_STEPS, 0..CHANNELS, &mean, &std),
        decoder_action: standardised(&s, HISTORY_STEPS - 1..STEPS - 1, ACTION, &mean, &std),
        target: standardised(&s, HISTORY_STEPS..STEPS, POSE, &mean, &std),
        mean,
        std,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ten_hz_averages_frames_a_quarter_window_apart() {
        // Two channels; channel 0 is the frame index, channel 1 its square.
        let window: Vec<f32> = (0..8).flat_map(|j| [j as f32, (j * j) as f32]).collect();
        let s = ten_hz(&window, 2).unwrap();
        // 8 rows → 4 blocks of 2: step 0 averages rows 0, 2, 4, 6; step 1 rows 1, 3, 5, 7.
        assert_eq!(s, vec![3.0, 14.0, 4.0, 21.0]);
        assert!(ten_hz(&window[..6], 2).is_err());
    }

    #[test]
    fn a_window_of_the_wrong_size_is_refused() {
        let err = preprocess(&vec![0.0; 239 * CHANNELS]).unwrap_err();
        assert!(err.to_string().contains("240-frame window"), "{err}");
    }

    #[test]
    fn positions_are_differenced_and_the_history_standardised() {
        // pos_x grows one metre a frame; everything else is constant.
        let window: Vec<f32> = (0..WINDOW_FRAMES)
            .flat_map(|j| (0..CHANNELS).map(move |c| if c == 16 { j as f32 } else { 0.5 }))
            .collect();
        let s = preprocess(&window).unwrap();
        // 10 Hz step j of pos_x is j + 90, so its differences are 1 except step 0 (0): the
        // history's mean is 39/40, its std below 1 and floored.
        assert!((s.mean[16] - 39.0 / 40.0).abs() < 1e-6);
        assert_eq!(s.std[16], 1.0);
        assert!((s.target[0] - (1.0 - 39.0 / 40.0)).abs() < 1e-6);
        // A constant channel standardises to 0 everywhere.
        assert!(s
            .history
            .iter()
            .skip(3)
            .step_by(CHANNELS)
            .all(|v| *v == 0.0));
        assert_eq!(s.decoder_action.len(), FUTURE_STEPS * 2);
        assert_eq!(s.target.len(), FUTURE_STEPS * 7);
    }

    /// The fixture `tests/dynamics/authors_sampling.py` writes: their `data_preprocess`
    /// recomputed with numpy on a random-walk window.
    #[test]
    fn matches_the_numpy_recomputation() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../tests/parity/fixtures/authors_sampling.json");
        let text = std::fs::read_to_string(&path).unwrap_or_else(|e| {
            panic!(
                "cannot read {} ({e}); run tests/dynamics/authors_sampling.py",
                path.display()
            )
        });
        let fx: serde_json::Value = serde_json::from_str(&text).expect("fixture JSON");
        let field = |k: &str| -> Vec<f32> {
            fx[k]
                .as_array()
                .unwrap_or_else(|| panic!("fixture has no {k}"))
                .iter()
                .map(|v| v.as_f64().unwrap_or(f64::NAN) as f32)
                .collect()
        };
        let s = preprocess(&field("window")).unwrap();
        for (name, ours) in [
            ("history", &s.history),
            ("decoder_action", &s.decoder_action),
            ("target", &s.target),
            ("mean", &s.mean),
            ("std", &s.std),
        ] {
            let theirs = field(name);
            assert_eq!(ours.len(), theirs.len(), "{name}: length");
            let worst = ours
                .iter()
                .zip(&theirs)
                .map(|(a, b)| ((a - b).abs() / b.abs().max(1.0)) as f64)
                .fold(0.0, f64::max);
            assert!(worst < 1e-5, "{name}: largest difference {worst:e}");
        }
    }
}
