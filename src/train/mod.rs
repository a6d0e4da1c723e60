//! Training loops: the robot per-frame run ([`robot`]), sequence heads over frozen frame
//! features ([`sequence`]), the human branch ([`human`]), joint training by the alignment score
//! ([`joint`]), what every loop shares at an epoch's edges ([`epochs`]: open or resume, NaN
//! guard, best model, checkpoint, stopping), and experiments and sweeps over them. Each loop
//! writes a run folder ([`crate::run`]), resumable to the same curve.

pub mod epochs;
pub mod experiment;
pub mod fit;
pub mod generalise;
pub mod human;
pub mod independent;
pub mod joint;
pub mod robot;
pub mod sequence;
pub mod sweep;

pub use epochs::Progress;
pub use robot::RobotRequest;

use crate::data::DataError;
use crate::model::ModelError;
use crate::run::{self, RunConfig, RunState};

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("config: {0}")]
    Config(String),
    #[error(transparent)]
    RunFolder(#[from] crate::run::RunError),
    #[error(transparent)]
    Eval(#[from] crate::eval::EvalError),
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Write(#[from] crate::vocab::fsio::WriteError),
    #[error(transparent)]
    Plot(#[from] crate::eval::plots::PlotError),
    #[error(
        "training diverged at epoch {epoch}, batch {batch}: the loss is {loss}; stopped. The \
         last good checkpoint is {checkpoint}; model.safetensors holds the best model so far"
    )]
    Diverged {
        epoch: usize,
        batch: usize,
        loss: f64,
        checkpoint: String,
    },
    #[error(
        "training diverged in epoch {epoch}: its validation predictions are not finite after \
         its last step; stopped without saving the epoch. The last good checkpoint is \
         {checkpoint}; model.safetensors holds the best model so far"
    )]
    DivergedInValidation { epoch: usize, checkpoint: String },
}

/// Trains (or resumes) a robot run, per-frame or a sequence head over a frames run's
/// features (`[sequence]`, or a resumed sequence run); returns its final state.
pub fn train_robot(
    request: &RobotRequest,
    progress: &mut dyn FnMut(Progress),
) -> Result<RunState, TrainError> {
    let resuming_sequence = request.resume
        && request.out.join(run::STATE_FILE).exists()
        && run::read_json::<RunConfig>(&request.out, run::CONFIG_FILE)?
            .sequence
            .is_some();
    if request.config.sequence.is_some() || resuming_sequence {
        sequence::train_robot_sequence(request, progress)
    } else {
        robot::train_frames(request, progress)
    }
}

/// Inverse-frequency class weights normalised to sum to 1 (absent classes weigh 0), the robot
/// branch's rule.
pub fn inverse_frequency_weights(counts: &[usize]) -> Vec<f64> {
    let raw: Vec<f64> = counts
        .iter()
        .map(|&c| if c > 0 { 1.0 / c as f64 } else { 0.0 })
        .collect();
    let total: f64 = raw.iter().sum();
    raw.iter()
        .map(|w| if total > 0.0 { w / total } else { 0.0 })
        .collect()
}

/// Class-weighted cross-entropy as PyTorch's `CrossEntropyLoss(weight=w)` with mean reduction:
/// `sum_i w[y_i] (-log p_i[y_i]) / sum_i w[y_i]`.
pub fn weighted_cross_entropy(
    logits: &candle_core::Tensor,
    labels: &candle_core::Tensor,
    class_weights: &candle_core::Tensor,
) -> candle_core::Result<candle_core::Tensor> {
    let log_p = candle_nn::ops::log_softmax(logits, 1)?;
    let picked = log_p.gather(&labels.unsqueeze(1)?, 1)?.squeeze(1)?;
    let w = class_weights.index_select(labels, 0)?;
    let total = w.sum_all()?;
    (picked * &w)?.sum_all()?.neg()?.broadcast_div(&total)
}
