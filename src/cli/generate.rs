//! `alignsim generate`, `merge`, `inspect` and `verify`: writing and checking episode folders.

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use alignsim::formats::episode::manifest::sha256_hex;
use alignsim::formats::episode::write::DepthVideoError;
use alignsim::formats::episode::{Dataset, ImageFormat, Manifest, Shard, layout};
use alignsim::generate::{self, GenerateOptions, Progress};
use alignsim::{Embodiment, FrameSampling, Phase, Scene};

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

#[derive(Serialize, Default)]
struct EmbodimentSummary {
    episodes: usize,
    successes: usize,
    success_rate: f64,
    frames: usize,
    phase_frames: BTreeMap<String, usize>,
}

#[derive(Serialize)]
struct Inspection {
    dir: String,
    episodes: usize,
    success_rate: f64,
    robot: EmbodimentSummary,
    human: EmbodimentSummary,
    cameras: Vec<String>,
    resolution: Option<[u32; 2]>,
    pairs: usize,
    /// Over every camera of every episode stored as video: what its depth video loses.
    video_depth_error: Option<DepthVideoError>,
    /// `lerobot_import.json` of a folder written by `alignsim import lerobot`.
    imported: Option<serde_json::Value>,
    problems: Vec<String>,
}

/// An episode's camera streams against its labels, each other and the calibration; the
/// cameras and resolution seen so far are updated.
fn check_cameras(
    name: &str,
    episode: &alignsim::formats::episode::Episode,
    cameras: &mut Vec<String>,
    resolution: &mut Option<[u32; 2]>,
    problems: &mut Vec<String>,
) {
    for camera in &episode.cameras {
        if !cameras.contains(&camera.serial) {
            cameras.push(camera.serial.clone());
        }
        if camera.color.len() != episode.labels.len() {
            problems.push(format!(
                "{name}: cam_{} has {} colour frames, labels.csv {} rows",
                camera.serial,
                camera.color.len(),
                episode.labels.len()
            ));
        }
        if camera.depth.len() != camera.color.len() {
            problems.push(format!(
                "{name}: cam_{} has {} depth and {} colour frames",
                camera.serial,
                camera.depth.len(),
                camera.color.len()
            ));
        }
        if camera.intrinsics.is_none() {
            problems.push(format!(
                "{name}: cam_{}: no intrinsics in calib",
                camera.serial
            ));
        }
        match *resolution {
            None => *resolution = Some([camera.width, camera.height]),
            Some(r) if r != [camera.width, camera.height] => problems.push(format!(
                "{name}: cam_{} is {}x{}, others {}x{}",
                camera.serial, camera.width, camera.height, r[0], r[1]
            )),
            _ => {}
        }
    }
}

/// `inspect`'s text form.
fn print_inspection(report: &Inspection) {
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
    let dataset = Dataset::open(&args.dir)?;
    let mut problems = Vec::new();
    let import_path = args
        .dir
        .join(alignsim::formats::lerobot::import::IMPORT_FILE);
    let imported: Option<serde_json::Value> = if import_path.exists() {
        Some(serde_json::from_slice(&std::fs::read(&import_path)?)?)
    } else {
        None
    };
    if dataset.manifest.is_none() && imported.is_none() {
        problems.push(format!(
            "no {} (not written by alignsim, or the job did not finish)",
            layout::MANIFEST_FILE
        ));
    }
    for entry in std::fs::read_dir(&args.dir)?.flatten() {
        let name = entry.file_name().to_string_lossy().to_string();
        if name.starts_with(layout::PARTIAL_PREFIX) {
            problems.push(format!(
                "{name}: an unfinished episode (run generate --resume)"
            ));
        }
    }
    let mut summaries: BTreeMap<Embodiment, EmbodimentSummary> = BTreeMap::new();
    let mut cameras: Vec<String> = Vec::new();
    let mut resolution = None;
    let mut video_depth_error: Option<DepthVideoError> = None;
    for (name, parsed) in &dataset.episodes {
        let episode = match dataset.open_episode(name) {
            Ok(e) => e,
            Err(e) => {
                problems.push(e.to_string());
                continue;
            }
        };
        let embodiment = if parsed.human {
            Embodiment::Human
        } else {
            Embodiment::Robot
        };
        let summary = summaries.entry(embodiment).or_default();
        summary.episodes += 1;
        let recorded = &episode.metadata["alignsim"]["video"]["depth_error"];
        if !recorded.is_null() {
            match serde_json::from_value::<BTreeMap<String, DepthVideoError>>(recorded.clone()) {
                Ok(per_camera) => {
                    for error in per_camera.into_values() {
                        video_depth_error =
                            Some(video_depth_error.unwrap_or_default().merged(error));
                    }
                }
                Err(e) => problems.push(format!("{name}: alignsim.video.depth_error: {e}")),
            }
        }
        let success = episode.metadata["alignsim"]["success"]
            .as_bool()
            .or_else(|| episode.metadata["rating"].as_u64().map(|r| r >= 2));
        match success {
            Some(true) => summary.successes += 1,
            Some(false) => {}
            // A LeRobot dataset need not say; the import records none then.
            None if imported.is_some() => {}
            None => problems.push(format!("{name}: metadata says nothing about success")),
        }
        summary.frames += episode.labels.len();
        for (_, label) in &episode.labels {
            if let Some(phase) = label {
                *summary
                    .phase_frames
                    .entry(phase.name().to_string())
                    .or_insert(0) += 1;
            }
        }
        check_cameras(name, &episode, &mut cameras, &mut resolution, &mut problems);
    }
    for summary in summaries.values_mut() {
        summary.success_rate = summary.successes as f64 / summary.episodes.max(1) as f64;
        for phase in Phase::ALL {
            summary
                .phase_frames
                .entry(phase.name().to_string())
                .or_insert(0);
        }
    }
    let episodes: usize = summaries.values().map(|s| s.episodes).sum();
    let successes: usize = summaries.values().map(|s| s.successes).sum();
    let report = Inspection {
        dir: args.dir.display().to_string(),
        episodes,
        success_rate: successes as f64 / episodes.max(1) as f64,
        robot: summaries.remove(&Embodiment::Robot).unwrap_or_default(),
        human: summaries.remove(&Embodiment::Human).unwrap_or_default(),
        cameras,
        resolution,
        pairs: dataset.pairs().len(),
        video_depth_error,
        imported,
        problems,
    };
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
