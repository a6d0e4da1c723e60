//! Joint training of the two branches on paired demonstrations: loss = CE_human + CE_robot -
//! lambda S_soft over aligned pairs (`data::pairs`, `model::alignment`). Both branches are
//! sequence heads over frozen features (the human branch's pretrained image backbone, or the
//! trained backbone of an end-to-end human run given as `init_human`; the robot branch's
//! per-frame Perceiver from a frames run), so the frozen parts stay frozen and their features
//! come through the shared feature cache. A joint run starts from seeded heads, or from two
//! independently trained runs (`init_human`: a human run, `init_robot`: a robot sequence run).
//! Same run layout, resume, NaN guard and progress as the single branches; the val objective
//! (CE_h + CE_r - lambda S_soft on the val pairs) picks the best model.

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use super::epochs::{self, run_error};
use super::epochs::{Progress, ValSummary};
use super::fit::{Fit, Step, StepLoss, fit, weights_tensor};
use super::human::{fit_input_norm, human_class_weights, load_human_model};
use super::sequence::{FrameModel, load_sequence_model, real_row_loss};
use super::{TrainError, inverse_frequency_weights};
use crate::align::soft::soft_alignment;
use crate::align::{self, Scores};
use crate::data::augment::AugmentConfig;
use crate::data::features::SequenceBatch;
use crate::data::index::IndexOptions;
use crate::data::pairs::{AlignedPair, AlignmentMethod, aligned_pairs};
use crate::data::{Sample, SampleIndex, Split, SplitName};
use crate::eval::joint::{
    Baseline, Baselines, DtwError, JointEvaluation, JointResult, PairTrace, label_probabilities,
    prior_probabilities,
};
use crate::eval::{Evaluation, argmax_phases, segment_metrics};
use crate::infer::ImageBackbone;
use crate::infer::predict_sequence;
use crate::model::{Adam, ModelError, Params, SequenceHead};
use crate::run::config::{
    BackboneConfig, HeadSettings, HumanConfig, JointConfig, JointHuman, JointRecord, JointRobot,
};
use crate::run::{self, Branch, RunConfig, RunState};
use crate::vocab::phase::Phase;

/// Both branches: frozen parts, heads, and the parameters that train (`human.*`, `robot.*`).
pub struct JointModel {
    pub backbone: ImageBackbone,
    pub human_head: SequenceHead,
    pub frames: FrameModel,
    pub robot_head: SequenceHead,
    pub params: Params,
}

impl JointModel {
    /// Builds the branches of `config`. With `from_init`, the heads start from the init runs
    /// (and `config` is completed from them); otherwise from seeds (a resumed run then restores
    /// its checkpoint, an evaluation its best model).
    pub fn build(
        config: &mut JointConfig,
        from_init: bool,
        device: &Device,
    ) -> Result<JointModel, TrainError> {
        let seed = config.train.seed;
        let (backbone, human_head) = match (&config.init_human, from_init) {
            (Some(run_h), true) => {
                let rc: RunConfig = run::read_json(run_h, run::CONFIG_FILE)?;
                if rc.branch != Branch::Human {
                    return Err(run_error(run_h, "init_human must be a human run"));
                }
                let h = rc.human_config(run_h)?;
                config.human = JointHuman {
                    // The init run's augmentation was for its own training: the joint run
                    // reads the clean frames.
                    backbone: BackboneConfig {
                        augment: AugmentConfig::default(),
                        ..h.backbone.clone()
                    },
                    head: h.head.clone(),
                };
                config.validate()?;
                load_human_model(run_h, &rc, device)?
            }
            _ => {
                let backbone = match &config.init_human {
                    // A trained end-to-end backbone lives in the init run, frozen from now on.
                    Some(run_h) if config.human.backbone.kind.end_to_end() => {
                        let rc: RunConfig = run::read_json(run_h, run::CONFIG_FILE)?;
                        load_human_model(run_h, &rc, device)?.0
                    }
                    _ => {
                        let human = HumanConfig {
                            backbone: config.human.backbone.clone(),
                            ..HumanConfig::default()
                        };
                        ImageBackbone::load(&human, 0, device)?
                    }
                };
                let head = SequenceHead::new(
                    config.human.head.head(backbone.dim()),
                    crate::vocab::seed::derive(seed, 0x101),
                    device,
                )?;
                (backbone, head)
            }
        };
        let (frames, robot_head) = match (&config.init_robot, from_init) {
            (Some(run_r), true) => {
                let rc: RunConfig = run::read_json(run_r, run::CONFIG_FILE)?;
                let settings = rc.robot_config(run_r)?.sequence.clone().ok_or_else(|| {
                    run_error(
                        run_r,
                        "init_robot must be a robot sequence run ([sequence])",
                    )
                })?;
                config.robot = JointRobot {
                    frames_run: Some(settings.frames_run.clone()),
                    head: HeadSettings {
                        hidden: settings.hidden,
                        layers: settings.layers,
                        bidirectional: settings.bidirectional,
                        dropout: settings.dropout,
                        window: None,
                        deltas: false,
                        standardize: false,
                    },
                };
                load_sequence_model(run_r, &rc, device)?
            }
            _ => {
                let frames_run = config
                    .robot
                    .frames_run
                    .clone()
                    .ok_or_else(|| TrainError::Config("robot.frames_run is not set".into()))?;
                let frames = FrameModel::load(&frames_run, device)?;
                let head = SequenceHead::new(
                    config.robot.head.head(frames.robot.model.width),
                    crate::vocab::seed::derive(seed, 0x102),
                    device,
                )?;
                (frames, head)
            }
        };
        let params = Params::merged(&[
            ("human.", &human_head.params),
            ("robot.", &robot_head.params),
        ])?;
        Ok(JointModel {
            backbone,
            human_head,
            frames,
            robot_head,
            params,
        })
    }

    /// Features of the pairs' human and robot frames (concatenated in pair order).
    fn features(
        &self,
        index: &SampleIndex,
        pairs: &[AlignedPair],
        cache_dir: Option<&Path>,
        progress: &mut dyn FnMut(Progress),
    ) -> Result<Branches<Vec<f32>>, TrainError> {
        let (human, robot) = concat(pairs);
        let identity = self.backbone.weights_sha256.clone();
        let h = self.backbone.features(
            index,
            &human,
            cache_dir.map(|d| (d, identity.as_str())),
            |batch, batches| progress(Progress::Features { batch, batches }),
        )?;
        let r = self
            .frames
            .features(index, &robot, cache_dir, |batch, batches| {
                progress(Progress::Features { batch, batches })
            })?;
        Ok(Branches { human: h, robot: r })
    }
}

/// A value per branch.
#[derive(Clone, Debug)]
pub struct Branches<T> {
    pub human: T,
    pub robot: T,
}

/// The pairs' human and robot samples, each concatenated in pair order.
fn concat(pairs: &[AlignedPair]) -> (Vec<Sample>, Vec<Sample>) {
    let human = pairs.iter().flat_map(|p| p.human.iter().copied()).collect();
    let robot = pairs.iter().flat_map(|p| p.robot.iter().copied()).collect();
    (human, robot)
}

/// Start positions of each pair's frames in the concatenation, per branch.
fn offsets(pairs: &[AlignedPair]) -> (Vec<usize>, Vec<usize>) {
    let (mut h, mut r, mut oh, mut or) = (Vec::new(), Vec::new(), 0, 0);
    for p in pairs {
        h.push(oh);
        r.push(or);
        oh += p.human.len();
        or += p.robot.len();
    }
    (h, r)
}

/// Per-frame class probabilities of both branches.
type Probabilities = Branches<Vec<[f32; Phase::COUNT]>>;

/// Probabilities of both heads on the pairs (whole episodes, no dropout).
fn predict(
    model: &JointModel,
    features: &Branches<Vec<f32>>,
    pairs: &[AlignedPair],
    batch_size: usize,
) -> Result<Branches<Vec<[f32; Phase::COUNT]>>, TrainError> {
    let (human, robot) = concat(pairs);
    Ok(Branches {
        human: predict_sequence(&model.human_head, &features.human, &human, batch_size)?,
        robot: predict_sequence(&model.robot_head, &features.robot, &robot, batch_size)?,
    })
}

/// DTW timelines of every pair from the branches' current predictions.
fn dtw_timelines(
    pairs: &mut [AlignedPair],
    probs: &Branches<Vec<[f32; Phase::COUNT]>>,
) -> Result<(), TrainError> {
    let (oh, or) = offsets(pairs);
    for (k, p) in pairs.iter_mut().enumerate() {
        let h = &probs.human[oh[k]..oh[k] + p.human.len()];
        let r = &probs.robot[or[k]..or[k] + p.robot.len()];
        p.timeline = align::dtw_probabilities(h, r)
            .map_err(|e| TrainError::Config(format!("pair {}: {e}", p.key)))?;
    }
    Ok(())
}

/// Alignment scores of the pairs' timelines under `probs`.
fn pair_scores(pairs: &[AlignedPair], probs: &Branches<Vec<[f32; Phase::COUNT]>>) -> Scores {
    let (oh, or) = offsets(pairs);
    let all: Vec<Scores> = pairs
        .iter()
        .enumerate()
        .map(|(k, p)| {
            Scores::new(
                &probs.human[oh[k]..oh[k] + p.human.len()],
                &probs.robot[or[k]..or[k] + p.robot.len()],
                &p.timeline,
            )
        })
        .collect();
    Scores::merge(&all)
}

/// A joint training request.
pub struct JointRequest {
    pub data: Vec<PathBuf>,
    pub out: PathBuf,
    pub config: JointConfig,
    pub resume: bool,
    pub cache_dir: Option<PathBuf>,
}

/// The index of a joint run: both embodiments, the frames run's camera unless the config names
/// one.
fn joint_index(
    data: &[PathBuf],
    config: &JointConfig,
    frames: &FrameModel,
) -> Result<SampleIndex, TrainError> {
    let options = IndexOptions {
        camera: config
            .data
            .camera
            .clone()
            .or_else(|| frames.robot.data.camera.clone()),
        embodiments: Vec::new(),
        mix: config.data.mix.clone(),
    };
    Ok(SampleIndex::build(data, &options)?)
}

/// Refuses a joint split whose test pairs a source run (frames run, init runs) trained or
/// validated on: their models would have seen the joint run's test episodes. A source run's
/// episodes of another dataset (a manifest none of the joint data's roots has) cannot be
/// among them and are not looked up.
fn check_no_leak(
    index: &SampleIndex,
    split: &Split,
    source: &Path,
    what: &str,
) -> Result<(), TrainError> {
    let theirs: Split = run::read_json(source, run::SPLIT_FILE)?;
    let mut seen = std::collections::BTreeSet::new();
    for part in [SplitName::Train, SplitName::Val] {
        for e in theirs.episodes_in_shared_roots(index, part).map_err(|e| {
            run_error(
                source,
                format!("{what}: its split does not match the joint data ({e})"),
            )
        })? {
            seen.insert(index.episodes[e as usize].pair_key());
        }
    }
    for e in split.episodes_in(index, SplitName::Test)? {
        let episode = &index.episodes[e as usize];
        if seen.contains(&episode.pair_key()) {
            return Err(run_error(
                source,
                format!(
                    "{what} trained or validated on {}, a test episode of this joint split; use \
                     its split seed and fractions ([split]) so the test pairs stay unseen",
                    episode.name
                ),
            ));
        }
    }
    Ok(())
}

/// Refuses a frames or init run that trained or validated on one of this run's test pairs.
fn check_sources(
    index: &SampleIndex,
    split: &Split,
    config: &JointConfig,
) -> Result<(), TrainError> {
    let frames_run = config.robot.frames_run.clone().expect("resolved by build");
    let mut sources = vec![(frames_run, "the robot frames run")];
    if let Some(r) = &config.init_human {
        sources.push((r.clone(), "init_human"));
    }
    if let Some(r) = &config.init_robot {
        sources.push((r.clone(), "init_robot"));
    }
    for (source, what) in &sources {
        check_no_leak(index, split, source, what)?;
    }
    Ok(())
}

/// The train and val parts' aligned pairs; an error naming what to generate when either has none.
fn train_and_val_pairs(
    index: &SampleIndex,
    split: &Split,
    config: &JointConfig,
) -> Result<(Vec<AlignedPair>, Vec<AlignedPair>), TrainError> {
    let train_pairs = aligned_pairs(index, split, SplitName::Train, config.alignment)?;
    let val_pairs = aligned_pairs(index, split, SplitName::Val, config.alignment)?;
    if train_pairs.is_empty() || val_pairs.is_empty() {
        return Err(TrainError::Config(format!(
            "joint training needs human/robot twin pairs in the train and val splits (found {} \
             and {}); generate both embodiments into one folder (`alignsim generate \
             --embodiment both`)",
            train_pairs.len(),
            val_pairs.len()
        )));
    }
    Ok((train_pairs, val_pairs))
}

/// `--mix`: the source kind of every train pair (its robot episode's) and the kinds' weights.
fn pair_mix(
    index: &SampleIndex,
    train_pairs: &[AlignedPair],
    config: &JointConfig,
) -> Option<(Vec<usize>, Vec<f64>)> {
    (!config.data.mix.is_empty()).then(|| {
        let kinds = train_pairs
            .iter()
            .map(|p| {
                crate::data::source::kind_index(
                    index.episodes[p.robot_episode as usize].source_kind,
                )
            })
            .collect();
        (kinds, config.data.mix.kind_weights())
    })
}

/// The class weights of both branches (from the train pairs' labels) and the run's record.
fn new_record(
    config: &JointConfig,
    model: &JointModel,
    train_pairs: &[AlignedPair],
    val_pairs: &[AlignedPair],
) -> (Branches<Vec<f64>>, JointRecord) {
    let (train_h, train_r) = concat(train_pairs);
    let counts_h = SampleIndex::class_counts(&train_h);
    let counts_r = SampleIndex::class_counts(&train_r);
    let weights = Branches {
        human: human_class_weights(&counts_h),
        robot: inverse_frequency_weights(&counts_r),
    };
    let record = JointRecord {
        config: config.clone(),
        human_head: model.human_head.config.clone(),
        robot_head: model.robot_head.config.clone(),
        human_backbone_sha256: model.backbone.weights_sha256.clone(),
        robot_frames_sha256: model.frames.model_sha256.clone(),
        human_class_weights: weights.human.clone(),
        robot_class_weights: weights.robot.clone(),
        human_class_counts: counts_h.to_vec(),
        robot_class_counts: counts_r.to_vec(),
        train_pairs: train_pairs.len(),
        val_pairs: val_pairs.len(),
        assembled: false,
    };
    (weights, record)
}

/// A new joint run's `config.json` record.
fn joint_run_config(record: JointRecord, index: &SampleIndex, model: &JointModel) -> RunConfig {
    RunConfig {
        joint: Some(record),
        ..RunConfig::new(
            Branch::Joint,
            index.roots.clone(),
            Vec::new(),
            &[],
            model.params.count(),
        )
    }
}

/// The independent baseline as a joint run: the heads of `config.init_human` (a human run) and
/// `config.init_robot` (a robot sequence run), each trained and selected on its own validation
/// split, written side by side into `request.out` without a joint epoch (lambda 0), so `eval`
/// scores both branches and their alignment on the same pairs as a trained joint run. The
/// init runs must not have seen the split's test pairs. An existing assembled run is returned
/// as it is; the state file comes last, so an interrupted assembly starts again.
pub fn assemble_independent(
    request: &JointRequest,
    progress: &mut dyn FnMut(Progress),
) -> Result<RunState, TrainError> {
    let out = &request.out;
    if let Some((rc, _, state)) = epochs::open(out, request.resume, Branch::Joint)? {
        if !joint_record(out, &rc)?.assembled {
            return Err(run_error(
                out,
                "is a trained joint run, not an independent baseline assembled from two \
                 single-branch runs; choose another --out",
            ));
        }
        return Ok(state);
    }
    let mut config = request.config.clone();
    if config.init_human.is_none() || config.init_robot.is_none() {
        return Err(TrainError::Config(
            "the independent baseline needs both single-branch runs: init_human (a human run) \
             and init_robot (a robot sequence run)"
                .into(),
        ));
    }
    config.lambda = 0.0;
    config.validate()?;
    let device = config.train.device.device()?;
    let model = JointModel::build(&mut config, true, &device)?;
    let index = joint_index(&request.data, &config, &model.frames)?;
    let split = Split::new(&index, &config.split)?;
    check_sources(&index, &split, &config)?;
    let (train_pairs, val_pairs) = train_and_val_pairs(&index, &split, &config)?;
    let (_, mut record) = new_record(&config, &model, &train_pairs, &val_pairs);
    record.assembled = true;
    let rc = joint_run_config(record, &index, &model);
    let mut state = epochs::create(out, &split, &rc, config.train.optimizer.lr)?;
    model.params.save(&out.join(run::MODEL_FILE))?;
    run::write_metrics(out, &[])?;
    state.finished = true;
    // No epoch was scored: the largest finite loss stands for none (JSON has no infinity).
    state.best_val_loss = f64::MAX;
    state.plateau_best = f64::MAX;
    state.stop_reason = Some(format!(
        "assembled from the single-branch runs {} and {} (no joint epoch)",
        config
            .init_human
            .as_deref()
            .unwrap_or(Path::new(""))
            .display(),
        config
            .init_robot
            .as_deref()
            .unwrap_or(Path::new(""))
            .display(),
    ));
    run::write_json(out, run::STATE_FILE, &state)?;
    progress(Progress::Info(format!(
        "independent baseline: {} train / {} val pairs, the heads of the two single-branch runs \
         in {}",
        train_pairs.len(),
        val_pairs.len(),
        out.display()
    )));
    Ok(state)
}

/// Trains (or resumes) a joint run; returns its final state.
pub fn train_joint(
    request: &JointRequest,
    progress: &mut dyn FnMut(Progress),
) -> Result<RunState, TrainError> {
    let out = &request.out;
    let existing = epochs::open(out, request.resume, Branch::Joint)?;
    if let Some((rc, _, state)) = &existing
        && joint_record(out, rc)?.assembled
    {
        // An independent baseline has no joint epochs to continue.
        return Ok(state.clone());
    }
    let mut config = match &existing {
        Some((rc, _, _)) => {
            let mut c = joint_record(out, rc)?.config.clone();
            c.train.epochs = request.config.train.epochs.max(c.train.epochs);
            c
        }
        None => request.config.clone(),
    };
    config.validate()?;
    let device = config.train.device.device()?;
    let model = JointModel::build(&mut config, existing.is_none(), &device)?;
    let index = joint_index(&request.data, &config, &model.frames)?;
    if let Some((rc, _, _)) = &existing {
        epochs::check_same_data(out, &index.roots, &rc.data, "this run")?;
        let record = joint_record(out, rc)?;
        if record.human_backbone_sha256 != model.backbone.weights_sha256
            || record.robot_frames_sha256 != model.frames.model_sha256
        {
            return Err(run_error(
                out,
                "its frozen human backbone or robot frames model changed since it started",
            ));
        }
    }
    let split = match &existing {
        Some((_, split, _)) => split.clone(),
        None => Split::new(&index, &config.split)?,
    };
    check_sources(&index, &split, &config)?;
    let (mut train_pairs, mut val_pairs) = train_and_val_pairs(&index, &split, &config)?;
    let (train_h, train_r) = concat(&train_pairs);
    let (weights, record) = new_record(&config, &model, &train_pairs, &val_pairs);
    let mut adam = Adam::new(&model.params, config.train.optimizer.clone())?;
    let (run_config, mut state) = epochs::resume_or_create(
        out,
        existing.map(|(rc, _, s)| (rc, s)),
        &model.params,
        &mut adam,
        &split,
        config.train.optimizer.lr,
        || joint_run_config(record, &index, &model),
        progress,
    )?;
    if epochs::already_done(&mut state, &config.train) {
        return Ok(state);
    }
    progress(Progress::Info(format!(
        "{} train pairs, {} val pairs ({:?} alignment, lambda {}{}); {} parameters: heads over \
         frozen {} features and the Perceiver features of {}",
        train_pairs.len(),
        val_pairs.len(),
        config.alignment,
        config.lambda,
        objective_note(&config),
        run_config.parameters,
        model.backbone.kind.name(),
        model
            .frames
            .run_config
            .data
            .first()
            .map_or_else(String::new, |r| r.path.display().to_string())
    )));
    let cache = request.cache_dir.as_deref();
    let train_features = model.features(&index, &train_pairs, cache, progress)?;
    let val_features = model.features(&index, &val_pairs, cache, progress)?;
    // A fresh head with `standardize` fits its input statistics on the train pairs' frames
    // (an init run's head keeps its own; a resumed run, its checkpoint's).
    for (fresh, head, rows, samples) in [
        (
            config.init_human.is_none(),
            &model.human_head,
            &train_features.human,
            &train_h,
        ),
        (
            config.init_robot.is_none(),
            &model.robot_head,
            &train_features.robot,
            &train_r,
        ),
    ] {
        if fresh {
            fit_input_norm(head, &state, rows, (0, head.config.input), samples)?;
        }
    }
    let mix = pair_mix(&index, &train_pairs, &config);
    let device = model.params.device().clone();
    let (off_h, off_r) = offsets(&train_pairs);
    let mut step = JointStep {
        model: &model,
        config: &config,
        weights: &weights,
        w_h: weights_tensor(&weights.human, &device)?,
        w_r: weights_tensor(&weights.robot, &device)?,
        train_h,
        train_r,
        off_h,
        off_r,
        train_pairs: &mut train_pairs,
        train_features: &train_features,
        val_pairs: &mut val_pairs,
        val_features: &val_features,
        mix,
        rng: ChaCha8Rng::seed_from_u64(0),
        epoch: 0,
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

/// Both heads' step: CE_h + CE_r - lambda S_soft on the pairs' common timelines.
struct JointStep<'a> {
    model: &'a JointModel,
    config: &'a JointConfig,
    weights: &'a Branches<Vec<f64>>,
    w_h: Tensor,
    w_r: Tensor,
    /// The train pairs' samples end to end, and each pair's offset into them, per branch.
    train_h: Vec<Sample>,
    train_r: Vec<Sample>,
    off_h: Vec<usize>,
    off_r: Vec<usize>,
    train_pairs: &'a mut [AlignedPair],
    train_features: &'a Branches<Vec<f32>>,
    val_pairs: &'a mut [AlignedPair],
    val_features: &'a Branches<Vec<f32>>,
    /// `--mix`: the source kind of every train pair (its robot episode's) and kind weights.
    mix: Option<(Vec<usize>, Vec<f64>)>,
    /// The epoch's random stream: its order, then both heads' dropout masks.
    rng: ChaCha8Rng,
    /// The epoch being trained (from 1, as `fit` counts), for the lambda warm-up.
    epoch: usize,
}

impl JointStep<'_> {
    /// The alignment weight of the current epoch: lambda, ramped up over
    /// `lambda_warmup_epochs`.
    fn lambda(&self) -> f64 {
        lambda_at(self.config, self.epoch)
    }
}

/// The alignment term's settings beyond lambda, for the log: `", S at T 2, warm-up 5 epochs"`.
fn objective_note(config: &JointConfig) -> String {
    let mut note = String::new();
    if config.alignment_temperature != 1.0 {
        note.push_str(&format!(", S at T {}", config.alignment_temperature));
    }
    if config.lambda_warmup_epochs > 0 {
        note.push_str(&format!(", warm-up {} epochs", config.lambda_warmup_epochs));
    }
    note
}

/// Lambda in epoch `epoch` (counted from 1, as `fit` counts): lambda k / N in epoch k of the
/// first N = `lambda_warmup_epochs`, then lambda.
fn lambda_at(config: &JointConfig, epoch: usize) -> f64 {
    let n = config.lambda_warmup_epochs;
    if epoch >= n {
        config.lambda
    } else {
        config.lambda * epoch as f64 / n as f64
    }
}

/// One branch's padded batch and its flat logits (batch * steps, classes).
struct BranchStep {
    logits: Tensor,
    batch: SequenceBatch,
}

fn branch_step(
    head: &SequenceHead,
    features: &[f32],
    samples: &[Sample],
    sequences: &[Vec<usize>],
    rng: &mut ChaCha8Rng,
) -> Result<BranchStep, TrainError> {
    let device = head.params.device().clone();
    let dim = head.config.input;
    let refs: Vec<&[usize]> = sequences.iter().map(Vec::as_slice).collect();
    let batch = SequenceBatch::new(features, dim, samples, &refs);
    let x = Tensor::from_vec(
        batch.features.clone(),
        (batch.batch, batch.steps, dim),
        &device,
    )
    .map_err(ModelError::from)?;
    let mask = Tensor::from_vec(batch.mask.clone(), (batch.batch, batch.steps), &device)
        .map_err(ModelError::from)?;
    let logits = head
        .forward(&x, &mask, Some(rng))?
        .reshape((batch.batch * batch.steps, head.config.classes))?;
    Ok(BranchStep { logits, batch })
}

impl Step for JointStep<'_> {
    fn order(&mut self, epoch: usize) -> Result<Vec<usize>, TrainError> {
        let t = &self.config.train;
        self.epoch = epoch;
        if self.config.alignment == AlignmentMethod::Dtw {
            let probs = predict(
                self.model,
                self.train_features,
                self.train_pairs,
                t.batch_size,
            )?;
            dtw_timelines(self.train_pairs, &probs)?;
        }
        self.rng = ChaCha8Rng::seed_from_u64(crate::vocab::seed::derive(
            t.seed,
            0x701_0000 + epoch as u64,
        ));
        let pairs = self.train_pairs.len();
        Ok(match &self.mix {
            Some((kinds, weights)) => {
                crate::data::sampler::mixed_order(kinds, weights, pairs, &mut self.rng)
            }
            None => {
                let mut order: Vec<usize> = (0..pairs).collect();
                order.shuffle(&mut self.rng);
                order
            }
        })
    }

    fn loss(&mut self, chunk: &[usize]) -> Result<StepLoss, TrainError> {
        let pairs = &*self.train_pairs;
        let seqs_h: Vec<Vec<usize>> = chunk
            .iter()
            .map(|&p| (self.off_h[p]..self.off_h[p] + pairs[p].human.len()).collect())
            .collect();
        let seqs_r: Vec<Vec<usize>> = chunk
            .iter()
            .map(|&p| (self.off_r[p]..self.off_r[p] + pairs[p].robot.len()).collect())
            .collect();
        let model = self.model;
        let h = branch_step(
            &model.human_head,
            &self.train_features.human,
            &self.train_h,
            &seqs_h,
            &mut self.rng,
        )?;
        let r = branch_step(
            &model.robot_head,
            &self.train_features.robot,
            &self.train_r,
            &seqs_r,
            &mut self.rng,
        )?;
        let (ce_h, ok_h, n_h) = real_row_loss(&h.logits, &h.batch, &self.w_h)?;
        let (ce_r, ok_r, n_r) = real_row_loss(&r.logits, &r.batch, &self.w_r)?;
        let timeline: Vec<(usize, usize)> = chunk
            .iter()
            .enumerate()
            .flat_map(|(k, &p)| {
                let (sh, sr) = (h.batch.steps, r.batch.steps);
                pairs[p]
                    .timeline
                    .iter()
                    .map(move |&(i, j)| (k * sh + i, k * sr + j))
            })
            .collect();
        let t = self.config.alignment_temperature;
        let soft = if t == 1.0 {
            soft_alignment(&h.logits, &r.logits, &timeline)?
        } else {
            soft_alignment(&(&h.logits / t)?, &(&r.logits / t)?, &timeline)?
        };
        let loss = ((&ce_h + &ce_r)? - (&soft * self.lambda())?)?;
        Ok(StepLoss {
            loss,
            branches: vec![(ok_h, n_h), (ok_r, n_r)],
        })
    }

    fn validate(&mut self, _progress: &mut dyn FnMut(Progress)) -> Result<ValSummary, TrainError> {
        let (val, probs) = evaluate_pairs(
            self.model,
            self.val_features,
            self.val_pairs,
            self.config,
            self.weights,
        )?;
        let t = self.config.alignment_temperature;
        let soft = if t == 1.0 {
            val.scores.alignment_soft
        } else {
            let temper = |p: &[[f32; Phase::COUNT]]| -> Vec<[f32; Phase::COUNT]> {
                p.iter().map(|q| align::temper(q, t)).collect()
            };
            let tempered = Branches {
                human: temper(&probs.human),
                robot: temper(&probs.robot),
            };
            pair_scores(self.val_pairs, &tempered).alignment_soft
        };
        Ok(ValSummary {
            loss: val.human.loss + val.robot.loss - self.config.lambda * soft,
            accuracy: 0.5 * (val.human.frame_accuracy + val.robot.frame_accuracy),
            macro_accuracy: 0.5 * (val.human.macro_accuracy + val.robot.macro_accuracy),
            frames: val.human.frames + val.robot.frames,
            alignment: Some(val.scores),
            finite: val.human.is_finite() && val.robot.is_finite(),
        })
    }
}

fn traces(
    index: &SampleIndex,
    pairs: &[AlignedPair],
    probs: &Branches<Vec<[f32; Phase::COUNT]>>,
) -> Vec<PairTrace> {
    let (oh, or) = offsets(pairs);
    let labels = |s: &[Sample]| s.iter().map(|x| x.label).collect::<Vec<Phase>>();
    let frames = |s: &[Sample]| s.iter().map(|x| x.frame as usize).collect::<Vec<usize>>();
    let dir = |s: &[Sample]| {
        s.first()
            .map(|x| index.episodes[x.episode as usize].episode.dir.clone())
            .unwrap_or_default()
    };
    pairs
        .iter()
        .enumerate()
        .map(|(k, p)| PairTrace {
            key: p.key.clone(),
            root: index.episodes[p.human_episode as usize].root,
            human_episode: dir(&p.human),
            robot_episode: dir(&p.robot),
            human_frames: frames(&p.human),
            robot_frames: frames(&p.robot),
            human_labels: labels(&p.human),
            robot_labels: labels(&p.robot),
            human_probs: probs.human[oh[k]..oh[k] + p.human.len()].to_vec(),
            robot_probs: probs.robot[or[k]..or[k] + p.robot.len()].to_vec(),
            timeline: p.timeline.clone(),
        })
        .collect()
}

fn evaluate_pairs(
    model: &JointModel,
    features: &Branches<Vec<f32>>,
    pairs: &mut [AlignedPair],
    config: &JointConfig,
    weights: &Branches<Vec<f64>>,
) -> Result<(JointEvaluation, Probabilities), TrainError> {
    let probs = predict(model, features, pairs, config.train.batch_size)?;
    if config.alignment == AlignmentMethod::Dtw {
        dtw_timelines(pairs, &probs)?;
    }
    let dtw_error = if config.alignment == AlignmentMethod::Dtw {
        None
    } else {
        let mut estimated = pairs.to_vec();
        dtw_timelines(&mut estimated, &probs)?;
        let (mut sum, mut steps, mut worst) = (0.0, 0usize, 0usize);
        for (reference, estimate) in pairs.iter().zip(&estimated) {
            let (mean, w) = align::timeline_error(&reference.timeline, &estimate.timeline);
            sum += mean * reference.timeline.len() as f64;
            steps += reference.timeline.len();
            worst = worst.max(w);
        }
        let mean = sum / steps.max(1) as f64;
        let length = pairs.iter().map(|p| p.robot.len()).sum::<usize>() as f64 / pairs.len() as f64;
        Some(DtwError {
            mean_robot_frames: mean,
            worst_robot_frames: worst,
            mean_fraction_of_length: mean / length.max(1.0),
        })
    };
    let (human, robot) = concat(pairs);
    let labels = |s: &[Sample]| s.iter().map(|x| x.label).collect::<Vec<Phase>>();
    let (human_labels, robot_labels) = (labels(&human), labels(&robot));
    let evaluation = JointEvaluation {
        pairs: pairs.len(),
        alignment: config.alignment,
        scores: pair_scores(pairs, &probs),
        dtw_error,
        human: Evaluation::new(&human_labels, &probs.human, &weights.human),
        robot: Evaluation::new(&robot_labels, &probs.robot, &weights.robot),
        human_segments: segment_metrics(&human, &argmax_phases(&probs.human), 1),
        robot_segments: segment_metrics(&robot, &argmax_phases(&probs.robot), 1),
        baselines: Baselines {
            prior: baseline(pairs, prior_probabilities, &human_labels, &robot_labels),
            labels: baseline(pairs, label_probabilities, &human_labels, &robot_labels),
        },
    };
    Ok((evaluation, probs))
}

/// What heads predicting `predict(labels)` score on `pairs` (the labels of their concatenated
/// human and robot samples).
fn baseline(
    pairs: &[AlignedPair],
    predict: fn(&[Phase]) -> Vec<[f32; Phase::COUNT]>,
    human_labels: &[Phase],
    robot_labels: &[Phase],
) -> Baseline {
    let probs = Branches {
        human: predict(human_labels),
        robot: predict(robot_labels),
    };
    let unit = [1.0; Phase::COUNT];
    let h = Evaluation::new(human_labels, &probs.human, &unit);
    let r = Evaluation::new(robot_labels, &probs.robot, &unit);
    Baseline {
        scores: pair_scores(pairs, &probs),
        human_frame_accuracy: h.frame_accuracy,
        human_macro_accuracy: h.macro_accuracy,
        robot_frame_accuracy: r.frame_accuracy,
        robot_macro_accuracy: r.macro_accuracy,
    }
}

fn joint_record<'a>(run_dir: &Path, rc: &'a RunConfig) -> Result<&'a JointRecord, TrainError> {
    rc.joint
        .as_ref()
        .ok_or_else(|| run_error(run_dir, format!("is a {} run, not a joint run", rc.branch)))
}

/// A joint run's evaluation on the pairs of its `split` of `data` (`None`: every pair of
/// `data`, for data the run never saw), with the per-pair traces.
pub fn evaluate_joint(
    run_dir: &Path,
    data: &[PathBuf],
    split: Option<SplitName>,
    cache_dir: Option<&Path>,
    progress: &mut dyn FnMut(Progress),
) -> Result<JointResult, TrainError> {
    evaluate_joint_where(run_dir, data, split, cache_dir, &|_| true, progress)
}

/// [`evaluate_joint`] on the pairs whose robot episode folder is named `robot_episode` only
/// (what `alignsim view --run` shows).
pub fn evaluate_joint_pair(
    run_dir: &Path,
    data: &[PathBuf],
    robot_episode: &str,
    cache_dir: Option<&Path>,
    progress: &mut dyn FnMut(Progress),
) -> Result<JointResult, TrainError> {
    let keep = |dir: &Path| dir.file_name().is_some_and(|n| n == robot_episode);
    evaluate_joint_where(run_dir, data, None, cache_dir, &keep, progress)
}

fn evaluate_joint_where(
    run_dir: &Path,
    data: &[PathBuf],
    split: Option<SplitName>,
    cache_dir: Option<&Path>,
    keep_robot_episode: &dyn Fn(&Path) -> bool,
    progress: &mut dyn FnMut(Progress),
) -> Result<JointResult, TrainError> {
    let rc: RunConfig = run::read_json(run_dir, run::CONFIG_FILE)?;
    let record = joint_record(run_dir, &rc)?;
    let mut config = record.config.clone();
    let device = config.train.device.device()?;
    let model = JointModel::build(&mut config, false, &device)?;
    if record.human_backbone_sha256 != model.backbone.weights_sha256
        || record.robot_frames_sha256 != model.frames.model_sha256
    {
        return Err(run_error(
            run_dir,
            "its frozen human backbone or robot frames model changed since it was trained",
        ));
    }
    model.params.load_file(&epochs::best_model(run_dir)?)?;
    let index = joint_index(data, &config, &model.frames)?;
    let split_file = match split {
        Some(_) => run::read_json(run_dir, run::SPLIT_FILE)?,
        // Every episode in one part: a split with all of them in test.
        None => Split {
            config: config.split.clone(),
            roots: index.roots.clone(),
            train: Vec::new(),
            val: Vec::new(),
            test: index.episodes.iter().map(|e| e.id()).collect(),
        },
    };
    let mut pairs = aligned_pairs(
        &index,
        &split_file,
        split.unwrap_or(SplitName::Test),
        config.alignment,
    )?;
    pairs.retain(|p| {
        p.robot
            .first()
            .is_some_and(|s| keep_robot_episode(&index.episodes[s.episode as usize].episode.dir))
    });
    if pairs.is_empty() {
        return Err(run_error(
            run_dir,
            "the chosen episodes hold no human/robot pairs",
        ));
    }
    let features = model.features(&index, &pairs, cache_dir, progress)?;
    let weights = Branches {
        human: record.human_class_weights.clone(),
        robot: record.robot_class_weights.clone(),
    };
    let (evaluation, probs) = evaluate_pairs(&model, &features, &mut pairs, &config, &weights)?;
    Ok(JointResult {
        evaluation,
        traces: traces(&index, &pairs, &probs),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lambda_ramps_up_over_the_warm_up_epochs_then_stays() {
        let mut config = JointConfig {
            lambda: 2.0,
            ..JointConfig::default()
        };
        assert_eq!(lambda_at(&config, 1), 2.0);
        config.lambda_warmup_epochs = 4;
        // Epochs as `fit` numbers them, from 1.
        let ramp: Vec<f64> = (1..=6).map(|e| lambda_at(&config, e)).collect();
        assert_eq!(ramp, [0.5, 1.0, 1.5, 2.0, 2.0, 2.0]);
    }

    #[test]
    fn a_temperature_that_is_not_positive_is_refused_by_name() {
        for t in [0.0, -1.0, f64::NAN] {
            let config = JointConfig {
                alignment_temperature: t,
                ..JointConfig::default()
            };
            let e = config.validate().unwrap_err().to_string();
            assert!(
                e.contains("alignment_temperature") && e.contains("> 0"),
                "{e}"
            );
        }
    }
}
