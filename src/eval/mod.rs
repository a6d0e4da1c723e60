//! Evaluation: predictions of a trained model over a split ([`predict_robot`]), the metrics the
//! issue names ([`metrics::Evaluation`]) and readable PNG plots ([`plots`]).

pub mod metrics;
pub mod plots;

pub use metrics::Evaluation;

use candle_core::Tensor;

use crate::data::cache::VoxelCache;
use crate::data::{RobotInputs, Sample, SampleIndex};
use crate::model::{AttentionPath, ModelError, Perceiver};
use crate::phase::Phase;

/// Softmax probabilities (canonical class order) of every sample, in `samples` order.
#[allow(clippy::too_many_arguments)]
pub fn predict_robot(
    model: &Perceiver,
    inputs: &RobotInputs,
    index: &SampleIndex,
    samples: &[Sample],
    batch_size: usize,
    path: AttentionPath,
    cache: Option<&VoxelCache>,
    mut on_batch: impl FnMut(usize, usize),
) -> Result<Vec<[f32; Phase::COUNT]>, crate::train::TrainError> {
    let device = model.params.get("latents").device().clone();
    let mut out = Vec::with_capacity(samples.len());
    let batches = samples.len().div_ceil(batch_size.max(1));
    for (b, chunk) in samples.chunks(batch_size.max(1)).enumerate() {
        let batch = inputs.batch_cached(index, chunk, cache)?;
        let mask = crate::train::robot::batch_mask(&batch, &device)?;
        let tokens = Tensor::from_vec(
            batch.values,
            (batch.batch, batch.tokens, batch.channels),
            &device,
        )
        .map_err(ModelError::from)?;
        let logits = model.forward(&tokens, mask.as_ref(), path)?;
        let probs = candle_nn::ops::softmax(&logits, 1)
            .and_then(|p| p.to_vec2::<f32>())
            .map_err(ModelError::from)?;
        for row in probs {
            let mut p = [0.0f32; Phase::COUNT];
            p.copy_from_slice(&row[..Phase::COUNT]);
            out.push(p);
        }
        on_batch(b + 1, batches);
    }
    Ok(out)
}
