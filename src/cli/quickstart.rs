//! `alignsim quickstart`: the main job end to end on one machine (`pipeline::quickstart`):
//! paired data, the robot frames run, the independent baseline (two single-branch runs), the
//! joint run fine-tuned from them, the report.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use indicatif::ProgressBar;

use alignsim::pipeline::quickstart::{QuickstartRequest, Summary, quickstart};

use super::generate::generation_reporter;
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
    #[arg(long, default_value_t = 32)]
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
    /// Epochs (at most; early stopping) of each branch's single-branch head (the independent
    /// baseline); the joint fine-tuning takes at most 30.
    #[arg(long, default_value_t = 100)]
    joint_epochs: usize,
    /// Parallel generator workers (default: one per core).
    #[arg(long)]
    workers: Option<usize>,
}

/// The closing lines on the terminal.
fn print_summary(summary: &Summary) {
    println!(
        "\nquickstart done in {:.1} min: {}",
        summary.seconds / 60.0,
        summary.out.display()
    );
    println!("  human backbone: {}", summary.human_backbone);
    println!(
        "  {} held-out test pairs ({} human, {} robot frames)",
        summary.test_pairs, summary.test_human_frames, summary.test_robot_frames
    );
    for (name, h) in [
        ("joint (lambda 1):", &summary.joint),
        ("independent (two runs):", &summary.independent),
        ("prior (class frequencies):", &summary.prior),
    ] {
        println!(
            "  {name:<28} S {:.3}  agreement {:.3}  human acc {:.3} (macro {:.3})  robot acc {:.3} \
             (macro {:.3})",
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
    println!(
        "  results page: {}",
        summary
            .out
            .join(alignsim::pipeline::quickstart::PAGE_FILE)
            .display()
    );
}

pub fn run(args: &QuickstartArgs) -> anyhow::Result<ExitCode> {
    let request = QuickstartRequest {
        out: args.out.clone(),
        scene: args.scene.clone(),
        episodes: args.episodes,
        seed: args.seed,
        robot_samples: args.robot_samples,
        robot_epochs: args.robot_epochs,
        joint_epochs: args.joint_epochs,
        workers: args
            .workers
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get())),
        provenance: super::train::provenance(),
    };
    let generation_bar = ProgressBar::new(0);
    let on_generate = generation_reporter(&generation_bar);
    let bar = ProgressBar::hidden();
    let mut report = reporter(&bar, std::io::stderr().is_terminal());
    let done = quickstart(&request, &on_generate, &mut report)?;
    drop(report);
    print_summary(&done.summary);
    Ok(ExitCode::SUCCESS)
}
