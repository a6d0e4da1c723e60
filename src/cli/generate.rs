//! `alignsim generate`, `merge`, `inspect` and `verify`: writing and checking episode folders.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use alignsim::formats::episode::manifest::sha256_hex;
use alignsim::formats::episode::{ImageFormat, Manifest, Shard, layout};
use alignsim::generate::{self, GenerateOptions, Progress};
use alignsim::{FrameSampling, Phase, Scene};

use super::EmbodimentChoice;

#[derive(Args)]
pub struct GenerateArgs {
    /// Scene file (TOML), e.g. `scenes/pick_place.toml`.
    #[arg(long)]
    pub scene: PathBuf,
    /// Episode pairs to write (each a robot and a human demonstration of one sampled layout).
    #[arg(long, default_value_t = 1)]
    pub episodes: u64,
    /// Job seed; every episode's layout, motion and appearance derive from (seed, episode).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Dataset folder to create (RH20T's layout, `manifest.json` written last).
    #[arg(long)]
    pub out: PathBuf,
    /// Whose demonstrations to write: the robot's, the human's, or both (the pair).
    #[arg(long, value_enum, default_value_t = EmbodimentChoice::Both)]
    pub embodiment: EmbodimentChoice,
    /// Parallel workers (default: one per core). Output does not depend on it.
    #[arg(long)]
    pub workers: Option<usize>,
    /// `I/N`: write only episodes e with e % N == I; `auto`: from SLURM_ARRAY_TASK_ID /
    /// SLURM_ARRAY_TASK_COUNT, or JOB_COMPLETION_INDEX with ALIGNSIM_SHARD_COUNT.
    #[arg(long)]
    pub shard: Option<String>,
    /// Finish an interrupted job in OUT (same settings); the result is byte-identical.
    #[arg(long)]
    pub resume: bool,
    /// Colour frames as JPEG (RH20T's extracted layout) or lossless PNG; depth is always PNG.
    #[arg(long, value_enum, default_value_t = FormatChoice::Jpg)]
    pub image_format: FormatChoice,
    /// Per camera, H.264 `color.mp4` and two-plane `depth.mp4` (RH20T's raw-release
    /// encoding) instead of per-frame files: far smaller, depth lossy (each episode's
    /// metadata records its measured depth error).
    #[arg(long, conflicts_with = "image_format")]
    pub video: bool,
    /// `PHASE=F,...`: record F times the frames inside those phases, e.g. `grasping=3,lifting=3`.
    #[arg(long)]
    pub oversample: Option<String>,
    /// Replace failed episodes (object dropped) with fresh seeds, up to 10 attempts.
    #[arg(long)]
    pub retry_failed: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum FormatChoice {
    Jpg,
    Png,
}

/// Parses `grasping=3,lifting=2.5`.
pub fn parse_oversample(text: &str) -> anyhow::Result<FrameSampling> {
    let mut sampling = FrameSampling::default();
    for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let (name, factor) = part
            .split_once('=')
            .with_context(|| format!("--oversample {part:?}: expected PHASE=FACTOR"))?;
        let phase: Phase = name
            .parse()
            .with_context(|| format!("--oversample {part:?}"))?;
        let factor: f64 = factor
            .trim()
            .parse()
            .with_context(|| format!("--oversample {part:?}: {factor:?} is not a number"))?;
        sampling.factors[phase.index()] = factor;
    }
    Ok(sampling)
}

/// Parses `I/N` or `auto`.
pub fn parse_shard(text: &str) -> anyhow::Result<Shard> {
    let env = |name: &str| {
        std::env::var(name)
            .ok()
            .and_then(|v| v.trim().parse::<u64>().ok())
    };
    let (index, count) = if text == "auto" {
        if let (Some(id), Some(count)) = (env("SLURM_ARRAY_TASK_ID"), env("SLURM_ARRAY_TASK_COUNT"))
        {
            (id - env("SLURM_ARRAY_TASK_MIN").unwrap_or(0).min(id), count)
        } else if let (Some(id), Some(count)) =
            (env("JOB_COMPLETION_INDEX"), env("ALIGNSIM_SHARD_COUNT"))
        {
            (id, count)
        } else {
            bail!(
                "--shard auto: set SLURM_ARRAY_TASK_ID and SLURM_ARRAY_TASK_COUNT, or JOB_COMPLETION_INDEX and ALIGNSIM_SHARD_COUNT"
            );
        }
    } else {
        let (i, n) = text
            .split_once('/')
            .with_context(|| format!("--shard {text:?}: expected I/N or auto"))?;
        (
            i.trim()
                .parse()
                .with_context(|| format!("--shard {text:?}: I is not a number"))?,
            n.trim()
                .parse()
                .with_context(|| format!("--shard {text:?}: N is not a number"))?,
        )
    };
    if count == 0 || index >= count {
        bail!("--shard {text}: expected 0 <= I < N, got I = {index}, N = {count}");
    }
    Ok(Shard { index, count })
}

pub fn options(args: &GenerateArgs) -> anyhow::Result<GenerateOptions> {
    let scene = Scene::load(&args.scene)?;
    let bytes = std::fs::read(&args.scene)
        .with_context(|| format!("cannot read {}", args.scene.display()))?;
    let sampling = match &args.oversample {
        Some(text) => parse_oversample(text)?,
        None => FrameSampling::default(),
    };
    sampling
        .check(scene.ticks_per_frame())
        .map_err(|e| anyhow::anyhow!("--oversample: {e}"))?;
    Ok(GenerateOptions {
        scene_file: args.scene.display().to_string(),
        scene_sha256: sha256_hex(&bytes),
        scene,
        episodes: args.episodes,
        seed: args.seed,
        embodiments: args.embodiment.embodiments(),
        workers: args
            .workers
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get())),
        shard: args.shard.as_deref().map(parse_shard).transpose()?,
        resume: args.resume,
        image_format: match args.image_format {
            _ if args.video => ImageFormat::Mp4,
            FormatChoice::Jpg => ImageFormat::Jpg,
            FormatChoice::Png => ImageFormat::Png,
        },
        sampling,
        retry_failed: args.retry_failed,
    })
}

/// Generation progress: the bar on a terminal; without one (cluster logs, CI) the bar is
/// hidden and a line is logged every tenth of the pairs instead.
pub fn generation_reporter(bar: &ProgressBar) -> impl Fn(Progress) + Sync + '_ {
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:30} {pos}/{len} episode pairs  {msg}  {elapsed_precise}",
        )
        .expect("static template"),
    );
    let started = Instant::now();
    move |p: Progress| {
        let rate = p.frames_written as f64 / started.elapsed().as_secs_f64();
        bar.set_length(p.pairs_total as u64);
        bar.set_position(p.pairs_done as u64);
        bar.set_message(format!("{} frames, {rate:.1} frames/s", p.frames_written));
        if p.pairs_done == p.pairs_total {
            bar.finish_and_clear();
        }
        let tenth = (p.pairs_total / 10).max(1);
        if !std::io::stderr().is_terminal()
            && (p.pairs_done.is_multiple_of(tenth) || p.pairs_done == p.pairs_total)
        {
            eprintln!(
                "{}/{} episode pairs, {} frames, {rate:.1} frames/s",
                p.pairs_done, p.pairs_total, p.frames_written,
            );
        }
    }
}

/// Runs a generation job with a progress bar; returns the manifest and the frames/s written.
pub fn run_job(out: &Path, options: &GenerateOptions) -> anyhow::Result<(Manifest, usize, f64)> {
    let bar = ProgressBar::new(0);
    let started = Instant::now();
    let last = std::sync::Mutex::new(0usize);
    let show = generation_reporter(&bar);
    let report = |p: Progress| {
        *last.lock().expect("lock") = p.frames_written;
        show(p);
    };
    let manifest = generate::generate(out, options, &report)?;
    bar.finish_and_clear();
    let written = *last.lock().expect("lock");
    Ok((
        manifest,
        written,
        written as f64 / started.elapsed().as_secs_f64(),
    ))
}

pub fn run(args: &GenerateArgs) -> anyhow::Result<ExitCode> {
    let options = options(args)?;
    let started = Instant::now();
    let (manifest, frames, rate) = run_job(&args.out, &options)?;
    let wall = started.elapsed().as_secs_f64();
    eprintln!(
        "{}: {} episode pairs in {}, {frames} camera frames written in {wall:.1} s ({rate:.1} frames/s)",
        generate::manifest_name(options.shard),
        manifest.episodes.len(),
        args.out.display()
    );
    for embodiment in &options.embodiments {
        let (episodes, successes, frames, _) = manifest.totals(*embodiment);
        eprintln!("  {embodiment}: {successes}/{episodes} succeeded, {frames} frames");
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(Args)]
pub struct MergeArgs {
    /// The folder the shards wrote into.
    pub dir: PathBuf,
}

pub fn merge(args: &MergeArgs) -> anyhow::Result<ExitCode> {
    let manifest = generate::merge(&args.dir)?;
    eprintln!(
        "merged {} episode pairs into {}",
        manifest.episodes.len(),
        args.dir.join(layout::MANIFEST_FILE).display()
    );
    Ok(ExitCode::SUCCESS)
}

#[derive(Args)]
pub struct InspectArgs {
    /// A dataset folder written by `alignsim generate`.
    pub dir: PathBuf,
    /// Print the summary as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// `inspect`'s text form.
fn print_inspection(report: &alignsim::pipeline::inspect::Inspection) {
    println!(
        "{}: {} episodes ({} pairs), success rate {:.3}",
        report.dir, report.episodes, report.pairs, report.success_rate
    );
    if let Some(imported) = &report.imported {
        println!(
            "  imported from LeRobot {} ({}), labels from {}",
            imported["source"].as_str().unwrap_or("?"),
            imported["codebase_version"].as_str().unwrap_or("?"),
            imported["labels_from"].as_str().unwrap_or("?")
        );
    }
    if let Some([w, h]) = report.resolution {
        println!("  cameras {} at {w}x{h}", report.cameras.join(", "));
    }
    for (name, summary) in [("robot", &report.robot), ("human", &report.human)] {
        if summary.episodes == 0 {
            continue;
        }
        println!(
            "  {name}: {} episodes, {}/{} succeeded, {} frames",
            summary.episodes, summary.successes, summary.episodes, summary.frames
        );
        for phase in Phase::ALL {
            let n = summary.phase_frames[phase.name()];
            println!(
                "    {:13} {:7} ({:5.1} %)",
                phase.name(),
                n,
                100.0 * n as f64 / summary.frames.max(1) as f64
            );
        }
    }
    if let Some(e) = report.video_depth_error {
        let share = |n: u64| 100.0 * n as f64 / e.pixels.max(1) as f64;
        println!(
            "  stored as H.264 video; depth pixels exact {:.2} %, within 1 unit {:.3} %, \
             256+ units off {:.3} % (max {} units)",
            share(e.exact),
            share(e.within_1_unit),
            share(e.over_255_units),
            e.max_units
        );
    }
    for problem in &report.problems {
        println!("  problem: {problem}");
    }
}

pub fn inspect(args: &InspectArgs) -> anyhow::Result<ExitCode> {
    let report = alignsim::pipeline::inspect::inspect(&args.dir)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_inspection(&report);
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(Args)]
pub struct VerifyArgs {
    /// A dataset folder with its `manifest.json`.
    pub dir: PathBuf,
}

fn listed_tree(root: &Path, dir: &Path, out: &mut Vec<String>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        if path.is_dir() {
            listed_tree(root, &path, out);
        } else if let Ok(relative) = path.strip_prefix(root) {
            out.push(relative.to_string_lossy().replace('\\', "/"));
        }
    }
}

pub fn verify(args: &VerifyArgs) -> anyhow::Result<ExitCode> {
    let manifest_path = args.dir.join(layout::MANIFEST_FILE);
    let manifest = Manifest::read(&manifest_path)?;
    let mut problems = Vec::new();
    for (relative, expected) in &manifest.files {
        let path = args.dir.join(relative);
        match std::fs::read(&path) {
            Ok(bytes) if &sha256_hex(&bytes) == expected => {}
            Ok(_) => problems.push(format!("{relative}: content differs from the manifest")),
            Err(_) => problems.push(format!("{relative}: missing")),
        }
    }
    let mut on_disk = Vec::new();
    for pair in &manifest.episodes {
        listed_tree(
            &args.dir,
            &args.dir.join(layout::CALIB_DIR).join(&pair.calib),
            &mut on_disk,
        );
        for episode in &pair.episodes {
            listed_tree(&args.dir, &args.dir.join(&episode.dir), &mut on_disk);
        }
    }
    on_disk.sort();
    on_disk.dedup();
    for relative in on_disk {
        if !manifest.files.contains_key(&relative) {
            problems.push(format!("{relative}: not in the manifest"));
        }
    }
    if problems.is_empty() {
        println!(
            "{}: all {} files match the manifest",
            args.dir.display(),
            manifest.files.len()
        );
        Ok(ExitCode::SUCCESS)
    } else {
        for problem in &problems {
            println!("mismatch: {problem}");
        }
        println!(
            "{}: {} of {} files do not match",
            args.dir.display(),
            problems.len(),
            manifest.files.len()
        );
        Ok(ExitCode::FAILURE)
    }
}
