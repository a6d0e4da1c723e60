//! `experiment generalise`: both variants (independent and joint) trained on one scene or scene
//! family, evaluated on its own held-out test pairs and on every pair of each held-out scene
//! (datasets generated from scenes the training data never came from). One row per evaluation
//! set: both branches' frame and macro accuracy, the scarce classes, the majority-class share
//! (what predicting one class everywhere would score), S and agreement, as mean and spread over
//! seeds; written as `generalise.{json,md}` with the caller's provenance lines.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::Serialize;

use super::TrainError;
use super::epochs::Progress;
use super::experiment::{
    ExperimentRun, JointStart, JointVsIndependent, Spread, experiment_provenance, metric_rows,
    spread, train_variants, variants_sentence,
};
use super::joint::evaluate_joint;
use crate::data::SplitName;
use crate::eval::joint::JointEvaluation;
use crate::eval::metrics::Evaluation;

/// One held-out scene: a name for the table and its dataset folders.
#[derive(Clone, Debug, Serialize)]
pub struct HeldOut {
    pub name: String,
    pub data: Vec<PathBuf>,
}

/// A generalisation request.
pub struct Generalise {
    /// The training data (a scene or a family) and what both variants share.
    pub train: JointVsIndependent,
    pub held_out: Vec<HeldOut>,
}

/// One row: one variant on one evaluation set.
#[derive(Clone, Debug, Serialize)]
pub struct GeneraliseRow {
    pub variant: String,
    pub set: String,
    pub pairs: usize,
    pub human_frames: usize,
    pub robot_frames: usize,
    /// Metric name -> mean and spread over seeds.
    pub metrics: BTreeMap<String, Spread>,
}

#[derive(Clone, Debug, Serialize)]
pub struct GeneraliseTable {
    pub seeds: usize,
    pub lambda: f64,
    /// Where the joint variant's heads started.
    pub joint_start: JointStart,
    pub provenance: Vec<String>,
    pub train: Vec<PathBuf>,
    pub held_out: Vec<HeldOut>,
    pub rows: Vec<GeneraliseRow>,
    pub runs: Vec<ExperimentRun>,
}

/// The name of the training data's own test pairs in the table.
pub const OWN_TEST: &str = "training scene, test pairs";

/// Share of the most frequent true class (rows of the confusion matrix).
fn majority_share(evaluation: &Evaluation) -> f64 {
    let counts: Vec<usize> = evaluation
        .confusion
        .iter()
        .map(|row| row.iter().sum())
        .collect();
    let total: usize = counts.iter().sum();
    counts.iter().copied().max().unwrap_or(0) as f64 / total.max(1) as f64
}

/// The page's columns: (header, metric name).
const COLUMNS: [(&str, &str); 12] = [
    ("robot acc", "robot frame_accuracy"),
    ("robot macro", "robot macro_accuracy"),
    ("robot grasping", "robot grasping"),
    ("robot lifting", "robot lifting"),
    ("robot majority", "robot majority"),
    ("human acc", "human frame_accuracy"),
    ("human macro", "human macro_accuracy"),
    ("human grasping", "human grasping"),
    ("human lifting", "human lifting"),
    ("human majority", "human majority"),
    ("S", "alignment_score"),
    ("agreement", "agreement"),
];

fn row_metrics(evaluations: &[&JointEvaluation]) -> BTreeMap<String, Spread> {
    let mut metrics = BTreeMap::new();
    let mut rows = metric_rows();
    rows.push((
        "human majority".into(),
        Box::new(|e: &JointEvaluation| majority_share(&e.human)),
    ));
    rows.push((
        "robot majority".into(),
        Box::new(|e: &JointEvaluation| majority_share(&e.robot)),
    ));
    for (name, value) in rows {
        let values: Vec<f64> = evaluations
            .iter()
            .map(|e| value(e))
            .filter(|v| v.is_finite())
            .collect();
        if !values.is_empty() {
            metrics.insert(name, spread(&values));
        }
    }
    metrics
}

/// Trains (or continues) both variants over the seeds under `request.train.out`, evaluates each
/// on the training data's test pairs and on every held-out set, and writes
/// `out/generalise.{json,md}`.
pub fn generalise(
    request: &Generalise,
    progress: &mut dyn FnMut(Progress),
) -> Result<GeneraliseTable, TrainError> {
    let train = &request.train;
    if request.held_out.is_empty() {
        return Err(TrainError::Config(
            "name at least one held-out scene (--held-out NAME=DIR)".into(),
        ));
    }
    for held in &request.held_out {
        if let Some(shared) = held.data.iter().find(|d| train.data.contains(d)) {
            return Err(TrainError::Config(format!(
                "held-out scene {}: {} is also training data; a held-out scene must be one the \
                 runs never trained on",
                held.name,
                shared.display()
            )));
        }
    }
    let trained = train_variants(train, progress)?;
    let mut sets: Vec<(String, &[PathBuf], Option<SplitName>)> =
        vec![(OWN_TEST.to_string(), &train.data, Some(SplitName::Test))];
    sets.extend(
        request
            .held_out
            .iter()
            .map(|h| (h.name.clone(), h.data.as_slice(), None)),
    );
    let mut runs = Vec::new();
    for (variant, seed, run) in &trained {
        for (name, data, split) in &sets {
            progress(Progress::Info(format!(
                "{variant}, seed {seed}: evaluating on {name}"
            )));
            let evaluation =
                evaluate_joint(run, data, *split, train.cache_dir.as_deref(), progress)?.evaluation;
            runs.push(ExperimentRun {
                variant: (*variant).into(),
                seed: *seed,
                run: run.clone(),
                column: name.clone(),
                evaluation,
            });
        }
    }
    let mut rows = Vec::new();
    for variant in ["independent", "joint"] {
        for (name, _, _) in &sets {
            let mine: Vec<&JointEvaluation> = runs
                .iter()
                .filter(|r| r.variant == variant && &r.column == name)
                .map(|r| &r.evaluation)
                .collect();
            let Some(first) = mine.first() else {
                continue;
            };
            rows.push(GeneraliseRow {
                variant: variant.into(),
                set: name.clone(),
                pairs: first.pairs,
                human_frames: first.human.frames,
                robot_frames: first.robot.frames,
                metrics: row_metrics(&mine),
            });
        }
    }
    let table = GeneraliseTable {
        seeds: train.seeds,
        lambda: train.config.lambda,
        joint_start: train.joint_start,
        provenance: {
            let roles: Vec<String> = request
                .held_out
                .iter()
                .map(|h| format!("held out, {}", h.name))
                .collect();
            let mut data = vec![("train", train.data.as_slice())];
            for (role, held) in roles.iter().zip(&request.held_out) {
                data.push((role, &held.data));
            }
            experiment_provenance(
                &train.provenance,
                &data,
                &train.config,
                train.seeds,
                train.vary_split,
            )
        },
        train: train.data.clone(),
        held_out: request.held_out.clone(),
        rows,
        runs,
    };
    write_page(&table, &train.out)?;
    Ok(table)
}

fn write_page(table: &GeneraliseTable, out: &std::path::Path) -> Result<(), TrainError> {
    use std::fmt::Write;
    let json = serde_json::to_string_pretty(table).expect("serialisable");
    crate::vocab::fsio::write_atomic(&out.join("generalise.json"), json.as_bytes())?;
    let names = |d: &[PathBuf]| {
        d.iter()
            .map(|p| format!("`{}`", p.display()))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let mut md = String::from("# Generalisation to held-out scenes\n\n");
    for line in &table.provenance {
        writeln!(md, "- {line}").expect("write to String");
    }
    writeln!(
        md,
        "\nTrained on {} (\"{OWN_TEST}\": its held-out test pairs); evaluated as well on every \
         pair of each held-out scene, never trained on: {}. {} seed(s). {}. Mean ± standard \
         deviation over seeds; frame \
         accuracy counts every frame, macro accuracy averages the classes present, majority is \
         the share of the most frequent class (what one constant prediction scores).\n",
        names(&table.train),
        table
            .held_out
            .iter()
            .map(|h| format!("{} ({})", h.name, names(&h.data)))
            .collect::<Vec<_>>()
            .join(", "),
        table.seeds,
        variants_sentence(table.lambda, table.joint_start)
    )
    .expect("write to String");
    for variant in ["independent", "joint"] {
        writeln!(md, "## {variant}\n").expect("write to String");
        md.push_str("| evaluation set | pairs | frames (human / robot) |");
        for (header, _) in COLUMNS {
            write!(md, " {header} |").expect("write to String");
        }
        md.push_str("\n|---|---|---|");
        md.push_str(&"---|".repeat(COLUMNS.len()));
        md.push('\n');
        for row in table.rows.iter().filter(|r| r.variant == variant) {
            write!(
                md,
                "| {} | {} | {} / {} |",
                row.set, row.pairs, row.human_frames, row.robot_frames
            )
            .expect("write to String");
            for (_, metric) in COLUMNS {
                let cell = row.metrics.get(metric).map_or("-".to_string(), |s| {
                    if table.seeds > 1 {
                        s.cell()
                    } else {
                        format!("{:.3}", s.mean)
                    }
                });
                write!(md, " {cell} |").expect("write to String");
            }
            md.push('\n');
        }
        md.push('\n');
    }
    crate::vocab::fsio::write_atomic(&out.join("generalise.md"), md.as_bytes())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_majority_share_is_the_largest_true_class_over_all_frames() {
        let mut evaluation = Evaluation::new(
            &[crate::vocab::phase::Phase::Nothing; 3],
            &[[0.125; crate::vocab::phase::Phase::COUNT]; 3],
            &[1.0; crate::vocab::phase::Phase::COUNT],
        );
        assert_eq!(majority_share(&evaluation), 1.0);
        evaluation.confusion = vec![vec![0; 8]; 8];
        evaluation.confusion[0][3] = 2;
        evaluation.confusion[5][5] = 6;
        assert_eq!(majority_share(&evaluation), 0.75);
    }
}
