//! Training the robot branch (Perceiver over voxel tokens): class-weighted cross-entropy, Adam,
//! reduce-on-plateau, early stopping that keeps the best checkpoint, resumable at every epoch.

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};

use super::epochs::{self, Progress, SplitSamples, ValSummary};
use super::fit::{Fit, Step, StepLoss, fit, weights_tensor};
use super::{TrainError, inverse_frequency_weights, weighted_cross_entropy};
use crate::data::cache::VoxelCache;
use crate::data::index::IndexOptions;
use crate::data::sampler::{epoch_order, epoch_order_mixed};
use crate::data::{Sample, SampleIndex, Split};
use crate::eval::Evaluation;
use crate::infer::{batch_mask, predict_robot};
use crate::model::{Adam, AttentionPath, ModelError, Perceiver};
use crate::run::config::RobotConfig;
use crate::run::{self, Branch, RunConfig, RunState};
use crate::scene::Embodiment;
use crate::vocab::phase::Phase;

/// A training request: the data roots, the run folder and its configuration.
pub struct RobotRequest {
    pub data: Vec<PathBuf>,
    pub out: PathBuf,
    pub config: RobotConfig,
    pub resume: bool,
    /// Folder of the voxel cache shared by runs (`None`: voxelise every time). Results do not
    /// depend on it.
    pub cache_dir: Option<PathBuf>,
}

/// The index of robot episodes of the run's data.
pub fn robot_index(data: &[PathBuf], options: &IndexOptions) -> Result<SampleIndex, TrainError> {
    let options = IndexOptions {
        embodiments: vec![Embodiment::Robot],
        ..options.clone()
    };
    Ok(SampleIndex::build(data, &options)?)
}

/// Evenly spaced subset of at most `max` samples (deterministic, covers every episode's span).
pub fn spaced(samples: &[Sample], max: Option<usize>) -> Vec<Sample> {
    match max {
        Some(max) if max < samples.len() => {
            (0..max).map(|i| samples[i * samples.len() / max]).collect()
        }
        _ => samples.to_vec(),
    }
}

/// Trains (or resumes) a per-frame run (no `[sequence]`); returns its final state.
pub fn train_frames(
    request: &RobotRequest,
    progress: &mut dyn FnMut(Progress),
) -> Result<RunState, TrainError> {
    let out = &request.out;
    let (run_config, split, mut state) = match epochs::open(out, request.resume, Branch::Robot)? {
        Some((rc, split, state)) => (Some(rc), Some(split), Some(state)),
        None => (None, None, None),
    };
    let mut config = match &run_config {
        Some(rc) => {
            let mut c = rc.robot_config(out)?.clone();
            // A resumed run may be given more epochs; nothing else may change.
            c.train.epochs = request.config.train.epochs.max(c.train.epochs);
            c
        }
        None => request.config.clone(),
    };
    config.validate()?;
    let device = config.train.device.device()?;
    let path = config.train.device.training_path();
    let index = robot_index(&request.data, &config.data)?;
    if let Some(rc) = &run_config {
        epochs::check_same_data(out, &index.roots, &rc.data, "this run")?;
    }
    let split = match split {
        Some(s) => s,
        None => Split::new(&index, &config.split)?,
    };
    let SplitSamples {
        train_episodes,
        val_episodes,
        train: train_samples,
        val,
        counts,
    } = SplitSamples::new(&index, &split, "frames")?;
    let val_samples = spaced(&val, config.train.val_samples);
    let class_weights = inverse_frequency_weights(&counts);
    let model = Perceiver::new(
        config.model.clone(),
        crate::vocab::seed::derive(config.train.seed, 1),
        &device,
    )?;
    let mut adam = Adam::new(&model.params, config.train.optimizer.clone())?;
    let (run_config, mut state) = epochs::resume_or_create(
        out,
        run_config.zip(state.take()),
        &model.params,
        &mut adam,
        &split,
        config.train.optimizer.lr,
        || RunConfig {
            robot: Some(config.clone()),
            ..RunConfig::new(
                Branch::Robot,
                index.roots.clone(),
                class_weights.clone(),
                &counts,
                model.params.count(),
            )
        },
        progress,
    )?;
    if epochs::already_done(&mut state, &config.train) {
        return Ok(state);
    }
    progress(Progress::Info(format!(
        "{} train frames ({} episodes), {} val frames ({} episodes); {} parameters",
        train_samples.len(),
        train_episodes.len(),
        val_samples.len(),
        val_episodes.len(),
        run_config.parameters
    )));
    let cache = request
        .cache_dir
        .as_ref()
        .map(|dir| VoxelCache::new(dir, &config.inputs.voxels));
    let mut step = FramesStep {
        model: &model,
        config: &config,
        index: &index,
        train_kinds: index.kinds_of(&train_samples),
        train_samples: &train_samples,
        val_samples: &val_samples,
        class_weights: &class_weights,
        weights: weights_tensor(&class_weights, &device)?,
        cache,
        device: device.clone(),
        path,
    };
    fit(
        &mut step,
        Fit {
            out,
            params: &model.params,
            adam: &mut adam,
            train: &config.train,
        },
        &mut state,
        progress,
    )?;
    Ok(state)
}

/// The per-frame Perceiver's step: voxelised frames in, weighted cross-entropy out.
struct FramesStep<'a> {
    model: &'a Perceiver,
    config: &'a RobotConfig,
    index: &'a SampleIndex,
    train_samples: &'a [Sample],
    /// The source kind of every train sample (`--mix`).
    train_kinds: Vec<usize>,
    val_samples: &'a [Sample],
    class_weights: &'a [f64],
    weights: Tensor,
    cache: Option<VoxelCache>,
    device: Device,
    path: AttentionPath,
}

impl Step for FramesStep<'_> {
    fn order(&mut self, epoch: usize) -> Result<Vec<usize>, TrainError> {
        let (c, t) = (self.config, &self.config.train);
        Ok(if c.data.mix.is_empty() {
            epoch_order(
                self.train_samples,
                t.sampler,
                t.samples_per_epoch,
                t.seed,
                epoch as u64,
            )
        } else {
            epoch_order_mixed(
                self.train_samples,
                &self.train_kinds,
                &c.data.mix.kind_weights(),
                t.sampler,
                t.samples_per_epoch,
                t.seed,
                epoch as u64,
            )
        })
    }

    fn loss(&mut self, items: &[usize]) -> Result<StepLoss, TrainError> {
        let device = &self.device;
        let samples: Vec<Sample> = items.iter().map(|&i| self.train_samples[i]).collect();
        let batch = self
            .config
            .inputs
            .batch_cached(self.index, &samples, self.cache.as_ref())?;
        let mask = batch_mask(&batch, device)?;
        let tokens = Tensor::from_vec(
            batch.values,
            (batch.batch, batch.tokens, batch.channels),
            device,
        )
        .map_err(ModelError::from)?;
        let labels = Tensor::new(batch.labels.as_slice(), device).map_err(ModelError::from)?;
        let logits = self.model.forward(&tokens, mask.as_ref(), self.path)?;
        let loss = weighted_cross_entropy(&logits, &labels, &self.weights)?;
        let predicted = logits.argmax(1)?.to_vec1::<u32>()?;
        let correct = predicted
            .iter()
            .zip(&batch.labels)
            .filter(|(a, b)| a == b)
            .count();
        Ok(StepLoss {
            loss,
            branches: vec![(correct, samples.len())],
        })
    }

    fn validate(&mut self, progress: &mut dyn FnMut(Progress)) -> Result<ValSummary, TrainError> {
        let probs = predict_robot(
            self.model,
            &self.config.inputs,
            self.index,
            self.val_samples,
            self.config.train.batch_size,
            self.path,
            self.cache.as_ref(),
            |batch, batches| progress(Progress::Validating { batch, batches }),
        )?;
        let labels: Vec<Phase> = self.val_samples.iter().map(|s| s.label).collect();
        Ok(ValSummary::of(&Evaluation::new(
            &labels,
            &probs,
            self.class_weights,
        )))
    }
}

/// Loads a finished (or running) run's best model.
pub fn load_robot_model(run: &Path, device: &Device) -> Result<(RunConfig, Perceiver), TrainError> {
    let rc: RunConfig = run::read_json(run, run::CONFIG_FILE)?;
    let model = Perceiver::new(rc.robot_config(run)?.model.clone(), 0, device)?;
    model.params.load_file(&epochs::best_model(run)?)?;
    Ok((rc, model))
}
