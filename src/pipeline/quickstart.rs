//! The main job end to end on one machine (`alignsim quickstart`): generates a paired dataset,
//! trains the robot branch's per-frame model, trains both branches jointly (and, as the
//! baseline, independently: lambda 0) on the same split, evaluates on held-out pairs and writes
//! the report and `OUT/summary.json`. Every stage resumes: a second run reuses the data, the
//! caches and finished runs.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use serde::Serialize;

use super::PipelineError;
use super::evaluate::evaluate_joint_run;
use crate::data::{SplitConfig, SplitName};
use crate::eval::joint::JointEvaluation;
use crate::formats::episode::{ImageFormat, manifest::sha256_hex};
use crate::generate::{self, GenerateOptions};
use crate::run::config::{HumanConfig, JointConfig, RobotConfig};
use crate::train::Progress;
use crate::train::human::{HumanRequest, train_human};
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
    /// Epochs (at most; early stopping) of the joint and the independent run.
    pub joint_epochs: usize,
    /// Parallel generator workers.
    pub workers: usize,
}

/// One stage's wall time.
#[derive(Clone, Debug, Serialize)]
pub struct Stage {
    pub stage: &'static str,
    pub seconds: f64,
}

/// Headline numbers of one variant on the test pairs.
#[derive(Clone, Debug, Serialize)]
pub struct Headline {
    pub run: PathBuf,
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
            run: run.to_path_buf(),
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
}

/// `OUT/summary.json`.
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub out: PathBuf,
    pub scene: PathBuf,
    pub episodes: u64,
    pub seed: u64,
    pub human_backbone: String,
    pub test_pairs: usize,
    pub joint: Headline,
    pub independent: Headline,
    pub report: PathBuf,
    pub stages: Vec<Stage>,
    pub seconds: f64,
}

/// What the quickstart found: the summary it wrote and the joint run's test evaluation.
pub struct Quickstart {
    pub summary: Summary,
    pub joint: JointEvaluation,
}

/// The split every stage shares: 60/20/20 by episode pair, so a small dataset still holds a
/// few test pairs, and the joint runs' test pairs are never seen by the robot frames run.
fn split() -> SplitConfig {
    SplitConfig {
        train_fraction: 0.6,
        val_fraction: 0.2,
        test_fraction: 0.2,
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

/// How the joint runs get their human branch.
enum HumanSource {
    /// The pretrained MobileNetV2, frozen.
    Pretrained,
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

fn joint_toml(
    request: &QuickstartRequest,
    frames_run: &Path,
    human: &HumanSource,
    lambda: f64,
) -> String {
    let path = |p: &Path| toml::Value::String(p.display().to_string());
    let (top, table) = match human {
        HumanSource::Pretrained => (
            String::new(),
            "[human]\nbackbone = { kind = \"mobilenet_v2\" }\n\
             head = { bidirectional = true, dropout = 0.5 }\n"
                .to_string(),
        ),
        HumanSource::Run(run) => (format!("init_human = {}\n", path(run)), String::new()),
    };
    format!(
        "# alignsim quickstart: both branches as LSTM heads over frozen features, trained \
         together on aligned pairs (loss CE_h + CE_r - lambda S_soft).\n\
         lambda = {lambda:?}\nalignment = \"progress\"\n{top}{split}{table}\
         [robot]\nframes_run = {}\nhead = {{ hidden = 256, bidirectional = true, dropout = 0.3 }}\n\
         [train]\nseed = {}\nepochs = {}\nearly_stopping_patience = 30\noptimizer = {{ lr = 0.001 }}\n",
        path(frames_run),
        request.seed,
        request.joint_epochs,
        split = split_toml()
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

    // 1. Data: both embodiments of every episode, one folder.
    stages.push(generate_data(request, &data, on_generate, progress)?);

    // 2. The robot branch's per-frame model (its frozen features feed the robot head).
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
            data: vec![data.clone()],
            out: frames_run.clone(),
            config: robot_config,
            resume: true,
            cache_dir: Some(cache.clone()),
        },
        progress,
    )?;
    stages.push(Stage {
        stage: "robot frames run",
        seconds: t.elapsed().as_secs_f64(),
    });

    // 3. The human branch: the pretrained backbone if tools/setup.sh fetched it, else a small
    // CNN trained end to end (then frozen).
    let (human, human_backbone) =
        human_branch(request, &out, &data, &cache, &mut stages, progress)?;
    progress(Progress::Info(format!("human backbone: {human_backbone}")));

    // 4 and 5. The joint run and the independent baseline on the same split, each evaluated
    // on the test pairs.
    let mut variants = Vec::new();
    for (k, (name, lambda)) in [("joint", 1.0), ("independent", 0.0)]
        .into_iter()
        .enumerate()
    {
        let t = Instant::now();
        let run_dir = out.join(name);
        stage(
            progress,
            &format!(
                "{}/5 {name} run (lambda {lambda}): {}",
                4 + k,
                run_dir.display()
            ),
        );
        let config_path = out.join(format!("{name}.toml"));
        write_atomic(
            &config_path,
            joint_toml(request, &frames_run, &human, lambda).as_bytes(),
        )?;
        train_joint(
            &JointRequest {
                data: vec![data.clone()],
                out: run_dir.clone(),
                config: JointConfig::load(&config_path).map_err(crate::train::TrainError::from)?,
                resume: true,
                cache_dir: Some(cache.clone()),
            },
            progress,
        )?;
        let (result, files, _) = evaluate_joint_run(
            &run_dir,
            std::slice::from_ref(&data),
            Some(SplitName::Test),
            "test",
            Some(&cache),
            progress,
        )?;
        stages.push(Stage {
            stage: if k == 0 {
                "joint run"
            } else {
                "independent run"
            },
            seconds: t.elapsed().as_secs_f64(),
        });
        variants.push((
            Headline::new(&run_dir, lambda, &result.evaluation),
            files,
            result,
        ));
    }
    let (independent, _, _) = variants.pop().expect("two runs");
    let (joint, files, result) = variants.pop().expect("two runs");
    let summary = Summary {
        out: out.clone(),
        scene: request.scene.clone(),
        episodes: request.episodes,
        seed: request.seed,
        human_backbone,
        test_pairs: result.evaluation.pairs,
        joint,
        independent,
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
    Ok(Quickstart {
        summary,
        joint: result.evaluation,
    })
}

/// Stage 1: both embodiments of every episode into `data` (a finished job is checked, an
/// unfinished one resumed).
fn generate_data(
    request: &QuickstartRequest,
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
        scene: Scene::load(&request.scene)?,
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
/// MobileNetV2 when `tools/setup.sh` fetched it, else a small CNN trained end to end here.
fn human_branch(
    request: &QuickstartRequest,
    out: &Path,
    data: &Path,
    cache: &Path,
    stages: &mut Vec<Stage>,
    progress: &mut dyn FnMut(Progress),
) -> Result<(HumanSource, String), PipelineError> {
    let weights = crate::infer::default_mobilenet_weights().filter(|p| p.exists());
    if let Some(w) = weights {
        stage(
            progress,
            "3/5 human branch: the ImageNet-pretrained MobileNetV2, frozen",
        );
        return Ok((
            HumanSource::Pretrained,
            format!("mobilenet_v2 (ImageNet-pretrained, {})", w.display()),
        ));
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
        }
    }

    /// The configs the stages write read back as the recipe: the shared 60/20/20 split, the
    /// seed and epochs of the request, and the frames run or human run named.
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
        for source in [HumanSource::Pretrained, HumanSource::Run("h".into())] {
            let text = joint_toml(&request, Path::new("frames"), &source, 0.0);
            let joint = JointConfig::load(&load("joint.toml", text)).unwrap();
            assert_eq!(joint.split, split());
            assert_eq!(joint.lambda, 0.0);
            assert_eq!(joint.robot.frames_run.as_deref(), Some(Path::new("frames")));
            let init = joint.init_human.as_deref().map(Path::to_path_buf);
            match source {
                HumanSource::Pretrained => assert_eq!(init, None),
                HumanSource::Run(run) => assert_eq!(init, Some(run)),
            }
        }
        assert_eq!(robot_config(&request).split, split());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
