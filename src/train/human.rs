//! Training the human branch: a frozen image backbone's per-frame features (computed once,
//! optionally through the shared feature cache) into the LSTM sequence head, with the paper's
//! class weights total / (8 count), Adam lr 1e-4 / weight decay 1e-3, 16 sequences per step
//! and early stopping that keeps the best checkpoint. Same run layout, split rule, resume and
//! NaN guard as the robot branch.

use std::path::{Path, PathBuf};

use candle_core::Device;

use super::TrainError;
use super::epochs::{self, run_error};
use super::epochs::{Progress, SplitSamples};
use super::sequence::{FixedRows, FrameInputs, SequenceFit, fit_head, mix_of};
use crate::data::images::ImageStore;
use crate::data::index::IndexOptions;
use crate::data::{Sample, SampleIndex, Split, SplitName};
use crate::formats::episode::manifest::sha256_hex;
use crate::infer::backbone::MOTION_BATCH;
use crate::infer::{ImageBackbone, motion_features};
use crate::run::config::{BackboneConfig, HumanConfig};
use crate::run::{Branch, RunConfig, RunState, SequenceRun};

use crate::model::params::Params;
use crate::model::{Adam, InputNorm, SequenceHead};
use crate::scene::Embodiment;
use crate::vocab::phase::Phase;

/// A human-branch training request.
pub struct HumanRequest {
    pub data: Vec<PathBuf>,
    pub out: PathBuf,
    pub config: HumanConfig,
    pub resume: bool,
    /// Folder of the feature cache shared by runs (`None`: compute features every time).
    pub cache_dir: Option<PathBuf>,
}

/// The human branch's class weights: total / (classes x count); absent classes weigh 0.
pub fn human_class_weights(counts: &[usize]) -> Vec<f64> {
    let total: usize = counts.iter().sum();
    counts
        .iter()
        .map(|&c| {
            if c > 0 {
                total as f64 / (counts.len() * c) as f64
            } else {
                0.0
            }
        })
        .collect()
}

/// The index of human episodes of the run's data.
pub fn human_index(data: &[PathBuf], options: &IndexOptions) -> Result<SampleIndex, TrainError> {
    let options = IndexOptions {
        embodiments: vec![Embodiment::Human],
        ..options.clone()
    };
    Ok(SampleIndex::build(data, &options)?)
}

/// The `backbone.*` fields where `given` differs from `trained`, as
/// `backbone.FIELD = GIVEN (the run has TRAINED)`, `;`-separated. Fields left at their
/// defaults read as the default's value (`false`, `"average"`, the kind's input side).
fn backbone_differences(trained: &BackboneConfig, given: &BackboneConfig) -> String {
    let fields = |c: &BackboneConfig| {
        let mut map = match serde_json::to_value(c.resolved()) {
            Ok(serde_json::Value::Object(map)) => map,
            _ => serde_json::Map::new(),
        };
        // Serialisation skips these at their defaults; name the value they stand for.
        let default = BackboneConfig::default();
        map.entry("extra_cameras")
            .or_insert_with(|| serde_json::json!(default.extra_cameras));
        map.entry("pool")
            .or_insert_with(|| serde_json::json!(default.pool));
        map.entry("precise_bn")
            .or_insert_with(|| serde_json::json!(default.precise_bn));
        map.entry("motion_grid")
            .or_insert_with(|| serde_json::json!(default.motion_grid));
        map
    };
    let (trained, given) = (fields(trained), fields(given));
    let mut names: Vec<&String> = trained.keys().chain(given.keys()).collect();
    names.sort();
    names.dedup();
    let show = |v: Option<&serde_json::Value>| v.map_or("unset".to_string(), |v| v.to_string());
    names
        .into_iter()
        .filter(|name| trained.get(*name) != given.get(*name))
        .map(|name| {
            format!(
                "backbone.{name} = {} (the run has {})",
                show(given.get(name)),
                show(trained.get(name))
            )
        })
        .collect::<Vec<_>>()
        .join("; ")
}

/// A resumed run's configuration: the recorded one with the requested epochs; other backbone
/// settings than it was trained with are an error (a resumed run keeps its backbone).
fn resumed_config(request: &HumanRequest, rc: &RunConfig) -> Result<HumanConfig, TrainError> {
    let mut c = rc.human_config(&request.out)?.clone();
    if request.config.backbone.resolved() != c.backbone.resolved()
        && request.config.backbone != HumanConfig::default().backbone
    {
        return Err(run_error(
            &request.out,
            format!(
                "was trained with other backbone settings; a resumed run keeps its \
                 backbone (repeat them or leave them out): {}",
                backbone_differences(&c.backbone, &request.config.backbone)
            ),
        ));
    }
    c.train.epochs = request.config.train.epochs.max(c.train.epochs);
    Ok(c)
}

/// A resumed frozen-backbone run must read the weights it started with.
fn check_frozen_weights(
    out: &Path,
    rc: &RunConfig,
    backbone: &ImageBackbone,
) -> Result<(), TrainError> {
    let recorded = rc.sequence.as_ref().map(|s| s.frozen_sha256.as_str());
    if recorded != Some(backbone.weights_sha256.as_str()) {
        return Err(run_error(
            out,
            format!(
                "backbone weights {} differ from those this run started with",
                backbone.describe()
            ),
        ));
    }
    Ok(())
}

/// An end-to-end run's motion features of the train and val samples (`None` without
/// `motion_grid`). They do not train: computed once (through the cache), joined after the
/// backbone's output at every step.
fn fixed_motion(
    index: &SampleIndex,
    backbone: &ImageBackbone,
    cache_dir: Option<&Path>,
    parts: [&[Sample]; 2],
    on_batch: &mut dyn FnMut(usize, usize),
) -> Result<Option<[Vec<f32>; 2]>, TrainError> {
    let Some(grid) = backbone.motion_grid else {
        return Ok(None);
    };
    let cache = cache_dir.and_then(|d| backbone.motion_cache(d));
    let mut rows = |samples: &[Sample]| {
        motion_features(
            index,
            samples,
            grid,
            MOTION_BATCH,
            cache.as_ref(),
            &mut *on_batch,
        )
    };
    Ok(Some([rows(parts[0])?, rows(parts[1])?]))
}

/// The run's first line: (frames, episodes) of the train and val parts, parameters and what
/// trains.
fn start_line(
    [(train, train_episodes), (val, val_episodes)]: [(usize, usize); 2],
    parameters: usize,
    backbone: &ImageBackbone,
    config: &HumanConfig,
) -> Progress {
    let views = config.backbone.augment.views;
    let augmented = if views == 0 {
        String::new()
    } else {
        format!(", and {views} augmented views of each train episode")
    };
    Progress::Info(format!(
        "{train} train frames ({train_episodes} episodes), {val} val frames ({val_episodes} \
         episodes); {parameters} parameters: {}{augmented}",
        backbone.what_trains()
    ))
}

/// The frozen features of the train then val samples (through the cache under `cache_dir`),
/// and the train samples' under each augmented view of `[backbone] augment` (none when it is
/// off): view k draws one augmentation per episode from the run's seed.
fn frozen_features(
    index: &SampleIndex,
    backbone: &ImageBackbone,
    config: &HumanConfig,
    [train, val]: [&[Sample]; 2],
    cache_dir: Option<&Path>,
    on_batch: &mut dyn FnMut(usize, usize),
) -> Result<(Vec<f32>, Vec<Vec<f32>>), TrainError> {
    let cache = cache_dir.map(|d| (d, backbone.weights_sha256.as_str()));
    let all = [train, val].concat();
    let features = backbone.features(index, &all, cache, &mut *on_batch)?;
    let augment = &config.backbone.augment;
    let augmented = (1..=augment.views)
        .map(|view| {
            let draws: Vec<_> = train
                .iter()
                .map(|s| {
                    let dir = &index.episodes[s.episode as usize].episode.dir;
                    let name = dir.file_name().unwrap_or(dir.as_os_str());
                    augment.draw(config.train.seed, &name.to_string_lossy(), view)
                })
                .collect();
            backbone.features_augmented(index, train, Some(&draws), cache, &mut *on_batch)
        })
        .collect::<Result<_, _>>()?;
    Ok((features, augmented))
}

/// With `[head] standardize`, fits the head's input statistics on the train rows (`dims` =
/// (leading features that pass as they are, standardised features after them)) when the run
/// starts; a resumed run keeps the statistics its checkpoint holds.
pub(super) fn fit_input_norm(
    head: &SequenceHead,
    state: &RunState,
    train_rows: &[f32],
    (pass, standardised): (usize, usize),
    train_samples: &[Sample],
) -> Result<(), TrainError> {
    if !head.config.standardize || state.epochs_done != 0 {
        return Ok(());
    }
    let episodes: Vec<u32> = train_samples.iter().map(|s| s.episode).collect();
    let fitted = InputNorm::fit(train_rows, standardised, &episodes)?;
    let norm = if pass == 0 {
        fitted
    } else {
        InputNorm::pass_then(pass, fitted)
    };
    head.set_input_norm(&norm)?;
    Ok(())
}

/// Trains (or resumes) a human run; returns its final state.
pub fn train_human(
    request: &HumanRequest,
    progress: &mut dyn FnMut(Progress),
) -> Result<RunState, TrainError> {
    let out = &request.out;
    let existing = epochs::open(out, request.resume, Branch::Human)?;
    let config = match &existing {
        Some((rc, _, _)) => resumed_config(request, rc)?,
        None => request.config.clone(),
    };
    config.validate()?;
    let device = config.train.device.device()?;
    let index = human_index(&request.data, &config.data)?;
    if let Some((rc, _, _)) = &existing {
        epochs::check_same_data(out, &index.roots, &rc.data, "this run")?;
    }
    let end_to_end = config.backbone.kind.end_to_end();
    let backbone = ImageBackbone::load(
        &config,
        crate::vocab::seed::derive(config.train.seed, 4),
        &device,
    )?;
    if let Some((rc, _, _)) = &existing
        && !end_to_end
    {
        check_frozen_weights(out, rc, &backbone)?;
    }
    let split = match &existing {
        Some((_, split, _)) => split.clone(),
        None => Split::new(&index, &config.split)?,
    };
    let SplitSamples {
        train_episodes,
        val_episodes,
        train: train_samples,
        val: val_samples,
        counts,
    } = SplitSamples::new(&index, &split, "human frames")?;
    let class_weights = human_class_weights(&counts);
    let head_config = config.head.head(backbone.dim());
    let head = SequenceHead::new(
        head_config.clone(),
        crate::vocab::seed::derive(config.train.seed, 3),
        &device,
    )?;
    // What trains: the head, or the head and the backbone (under `backbone.`).
    let params = trained_params(&backbone, &head)?;
    let mut adam = Adam::new(&params, config.train.optimizer.clone())?;
    let (run_config, mut state) = epochs::resume_or_create(
        out,
        existing.map(|(rc, _, s)| (rc, s)),
        &params,
        &mut adam,
        &split,
        config.train.optimizer.lr,
        || RunConfig {
            human: Some(config.clone()),
            sequence: Some(SequenceRun {
                head: head_config,
                frozen_sha256: if end_to_end {
                    String::new()
                } else {
                    backbone.weights_sha256.clone()
                },
            }),
            ..RunConfig::new(
                Branch::Human,
                index.roots.clone(),
                class_weights.clone(),
                &counts,
                params.count(),
            )
        },
        progress,
    )?;
    if epochs::already_done(&mut state, &config.train) {
        return Ok(state);
    }
    let sizes = [
        (train_samples.len(), train_episodes.len()),
        (val_samples.len(), val_episodes.len()),
    ];
    progress(start_line(sizes, run_config.parameters, &backbone, &config));
    let train_kinds = index.kinds_of(&train_samples);
    let mut on_batch = |batch, batches| progress(Progress::Features { batch, batches });
    let fit =
        |inputs, adam: &mut Adam, state: &mut RunState, progress: &mut dyn FnMut(Progress)| {
            fit_head(
                SequenceFit {
                    out,
                    head: &head,
                    adam,
                    train: &config.train,
                    window: config.head.window,
                    class_weights: &class_weights,
                    params: &params,
                    train_samples: &train_samples,
                    val_samples: &val_samples,
                    inputs,
                    mix: mix_of(&config.data, &train_kinds),
                },
                state,
                progress,
            )
        };
    if end_to_end {
        let side = backbone.image_size;
        let train_images = ImageStore::decode(&index, &train_samples, side, &mut on_batch)?;
        let val_images = ImageStore::decode(&index, &val_samples, side, &mut on_batch)?;
        let motion = fixed_motion(
            &index,
            &backbone,
            request.cache_dir.as_deref(),
            [&train_samples, &val_samples],
            &mut on_batch,
        )?;
        let (a, m) = (backbone.appearance_dim(), backbone.motion_dim());
        if let Some([train, _]) = &motion {
            // The trained backbone's features pass as they are; the motion block is
            // standardised.
            fit_input_norm(&head, &state, train, (a, m), &train_samples)?;
        }
        let inputs = FrameInputs::Images {
            backbone: &backbone.backbone,
            train: &train_images,
            val: &val_images,
            precise_bn: config.backbone.precise_bn,
            fixed: motion
                .as_ref()
                .map(|[train, val]| FixedRows { train, val, dim: m }),
        };
        fit(inputs, &mut adam, &mut state, progress)?;
    } else {
        let (features, augmented) = frozen_features(
            &index,
            &backbone,
            &config,
            [&train_samples, &val_samples],
            request.cache_dir.as_deref(),
            &mut on_batch,
        )?;
        let augmented = augmented.as_slice();
        let (train, val) = features.split_at(train_samples.len() * backbone.dim());
        fit_input_norm(&head, &state, train, (0, backbone.dim()), &train_samples)?;
        fit(
            FrameInputs::Features {
                train,
                val,
                augmented,
            },
            &mut adam,
            &mut state,
            progress,
        )?;
    }
    Ok(state)
}

/// The parameters a human run trains and checkpoints: the head's, plus the backbone's under
/// `backbone.` when it is trained end to end.
fn trained_params(backbone: &ImageBackbone, head: &SequenceHead) -> Result<Params, TrainError> {
    if backbone.kind.end_to_end() {
        Ok(Params::merged(&[
            ("backbone.", backbone.backbone.params()),
            ("", &head.params),
        ])?)
    } else {
        Ok(head.params.clone())
    }
}

/// Loads a human run's backbone and head: a frozen backbone from its weights (changed weights
/// are an error), an end-to-end one from the run's best model.
pub fn load_human_model(
    run_dir: &Path,
    run_config: &RunConfig,
    device: &Device,
) -> Result<(ImageBackbone, SequenceHead), TrainError> {
    let config = run_config.human_config(run_dir)?;
    let sequence = run_config
        .sequence
        .as_ref()
        .ok_or_else(|| run_error(run_dir, "config.json has no sequence head"))?;
    let mut config = config.clone();
    let end_to_end = config.backbone.kind.end_to_end();
    if end_to_end {
        // The run's own checkpoint holds the trained backbone; its starting weights are not
        // needed (or checked) any more.
        config.backbone.weights = None;
    }
    let mut backbone = ImageBackbone::load(&config, 0, device)?;
    if end_to_end {
        // A trained backbone is identified by the run's model file (feature caches, joint runs
        // that freeze it).
        let model = epochs::best_model(run_dir)?;
        backbone.weights_sha256 = sha256_hex(
            &std::fs::read(&model)
                .map_err(|e| run_error(run_dir, format!("cannot read its best model: {e}")))?,
        );
        backbone.weights = Some(model);
    }
    if !end_to_end && backbone.weights_sha256 != sequence.frozen_sha256 {
        return Err(run_error(
            run_dir,
            format!(
                "backbone weights {} differ from those the head was trained on",
                backbone.describe()
            ),
        ));
    }
    let head = SequenceHead::new(sequence.head.clone(), 0, device)?;
    trained_params(&backbone, &head)?.load_file(&epochs::best_model(run_dir)?)?;
    Ok((backbone, head))
}

/// A human run's evaluation on its `split` of `data` (the run's own split file).
pub fn evaluate_human(
    run_dir: &Path,
    data: &[PathBuf],
    split: SplitName,
    cache_dir: Option<&Path>,
) -> Result<crate::eval::Evaluation, TrainError> {
    let run_config: RunConfig = crate::run::read_json(run_dir, crate::run::CONFIG_FILE)?;
    let config = run_config.human_config(run_dir)?;
    let index = human_index(data, &config.data)?;
    let split_file: Split = crate::run::read_json(run_dir, crate::run::SPLIT_FILE)?;
    let samples = index.samples_of(&split_file.episodes_in(&index, split)?);
    if samples.is_empty() {
        return Err(run_error(run_dir, "the split has no labelled frames"));
    }
    let probs = predict_human(run_dir, &run_config, &index, &samples, cache_dir, |_, _| {})?;
    let labels: Vec<Phase> = samples.iter().map(|s| s.label).collect();
    Ok(crate::eval::Evaluation::new(
        &labels,
        &probs,
        &run_config.class_weights,
    ))
}

/// Softmax probabilities of a human run's model for `samples` (whole episodes), in order.
pub fn predict_human(
    run_dir: &Path,
    run_config: &RunConfig,
    index: &SampleIndex,
    samples: &[Sample],
    cache_dir: Option<&Path>,
    on_batch: impl FnMut(usize, usize),
) -> Result<Vec<[f32; Phase::COUNT]>, TrainError> {
    let device = run_config.human_config(run_dir)?.train.device.device()?;
    let (backbone, head) = load_human_model(run_dir, run_config, &device)?;
    // A trained backbone's features are keyed by the run's model file.
    let identity = backbone.weights_sha256.clone();
    let features = backbone.features(
        index,
        samples,
        cache_dir.map(|d| (d, identity.as_str())),
        on_batch,
    )?;
    Ok(crate::infer::predict_sequence(
        &head, &features, samples, 16,
    )?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::config::BackboneKind;

    #[test]
    fn backbone_differences_name_each_field_with_default_values_spelt_out() {
        let trained = BackboneConfig {
            kind: BackboneKind::SmallCnn,
            precise_bn: true,
            ..BackboneConfig::default()
        };
        let given = BackboneConfig {
            kind: BackboneKind::SmallCnn,
            image_size: Some(96),
            ..BackboneConfig::default()
        };
        assert_eq!(
            backbone_differences(&trained, &given),
            "backbone.image_size = 96 (the run has 64); \
             backbone.precise_bn = false (the run has true)"
        );
        let pooled = BackboneConfig {
            pool: crate::model::Pool::Grid2x2,
            extra_cameras: vec!["036422060215".into()],
            ..BackboneConfig::default()
        };
        assert_eq!(
            backbone_differences(&pooled, &BackboneConfig::default()),
            "backbone.extra_cameras = [] (the run has [\"036422060215\"]); \
             backbone.pool = \"average\" (the run has \"grid_2x2\")"
        );
        // The input side written out is the default one: the same backbone, nothing to name.
        let explicit = BackboneConfig {
            image_size: Some(224),
            ..BackboneConfig::default()
        };
        assert_ne!(explicit, BackboneConfig::default());
        assert_eq!(explicit.resolved(), BackboneConfig::default().resolved());
        assert_eq!(
            backbone_differences(&explicit, &BackboneConfig::default()),
            ""
        );
    }
}
