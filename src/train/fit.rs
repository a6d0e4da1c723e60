//! The one training loop every branch runs: per epoch, a seeded order of train items, one
//! optimiser step per batch of them (the NaN guard on every loss), an optional pass after the
//! steps, validation, and the epoch's end (best model, plateau, checkpoint, early stopping,
//! `metrics.jsonl`: [`epochs::finish`]). What differs between the robot frames, sequence and
//! human heads and joint runs is a [`Step`]; resume and progress are the same for all.

use std::path::Path;
use std::time::Instant;

use candle_core::Tensor;

use super::TrainError;
use super::epochs::{self, Progress, ValSummary};
use crate::model::{Adam, Params};
use crate::run::RunState;
use crate::run::config::TrainSettings;

/// One batch's loss and what it was measured on.
pub struct StepLoss {
    /// The scalar to minimise.
    pub loss: Tensor,
    /// (correctly predicted, labelled) frames of each branch the loss covers: one for a
    /// single-branch run, human then robot for a joint run. The epoch's train loss is the
    /// frame-weighted mean over all of them; its train accuracy the mean of the branches'.
    pub branches: Vec<(usize, usize)>,
}

/// What a branch's training defines; [`fit`] does the rest.
pub trait Step {
    /// The epoch's order of train items (indices into what [`Step::loss`] takes), drawn from
    /// the run's seed and the epoch alone, so a resumed run sees the same order. Epochs are
    /// counted from 1 (the first epoch is `order(1)`, as the log and `metrics.jsonl` number it).
    fn order(&mut self, epoch: usize) -> Result<Vec<usize>, TrainError>;

    /// The loss of one batch (consecutive items of the order).
    fn loss(&mut self, items: &[usize]) -> Result<StepLoss, TrainError>;

    /// Runs after the epoch's steps, before validation (PreciseBN recomputes BatchNorm
    /// statistics here). Nothing by default.
    fn after_steps(&mut self, _progress: &mut dyn FnMut(Progress)) -> Result<(), TrainError> {
        Ok(())
    }

    /// The validation pass with the epoch's final weights.
    fn validate(&mut self, progress: &mut dyn FnMut(Progress)) -> Result<ValSummary, TrainError>;
}

/// The run being fitted: its folder, the parameters the optimiser updates (and checkpoints
/// hold), the optimiser and the loop's settings.
pub struct Fit<'a> {
    pub out: &'a Path,
    pub params: &'a Params,
    pub adam: &'a mut Adam,
    pub train: &'a TrainSettings,
}

/// Runs the epochs after `state.epochs_done` up to `train.epochs` (or early stopping),
/// updating `state` and the run folder after each.
pub fn fit(
    step: &mut dyn Step,
    run: Fit<'_>,
    state: &mut RunState,
    progress: &mut dyn FnMut(Progress),
) -> Result<(), TrainError> {
    let Fit {
        out,
        params,
        adam,
        train: t,
    } = run;
    for epoch in state.epochs_done + 1..=t.epochs {
        let started = Instant::now();
        let order = step.order(epoch)?;
        let batches = order.len().div_ceil(t.batch_size);
        progress(Progress::EpochStart {
            epoch,
            epochs: t.epochs,
            batches,
        });
        let (mut loss_sum, mut seen) = (0.0f64, 0usize);
        let mut branches: Vec<(usize, usize)> = Vec::new();
        for (b, chunk) in order.chunks(t.batch_size).enumerate() {
            let StepLoss {
                loss,
                branches: counts,
            } = step.loss(chunk)?;
            let loss_value = f64::from(loss.to_scalar::<f32>()?);
            epochs::check_finite(out, state, epoch, b + 1, loss_value)?;
            let grads = loss.backward()?;
            adam.step(&grads)?;
            branches.resize(branches.len().max(counts.len()), (0, 0));
            for (total, (ok, frames)) in branches.iter_mut().zip(&counts) {
                total.0 += ok;
                total.1 += frames;
            }
            let frames: usize = counts.iter().map(|c| c.1).sum();
            seen += frames;
            loss_sum += loss_value * frames as f64;
            progress(Progress::Batch {
                batch: b + 1,
                batches,
                loss: loss_value,
            });
        }
        step.after_steps(progress)?;
        let val = step.validate(progress)?;
        let (metrics, stop) = epochs::finish(
            out,
            state,
            params,
            adam,
            t,
            epochs::EpochResult {
                epoch,
                val,
                train_loss: loss_sum / seen.max(1) as f64,
                train_accuracy: mean_accuracy(&branches),
                train_samples: seen,
                seconds: started.elapsed().as_secs_f64(),
            },
        )?;
        progress(Progress::EpochEnd(metrics));
        if let Some(reason) = stop {
            progress(Progress::Info(reason));
            break;
        }
    }
    Ok(())
}

/// The mean over branches of each branch's accuracy (0 without any).
fn mean_accuracy(branches: &[(usize, usize)]) -> f64 {
    if branches.is_empty() {
        return 0.0;
    }
    let sum: f64 = branches
        .iter()
        .map(|&(ok, frames)| ok as f64 / frames.max(1) as f64)
        .sum();
    sum / branches.len() as f64
}

/// Class weights as a tensor on `device`, for the weighted cross-entropy.
pub fn weights_tensor(w: &[f64], device: &candle_core::Device) -> Result<Tensor, TrainError> {
    let w: Vec<f32> = w.iter().map(|&x| x as f32).collect();
    Ok(Tensor::new(w.as_slice(), device).map_err(crate::model::ModelError::from)?)
}

#[cfg(test)]
mod tests {
    use super::mean_accuracy;

    #[test]
    fn the_train_accuracy_is_the_mean_of_the_branches() {
        assert_eq!(mean_accuracy(&[]), 0.0);
        assert_eq!(mean_accuracy(&[(3, 4)]), 0.75);
        assert_eq!(mean_accuracy(&[(3, 4), (1, 4)]), 0.5);
        // An empty branch counts as 0 correct of 1 frame, as the loops always did.
        assert_eq!(mean_accuracy(&[(0, 0), (2, 2)]), 0.5);
    }
}
