//! Experiments over joint runs, each written as a Markdown + JSON table and PNGs.
//!
//! `joint-vs-independent`: on the same data, split and seeds, the two branches trained
//! independently (two single-branch runs, each trained and selected on its own validation
//! split, assembled side by side: [`super::independent`]) against joint training (lambda > 0,
//! from fresh heads or fine-tuned from the independent runs: [`JointStart`]). Both are evaluated on the held-out test pairs; the table holds
//! each branch's per-class accuracy, S and the agreement, as mean and spread over seeds.
//!
//! `cross-scene`: the same two variants trained on one scene, evaluated on its held-out test
//! pairs and on every pair of another scene the runs never saw.
//!
//! `augment`: a small target set alone vs the target plus train-only synthetic data, each
//! variant with its own per-frame robot model and heads, on the target's held-out pairs.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::TrainError;
use super::epochs::Progress;
use super::independent::{IndependentRuns, train_independent};
use super::joint::{JointRequest, evaluate_joint, train_joint};
use crate::data::SplitName;
use crate::eval::joint::JointEvaluation;
use crate::eval::plots;
use crate::run::config::{JointConfig, RobotConfig};
use crate::vocab::choice::Choice;
use crate::vocab::phase::Phase;

/// A joint-vs-independent request.
pub struct JointVsIndependent {
    pub data: Vec<PathBuf>,
    pub out: PathBuf,
    /// The joint configuration both variants share (`lambda` is the joint variant's).
    pub config: JointConfig,
    pub seeds: usize,
    pub cache_dir: Option<PathBuf>,
    /// Lines stating when, where and how the table was made (date, commit, machine, command),
    /// written at the top of its page; the experiment adds its data and seeds.
    pub provenance: Vec<String>,
    /// Whether seed k also splits with split seed `split.seed + k` (so the spread over seeds
    /// covers the choice of test pairs too); false keeps one split for every seed (runs
    /// started from init runs need the split those were trained on).
    pub vary_split: bool,
    /// Where the joint variant's heads start.
    pub joint_start: JointStart,
}

/// Where the joint variant's heads start: fresh seeded heads (the default), or the independent
/// variant's two single-branch runs of the same seed and split, fine-tuned jointly.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JointStart {
    #[default]
    Fresh,
    Independent,
}

impl crate::vocab::choice::Choice for JointStart {
    const CHOICES: &'static [crate::vocab::choice::Named<Self>] = &[
        crate::vocab::choice::Named {
            value: JointStart::Fresh,
            name: "fresh",
            aliases: &[],
            help: "Seeded heads, trained jointly from the start (the default)",
        },
        crate::vocab::choice::Named {
            value: JointStart::Independent,
            name: "independent",
            aliases: &[],
            help: "The independent variant's two single-branch runs, fine-tuned jointly",
        },
    ];
}

/// A cross-scene request: both variants trained on `train` (one scene), evaluated on the
/// held-out test pairs of `train` and on every pair of `test` (another scene).
pub struct CrossScene {
    pub train: JointVsIndependent,
    pub test: Vec<PathBuf>,
}

/// One trained and evaluated run of an experiment.
#[derive(Clone, Debug, Serialize)]
pub struct ExperimentRun {
    pub variant: String,
    pub seed: u64,
    pub run: PathBuf,
    /// The table column it counts in: the variant, or variant and evaluation set.
    pub column: String,
    pub evaluation: JointEvaluation,
}

/// Mean, sample standard deviation and 95 % interval of the mean over seeds (each seed its own
/// split and initialisation).
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Spread {
    pub mean: f64,
    pub std: f64,
    /// Values it summarises.
    pub count: usize,
    /// Student t interval of the mean, mean ± t(0.975, n - 1) std / sqrt(n); absent (null)
    /// for a single value.
    pub ci95: Option<[f64; 2]>,
}

impl Spread {
    /// The table cell: `mean ± std`, with `[low, high]` (the 95 % interval) from two values on.
    pub fn cell(&self) -> String {
        match self.ci95 {
            Some([low, high]) => {
                format!("{:.3} ± {:.3} [{low:.3}, {high:.3}]", self.mean, self.std)
            }
            None => format!("{:.3} ± {:.3}", self.mean, self.std),
        }
    }
}

pub(super) fn spread(values: &[f64]) -> Spread {
    use statrs::distribution::{ContinuousCDF, StudentsT};
    let n = values.len().max(1) as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = if values.len() > 1 {
        values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    let std = var.sqrt();
    let ci95 = (values.len() > 1).then(|| {
        let t = StudentsT::new(0.0, 1.0, n - 1.0)
            .expect("n - 1 >= 1 degrees of freedom")
            .inverse_cdf(0.975);
        let half = t * std / n.sqrt();
        [mean - half, mean + half]
    });
    Spread {
        mean,
        std,
        count: values.len(),
        ci95,
    }
}

/// An experiment's table: metric name -> column -> spread over seeds.
#[derive(Clone, Debug, Serialize)]
pub struct ExperimentTable {
    pub experiment: String,
    pub seeds: usize,
    pub lambda: f64,
    /// Test pairs of the first column (the held-out pairs of the training data).
    pub test_pairs: usize,
    /// When, where and how it was made, and from which data and seeds.
    pub provenance: Vec<String>,
    pub columns: Vec<String>,
    pub metrics: BTreeMap<String, BTreeMap<String, Spread>>,
    pub runs: Vec<ExperimentRun>,
}

/// The provenance lines of an experiment's data: per root its `manifest.json` digest (as runs
/// record it), scene file and hash, generator seed and pair count, or that it has none.
pub fn data_provenance(role: &str, roots: &[PathBuf]) -> Vec<String> {
    use crate::formats::episode::{layout, manifest};
    roots
        .iter()
        .map(|root| {
            let path = root.join(layout::MANIFEST_FILE);
            let what = match std::fs::read(&path) {
                Err(_) => "no manifest.json (real RH20T, imported or hand-made data)".to_string(),
                Ok(bytes) => match manifest::Manifest::read(&path) {
                    Ok(m) => format!(
                        "manifest sha256 {}, scene `{}` (sha256 {}), generator seed {}, {} pairs",
                        &manifest::sha256_hex(&bytes)[..12],
                        m.job.scene_file,
                        m.job.scene_sha256.get(..12).unwrap_or(&m.job.scene_sha256),
                        m.job.generator_seed,
                        m.episodes.len()
                    ),
                    Err(e) => format!("unreadable manifest.json: {e}"),
                },
            };
            format!("data ({role}): `{}`: {what}", root.display())
        })
        .collect()
}

/// A results page's provenance block: one `- line` per provenance line (date, commit,
/// machine, command, data, seeds), as every page written by a command opens.
pub fn provenance_markdown(lines: &[String]) -> String {
    lines.iter().map(|line| format!("- {line}\n")).collect()
}

/// An experiment's provenance: the caller's lines (date, commit, machine, command), each data
/// role's roots and the seeds.
pub fn experiment_provenance(
    base: &[String],
    data: &[(&str, &[PathBuf])],
    config: &JointConfig,
    seeds: usize,
    vary_split: bool,
) -> Vec<String> {
    let mut lines = base.to_vec();
    for (role, roots) in data {
        lines.extend(data_provenance(role, roots));
    }
    lines.push(seeds_provenance(config, seeds, vary_split));
    lines
}

/// How the page names its two variants.
pub(super) fn variants_sentence(lambda: f64, start: JointStart) -> String {
    let start = match start {
        JointStart::Fresh => "from fresh heads",
        JointStart::Independent => "fine-tuned from the independent runs",
    };
    format!(
        "Joint: lambda {lambda}, {start}; independent: two single-branch runs (a human run and a \
         robot sequence run), each trained and selected on its own validation split"
    )
}

/// The provenance line of an experiment's seeds and split.
fn seeds_provenance(config: &JointConfig, seeds: usize, vary_split: bool) -> String {
    let first = config.train.seed;
    let split = &config.split;
    let last = first + seeds.max(1) as u64 - 1;
    let split_seeds = if vary_split {
        format!(
            "split seeds {}..={} (one per seed)",
            split.seed,
            split.seed + seeds.max(1) as u64 - 1
        )
    } else {
        format!("split seed {} for every seed", split.seed)
    };
    format!(
        "seeds: {seeds} (train seeds {first}..={last}), {split_seeds}, split by {}, fractions \
         {} / {} / {}",
        split.split_by.choice_name(),
        split.train_fraction,
        split.val_fraction,
        split.test_fraction
    )
}

impl ExperimentTable {
    /// The table of `runs` over `columns` (each column's metrics as mean and spread).
    fn new(
        experiment: &str,
        seeds: usize,
        lambda: f64,
        columns: &[&str],
        runs: Vec<ExperimentRun>,
        provenance: Vec<String>,
    ) -> ExperimentTable {
        let columns: Vec<String> = columns.iter().map(|c| c.to_string()).collect();
        ExperimentTable {
            experiment: experiment.into(),
            seeds,
            lambda,
            test_pairs: runs.first().map_or(0, |r| r.evaluation.pairs),
            provenance,
            metrics: tabulate(&runs, &columns),
            columns,
            runs,
        }
    }
}

const VARIANTS: [&str; 2] = ["independent", "joint"];

/// One metric of an evaluation (NaN where it does not apply).
pub(super) type Metric = Box<dyn Fn(&JointEvaluation) -> f64>;

/// Metric rows in table order.
pub(super) fn metric_rows() -> Vec<(String, Metric)> {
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
        (
            "human calibration_error".into(),
            Box::new(|e| e.human.calibration_error),
        ),
        (
            "robot calibration_error".into(),
            Box::new(|e| e.robot.calibration_error),
        ),
        (
            "prior alignment_score".into(),
            Box::new(|e| e.baselines.prior.scores.alignment_score),
        ),
        (
            "prior agreement".into(),
            Box::new(|e| e.baselines.prior.scores.agreement),
        ),
        (
            "labels alignment_score".into(),
            Box::new(|e| e.baselines.labels.scores.alignment_score),
        ),
        (
            "labels agreement".into(),
            Box::new(|e| e.baselines.labels.scores.agreement),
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

/// Trains (or continues) both variants over the seeds under `request.out`
/// (`seed-S-independent`, `seed-S-joint`); returns (variant, seed, run folder).
pub(super) fn train_variants(
    request: &JointVsIndependent,
    progress: &mut dyn FnMut(Progress),
) -> Result<Vec<(&'static str, u64, PathBuf)>, TrainError> {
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
    let varied = request.vary_split && request.seeds > 1;
    if varied && (request.config.init_human.is_some() || request.config.init_robot.is_some()) {
        return Err(TrainError::Config(
            "init_human and init_robot runs were trained on one split, so seeds cannot vary the \
             split: pass --same-split (or start the heads fresh)"
                .into(),
        ));
    }
    let mut runs = Vec::new();
    for s in 0..request.seeds as u64 {
        let seed = request.config.train.seed + s;
        let mut split = request.config.split.clone();
        let mut frames_run = request.config.robot.frames_run.clone();
        if varied && s > 0 {
            split.seed += s;
            if let Some(source) = &frames_run {
                frames_run = Some(split_frames_run(request, source, &split, progress)?);
            }
        }
        let mut config = request.config.clone();
        config.train.seed = seed;
        config.split = split.clone();
        config.robot.frames_run.clone_from(&frames_run);
        // The independent variant: two single-branch runs, each selected on its own val split.
        let run = request.out.join(format!("seed-{seed}-independent"));
        progress(Progress::Info(format!(
            "independent (two single-branch runs), seed {seed}: {}",
            run.display()
        )));
        let independent = train_independent(
            &request.data,
            &config,
            &IndependentRuns::beside(&run),
            request.cache_dir.as_deref(),
            progress,
        )?;
        runs.push(("independent", seed, run));
        if request.joint_start == JointStart::Independent {
            config.init_human.clone_from(&independent.init_human);
            config.init_robot.clone_from(&independent.init_robot);
        }
        let run = request.out.join(format!("seed-{seed}-joint"));
        progress(Progress::Info(format!(
            "joint (lambda {lambda}, {} heads), seed {seed}: {}",
            request.joint_start.choice_name(),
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
        runs.push(("joint", seed, run));
    }
    Ok(runs)
}

/// The per-frame robot model of `source`'s configuration trained on `split` (under
/// `out/frames-split-SEED`, or continued there): a joint run on another split must not start
/// from a frames run that saw its test pairs.
fn split_frames_run(
    request: &JointVsIndependent,
    source: &Path,
    split: &crate::data::SplitConfig,
    progress: &mut dyn FnMut(Progress),
) -> Result<PathBuf, TrainError> {
    let rc: super::RunConfig = crate::run::read_json(source, crate::run::CONFIG_FILE)?;
    let mut robot = rc.robot_config(source)?.clone();
    if robot.sequence.is_some() {
        return Err(crate::run::run_error(
            source,
            "robot.frames_run must be a per-frame robot run, not a sequence run",
        )
        .into());
    }
    robot.split = split.clone();
    let out = request.out.join(format!("frames-split-{}", split.seed));
    progress(Progress::Info(format!(
        "split seed {}: per-frame robot model {} (as {})",
        split.seed,
        out.display(),
        source.display()
    )));
    super::train_robot(
        &super::robot::RobotRequest {
            data: request.data.clone(),
            out: out.clone(),
            config: robot,
            resume: true,
            cache_dir: request.cache_dir.clone(),
        },
        progress,
    )?;
    Ok(out)
}

/// Metric name -> column -> spread over the runs of that column.
fn tabulate(
    runs: &[ExperimentRun],
    columns: &[String],
) -> BTreeMap<String, BTreeMap<String, Spread>> {
    let mut metrics = BTreeMap::new();
    for (name, value) in metric_rows() {
        let mut by_column = BTreeMap::new();
        for column in columns {
            let values: Vec<f64> = runs
                .iter()
                .filter(|r| &r.column == column)
                .map(|r| value(&r.evaluation))
                .filter(|v| v.is_finite())
                .collect();
            if !values.is_empty() {
                by_column.insert(column.clone(), spread(&values));
            }
        }
        metrics.insert(name, by_column);
    }
    metrics
}

/// Trains (or continues) every run of the experiment under `out`, evaluates them on the test
/// pairs and writes `out/joint_vs_independent.{json,md}` and `out/per_class_accuracy.png`.
pub fn joint_vs_independent(
    request: &JointVsIndependent,
    progress: &mut dyn FnMut(Progress),
) -> Result<ExperimentTable, TrainError> {
    let trained = train_variants(request, progress)?;
    let mut runs = Vec::new();
    for (variant, seed, run) in trained {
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
            column: variant.into(),
            evaluation,
        });
    }
    let provenance = experiment_provenance(
        &request.provenance,
        &[("train and test", &request.data)],
        &request.config,
        request.seeds,
        request.vary_split,
    );
    let table = ExperimentTable::new(
        "joint-vs-independent",
        request.seeds,
        request.config.lambda,
        &VARIANTS,
        runs,
        provenance,
    );
    write_table(
        &table,
        &request.out,
        "joint_vs_independent",
        &format!(
            "# Joint vs independent training\n\n{} seed(s), {} held-out test pairs. {}. Mean ± \
             standard deviation over seeds.\n",
            table.seeds,
            table.test_pairs,
            variants_sentence(table.lambda, request.joint_start)
        ),
        &format!(
            "Per-class test accuracy, mean over {} seed(s): independent vs joint (lambda {})",
            table.seeds, table.lambda
        ),
    )?;
    Ok(table)
}

/// The cross-scene columns: each variant on the training scene's test pairs, then on the
/// other scene.
const CROSS_COLUMNS: [&str; 4] = [
    "independent, train scene",
    "joint, train scene",
    "independent, other scene",
    "joint, other scene",
];

/// Both variants trained on one scene (`request.train`, as joint-vs-independent) and evaluated
/// on its held-out test pairs and on every pair of another scene (`request.test`); writes
/// `out/cross_scene.{json,md}` and `out/cross_scene_per_class.png`. Runs already trained by a
/// joint-vs-independent experiment in the same folder are reused.
pub fn cross_scene(
    request: &CrossScene,
    progress: &mut dyn FnMut(Progress),
) -> Result<ExperimentTable, TrainError> {
    let train = &request.train;
    let trained = train_variants(train, progress)?;
    let mut runs = Vec::new();
    for (variant, seed, run) in trained {
        for (k, (data, split)) in [(&train.data, Some(SplitName::Test)), (&request.test, None)]
            .into_iter()
            .enumerate()
        {
            let evaluation =
                evaluate_joint(&run, data, split, train.cache_dir.as_deref(), progress)?.evaluation;
            runs.push(ExperimentRun {
                variant: variant.into(),
                seed,
                run: run.clone(),
                column: CROSS_COLUMNS[2 * k + usize::from(variant == "joint")].into(),
                evaluation,
            });
        }
    }
    let other_pairs = runs.get(1).map_or(0, |r| r.evaluation.pairs);
    let names = |d: &[PathBuf]| {
        d.iter()
            .map(|p| format!("`{}`", p.display()))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let provenance = experiment_provenance(
        &train.provenance,
        &[("train", &train.data), ("other scene", &request.test)],
        &train.config,
        train.seeds,
        train.vary_split,
    );
    let table = ExperimentTable::new(
        "cross-scene",
        train.seeds,
        train.config.lambda,
        &CROSS_COLUMNS,
        runs,
        provenance,
    );
    write_table(
        &table,
        &train.out,
        "cross_scene",
        &format!(
            "# Cross-scene: trained on one scene, evaluated on another\n\nTrained on {} \
             ({} held-out test pairs: \"train scene\"); evaluated as well on every pair of {} \
             ({other_pairs} pairs, never seen in training: \"other scene\"). {} seed(s). {}. \
             Mean ± standard deviation over seeds.\n",
            names(&train.data),
            table.test_pairs,
            names(&request.test),
            table.seeds,
            variants_sentence(table.lambda, train.joint_start)
        ),
        &format!(
            "Per-class accuracy on the other scene, mean over {} seed(s): independent vs joint",
            table.seeds
        ),
    )?;
    Ok(table)
}

/// Writes `out/STEM.{json,md}` and the per-class bars of the table's last two columns
/// (`out/per_class_accuracy.png` for joint-vs-independent, `out/STEM_per_class.png` otherwise).
fn write_table(
    table: &ExperimentTable,
    out: &Path,
    stem: &str,
    intro: &str,
    plot_title: &str,
) -> Result<(), TrainError> {
    use std::fmt::Write;
    let json = serde_json::to_string_pretty(table).expect("serialisable");
    crate::vocab::fsio::write_atomic(&out.join(format!("{stem}.json")), json.as_bytes())?;
    let plot = if stem == "joint_vs_independent" {
        "per_class_accuracy.png".to_string()
    } else {
        format!("{stem}_per_class.png")
    };
    let mut md = String::new();
    let (title, rest) = intro.split_once("\n\n").unwrap_or((intro, ""));
    writeln!(md, "{title}\n").expect("write to String");
    md.push_str(&provenance_markdown(&table.provenance));
    write!(md, "\n{rest}\n| metric |").expect("write to String");
    for c in &table.columns {
        write!(md, " {c} |").expect("write to String");
    }
    md.push_str("\n|---|");
    for _ in &table.columns {
        md.push_str("---|");
    }
    md.push('\n');
    for (name, _) in metric_rows() {
        write!(md, "| {name} |").expect("write to String");
        for c in &table.columns {
            let cell = table.metrics[&name]
                .get(c)
                .map_or("-".to_string(), Spread::cell);
            write!(md, " {cell} |").expect("write to String");
        }
        md.push('\n');
    }
    writeln!(md, "\n![per-class accuracy]({plot})").expect("write to String");
    crate::vocab::fsio::write_atomic(&out.join(format!("{stem}.md")), md.as_bytes())?;
    let shown = &table.columns[table.columns.len().saturating_sub(2)..];
    let mut series = Vec::new();
    for branch in ["human", "robot"] {
        for column in shown {
            let mut values = [f64::NAN; Phase::COUNT];
            for (c, phase) in Phase::ALL.iter().enumerate() {
                if let Some(s) = table.metrics[&format!("{branch} {}", phase.name())].get(column) {
                    values[c] = s.mean;
                }
            }
            series.push((format!("{branch}, {column}"), values));
        }
    }
    plots::class_bars(&series, &out.join(plot), plot_title)?;
    Ok(())
}

/// An augment request: a small target set alone vs the target plus synthetic data.
pub struct Augment {
    pub target: Vec<PathBuf>,
    pub synthetic: Vec<PathBuf>,
    pub out: PathBuf,
    /// The heads' configuration (its `robot.frames_run` and init runs must be unset: each
    /// variant trains its own per-frame robot model on its own data).
    pub config: JointConfig,
    /// The per-frame robot model each variant trains (`out/frames-VARIANT`).
    pub robot: RobotConfig,
    pub seeds: usize,
    pub cache_dir: Option<PathBuf>,
    /// As [`JointVsIndependent::provenance`].
    pub provenance: Vec<String>,
    /// As [`JointVsIndependent::vary_split`]: seed k splits the target with split seed
    /// `split.seed + k`, and each variant trains its per-frame robot model on that split
    /// (`out/frames-VARIANT-split-SEED`; the first split's is `out/frames-VARIANT`).
    pub vary_split: bool,
}

/// The augment columns.
const AUGMENT_COLUMNS: [&str; 2] = ["target only", "target + synthetic"];

/// What the augment table says about its data: the target's scenes and the synthetic set's
/// generator oversampling, from the manifests.
fn manifest_scenes(roots: &[PathBuf]) -> (Vec<String>, Vec<String>) {
    let mut scenes = Vec::new();
    let mut oversample = Vec::new();
    for root in roots {
        let path = root.join(crate::formats::episode::layout::MANIFEST_FILE);
        let job = std::fs::read_to_string(&path)
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .map(|m| m["job"].clone());
        match job {
            Some(job) => {
                scenes.push(format!(
                    "`{}` (scene {})",
                    root.display(),
                    job["scene_name"].as_str().unwrap_or("?")
                ));
                let factors: Vec<String> = job["oversample"]
                    .as_object()
                    .map(|o| o.iter().map(|(k, v)| format!("{k} x{v}")).collect())
                    .unwrap_or_default();
                oversample.push(if factors.is_empty() {
                    "none".to_string()
                } else {
                    factors.join(", ")
                });
            }
            None => {
                scenes.push(format!("`{}` (no alignsim manifest)", root.display()));
                oversample.push("unknown".into());
            }
        }
    }
    (scenes, oversample)
}

/// What `augment` refuses: no seeds, no data, or runs it would not train itself.
fn check_augment(request: &Augment) -> Result<(), TrainError> {
    if request.seeds == 0 {
        return Err(TrainError::Config("--seeds must be at least 1".into()));
    }
    if request.target.is_empty() || request.synthetic.is_empty() {
        return Err(TrainError::Config(
            "augment needs --target and --synthetic data".into(),
        ));
    }
    let c = &request.config;
    if c.robot.frames_run.is_some() || c.init_robot.is_some() || c.init_human.is_some() {
        return Err(TrainError::Config(
            "augment trains each variant's robot frames run and heads on that variant's own \
             data: leave robot.frames_run, init_human and init_robot unset"
                .into(),
        ));
    }
    Ok(())
}

/// One augment run: variant `k` (0 target only, 1 target + synthetic) of `seed` on
/// `target_split`: its per-frame robot model, its joint run and the run's test evaluation, with
/// the note on its train data and its test pairs' keys.
fn augment_run(
    request: &Augment,
    seed: u64,
    k: usize,
    target_split: &crate::data::SplitConfig,
    varied: bool,
    progress: &mut dyn FnMut(Progress),
) -> Result<(ExperimentRun, Option<String>, Vec<String>), TrainError> {
    let column = AUGMENT_COLUMNS[k];
    let slug = if k == 0 { "target" } else { "augmented" };
    let mut data = request.target.clone();
    let mut split = target_split.clone();
    if k == 1 {
        data.extend(request.synthetic.iter().cloned());
        split.train_only_roots = (request.target.len()..data.len()).collect();
    }
    let frames_run = request.out.join(if varied {
        format!("frames-{slug}-split-{}", split.seed)
    } else {
        format!("frames-{slug}")
    });
    progress(Progress::Info(format!(
        "{column}, split seed {}: per-frame robot model {}",
        split.seed,
        frames_run.display()
    )));
    let mut robot = request.robot.clone();
    robot.split = split.clone();
    super::train_robot(
        &super::robot::RobotRequest {
            data: data.clone(),
            out: frames_run.clone(),
            config: robot,
            resume: true,
            cache_dir: request.cache_dir.clone(),
        },
        progress,
    )?;
    let mut config = request.config.clone();
    config.train.seed = seed;
    config.split = split;
    config.robot.frames_run = Some(frames_run);
    let run = request.out.join(format!("seed-{seed}-{slug}"));
    progress(Progress::Info(format!(
        "{column}, seed {seed}: {}",
        run.display()
    )));
    train_joint(
        &JointRequest {
            data: data.clone(),
            out: run.clone(),
            config,
            resume: true,
            cache_dir: request.cache_dir.clone(),
        },
        progress,
    )?;
    let result = evaluate_joint(
        &run,
        &data,
        Some(SplitName::Test),
        request.cache_dir.as_deref(),
        progress,
    )?;
    let rc: super::RunConfig = crate::run::read_json(&run, crate::run::CONFIG_FILE)?;
    let note = rc.joint.as_ref().map(|j| {
        let count = |counts: &[usize], p: Phase| counts[p.index()];
        format!(
            "{column}, seed {seed}: {} train pairs, {} test pairs; train frames grasping / \
             lifting: human {} / {}, robot {} / {}",
            j.train_pairs,
            result.evaluation.pairs,
            count(&j.human_class_counts, Phase::Grasping),
            count(&j.human_class_counts, Phase::Lifting),
            count(&j.robot_class_counts, Phase::Grasping),
            count(&j.robot_class_counts, Phase::Lifting),
        )
    });
    let mut keys: Vec<String> = result.traces.iter().map(|t| t.key.clone()).collect();
    keys.sort();
    Ok((
        ExperimentRun {
            variant: column.to_string(),
            seed,
            run,
            column: column.to_string(),
            evaluation: result.evaluation,
        },
        note,
        keys,
    ))
}

/// Trains, per seed and variant, a per-frame robot model on that variant's data and the seed's
/// split (seed k splits with split seed `split.seed + k` unless `vary_split` is off), then the
/// joint run; evaluates every run on the target's held-out test pairs of its split (the same
/// pairs for both variants: the synthetic roots are train-only) and writes
/// `out/augment.{json,md}` and `out/augment_per_class.png`.
pub fn augment(
    request: &Augment,
    progress: &mut dyn FnMut(Progress),
) -> Result<ExperimentTable, TrainError> {
    check_augment(request)?;
    let c = &request.config;
    let mut runs = Vec::new();
    let mut notes = Vec::new();
    for s in 0..request.seeds as u64 {
        let seed = c.train.seed + s;
        let varied = request.vary_split && s > 0;
        let mut target_split = c.split.clone();
        if varied {
            target_split.seed += s;
        }
        let mut test_sets = Vec::new();
        for k in 0..AUGMENT_COLUMNS.len() {
            let (run, note, keys) = augment_run(request, seed, k, &target_split, varied, progress)?;
            notes.extend(note);
            test_sets.push(keys);
            runs.push(run);
        }
        if test_sets[0] != test_sets[1] {
            return Err(TrainError::Config(format!(
                "seed {seed}: the two variants' test pairs differ ({} vs {}): the synthetic \
                 roots must be train-only and the target listed first",
                test_sets[0].len(),
                test_sets[1].len()
            )));
        }
    }
    let (target_scenes, _) = manifest_scenes(&request.target);
    let (synthetic_scenes, oversample) = manifest_scenes(&request.synthetic);
    let provenance = experiment_provenance(
        &request.provenance,
        &[
            ("target", &request.target),
            ("synthetic, train only", &request.synthetic),
        ],
        c,
        request.seeds,
        request.vary_split,
    );
    let table = ExperimentTable::new(
        "augment",
        request.seeds,
        c.lambda,
        &AUGMENT_COLUMNS,
        runs,
        provenance,
    );
    let mut intro = format!(
        "# Augment: a small target set alone vs target + synthetic\n\nTarget: {}. Until real \
         RH20T frames are read, the target is itself synthetic: a domain-shifted scene (other \
         objects, colours, distractors), standing in for the real data. Synthetic: {} \
         (generator oversampling: {}), train-only: never validated or tested on. Both variants \
         are evaluated on the same held-out target test pairs of each split ({} pairs in the \
         first); each trains its own per-frame robot model and both heads (lambda {}) on its \
         own data and split. {} seed(s); mean ± standard deviation over seeds.\n\n",
        target_scenes.join(", "),
        synthetic_scenes.join(", "),
        oversample.join("; "),
        table.test_pairs,
        table.lambda,
        table.seeds
    );
    for note in &notes {
        intro.push_str(&format!("- {note}\n"));
    }
    write_table(
        &table,
        &request.out,
        "augment",
        &intro,
        &format!(
            "Per-class accuracy on the target's test pairs, mean over {} seed(s): target only \
             vs target + synthetic",
            table.seeds
        ),
    )?;
    Ok(table)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against Student t tables: t(0.975; 2) = 4.302653, t(0.975; 9) = 2.262157.
    #[test]
    fn spreads_give_the_student_t_interval_of_the_mean() {
        let s = spread(&[0.5, 0.7, 0.6]);
        assert!((s.mean - 0.6).abs() < 1e-12);
        assert!((s.std - 0.1).abs() < 1e-12);
        assert_eq!(s.count, 3);
        let [low, high] = s.ci95.unwrap();
        let half = 4.302_653 * 0.1 / 3f64.sqrt();
        assert!((low - (0.6 - half)).abs() < 1e-6, "{low}");
        assert!((high - (0.6 + half)).abs() < 1e-6, "{high}");
        assert_eq!(
            s.cell(),
            format!("0.600 ± 0.100 [{:.3}, {:.3}]", 0.6 - half, 0.6 + half)
        );
        let ten: Vec<f64> = (0..10).map(f64::from).collect();
        let s = spread(&ten);
        let half = 2.262_157 * s.std / 10f64.sqrt();
        assert!((s.ci95.unwrap()[1] - (4.5 + half)).abs() < 1e-6);
        // One value: no interval, and the cell says so by leaving it out.
        let one = spread(&[0.25]);
        assert_eq!((one.std, one.ci95, one.count), (0.0, None, 1));
        assert_eq!(one.cell(), "0.250 ± 0.000");
    }
}
