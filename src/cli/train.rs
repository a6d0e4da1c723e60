//! `alignsim train robot`, `alignsim train human` and `alignsim eval`.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use alignsim::data::pairs::AlignmentMethod;
use alignsim::data::{Mix, SamplerKind, SplitBy};
use alignsim::model::{DeviceChoice, Pool};
use alignsim::pipeline::evaluate::{self, EvalRequest, EvalSplit, RunEvaluation};
use alignsim::run::config::BackboneKind;
use alignsim::run::config::{HumanConfig, RobotConfig};
use alignsim::train::Progress;
use alignsim::train::experiment::JointStart;
use alignsim::train::human::HumanRequest;
use alignsim::train::robot::RobotRequest;
use alignsim::vocab::choice::Choice;
use alignsim::vocab::phase::Phase;

use super::choice;

#[derive(Args)]
pub struct TrainArgs {
    #[command(subcommand)]
    branch: Branch,
}

#[derive(Subcommand)]
enum Branch {
    /// The robot branch: the paper's Perceiver (or the motion variant) on voxelised RGB-D.
    Robot(RobotArgs),
    /// The human branch: an image backbone's per-frame features (frozen, or trained end to
    /// end) into an LSTM head.
    Human(HumanArgs),
    /// Both branches together on paired episodes: CE_human + CE_robot - lambda S_soft.
    Joint(JointArgs),
}

#[derive(Args)]
pub struct ExperimentArgs {
    #[command(subcommand)]
    experiment: ExperimentCommand,
}

#[derive(Subcommand)]
enum ExperimentCommand {
    /// The same data, split and seeds: independently trained branches (two single-branch
    /// runs) vs joint training; per-class accuracy of both branches, S and agreement on the
    /// test pairs.
    JointVsIndependent(JointVsIndependentArgs),
    /// Both variants trained on one scene, evaluated on its test pairs and on another scene.
    CrossScene(CrossSceneArgs),
    /// A small target set alone vs target + synthetic (train-only), on the target's test pairs.
    Augment(AugmentArgs),
    /// Both variants trained on one scene or scene family, evaluated on its test pairs and on
    /// every pair of each held-out scene: one row per scene, both branches, S and agreement
    /// (`generalise.md` with its date, commit, machine and command).
    Generalise(GeneraliseArgs),
}

#[derive(Args)]
struct GeneraliseArgs {
    /// Paired dataset of the training scene or family (repeat for several folders).
    #[arg(long, required = true)]
    train: Vec<PathBuf>,
    /// A held-out scene's paired dataset as NAME=DIR (DIR alone names it by its folder);
    /// repeat for each held-out scene, and NAME=DIR for each of one scene's folders.
    #[arg(long = "held-out", required = true, value_name = "NAME=DIR")]
    held_out: Vec<String>,
    #[command(flatten)]
    experiment: ExperimentFlags,
}

/// `--held-out` values grouped by name, in the order first given.
fn held_out_sets(values: &[String]) -> anyhow::Result<Vec<alignsim::train::generalise::HeldOut>> {
    let mut sets: Vec<alignsim::train::generalise::HeldOut> = Vec::new();
    for value in values {
        let (name, dir) = match value.split_once('=') {
            Some((name, dir)) if !name.is_empty() && !dir.is_empty() => {
                (name.to_string(), PathBuf::from(dir))
            }
            Some(_) => anyhow::bail!("--held-out {value}: expected NAME=DIR or DIR"),
            None => {
                let dir = PathBuf::from(value);
                let name = dir
                    .file_name()
                    .map(|n| n.to_string_lossy().to_string())
                    .ok_or_else(|| anyhow::anyhow!("--held-out {value}: no folder name"))?;
                (name, dir)
            }
        };
        match sets.iter_mut().find(|s| s.name == name) {
            Some(set) => set.data.push(dir),
            None => sets.push(alignsim::train::generalise::HeldOut {
                name,
                data: vec![dir],
            }),
        }
    }
    Ok(sets)
}

/// When, where and how a results table was made: the date (UTC), the commit the binary was
/// built from (with `+changes` when its sources differed from it; `tools/build.rs`), the
/// machine and the exact command.
pub(super) fn provenance() -> Vec<String> {
    let commit = env!("ALIGNSIM_BUILD_COMMIT");
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let host = std::fs::read_to_string("/etc/hostname").unwrap_or_default();
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|info| {
            info.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "CPU model unknown".into());
    let command: Vec<String> = std::env::args().collect();
    vec![
        format!(
            "date: {}",
            jiff::Timestamp::now().strftime("%Y-%m-%d %H:%M UTC")
        ),
        format!("commit: {commit}"),
        format!(
            "machine: {} ({cpu}, {cores} cores, {} {})",
            host.trim(),
            std::env::consts::OS,
            std::env::consts::ARCH
        ),
        format!("command: `{}`", command.join(" ")),
    ]
}

#[derive(Args)]
struct AugmentArgs {
    /// The small target dataset (paired; repeat for several folders). Its pairs are split.
    #[arg(long, required = true)]
    target: Vec<PathBuf>,
    /// Synthetic paired data added to train only (generate it with `--oversample
    /// grasping=3,lifting=3` to oversample the scarce phases).
    #[arg(long, required = true)]
    synthetic: Vec<PathBuf>,
    /// The per-frame robot model each variant trains (RobotConfig TOML); default the
    /// quickstart's recipe (temporal variant, 4 epochs of 5000 draws).
    #[arg(long)]
    robot_config: Option<PathBuf>,
    #[command(flatten)]
    experiment: ExperimentFlags,
}

#[derive(Args)]
struct JointVsIndependentArgs {
    /// Paired dataset folder(s) (`generate --embodiment both`).
    #[arg(long, required = true)]
    data: Vec<PathBuf>,
    #[command(flatten)]
    experiment: ExperimentFlags,
}

/// What every experiment takes besides its data: the joint flags and the seeds.
#[derive(Args)]
struct ExperimentFlags {
    #[command(flatten)]
    flags: JointFlags,
    /// Seeds per variant (seed, seed + 1, ...; default 3). Seed k also splits with split seed
    /// `[split] seed + k`, and trains its own per-frame robot model on that split
    /// (`OUT/frames-split-SEED`, from the frames run's configuration).
    #[arg(long, default_value_t = 3)]
    seeds: usize,
    /// Keep one split (the config's) for every seed: only initialisation, order and dropout
    /// vary. Needed with init_human or init_robot runs, which were trained on one split.
    #[arg(long)]
    same_split: bool,
    /// Where the joint variant's heads start: `fresh` seeded heads, or the `independent`
    /// variant's two single-branch runs of the same seed and split, fine-tuned jointly.
    #[arg(long, value_parser = choice::<JointStart>(), default_value = "fresh")]
    joint_start: JointStart,
}

impl ExperimentFlags {
    /// Both variants over the seeds on `data`, as the flags configure them.
    fn variants(
        &self,
        data: &[PathBuf],
    ) -> anyhow::Result<alignsim::train::experiment::JointVsIndependent> {
        Ok(alignsim::train::experiment::JointVsIndependent {
            data: data.to_vec(),
            out: self.flags.run.out.clone(),
            config: joint_config(&self.flags)?,
            seeds: self.seeds,
            cache_dir: self.flags.run.cache.clone(),
            provenance: provenance(),
            vary_split: !self.same_split,
            joint_start: self.joint_start,
        })
    }
}

#[derive(Args)]
struct CrossSceneArgs {
    /// Paired dataset of the training scene (repeat for several folders).
    #[arg(long, required = true)]
    train: Vec<PathBuf>,
    /// Paired dataset of the other scene, evaluated whole.
    #[arg(long, required = true)]
    test: Vec<PathBuf>,
    #[command(flatten)]
    experiment: ExperimentFlags,
}

/// Prints an experiment table's headline rows and where it is.
fn print_table(table: &alignsim::train::experiment::ExperimentTable, file: &std::path::Path) {
    println!(
        "{} ({} seeds, lambda {}, {} test pairs):",
        table.experiment, table.seeds, table.lambda, table.test_pairs
    );
    for name in [
        "alignment_score",
        "agreement",
        "human frame_accuracy",
        "robot frame_accuracy",
    ] {
        let cells: Vec<String> = table
            .columns
            .iter()
            .map(|c| {
                table.metrics[name]
                    .get(c)
                    .map_or(format!("{c} -"), |s| format!("{c} {}", s.cell()))
            })
            .collect();
        println!("  {name:<22} {}", cells.join("  "));
    }
    println!("table: {}", file.display());
}

/// Prints a generalisation table's headline per row and where it is.
fn print_generalise(table: &alignsim::train::generalise::GeneraliseTable, file: &std::path::Path) {
    println!(
        "generalise ({} seeds, lambda {}):",
        table.seeds, table.lambda
    );
    for row in &table.rows {
        let cell = |m: &str| {
            row.metrics
                .get(m)
                .map_or("-".to_string(), |s| format!("{:.3}", s.mean))
        };
        println!(
            "  {} on {} ({} pairs): robot {} (macro {}), human {} (macro {}), S {}, agreement {}",
            row.variant,
            row.set,
            row.pairs,
            cell("robot frame_accuracy"),
            cell("robot macro_accuracy"),
            cell("human frame_accuracy"),
            cell("human macro_accuracy"),
            cell("alignment_score"),
            cell("agreement")
        );
    }
    println!("table: {}", file.display());
}

pub fn experiment(args: &ExperimentArgs) -> anyhow::Result<ExitCode> {
    use alignsim::train::experiment::{self, CrossScene};
    let terminal = std::io::stderr().is_terminal();
    let bar = ProgressBar::hidden();
    let mut report = reporter(&bar, terminal);
    match &args.experiment {
        ExperimentCommand::JointVsIndependent(a) => {
            super::prepare_lerobot(&a.data)?;
            let request = a.experiment.variants(&a.data)?;
            let table = experiment::joint_vs_independent(&request, &mut report)?;
            drop(report);
            print_table(&table, &request.out.join("joint_vs_independent.md"));
        }
        ExperimentCommand::CrossScene(a) => {
            super::prepare_lerobot(&a.train)?;
            super::prepare_lerobot(&a.test)?;
            let request = CrossScene {
                train: a.experiment.variants(&a.train)?,
                test: a.test.clone(),
            };
            let table = experiment::cross_scene(&request, &mut report)?;
            drop(report);
            print_table(&table, &request.train.out.join("cross_scene.md"));
        }
        ExperimentCommand::Augment(a) => {
            super::prepare_lerobot(&a.target)?;
            super::prepare_lerobot(&a.synthetic)?;
            let variants = a.experiment.variants(&a.target)?;
            let robot = match &a.robot_config {
                Some(path) => RobotConfig::load(path)?,
                None => RobotConfig::motion_recipe(variants.config.train.seed, 4, 5000),
            };
            let request = experiment::Augment {
                target: variants.data,
                synthetic: a.synthetic.clone(),
                out: variants.out,
                config: variants.config,
                robot,
                seeds: variants.seeds,
                cache_dir: variants.cache_dir,
                provenance: variants.provenance,
                vary_split: variants.vary_split,
            };
            let table = experiment::augment(&request, &mut report)?;
            drop(report);
            print_table(&table, &request.out.join("augment.md"));
        }
        ExperimentCommand::Generalise(a) => {
            let held_out = held_out_sets(&a.held_out)?;
            super::prepare_lerobot(&a.train)?;
            for set in &held_out {
                super::prepare_lerobot(&set.data)?;
            }
            let request = alignsim::train::generalise::Generalise {
                train: a.experiment.variants(&a.train)?,
                held_out,
            };
            let table = alignsim::train::generalise::generalise(&request, &mut report)?;
            drop(report);
            print_generalise(&table, &request.train.out.join("generalise.md"));
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// The flags `train robot`, `train human` and `train joint` share (and the experiments,
/// through the joint flags), over the config file's values.
#[derive(Args)]
struct RunFlags {
    /// Run folder to create (or continue with --resume); an experiment's output folder.
    #[arg(long)]
    out: PathBuf,
    /// TOML file with the branch's tables ([data], [split], [train] and the model's; every
    /// default is stated in src/run/config.rs); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Maximum epochs (default 150 for robot runs, 500 for human and joint ones; with
    /// --resume, a larger value extends the run).
    #[arg(long)]
    epochs: Option<usize>,
    /// Seed of initialisation, sampling and dropout (the split has its own, [split] seed).
    #[arg(long)]
    seed: Option<u64>,
    /// Items per optimiser step: frames for a per-frame robot run (default 60, the paper's),
    /// sequences or pairs otherwise (default 16).
    #[arg(long)]
    batch_size: Option<usize>,
    /// What a train/val/test split keeps together (default episode: a robot episode and its
    /// human twin).
    #[arg(long, value_parser = choice::<SplitBy>())]
    split_by: Option<SplitBy>,
    /// Where the model trains (default cpu).
    #[arg(long, value_parser = choice::<DeviceChoice>())]
    device: Option<DeviceChoice>,
    /// Continue a stopped run from its last finished epoch.
    #[arg(long)]
    resume: bool,
    /// Cache folder shared by runs: voxelised frames and frame features, keyed by the files'
    /// contents and the settings that make them.
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Per-source sampling weights in training, e.g. `rh20t=1,synthetic=0.5` (default: every
    /// sample alike; kinds synthetic, rh20t, lerobot). --data takes alignsim folders,
    /// rh20t:ROOT[:labels=DIR][:camera=SERIAL] and lerobot:LRDIR (a LeRobot v3 dataset).
    #[arg(long, value_parser = parse_mix)]
    mix: Option<Mix>,
}

impl RunFlags {
    /// The shared flags over a configuration's train settings, data options and split.
    fn apply(
        &self,
        t: &mut alignsim::run::config::TrainSettings,
        data: &mut alignsim::data::index::IndexOptions,
        split: &mut alignsim::data::SplitConfig,
    ) {
        if let Some(e) = self.epochs {
            t.epochs = e;
        }
        if let Some(s) = self.seed {
            t.seed = s;
        }
        if let Some(b) = self.batch_size {
            t.batch_size = b;
        }
        if let Some(d) = self.device {
            t.device = d;
        }
        if let Some(mix) = &self.mix {
            data.mix = mix.clone();
        }
        if let Some(s) = self.split_by {
            split.split_by = s;
        }
    }
}

#[derive(Args)]
struct JointArgs {
    /// Dataset folder holding both embodiments (`generate --embodiment both`); repeat for
    /// several.
    #[arg(long, required = true)]
    data: Vec<PathBuf>,
    #[command(flatten)]
    flags: JointFlags,
}

/// The joint run's flags besides its data.
#[derive(Args)]
struct JointFlags {
    #[command(flatten)]
    run: RunFlags,
    /// Weight of the alignment term (default 1).
    #[arg(long = "lambda")]
    lambda: Option<f64>,
    /// Where each pair's common timeline comes from (default progress).
    #[arg(long, value_parser = choice::<AlignmentMethod>())]
    alignment: Option<AlignmentMethod>,
    /// Start the human branch from this human run (its backbone and head).
    #[arg(long)]
    init_human: Option<PathBuf>,
    /// Start the robot branch from this robot sequence run (its frames run and head).
    #[arg(long)]
    init_robot: Option<PathBuf>,
    /// The per-frame robot run whose frozen Perceiver features the robot head reads.
    #[arg(long)]
    frames_run: Option<PathBuf>,
    /// Frozen human backbone (default mobilenet_v2).
    #[arg(long, value_parser = choice::<BackboneKind>())]
    backbone: Option<BackboneKind>,
    /// Human backbone weights (safetensors or .pth).
    #[arg(long)]
    backbone_weights: Option<PathBuf>,
}

#[derive(Args)]
struct HumanArgs {
    /// Dataset folder; repeat for several. Human episodes (`..._human`) are used.
    #[arg(long, required = true)]
    data: Vec<PathBuf>,
    #[command(flatten)]
    run: RunFlags,
    /// Image backbone (default mobilenet_v2, frozen).
    #[arg(long, value_parser = choice::<BackboneKind>())]
    backbone: Option<BackboneKind>,
    /// Square input side in pixels (default 224; 64 for small-cnn).
    #[arg(long)]
    image_size: Option<u32>,
    /// Another camera (serial) whose frame at the same moment the frozen backbone also sees;
    /// the head gets its features after the labelled camera's. Repeat for several; replaces
    /// the config's `[backbone] extra_cameras`.
    #[arg(long = "extra-camera", value_name = "SERIAL")]
    extra_cameras: Vec<String>,
    /// How a frozen backbone's last feature map becomes a vector (default average, the
    /// paper's); replaces the config's `[backbone] pool`.
    #[arg(long, value_parser = choice::<Pool>())]
    pool: Option<Pool>,
    /// PreciseBN for an end-to-end backbone: recompute its BatchNorm running statistics over
    /// the train batches after each epoch, with that epoch's weights (the config's
    /// `[backbone] precise_bn = true`).
    #[arg(long)]
    precise_bn: bool,
    /// Motion features after each view's backbone features (frozen, or trained end to end):
    /// block-wise optical flow against the previous frame over a COLSxROWS grid, e.g. 16x9 (the
    /// config's `[backbone] motion_grid = [cols, rows]`).
    #[arg(long, value_name = "COLSxROWS", value_parser = parse_grid)]
    motion_grid: Option<[u32; 2]>,
    /// Augmented views of every train episode (a random crop and colour jitter per episode
    /// and view; frozen backbones): each epoch trains on the clean frames or one view (the
    /// config's `[backbone] augment = { views = N }`, whose other fields give the ranges).
    #[arg(long, value_name = "N")]
    augment_views: Option<usize>,
    /// Backbone weights (safetensors or a PyTorch .pth such as torchvision's resnet18-*.pth).
    #[arg(long)]
    backbone_weights: Option<PathBuf>,
}

#[derive(Args)]
struct RobotArgs {
    /// Dataset folder (alignsim output or an RH20T configuration folder); repeat for several.
    #[arg(long, required = true)]
    data: Vec<PathBuf>,
    #[command(flatten)]
    run: RunFlags,
    /// How training draws its frames (default uniform).
    #[arg(long, value_parser = choice::<SamplerKind>())]
    sampler: Option<SamplerKind>,
    /// Draws per epoch (default: one pass over the training frames).
    #[arg(long)]
    samples_per_epoch: Option<usize>,
}

pub fn train(args: &TrainArgs) -> anyhow::Result<ExitCode> {
    match &args.branch {
        Branch::Robot(args) => train_robot(args),
        Branch::Human(args) => train_human(args),
        Branch::Joint(args) => train_joint(args),
    }
}

fn train_joint(args: &JointArgs) -> anyhow::Result<ExitCode> {
    super::prepare_lerobot(&args.data)?;
    let flags = &args.flags;
    let config = joint_config(flags)?;
    let request = alignsim::train::joint::JointRequest {
        data: args.data.clone(),
        out: flags.run.out.clone(),
        config,
        resume: flags.run.resume,
        cache_dir: flags.run.cache.clone(),
    };
    let terminal = std::io::stderr().is_terminal();
    let bar = ProgressBar::hidden();
    let mut report = reporter(&bar, terminal);
    let state = alignsim::train::joint::train_joint(&request, &mut report)?;
    finished(&flags.run.out, &state)
}

/// The joint configuration: the config file (or defaults) with the flags over it.
fn joint_config(args: &JointFlags) -> anyhow::Result<alignsim::run::config::JointConfig> {
    use alignsim::run::config::JointConfig;
    let mut config = match &args.run.config {
        Some(path) => JointConfig::load(path)?,
        None => JointConfig::default(),
    };
    if let Some(l) = args.lambda {
        config.lambda = l;
    }
    if let Some(a) = args.alignment {
        config.alignment = a;
    }
    if let Some(r) = &args.init_human {
        config.init_human = Some(r.clone());
    }
    if let Some(r) = &args.init_robot {
        config.init_robot = Some(r.clone());
    }
    if let Some(r) = &args.frames_run {
        config.robot.frames_run = Some(r.clone());
    }
    if let Some(b) = args.backbone {
        config.human.backbone.kind = b;
    }
    if let Some(w) = &args.backbone_weights {
        config.human.backbone.weights = Some(w.clone());
    }
    args.run
        .apply(&mut config.train, &mut config.data, &mut config.split);
    Ok(config)
}

fn parse_mix(text: &str) -> Result<Mix, String> {
    Mix::parse(text).map_err(|e| e.to_string())
}

fn finished(out: &std::path::Path, state: &alignsim::run::RunState) -> anyhow::Result<ExitCode> {
    eprintln!(
        "run {}: {} epochs, best epoch {} (val loss {:.4})",
        out.display(),
        state.epochs_done,
        state.best_epoch,
        state.best_val_loss
    );
    Ok(ExitCode::SUCCESS)
}

/// `COLSxROWS` (e.g. `8x6`) as `[cols, rows]`.
fn parse_grid(value: &str) -> Result<[u32; 2], String> {
    let parsed = value
        .split_once(['x', 'X'])
        .and_then(|(c, r)| Some([c.trim().parse().ok()?, r.trim().parse().ok()?]));
    parsed.ok_or_else(|| format!("expected COLSxROWS such as 8x6, got {value:?}"))
}

fn train_human(args: &HumanArgs) -> anyhow::Result<ExitCode> {
    super::prepare_lerobot(&args.data)?;
    let mut config = match &args.run.config {
        Some(path) => HumanConfig::load(path)?,
        None => HumanConfig::default(),
    };
    if let Some(b) = args.backbone {
        config.backbone.kind = b;
    }
    if let Some(size) = args.image_size {
        config.backbone.image_size = Some(size);
    }
    if !args.extra_cameras.is_empty() {
        config
            .backbone
            .extra_cameras
            .clone_from(&args.extra_cameras);
    }
    if let Some(pool) = args.pool {
        config.backbone.pool = pool;
    }
    if args.precise_bn {
        config.backbone.precise_bn = true;
    }
    if let Some(grid) = args.motion_grid {
        config.backbone.motion_grid = Some(grid);
    }
    if let Some(views) = args.augment_views {
        config.backbone.augment.views = views;
    }
    if let Some(w) = &args.backbone_weights {
        config.backbone.weights = Some(w.clone());
    }
    args.run
        .apply(&mut config.train, &mut config.data, &mut config.split);
    let request = HumanRequest {
        data: args.data.clone(),
        out: args.run.out.clone(),
        config,
        resume: args.run.resume,
        cache_dir: args.run.cache.clone(),
    };
    let terminal = std::io::stderr().is_terminal();
    let bar = ProgressBar::hidden();
    let mut report = reporter(&bar, terminal);
    let state = alignsim::train::human::train_human(&request, &mut report)?;
    finished(&args.run.out, &state)
}

fn train_robot(args: &RobotArgs) -> anyhow::Result<ExitCode> {
    super::prepare_lerobot(&args.data)?;
    let mut config = match &args.run.config {
        Some(path) => RobotConfig::load(path)?,
        None => RobotConfig::default(),
    };
    args.run
        .apply(&mut config.train, &mut config.data, &mut config.split);
    let t = &mut config.train;
    if let Some(n) = args.samples_per_epoch {
        t.samples_per_epoch = Some(n);
    }
    if let Some(s) = args.sampler {
        t.sampler = s;
    }
    let request = RobotRequest {
        data: args.data.clone(),
        out: args.run.out.clone(),
        config,
        resume: args.run.resume,
        cache_dir: args.run.cache.clone(),
    };
    let terminal = std::io::stderr().is_terminal();
    let bar = ProgressBar::hidden();
    let mut report = reporter(&bar, terminal);
    let state = alignsim::train::train_robot(&request, &mut report)?;
    finished(&args.run.out, &state)
}

/// Progress of a training loop: a bar per epoch (and for frame features) on a terminal, plain
/// lines otherwise.
pub fn reporter(bar: &ProgressBar, terminal: bool) -> impl FnMut(Progress) + '_ {
    move |p: Progress| match p {
        Progress::Info(message) => {
            bar.suspend(|| eprintln!("{message}"));
        }
        Progress::EpochStart {
            epoch,
            epochs,
            batches,
        } => {
            if terminal {
                bar.set_draw_target(indicatif::ProgressDrawTarget::stderr());
                bar.set_style(
                    ProgressStyle::with_template(
                        "epoch {prefix} {bar:30} {pos}/{len} batches  {msg}  {elapsed_precise}",
                    )
                    .expect("valid template"),
                );
                bar.set_prefix(format!("{epoch}/{epochs}"));
                bar.set_length(batches as u64);
                bar.set_position(0);
            }
        }
        Progress::Batch { batch, loss, .. } => {
            bar.set_position(batch as u64);
            bar.set_message(format!("loss {loss:.4}"));
        }
        Progress::Validating { batch, batches } => {
            bar.set_message(format!("validating {batch}/{batches}"));
        }
        Progress::Statistics { batch, batches } => {
            bar.set_message(format!("BatchNorm statistics {batch}/{batches}"));
        }
        Progress::Features { batch, batches } => {
            count_batches(bar, terminal, "frame features", batch, batches);
        }
        Progress::Evaluating { batch, batches } => {
            count_batches(bar, terminal, "evaluating", batch, batches);
        }
        Progress::EpochEnd(m) => {
            bar.finish_and_clear();
            eprintln!(
                "epoch {:>3}: train loss {:.4} acc {:.3} | val loss {:.4} acc {:.3} macro {:.3} | lr {:.1e} | {:.0} s{}",
                m.epoch,
                m.train_loss,
                m.train_accuracy,
                m.val_loss,
                m.val_accuracy,
                m.val_macro_accuracy,
                m.lr,
                m.seconds,
                if m.best { "  (best)" } else { "" }
            );
        }
    }
}

/// Batch `batch` of `batches` of one pass (frame features, evaluation): a bar on a terminal,
/// a line every tenth otherwise.
fn count_batches(bar: &ProgressBar, terminal: bool, what: &str, batch: usize, batches: usize) {
    if terminal {
        if batch == 1 {
            bar.set_draw_target(indicatif::ProgressDrawTarget::stderr());
            bar.set_style(
                ProgressStyle::with_template(&format!(
                    "{what} {{bar:30}} {{pos}}/{{len}} batches  {{elapsed_precise}}"
                ))
                .expect("valid template"),
            );
            bar.set_length(batches as u64);
        }
        bar.set_position(batch as u64);
        if batch == batches {
            bar.finish_and_clear();
        }
    } else if batch == batches || (batch * 10 / batches) != ((batch - 1) * 10 / batches) {
        eprintln!("{what}: {batch}/{batches} batches");
    }
}

#[derive(Args)]
pub struct EvalArgs {
    /// A run folder written by `alignsim train`.
    #[arg(long)]
    run: PathBuf,
    /// Dataset folder(s); by default the run's own data roots.
    #[arg(long)]
    data: Vec<PathBuf>,
    /// Which episodes: the run's test or val split, or every episode of --data (use `all` for
    /// data the run never saw, such as another scene).
    #[arg(long, value_parser = choice::<EvalSplit>(), default_value = "test")]
    split: EvalSplit,
    /// Print the evaluation as JSON on stdout.
    #[arg(long)]
    json: bool,
    /// Where a single branch's model runs.
    #[arg(long, value_parser = choice::<DeviceChoice>(), default_value = "cpu")]
    device: DeviceChoice,
    /// Voxel cache folder (as for `train robot --cache`).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Also write every frame's prediction as CSV (root, episode, frame, label, predicted, one
    /// probability column per class; a joint run's rows lead with `branch`, human or robot).
    #[arg(long, value_name = "FILE")]
    predictions: Option<PathBuf>,
}

pub fn eval(args: &EvalArgs) -> anyhow::Result<ExitCode> {
    let data = evaluate::run_data(&args.run, &args.data)?;
    super::prepare_lerobot(&data)?;
    let request = EvalRequest {
        run: args.run.clone(),
        data,
        split: args.split,
        device: args.device,
        cache: args.cache.clone(),
        predictions: args.predictions.clone(),
    };
    let bar = ProgressBar::hidden();
    let mut report = reporter(&bar, std::io::stderr().is_terminal());
    let evaluation = evaluate::evaluate(&request, &mut report)?;
    drop(report);
    bar.finish_and_clear();
    for warning in evaluation.warnings() {
        eprintln!("warning: {warning}");
    }
    let split_name = args.split.choice_name();
    match evaluation {
        RunEvaluation::Branch { json, .. } | RunEvaluation::Joint { json, .. } if args.json => {
            println!("{json}");
        }
        RunEvaluation::Branch { report, files, .. } => {
            print_branch(&report, split_name);
            println!("report: {}", files.report.display());
        }
        RunEvaluation::Joint { result, files, .. } => {
            print_joint(&result.evaluation, split_name);
            println!("report: {}", files.report.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// A single branch's evaluation on the terminal.
fn print_branch(report: &evaluate::BranchReport, split_name: &str) {
    let evaluation = &report.evaluation;
    println!(
        "{} frames of {} episodes ({split_name}): frame accuracy {:.4}, macro accuracy {:.4}",
        evaluation.frames, report.episodes, evaluation.frame_accuracy, evaluation.macro_accuracy
    );
    for phase in Phase::ALL {
        if let Some(a) = evaluation.per_class_accuracy.get(phase.name()) {
            let near = report.segments.tolerant_per_class_accuracy[phase.name()];
            println!("  {:<13} {a:.4}  (within a frame {near:.4})", phase.name());
        }
    }
    let s = &report.segments;
    println!(
        "within a frame of a label: {:.4}; edit score {:.4}; segmental F1@0.10/0.25/0.50 \
         {:.4} / {:.4} / {:.4}",
        s.tolerant_accuracy, s.edit_score, s.f1_at["0.10"], s.f1_at["0.25"], s.f1_at["0.50"]
    );
}

/// A joint run's evaluation on the terminal: the alignment on the pairs, then both branches.
fn print_joint(evaluation: &alignsim::eval::joint::JointEvaluation, split_name: &str) {
    let s = &evaluation.scores;
    println!(
        "{} pairs ({split_name}, {:?} alignment, {} steps): alignment score {:.4}, soft {:.4}, \
         agreement {:.4}",
        evaluation.pairs,
        evaluation.alignment,
        s.steps,
        s.alignment_score,
        s.alignment_soft,
        s.agreement
    );
    if let Some(d) = &evaluation.dtw_error {
        println!(
            "  DTW on the predictions vs that timeline: {:.2} robot frames on average ({:.1} % \
             of a sequence), worst {}",
            d.mean_robot_frames,
            100.0 * d.mean_fraction_of_length,
            d.worst_robot_frames
        );
    }
    for (name, e) in [("human", &evaluation.human), ("robot", &evaluation.robot)] {
        println!(
            "  {name}: {} frames, frame accuracy {:.4}, macro accuracy {:.4}",
            e.frames, e.frame_accuracy, e.macro_accuracy
        );
    }
}

#[derive(Args)]
pub struct SweepArgs {
    /// Sweep file: `data = [...]`, optional `cache`, a `[base]` human configuration, a
    /// `[grid]` of hidden / lr / batch_size / layers lists and optional `[[variants]]` (a
    /// `name` and any keys laid over `[base]`).
    #[arg(long)]
    config: PathBuf,
    /// Folder for the runs (`run-NNN`), `sweep.json` and `sweep.md`; run again to continue.
    #[arg(long)]
    out: PathBuf,
}

pub fn sweep(args: &SweepArgs) -> anyhow::Result<ExitCode> {
    let config = alignsim::train::sweep::SweepConfig::load(&args.config)?;
    let terminal = std::io::stderr().is_terminal();
    let bar = ProgressBar::hidden();
    let mut report = reporter(&bar, terminal);
    let result = alignsim::train::sweep::run_sweep(&config, &args.out, &provenance(), &mut report)?;
    print!("{}", alignsim::train::sweep::markdown(&result));
    eprintln!(
        "table in {} and {}",
        args.out.join("sweep.md").display(),
        args.out.join("sweep.json").display()
    );
    Ok(ExitCode::SUCCESS)
}
