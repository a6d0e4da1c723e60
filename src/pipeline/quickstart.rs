//! The main job end to end on one machine (`alignsim quickstart`): generates a paired dataset,
//! trains the robot branch's per-frame model, trains each branch alone with its best recipe
//! (the independent baseline: a human run over frozen appearance and motion features, a robot
//! sequence run over the per-frame model, each selected on its own val loss), fine-tunes both
//! jointly from there, evaluates both on the held-out test pairs beside the prior baseline and
//! writes the report and `OUT/summary.json`. Every stage resumes: a second run reuses the
//! data, the caches and finished runs.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use serde::Serialize;

use super::PipelineError;
use super::evaluate::evaluate_joint_run;
use crate::data::{SplitConfig, SplitName};
use crate::eval::joint::JointEvaluation;
use crate::formats::episode::layout::OVERHEAD_SERIAL;
use crate::formats::episode::{ImageFormat, manifest::sha256_hex};
use crate::generate::{self, GenerateOptions};
use crate::run::config::{HumanConfig, JointConfig, RobotConfig};
use crate::train::Progress;
use crate::train::human::{HumanRequest, train_human};
use crate::train::independent::{IndependentRuns, train_independent};
use crate::train::joint::{JointRequest, train_joint};
use crate::train::robot::RobotRequest;
use crate::vocab::fsio::write_atomic;
use crate::{Embodiment, FrameSampling, Scene};

/// What the quickstart runs (the CLI's flags and their defaults).
#[derive(Clone, Debug)]
pub struct QuickstartRequest {
    /// Folder for everything it writes (data, caches, runs, report).
    pub out: PathBuf,
    /// Scene to generate.
    pub scene: PathBuf,
    /// Episode pairs (a robot demonstration and its human twin each).
    pub episodes: u64,
    /// Generator seed (the data) and training seed.
    pub seed: u64,
    /// Robot frames drawn per epoch of the per-frame model.
    pub robot_samples: usize,
    /// Epochs of the per-frame robot model.
    pub robot_epochs: usize,
    /// Epochs (at most; early stopping) of each single-branch head and of the joint run.
    pub joint_epochs: usize,
    /// Parallel generator workers.
    pub workers: usize,
    /// When, where and how it was run (date, commit, machine, command), written at the top of
    /// `OUT/quickstart.md` and into `summary.json`; the quickstart adds its data and split.
    pub provenance: Vec<String>,
}

/// One stage's wall time.
#[derive(Clone, Debug, Serialize)]
pub struct Stage {
    pub stage: &'static str,
    pub seconds: f64,
}

/// Headline numbers of one variant (or baseline) on the test pairs.
#[derive(Clone, Debug, Serialize)]
pub struct Headline {
    /// The run folder; absent for a baseline.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub run: Option<PathBuf>,
    pub lambda: f64,
    pub alignment_score: f64,
    pub alignment_soft: f64,
    pub agreement: f64,
    pub human_frame_accuracy: f64,
    pub human_macro_accuracy: f64,
    pub robot_frame_accuracy: f64,
    pub robot_macro_accuracy: f64,
}

impl Headline {
    fn new(run: &Path, lambda: f64, e: &JointEvaluation) -> Headline {
        Headline {
            run: Some(run.to_path_buf()),
            lambda,
            alignment_score: e.scores.alignment_score,
            alignment_soft: e.scores.alignment_soft,
            agreement: e.scores.agreement,
            human_frame_accuracy: e.human.frame_accuracy,
            human_macro_accuracy: e.human.macro_accuracy,
            robot_frame_accuracy: e.robot.frame_accuracy,
            robot_macro_accuracy: e.robot.macro_accuracy,
        }
    }

    /// The prior baseline of an evaluation: each head predicting its branch's class
    /// frequencies over the test frames.
    fn prior(e: &JointEvaluation) -> Headline {
        let b = &e.baselines.prior;
        Headline {
            run: None,
            lambda: 0.0,
            alignment_score: b.scores.alignment_score,
            alignment_soft: b.scores.alignment_soft,
            agreement: b.scores.agreement,
            human_frame_accuracy: b.human_frame_accuracy,
            human_macro_accuracy: b.human_macro_accuracy,
            robot_frame_accuracy: b.robot_frame_accuracy,
            robot_macro_accuracy: b.robot_macro_accuracy,
        }
    }
}

/// `OUT/summary.json`.
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    /// When, where and how: the request's lines, the data's manifest and the split.
    pub provenance: Vec<String>,
    pub out: PathBuf,
    pub scene: PathBuf,
    pub episodes: u64,
    pub seed: u64,
    pub human_backbone: String,
    pub test_pairs: usize,
    /// Test frames scored per branch.
    pub test_human_frames: usize,
    pub test_robot_frames: usize,
    pub joint: Headline,
    /// Two single-branch runs, each selected on its own validation split.
    pub independent: Headline,
    /// Each head predicting its branch's class frequencies over the test frames.
    pub prior: Headline,
    pub report: PathBuf,
    pub stages: Vec<Stage>,
    pub seconds: f64,
}

/// What the quickstart found: the summary it wrote and the joint run's test evaluation.
pub struct Quickstart {
    pub summary: Summary,
    pub joint: JointEvaluation,
}

/// The split every stage shares: half the pairs train, a sixth validate (model selection)
/// and a third test, so the default 32 pairs hold 11 test pairs, and no run of any stage
/// trains or validates on them.
fn split() -> SplitConfig {
    SplitConfig {
        train_fraction: 0.5,
        val_fraction: 0.17,
        test_fraction: 0.33,
        ..SplitConfig::default()
    }
}

/// The robot frames run's configuration: the shared per-frame recipe on the quickstart's split.
fn robot_config(request: &QuickstartRequest) -> RobotConfig {
    let mut config =
        RobotConfig::motion_recipe(request.seed, request.robot_epochs, request.robot_samples);
    config.split = split();
    config
}

/// How the runs get their human branch.
enum HumanSource {
    /// The pretrained MobileNetV2, frozen, viewing these extra cameras too.
    Pretrained { extra_cameras: Vec<String> },
    /// An end-to-end human run (small CNN), its trained backbone frozen.
    Run(PathBuf),
}

/// [`split`] as the `[split]` table of the configs the stages write.
fn split_toml() -> String {
    format!(
        "[split]\n{}",
        toml::to_string(&split()).expect("a split serialises")
    )
}

fn human_toml(request: &QuickstartRequest) -> String {
    format!(
        "# alignsim quickstart: no pretrained backbone in the user cache, so the human branch's \
         small CNN is trained end to end first; the joint runs freeze it.\n{split}\
         [backbone]\nkind = \"small_cnn\"\nprecise_bn = true\n[head]\nbidirectional = true\ndropout = 0.5\n\
         [train]\nseed = {}\nepochs = {}\nearly_stopping_patience = 15\noptimizer = {{ lr = 0.001 }}\n",
        request.seed,
        request.joint_epochs,
        split = split_toml()
    )
}

/// The fixed cameras of `scene` other than the one the runs label (the overhead RH20T camera
/// where the scene has it, else its first camera by name): the human branch's extra views.
fn extra_cameras(scene: &Scene) -> Vec<String> {
    let fixed: Vec<&str> = scene
        .cameras
        .iter()
        .filter(|c| c.tcp_to_camera.is_none())
        .map(|c| c.name.as_str())
        .collect();
    let labelled = scene
        .cameras
        .iter()
        .map(|c| c.name.as_str())
        .find(|&n| n == OVERHEAD_SERIAL)
        .or_else(|| scene.cameras.iter().map(|c| c.name.as_str()).min());
    fixed
        .into_iter()
        .filter(|&n| Some(n) != labelled)
        .map(str::to_string)
        .collect()
}

/// The configuration of the independent baseline (both branches' recipes, the shared split):
/// each branch's single-branch run trains on it alone.
fn independent_toml(request: &QuickstartRequest, frames_run: &Path, human: &HumanSource) -> String {
    let path = |p: &Path| toml::Value::String(p.display().to_string());
    let (top, table) = match human {
        HumanSource::Pretrained { extra_cameras } => (
            String::new(),
            format!(
                "[human]\nbackbone = {{ kind = \"mobilenet_v2\", extra_cameras = {}, \
                 motion_grid = [16, 9] }}\n\
                 head = {{ bidirectional = true, dropout = 0.5, deltas = true, standardize = true }}\n",
                toml::Value::Array(
                    extra_cameras
                        .iter()
                        .map(|c| toml::Value::String(c.clone()))
                        .collect()
                )
            ),
        ),
        HumanSource::Run(run) => (format!("init_human = {}\n", path(run)), String::new()),
    };
    format!(
        "# alignsim quickstart: the independent baseline. The human branch (LSTM head over \
         frozen appearance and motion features, standardised) and the robot branch (LSTM head \
         over the frozen Perceiver features) each trained alone and selected on its own val \
         loss.\n\
         {top}{split}{table}\
         [robot]\nframes_run = {}\n\
         head = {{ hidden = 256, layers = 2, bidirectional = true, dropout = 0.3 }}\n\
         [train]\nseed = {}\nepochs = {}\nbatch_size = 4\nearly_stopping_patience = 25\n\
         plateau_factor = 0.5\nplateau_patience = 5\noptimizer = {{ lr = 0.001 }}\n",
        path(frames_run),
        request.seed,
        request.joint_epochs,
        split = split_toml()
    )
}

/// The joint run's training: both heads start from the independent runs and are fine-tuned
/// together on the pairs (loss CE_h + CE_r - lambda S_soft), at a tenth of their rate.
fn joint_train_toml(request: &QuickstartRequest) -> String {
    format!(
        "# alignsim quickstart: the joint run, both heads from the independent runs, fine-tuned \
         together (loss CE_h + CE_r - lambda S_soft).\n\
         lambda = 1.0\n[train]\nseed = {}\nepochs = {}\nbatch_size = 4\n\
         early_stopping_patience = 10\noptimizer = {{ lr = 0.0001 }}\n",
        request.seed,
        request.joint_epochs.min(30),
    )
}

/// A stage's heading, as a line of progress.
fn stage(progress: &mut dyn FnMut(Progress), name: &str) {
    progress(Progress::Info(format!("\n== {name}")));
}

/// Runs the quickstart of `request`: stage headings and training through `progress`,
/// generation through `on_generate` (called from the generator's workers).
pub fn quickstart(
    request: &QuickstartRequest,
    on_generate: &(dyn Fn(generate::Progress) + Sync),
    progress: &mut dyn FnMut(Progress),
) -> Result<Quickstart, PipelineError> {
    let started = Instant::now();
    let mut stages = Vec::new();
    std::fs::create_dir_all(&request.out).map_err(|source| PipelineError::Io {
        path: request.out.clone(),
        source,
    })?;
    let out = request
        .out
        .canonicalize()
        .map_err(|source| PipelineError::Io {
            path: request.out.clone(),
            source,
        })?;
    let data = out.join("data");
    let cache = out.join("cache");
    let scene = Scene::load(&request.scene)?;

    // 1. Data: both embodiments of every episode, one folder.
    stages.push(generate_data(
        request,
        &scene,
        &data,
        on_generate,
        progress,
    )?);

    // 2. The robot branch's per-frame model (its frozen features feed the robot head).
    let frames_run = out.join("robot_frames");
    stages.push(robot_frames(request, &out, &data, &cache, progress)?);

    // 3. The human backbone: the pretrained one if tools/setup.sh fetched it, else a small CNN
    // trained end to end (then frozen).
    let (human, human_backbone) =
        human_branch(request, &scene, &out, &data, &cache, &mut stages, progress)?;
    progress(Progress::Info(format!("human backbone: {human_backbone}")));

    // 4. The independent baseline: each branch alone, selected on its own val loss.
    let t = Instant::now();
    let runs = IndependentRuns {
        human: match &human {
            HumanSource::Run(run) => run.clone(),
            HumanSource::Pretrained { .. } => out.join("human"),
        },
        robot: out.join("robot_sequence"),
        assembled: out.join("independent"),
    };
    stage(
        progress,
        &format!(
            "4/5 independent baseline: the human run {}, the robot sequence run {}, side by side \
             in {}",
            runs.human.display(),
            runs.robot.display(),
            runs.assembled.display()
        ),
    );
    let config_path = out.join("independent.toml");
    write_atomic(
        &config_path,
        independent_toml(request, &frames_run, &human).as_bytes(),
    )?;
    let config = JointConfig::load(&config_path).map_err(crate::train::TrainError::from)?;
    let independent_config = train_independent(
        std::slice::from_ref(&data),
        &config,
        &runs,
        Some(&cache),
        progress,
    )?;
    let (independent, _) = evaluate(&runs.assembled, &data, &cache, progress)?;
    stages.push(Stage {
        stage: "independent runs",
        seconds: t.elapsed().as_secs_f64(),
    });

    // 5. The joint run: both heads from the independent runs, fine-tuned together.
    let t = Instant::now();
    let joint_run = out.join("joint");
    stage(
        progress,
        &format!(
            "5/5 joint run (lambda 1, from the independent runs): {}",
            joint_run.display()
        ),
    );
    let config_path = out.join("joint.toml");
    write_atomic(&config_path, joint_train_toml(request).as_bytes())?;
    let joint_settings = JointConfig::load(&config_path).map_err(crate::train::TrainError::from)?;
    train_joint(
        &JointRequest {
            data: vec![data.clone()],
            out: joint_run.clone(),
            config: JointConfig {
                lambda: joint_settings.lambda,
                train: joint_settings.train,
                ..independent_config
            },
            resume: true,
            cache_dir: Some(cache.clone()),
        },
        progress,
    )?;
    let (joint, files) = evaluate(&joint_run, &data, &cache, progress)?;
    stages.push(Stage {
        stage: "joint run",
        seconds: t.elapsed().as_secs_f64(),
    });
    let e = &joint.evaluation;
    let mut provenance = request.provenance.clone();
    provenance.extend(crate::train::experiment::data_provenance(
        "train, val and test",
        std::slice::from_ref(&data),
    ));
    let sp = split();
    provenance.push(format!(
        "split: by episode pair, seed {}, fractions {} / {} / {} (train / val / test), one split \
         for every stage; training seed {}",
        sp.seed, sp.train_fraction, sp.val_fraction, sp.test_fraction, request.seed
    ));
    let summary = Summary {
        provenance,
        out: out.clone(),
        scene: request.scene.clone(),
        episodes: request.episodes,
        seed: request.seed,
        human_backbone,
        test_pairs: e.pairs,
        test_human_frames: e.human.frames,
        test_robot_frames: e.robot.frames,
        joint: Headline::new(&joint_run, 1.0, e),
        independent: Headline::new(&runs.assembled, 0.0, &independent.evaluation),
        prior: Headline::prior(e),
        report: files.report,
        stages,
        seconds: started.elapsed().as_secs_f64(),
    };
    write_atomic(
        &out.join("summary.json"),
        serde_json::to_string_pretty(&summary)
            .expect("a summary serialises")
            .as_bytes(),
    )?;
    write_atomic(
        &out.join(PAGE_FILE),
        page(&summary, &joint.evaluation, &independent.evaluation).as_bytes(),
    )?;
    Ok(Quickstart {
        summary,
        joint: joint.evaluation,
    })
}

/// The results page the quickstart writes into its folder.
pub const PAGE_FILE: &str = "quickstart.md";

/// `OUT/quickstart.md`: the summary as a results page under its provenance: both variants and
/// the prior baseline on the test pairs, the scarce classes, each head's calibration and the
/// stages' wall time.
fn page(summary: &Summary, joint: &JointEvaluation, independent: &JointEvaluation) -> String {
    use std::fmt::Write as _;
    let mut md = String::from("# Quickstart\n\n");
    md.push_str(&crate::train::experiment::provenance_markdown(
        &summary.provenance,
    ));
    writeln!(
        md,
        "\n{} episode pairs of `{}`; scored on {} held-out test pairs ({} human, {} robot \
         frames). Human backbone: {}. Joint: both heads fine-tuned together from the \
         independent runs (lambda 1); independent: a human run and a robot sequence run, each \
         selected on its own val split; prior: each head predicting its branch's class \
         frequencies over the test frames.\n",
        summary.episodes,
        summary.scene.display(),
        summary.test_pairs,
        summary.test_human_frames,
        summary.test_robot_frames,
        summary.human_backbone
    )
    .expect("write to String");
    md.push_str(
        "| | S | agreement | human frame / macro | robot frame / macro | human / robot ECE |\n\
         |---|---|---|---|---|---|\n",
    );
    let row = |md: &mut String, name: &str, h: &Headline, ece: Option<&JointEvaluation>| {
        writeln!(
            md,
            "| {name} | {:.3} | {:.3} | {:.3} / {:.3} | {:.3} / {:.3} | {} |",
            h.alignment_score,
            h.agreement,
            h.human_frame_accuracy,
            h.human_macro_accuracy,
            h.robot_frame_accuracy,
            h.robot_macro_accuracy,
            ece.map_or("-".to_string(), |e| format!(
                "{:.3} / {:.3}",
                e.human.calibration_error, e.robot.calibration_error
            ))
        )
        .expect("write to String");
    };
    row(&mut md, "joint", &summary.joint, Some(joint));
    row(
        &mut md,
        "independent",
        &summary.independent,
        Some(independent),
    );
    row(&mut md, "prior", &summary.prior, None);
    md.push_str(
        "\nPer-class test accuracy of the scarce phases (joint / independent):\n\n\
         | | human | robot |\n|---|---|---|\n",
    );
    for phase in ["grasping", "lifting", "placing", "releasing"] {
        let cell = |e: &crate::eval::Evaluation| {
            e.per_class_accuracy
                .get(phase)
                .map_or("-".to_string(), |a| format!("{a:.3}"))
        };
        writeln!(
            md,
            "| {phase} | {} / {} | {} / {} |",
            cell(&joint.human),
            cell(&independent.human),
            cell(&joint.robot),
            cell(&independent.robot)
        )
        .expect("write to String");
    }
    let stages: Vec<String> = summary
        .stages
        .iter()
        .map(|s| format!("{} {:.0} s", s.stage, s.seconds))
        .collect();
    writeln!(
        md,
        "\nWall time {:.1} min ({}); a run that reuses finished stages counts only what it \
         did.",
        summary.seconds / 60.0,
        stages.join(", ")
    )
    .expect("write to String");
    md
}

/// A run's test evaluation (its `eval_test.json` and report written as `alignsim eval` does).
fn evaluate(
    run: &Path,
    data: &Path,
    cache: &Path,
    progress: &mut dyn FnMut(Progress),
) -> Result<
    (
        crate::eval::joint::JointResult,
        crate::eval::report::ReportFiles,
    ),
    PipelineError,
> {
    let (result, files, _) = evaluate_joint_run(
        run,
        std::slice::from_ref(&data.to_path_buf()),
        Some(SplitName::Test),
        "test",
        Some(cache),
        progress,
    )?;
    Ok((result, files))
}

/// Stage 2: the robot branch's per-frame model (`OUT/robot_frames`).
fn robot_frames(
    request: &QuickstartRequest,
    out: &Path,
    data: &Path,
    cache: &Path,
    progress: &mut dyn FnMut(Progress),
) -> Result<Stage, PipelineError> {
    let t = Instant::now();
    let frames_run = out.join("robot_frames");
    stage(
        progress,
        &format!("2/5 robot per-frame model: {}", frames_run.display()),
    );
    let robot_config = robot_config(request);
    write_atomic(
        &out.join("robot.toml"),
        format!(
            "# alignsim quickstart: the robot branch's per-frame model (RobotConfig::motion_recipe).\n{}",
            toml::to_string(&robot_config).expect("a config serialises")
        )
        .as_bytes(),
    )?;
    crate::train::train_robot(
        &RobotRequest {
            data: vec![data.to_path_buf()],
            out: frames_run,
            config: robot_config,
            resume: true,
            cache_dir: Some(cache.to_path_buf()),
        },
        progress,
    )?;
    Ok(Stage {
        stage: "robot frames run",
        seconds: t.elapsed().as_secs_f64(),
    })
}

/// Stage 1: both embodiments of every episode into `data` (a finished job is checked, an
/// unfinished one resumed).
fn generate_data(
    request: &QuickstartRequest,
    scene: &Scene,
    data: &Path,
    on_generate: &(dyn Fn(generate::Progress) + Sync),
    progress: &mut dyn FnMut(Progress),
) -> Result<Stage, PipelineError> {
    let t = Instant::now();
    let complete = data
        .join(crate::formats::episode::layout::MANIFEST_FILE)
        .exists();
    stage(
        progress,
        &format!(
            "1/5 data: {} episode pairs of {} into {}{}",
            request.episodes,
            request.scene.display(),
            data.display(),
            if complete {
                " (checking the existing job)"
            } else {
                ""
            }
        ),
    );
    let bytes = std::fs::read(&request.scene).map_err(|source| PipelineError::Io {
        path: request.scene.clone(),
        source,
    })?;
    let options = GenerateOptions {
        scene: scene.clone(),
        scene_file: request.scene.display().to_string(),
        scene_sha256: sha256_hex(&bytes),
        episodes: request.episodes,
        seed: request.seed,
        embodiments: Embodiment::ALL.to_vec(),
        workers: request.workers,
        shard: None,
        resume: data.exists(),
        image_format: ImageFormat::Jpg,
        sampling: FrameSampling::default(),
        retry_failed: true,
    };
    let written = Mutex::new(0usize);
    let manifest = generate::generate(data, &options, &|p: generate::Progress| {
        *written.lock().expect("lock") = p.frames_written;
        on_generate(p);
    })?;
    progress(Progress::Info(format!(
        "{} episode pairs, {} camera frames written this time",
        manifest.episodes.len(),
        written.into_inner().expect("lock")
    )));
    Ok(Stage {
        stage: "generate",
        seconds: t.elapsed().as_secs_f64(),
    })
}

/// Stage 3: the human branch's backbone, and how the report names it: the ImageNet-pretrained
/// MobileNetV2 when `tools/setup.sh` fetched it (its head trains with the independent runs),
/// else a small CNN trained end to end here (the human run of the independent baseline).
fn human_branch(
    request: &QuickstartRequest,
    scene: &Scene,
    out: &Path,
    data: &Path,
    cache: &Path,
    stages: &mut Vec<Stage>,
    progress: &mut dyn FnMut(Progress),
) -> Result<(HumanSource, String), PipelineError> {
    let weights = crate::infer::default_mobilenet_weights().filter(|p| p.exists());
    if let Some(w) = weights {
        let extra_cameras = extra_cameras(scene);
        stage(
            progress,
            &format!(
                "3/5 human branch: the ImageNet-pretrained MobileNetV2, frozen, with motion \
                 features; extra views: {}",
                if extra_cameras.is_empty() {
                    "none".to_string()
                } else {
                    extra_cameras.join(", ")
                }
            ),
        );
        let described = format!(
            "mobilenet_v2 (ImageNet-pretrained, {}), motion features, {} view(s)",
            w.display(),
            1 + extra_cameras.len()
        );
        return Ok((HumanSource::Pretrained { extra_cameras }, described));
    }
    let t = Instant::now();
    let human_run = out.join("human");
    stage(
        progress,
        &format!(
            "3/5 human small CNN, trained end to end: {} (no pretrained MobileNetV2 in the user \
             cache; tools/setup.sh fetches it)",
            human_run.display()
        ),
    );
    let config_path = out.join("human.toml");
    write_atomic(&config_path, human_toml(request).as_bytes())?;
    train_human(
        &HumanRequest {
            data: vec![data.to_path_buf()],
            out: human_run.clone(),
            config: HumanConfig::load(&config_path).map_err(crate::train::TrainError::from)?,
            resume: true,
            cache_dir: Some(cache.to_path_buf()),
        },
        progress,
    )?;
    stages.push(Stage {
        stage: "human small-CNN run",
        seconds: t.elapsed().as_secs_f64(),
    });
    let described = format!(
        "small_cnn trained end to end in {} (no pretrained weights found; run tools/setup.sh \
         for the ImageNet-pretrained MobileNetV2)",
        human_run.display()
    );
    Ok((HumanSource::Run(human_run), described))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request() -> QuickstartRequest {
        QuickstartRequest {
            out: PathBuf::from("out"),
            scene: PathBuf::from("scenes/tiny.toml"),
            episodes: 4,
            seed: 7,
            robot_samples: 100,
            robot_epochs: 2,
            joint_epochs: 3,
            workers: 1,
            provenance: Vec::new(),
        }
    }

    /// The configs the stages write read back as the recipe: the shared split, the seed and
    /// epochs of the request, the frames run or human run named, the human branch's motion
    /// features and extra views, and the joint run's fine-tuning settings.
    #[test]
    fn the_stage_configs_read_back_with_the_shared_split() {
        let request = request();
        let dir = std::env::temp_dir().join(format!("alignsim-quickstart-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let load = |name: &str, text: String| {
            let path = dir.join(name);
            std::fs::write(&path, text).unwrap();
            path
        };
        let human = HumanConfig::load(&load("human.toml", human_toml(&request))).unwrap();
        assert_eq!(human.split, split());
        assert_eq!((human.train.seed, human.train.epochs), (7, 3));
        let pretrained = HumanSource::Pretrained {
            extra_cameras: vec!["side".into()],
        };
        for source in [pretrained, HumanSource::Run("h".into())] {
            let text = independent_toml(&request, Path::new("frames"), &source);
            let config = JointConfig::load(&load("independent.toml", text)).unwrap();
            config.validate().unwrap();
            assert_eq!(config.split, split());
            assert_eq!((config.train.seed, config.train.epochs), (7, 3));
            assert_eq!(
                config.robot.frames_run.as_deref(),
                Some(Path::new("frames"))
            );
            assert_eq!(
                (config.robot.head.layers, config.robot.head.hidden),
                (2, 256)
            );
            let init = config.init_human.as_deref().map(Path::to_path_buf);
            match source {
                HumanSource::Pretrained { .. } => {
                    assert_eq!(init, None);
                    let b = &config.human.backbone;
                    assert_eq!(b.extra_cameras, ["side"]);
                    assert_eq!(b.motion_grid, Some([16, 9]));
                    assert!(config.human.head.standardize && config.human.head.deltas);
                }
                HumanSource::Run(run) => assert_eq!(init, Some(run)),
            }
        }
        let joint = JointConfig::load(&load("joint.toml", joint_train_toml(&request))).unwrap();
        assert_eq!(joint.lambda, 1.0);
        assert_eq!((joint.train.seed, joint.train.optimizer.lr), (7, 1e-4));
        assert_eq!(robot_config(&request).split, split());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// The default scene's human branch labels the overhead camera and views the side camera
    /// too; the in-hand camera (riding on the gripper) is not a view of the person.
    #[test]
    fn the_extra_views_are_the_other_fixed_cameras() {
        let scene = Scene::load(Path::new("scenes/pick_place.toml")).unwrap();
        assert_eq!(extra_cameras(&scene), ["036422060215"]);
        let tiny = Scene::load(Path::new("scenes/tiny.toml")).unwrap();
        assert_eq!(extra_cameras(&tiny), ["036422060215"]);
    }

    /// The default split gives the default 32 pairs 16 / 5 / 11 (train / val / test), as the
    /// splitter itself sizes the parts: at least 10 test pairs.
    #[test]
    fn the_default_split_holds_ten_test_pairs() {
        let s = split();
        assert_eq!(s.part_sizes(32), [16, 5, 11]);
        assert!((s.train_fraction + s.val_fraction + s.test_fraction - 1.0).abs() < 1e-9);
    }
}
