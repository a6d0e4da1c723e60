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
        )
    }

    fn from_confusion(
        confusion: Vec<Vec<usize>>,
        probability_sum: Vec<Vec<f64>>,
        loss: f64,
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
    }
}
