//! Issue 9: the alignment score (hard and soft) against hand-computed values, the gradient of
//! S_soft against finite differences and its direction, phase-progress timelines of sequences
//! of different lengths, and DTW recovering a known warp.

use alignsim::Phase;
use alignsim::align::soft::soft_alignment;
use alignsim::align::{
    AlignError, Scores, dtw_probabilities, progress_timeline, temper, timeline_error,
};
use candle_core::{Device, Tensor, Var};

fn probs(values: &[f32]) -> [f32; 8] {
    let mut p = [0.0f32; 8];
    p[..values.len()].copy_from_slice(values);
    p
}

#[test]
fn scores_match_hand_computed_values() {
    let human = [probs(&[0.7, 0.2, 0.1]), probs(&[0.1, 0.8, 0.1])];
    let robot = [probs(&[0.6, 0.3, 0.1]), probs(&[0.5, 0.4, 0.1])];
    let timeline = [(0, 0), (1, 1)];
    let s = Scores::new(&human, &robot, &timeline);
    // t0: both argmax 0: 0.7 * 0.6 = 0.42; soft 0.42 + 0.06 + 0.01 = 0.49.
    // t1: argmax 1 vs 0: 0; soft 0.05 + 0.32 + 0.01 = 0.38.
    assert!((s.alignment_score - 0.21).abs() < 1e-6, "{s:?}");
    assert!((s.alignment_soft - 0.435).abs() < 1e-6, "{s:?}");
    assert!((s.agreement - 0.5).abs() < 1e-12);
    assert_eq!(s.steps, 2);
    // The timeline decides which frames meet: pairing human t1 with robot t0 twice.
    let s2 = Scores::new(&human, &robot, &[(1, 0), (1, 0)]);
    assert!((s2.alignment_soft - (0.06 + 0.24 + 0.01)).abs() < 1e-6);
    // Merging weighs by steps.
    let m = Scores::merge(&[s, Scores::new(&human, &robot, &[(0, 0)])]);
    assert_eq!(m.steps, 3);
    assert!((m.alignment_score - (0.42 + 0.0 + 0.42) / 3.0).abs() < 1e-6);

    // The tensor form on logits = ln P gives the same soft score, 0.435.
    let logits = |p: &[[f32; 8]]| {
        let v: Vec<f32> = p.iter().flatten().map(|&x| x.max(1e-12).ln()).collect();
        Tensor::from_vec(v, (p.len(), 8), &Device::Cpu).unwrap()
    };
    let soft = soft_alignment(&logits(&human), &logits(&robot), &timeline)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!((soft - 0.435).abs() < 1e-5, "{soft}");
    assert!(soft_alignment(&logits(&human), &logits(&robot), &[(2, 0)]).is_err());
}

/// A tiny two-branch model: logits = x W for each branch, on a fixed timeline.
struct Tiny {
    xh: Tensor,
    xr: Tensor,
    timeline: Vec<(usize, usize)>,
}

impl Tiny {
    fn soft(&self, wh: &Tensor, wr: &Tensor) -> Tensor {
        soft_alignment(
            &self.xh.matmul(wh).unwrap(),
            &self.xr.matmul(wr).unwrap(),
            &self.timeline,
        )
        .unwrap()
    }
}

/// `alignment_temperature`: training takes S_soft of softmax(logits / T), selection tempers the
/// predicted probabilities; both must be the same number. Against a hand value, candle's
/// softmax of scaled logits, and the training term itself.
#[test]
fn tempered_probabilities_are_the_softmax_of_scaled_logits_in_training_and_selection() {
    // q proportional to p^(1/2): sqrt(0.8) : sqrt(0.2) = 2 : 1.
    let q = temper(&probs(&[0.8, 0.2]), 2.0);
    assert!(
        (q[0] - 2.0 / 3.0).abs() < 1e-6 && (q[1] - 1.0 / 3.0).abs() < 1e-6,
        "{q:?}"
    );
    assert!(q[2..].iter().all(|&v| v < 1e-12), "{q:?}");
    let p = probs(&[0.5, 0.3, 0.2]);
    assert_eq!(temper(&p, 1.0), p);
    // Colder than 1 sharpens: 0.5^2 : 0.3^2 : 0.2^2 = 25 : 9 : 4.
    let sharp = temper(&p, 0.5);
    assert!((sharp[0] - 25.0 / 38.0).abs() < 1e-6, "{sharp:?}");

    let (zh, zr) = (ramp(6, 8, 0.3) * 4.0, ramp(5, 8, 1.1) * 4.0);
    let (zh, zr) = (zh.unwrap(), zr.unwrap());
    let rows = |z: &Tensor| -> Vec<[f32; 8]> {
        let p = candle_nn::ops::softmax(z, 1)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        p.into_iter().map(|r| r.try_into().unwrap()).collect()
    };
    let timeline = [(0, 0), (1, 1), (2, 1), (3, 2), (4, 3), (5, 4)];
    for t in [1.0, 2.0, 4.0] {
        let scaled = rows(&(&zh / t).unwrap());
        let tempered: Vec<[f32; 8]> = rows(&zh).iter().map(|p| temper(p, t)).collect();
        for (a, b) in scaled.iter().zip(&tempered) {
            for (x, y) in a.iter().zip(b) {
                assert!((x - y).abs() < 1e-5, "T {t}: {a:?} vs {b:?}");
            }
        }
        let train = soft_alignment(&(&zh / t).unwrap(), &(&zr / t).unwrap(), &timeline)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let robot: Vec<[f32; 8]> = rows(&zr).iter().map(|p| temper(p, t)).collect();
        let select = Scores::new(&tempered, &robot, &timeline).alignment_soft;
        assert!(
            (f64::from(train) - select).abs() < 1e-5,
            "T {t}: {train} vs {select}"
        );
    }
    // Two heads confidently agreeing: a higher temperature lowers what agreement pays.
    let sure = [probs(&[0.96, 0.02, 0.02])];
    let at = |t: f64| {
        let q = [temper(&sure[0], t)];
        Scores::new(&q, &q, &[(0, 0)]).alignment_soft
    };
    assert!(
        at(1.0) > at(2.0) && at(2.0) > at(4.0),
        "{} {} {}",
        at(1.0),
        at(2.0),
        at(4.0)
    );
}

/// Deterministic inputs and weights.
fn ramp(rows: usize, cols: usize, seed: f32) -> Tensor {
    let v: Vec<f32> = (0..rows * cols)
        .map(|i| (i as f32 * 0.37 + seed).sin() * 0.8)
        .collect();
    Tensor::from_vec(v, (rows, cols), &Device::Cpu).unwrap()
}

#[test]
fn the_gradient_of_soft_alignment_is_right_and_pushes_both_branches_to_agree() {
    // Inputs carry a constant first feature (a bias), so the branches can always come to agree.
    let tiny = Tiny {
        xh: ramp(5, 4, 0.1)
            .slice_assign(
                &[0..5, 0..1],
                &Tensor::ones((5, 1), candle_core::DType::F32, &Device::Cpu).unwrap(),
            )
            .unwrap(),
        xr: ramp(9, 4, 1.3)
            .slice_assign(
                &[0..9, 0..1],
                &Tensor::ones((9, 1), candle_core::DType::F32, &Device::Cpu).unwrap(),
            )
            .unwrap(),
        timeline: vec![(0, 0), (1, 2), (2, 4), (3, 6), (4, 8), (4, 7)],
    };
    let wh = Var::from_tensor(&ramp(4, 8, 2.0)).unwrap();
    let wr = Var::from_tensor(&ramp(4, 8, 3.0)).unwrap();
    let s = tiny.soft(wh.as_tensor(), wr.as_tensor());
    let grads = s.backward().unwrap();
    // Central finite differences on a few entries of each branch's weights.
    for (name, var, other) in [("human", &wh, &wr), ("robot", &wr, &wh)] {
        let g = grads
            .get(var.as_tensor())
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let base = var.as_tensor().to_vec2::<f32>().unwrap();
        for &(r, c) in &[(0, 0), (1, 3), (3, 7), (2, 5)] {
            let eps = 1e-2f32;
            let at = |delta: f32| {
                let mut w = base.clone();
                w[r][c] += delta;
                let w = Tensor::new(w, &Device::Cpu).unwrap();
                let s = if name == "human" {
                    tiny.soft(&w, other.as_tensor())
                } else {
                    tiny.soft(other.as_tensor(), &w)
                };
                f64::from(s.to_scalar::<f32>().unwrap())
            };
            let numeric = (at(eps) - at(-eps)) / (2.0 * f64::from(eps));
            let analytic = f64::from(g[r][c]);
            assert!(
                (numeric - analytic).abs() < 2e-3 + 0.02 * analytic.abs(),
                "{name} W[{r}][{c}]: analytic {analytic}, numeric {numeric}"
            );
        }
    }
    // Gradient ascent on both branches raises S_soft, hard S and the agreement.
    let human_probs =
        |wh: &Tensor| candle_nn::ops::softmax_last_dim(&tiny.xh.matmul(wh).unwrap()).unwrap();
    let robot_probs =
        |wr: &Tensor| candle_nn::ops::softmax_last_dim(&tiny.xr.matmul(wr).unwrap()).unwrap();
    let rows = |t: Tensor| -> Vec<[f32; 8]> {
        t.to_vec2::<f32>()
            .unwrap()
            .into_iter()
            .map(|r| probs(&r))
            .collect()
    };
    let before = Scores::new(
        &rows(human_probs(wh.as_tensor())),
        &rows(robot_probs(wr.as_tensor())),
        &tiny.timeline,
    );
    for _ in 0..200 {
        let s = tiny.soft(wh.as_tensor(), wr.as_tensor());
        let g = s.backward().unwrap();
        for v in [&wh, &wr] {
            let step = (g.get(v.as_tensor()).unwrap() * 2.0).unwrap();
            v.set(&(v.as_tensor() + step).unwrap()).unwrap();
        }
    }
    let after = Scores::new(
        &rows(human_probs(wh.as_tensor())),
        &rows(robot_probs(wr.as_tensor())),
        &tiny.timeline,
    );
    assert!(
        after.alignment_soft > before.alignment_soft + 0.2,
        "{before:?} -> {after:?}"
    );
    assert!(
        after.alignment_score > before.alignment_score,
        "{before:?} -> {after:?}"
    );
    assert!((after.agreement - 1.0).abs() < 1e-12, "{after:?}");
}

fn run_labels(runs: &[(Phase, usize)]) -> Vec<Phase> {
    runs.iter()
        .flat_map(|&(p, n)| std::iter::repeat_n(p, n))
        .collect()
}

#[test]
fn progress_alignment_pairs_equal_progress_across_lengths() {
    use Phase::*;
    // Robot demos are ~6x longer; the human side also has a Holding run the robot lacks.
    let human = run_labels(&[(Reaching, 3), (Grasping, 2), (Holding, 2), (Lifting, 1)]);
    let robot = run_labels(&[(Reaching, 18), (Grasping, 7), (Lifting, 6)]);
    let t = progress_timeline(&human, &robot).unwrap();
    // max(3, 18) + max(2, 7) + max(1, 6) steps; Holding is skipped.
    assert_eq!(t.len(), 18 + 7 + 6);
    assert_eq!(t[0], (0, 0));
    // Step k of a run pairs floor((k + 1/2) Lh / S) with floor((k + 1/2) Lr / S), S = max.
    assert_eq!(t[5], (0, 5));
    assert_eq!(t[6], (1, 6));
    assert_eq!(t[17], (2, 17));
    assert_eq!(t[18], (3, 18));
    assert_eq!(t[24], (4, 24));
    assert_eq!(
        t[25],
        (7, 25),
        "Lifting: human frame 7 (after Holding) with robot frame 25"
    );
    for w in t.windows(2) {
        assert!(w[1].0 >= w[0].0 && w[1].1 >= w[0].1, "monotone: {w:?}");
    }
    for &(i, j) in &t {
        assert_eq!(human[i], robot[j], "step ({i}, {j}) pairs one phase");
    }
    // Every robot frame appears once; every human frame of a matched phase appears.
    let robot_frames: Vec<usize> = t.iter().map(|s| s.1).collect();
    assert_eq!(robot_frames, (0..31).collect::<Vec<_>>());
    for i in [0, 1, 2, 3, 4, 7] {
        assert!(t.iter().any(|s| s.0 == i), "human frame {i}");
    }
    assert!(
        t.iter().all(|s| s.0 != 5 && s.0 != 6),
        "human Holding has no robot partner"
    );
    // Symmetric in the roles.
    let swapped: Vec<(usize, usize)> = progress_timeline(&robot, &human)
        .unwrap()
        .into_iter()
        .map(|(a, b)| (b, a))
        .collect();
    assert_eq!(swapped, t);
    assert!(matches!(
        progress_timeline(&run_labels(&[(Reaching, 2)]), &run_labels(&[(Nothing, 3)])),
        Err(AlignError::NoCommonPhase { .. })
    ));
    assert!(matches!(
        progress_timeline(&[], &robot),
        Err(AlignError::Empty { .. })
    ));
}

#[test]
fn dtw_recovers_a_known_warp() {
    // Robot probabilities sweep smoothly through the classes (every frame distinct); the human
    // sequence is the robot's seen through a known non-linear, monotone warp.
    let at = |x: f64| -> [f32; 8] {
        let pos = 7.0 * x;
        let w: Vec<f64> = (0..8)
            .map(|c| (-(c as f64 - pos).powi(2) / 0.5).exp())
            .collect();
        let total: f64 = w.iter().sum();
        let mut p = [0.0f32; 8];
        for c in 0..8 {
            p[c] = (w[c] / total) as f32;
        }
        p
    };
    let m = 120;
    let robot: Vec<[f32; 8]> = (0..m).map(|j| at(j as f64 / (m - 1) as f64)).collect();
    let n = 23;
    let warp = |i: usize| -> usize {
        let x = i as f64 / (n - 1) as f64;
        ((x.powf(1.6)) * (m - 1) as f64).round() as usize
    };
    let human: Vec<[f32; 8]> = (0..n).map(|i| robot[warp(i)]).collect();
    let reference: Vec<(usize, usize)> = (0..n).map(|i| (i, warp(i))).collect();
    let path = dtw_probabilities(&human, &robot).unwrap();
    assert_eq!(path[0], (0, 0));
    assert_eq!(*path.last().unwrap(), (n - 1, m - 1));
    for w in path.windows(2) {
        let (di, dj) = (w[1].0 - w[0].0, w[1].1 - w[0].1);
        assert!(
            di <= 1 && dj <= 1 && di + dj >= 1,
            "continuous monotone steps: {w:?}"
        );
    }
    let (mean, worst) = timeline_error(&reference, &path);
    assert!(
        mean <= 1.0 && worst <= 3,
        "mean {mean} frames, worst {worst}"
    );
    // An unrelated (reversed) robot sequence aligns far worse.
    let reversed: Vec<[f32; 8]> = robot.iter().rev().copied().collect();
    let (mean_rev, _) = timeline_error(&reference, &dtw_probabilities(&human, &reversed).unwrap());
    assert!(mean_rev > 10.0 * mean.max(1.0), "{mean_rev}");
}

use crate::common;

#[test]
fn aligned_pairs_stay_within_one_split_and_follow_the_labels() {
    use alignsim::data::index::IndexOptions;
    use alignsim::data::pairs::{AlignmentMethod, aligned_pairs};
    use alignsim::data::{SampleIndex, Split, SplitConfig, SplitName};
    use alignsim::scene::Embodiment;
    let dir = common::temp_dir("pairs");
    let data = common::dataset::fabricate(
        &dir.join("data"),
        &common::dataset::Spec {
            episodes: 10,
            frames: 16,
            human: true,
            users: vec![1, 2],
        },
    );
    let index = SampleIndex::build(&[data], &IndexOptions::default()).unwrap();
    let split = Split::new(&index, &SplitConfig::default()).unwrap();
    let mut seen = std::collections::BTreeSet::new();
    let mut total = 0;
    for part in [SplitName::Train, SplitName::Val, SplitName::Test] {
        let episodes = split.episodes_in(&index, part).unwrap();
        let pairs = aligned_pairs(&index, &split, part, AlignmentMethod::Progress).unwrap();
        assert!(!pairs.is_empty(), "{part:?}");
        for p in &pairs {
            assert!(seen.insert(p.key.clone()), "pair {} in two parts", p.key);
            assert!(episodes.contains(&p.human_episode) && episodes.contains(&p.robot_episode));
            assert_eq!(
                index.episodes[p.human_episode as usize].embodiment,
                Embodiment::Human
            );
            assert_eq!(
                index.episodes[p.robot_episode as usize].embodiment,
                Embodiment::Robot
            );
            // Equal-length twins with the same labels: the identity timeline.
            assert_eq!(p.timeline, (0..16).map(|i| (i, i)).collect::<Vec<_>>());
            for &(i, j) in &p.timeline {
                assert_eq!(p.human[i].label, p.robot[j].label);
            }
        }
        total += pairs.len();
        let dtw = aligned_pairs(&index, &split, part, AlignmentMethod::Dtw).unwrap();
        assert!(
            dtw.iter().all(|p| p.timeline.is_empty()),
            "DTW timelines come from predictions"
        );
    }
    assert_eq!(total, 10, "every episode pair is in exactly one part");
    std::fs::remove_dir_all(&dir).ok();
}
