//! `alignsim import lerobot`: a LeRobot v3 dataset as an alignsim episode folder.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Subcommand, ValueEnum};

use alignsim::formats::episode::ImageFormat;
use alignsim::formats::lerobot::{self, ImportOptions};

#[derive(Args)]
pub struct ImportArgs {
    #[command(subcommand)]
    command: ImportCommand,
}

#[derive(Subcommand)]
enum ImportCommand {
    /// A LeRobot v3 dataset (parquet + H.264 videos or image columns): frames, phase labels
    /// (`phase_index`, subtask columns or language subtask rows), TCP and gripper; an alignsim
    /// export comes back whole.
    Lerobot(LerobotArgs),
}

#[derive(Clone, Copy, ValueEnum)]
enum ColorFormat {
    Png,
    Jpg,
}

#[derive(Args)]
struct LerobotArgs {
    /// The LeRobot dataset folder (holding meta/info.json).
    lrdir: PathBuf,
    /// The episode folder to create (written as OUT.partial, renamed when complete).
    #[arg(long)]
    out: PathBuf,
    /// Colour frame files: PNG adds no loss to the video's; JPEG is about 6 times smaller.
    #[arg(long, value_enum, default_value_t = ColorFormat::Png)]
    image_format: ColorFormat,
}

pub fn run(args: &ImportArgs) -> anyhow::Result<ExitCode> {
    let ImportCommand::Lerobot(args) = &args.command;
    let bar = super::count_bar("episodes");
    let started = std::time::Instant::now();
    let summary = lerobot::import(
        &args.lrdir,
        &args.out,
        &ImportOptions {
            image_format: match args.image_format {
                ColorFormat::Png => ImageFormat::Png,
                ColorFormat::Jpg => ImageFormat::Jpg,
            },
        },
        &super::bar_progress(&bar),
    )?;
    bar.finish_and_clear();
    println!(
        "{}: {} episodes, {} frames ({} labelled, labels from {}), cameras {}, {:.1} MB in {:.1} s",
        args.out.display(),
        summary.episodes,
        summary.frames,
        summary.labelled_frames,
        summary.labels_from,
        summary.cameras.join(", "),
        summary.bytes as f64 / 1e6,
        started.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}
