//! A model applied to samples: predictions of a trained model over a split
//! ([`predict_robot`]; a frozen frame model's features, [`robot_features`], and a sequence head
//! over them, [`predict_sequence`]), the human branch's image backbone as a run uses it
//! ([`backbone::ImageBackbone`]: frozen or end-to-end, with its feature and motion caches) and
//! the motion features. Used by training (validation) and evaluation alike.

pub mod backbone;

pub use backbone::{ImageBackbone, default_mobilenet_weights};

/// Subfolder of `--cache` holding frame features.
pub const FEATURE_CACHE_DIR: &str = "features";

use candle_core::Tensor;

use crate::data::augment::Augmentation;
use crate::data::cache::VoxelCache;
use crate::data::features::{FeatureCache, SequenceBatch, sequences};
use crate::data::{RobotInputs, Sample, SampleIndex};
use crate::model::{AttentionPath, ModelError, Perceiver, SequenceHead};
use crate::run::RunError;
use crate::vocab::phase::Phase;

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
) -> Result<Vec<[f32; Phase::COUNT]>, RunError> {
    let device = model.params.device().clone();
    let mut out = Vec::with_capacity(samples.len());
    let batches = samples.len().div_ceil(batch_size.max(1));
    for (b, chunk) in samples.chunks(batch_size.max(1)).enumerate() {
        let batch = inputs.batch_cached(index, chunk, cache)?;
        let mask = batch_mask(&batch, &device)?;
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

/// Softmax probabilities of a sequence head over whole episodes, in `samples` order;
/// `features` is row-major (`samples.len()` x head input), aligned with `samples`.
pub fn predict_sequence(
    head: &SequenceHead,
    features: &[f32],
    samples: &[Sample],
    batch_size: usize,
) -> Result<Vec<[f32; Phase::COUNT]>, RunError> {
    let device = head.params.device().clone();
    let dim = head.config.input;
    let mut out = vec![[0.0f32; Phase::COUNT]; samples.len()];
    let sequences = sequences(samples, None);
    for group in sequences.chunks(batch_size.max(1)) {
        let refs: Vec<&[usize]> = group.iter().map(Vec::as_slice).collect();
        let batch = SequenceBatch::new(features, dim, samples, &refs);
        let x = Tensor::from_vec(batch.features, (batch.batch, batch.steps, dim), &device)
            .map_err(ModelError::from)?;
        let mask = Tensor::from_vec(batch.mask, (batch.batch, batch.steps), &device)
            .map_err(ModelError::from)?;
        let logits = head.forward(&x, &mask, None)?;
        let probs = candle_nn::ops::softmax(&logits, 2)
            .and_then(|p| p.to_vec3::<f32>())
            .map_err(ModelError::from)?;
        for (seq, rows) in refs.iter().zip(&probs) {
            for (&i, row) in seq.iter().zip(rows) {
                out[i].copy_from_slice(&row[..Phase::COUNT]);
            }
        }
    }
    Ok(out)
}

/// Feature rows (row-major, `n` x `dim`) computed batch by batch: rows whose cache entry (from
/// `digest` of position i) exists are read, the others come from `compute` (given the missing
/// positions, returning their rows in order) and are stored.
fn cached_rows(
    n: usize,
    dim: usize,
    batch_size: usize,
    cache: Option<&FeatureCache>,
    digest: impl Fn(usize) -> Result<[u8; 32], crate::data::DataError> + Sync,
    mut compute: impl FnMut(&[usize]) -> Result<Vec<Vec<f32>>, RunError>,
    mut on_batch: impl FnMut(usize, usize),
) -> Result<Vec<f32>, RunError> {
    use rayon::prelude::*;
    let mut out = vec![0.0f32; n * dim];
    let positions: Vec<usize> = (0..n).collect();
    let batches = n.div_ceil(batch_size.max(1));
    for (b, chunk) in positions.chunks(batch_size.max(1)).enumerate() {
        let entries: Vec<Option<std::path::PathBuf>> = match cache {
            Some(fc) => chunk
                .par_iter()
                .map(|&i| digest(i).map(|d| Some(fc.entry(&d))))
                .collect::<Result<_, _>>()?,
            None => vec![None; chunk.len()],
        };
        let mut missing = Vec::new();
        for (k, &i) in chunk.iter().enumerate() {
            if let (Some(fc), Some(entry)) = (cache, &entries[k])
                && let Some(v) = fc.load(entry, dim)?
            {
                out[i * dim..(i + 1) * dim].copy_from_slice(&v);
                continue;
            }
            missing.push(k);
        }
        if !missing.is_empty() {
            let wanted: Vec<usize> = missing.iter().map(|&k| chunk[k]).collect();
            let rows = compute(&wanted)?;
            for (row, &k) in rows.iter().zip(&missing) {
                let i = chunk[k];
                out[i * dim..(i + 1) * dim].copy_from_slice(row);
                if let (Some(fc), Some(entry)) = (cache, &entries[k]) {
                    fc.store(entry, row)?;
                }
            }
        }
        on_batch(b + 1, batches);
    }
    Ok(out)
}

/// The frozen frame model's features (row-major, `samples.len()` x width) of every sample,
/// read from `features` where it holds them and stored there otherwise.
#[allow(clippy::too_many_arguments)]
pub fn robot_features(
    model: &Perceiver,
    inputs: &RobotInputs,
    index: &SampleIndex,
    samples: &[Sample],
    batch_size: usize,
    path: AttentionPath,
    cache: Option<&VoxelCache>,
    features: Option<&FeatureCache>,
    on_batch: impl FnMut(usize, usize),
) -> Result<Vec<f32>, RunError> {
    let device = model.params.device().clone();
    cached_rows(
        samples.len(),
        model.config.width,
        batch_size,
        features,
        |i| inputs.frame_digest(index, &samples[i]),
        |wanted| {
            let wanted: Vec<Sample> = wanted.iter().map(|&i| samples[i]).collect();
            let batch = inputs.batch_cached(index, &wanted, cache)?;
            let mask = batch_mask(&batch, &device)?;
            let tokens = Tensor::from_vec(
                batch.values,
                (batch.batch, batch.tokens, batch.channels),
                &device,
            )
            .map_err(ModelError::from)?;
            Ok(model
                .features(&tokens, mask.as_ref(), path)?
                .to_vec2::<f32>()
                .map_err(ModelError::from)?)
        },
        on_batch,
    )
}

/// Motion features (`crate::data::motion`, row-major, `samples.len()` x
/// `motion::dim(cols, rows)`) of every sample's colour frame against the frame before it in
/// its camera stream; read from `features` where it holds them (keyed by both frames'
/// contents) and stored there otherwise.
pub fn motion_features(
    index: &SampleIndex,
    samples: &[Sample],
    (cols, rows): (usize, usize),
    batch_size: usize,
    features: Option<&FeatureCache>,
    on_batch: impl FnMut(usize, usize),
) -> Result<Vec<f32>, RunError> {
    use crate::data::features::color_digest;
    use rayon::prelude::*;
    use sha2::{Digest, Sha256};
    let previous = |s: &Sample| {
        (s.frame > 0).then(|| Sample {
            frame: s.frame - 1,
            ..*s
        })
    };
    cached_rows(
        samples.len(),
        crate::data::motion::dim(cols, rows),
        batch_size,
        features,
        |i| {
            let mut hasher = Sha256::new();
            hasher.update(color_digest(index, &samples[i])?);
            match previous(&samples[i]) {
                Some(p) => hasher.update(color_digest(index, &p)?),
                None => hasher.update(b"first frame"),
            }
            Ok(hasher.finalize().into())
        },
        |wanted| {
            wanted
                .par_iter()
                .map(|&i| -> Result<Vec<f32>, RunError> {
                    let decode = |s: &Sample| crate::data::images::color_frame(index, s);
                    let cur = decode(&samples[i])?;
                    let prev = previous(&samples[i]).map(|p| decode(&p)).transpose()?;
                    if let Some(p) = &prev
                        && (p.width, p.height) != (cur.width, cur.height)
                    {
                        return Err(crate::data::DataError::Invalid(format!(
                            "{}: frame {} is {}x{}, the frame before it {}x{}: motion \
                             features need one size per stream",
                            index.episodes[samples[i].episode as usize]
                                .episode
                                .dir
                                .display(),
                            samples[i].frame,
                            cur.width,
                            cur.height,
                            p.width,
                            p.height
                        ))
                        .into());
                    }
                    Ok(crate::data::motion::motion_features(
                        prev.as_ref().map(|p| p.color_rgb.as_slice()),
                        &cur.color_rgb,
                        cur.width as usize,
                        cur.height as usize,
                        cols,
                        rows,
                    ))
                })
                .collect()
        },
        on_batch,
    )
}

/// A frozen image backbone's features, pooled by its pool (row-major, `samples.len()` x dim x
/// the pool's factor), of every sample's colour frame (with `augmentations`, each sample's
/// drawn augmentation applied: crop, resize, colour), resized to its image size and
/// ImageNet-normalised; read from `features` where it holds them and stored there otherwise.
pub fn image_features(
    extractor: &ImageBackbone,
    index: &SampleIndex,
    samples: &[Sample],
    augmentations: Option<&[Augmentation]>,
    batch_size: usize,
    features: Option<&FeatureCache>,
    on_batch: impl FnMut(usize, usize),
) -> Result<Vec<f32>, RunError> {
    use rayon::prelude::*;
    let (backbone, pool, image_size) = (&extractor.backbone, extractor.pool, extractor.image_size);
    let side = image_size as usize;
    let augmentation = |i: usize| augmentations.map(|a| a[i]);
    cached_rows(
        samples.len(),
        backbone.dim() * pool.factor(),
        batch_size,
        features,
        |i| {
            let digest = crate::data::features::color_digest(index, &samples[i])?;
            Ok(match augmentation(i) {
                // An augmented view is keyed by the frame and the drawn parameters.
                Some(a) => {
                    use sha2::Digest;
                    let mut hash = sha2::Sha256::new();
                    hash.update(digest);
                    hash.update(b"augment");
                    hash.update(a.key_bytes());
                    hash.finalize().into()
                }
                None => digest,
            })
        },
        |wanted| {
            let images: Vec<Vec<f32>> = wanted
                .par_iter()
                .map(|&i| -> Result<Vec<f32>, RunError> {
                    let resized = match augmentation(i) {
                        Some(a) => {
                            let frame = crate::data::images::color_frame(index, &samples[i])?;
                            a.apply(&frame.color_rgb, frame.width, frame.height, image_size)?
                        }
                        None => crate::data::images::resized_frame(index, &samples[i], image_size)?,
                    };
                    let mut out = Vec::new();
                    crate::data::images::normalize_into(&resized, &mut out);
                    Ok(out)
                })
                .collect::<Result<_, _>>()?;
            let tensor = Tensor::from_vec(
                images.concat(),
                (wanted.len(), 3, side, side),
                backbone.device(),
            )
            .map_err(ModelError::from)?;
            Ok(backbone
                .forward_pooled(&tensor, pool)?
                .to_vec2::<f32>()
                .map_err(ModelError::from)?)
        },
        on_batch,
    )
}

/// The batch's padding mask as a tensor (sparse tokens only).
pub fn batch_mask(
    batch: &crate::data::VoxelBatch,
    device: &candle_core::Device,
) -> Result<Option<Tensor>, RunError> {
    Ok(match &batch.mask {
        Some(m) => Some(
            Tensor::from_vec(m.clone(), (batch.batch, batch.tokens), device)
                .map_err(ModelError::from)?,
        ),
        None => None,
    })
}
