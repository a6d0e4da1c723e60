//! `alignsim eval` as a library call: a run folder's model on a split of its data (or on any
//! data), the metrics, the report, `RUN/eval_SPLIT.json` and, when asked, every frame's
//! prediction as CSV. Single-branch runs (robot frames or sequence, human) and joint runs.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::data::cache::VoxelCache;
use crate::data::index::{IndexOptions, SampleIndex};
use crate::data::{Split, SplitName};
use crate::eval::joint::{JointEvaluation, JointResult, PairTrace};
use crate::eval::metrics::argmax;
use crate::eval::report::{ReportFiles, branch_report, joint_report};
use crate::eval::{Evaluation, SegmentMetrics, argmax_phases, segment_metrics};
use crate::infer::{predict_robot, predict_sequence};
use crate::model::DeviceChoice;
use crate::run::{self, Branch, RunConfig, run_error};
use crate::train::human::{human_index, predict_human};
use crate::train::robot::{load_robot_model, robot_index};
use crate::train::sequence::load_sequence_model;
use crate::train::{Progress, TrainError};
use crate::vocab::choice::{Choice, Named};
use crate::vocab::fsio::write_atomic;
use crate::vocab::phase::Phase;

/// Which episodes an evaluation reads.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EvalSplit {
    /// The run's test split (`split.json`).
    #[default]
    Test,
    /// The run's validation split.
    Val,
    /// Every episode of the data, for data the run never saw (another scene).
    All,
}

impl Choice for EvalSplit {
    const CHOICES: &'static [Named<Self>] = &[
        Named {
            value: EvalSplit::Test,
            name: "test",
            aliases: &[],
            help: "The run's test split (the default)",
        },
        Named {
            value: EvalSplit::Val,
            name: "val",
            aliases: &[],
            help: "The run's validation split",
        },
        Named {
            value: EvalSplit::All,
            name: "all",
            aliases: &[],
            help: "Every episode of --data, for data the run never saw (another scene)",
        },
    ];
}

impl EvalSplit {
    /// The part of `split.json` it reads (`None`: all of the data).
    pub fn split_name(self) -> Option<SplitName> {
        match self {
            EvalSplit::Test => Some(SplitName::Test),
            EvalSplit::Val => Some(SplitName::Val),
            EvalSplit::All => None,
        }
    }
}

/// What to evaluate, and where.
#[derive(Clone, Debug)]
pub struct EvalRequest {
    /// A run folder written by `alignsim train`.
    pub run: PathBuf,
    /// Dataset folders or sources, as [`run_data`] resolves them.
    pub data: Vec<PathBuf>,
    pub split: EvalSplit,
    /// Where a single-branch run's model runs (a joint run evaluates on its own device).
    pub device: DeviceChoice,
    /// Voxel and feature cache folder (as for training).
    pub cache: Option<PathBuf>,
    /// Also write every frame's prediction here as CSV.
    pub predictions: Option<PathBuf>,
}

/// `RUN/eval_SPLIT.json` of a single-branch run.
#[derive(Clone, Debug, Serialize)]
pub struct BranchReport {
    pub run: String,
    pub split: &'static str,
    pub episodes: usize,
    #[serde(flatten)]
    pub evaluation: Evaluation,
    /// Within-episode figures: one-frame-tolerant accuracy, edit score, segmental F1.
    pub segments: SegmentMetrics,
    /// Why the figures may not be what they seem (see [`eval_warnings`]); empty when none.
    pub warnings: Vec<String>,
}

/// `RUN/eval_SPLIT.json` of a joint run.
#[derive(Serialize)]
struct JointReport<'a> {
    run: String,
    split: &'a str,
    #[serde(flatten)]
    evaluation: &'a JointEvaluation,
    warnings: &'a [String],
}

/// What an evaluation found and wrote.
pub enum RunEvaluation {
    Branch {
        report: Box<BranchReport>,
        files: ReportFiles,
        /// The JSON written to `RUN/eval_SPLIT.json`.
        json: String,
    },
    Joint {
        result: Box<JointResult>,
        files: ReportFiles,
        json: String,
        /// Why the figures may not be what they seem (see [`eval_warnings`]).
        warnings: Vec<String>,
    },
}

impl RunEvaluation {
    /// Why the figures may not be what they seem (see [`eval_warnings`]); empty when none.
    pub fn warnings(&self) -> &[String] {
        match self {
            RunEvaluation::Branch { report, .. } => &report.warnings,
            RunEvaluation::Joint { warnings, .. } => warnings,
        }
    }
}

/// Why an evaluation's figures may not be what they seem: data generated with `--oversample`
/// (frames spaced by the true phase, so a frame accuracy weighs the oversampled phases up),
/// and, when it scores all of the data (`split` all), episodes the run trained on.
pub fn eval_warnings(
    run_dir: &Path,
    index: &SampleIndex,
    split: EvalSplit,
    scored: &[u32],
) -> Result<Vec<String>, TrainError> {
    let mut warnings = Vec::new();
    for root in index.oversampled_roots() {
        warnings.push(match root.factors {
            Ok(factors) => {
                let factors: Vec<String> =
                    factors.iter().map(|(p, f)| format!("{p}={f}")).collect();
                format!(
                    "{} was generated with --oversample {}: its frames are spaced by the true \
                     phase, so frame accuracy over it weighs those phases up; score data \
                     generated without --oversample",
                    root.path.display(),
                    factors.join(",")
                )
            }
            Err(e) => format!(
                "{}: cannot tell whether it was oversampled: {e}",
                root.path.display()
            ),
        });
    }
    if split == EvalSplit::All {
        let split_file: Split = run::read_json(run_dir, run::SPLIT_FILE)?;
        let trained: std::collections::BTreeSet<u32> = split_file
            .episodes_present(index, SplitName::Train)
            .into_iter()
            .collect();
        let seen: Vec<u32> = scored
            .iter()
            .copied()
            .filter(|e| trained.contains(e))
            .collect();
        if let Some(&first) = seen.first() {
            let episode = &index.episodes[first as usize];
            warnings.push(format!(
                "{} of the {} episodes scored are in the run's training split (such as {} of \
                 {}): these figures are not held out; use --split test, or data the run never \
                 saw",
                seen.len(),
                scored.len(),
                episode.name,
                index.roots[episode.root].path.display()
            ));
        }
    }
    Ok(warnings)
}

/// The data an evaluation of `run` reads: `data` as given, or the run's own data roots.
pub fn run_data(run: &Path, data: &[PathBuf]) -> Result<Vec<PathBuf>, TrainError> {
    if !data.is_empty() {
        return Ok(data.to_vec());
    }
    let config: RunConfig = run::read_json(run, run::CONFIG_FILE)?;
    Ok(config.data.iter().map(|r| r.path.clone()).collect())
}

/// Evaluates the run of `request` and writes its report and `eval_SPLIT.json` (and the
/// predictions CSV when asked). Batches are reported as [`Progress::Evaluating`] (a joint
/// run reports its frame features too).
pub fn evaluate(
    request: &EvalRequest,
    progress: &mut dyn FnMut(Progress),
) -> Result<RunEvaluation, TrainError> {
    let config: RunConfig = run::read_json(&request.run, run::CONFIG_FILE)?;
    if config.branch == Branch::Joint {
        let split = request.split;
        let warnings = {
            let index = SampleIndex::build(&request.data, &IndexOptions::default())?;
            let all: Vec<u32> = (0..index.episodes.len() as u32).collect();
            eval_warnings(&request.run, &index, split, &all)?
        };
        let (result, files, json) = evaluate_joint_run_warned(
            &request.run,
            &request.data,
            split.split_name(),
            split.choice_name(),
            request.cache.as_deref(),
            &warnings,
            progress,
        )?;
        if let Some(path) = &request.predictions {
            write_atomic(path, joint_predictions_csv(&result.traces).as_bytes())?;
        }
        return Ok(RunEvaluation::Joint {
            result: Box::new(result),
            files,
            json,
            warnings,
        });
    }
    evaluate_branch(request, &config, progress)
}

/// A single-branch run: its predictions on the split's labelled frames, the metrics, the
/// report and the JSON.
fn evaluate_branch(
    request: &EvalRequest,
    config: &RunConfig,
    progress: &mut dyn FnMut(Progress),
) -> Result<RunEvaluation, TrainError> {
    let run_dir = &request.run;
    let human = config.branch == Branch::Human;
    let index = if human {
        human_index(&request.data, &config.human_config(run_dir)?.data)?
    } else {
        robot_index(&request.data, &config.robot_config(run_dir)?.data)?
    };
    let split_name = request.split.choice_name();
    let episodes: Vec<u32> = match request.split.split_name() {
        None => (0..index.episodes.len() as u32).collect(),
        Some(name) => {
            let split: crate::data::Split = run::read_json(run_dir, run::SPLIT_FILE)?;
            split.episodes_in(&index, name)?
        }
    };
    let samples = index.samples_of(&episodes);
    if samples.is_empty() {
        return Err(run_error(
            run_dir,
            format!("the {split_name} split has no labelled frames"),
        )
        .into());
    }
    let on_batch = |batch: usize, batches: usize| progress(Progress::Evaluating { batch, batches });
    let cache = request.cache.as_deref();
    let probs = if human {
        predict_human(run_dir, config, &index, &samples, cache, on_batch)?
    } else if config.sequence.is_some() {
        let device = request.device.device()?;
        let robot = config.robot_config(run_dir)?;
        let (frames, head) = load_sequence_model(run_dir, config, &device)?;
        let features = frames.features(&index, &samples, cache, on_batch)?;
        predict_sequence(&head, &features, &samples, robot.train.batch_size)?
    } else {
        let device = request.device.device()?;
        let robot = config.robot_config(run_dir)?;
        let (_, model) = load_robot_model(run_dir, &device)?;
        let voxels = cache.map(|dir| VoxelCache::new(dir, &robot.inputs.voxels));
        predict_robot(
            &model,
            &robot.inputs,
            &index,
            &samples,
            robot.train.batch_size,
            request.device.training_path(),
            voxels.as_ref(),
            on_batch,
        )?
    };
    let labels: Vec<Phase> = samples.iter().map(|s| s.label).collect();
    let evaluation = Evaluation::new(&labels, &probs, &config.class_weights);
    let history = run::read_metrics(run_dir)?;
    let files = branch_report(
        run_dir,
        config.branch.name(),
        split_name,
        &evaluation,
        &history,
    )?;
    if let Some(path) = &request.predictions {
        let rows = samples.iter().zip(&probs).map(|(sample, probs)| {
            let episode = &index.episodes[sample.episode as usize];
            PredictionRow {
                branch: None,
                root: episode.root,
                episode: &episode.name,
                frame: sample.frame as usize,
                label: sample.label,
                probs,
            }
        });
        write_atomic(path, predictions_csv(false, rows).as_bytes())?;
    }
    let report = BranchReport {
        run: run_dir.display().to_string(),
        split: split_name,
        episodes: episodes.len(),
        evaluation,
        segments: segment_metrics(&samples, &argmax_phases(&probs), 1),
        warnings: eval_warnings(run_dir, &index, request.split, &episodes)?,
    };
    let json = write_report(run_dir, split_name, &report)?;
    Ok(RunEvaluation::Branch {
        report: Box::new(report),
        files,
        json,
    })
}

/// `RUN/eval_SPLIT.json`, pretty-printed; returns the JSON.
fn write_report(
    run_dir: &Path,
    split: &str,
    report: &impl Serialize,
) -> Result<String, TrainError> {
    let json = serde_json::to_string_pretty(report).expect("reports serialise");
    write_atomic(&run_dir.join(format!("eval_{split}.json")), json.as_bytes())?;
    Ok(json)
}

/// Evaluates a joint run on `split` of `data` (`None`: all of it) and writes what `eval`
/// writes: `RUN/eval_SPLIT.json` (`run`, `split` and the evaluation's keys) and the report.
/// Returns the result, the report's files and the JSON.
pub fn evaluate_joint_run(
    run_dir: &Path,
    data: &[PathBuf],
    split: Option<SplitName>,
    split_name: &str,
    cache: Option<&Path>,
    progress: &mut dyn FnMut(Progress),
) -> Result<(JointResult, ReportFiles, String), TrainError> {
    evaluate_joint_run_warned(run_dir, data, split, split_name, cache, &[], progress)
}

/// [`evaluate_joint_run`], with `warnings` written into `RUN/eval_SPLIT.json`.
fn evaluate_joint_run_warned(
    run_dir: &Path,
    data: &[PathBuf],
    split: Option<SplitName>,
    split_name: &str,
    cache: Option<&Path>,
    warnings: &[String],
    progress: &mut dyn FnMut(Progress),
) -> Result<(JointResult, ReportFiles, String), TrainError> {
    let result = crate::train::joint::evaluate_joint(run_dir, data, split, cache, progress)?;
    let config: RunConfig = run::read_json(run_dir, run::CONFIG_FILE)?;
    let describe = config
        .joint
        .as_ref()
        .map_or_else(String::new, |j| j.describe());
    let history = run::read_metrics(run_dir)?;
    let files = joint_report(run_dir, split_name, &describe, &result, &history)?;
    let json = write_report(
        run_dir,
        split_name,
        &JointReport {
            run: run_dir.display().to_string(),
            split: split_name,
            evaluation: &result.evaluation,
            warnings,
        },
    )?;
    Ok((result, files, json))
}

/// One frame of a predictions CSV.
struct PredictionRow<'a> {
    /// `human` or `robot` in a joint run's file; `None` in a single branch's.
    branch: Option<&'static str>,
    root: usize,
    episode: &'a str,
    frame: usize,
    label: Phase,
    probs: &'a [f32; Phase::COUNT],
}

/// One CSV row per frame: where it came from (a joint run's rows lead with their branch), its
/// label, the argmax and the probabilities.
fn predictions_csv<'a>(
    branches: bool,
    rows: impl IntoIterator<Item = PredictionRow<'a>>,
) -> String {
    let mut out = String::from(if branches { "branch," } else { "" });
    out.push_str("root,episode,frame,label,predicted");
    for phase in Phase::ALL {
        write!(out, ",p_{}", phase.name()).expect("write to String");
    }
    out.push('\n');
    for row in rows {
        if let Some(branch) = row.branch {
            write!(out, "{branch},").expect("write to String");
        }
        write!(
            out,
            "{},{},{},{},{}",
            row.root,
            row.episode,
            row.frame,
            row.label.name(),
            Phase::ALL[argmax(row.probs)].name()
        )
        .expect("write to String");
        for v in row.probs {
            write!(out, ",{v:.5}").expect("write to String");
        }
        out.push('\n');
    }
    out
}

/// A joint run's predictions CSV: per pair, its human frames, then its robot frames.
fn joint_predictions_csv(traces: &[PairTrace]) -> String {
    let name = |dir: &Path| {
        dir.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    let names: Vec<[String; 2]> = traces
        .iter()
        .map(|t| [name(&t.human_episode), name(&t.robot_episode)])
        .collect();
    let mut rows = Vec::new();
    for (t, [human, robot]) in traces.iter().zip(&names) {
        let branches = [
            (
                "human",
                human,
                &t.human_frames,
                &t.human_labels,
                &t.human_probs,
            ),
            (
                "robot",
                robot,
                &t.robot_frames,
                &t.robot_labels,
                &t.robot_probs,
            ),
        ];
        for (branch, episode, frames, labels, probs) in branches {
            for ((&frame, &label), probs) in frames.iter().zip(labels).zip(probs) {
                rows.push(PredictionRow {
                    branch: Some(branch),
                    root: t.root,
                    episode,
                    frame,
                    label,
                    probs,
                });
            }
        }
    }
    predictions_csv(true, rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_predictions_row_names_its_argmax_and_every_probability() {
        let mut probs = [0.0f32; Phase::COUNT];
        probs[Phase::Lifting.index()] = 0.75;
        probs[Phase::Grasping.index()] = 0.25;
        let csv = predictions_csv(
            true,
            [PredictionRow {
                branch: Some("robot"),
                root: 0,
                episode: "episode_000001",
                frame: 7,
                label: Phase::Grasping,
                probs: &probs,
            }],
        );
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 2);
        assert!(lines[0].starts_with("branch,root,episode,frame,label,predicted,p_"));
        assert_eq!(lines[0].split(',').count(), 6 + Phase::COUNT);
        let row: Vec<&str> = lines[1].split(',').collect();
        assert_eq!(
            &row[..6],
            ["robot", "0", "episode_000001", "7", "grasping", "lifting"]
        );
        let sum: f32 = row[6..].iter().map(|v| v.parse::<f32>().unwrap()).sum();
        assert!((sum - 1.0).abs() < 1e-6, "{sum}");
    }
}
