//! `alignsim quickstart`: the main job end to end on one machine. Generates a paired dataset,
//! trains the robot branch's per-frame model, trains both branches jointly (and, as the
//! baseline, independently: lambda 0) on the same split, evaluates on held-out pairs and writes
//! the report. Every stage resumes: a second run reuses the data, the caches and finished runs.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use indicatif::ProgressBar;
use serde::Serialize;

use alignsim::data::SplitName;
use alignsim::eval::joint::JointEvaluation;
use alignsim::pipeline::evaluate::evaluate_joint_run;
use alignsim::run::config::JointConfig;
use alignsim::run::config::RobotConfig;
use alignsim::train::joint::JointRequest;

use super::EmbodimentChoice;
use super::generate::{FormatChoice, GenerateArgs};
use super::train::reporter;

#[derive(Args)]
pub struct QuickstartArgs {
    /// Folder for everything it writes (data, caches, runs, report).
    #[arg(long, default_value = "runs/quickstart")]
    out: PathBuf,
    /// Scene to generate.
    #[arg(long, default_value = "scenes/pick_place.toml")]
    scene: PathBuf,
    /// Episode pairs (a robot demonstration and its human twin each).
    #[arg(long, default_value_t = 30)]
    episodes: u64,
    /// Generator seed (the data) and training seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Robot frames drawn per epoch of the per-frame model.
    #[arg(long, default_value_t = 5000)]
    robot_samples: usize,
    /// Epochs of the per-frame robot model.
    #[arg(long, default_value_t = 4)]
    robot_epochs: usize,
    /// Epochs (at most; early stopping) of the joint and the independent run.
    #[arg(long, default_value_t = 60)]
    joint_epochs: usize,
    /// Parallel generator workers (default: one per core).
    #[arg(long)]
    workers: Option<usize>,
}

/// One stage's wall time.
#[derive(Serialize)]
struct Stage {
    stage: &'static str,
    seconds: f64,
}

/// Headline numbers of one variant on the test pairs.
#[derive(Serialize)]
struct Headline {
    run: PathBuf,
    lambda: f64,
    alignment_score: f64,
    alignment_soft: f64,
    agreement: f64,
    human_frame_accuracy: f64,
    human_macro_accuracy: f64,
    robot_frame_accuracy: f64,
    robot_macro_accuracy: f64,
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
#[derive(Serialize)]
struct Summary {
    out: PathBuf,
    scene: PathBuf,
    episodes: u64,
    seed: u64,
    human_backbone: String,
    test_pairs: usize,
    joint: Headline,
    independent: Headline,
    report: PathBuf,
    stages: Vec<Stage>,
    seconds: f64,
}

/// The split every stage shares: 60/20/20 by episode pair, so a small dataset still holds a
/// few test pairs, and the joint runs' test pairs are never seen by the robot frames run.
const SPLIT: &str = "[split]\ntrain_fraction = 0.6\nval_fraction = 0.2\ntest_fraction = 0.2\n";

/// The robot frames run's configuration: the shared per-frame recipe on the quickstart's split.
fn robot_config(args: &QuickstartArgs) -> anyhow::Result<RobotConfig> {
    let mut config = RobotConfig::motion_recipe(args.seed, args.robot_epochs, args.robot_samples);
    let split: toml::Table = toml::from_str(SPLIT)?;
    config.split = split["split"].clone().try_into()?;
    Ok(config)
}

/// How the joint runs get their human branch.
enum HumanSource {
    /// The pretrained MobileNetV2, frozen.
    Pretrained,
    /// An end-to-end human run (small CNN), its trained backbone frozen.
    Run(PathBuf),
}

fn human_toml(args: &QuickstartArgs) -> String {
    format!(
        "# alignsim quickstart: no pretrained backbone in the user cache, so the human branch's \
         small CNN is trained end to end first; the joint runs freeze it.\n{SPLIT}\
         [backbone]\nkind = \"small_cnn\"\nprecise_bn = true\n[head]\nbidirectional = true\ndropout = 0.5\n\
         [train]\nseed = {}\nepochs = {}\nearly_stopping_patience = 15\noptimizer = {{ lr = 0.001 }}\n",
        args.seed, args.joint_epochs
    )
}

fn joint_toml(
    args: &QuickstartArgs,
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
         lambda = {lambda:?}\nalignment = \"progress\"\n{top}{SPLIT}{table}\
         [robot]\nframes_run = {}\nhead = {{ hidden = 256, bidirectional = true, dropout = 0.3 }}\n\
         [train]\nseed = {}\nepochs = {}\nearly_stopping_patience = 30\noptimizer = {{ lr = 0.001 }}\n",
        path(frames_run),
        args.seed,
        args.joint_epochs
    )
}

fn stage(name: &str) {
    eprintln!("\n== {name}");
}

/// Stage 1: both embodiments of every episode into `data` (a finished job is checked, an
/// unfinished one resumed).
fn generate_data(args: &QuickstartArgs, data: &Path) -> anyhow::Result<Stage> {
    let t = Instant::now();
    let complete = data
        .join(alignsim::formats::episode::layout::MANIFEST_FILE)
        .exists();
    stage(&format!(
        "1/5 data: {} episode pairs of {} into {}{}",
        args.episodes,
        args.scene.display(),
        data.display(),
        if complete {
            " (checking the existing job)"
        } else {
            ""
        }
    ));
    let generate = GenerateArgs {
        scene: args.scene.clone(),
        episodes: args.episodes,
        seed: args.seed,
        out: data.to_path_buf(),
        embodiment: EmbodimentChoice::Both,
        workers: args.workers,
        shard: None,
        resume: data.exists(),
        image_format: FormatChoice::Jpg,
        video: false,
        oversample: None,
        retry_failed: true,
    };
    let options = super::generate::options(&generate)?;
    let (manifest, frames, _) = super::generate::run_job(data, &options)?;
    eprintln!(
        "{} episode pairs, {frames} camera frames written this time",
        manifest.episodes.len()
    );
    Ok(Stage {
        stage: "generate",
        seconds: t.elapsed().as_secs_f64(),
    })
}

/// Stage 3: the human branch's backbone, and how the report names it: the ImageNet-pretrained
/// MobileNetV2 when `tools/setup.sh` fetched it, else a small CNN trained end to end here.
fn human_branch(
    args: &QuickstartArgs,
    out: &Path,
    data: &Path,
    cache: &Path,
    terminal: bool,
    stages: &mut Vec<Stage>,
) -> anyhow::Result<(HumanSource, String)> {
    let weights = alignsim::infer::default_mobilenet_weights().filter(|p| p.exists());
    Ok(match weights {
        Some(w) => {
            stage("3/5 human branch: the ImageNet-pretrained MobileNetV2, frozen");
            (
                HumanSource::Pretrained,
                format!("mobilenet_v2 (ImageNet-pretrained, {})", w.display()),
            )
        }
        None => {
            let t = Instant::now();
            let human_run = out.join("human");
            stage(&format!(
                "3/5 human small CNN, trained end to end: {} (no pretrained MobileNetV2 in the \
                 user cache; tools/setup.sh fetches it)",
                human_run.display()
            ));
            let config_path = out.join("human.toml");
            alignsim::vocab::fsio::write_atomic(&config_path, human_toml(args).as_bytes())?;
            let bar = ProgressBar::hidden();
            let mut report = reporter(&bar, terminal);
            alignsim::train::human::train_human(
                &alignsim::train::human::HumanRequest {
                    data: vec![data.to_path_buf()],
                    out: human_run.clone(),
                    config: alignsim::run::config::HumanConfig::load(&config_path)?,
                    resume: true,
                    cache_dir: Some(cache.to_path_buf()),
                },
                &mut report,
            )?;
            stages.push(Stage {
                stage: "human small-CNN run",
                seconds: t.elapsed().as_secs_f64(),
            });
            (
                HumanSource::Run(human_run.clone()),
                format!(
                    "small_cnn trained end to end in {} (no pretrained weights found; run \
                     tools/setup.sh for the ImageNet-pretrained MobileNetV2)",
                    human_run.display()
                ),
            )
        }
    })
}

/// The closing lines on the terminal.
fn print_summary(summary: &Summary, evaluation: &JointEvaluation) {
    println!(
        "\nquickstart done in {:.1} min: {}",
        summary.seconds / 60.0,
        summary.out.display()
    );
    println!("  human backbone: {}", summary.human_backbone);
    println!(
        "  {} held-out test pairs ({} human, {} robot frames)",
        summary.test_pairs, evaluation.human.frames, evaluation.robot.frames
    );
    for h in [&summary.joint, &summary.independent] {
        println!(
            "  {:<28} S {:.3}  agreement {:.3}  human acc {:.3} (macro {:.3})  robot acc {:.3} \
             (macro {:.3})",
            if h.lambda > 0.0 {
                format!("joint (lambda {}):", h.lambda)
            } else {
                "independent (lambda 0):".to_string()
            },
            h.alignment_score,
            h.agreement,
            h.human_frame_accuracy,
            h.human_macro_accuracy,
            h.robot_frame_accuracy,
            h.robot_macro_accuracy
        );
    }
    println!("  report: {}", summary.report.display());
    println!("  summary: {}", summary.out.join("summary.json").display());
}

pub fn run(args: &QuickstartArgs) -> anyhow::Result<ExitCode> {
    let started = Instant::now();
    let mut stages = Vec::new();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let out = args
        .out
        .canonicalize()
        .with_context(|| format!("cannot resolve {}", args.out.display()))?;
    let data = out.join("data");
    let cache = out.join("cache");
    let terminal = std::io::stderr().is_terminal();

    // 1. Data: both embodiments of every episode, one folder.
    stages.push(generate_data(args, &data)?);

    // 2. The robot branch's per-frame model (its frozen features feed the robot head).
    let t = Instant::now();
    let frames_run = out.join("robot_frames");
    stage(&format!(
        "2/5 robot per-frame model: {}",
        frames_run.display()
    ));
    let robot_config = robot_config(args)?;
    alignsim::vocab::fsio::write_atomic(
        &out.join("robot.toml"),
        format!(
            "# alignsim quickstart: the robot branch's per-frame model (RobotConfig::motion_recipe).\n{}",
            toml::to_string(&robot_config)?
        )
        .as_bytes(),
    )?;
    let bar = ProgressBar::hidden();
    {
        let mut report = reporter(&bar, terminal);
        alignsim::train::train_robot(
            &alignsim::train::robot::RobotRequest {
                data: vec![data.clone()],
                out: frames_run.clone(),
                config: robot_config,
                resume: true,
                cache_dir: Some(cache.clone()),
            },
            &mut report,
        )?;
    }
    stages.push(Stage {
        stage: "robot frames run",
        seconds: t.elapsed().as_secs_f64(),
    });

    // 3. The human branch: the pretrained backbone if tools/setup.sh fetched it, else a small
    // CNN trained end to end (then frozen).
    let (human, human_backbone) = human_branch(args, &out, &data, &cache, terminal, &mut stages)?;
    eprintln!("human backbone: {human_backbone}");
    let mut headlines = Vec::new();
    let mut results = Vec::new();
    for (k, (name, lambda)) in [("joint", 1.0), ("independent", 0.0)]
        .into_iter()
        .enumerate()
    {
        let t = Instant::now();
        let run_dir = out.join(name);
        stage(&format!(
            "{}/5 {name} run (lambda {lambda}): {}",
            4 + k,
            run_dir.display()
        ));
        let config_path = out.join(format!("{name}.toml"));
        alignsim::vocab::fsio::write_atomic(
            &config_path,
            joint_toml(args, &frames_run, &human, lambda).as_bytes(),
        )?;
        let bar = ProgressBar::hidden();
        let mut report = reporter(&bar, terminal);
        alignsim::train::joint::train_joint(
            &JointRequest {
                data: vec![data.clone()],
                out: run_dir.clone(),
                config: JointConfig::load(&config_path)?,
                resume: true,
                cache_dir: Some(cache.clone()),
            },
            &mut report,
        )?;
        let (result, files, _) = evaluate_joint_run(
            &run_dir,
            std::slice::from_ref(&data),
            Some(SplitName::Test),
            "test",
            Some(&cache),
            &mut report,
        )?;
        drop(report);
        headlines.push(Headline::new(&run_dir, lambda, &result.evaluation));
        results.push((files, result.evaluation));
        stages.push(Stage {
            stage: if k == 0 {
                "joint run"
            } else {
                "independent run"
            },
            seconds: t.elapsed().as_secs_f64(),
        });
    }
    let independent = headlines.pop().expect("two runs");
    let joint = headlines.pop().expect("two runs");
    let report = results[0].0.report.clone();
    let test_pairs = results[0].1.pairs;
    let summary = Summary {
        out: out.clone(),
        scene: args.scene.clone(),
        episodes: args.episodes,
        seed: args.seed,
        human_backbone: human_backbone.clone(),
        test_pairs,
        joint,
        independent,
        report: report.clone(),
        stages,
        seconds: started.elapsed().as_secs_f64(),
    };
    alignsim::vocab::fsio::write_atomic(
        &out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    print_summary(&summary, &results[0].1);
    Ok(ExitCode::SUCCESS)
}
