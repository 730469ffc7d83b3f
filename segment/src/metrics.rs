//! Table 3's metrics of the traversable class, pixel-wise over all images: a confusion matrix
//! summed over every test pixel, then accuracy, precision, recall, F-score and IoU from it, as
//! OFF-Net's `getScores` computes them (0 where a ratio is undefined).

use serde::{Deserialize, Serialize};

/// Pixel counts of traversable (positive) against not.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Confusion {
    pub true_positive: u64,
    pub false_positive: u64,
    pub false_negative: u64,
    pub true_negative: u64,
}

impl Confusion {
    /// Adds one image: `truth` and `predicted` are per-pixel "traversable" of the same length.
    pub fn add(&mut self, truth: &[bool], predicted: &[bool]) {
        for (&t, &p) in truth.iter().zip(predicted) {
            match (t, p) {
                (true, true) => self.true_positive += 1,
                (false, true) => self.false_positive += 1,
                (true, false) => self.false_negative += 1,
                (false, false) => self.true_negative += 1,
            }
        }
    }

    pub fn pixels(&self) -> u64 {
        self.true_positive + self.false_positive + self.false_negative + self.true_negative
    }

    pub fn metrics(&self) -> Metrics {
        let ratio = |a: u64, b: u64| if b == 0 { 0.0 } else { a as f64 / b as f64 };
        let (tp, fp, fn_) = (self.true_positive, self.false_positive, self.false_negative);
        let precision = ratio(tp, tp + fp);
        let recall = ratio(tp, tp + fn_);
        let f_score = if precision + recall > 0.0 {
            2.0 * precision * recall / (precision + recall)
        } else {
            0.0
        };
        Metrics {
            accuracy: ratio(tp + self.true_negative, self.pixels()),
            precision,
            recall,
            f_score,
            iou: ratio(tp, tp + fp + fn_),
        }
    }
}

/// Table 3's columns (fractions in [0, 1]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub accuracy: f64,
    pub precision: f64,
    pub recall: f64,
    pub f_score: f64,
    pub iou: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 4×4 ground truth with its left half traversable, and a prediction that finds three of
    /// its eight pixels plus one wrong one.
    #[test]
    fn metrics_on_a_hand_made_mask() {
        let truth: Vec<bool> = (0..16).map(|i| i % 4 < 2).collect();
        let mut predicted = vec![false; 16];
        for i in [0, 1, 4, 7] {
            predicted[i] = true;
        }
        let mut c = Confusion::default();
        c.add(&truth, &predicted);
        assert_eq!(
            c,
            Confusion {
                true_positive: 3,
                false_positive: 1,
                false_negative: 5,
                true_negative: 7
            }
        );
        let m = c.metrics();
        assert!((m.accuracy - 10.0 / 16.0).abs() < 1e-12);
        assert!((m.precision - 0.75).abs() < 1e-12);
        assert!((m.recall - 3.0 / 8.0).abs() < 1e-12);
        assert!((m.f_score - 0.5).abs() < 1e-12);
        assert!((m.iou - 3.0 / 9.0).abs() < 1e-12);
    }

    #[test]
    fn all_traversable_and_empty_predictions() {
        let truth = [true, false, false, true];
        let mut all = Confusion::default();
        all.add(&truth, &[true; 4]);
        let m = all.metrics();
        assert_eq!((m.recall, m.iou, m.precision), (1.0, 0.5, 0.5));
        let mut none = Confusion::default();
        none.add(&truth, &[false; 4]);
        let m = none.metrics();
        assert_eq!(
            (m.precision, m.recall, m.f_score, m.iou),
            (0.0, 0.0, 0.0, 0.0)
        );
        assert_eq!(m.accuracy, 0.5);
    }
}
