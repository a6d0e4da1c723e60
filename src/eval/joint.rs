//! A joint run's evaluation on aligned pairs: the scores, each branch's figures, and per pair
//! what they were computed from (what the report draws and `view --run` records).

use std::path::PathBuf;

use serde::Serialize;

use super::{Evaluation, SegmentMetrics};
use crate::align::{self, Scores};
use crate::data::pairs::AlignmentMethod;
use crate::vocab::phase::Phase;

/// Both branches' metrics and the alignment on a set of pairs.
#[derive(Clone, Debug, Serialize)]
pub struct JointEvaluation {
    pub pairs: usize,
    pub alignment: AlignmentMethod,
    #[serde(flatten)]
    pub scores: Scores,
    /// With a label-based alignment: how far DTW on the branches' predictions lands from it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dtw_error: Option<DtwError>,
    pub human: Evaluation,
    pub robot: Evaluation,
    /// Each branch's figures within episodes (one-frame tolerance, edit score, F1@k).
    pub human_segments: SegmentMetrics,
    pub robot_segments: SegmentMetrics,
    /// What trivial predictions score on the same pairs and timelines.
    pub baselines: Baselines,
}

/// The sanity rows beside an alignment figure, on the same pairs and timelines: a gain in S
/// from confidence alone or from both heads collapsing onto one class shows against them.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Baselines {
    /// Each head predicting its branch's class frequencies over the evaluated frames (a
    /// constant distribution; its argmax is the majority phase, so its frame accuracy is the
    /// majority share).
    pub prior: Baseline,
    /// Both heads perfect and certain (one-hot true labels): S and agreement are then the
    /// share of timeline steps whose two labels agree, the most any two heads can reach.
    pub labels: Baseline,
}

/// One baseline's figures.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Baseline {
    #[serde(flatten)]
    pub scores: Scores,
    pub human_frame_accuracy: f64,
    pub human_macro_accuracy: f64,
    pub robot_frame_accuracy: f64,
    pub robot_macro_accuracy: f64,
}

/// The class frequencies of `labels`, as every frame's probabilities.
pub fn prior_probabilities(labels: &[Phase]) -> Vec<[f32; Phase::COUNT]> {
    let mut counts = [0usize; Phase::COUNT];
    for label in labels {
        counts[label.index()] += 1;
    }
    let n = labels.len().max(1) as f32;
    let prior = counts.map(|c| c as f32 / n);
    vec![prior; labels.len()]
}

/// One-hot probabilities of `labels`.
pub fn label_probabilities(labels: &[Phase]) -> Vec<[f32; Phase::COUNT]> {
    labels
        .iter()
        .map(|label| {
            let mut p = [0.0f32; Phase::COUNT];
            p[label.index()] = 1.0;
            p
        })
        .collect()
}

/// DTW timelines (from predictions) against the label-based ones, in robot frames: per
/// reference step, the distance to the nearest robot frame DTW pairs with that human frame.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct DtwError {
    pub mean_robot_frames: f64,
    pub worst_robot_frames: usize,
    /// The mean as a fraction of the pairs' mean robot sequence length.
    pub mean_fraction_of_length: f64,
}

/// One evaluated pair as the report draws it: both branches' labels and probabilities per
/// frame, and the common timeline (human frame, robot frame) they were scored on.
#[derive(Clone, Debug)]
pub struct PairTrace {
    pub key: String,
    /// Index of the pair's root in the evaluated data (both twins share it).
    pub root: usize,
    /// The episodes' folder paths and, per sample, its frame index in the episode's camera
    /// stream.
    pub human_episode: PathBuf,
    pub robot_episode: PathBuf,
    pub human_frames: Vec<usize>,
    pub robot_frames: Vec<usize>,
    pub human_labels: Vec<Phase>,
    pub robot_labels: Vec<Phase>,
    pub human_probs: Vec<[f32; Phase::COUNT]>,
    pub robot_probs: Vec<[f32; Phase::COUNT]>,
    pub timeline: align::Timeline,
}

/// A joint run's evaluation and, per pair, what it was computed from.
#[derive(Clone, Debug)]
pub struct JointResult {
    pub evaluation: JointEvaluation,
    pub traces: Vec<PairTrace>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prior_and_label_probabilities() {
        let labels = [
            Phase::Reaching,
            Phase::Reaching,
            Phase::Grasping,
            Phase::Nothing,
        ];
        let prior = prior_probabilities(&labels);
        assert_eq!(prior.len(), 4);
        assert!(prior.iter().all(|p| *p == prior[0]));
        assert_eq!(prior[0][Phase::Reaching.index()], 0.5);
        assert_eq!(prior[0][Phase::Grasping.index()], 0.25);
        assert_eq!(prior[0][Phase::Nothing.index()], 0.25);
        assert_eq!(prior[0].iter().sum::<f32>(), 1.0);
        let one_hot = label_probabilities(&labels);
        assert_eq!(super::super::argmax_phases(&one_hot), labels);
        assert!(one_hot.iter().all(|p| p.iter().sum::<f32>() == 1.0));
        // Perfect heads on a timeline whose labels agree on 3 of 4 steps: S = agreement = 0.75.
        let robot = [
            Phase::Reaching,
            Phase::Grasping,
            Phase::Grasping,
            Phase::Nothing,
        ];
        let timeline = [(0, 0), (1, 1), (2, 2), (3, 3)];
        let scores = Scores::new(&one_hot, &label_probabilities(&robot), &timeline);
        assert_eq!(scores.agreement, 0.75);
        assert_eq!(scores.alignment_score, 0.75);
    }
}
