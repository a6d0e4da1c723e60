//! Common timelines of a human and a robot sequence, and the alignment score on them.
//!
//! A human demonstration and the robot demonstration of the same task are not time-aligned
//! (different speeds; in RH20T recorded hours apart), so before S(H, R) can be computed each
//! step t of a common timeline names one human frame and one robot frame:
//! - [`progress_timeline`]: from phase segments on both sides (synthetic pairs: the physical
//!   labels; labelled real pairs: the label segments). Each frame maps to (phase, fraction of
//!   that phase); frames of equal progress pair up.
//! - [`dtw`]: dynamic time warping between the two branches' predicted probability sequences,
//!   for unlabelled pairs.
//!
//! [`Scores::new`] computes the paper's hard S (argmax classes, agreement indicator, product of
//! the two predicted probabilities), its differentiable form (expected agreement, the sum over
//! classes of P_H P_R) and the plain agreement rate, each averaged over the timeline.

pub mod soft;

use crate::vocab::phase::{self, Phase};

/// Steps of a common timeline: (human frame, robot frame), both non-decreasing.
pub type Timeline = Vec<(usize, usize)>;

/// Why two sequences could not be aligned.
#[derive(Debug, thiserror::Error)]
pub enum AlignError {
    #[error("cannot align an empty sequence (human {human} frames, robot {robot} frames)")]
    Empty { human: usize, robot: usize },
    #[error(
        "the two sequences share no phase in order (human phases {human:?}, robot phases {robot:?})"
    )]
    NoCommonPhase {
        human: Vec<Phase>,
        robot: Vec<Phase>,
    },
}

/// The longest common subsequence of two phase-run lists (by phase), as index pairs in order.
fn matched_runs(h: &[(Phase, usize, usize)], r: &[(Phase, usize, usize)]) -> Vec<(usize, usize)> {
    let (n, m) = (h.len(), r.len());
    // lcs[i][j]: LCS length of h[i..], r[j..].
    let mut lcs = vec![vec![0usize; m + 1]; n + 1];
    for i in (0..n).rev() {
        for j in (0..m).rev() {
            lcs[i][j] = if h[i].0 == r[j].0 {
                lcs[i + 1][j + 1] + 1
            } else {
                lcs[i + 1][j].max(lcs[i][j + 1])
            };
        }
    }
    let (mut i, mut j, mut out) = (0, 0, Vec::new());
    while i < n && j < m {
        if h[i].0 == r[j].0 && lcs[i][j] == lcs[i + 1][j + 1] + 1 {
            out.push((i, j));
            i += 1;
            j += 1;
        } else if lcs[i + 1][j] >= lcs[i][j + 1] {
            i += 1;
        } else {
            j += 1;
        }
    }
    out
}

/// The common timeline of two labelled sequences by phase progress. Phase runs are matched in
/// order (longest common subsequence of the run phases, so a phase present on one side only is
/// skipped). A matched pair of runs of lengths Lh and Lr contributes max(Lh, Lr) steps; step k
/// sits at progress p = (k + 1/2) / max(Lh, Lr) of the phase and pairs human frame
/// start_h + floor(p Lh) with robot frame start_r + floor(p Lr). Every frame of a matched run
/// appears, and the timeline is monotone on both sides.
pub fn progress_timeline(human: &[Phase], robot: &[Phase]) -> Result<Timeline, AlignError> {
    if human.is_empty() || robot.is_empty() {
        return Err(AlignError::Empty {
            human: human.len(),
            robot: robot.len(),
        });
    }
    let (h, r) = (phase::runs(human), phase::runs(robot));
    let matched = matched_runs(&h, &r);
    if matched.is_empty() {
        return Err(AlignError::NoCommonPhase {
            human: h.iter().map(|x| x.0).collect(),
            robot: r.iter().map(|x| x.0).collect(),
        });
    }
    let mut out = Vec::new();
    for (i, j) in matched {
        let ((_, sh, lh), (_, sr, lr)) = (h[i], r[j]);
        let steps = lh.max(lr);
        for k in 0..steps {
            // floor((k + 1/2) L / steps) in integers: (2k + 1) L / (2 steps).
            let at = |len: usize| (2 * k + 1) * len / (2 * steps);
            out.push((sh + at(lh), sr + at(lr)));
        }
    }
    Ok(out)
}

/// Dynamic time warping of sequences of lengths n and m under `cost(i, j)`: the monotone,
/// continuous path from (0, 0) to (n - 1, m - 1) (steps (1, 0), (0, 1), (1, 1)) of least total
/// cost. Ties prefer the diagonal. O(n m) time and memory.
pub fn dtw(n: usize, m: usize, cost: impl Fn(usize, usize) -> f64) -> Result<Timeline, AlignError> {
    if n == 0 || m == 0 {
        return Err(AlignError::Empty { human: n, robot: m });
    }
    let mut acc = vec![f64::INFINITY; n * m];
    for i in 0..n {
        for j in 0..m {
            let c = cost(i, j);
            let best = if i == 0 && j == 0 {
                0.0
            } else {
                let mut b = f64::INFINITY;
                if i > 0 && j > 0 {
                    b = acc[(i - 1) * m + j - 1];
                }
                if i > 0 {
                    b = b.min(acc[(i - 1) * m + j]);
                }
                if j > 0 {
                    b = b.min(acc[i * m + j - 1]);
                }
                b
            };
            acc[i * m + j] = best + c;
        }
    }
    let (mut i, mut j) = (n - 1, m - 1);
    let mut path = vec![(i, j)];
    while (i, j) != (0, 0) {
        let diagonal = (i > 0 && j > 0).then(|| acc[(i - 1) * m + j - 1]);
        let up = (i > 0).then(|| acc[(i - 1) * m + j]);
        let left = (j > 0).then(|| acc[i * m + j - 1]);
        let d = diagonal.unwrap_or(f64::INFINITY);
        let (u, l) = (up.unwrap_or(f64::INFINITY), left.unwrap_or(f64::INFINITY));
        if diagonal.is_some() && d <= u && d <= l {
            i -= 1;
            j -= 1;
        } else if up.is_some() && u <= l {
            i -= 1;
        } else {
            j -= 1;
        }
        path.push((i, j));
    }
    path.reverse();
    Ok(path)
}

/// DTW between two predicted probability sequences under the squared Hellinger distance
/// 1 - sum_c sqrt(P_H(c) P_R(c)): zero exactly for equal distributions. (One minus the expected
/// agreement is not: it is smallest for confident frames, not for matching ones, and drags
/// the path towards them.)
pub fn dtw_probabilities(
    human: &[[f32; Phase::COUNT]],
    robot: &[[f32; Phase::COUNT]],
) -> Result<Timeline, AlignError> {
    dtw(human.len(), robot.len(), |i, j| {
        let bc: f64 = human[i]
            .iter()
            .zip(&robot[j])
            .map(|(a, b)| (f64::from(a.max(0.0)) * f64::from(b.max(0.0))).sqrt())
            .sum();
        (1.0 - bc).max(0.0)
    })
}

/// sum_c p(c) q(c).
pub fn expected_agreement(p: &[f32; Phase::COUNT], q: &[f32; Phase::COUNT]) -> f64 {
    p.iter()
        .zip(q)
        .map(|(a, b)| f64::from(*a) * f64::from(*b))
        .sum()
}

fn argmax(p: &[f32; Phase::COUNT]) -> usize {
    let mut best = 0;
    for (c, &v) in p.iter().enumerate() {
        if v > p[best] {
            best = c;
        }
    }
    best
}

/// `p` at temperature `t`: softmax(log p / t), i.e. q_c proportional to p_c^(1/t), the
/// distribution softmax(logits / t) of the logits that gave p. t = 1 returns p.
pub fn temper(p: &[f32; Phase::COUNT], t: f64) -> [f32; Phase::COUNT] {
    if t == 1.0 {
        return *p;
    }
    let logs = p.map(|v| f64::from(v).max(1e-30).ln() / t);
    let top = logs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let exps = logs.map(|l| (l - top).exp());
    let sum: f64 = exps.iter().sum();
    exps.map(|e| (e / sum) as f32)
}

/// The alignment figures of one pair (or, summed with [`Scores::merge`], of many) on a common
/// timeline.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Scores {
    /// Timeline steps counted.
    pub steps: usize,
    /// The paper's S: mean over t of [argmax P_H = argmax P_R] P_H(i_t) P_R(j_t).
    pub alignment_score: f64,
    /// The differentiable form: mean over t of sum_c P_H(c) P_R(c).
    pub alignment_soft: f64,
    /// Fraction of steps whose argmax classes agree.
    pub agreement: f64,
}

impl Scores {
    /// Scores of probabilities `human` and `robot` (per frame) on `timeline`.
    pub fn new(
        human: &[[f32; Phase::COUNT]],
        robot: &[[f32; Phase::COUNT]],
        timeline: &[(usize, usize)],
    ) -> Scores {
        let (mut hard, mut soft, mut agree) = (0.0, 0.0, 0usize);
        for &(i, j) in timeline {
            let (p, q) = (&human[i], &robot[j]);
            let (a, b) = (argmax(p), argmax(q));
            if a == b {
                hard += f64::from(p[a]) * f64::from(q[b]);
                agree += 1;
            }
            soft += expected_agreement(p, q);
        }
        let n = timeline.len().max(1) as f64;
        Scores {
            steps: timeline.len(),
            alignment_score: hard / n,
            alignment_soft: soft / n,
            agreement: agree as f64 / n,
        }
    }

    /// Step-weighted mean of several pairs' scores.
    pub fn merge(all: &[Scores]) -> Scores {
        let steps: usize = all.iter().map(|s| s.steps).sum();
        let n = steps.max(1) as f64;
        let mean =
            |f: fn(&Scores) -> f64| all.iter().map(|s| f(s) * s.steps as f64).sum::<f64>() / n;
        Scores {
            steps,
            alignment_score: mean(|s| s.alignment_score),
            alignment_soft: mean(|s| s.alignment_soft),
            agreement: mean(|s| s.agreement),
        }
    }
}

/// How close a timeline comes to a reference one: for each human frame of `reference`, the
/// distance in robot frames to the nearest robot frame `estimate` pairs it with; the mean and
/// the largest.
pub fn timeline_error(reference: &[(usize, usize)], estimate: &[(usize, usize)]) -> (f64, usize) {
    use std::collections::BTreeMap;
    let mut by_human: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for &(i, j) in estimate {
        by_human.entry(i).or_default().push(j);
    }
    let (mut sum, mut worst) = (0usize, 0usize);
    for &(i, j) in reference {
        let d = by_human
            .get(&i)
            .map(|js| {
                js.iter()
                    .map(|&k| k.abs_diff(j))
                    .min()
                    .unwrap_or(usize::MAX)
            })
            .unwrap_or(usize::MAX);
        sum = sum.saturating_add(d);
        worst = worst.max(d);
    }
    (sum as f64 / reference.len().max(1) as f64, worst)
}
