//! `alignsim rh20t inspect|extract`: the real RH20T dataset as released.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use alignsim::formats::rh20t::{self, Dataset, ReadOptions};

#[derive(Args)]
pub struct Rh20tArgs {
    #[command(subcommand)]
    command: Rh20tCommand,
}

#[derive(Subcommand)]
enum Rh20tCommand {
    /// Scenes, pairs, cameras, frames, resolution, label coverage per phase, and every problem
    /// found (file and reason).
    Inspect(InspectArgs),
    /// Decode the raw release (color.mp4, two-plane depth.mp4) into the extracted layout
    /// (color/<ts>.jpg, depth/<ts>.png), copying everything else.
    Extract(ExtractArgs),
}

#[derive(Args)]
struct InspectArgs {
    /// A folder of RH20T_cfgN/ folders, one configuration folder, or one scene folder.
    root: PathBuf,
    /// Upstream label CSVs (CAMERA_Labelled_{Robot|Human}_TTTT.csv) to join by timestamp.
    #[arg(long)]
    labels: Option<PathBuf>,
    /// A tree mirroring ROOT that holds the depth frames.
    #[arg(long)]
    depth_root: Option<PathBuf>,
    /// The labelled camera (default: 104122061850 where present, else the first serial).
    #[arg(long)]
    camera: Option<String>,
    /// Count demonstrations rated 0 or 1 (excluded by default).
    #[arg(long)]
    include_failed: bool,
    /// Print the summary as JSON (keys: scenes, pairs, cameras, frames, labelled_frames,
    /// phase_frames, problems, ...).
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct ExtractArgs {
    /// A folder of RH20T_cfgN/ folders, one configuration folder, or one scene folder.
    root: PathBuf,
    /// Where the extracted tree goes (mirrors ROOT; finished scenes are skipped on a rerun).
    #[arg(long)]
    out: PathBuf,
    /// A tree mirroring ROOT that holds depth.mp4 (or depth/) per camera.
    #[arg(long)]
    depth_root: Option<PathBuf>,
}

pub fn run(args: &Rh20tArgs) -> anyhow::Result<ExitCode> {
    match &args.command {
        Rh20tCommand::Inspect(a) => inspect(a),
        Rh20tCommand::Extract(a) => extract(a),
    }
}

fn inspect(args: &InspectArgs) -> anyhow::Result<ExitCode> {
    let options = ReadOptions {
        depth_root: args.depth_root.clone(),
        labels: args.labels.clone(),
        camera: args.camera.clone(),
        include_failed: args.include_failed,
    };
    let dataset = Dataset::open(&args.root, &options)?;
    let summary = dataset.inspection();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!("{}", summary.root);
    println!(
        "  {} scenes ({} excluded as failed), {} robot/human pairs, {} colour frames",
        summary.scenes, summary.excluded, summary.pairs, summary.frames
    );
    for (serial, sizes) in &summary.resolutions {
        let sizes: Vec<String> = sizes.iter().map(|[w, h]| format!("{w}x{h}")).collect();
        println!("  camera {serial}: {}", sizes.join(", "));
    }
    if args.labels.is_some() {
        println!(
            "  labels: {} files, {} labelled frames of camera {}",
            summary.label_files,
            summary.labelled_frames,
            summary
                .labelled_camera
                .as_deref()
                .unwrap_or("104122061850, else each scene's first")
        );
        for phase in alignsim::vocab::phase::Phase::ALL.map(|p| p.name()) {
            let count = summary.phase_frames.get(phase).copied().unwrap_or(0);
            let share = count as f64 / summary.labelled_frames.max(1) as f64;
            println!("    {phase:<12} {count:>7}  {:5.1} %", 100.0 * share);
        }
    }
    for scene in &summary.scene_list {
        let cams: Vec<String> = scene
            .cameras
            .iter()
            .map(|c| {
                format!(
                    "{} {}{} frames ({} depth)",
                    c.serial,
                    if c.video { "video, " } else { "" },
                    c.frames,
                    c.depth_frames
                )
            })
            .collect();
        println!(
            "  {}{}: {}",
            scene.name,
            if scene.excluded { " [excluded]" } else { "" },
            cams.join("; ")
        );
    }
    if summary.problems.is_empty() {
        println!("  no problems");
    } else {
        println!("  {} problems:", summary.problems.len());
        for problem in &summary.problems {
            println!("    {}: {}", problem.path, problem.reason);
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn extract(args: &ExtractArgs) -> anyhow::Result<ExitCode> {
    let bar = ProgressBar::new(0).with_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} scenes  {elapsed_precise}  {msg}")
            .expect("static template"),
    );
    let summary = rh20t::extract::extract(
        &args.root,
        args.depth_root.as_deref(),
        &args.out,
        &mut |i, n, name| {
            bar.set_length(n as u64);
            bar.set_position(i as u64);
            bar.set_message(name.to_string());
        },
    )
    .with_context(|| format!("extracting {}", args.root.display()))?;
    bar.finish_and_clear();
    println!(
        "extracted {} scenes ({} already there): {} colour, {} depth frames -> {}",
        summary.scenes,
        summary.skipped,
        summary.color_frames,
        summary.depth_frames,
        args.out.display()
    );
    for problem in &summary.problems {
        println!("  {}: {}", problem.path, problem.reason);
    }
    Ok(ExitCode::SUCCESS)
}
