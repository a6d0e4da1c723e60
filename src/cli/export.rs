//! `alignsim export lerobot`: an episode folder as a LeRobot v3.0 dataset.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Subcommand};

use super::EmbodimentChoice;
use alignsim::formats::lerobot::{self, ExportOptions};

#[derive(Args)]
pub struct ExportArgs {
    #[command(subcommand)]
    command: ExportCommand,
}

#[derive(Subcommand)]
enum ExportCommand {
    /// A LeRobot v3.0 dataset (lerobot 0.6.x): frames in parquet, H.264 colour videos, 16-bit
    /// depth PNGs, phase labels per frame and per episode.
    Lerobot(LerobotArgs),
}

#[derive(Args)]
struct LerobotArgs {
    /// An episode folder written by `alignsim generate` (JPEG/PNG frames or `--video`).
    dir: PathBuf,
    /// The LeRobot dataset folder to create (written as OUT.partial, renamed when complete).
    #[arg(long)]
    out: PathBuf,
    /// Whose episodes to export: the robot's, the human's, or both.
    #[arg(long, value_enum, default_value_t = EmbodimentChoice::Both)]
    embodiment: EmbodimentChoice,
    /// Camera serials to export, comma-separated (default: every camera of the episodes).
    #[arg(long, value_delimiter = ',')]
    cameras: Vec<String>,
    /// Also write the phases as LeRobot's language annotations: `language_persistent` subtask
    /// rows (one per phase run, from its start time) and empty `language_events` (feature
    /// dtype "language": lerobot 0.4 cannot load them).
    #[arg(long)]
    language: bool,
}

pub fn run(args: &ExportArgs) -> anyhow::Result<ExitCode> {
    let ExportCommand::Lerobot(args) = &args.command;
    let bar = super::count_bar("episodes");
    let started = std::time::Instant::now();
    let summary = lerobot::export(
        &args.dir,
        &args.out,
        &ExportOptions {
            embodiments: args.embodiment.embodiments(),
            cameras: args.cameras.clone(),
            language: args.language,
        },
        &super::bar_progress(&bar),
    )?;
    bar.finish_and_clear();
    println!(
        "{}: {} episodes, {} frames at {} frames/s, cameras {}, {:.1} MB in {:.1} s",
        args.out.display(),
        summary.episodes,
        summary.frames,
        summary.fps,
        summary.cameras.join(", "),
        summary.bytes as f64 / 1e6,
        started.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}
