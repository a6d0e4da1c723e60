//! Training the robot branch (Perceiver over voxel tokens): class-weighted cross-entropy, Adam,
//! reduce-on-plateau, early stopping that keeps the best checkpoint, resumable at every epoch.

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Device, Tensor};

use super::config::RobotConfig;
use super::epochs;
use super::run::{self, EpochMetrics, RunConfig, RunState};
use super::{TrainError, inverse_frequency_weights, weighted_cross_entropy};
use crate::data::cache::VoxelCache;
use crate::data::index::IndexOptions;
use crate::data::sampler::{epoch_order, epoch_order_mixed};
use crate::data::{Sample, SampleIndex, Split, SplitName};
use crate::eval::{Evaluation, predict_robot};
use crate::model::{Adam, ModelError, Perceiver};
use crate::phase::Phase;
use crate::scene::Embodiment;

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
    EpochEnd(EpochMetrics),
}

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

/// Trains (or resumes) a run; returns its final state.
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
        return super::sequence::train_robot_sequence(request, progress);
    }
    let out = &request.out;
    let (run_config, split, mut state) = match epochs::open(out, request.resume, "robot")? {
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
    let train_episodes = split.episodes_in(&index, SplitName::Train)?;
    let val_episodes = split.episodes_in(&index, SplitName::Val)?;
    let train_samples = index.samples_of(&train_episodes);
    let val_samples = spaced(&index.samples_of(&val_episodes), config.train.val_samples);
    if train_samples.is_empty() {
        return Err(TrainError::Config(
            "the train split has no labelled frames".into(),
        ));
    }
    let counts = SampleIndex::class_counts(&train_samples);
    let class_weights = inverse_frequency_weights(&counts);
    let model = Perceiver::new(
        config.model.clone(),
        crate::seed::derive(config.train.seed, 1),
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
                "robot",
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
    let weights = Tensor::new(
        class_weights
            .iter()
            .map(|&w| w as f32)
            .collect::<Vec<_>>()
            .as_slice(),
        &device,
    )
    .map_err(ModelError::from)?;
    let cache = request
        .cache_dir
        .as_ref()
        .map(|dir| VoxelCache::new(dir, &config.inputs.voxels));
    let t = &config.train;
    let train_kinds = index.kinds_of(&train_samples);
    for epoch in state.epochs_done + 1..=t.epochs {
        let started = Instant::now();
        let order = if config.data.mix.is_empty() {
            epoch_order(
                &train_samples,
                t.sampler,
                t.samples_per_epoch,
                t.seed,
                epoch as u64,
            )
        } else {
            epoch_order_mixed(
                &train_samples,
                &train_kinds,
                &config.data.mix.kind_weights(),
                t.sampler,
                t.samples_per_epoch,
                t.seed,
                epoch as u64,
            )
        };
        let batches = order.len().div_ceil(t.batch_size);
        progress(Progress::EpochStart {
            epoch,
            epochs: t.epochs,
            batches,
        });
        let (mut loss_sum, mut correct, mut seen) = (0.0f64, 0usize, 0usize);
        for (b, chunk) in order.chunks(t.batch_size).enumerate() {
            let samples: Vec<Sample> = chunk.iter().map(|&i| train_samples[i]).collect();
            let batch = config
                .inputs
                .batch_cached(&index, &samples, cache.as_ref())?;
            let mask = batch_mask(&batch, &device)?;
            let tokens = Tensor::from_vec(
                batch.values,
                (batch.batch, batch.tokens, batch.channels),
                &device,
            )
            .map_err(ModelError::from)?;
            let labels = Tensor::new(batch.labels.as_slice(), &device).map_err(ModelError::from)?;
            let logits = model.forward(&tokens, mask.as_ref(), path)?;
            let loss = weighted_cross_entropy(&logits, &labels, &weights)?;
            let loss_value = f64::from(loss.to_scalar::<f32>()?);
            epochs::check_finite(out, &state, epoch, b + 1, loss_value)?;
            let grads = loss.backward()?;
            adam.step(&grads)?;
            let predicted = logits.argmax(1)?.to_vec1::<u32>()?;
            correct += predicted
                .iter()
                .zip(&batch.labels)
                .filter(|(a, b)| a == b)
                .count();
            seen += samples.len();
            loss_sum += loss_value * samples.len() as f64;
            progress(Progress::Batch {
                batch: b + 1,
                batches,
                loss: loss_value,
            });
        }
        let probs = predict_robot(
            &model,
            &config.inputs,
            &index,
            &val_samples,
            t.batch_size,
            path,
            cache.as_ref(),
            |batch, batches| progress(Progress::Validating { batch, batches }),
        )?;
        let labels: Vec<Phase> = val_samples.iter().map(|s| s.label).collect();
        let val = Evaluation::new(&labels, &probs, &class_weights);
        let (metrics, stop) = epochs::finish(
            out,
            &mut state,
            &model.params,
            &mut adam,
            t,
            epochs::EpochResult {
                epoch,
                val: epochs::ValSummary::of(&val),
                train_loss: loss_sum / seen.max(1) as f64,
                train_accuracy: correct as f64 / seen.max(1) as f64,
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
    Ok(state)
}

/// The batch's padding mask as a tensor (sparse tokens only).
pub fn batch_mask(
    batch: &crate::data::VoxelBatch,
    device: &Device,
) -> Result<Option<Tensor>, TrainError> {
    Ok(match &batch.mask {
        Some(m) => Some(
            Tensor::from_vec(m.clone(), (batch.batch, batch.tokens), device)
                .map_err(ModelError::from)?,
        ),
        None => None,
    })
}

/// Loads a finished (or running) run's best model.
pub fn load_robot_model(run: &Path, device: &Device) -> Result<(RunConfig, Perceiver), TrainError> {
    let rc: RunConfig = run::read_json(run, run::CONFIG_FILE)?;
    let model = Perceiver::new(rc.robot_config(run)?.model.clone(), 0, device)?;
    model.params.load_file(&epochs::best_model(run)?)?;
    Ok((rc, model))
}
