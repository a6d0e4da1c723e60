//! A run's report: `RUN/report.md` with the headline numbers, the upstream paper's numbers next
//! to them, and links to PNGs drawn from the run's own evaluation (`RUN/plots/`): confusion
//! matrices (a joint run's two side by side, as in the paper), mean softmax per true class,
//! per-class accuracy bars against the paper, training curves and, for a joint run, the
//! alignment trace of a few held-out pairs.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::EvalError;
use super::Evaluation;
use super::joint::{JointResult, PairTrace};
use super::plots;
use crate::run::{self, EpochMetrics};
use crate::vocab::phase::Phase;

/// The paper's per-class test accuracy of the human model (reference.md, "Numbers reported
/// upstream"), canonical class order.
pub const PAPER_HUMAN_PER_CLASS: [f64; Phase::COUNT] =
    [0.649, 0.231, 0.167, 0.588, 0.625, 0.714, 0.333, 0.782];
/// The paper's per-class accuracy of the robot model, canonical class order.
pub const PAPER_ROBOT_PER_CLASS: [f64; Phase::COUNT] =
    [0.50, 0.83, 1.00, 1.00, 0.67, 0.56, 0.75, 0.80];
/// One accuracy the paper reports, with what it was measured on (reference.md, "Numbers
/// reported upstream"): the paper's figures come from different protocols, so a report shows
/// each with its own.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PaperFigure {
    pub accuracy: f64,
    /// What the figure was measured on, as a report prints it beside the number.
    pub measured_on: &'static str,
}

impl PaperFigure {
    /// The report cell: the accuracy and, in brackets, what it was measured on.
    fn cell(&self) -> String {
        format!("{} ({})", cell(self.accuracy), self.measured_on)
    }
}

/// The human model's selected configuration: 63.95 % on its 233 test frames.
pub const PAPER_HUMAN_ACCURACY: PaperFigure = PaperFigure {
    accuracy: 0.6395,
    measured_on: "selected config, 233 test frames",
};
/// The robot model's selected configuration: 76.0 % on 10 test samples per class; its confusion
/// matrix gives 69.6 % on 2,084 validation frames of a frame-level (leaky) split.
pub const PAPER_ROBOT_ACCURACY: PaperFigure = PaperFigure {
    accuracy: 0.760,
    measured_on: "selected config, 10 test samples per class; 0.696 on 2,084 frame-split val frames",
};

/// Alignment traces drawn per report (the first pairs in pair-key order).
pub const TRACES: usize = 3;

/// What a report wrote.
#[derive(Clone, Debug)]
pub struct ReportFiles {
    pub report: PathBuf,
    pub plots: Vec<PathBuf>,
}

/// Per-class accuracy in canonical order (NaN for a class without frames).
pub fn per_class(evaluation: &Evaluation) -> [f64; Phase::COUNT] {
    Phase::ALL.map(|p| {
        evaluation
            .per_class_accuracy
            .get(p.name())
            .copied()
            .unwrap_or(f64::NAN)
    })
}

fn cell(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.3}")
    } else {
        "-".into()
    }
}

fn plots_dir(run_dir: &Path) -> Result<PathBuf, EvalError> {
    let dir = run_dir.join(run::PLOTS_DIR);
    std::fs::create_dir_all(&dir).map_err(|e| crate::vocab::fsio::WriteError {
        path: dir.display().to_string(),
        source: e,
    })?;
    Ok(dir)
}

/// Markdown image lines for `plots` (relative to the run folder).
fn images(out: &mut String, run_dir: &Path, plots: &[PathBuf]) {
    for p in plots {
        let rel = p.strip_prefix(run_dir).unwrap_or(p);
        let name = rel.file_stem().map_or(String::new(), |s| {
            s.to_string_lossy().replace('_', " ").to_string()
        });
        writeln!(out, "![{name}]({})\n", rel.display()).expect("write to String");
    }
}

/// The curves PNG, if the run has recorded epochs.
fn curves(dir: &Path, history: &[EpochMetrics]) -> Result<Vec<PathBuf>, EvalError> {
    if history.is_empty() {
        return Ok(Vec::new());
    }
    let path = dir.join("curves.png");
    plots::curves(history, &path, "Training curves")?;
    Ok(vec![path])
}

/// The per-class table rows: class, then per branch ours and the paper's.
fn class_table(out: &mut String, branches: &[(&str, &Evaluation, &[f64; Phase::COUNT])]) {
    out.push_str("| class |");
    for (name, _, _) in branches {
        write!(out, " {name} | {name} (paper) |").expect("write to String");
    }
    out.push_str("\n|---|");
    for _ in branches {
        out.push_str("---|---|");
    }
    out.push('\n');
    for (k, phase) in Phase::ALL.iter().enumerate() {
        write!(out, "| {} |", phase.name()).expect("write to String");
        for (_, evaluation, paper) in branches {
            write!(
                out,
                " {} | {} |",
                cell(per_class(evaluation)[k]),
                cell(paper[k])
            )
            .expect("write to String");
        }
        out.push('\n');
    }
    out.push('\n');
}

/// The run beside trivial predictions on the same pairs and timelines, and each head's
/// calibration.
fn baselines_table(out: &mut String, e: &crate::eval::joint::JointEvaluation) {
    out.push_str(
        "Beside trivial predictions on the same pairs and timelines (prior: each head predicts \
         its branch's class frequencies over these frames, so its accuracy is the majority \
         share; labels: both heads perfect, the most S and agreement can reach):\n\n\
         | | S | S_soft | agreement | human frame / macro | robot frame / macro |\n\
         |---|---|---|---|---|---|\n",
    );
    let s = &e.scores;
    let mut row = |name: &str, s: &crate::align::Scores, h: (f64, f64), r: (f64, f64)| {
        writeln!(
            out,
            "| {name} | {} | {} | {} | {} / {} | {} / {} |",
            cell(s.alignment_score),
            cell(s.alignment_soft),
            cell(s.agreement),
            cell(h.0),
            cell(h.1),
            cell(r.0),
            cell(r.1)
        )
        .expect("write to String");
    };
    row(
        "this run",
        s,
        (e.human.frame_accuracy, e.human.macro_accuracy),
        (e.robot.frame_accuracy, e.robot.macro_accuracy),
    );
    for (name, b) in [
        ("prior", &e.baselines.prior),
        ("labels", &e.baselines.labels),
    ] {
        row(
            name,
            &b.scores,
            (b.human_frame_accuracy, b.human_macro_accuracy),
            (b.robot_frame_accuracy, b.robot_macro_accuracy),
        );
    }
    writeln!(
        out,
        "\nExpected calibration error (top class, {} bins): human {}, robot {}.\n",
        crate::eval::metrics::CALIBRATION_BINS,
        cell(e.human.calibration_error),
        cell(e.robot.calibration_error)
    )
    .expect("write to String");
}

/// The report of a single-branch run (`branch` "robot" or "human") on `split`.
pub fn branch_report(
    run_dir: &Path,
    branch: &str,
    split: &str,
    evaluation: &Evaluation,
    history: &[EpochMetrics],
) -> Result<ReportFiles, EvalError> {
    let dir = plots_dir(run_dir)?;
    let what = format!("{} frames, {split} split", evaluation.frames);
    let (paper_classes, paper_accuracy) = if branch == "human" {
        (&PAPER_HUMAN_PER_CLASS, PAPER_HUMAN_ACCURACY)
    } else {
        (&PAPER_ROBOT_PER_CLASS, PAPER_ROBOT_ACCURACY)
    };
    let mut files = Vec::new();
    let path = dir.join(format!("confusion_{split}.png"));
    plots::confusion(
        evaluation,
        &path,
        &format!("{branch}: confusion matrix ({what})"),
    )?;
    files.push(path);
    let path = dir.join(format!("probabilities_{split}.png"));
    plots::mean_probability(
        evaluation,
        &path,
        &format!("{branch}: mean softmax per true class ({what})"),
    )?;
    files.push(path);
    let path = dir.join(format!("class_accuracy_{split}.png"));
    plots::class_bars(
        &[
            (format!("{branch} (this run)"), per_class(evaluation)),
            (format!("{branch} (paper)"), *paper_classes),
        ],
        &path,
        &format!("{branch}: per-class accuracy, {split} split, against the paper"),
    )?;
    files.push(path);
    files.extend(curves(&dir, history)?);
    let mut out = String::new();
    writeln!(
        out,
        "# {branch} run `{}`: {split} split\n",
        run_dir.display()
    )
    .expect("write to String");
    writeln!(
        out,
        "| | this run | paper |\n|---|---|---|\n| frames | {} | |\n| frame accuracy | {} | {} |\n\
         | macro accuracy | {} | |\n| calibration error (ECE, {} bins) | {} | |\n\
         | epochs trained | {} | |\n",
        evaluation.frames,
        cell(evaluation.frame_accuracy),
        paper_accuracy.cell(),
        cell(evaluation.macro_accuracy),
        crate::eval::metrics::CALIBRATION_BINS,
        cell(evaluation.calibration_error),
        history.len()
    )
    .expect("write to String");
    class_table(&mut out, &[(branch, evaluation, paper_classes)]);
    images(&mut out, run_dir, &files);
    write_report(run_dir, split, out, files)
}

fn write_report(
    run_dir: &Path,
    split: &str,
    text: String,
    plots: Vec<PathBuf>,
) -> Result<ReportFiles, EvalError> {
    // The test split's report is the run's report; other splits get their own file.
    let report = if split == "test" {
        run_dir.join("report.md")
    } else {
        run_dir.join(format!("report_{split}.md"))
    };
    crate::vocab::fsio::write_atomic(&report, text.as_bytes())?;
    Ok(ReportFiles { report, plots })
}

/// The steps of a pair's common timeline as [`plots::alignment_trace`] draws them.
type TraceStep = ([f32; Phase::COUNT], [f32; Phase::COUNT], Phase, Phase);

fn trace_steps(trace: &PairTrace) -> Vec<TraceStep> {
    trace
        .timeline
        .iter()
        .map(|&(i, j)| {
            (
                trace.human_probs[i],
                trace.robot_probs[j],
                trace.human_labels[i],
                trace.robot_labels[j],
            )
        })
        .collect()
}

/// The report of a joint run on `split`: `describe` is a line saying how it was trained
/// (lambda, alignment, backbones).
pub fn joint_report(
    run_dir: &Path,
    split: &str,
    describe: &str,
    result: &JointResult,
    history: &[EpochMetrics],
) -> Result<ReportFiles, EvalError> {
    let dir = plots_dir(run_dir)?;
    let e = &result.evaluation;
    let mut files = Vec::new();
    let title = |branch: &str, ev: &Evaluation| {
        format!(
            "{branch} confusion matrix ({} frames, {split} split)",
            ev.frames
        )
    };
    // The single panels keep their names (other tools read them); the pair is the paper's figure.
    for (branch, ev) in [("human", &e.human), ("robot", &e.robot)] {
        plots::confusion(
            ev,
            &dir.join(format!("confusion_{branch}_{split}.png")),
            &title(branch, ev),
        )?;
    }
    let path = dir.join(format!("confusion_pair_{split}.png"));
    plots::confusion_pair(
        (&e.human, &title("human", &e.human)),
        (&e.robot, &title("robot", &e.robot)),
        &path,
    )?;
    files.push(path);
    for (branch, ev) in [("human", &e.human), ("robot", &e.robot)] {
        let path = dir.join(format!("probabilities_{branch}_{split}.png"));
        plots::mean_probability(
            ev,
            &path,
            &format!(
                "{branch}: mean softmax per true class ({} frames, {split})",
                ev.frames
            ),
        )?;
        files.push(path);
    }
    let path = dir.join(format!("class_accuracy_{split}.png"));
    plots::class_bars(
        &[
            ("human (this run)".into(), per_class(&e.human)),
            ("human (paper)".into(), PAPER_HUMAN_PER_CLASS),
            ("robot (this run)".into(), per_class(&e.robot)),
            ("robot (paper)".into(), PAPER_ROBOT_PER_CLASS),
        ],
        &path,
        &format!("Per-class accuracy, {split} split, against the paper"),
    )?;
    files.push(path);
    files.extend(curves(&dir, history)?);
    let mut traced = Vec::new();
    for (k, trace) in result.traces.iter().take(TRACES).enumerate() {
        let path = dir.join(format!("alignment_{split}_{}.png", k + 1));
        let steps = trace_steps(trace);
        let agree =
            crate::align::Scores::new(&trace.human_probs, &trace.robot_probs, &trace.timeline);
        plots::alignment_trace(
            &steps,
            &path,
            &format!(
                "Pair {} ({} human / {} robot frames, {} steps): S {:.3}, agreement {:.3}",
                trace.key,
                trace.human_labels.len(),
                trace.robot_labels.len(),
                steps.len(),
                agree.alignment_score,
                agree.agreement
            ),
        )?;
        traced.push(path);
    }
    let s = &e.scores;
    let mut out = String::new();
    writeln!(out, "# Joint run `{}`: {split} split\n", run_dir.display()).expect("write to String");
    writeln!(out, "{describe}\n").expect("write to String");
    writeln!(
        out,
        "{} held-out pairs, {:?} alignment, {} common timeline steps.\n",
        e.pairs, e.alignment, s.steps
    )
    .expect("write to String");
    writeln!(
        out,
        "| | this run | paper |\n|---|---|---|\n\
         | alignment score S | {} | (future work) |\n| S_soft (expected agreement) | {} | |\n\
         | agreement (argmax equal) | {} | |\n\
         | human frame accuracy | {} | {} |\n| human macro accuracy | {} | |\n\
         | robot frame accuracy | {} | {} |\n| robot macro accuracy | {} | |\n\
         | human / robot frames | {} / {} | |\n| epochs trained | {} | |\n",
        cell(s.alignment_score),
        cell(s.alignment_soft),
        cell(s.agreement),
        cell(e.human.frame_accuracy),
        PAPER_HUMAN_ACCURACY.cell(),
        cell(e.human.macro_accuracy),
        cell(e.robot.frame_accuracy),
        PAPER_ROBOT_ACCURACY.cell(),
        cell(e.robot.macro_accuracy),
        e.human.frames,
        e.robot.frames,
        history.len()
    )
    .expect("write to String");
    baselines_table(&mut out, e);
    if let Some(d) = &e.dtw_error {
        writeln!(
            out,
            "DTW on the predicted probabilities lands {:.1} robot frames on average ({:.1} % of a \
             sequence, worst {}) from this timeline.\n",
            d.mean_robot_frames,
            100.0 * d.mean_fraction_of_length,
            d.worst_robot_frames
        )
        .expect("write to String");
    }
    out.push_str(
        "The paper's numbers come from its own (real RH20T, much smaller) test sets; they are \
         anchors, not a like-for-like comparison.\n\n",
    );
    class_table(
        &mut out,
        &[
            ("human", &e.human, &PAPER_HUMAN_PER_CLASS),
            ("robot", &e.robot, &PAPER_ROBOT_PER_CLASS),
        ],
    );
    images(&mut out, run_dir, &files);
    if !traced.is_empty() {
        out.push_str(
            "## Alignment traces\n\nPer class, the human and the robot branch's probabilities \
             along the pair's common timeline; under them the true phases and where the two \
             argmax classes agree.\n\n",
        );
        images(&mut out, run_dir, &traced);
    }
    files.extend(traced);
    write_report(run_dir, split, out, files)
}
