//! What every training loop does around its batches: open or resume a run folder, restore the
//! last checkpoint, refuse a non-finite loss, and at the end of an epoch keep the best model,
//! step the plateau scheduler, checkpoint, decide on stopping and rewrite the metrics. One
//! place, so every branch resumes and stops the same way.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::Tensor;

use super::TrainError;
use crate::data::{Sample, SampleIndex, Split, SplitName};
use crate::eval::Evaluation;
use crate::model::params::{read_tensors, save_tensors};
use crate::model::{Adam, Params};
use crate::run::config::{BestBy, TrainSettings};
use crate::run::{self, Branch, EpochMetrics, RunConfig, RunState};

/// What the loop reports as it goes (the CLI draws bars or prints lines from these).
#[derive(Clone, Debug)]
pub enum Progress {
    Info(String),
    EpochStart {
        epoch: usize,
        epochs: usize,
        batches: usize,
    },
    Batch {
        batch: usize,
        batches: usize,
        loss: f64,
    },
    Validating {
        batch: usize,
        batches: usize,
    },
    /// BatchNorm statistics recomputed over the train batches so far (`precise_bn`).
    Statistics {
        batch: usize,
        batches: usize,
    },
    /// Frame features computed (or read from the cache) so far.
    Features {
        batch: usize,
        batches: usize,
    },
    /// Evaluation batches predicted so far (`pipeline::evaluate`).
    Evaluating {
        batch: usize,
        batches: usize,
    },
    EpochEnd(EpochMetrics),
}

/// The train and val parts of a split of `index`: their episodes, their labelled samples and
/// the train part's class counts.
pub struct SplitSamples {
    pub train_episodes: Vec<u32>,
    pub val_episodes: Vec<u32>,
    pub train: Vec<Sample>,
    pub val: Vec<Sample>,
    pub counts: [usize; crate::vocab::phase::Phase::COUNT],
}

impl SplitSamples {
    /// `split`'s train and val parts; an error when the train part has no labelled `frames`
    /// (what the branch trains on: "frames", "human frames").
    pub fn new(index: &SampleIndex, split: &Split, frames: &str) -> Result<Self, TrainError> {
        let train_episodes = split.episodes_in(index, SplitName::Train)?;
        let val_episodes = split.episodes_in(index, SplitName::Val)?;
        let train = index.samples_of(&train_episodes);
        if train.is_empty() {
            return Err(TrainError::Config(format!(
                "the train split has no labelled {frames}"
            )));
        }
        Ok(SplitSamples {
            val: index.samples_of(&val_episodes),
            counts: SampleIndex::class_counts(&train),
            train,
            train_episodes,
            val_episodes,
        })
    }
}

/// An error about the run folder `run`.
pub fn run_error(run: &Path, message: impl Into<String>) -> TrainError {
    crate::run::run_error(run, message).into()
}

/// The run to continue (`Some`, with `resume` and a state file) or `None` for a new run in an
/// empty (or absent) folder. A run of another branch, or files without `--resume`, is an error.
pub fn open(
    out: &Path,
    resume: bool,
    branch: Branch,
) -> Result<Option<(RunConfig, Split, RunState)>, TrainError> {
    if resume && out.join(run::STATE_FILE).exists() {
        let run_config: RunConfig = run::read_json(out, run::CONFIG_FILE)?;
        if run_config.branch != branch {
            return Err(run_error(
                out,
                format!("is a {} run, not a {branch} run", run_config.branch),
            ));
        }
        let split: Split = run::read_json(out, run::SPLIT_FILE)?;
        let state: RunState = run::read_json(out, run::STATE_FILE)?;
        return Ok(Some((run_config, split, state)));
    }
    let occupied = out.exists()
        && std::fs::read_dir(out)
            .map_err(|e| run_error(out, e.to_string()))?
            .next()
            .is_some();
    if occupied && !resume {
        return Err(run_error(
            out,
            "already holds files; pass --resume to continue that run or choose another --out",
        ));
    }
    Ok(None)
}

/// Starts a new run folder: its split and config (atomically), and the state before epoch 1.
pub fn create(
    out: &Path,
    split: &Split,
    run_config: &RunConfig,
    lr: f64,
) -> Result<RunState, TrainError> {
    std::fs::create_dir_all(out.join(run::CHECKPOINT_DIR))
        .map_err(|e| run_error(out, e.to_string()))?;
    run::write_json(out, run::SPLIT_FILE, split)?;
    run::write_json(out, run::CONFIG_FILE, run_config)?;
    Ok(RunState::fresh(lr))
}

/// The run's record and state: continued from its last checkpoint (restoring the parameters
/// and optimiser moments) when `existing` is given, else a new run whose record `new_config`
/// builds.
#[allow(clippy::too_many_arguments)]
pub fn resume_or_create(
    out: &Path,
    existing: Option<(RunConfig, RunState)>,
    params: &Params,
    adam: &mut Adam,
    split: &Split,
    lr: f64,
    new_config: impl FnOnce() -> RunConfig,
    progress: &mut dyn FnMut(Progress),
) -> Result<(RunConfig, RunState), TrainError> {
    match existing {
        Some((rc, state)) => {
            restore(out, &state, params, adam)?;
            progress(Progress::Info(format!(
                "resuming after epoch {}",
                state.epochs_done
            )));
            Ok((rc, state))
        }
        None => {
            let rc = new_config();
            let state = create(out, split, &rc, lr)?;
            Ok((rc, state))
        }
    }
}

/// True when the run already finished: all `t.epochs`, or stopped early (no better val loss for
/// `t.early_stopping_patience` epochs; more epochs would stop again at once). Otherwise marks
/// it unfinished so the loop continues.
pub fn already_done(state: &mut RunState, t: &TrainSettings) -> bool {
    let stopped_early = state.epochs_done > 0
        && state.epochs_done.saturating_sub(state.best_epoch) >= t.early_stopping_patience;
    if state.finished && (state.epochs_done >= t.epochs || stopped_early) {
        return true;
    }
    state.finished = false;
    false
}

/// The run's best model file, or an error when no epoch has finished yet.
pub fn best_model(run_dir: &Path) -> Result<std::path::PathBuf, TrainError> {
    let path = run_dir.join(run::MODEL_FILE);
    if !path.exists() {
        return Err(run_error(
            run_dir,
            "has no model.safetensors yet (no epoch finished)",
        ));
    }
    Ok(path)
}

/// Refuses data roots whose manifest hashes differ from those `recorded` for `what` (this
/// run, or the frozen run it reads).
pub fn check_same_data(
    out: &Path,
    given: &[crate::data::index::RootInfo],
    recorded: &[crate::data::index::RootInfo],
    what: &str,
) -> Result<(), TrainError> {
    for (g, r) in given.iter().zip(recorded) {
        if g.manifest_sha256 != r.manifest_sha256 {
            return Err(run_error(
                out,
                format!(
                    "--data {} is not the data {what} was trained on (manifest hash differs \
                     from {})",
                    g.path.display(),
                    r.path.display()
                ),
            ));
        }
    }
    Ok(())
}

/// Loads the parameters and optimiser moments of the checkpoint `state` names.
pub fn restore(
    out: &Path,
    state: &RunState,
    params: &Params,
    adam: &mut Adam,
) -> Result<(), TrainError> {
    let tensors = read_tensors(&out.join(&state.checkpoint), params.device())?;
    let mut model = BTreeMap::new();
    let mut moments = BTreeMap::new();
    for (k, v) in tensors {
        match k.strip_prefix("param.") {
            Some(name) => {
                model.insert(name.to_string(), v);
            }
            None => {
                moments.insert(k, v);
            }
        }
    }
    params.load_from(&model, &state.checkpoint)?;
    adam.load_state(&moments, state.adam_step, state.lr, &state.checkpoint)?;
    Ok(())
}

/// The NaN guard: a non-finite loss stops the run, naming the last good checkpoint.
pub fn check_finite(
    out: &Path,
    state: &RunState,
    epoch: usize,
    batch: usize,
    loss: f64,
) -> Result<(), TrainError> {
    if loss.is_finite() {
        return Ok(());
    }
    Err(TrainError::Diverged {
        epoch,
        batch,
        loss,
        checkpoint: last_checkpoint(out, state),
    })
}

/// The checkpoint a diverged run goes back to, as its error names it.
fn last_checkpoint(out: &Path, state: &RunState) -> String {
    if state.checkpoint.is_empty() {
        "none (first epoch)".into()
    } else {
        out.join(&state.checkpoint).display().to_string()
    }
}

/// What the validation pass of an epoch measured: the figure `[train] best_by` names (default
/// `loss`) decides the best model and early stopping, `loss` the plateau.
#[derive(Clone, Copy, Debug)]
pub struct ValSummary {
    pub loss: f64,
    pub accuracy: f64,
    pub macro_accuracy: f64,
    pub frames: usize,
    /// Joint runs: the val pairs' alignment figures.
    pub alignment: Option<crate::align::Scores>,
    /// Whether every validation probability was finite. The loss cannot tell: it clamps each
    /// probability (NaN included) to at least 1e-30.
    pub finite: bool,
}

impl ValSummary {
    pub fn of(val: &Evaluation) -> ValSummary {
        ValSummary {
            loss: val.loss,
            accuracy: val.frame_accuracy,
            macro_accuracy: val.macro_accuracy,
            frames: val.frames,
            alignment: None,
            finite: val.is_finite(),
        }
    }
}

/// What one epoch measured.
pub struct EpochResult {
    pub epoch: usize,
    pub val: ValSummary,
    pub train_loss: f64,
    pub train_accuracy: f64,
    /// Frames the loss was averaged over.
    pub train_samples: usize,
    pub seconds: f64,
}

/// Ends an epoch: saves the model if it is the best so far (by `[train] best_by`), steps
/// reduce-on-plateau, writes the checkpoint and then the state naming it (dropping the older
/// checkpoint), and rewrites metrics.jsonl. Returns the epoch's metrics and, if the run stops, why.
pub fn finish(
    out: &Path,
    state: &mut RunState,
    params: &Params,
    adam: &mut Adam,
    t: &TrainSettings,
    result: EpochResult,
) -> Result<(EpochMetrics, Option<String>), TrainError> {
    let EpochResult { epoch, val, .. } = result;
    // The NaN guard's second half: weights the epoch's last step broke are not saved as a
    // checkpoint that a later error would call good.
    if !val.finite {
        return Err(TrainError::DivergedInValidation {
            epoch,
            checkpoint: last_checkpoint(out, state),
        });
    }
    let best = state.history.iter().find(|m| m.epoch == state.best_epoch);
    let improved = match (t.best_by, best) {
        (BestBy::Loss, _) => val.loss < state.best_val_loss,
        (_, None) => true,
        (BestBy::Accuracy, Some(b)) => val.accuracy > b.val_accuracy,
        (BestBy::MacroAccuracy, Some(b)) => val.macro_accuracy > b.val_macro_accuracy,
    };
    if improved {
        state.best_val_loss = val.loss;
        state.best_epoch = epoch;
        params.save(&out.join(run::MODEL_FILE))?;
    }
    let metrics = EpochMetrics {
        epoch,
        train_loss: result.train_loss,
        train_accuracy: result.train_accuracy,
        val_loss: val.loss,
        val_accuracy: val.accuracy,
        val_macro_accuracy: val.macro_accuracy,
        lr: adam.lr,
        train_samples: result.train_samples,
        val_samples: val.frames,
        best: improved,
        seconds: result.seconds,
        val_alignment_soft: val.alignment.map(|a| a.alignment_soft),
        val_agreement: val.alignment.map(|a| a.agreement),
    };
    // Reduce-on-plateau as PyTorch's default (relative threshold 1e-4).
    if val.loss < state.plateau_best * (1.0 - 1e-4) {
        state.plateau_best = val.loss;
        state.plateau_bad_epochs = 0;
    } else {
        state.plateau_bad_epochs += 1;
        if state.plateau_bad_epochs > t.plateau_patience {
            adam.lr *= t.plateau_factor;
            state.plateau_bad_epochs = 0;
        }
    }
    let name = format!("{}/epoch-{epoch:04}.safetensors", run::CHECKPOINT_DIR);
    let mut tensors: BTreeMap<String, Tensor> = params
        .tensors()
        .into_iter()
        .map(|(k, v)| (format!("param.{k}"), v))
        .collect();
    tensors.extend(adam.state());
    std::fs::create_dir_all(out.join(run::CHECKPOINT_DIR))
        .map_err(|e| run_error(out, e.to_string()))?;
    save_tensors(&tensors, &out.join(&name))?;
    let previous = std::mem::replace(&mut state.checkpoint, name);
    state.epochs_done = epoch;
    state.adam_step = adam.step;
    state.lr = adam.lr;
    state.history.push(metrics.clone());
    let stop = if epoch - state.best_epoch >= t.early_stopping_patience {
        Some(format!(
            "early stopping: no better val {} for {} epochs (best: epoch {})",
            t.best_by.name(),
            t.early_stopping_patience,
            state.best_epoch
        ))
    } else if epoch == t.epochs {
        Some(format!(
            "finished {} epochs (best: epoch {})",
            t.epochs, state.best_epoch
        ))
    } else {
        None
    };
    state.finished = stop.is_some();
    state.stop_reason = stop.clone();
    run::write_json(out, run::STATE_FILE, state)?;
    if !previous.is_empty() && previous != state.checkpoint {
        std::fs::remove_file(out.join(&previous)).ok();
    }
    run::write_metrics(out, &state.history)?;
    Ok((metrics, stop))
}
