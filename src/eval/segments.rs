//! Segment-level figures of per-frame predictions within episodes, the ones action
//! segmentation reports beside frame accuracy: a boundary-tolerant frame accuracy, the edit
//! score and the segmental F1 at IoU thresholds (Lea et al. 2017, as MS-TCN computes them).
//!
//! A phase change placed one frame early or late costs frame accuracy a frame, while the
//! segments are all there; a spurious one-frame flicker costs a frame too, but breaks a
//! segment in two. These figures tell the two apart.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::data::Sample;
use crate::vocab::phase::Phase;

/// IoU thresholds of [`SegmentMetrics::f1_at`].
pub const F1_THRESHOLDS: [f64; 3] = [0.10, 0.25, 0.50];

/// Segment-level evaluation of the frames of whole episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SegmentMetrics {
    pub episodes: usize,
    /// How far (in labelled frames of the same episode) [`Self::tolerant_accuracy`] looks.
    pub tolerance_frames: usize,
    /// Share of frames whose prediction is the label of the frame itself or of a frame at
    /// most `tolerance_frames` before or after it in the same episode.
    pub tolerant_accuracy: f64,
    /// The same per true class (phase name -> share); classes without frames are absent.
    pub tolerant_per_class_accuracy: BTreeMap<String, f64>,
    /// Mean over episodes of 1 - Levenshtein(predicted runs, true runs) / max(run counts),
    /// where runs are the phases of maximal constant stretches (0..1; MS-TCN's x 100).
    pub edit_score: f64,
    /// Segmental F1 over all episodes at each IoU threshold of [`F1_THRESHOLDS`] (keys
    /// `"0.10"`, `"0.25"`, `"0.50"`; 0..1): a predicted segment is a true positive when its
    /// best-overlapping true segment of the same phase overlaps it by at least the threshold
    /// and is not matched yet, else a false positive; unmatched true segments are false
    /// negatives.
    pub f1_at: BTreeMap<String, f64>,
}

/// A maximal run of one phase: frames `start..end` of an episode's labelled frames.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Segment {
    phase: Phase,
    start: usize,
    end: usize,
}

fn segments(phases: &[Phase]) -> Vec<Segment> {
    crate::vocab::phase::runs(phases)
        .into_iter()
        .map(|(phase, start, length)| Segment {
            phase,
            start,
            end: start + length,
        })
        .collect()
}

fn levenshtein(a: &[Phase], b: &[Phase]) -> usize {
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, x) in a.iter().enumerate() {
        let mut diagonal = row[0];
        row[0] = i + 1;
        for (j, y) in b.iter().enumerate() {
            let substitute = diagonal + usize::from(x != y);
            diagonal = row[j + 1];
            row[j + 1] = substitute.min(row[j] + 1).min(row[j + 1] + 1);
        }
    }
    row[b.len()]
}

/// (true positives, false positives, false negatives) of one episode at `threshold`.
fn matches(truth: &[Segment], predicted: &[Segment], threshold: f64) -> (usize, usize, usize) {
    let mut hit = vec![false; truth.len()];
    let (mut tp, mut fp) = (0, 0);
    for p in predicted {
        let best = truth
            .iter()
            .enumerate()
            .filter(|(_, t)| t.phase == p.phase)
            .map(|(i, t)| {
                let overlap = p.end.min(t.end).saturating_sub(p.start.max(t.start));
                let union = p.end.max(t.end) - p.start.min(t.start);
                (i, overlap as f64 / union as f64)
            })
            // The first of equal overlaps, as an argmax over segments in order.
            .fold(None, |best: Option<(usize, f64)>, (i, iou)| match best {
                Some((_, b)) if b >= iou => best,
                _ => Some((i, iou)),
            });
        match best {
            Some((i, iou)) if iou >= threshold && !hit[i] => {
                hit[i] = true;
                tp += 1;
            }
            _ => fp += 1,
        }
    }
    (tp, fp, hit.iter().filter(|&&h| !h).count())
}

/// The segment figures of `predicted[i]` for `samples[i]` (any order: frames are grouped by
/// episode and ordered by frame index; neighbours are neighbouring labelled frames).
pub fn segment_metrics(
    samples: &[Sample],
    predicted: &[Phase],
    tolerance: usize,
) -> SegmentMetrics {
    assert_eq!(samples.len(), predicted.len());
    let mut order: Vec<usize> = (0..samples.len()).collect();
    order.sort_by_key(|&i| (samples[i].episode, samples[i].frame));
    let mut episodes: Vec<(Vec<Phase>, Vec<Phase>)> = Vec::new();
    let mut last = None;
    for i in order {
        if last != Some(samples[i].episode) {
            episodes.push((Vec::new(), Vec::new()));
            last = Some(samples[i].episode);
        }
        let (truth, guess) = episodes.last_mut().expect("pushed above");
        truth.push(samples[i].label);
        guess.push(predicted[i]);
    }

    let mut correct = [0usize; Phase::COUNT];
    let mut total = [0usize; Phase::COUNT];
    let mut edit_sum = 0.0;
    let mut counts = [(0usize, 0usize, 0usize); F1_THRESHOLDS.len()];
    for (truth, guess) in &episodes {
        for (t, &label) in truth.iter().enumerate() {
            let near = &truth[t.saturating_sub(tolerance)..(t + tolerance + 1).min(truth.len())];
            total[label.index()] += 1;
            correct[label.index()] += usize::from(near.contains(&guess[t]));
        }
        let (true_runs, guessed_runs) = (segments(truth), segments(guess));
        let phases = |runs: &[Segment]| runs.iter().map(|s| s.phase).collect::<Vec<_>>();
        let longest = true_runs.len().max(guessed_runs.len());
        edit_sum +=
            1.0 - levenshtein(&phases(&true_runs), &phases(&guessed_runs)) as f64 / longest as f64;
        for (count, &threshold) in counts.iter_mut().zip(&F1_THRESHOLDS) {
            let (tp, fp, fn_) = matches(&true_runs, &guessed_runs, threshold);
            *count = (count.0 + tp, count.1 + fp, count.2 + fn_);
        }
    }
    let share = |a: usize, b: usize| if b > 0 { a as f64 / b as f64 } else { 0.0 };
    let f1_at = F1_THRESHOLDS
        .iter()
        .zip(counts)
        .map(|(threshold, (tp, fp, fn_))| {
            let (precision, recall) = (share(tp, tp + fp), share(tp, tp + fn_));
            let f1 = if precision + recall > 0.0 {
                2.0 * precision * recall / (precision + recall)
            } else {
                0.0
            };
            (format!("{threshold:.2}"), f1)
        })
        .collect();
    SegmentMetrics {
        episodes: episodes.len(),
        tolerance_frames: tolerance,
        tolerant_accuracy: share(correct.iter().sum(), total.iter().sum()),
        tolerant_per_class_accuracy: Phase::ALL
            .iter()
            .filter(|p| total[p.index()] > 0)
            .map(|p| {
                (
                    p.name().to_string(),
                    share(correct[p.index()], total[p.index()]),
                )
            })
            .collect(),
        edit_score: edit_sum / episodes.len().max(1) as f64,
        f1_at,
    }
}

#[cfg(test)]
mod tests {
    use super::{levenshtein, segment_metrics};
    use crate::data::Sample;
    use crate::vocab::phase::Phase;

    const A: Phase = Phase::Reaching;
    const B: Phase = Phase::Grasping;
    const C: Phase = Phase::Lifting;

    fn samples(episode: u32, labels: &[Phase]) -> Vec<Sample> {
        labels
            .iter()
            .enumerate()
            .map(|(frame, &label)| Sample {
                episode,
                frame: frame as u32,
                label,
            })
            .collect()
    }

    #[test]
    fn levenshtein_counts_insertions_deletions_and_substitutions() {
        assert_eq!(levenshtein(&[A, C, A, B], &[A, B]), 2);
        assert_eq!(levenshtein(&[A, B, C], &[C, B, A]), 2);
        assert_eq!(levenshtein(&[], &[A, B]), 2);
        assert_eq!(levenshtein(&[A, B], &[A, B]), 0);
    }

    /// Every change one frame late: frame accuracy 4/6, but every segment is there and
    /// overlaps its true one by exactly one half.
    #[test]
    fn late_boundaries_keep_the_segments() {
        let truth = [A, A, B, B, B, C];
        let guess = [A, B, B, B, C, C];
        let m = segment_metrics(&samples(0, &truth), &guess, 1);
        assert_eq!((m.episodes, m.tolerance_frames), (1, 1));
        assert_eq!(m.tolerant_accuracy, 1.0);
        assert_eq!(m.edit_score, 1.0);
        // IoU: A 1/2, B 2/4, C 1/2: all true positives at 0.5.
        assert_eq!(m.f1_at["0.50"], 1.0);
        let exact = segment_metrics(&samples(0, &truth), &guess, 0);
        assert!((exact.tolerant_accuracy - 4.0 / 6.0).abs() < 1e-12);
        assert!((exact.tolerant_per_class_accuracy["grasping"] - 2.0 / 3.0).abs() < 1e-12);
    }

    /// A one-frame flicker inside a long segment: one frame wrong, the segment broken.
    #[test]
    fn a_flicker_splits_a_segment() {
        let truth = [A, A, A, A, B, B];
        let guess = [A, A, C, A, B, B];
        let m = segment_metrics(&samples(0, &truth), &guess, 1);
        assert!((m.tolerant_accuracy - 5.0 / 6.0).abs() < 1e-12);
        assert_eq!(m.tolerant_per_class_accuracy["reaching"], 0.75);
        assert_eq!(m.tolerant_per_class_accuracy["grasping"], 1.0);
        // Runs A C A B against A B: two edits over four runs.
        assert_eq!(m.edit_score, 0.5);
        // A 0..2 (IoU 2/4 with A 0..4) and B match; C (no true C) and the second A (its best
        // match already taken) are false positives: precision 1/2, recall 1.
        for threshold in ["0.10", "0.25", "0.50"] {
            assert!(
                (m.f1_at[threshold] - 2.0 / 3.0).abs() < 1e-12,
                "{threshold}"
            );
        }
    }

    /// Episodes never join: the same phase at the end of one and the start of the next is two
    /// segments, and tolerance does not look across; the result does not depend on order.
    #[test]
    fn episodes_are_separate_and_order_is_free() {
        let mut all = samples(3, &[A, A, B]);
        all.extend(samples(7, &[B, B, C]));
        let guess = vec![A, A, A, A, C, C];
        let m = segment_metrics(&all, &guess, 1);
        assert_eq!(m.episodes, 2);
        // Episode 3: runs A against A B (edit 1 of 2); episode 7: A C against B C (1 of 2).
        assert_eq!(m.edit_score, 0.5);
        // Episode 7's first frame (B, predicted A) has no A near it: its neighbour is B.
        assert!((m.tolerant_accuracy - 5.0 / 6.0).abs() < 1e-12);
        // F1 at 0.5: episode 3 A 0..3 vs A 0..2 (2/3) TP, B missed; episode 7 A FP, C 1..3
        // vs C 2..3 (1/2) TP: tp 2, fp 1, fn 2.
        assert!((m.f1_at["0.50"] - 2.0 * (2.0 / 3.0) * 0.5 / (2.0 / 3.0 + 0.5)).abs() < 1e-12);
        let mut order: Vec<usize> = (0..all.len()).collect();
        order.reverse();
        order.swap(1, 4);
        let shuffled: Vec<Sample> = order.iter().map(|&i| all[i]).collect();
        let guessed: Vec<Phase> = order.iter().map(|&i| guess[i]).collect();
        assert_eq!(segment_metrics(&shuffled, &guessed, 1), m);
    }
}
