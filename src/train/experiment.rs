//! Experiments over joint runs, each written as a Markdown + JSON table and PNGs.
//!
//! `joint-vs-independent`: on the same data, split and seeds, the two branches trained
//! independently (a joint run with lambda 0: the loss is the sum of the two cross-entropies,
//! whose parameters are disjoint, so each head gets exactly its own branch's gradient) against
//! joint training (lambda > 0). Both are evaluated on the held-out test pairs; the table holds
//! each branch's per-class accuracy, S and the agreement, as mean and spread over seeds.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::TrainError;
use super::joint::{JointConfig, JointEvaluation, JointRequest, evaluate_joint, train_joint};
use super::robot::Progress;
use crate::data::SplitName;
use crate::eval::plots;
use crate::phase::Phase;

/// A joint-vs-independent request.
pub struct JointVsIndependent {
    pub data: Vec<PathBuf>,
    pub out: PathBuf,
    /// The joint configuration both variants share (`lambda` is the joint variant's).
    pub config: JointConfig,
    pub seeds: usize,
    pub cache_dir: Option<PathBuf>,
}

/// One trained and evaluated run of the experiment.
#[derive(Clone, Debug, Serialize)]
pub struct ExperimentRun {
    pub variant: String,
    pub seed: u64,
    pub run: PathBuf,
    pub evaluation: JointEvaluation,
}

/// Mean and sample standard deviation over seeds.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Spread {
    pub mean: f64,
    pub std: f64,
}

fn spread(values: &[f64]) -> Spread {
    let n = values.len().max(1) as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = if values.len() > 1 {
        values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    Spread {
        mean,
        std: var.sqrt(),
    }
}

/// The experiment's table: metric name -> variant -> spread over seeds.
#[derive(Clone, Debug, Serialize)]
pub struct ExperimentTable {
    pub experiment: String,
    pub seeds: usize,
    pub lambda: f64,
    pub test_pairs: usize,
    pub metrics: BTreeMap<String, BTreeMap<String, Spread>>,
    pub runs: Vec<ExperimentRun>,
}

const VARIANTS: [&str; 2] = ["independent", "joint"];

/// One metric of an evaluation (NaN where it does not apply).
type Metric = Box<dyn Fn(&JointEvaluation) -> f64>;

/// Metric rows in table order.
fn metric_rows() -> Vec<(String, Metric)> {
    let mut rows: Vec<(String, Metric)> = vec![
        (
            "alignment_score".into(),
            Box::new(|e| e.scores.alignment_score),
        ),
        (
            "alignment_soft".into(),
            Box::new(|e| e.scores.alignment_soft),
        ),
        ("agreement".into(), Box::new(|e| e.scores.agreement)),
        (
            "human frame_accuracy".into(),
            Box::new(|e| e.human.frame_accuracy),
        ),
        (
            "human macro_accuracy".into(),
            Box::new(|e| e.human.macro_accuracy),
        ),
        (
            "robot frame_accuracy".into(),
            Box::new(|e| e.robot.frame_accuracy),
        ),
        (
            "robot macro_accuracy".into(),
            Box::new(|e| e.robot.macro_accuracy),
        ),
    ];
    for branch in ["human", "robot"] {
        for phase in Phase::ALL {
            rows.push((
                format!("{branch} {}", phase.name()),
                Box::new(move |e: &JointEvaluation| {
                    let eval = if branch == "human" {
                        &e.human
                    } else {
                        &e.robot
                    };
                    eval.per_class_accuracy
                        .get(phase.name())
                        .copied()
                        .unwrap_or(f64::NAN)
                }),
            ));
        }
    }
    rows
}

/// Trains (or continues) every run of the experiment under `out`, evaluates them on the test
/// pairs and writes `out/joint_vs_independent.{json,md}` and `out/per_class_accuracy.png`.
pub fn joint_vs_independent(
    request: &JointVsIndependent,
    progress: &mut dyn FnMut(Progress),
) -> Result<ExperimentTable, TrainError> {
    if request.seeds == 0 {
        return Err(TrainError::Config("--seeds must be at least 1".into()));
    }
    request.config.validate()?;
    let lambda = request.config.lambda;
    if lambda == 0.0 {
        return Err(TrainError::Config(
            "lambda = 0: the joint variant needs lambda > 0 (the independent one uses 0)".into(),
        ));
    }
    let mut runs = Vec::new();
    for s in 0..request.seeds as u64 {
        let seed = request.config.train.seed + s;
        for variant in VARIANTS {
            let mut config = request.config.clone();
            config.train.seed = seed;
            config.lambda = if variant == "joint" { lambda } else { 0.0 };
            let run = request.out.join(format!("seed-{seed}-{variant}"));
            progress(Progress::Info(format!(
                "{variant} (lambda {}), seed {seed}: {}",
                config.lambda,
                run.display()
            )));
            train_joint(
                &JointRequest {
                    data: request.data.clone(),
                    out: run.clone(),
                    config,
                    resume: true,
                    cache_dir: request.cache_dir.clone(),
                },
                progress,
            )?;
            let evaluation = evaluate_joint(
                &run,
                &request.data,
                Some(SplitName::Test),
                request.cache_dir.as_deref(),
                progress,
            )?
            .evaluation;
            runs.push(ExperimentRun {
                variant: variant.into(),
                seed,
                run,
                evaluation,
            });
        }
    }
    let mut metrics = BTreeMap::new();
    for (name, value) in metric_rows() {
        let mut by_variant = BTreeMap::new();
        for variant in VARIANTS {
            let values: Vec<f64> = runs
                .iter()
                .filter(|r| r.variant == variant)
                .map(|r| value(&r.evaluation))
                .filter(|v| v.is_finite())
                .collect();
            if !values.is_empty() {
                by_variant.insert(variant.to_string(), spread(&values));
            }
        }
        metrics.insert(name, by_variant);
    }
    let table = ExperimentTable {
        experiment: "joint-vs-independent".into(),
        seeds: request.seeds,
        lambda,
        test_pairs: runs.first().map_or(0, |r| r.evaluation.pairs),
        metrics,
        runs,
    };
    write_table(&table, &request.out)?;
    Ok(table)
}

fn write_table(table: &ExperimentTable, out: &Path) -> Result<(), TrainError> {
    use std::fmt::Write;
    let json = serde_json::to_string_pretty(table).expect("serialisable");
    crate::fsio::write_atomic(&out.join("joint_vs_independent.json"), json.as_bytes())?;
    let mut md = format!(
        "# Joint vs independent training\n\n{} seed(s), lambda {} for the joint variant (0 for \
         the independent one), {} held-out test pairs. Mean ± standard deviation over seeds.\n\n\
         | metric | independent | joint |\n|---|---|---|\n",
        table.seeds, table.lambda, table.test_pairs
    );
    for (name, _) in metric_rows() {
        let cell = |variant: &str| {
            table.metrics[&name]
                .get(variant)
                .map_or("-".to_string(), |s| format!("{:.3} ± {:.3}", s.mean, s.std))
        };
        writeln!(
            md,
            "| {name} | {} | {} |",
            cell("independent"),
            cell("joint")
        )
        .expect("write to String");
    }
    md.push_str("\n![per-class accuracy](per_class_accuracy.png)\n");
    crate::fsio::write_atomic(&out.join("joint_vs_independent.md"), md.as_bytes())?;
    let mut series = Vec::new();
    for branch in ["human", "robot"] {
        for variant in VARIANTS {
            let mut values = [f64::NAN; Phase::COUNT];
            for (c, phase) in Phase::ALL.iter().enumerate() {
                if let Some(s) = table.metrics[&format!("{branch} {}", phase.name())].get(variant) {
                    values[c] = s.mean;
                }
            }
            series.push((format!("{branch}, {variant}"), values));
        }
    }
    plots::class_bars(
        &series,
        &out.join("per_class_accuracy.png"),
        &format!(
            "Per-class test accuracy, mean over {} seed(s): independent vs joint (lambda {})",
            table.seeds, table.lambda
        ),
    )?;
    Ok(())
}
