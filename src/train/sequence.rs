//! The robot branch's temporal sequence variant: an LSTM head ([`SequenceHead`]) trained on
//! the frozen per-frame features of a finished robot run. The frame run fixes the data options,
//! the split (copied, so test episodes stay unseen by both stages), the model and the inputs;
//! this run adds the head. Features are computed once per run (or read from the shared feature
//! cache) and every epoch is one shuffled pass over the training episodes (or windows).

use std::path::Path;

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use super::epochs::{self, run_error};
use super::epochs::{Progress, SplitSamples, ValSummary};
use super::fit::{Fit, Step, StepLoss, fit, weights_tensor};
use super::robot::{RobotRequest, load_robot_model, robot_index};
use super::{TrainError, inverse_frequency_weights, weighted_cross_entropy};
use crate::data::cache::VoxelCache;
use crate::data::features::{FeatureCache, SequenceBatch, sequences};
use crate::data::images::ImageStore;
use crate::data::sampler::mixed_order;
use crate::data::{Sample, SampleIndex, Split};
use crate::eval::Evaluation;
use crate::formats::episode::manifest::sha256_hex;
use crate::infer::{FEATURE_CACHE_DIR, predict_sequence, robot_features};
use crate::model::conv::BnMode;
use crate::model::params::Params;
use crate::model::{Adam, Backbone, ModelError, Perceiver, SequenceHead};
use crate::run::config::TrainSettings;
use crate::run::{self, Branch, RunConfig, RunState, SequenceRun};
use crate::vocab::phase::Phase;

/// The frozen frame model of a sequence run and what identifies it.
pub struct FrameModel {
    pub run_config: RunConfig,
    /// The frames run's robot configuration.
    pub robot: crate::run::config::RobotConfig,
    pub model: Perceiver,
    pub model_sha256: String,
}

impl FrameModel {
    /// Loads the per-frame run a sequence run reads.
    pub fn load(frames_run: &Path, device: &Device) -> Result<FrameModel, TrainError> {
        let (run_config, model) = load_robot_model(frames_run, device)?;
        if run_config.sequence.is_some() {
            return Err(run_error(
                frames_run,
                "is itself a sequence run; sequence.frames_run must name a per-frame robot run",
            ));
        }
        let path = frames_run.join(run::MODEL_FILE);
        let bytes = std::fs::read(&path).map_err(|e| run_error(frames_run, e.to_string()))?;
        let robot = run_config.robot_config(frames_run)?.clone();
        Ok(FrameModel {
            robot,
            run_config,
            model,
            model_sha256: sha256_hex(&bytes),
        })
    }

    /// The feature cache of this model under `cache_dir` (keyed by weights and inputs).
    pub fn feature_cache(&self, cache_dir: &Path) -> FeatureCache {
        let identity = format!(
            "robot-perceiver-features/{}/{}",
            self.model_sha256,
            serde_json::to_string(&self.robot.inputs).expect("serialisable")
        );
        FeatureCache::new(&cache_dir.join(FEATURE_CACHE_DIR), identity.as_bytes())
    }

    /// Features of `samples` (row-major, samples x width).
    pub fn features(
        &self,
        index: &SampleIndex,
        samples: &[Sample],
        cache_dir: Option<&Path>,
        mut on_batch: impl FnMut(usize, usize),
    ) -> Result<Vec<f32>, TrainError> {
        let robot = &self.robot;
        let voxels = cache_dir.map(|dir| VoxelCache::new(dir, &robot.inputs.voxels));
        let features = cache_dir.map(|dir| self.feature_cache(dir));
        Ok(robot_features(
            &self.model,
            &robot.inputs,
            index,
            samples,
            robot.train.batch_size.max(16),
            robot.train.device.training_path(),
            voxels.as_ref(),
            features.as_ref(),
            &mut on_batch,
        )?)
    }
}

/// Trains (or resumes) a sequence run; `request.config.sequence` must be set.
pub fn train_robot_sequence(
    request: &RobotRequest,
    progress: &mut dyn FnMut(Progress),
) -> Result<RunState, TrainError> {
    let out = &request.out;
    let existing = epochs::open(out, request.resume, Branch::Robot)?;
    let mut config = match &existing {
        Some((rc, _, _)) => {
            if rc.sequence.is_none() {
                return Err(run_error(
                    out,
                    "is a per-frame robot run; resume it without a [sequence] table",
                ));
            }
            let mut c = rc.robot_config(out)?.clone();
            c.train.epochs = request.config.train.epochs.max(c.train.epochs);
            c
        }
        None => request.config.clone(),
    };
    let settings = config
        .sequence
        .clone()
        .ok_or_else(|| TrainError::Config("no [sequence] table".into()))?;
    // Field errors first (frames_run missing, bad head sizes), before touching the frames run.
    config.validate()?;
    let device = config.train.device.device()?;
    let frames = FrameModel::load(&settings.frames_run, &device)?;
    // The frame run decides what a frame is and which episodes are held out.
    config.data = frames.robot.data.clone();
    config.split = frames.robot.split.clone();
    config.model = frames.robot.model.clone();
    config.inputs = frames.robot.inputs.clone();
    config.validate()?;
    if let Some((rc, _, _)) = &existing {
        let recorded = rc.sequence.as_ref().map(|s| s.frozen_sha256.as_str());
        if recorded != Some(frames.model_sha256.as_str()) {
            return Err(run_error(
                out,
                format!(
                    "the frames run {} has a different model.safetensors than when this run \
                     started; start a new run",
                    settings.frames_run.display()
                ),
            ));
        }
    }
    let index = robot_index(&request.data, &config.data)?;
    epochs::check_same_data(
        out,
        &index.roots,
        &frames.run_config.data,
        &format!("the frames run {}", settings.frames_run.display()),
    )?;
    let split: Split = run::read_json(&settings.frames_run, run::SPLIT_FILE)?;
    let SplitSamples {
        train_episodes,
        val_episodes,
        train: train_samples,
        val: val_samples,
        counts,
    } = SplitSamples::new(&index, &split, "frames")?;
    let class_weights = inverse_frequency_weights(&counts);
    let head_config = settings.head(config.model.width, config.model.classes);
    let head = SequenceHead::new(
        head_config.clone(),
        crate::vocab::seed::derive(config.train.seed, 2),
        &device,
    )?;
    let mut adam = Adam::new(&head.params, config.train.optimizer.clone())?;
    let (run_config, mut state) = epochs::resume_or_create(
        out,
        existing.map(|(rc, _, s)| (rc, s)),
        &head.params,
        &mut adam,
        &split,
        config.train.optimizer.lr,
        || RunConfig {
            robot: Some(config.clone()),
            sequence: Some(SequenceRun {
                head: head_config,
                frozen_sha256: frames.model_sha256.clone(),
            }),
            ..RunConfig::new(
                Branch::Robot,
                index.roots.clone(),
                class_weights.clone(),
                &counts,
                head.params.count(),
            )
        },
        progress,
    )?;
    if epochs::already_done(&mut state, &config.train) {
        return Ok(state);
    }
    progress(Progress::Info(format!(
        "{} train frames ({} episodes), {} val frames ({} episodes); head of {} parameters over \
         frozen features of {}",
        train_samples.len(),
        train_episodes.len(),
        val_samples.len(),
        val_episodes.len(),
        run_config.parameters,
        settings.frames_run.display()
    )));
    let cache_dir = request.cache_dir.as_deref();
    let mut all = train_samples.clone();
    all.extend_from_slice(&val_samples);
    progress(Progress::Info(format!(
        "computing frame features of {} frames{}",
        all.len(),
        if cache_dir.is_some() {
            " (through the feature cache)"
        } else {
            ""
        }
    )));
    let train_kinds = index.kinds_of(&train_samples);
    let features = frames.features(&index, &all, cache_dir, |batch, batches| {
        progress(Progress::Features { batch, batches })
    })?;
    let dim = config.model.width;
    let (train_features, val_features) = features.split_at(train_samples.len() * dim);
    fit_head(
        SequenceFit {
            out,
            head: &head,
            adam: &mut adam,
            train: &config.train,
            window: settings.window,
            class_weights: &class_weights,
            params: &head.params,
            train_samples: &train_samples,
            val_samples: &val_samples,
            inputs: FrameInputs::Features {
                train: train_features,
                val: val_features,
                augmented: &[],
            },
            mix: mix_of(&config.data, &train_kinds),
        },
        &mut state,
        progress,
    )?;
    Ok(state)
}

/// What one sequence head trains on.
pub struct SequenceFit<'a> {
    pub out: &'a Path,
    pub head: &'a SequenceHead,
    pub adam: &'a mut Adam,
    pub train: &'a TrainSettings,
    pub window: Option<usize>,
    pub class_weights: &'a [f64],
    /// What the optimiser updates and the checkpoints hold: the head's parameters, or the head
    /// and an end-to-end backbone's.
    pub params: &'a Params,
    pub train_samples: &'a [Sample],
    pub val_samples: &'a [Sample],
    pub inputs: FrameInputs<'a>,
    /// `--mix`: the source kind of every train sample and the weight of every kind; each
    /// epoch then draws as many sequences as there are, a kind first ([`mixed_order`]).
    pub mix: Option<(&'a [usize], Vec<f64>)>,
}

/// [`SequenceFit::mix`] for a run's train samples (`None` without `--mix`).
pub fn mix_of<'a>(
    options: &crate::data::index::IndexOptions,
    kinds: &'a [usize],
) -> Option<(&'a [usize], Vec<f64>)> {
    (!options.mix.is_empty()).then(|| (kinds, options.mix.kind_weights()))
}

/// Where a sequence head's per-frame inputs come from.
pub enum FrameInputs<'a> {
    /// Frozen features computed beforehand, row-major (samples, head input), aligned with the
    /// train and val samples; `augmented`: the train samples' features under each augmented
    /// view (`[backbone] augment`), of which each epoch trains on the clean or one.
    Features {
        train: &'a [f32],
        val: &'a [f32],
        augmented: &'a [Vec<f32>],
    },
    /// Images (aligned with the samples) through a backbone trained with the head: each step
    /// runs it in train mode (batch-statistics BatchNorm) on the batch's real frames;
    /// validation runs it in eval mode.
    Images {
        backbone: &'a Backbone,
        train: &'a ImageStore,
        val: &'a ImageStore,
        /// After each epoch's steps, recompute the BatchNorm running statistics over the
        /// train sequences with the epoch's final weights (`[backbone] precise_bn`).
        precise_bn: bool,
        /// Inputs computed once (motion features), joined after the backbone's output.
        fixed: Option<FixedRows<'a>>,
    },
}

/// Per-frame inputs that do not train, row-major (samples, `dim`), aligned with the train and
/// val samples: an end-to-end backbone's motion features.
#[derive(Clone, Copy)]
pub struct FixedRows<'a> {
    pub train: &'a [f32],
    pub val: &'a [f32],
    pub dim: usize,
}

/// The backbone's features of `rows`, then those rows of the fixed inputs `(values, dim)` if
/// any: (rows.len(), features' width + dim).
fn joined(
    features: Tensor,
    fixed: Option<(&[f32], usize)>,
    rows: &[usize],
) -> Result<Tensor, TrainError> {
    let Some((values, dim)) = fixed else {
        return Ok(features);
    };
    let data: Vec<f32> = rows
        .iter()
        .flat_map(|&r| values[r * dim..(r + 1) * dim].iter().copied())
        .collect();
    let extra =
        Tensor::from_vec(data, (rows.len(), dim), features.device()).map_err(ModelError::from)?;
    Ok(Tensor::cat(&[&features, &extra], 1)?)
}

impl FrameInputs<'_> {
    /// Inputs (B, T, dim) of a padded batch; padding rows are zero.
    fn batch(
        &self,
        batch: &SequenceBatch,
        sequences: &[&[usize]],
        dim: usize,
        device: &Device,
    ) -> Result<Tensor, TrainError> {
        let shape = (batch.batch, batch.steps, dim);
        match self {
            FrameInputs::Features { .. } => {
                Ok(Tensor::from_vec(batch.features.clone(), shape, device)
                    .map_err(ModelError::from)?)
            }
            FrameInputs::Images {
                backbone,
                train,
                fixed,
                ..
            } => {
                // Real frames in batch-major order, as `real_rows` lists them.
                let positions: Vec<usize> =
                    sequences.iter().flat_map(|s| s.iter().copied()).collect();
                let n = positions.len();
                let images = image_batch(train, &positions, device)?;
                let features = joined(
                    backbone.forward_t(&images, BnMode::Train)?,
                    fixed.map(|f| (f.train, f.dim)),
                    &positions,
                )?;
                let zero =
                    Tensor::zeros((1, dim), features.dtype(), device).map_err(ModelError::from)?;
                let mut next = 0u32;
                let gather: Vec<u32> = batch
                    .mask
                    .iter()
                    .map(|&m| {
                        if m > 0.0 {
                            next += 1;
                            next - 1
                        } else {
                            n as u32
                        }
                    })
                    .collect();
                let gather = Tensor::new(gather.as_slice(), device).map_err(ModelError::from)?;
                Ok(Tensor::cat(&[&features, &zero], 0)?
                    .index_select(&gather, 0)?
                    .reshape(shape)?)
            }
        }
    }

    /// Validation features (val samples, dim), row-major.
    fn val_features(&self, batch_size: usize) -> Result<std::borrow::Cow<'_, [f32]>, TrainError> {
        match self {
            FrameInputs::Features { val, .. } => Ok(std::borrow::Cow::Borrowed(val)),
            FrameInputs::Images {
                backbone,
                val,
                fixed,
                ..
            } => {
                let dim = backbone.dim() + fixed.as_ref().map_or(0, |f| f.dim);
                let mut out = Vec::with_capacity(val.len() * dim);
                let rows: Vec<usize> = (0..val.len()).collect();
                for chunk in rows.chunks(batch_size.max(1) * 16) {
                    let images = image_batch(val, chunk, backbone.device())?;
                    let features = joined(
                        backbone.forward(&images)?,
                        fixed.map(|f| (f.val, f.dim)),
                        chunk,
                    )?;
                    out.extend(features.flatten_all()?.to_vec1::<f32>()?);
                }
                Ok(std::borrow::Cow::Owned(out))
            }
        }
    }

    /// PreciseBN (Wu & Johnson, "Rethinking 'Batch' in BatchNorm", 2021): with `precise_bn`,
    /// the backbone's BatchNorm running statistics become the plain average of its batch
    /// statistics over `sequences` (train positions) taken `batch_size` sequences at a time,
    /// in order ([`BnMode::Cumulative`]), under the weights as they are. Eval mode then
    /// normalises with statistics of the weights it runs, where the running average of
    /// training lags behind weights that moved since. A no-op for frozen features.
    fn recompute_bn_statistics(
        &self,
        sequences: &[Vec<usize>],
        batch_size: usize,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<(), TrainError> {
        let FrameInputs::Images {
            backbone,
            train,
            precise_bn: true,
            ..
        } = self
        else {
            return Ok(());
        };
        let batches = sequences.len().div_ceil(batch_size.max(1));
        for (k, chunk) in sequences.chunks(batch_size.max(1)).enumerate() {
            let positions: Vec<usize> = chunk.concat();
            let images = image_batch(train, &positions, backbone.device())?;
            backbone.forward_t(&images, BnMode::Cumulative(k))?;
            progress(Progress::Statistics {
                batch: k + 1,
                batches,
            });
        }
        Ok(())
    }

    /// The train features of `view` (0: the clean frames, k: augmented view k).
    fn train_features(&self, view: usize) -> &[f32] {
        match self {
            FrameInputs::Features {
                train, augmented, ..
            } => match view.checked_sub(1) {
                Some(k) => &augmented[k],
                None => train,
            },
            FrameInputs::Images { .. } => &[],
        }
    }

    /// Augmented views of the train features (0 without augmentation).
    fn augmented_views(&self) -> usize {
        match self {
            FrameInputs::Features { augmented, .. } => augmented.len(),
            FrameInputs::Images { .. } => 0,
        }
    }
}

/// Normalised images (rows.len(), 3, S, S) of `rows` of `store`.
fn image_batch(store: &ImageStore, rows: &[usize], device: &Device) -> Result<Tensor, TrainError> {
    let side = store.side() as usize;
    Ok(
        Tensor::from_vec(store.normalized(rows), (rows.len(), 3, side, side), device)
            .map_err(ModelError::from)?,
    )
}

/// The epochs of a sequence head from `state` on: each a seeded shuffled pass over the training
/// sequences (episodes or windows), dropout from the same seeded stream, loss on real frames
/// only, validation on whole episodes, bookkeeping by [`epochs::finish`].
pub fn fit_head(
    request: SequenceFit<'_>,
    state: &mut RunState,
    progress: &mut dyn FnMut(Progress),
) -> Result<(), TrainError> {
    let SequenceFit {
        out,
        head,
        adam,
        train: t,
        window,
        class_weights,
        params,
        train_samples,
        val_samples,
        inputs,
        mix,
    } = request;
    let device = head.params.device().clone();
    let train_sequences = sequences(train_samples, window);
    let sequence_kinds: Vec<usize> = match &mix {
        Some((kinds, _)) => train_sequences.iter().map(|s| kinds[s[0]]).collect(),
        None => Vec::new(),
    };
    let mut step = HeadStep {
        head,
        train: t,
        class_weights,
        train_samples,
        val_samples,
        inputs,
        mix_weights: mix.map(|(_, weights)| weights),
        sequence_kinds,
        train_sequences,
        weights: weights_tensor(class_weights, &device)?,
        device,
        rng: ChaCha8Rng::seed_from_u64(0),
        view: 0,
    };
    fit(
        &mut step,
        Fit {
            out,
            params,
            adam,
            train: t,
        },
        state,
        progress,
    )
}

/// A sequence head's step: padded batches of train sequences, the weighted cross-entropy over
/// their real frames.
struct HeadStep<'a> {
    head: &'a SequenceHead,
    train: &'a TrainSettings,
    class_weights: &'a [f64],
    train_samples: &'a [Sample],
    val_samples: &'a [Sample],
    inputs: FrameInputs<'a>,
    /// `--mix`: the weight of every source kind, and the kind of every train sequence.
    mix_weights: Option<Vec<f64>>,
    sequence_kinds: Vec<usize>,
    train_sequences: Vec<Vec<usize>>,
    weights: Tensor,
    device: Device,
    /// The epoch's random stream: its order, then its dropout masks.
    rng: ChaCha8Rng,
    /// The epoch's view of the train features (0: clean; see [`FrameInputs::Features`]).
    view: usize,
}

impl Step for HeadStep<'_> {
    fn order(&mut self, epoch: usize) -> Result<Vec<usize>, TrainError> {
        self.rng = ChaCha8Rng::seed_from_u64(crate::vocab::seed::derive(
            self.train.seed,
            0x5E0_0000 + epoch as u64,
        ));
        // Its own stream, so a run without augmentation keeps its order and dropout.
        let views = self.inputs.augmented_views();
        self.view = if views == 0 {
            0
        } else {
            let pick = crate::vocab::seed::derive(self.train.seed, 0xA06_0000 + epoch as u64);
            (pick % (views as u64 + 1)) as usize
        };
        Ok(match &self.mix_weights {
            Some(weights) => mixed_order(
                &self.sequence_kinds,
                weights,
                self.train_sequences.len(),
                &mut self.rng,
            ),
            None => {
                let mut order: Vec<usize> = (0..self.train_sequences.len()).collect();
                order.shuffle(&mut self.rng);
                order
            }
        })
    }

    fn loss(&mut self, items: &[usize]) -> Result<StepLoss, TrainError> {
        let train_features = self.inputs.train_features(self.view);
        let dim = self.head.config.input;
        let feature_dim = if train_features.is_empty() { 0 } else { dim };
        let refs: Vec<&[usize]> = items
            .iter()
            .map(|&i| self.train_sequences[i].as_slice())
            .collect();
        let batch = SequenceBatch::new(train_features, feature_dim, self.train_samples, &refs);
        let x = self.inputs.batch(&batch, &refs, dim, &self.device)?;
        let mask = Tensor::from_vec(batch.mask.clone(), (batch.batch, batch.steps), &self.device)
            .map_err(ModelError::from)?;
        let logits = self
            .head
            .forward(&x, &mask, Some(&mut self.rng))?
            .reshape((batch.batch * batch.steps, self.head.config.classes))?;
        let (loss, ok, frames) = real_row_loss(&logits, &batch, &self.weights)?;
        Ok(StepLoss {
            loss,
            branches: vec![(ok, frames)],
        })
    }

    fn after_steps(&mut self, progress: &mut dyn FnMut(Progress)) -> Result<(), TrainError> {
        self.inputs
            .recompute_bn_statistics(&self.train_sequences, self.train.batch_size, progress)
    }

    fn validate(&mut self, _progress: &mut dyn FnMut(Progress)) -> Result<ValSummary, TrainError> {
        let batch_size = self.train.batch_size;
        let val_features = self.inputs.val_features(batch_size)?;
        let probs = predict_sequence(self.head, &val_features, self.val_samples, batch_size)?;
        let labels: Vec<Phase> = self.val_samples.iter().map(|s| s.label).collect();
        Ok(ValSummary::of(&Evaluation::new(
            &labels,
            &probs,
            self.class_weights,
        )))
    }
}

/// Weighted cross-entropy of a padded batch's flat logits (batch * steps, classes) over its
/// real frames only, with the number of correct argmaxes and of real frames.
pub(super) fn real_row_loss(
    logits: &Tensor,
    batch: &SequenceBatch,
    weights: &Tensor,
) -> Result<(Tensor, usize, usize), TrainError> {
    let device = weights.device();
    let rows = batch.real_rows();
    let rows_t = Tensor::new(rows.as_slice(), device).map_err(ModelError::from)?;
    let logits = logits.index_select(&rows_t, 0)?;
    let labels: Vec<u32> = rows.iter().map(|&r| batch.labels[r as usize]).collect();
    let labels_t = Tensor::new(labels.as_slice(), device).map_err(ModelError::from)?;
    let loss = weighted_cross_entropy(&logits, &labels_t, weights)?;
    let predicted = logits.argmax(1)?.to_vec1::<u32>()?;
    let correct = predicted
        .iter()
        .zip(&labels)
        .filter(|(a, b)| a == b)
        .count();
    Ok((loss, correct, labels.len()))
}

/// Loads a sequence run's head and its frozen frame model; a frames run whose model changed
/// since is an error.
pub fn load_sequence_model(
    run_dir: &Path,
    run_config: &RunConfig,
    device: &Device,
) -> Result<(FrameModel, SequenceHead), TrainError> {
    let sequence = run_config
        .sequence
        .as_ref()
        .ok_or_else(|| run_error(run_dir, "is not a sequence run"))?;
    let settings = run_config
        .robot_config(run_dir)?
        .sequence
        .as_ref()
        .ok_or_else(|| run_error(run_dir, "config.json has no robot.sequence"))?;
    let frames = FrameModel::load(&settings.frames_run, device)?;
    if frames.model_sha256 != sequence.frozen_sha256 {
        return Err(run_error(
            run_dir,
            format!(
                "its frames run {} was retrained after this head was trained (model hash \
                 differs); retrain the head",
                settings.frames_run.display()
            ),
        ));
    }
    let head = SequenceHead::new(sequence.head.clone(), 0, device)?;
    head.params.load_file(&epochs::best_model(run_dir)?)?;
    Ok((frames, head))
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor};

    use super::joined;

    /// Each row's fixed inputs (by its position in the split) come after its backbone features.
    #[test]
    fn fixed_rows_join_after_the_backbone_features_of_the_same_samples() {
        let train = [10.0f32, 11.0, 20.0, 21.0, 30.0, 31.0];
        let features = Tensor::new(&[[1.0f32], [2.0]], &Device::Cpu).unwrap();
        let rows = [2, 0];
        let out = joined(features.clone(), Some((&train, 2)), &rows).unwrap();
        assert_eq!(
            out.to_vec2::<f32>().unwrap(),
            vec![vec![1.0, 30.0, 31.0], vec![2.0, 10.0, 11.0]]
        );
        let plain = joined(features, None, &rows).unwrap();
        assert_eq!(plain.to_vec2::<f32>().unwrap(), vec![vec![1.0], vec![2.0]]);
    }
}
