//! A run is a folder:
//!
//! ```text
//! RUN/config.json        everything to rebuild model and preprocessing: branch, config, data
//!                        roots with their manifest hashes, class weights, alignsim version
//! RUN/split.json         the episode split (reused by `eval`)
//! RUN/metrics.jsonl      one line per finished epoch
//! RUN/model.safetensors  the best checkpoint so far (lowest val loss); after early stopping
//!                        or the last epoch, the model the run delivers
//! RUN/checkpoint/        epoch-NNNN.safetensors (parameters + optimiser moments) and
//!                        state.json naming it: what `--resume` continues from
//! ```
//!
//! Every file is written through a temporary name and a rename, and state.json only ever names
//! a checkpoint that is complete, so a run killed at any moment (kill -9 included) resumes to
//! the same curve as an uninterrupted run: sampling is seeded per epoch and nothing else is
//! random. This module owns the files and their types ([`RunConfig`], [`RunState`],
//! [`EpochMetrics`]) and the training configurations they hold ([`config`]); the loops that
//! write them are in `crate::train`.

pub mod config;

use std::path::Path;

use serde::{Deserialize, Serialize};

use self::config::{JointRecord, RobotConfig};
use crate::data::DataError;
use crate::data::index::RootInfo;
use crate::model::ModelError;
use crate::vocab::fsio::write_atomic;

/// Errors of the learning side below the training loops: configuration, data, models and the
/// run folder (the loops add theirs in `crate::train::TrainError`).
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("config: {0}")]
    Config(String),
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Write(#[from] crate::vocab::fsio::WriteError),
    #[error("run {path}: {message}")]
    Run { path: String, message: String },
}

/// Which model a run trains (`config.json`'s `branch`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Branch {
    /// The robot branch: per-frame Perceiver, or a sequence head over one.
    Robot,
    /// The human branch: an image backbone and a sequence head.
    Human,
    /// Both heads trained together by the alignment score.
    Joint,
}

impl Branch {
    pub fn name(self) -> &'static str {
        match self {
            Branch::Robot => "robot",
            Branch::Human => "human",
            Branch::Joint => "joint",
        }
    }
}

impl std::fmt::Display for Branch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// An error about the run folder `run`.
pub fn run_error(run: &Path, message: impl Into<String>) -> RunError {
    RunError::Run {
        path: run.display().to_string(),
        message: message.into(),
    }
}

pub const CONFIG_FILE: &str = "config.json";
pub const SPLIT_FILE: &str = "split.json";
pub const METRICS_FILE: &str = "metrics.jsonl";
pub const MODEL_FILE: &str = "model.safetensors";
pub const CHECKPOINT_DIR: &str = "checkpoint";
pub const STATE_FILE: &str = "checkpoint/state.json";
pub const PLOTS_DIR: &str = "plots";

/// `RUN/config.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunConfig {
    /// `"robot"`, `"human"` or `"joint"`.
    pub branch: Branch,
    pub alignsim_version: String,
    /// Robot runs: the configuration they were trained with.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robot: Option<RobotConfig>,
    /// Human runs: the configuration they were trained with.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub human: Option<config::HumanConfig>,
    pub data: Vec<RootInfo>,
    /// Canonical class order.
    pub class_order: Vec<String>,
    pub class_weights: Vec<f64>,
    pub train_class_counts: Vec<usize>,
    pub parameters: usize,
    /// Sequence runs: the head's sizes and the hash of the frozen frame model it reads.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sequence: Option<SequenceRun>,
    /// Joint runs: both branches, the pairing and the alignment.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub joint: Option<JointRecord>,
}

/// What a sequence run adds to `RUN/config.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SequenceRun {
    pub head: crate::model::SequenceHeadConfig,
    /// SHA-256 of the frozen model the head reads, when it was trained: the frames run's
    /// `model.safetensors` (robot) or the backbone weights file (human).
    #[serde(alias = "frames_model_sha256")]
    pub frozen_sha256: String,
}

/// One line of `RUN/metrics.jsonl`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochMetrics {
    pub epoch: usize,
    pub train_loss: f64,
    pub train_accuracy: f64,
    pub val_loss: f64,
    pub val_accuracy: f64,
    pub val_macro_accuracy: f64,
    pub lr: f64,
    pub train_samples: usize,
    pub val_samples: usize,
    pub best: bool,
    pub seconds: f64,
    /// Joint runs: the val pairs' soft alignment score and argmax agreement.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_alignment_soft: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_agreement: Option<f64>,
}

/// `RUN/checkpoint/state.json`: where a resumed run continues.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// Epochs finished (the next epoch is this number + 1).
    pub epochs_done: usize,
    /// Checkpoint of the last finished epoch, relative to the run folder.
    pub checkpoint: String,
    pub adam_step: u64,
    pub lr: f64,
    /// The val loss of the best epoch (the lowest one, unless `[train] best_by` picks by
    /// accuracy).
    pub best_val_loss: f64,
    pub best_epoch: usize,
    /// Epochs since the val loss last improved on the plateau scheduler's best.
    pub plateau_bad_epochs: usize,
    pub plateau_best: f64,
    pub finished: bool,
    pub stop_reason: Option<String>,
    pub history: Vec<EpochMetrics>,
}

impl RunConfig {
    /// A run's record with the branch-specific parts (`robot`, `human`, `sequence`) unset.
    pub fn new(
        branch: Branch,
        data: Vec<RootInfo>,
        class_weights: Vec<f64>,
        train_class_counts: &[usize],
        parameters: usize,
    ) -> RunConfig {
        RunConfig {
            branch,
            alignsim_version: env!("CARGO_PKG_VERSION").into(),
            robot: None,
            human: None,
            data,
            class_order: crate::vocab::phase::Phase::ALL
                .iter()
                .map(|p| p.name().to_string())
                .collect(),
            class_weights,
            train_class_counts: train_class_counts.to_vec(),
            parameters,
            sequence: None,
            joint: None,
        }
    }

    /// The robot configuration, or an error naming the run when it is another branch's.
    pub fn robot_config(&self, run: &Path) -> Result<&RobotConfig, RunError> {
        self.robot.as_ref().ok_or_else(|| RunError::Run {
            path: run.display().to_string(),
            message: format!("is a {} run, not a robot run", self.branch),
        })
    }

    /// The human configuration, or an error naming the run when it is another branch's.
    pub fn human_config(&self, run: &Path) -> Result<&config::HumanConfig, RunError> {
        self.human.as_ref().ok_or_else(|| RunError::Run {
            path: run.display().to_string(),
            message: format!("is a {} run, not a human run", self.branch),
        })
    }
}

impl RunState {
    /// The state of a run before its first epoch.
    pub fn fresh(lr: f64) -> RunState {
        RunState {
            epochs_done: 0,
            checkpoint: String::new(),
            adam_step: 0,
            lr,
            best_val_loss: f64::INFINITY,
            best_epoch: 0,
            plateau_bad_epochs: 0,
            plateau_best: f64::INFINITY,
            finished: false,
            stop_reason: None,
            history: Vec::new(),
        }
    }
}

pub fn write_json<T: Serialize>(run: &Path, file: &str, value: &T) -> Result<(), RunError> {
    let text = serde_json::to_string_pretty(value).expect("serialisable");
    write_atomic(&run.join(file), text.as_bytes())?;
    Ok(())
}

pub fn read_json<T: for<'de> Deserialize<'de>>(run: &Path, file: &str) -> Result<T, RunError> {
    let p = run.join(file);
    let bytes = std::fs::read(&p).map_err(|e| RunError::Run {
        path: run.display().to_string(),
        message: format!("cannot read {file}: {e}"),
    })?;
    serde_json::from_slice(&bytes).map_err(|e| RunError::Run {
        path: run.display().to_string(),
        message: format!("{file}: {e}"),
    })
}

/// Rewrites metrics.jsonl from the history (atomically, so a kill never leaves a torn line).
pub fn write_metrics(run: &Path, history: &[EpochMetrics]) -> Result<(), RunError> {
    let mut text = String::new();
    for m in history {
        text.push_str(&serde_json::to_string(m).expect("serialisable"));
        text.push('\n');
    }
    write_atomic(&run.join(METRICS_FILE), text.as_bytes())?;
    Ok(())
}

pub fn read_metrics(run: &Path) -> Result<Vec<EpochMetrics>, RunError> {
    let p = run.join(METRICS_FILE);
    let text = std::fs::read_to_string(&p).map_err(|e| RunError::Run {
        path: run.display().to_string(),
        message: format!("cannot read {METRICS_FILE}: {e}"),
    })?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l).map_err(|e| RunError::Run {
                path: run.display().to_string(),
                message: format!("{METRICS_FILE} line {}: {e}", i + 1),
            })
        })
        .collect()
}
