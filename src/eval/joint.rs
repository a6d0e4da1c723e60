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
