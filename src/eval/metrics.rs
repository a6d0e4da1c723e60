//! Metrics of per-frame phase predictions: the JSON `alignsim eval` prints.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::vocab::phase::Phase;

/// Frame-level evaluation. `confusion[t][p]` counts frames of true class t predicted as p
/// (canonical order, `class_order`); every other figure is derived from it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    pub frames: usize,
    pub frame_accuracy: f64,
    /// Phase name -> recall of that class; classes without frames are absent.
    pub per_class_accuracy: BTreeMap<String, f64>,
    /// Mean of `per_class_accuracy` over the classes present.
    pub macro_accuracy: f64,
    pub confusion: Vec<Vec<usize>>,
    pub class_order: Vec<String>,
    /// Mean softmax probability per true class (rows) and predicted class (columns); rows of
    /// absent classes are 0. The paper's heat map.
    pub mean_probability: Vec<Vec<f64>>,
    /// Weighted cross-entropy with the given class weights (the training objective).
    pub loss: f64,
    /// Expected calibration error of the top class: frames binned by their largest
    /// probability into [`CALIBRATION_BINS`] equal bins of (0, 1], the frame-weighted mean over
    /// bins of |accuracy - mean confidence|. 0 for a head whose confidence is its accuracy; a
    /// head that is confident where it is wrong scores high.
    #[serde(default)]
    pub calibration_error: f64,
}

/// Confidence bins of [`Evaluation::calibration_error`] (Guo et al. 2017 use 15).
pub const CALIBRATION_BINS: usize = 15;

/// Expected calibration error of (true label, probabilities) pairs (see
/// [`Evaluation::calibration_error`]).
pub fn calibration_error(labels: &[Phase], probs: &[[f32; Phase::COUNT]]) -> f64 {
    let mut count = [0usize; CALIBRATION_BINS];
    let mut correct = [0usize; CALIBRATION_BINS];
    let mut confidence = [0.0f64; CALIBRATION_BINS];
    for (label, p) in labels.iter().zip(probs) {
        let predicted = argmax(p);
        let c = f64::from(p[predicted]).clamp(0.0, 1.0);
        // Bin b holds confidences in (b/B, (b+1)/B]; 0 goes to the first.
        let bin = ((c * CALIBRATION_BINS as f64).ceil() as usize).clamp(1, CALIBRATION_BINS) - 1;
        count[bin] += 1;
        correct[bin] += usize::from(predicted == label.index());
        confidence[bin] += c;
    }
    let frames = labels.len().max(1) as f64;
    (0..CALIBRATION_BINS)
        .filter(|&b| count[b] > 0)
        .map(|b| {
            let n = count[b] as f64;
            n / frames * (correct[b] as f64 / n - confidence[b] / n).abs()
        })
        .sum()
}

impl Evaluation {
    /// Whether every probability it was built from was finite (a NaN makes its true class's
    /// mean probabilities NaN).
    pub fn is_finite(&self) -> bool {
        self.mean_probability
            .iter()
            .flatten()
            .all(|p| p.is_finite())
    }

    /// From (true label, probabilities) pairs; `class_weights` weigh the loss.
    pub fn new(
        labels: &[Phase],
        probs: &[[f32; Phase::COUNT]],
        class_weights: &[f64],
    ) -> Evaluation {
        assert_eq!(labels.len(), probs.len());
        let k = Phase::COUNT;
        let mut confusion = vec![vec![0usize; k]; k];
        let mut probability_sum = vec![vec![0.0f64; k]; k];
        let (mut loss_sum, mut weight_sum) = (0.0, 0.0);
        for (label, p) in labels.iter().zip(probs) {
            let t = label.index();
            let predicted = argmax(p);
            confusion[t][predicted] += 1;
            for c in 0..k {
                probability_sum[t][c] += f64::from(p[c]);
            }
            let w = class_weights.get(t).copied().unwrap_or(1.0);
            loss_sum += -w * f64::from(p[t]).max(1e-30).ln();
            weight_sum += w;
        }
        Evaluation::from_confusion(
            confusion,
            probability_sum,
            if weight_sum > 0.0 {
                loss_sum / weight_sum
            } else {
                0.0
            },
            calibration_error(labels, probs),
        )
    }

    fn from_confusion(
        confusion: Vec<Vec<usize>>,
        probability_sum: Vec<Vec<f64>>,
        loss: f64,
        calibration_error: f64,
    ) -> Evaluation {
        let frames: usize = confusion.iter().flatten().sum();
        let correct: usize = (0..Phase::COUNT).map(|i| confusion[i][i]).sum();
        let mut per_class_accuracy = BTreeMap::new();
        let mut mean_probability = vec![vec![0.0; Phase::COUNT]; Phase::COUNT];
        for phase in Phase::ALL {
            let t = phase.index();
            let row: usize = confusion[t].iter().sum();
            if row > 0 {
                per_class_accuracy.insert(
                    phase.name().to_string(),
                    confusion[t][t] as f64 / row as f64,
                );
                for c in 0..Phase::COUNT {
                    mean_probability[t][c] = probability_sum[t][c] / row as f64;
                }
            }
        }
        let macro_accuracy = if per_class_accuracy.is_empty() {
            0.0
        } else {
            per_class_accuracy.values().sum::<f64>() / per_class_accuracy.len() as f64
        };
        Evaluation {
            frames,
            frame_accuracy: if frames > 0 {
                correct as f64 / frames as f64
            } else {
                0.0
            },
            per_class_accuracy,
            macro_accuracy,
            confusion,
            class_order: Phase::ALL.iter().map(|p| p.name().to_string()).collect(),
            mean_probability,
            loss,
            calibration_error,
        }
    }
}

/// The phase of each row's largest probability.
pub fn argmax_phases(probs: &[[f32; Phase::COUNT]]) -> Vec<Phase> {
    probs.iter().map(|p| Phase::ALL[argmax(p)]).collect()
}

/// Index of the largest probability (the first on ties).
pub fn argmax(p: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in p.iter().enumerate() {
        if v > p[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn figures_follow_from_the_confusion_matrix() {
        let labels = [
            Phase::Reaching,
            Phase::Reaching,
            Phase::Grasping,
            Phase::Nothing,
        ];
        let mut probs = [[0.0f32; 8]; 4];
        probs[0][0] = 0.9; // reaching -> reaching
        probs[1][1] = 0.6; // reaching -> grasping
        probs[2][1] = 0.7; // grasping -> grasping
        probs[3][7] = 1.0; // nothing -> nothing
        let e = Evaluation::new(&labels, &probs, &[1.0; 8]);
        assert_eq!(e.frames, 4);
        assert_eq!(e.frame_accuracy, 0.75);
        assert_eq!(e.per_class_accuracy["reaching"], 0.5);
        assert_eq!(e.per_class_accuracy["grasping"], 1.0);
        assert_eq!(e.macro_accuracy, (0.5 + 1.0 + 1.0) / 3.0);
        assert_eq!(e.confusion[0][1], 1);
        assert!((e.mean_probability[0][0] - 0.45).abs() < 1e-7);
        assert!(!e.per_class_accuracy.contains_key("lifting"));
        // Bins: 0.9 (right) in bin 13, 0.6 (wrong) in bin 8, 0.7 (right) in bin 10, 1.0
        // (right) in bin 14: |1 - 0.9| + |0 - 0.6| + |1 - 0.7| + 0, over 4 frames.
        assert!((e.calibration_error - (0.1 + 0.6 + 0.3) / 4.0).abs() < 1e-6);
    }

    #[test]
    fn calibration_error_averages_accuracy_against_confidence_per_bin() {
        let mut p = [0.0f32; Phase::COUNT];
        p[0] = 0.75;
        p[7] = 0.25;
        // Four frames at confidence 0.75, three right: calibrated.
        let labels = [
            Phase::Reaching,
            Phase::Reaching,
            Phase::Reaching,
            Phase::Nothing,
        ];
        assert!(calibration_error(&labels, &[p; 4]).abs() < 1e-7);
        // All four right at 0.75: under-confident by 0.25.
        assert!((calibration_error(&[Phase::Reaching; 4], &[p; 4]) - 0.25).abs() < 1e-7);
        // Two bins, weighted by their frames: 2 frames all wrong at 0.75 (0.75), 2 frames right
        // at 1.0 (0).
        let mut q = [0.0f32; Phase::COUNT];
        q[7] = 1.0;
        let labels = [Phase::Nothing; 4];
        let e = calibration_error(&labels, &[p, p, q, q]);
        assert!((e - 0.5 * 0.75).abs() < 1e-7, "{e}");
        // Uniform probabilities (confidence 1/8, bin 1): accuracy 1 on label 0 (argmax ties
        // pick the first class).
        let u = [1.0 / Phase::COUNT as f32; Phase::COUNT];
        let e = calibration_error(&[Phase::Reaching], &[u]);
        assert!((e - (1.0 - 0.125)).abs() < 1e-7, "{e}");
    }
}
