//! `alignsim simulate`: physics + script + labels, no rendering.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use serde::Serialize;

use alignsim::vocab::phase::{self, Phase};
use alignsim::{Embodiment, Scene, run_demo, vocab::seed};

use super::EmbodimentChoice;

#[derive(Args)]
pub struct SimulateArgs {
    /// Scene file (TOML).
    #[arg(long)]
    scene: PathBuf,
    /// Number of episodes (each runs once per chosen embodiment).
    #[arg(long, default_value_t = 1)]
    episodes: u64,
    /// Run seed; episode e uses a seed derived from (seed, e) only.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Whose demonstrations to run: the robot's, the human's, or both.
    #[arg(long, value_enum, default_value_t = EmbodimentChoice::Both)]
    embodiment: EmbodimentChoice,
    /// Worker threads (default: all cores). Results do not depend on it.
    #[arg(long)]
    workers: Option<usize>,
    /// Print one JSON object on stdout instead of a summary.
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct EpisodeReport {
    index: u64,
    seed: u64,
    embodiment: Embodiment,
    success: bool,
    frames: usize,
    label_agreement: f64,
    phase_frames: serde_json::Map<String, serde_json::Value>,
    physics_steps: u64,
    trace_digest: String,
}

#[derive(Serialize)]
struct Report {
    scene: String,
    episodes_requested: u64,
    success_rate: f64,
    /// Mean over successful episodes.
    label_agreement: f64,
    steps_per_s: f64,
    physics_steps: u64,
    wall_s: f64,
    episodes: Vec<EpisodeReport>,
}

fn phase_frames(labels: &[Phase]) -> serde_json::Map<String, serde_json::Value> {
    let counts = phase::histogram(labels);
    Phase::ALL
        .iter()
        .map(|p| {
            (
                p.name().to_string(),
                serde_json::Value::from(counts[p.index()]),
            )
        })
        .collect()
}

pub fn run(args: &SimulateArgs) -> anyhow::Result<ExitCode> {
    let scene = Scene::load(&args.scene)?;
    let jobs: Vec<(u64, Embodiment)> = (0..args.episodes)
        .flat_map(|e| {
            args.embodiment
                .embodiments()
                .into_iter()
                .map(move |emb| (e, emb))
        })
        .collect();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.workers.unwrap_or(0))
        .build()
        .context("cannot start worker threads")?;
    let progress = ProgressBar::new(jobs.len() as u64).with_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} demos  {elapsed_precise} (eta {eta})")
            .expect("static template"),
    );
    // With an arm, a robot demonstration whose TCP it cannot reach counts as failed.
    let arm = alignsim::synth::arm::Arm::for_scene(&scene)?;
    let started = Instant::now();
    let episodes: Vec<EpisodeReport> = pool.install(|| {
        jobs.par_iter()
            .map(|&(index, embodiment)| -> anyhow::Result<EpisodeReport> {
                let episode_seed = seed::episode_seed(args.seed, index);
                let mut demo = run_demo(&scene, episode_seed, embodiment);
                if let Some(arm) = &arm {
                    demo = alignsim::demo::with_arm(demo, arm)?;
                }
                progress.inc(1);
                Ok(EpisodeReport {
                    index,
                    seed: episode_seed,
                    embodiment,
                    success: demo.outcome.success,
                    frames: demo.frame_count(),
                    label_agreement: demo.label_agreement(),
                    phase_frames: phase_frames(&demo.labels),
                    physics_steps: demo.physics_steps,
                    trace_digest: demo.trace.digest().total,
                })
            })
            .collect::<anyhow::Result<_>>()
    })?;
    progress.finish_and_clear();
    let wall_s = started.elapsed().as_secs_f64();
    let physics_steps: u64 = episodes.iter().map(|e| e.physics_steps).sum();
    let successes: Vec<&EpisodeReport> = episodes.iter().filter(|e| e.success).collect();
    let report = Report {
        scene: scene.name.clone(),
        episodes_requested: args.episodes,
        success_rate: successes.len() as f64 / episodes.len().max(1) as f64,
        label_agreement: successes.iter().map(|e| e.label_agreement).sum::<f64>()
            / successes.len().max(1) as f64,
        steps_per_s: physics_steps as f64 / wall_s.max(1e-9),
        physics_steps,
        wall_s,
        episodes,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_summary(&report);
    }
    Ok(ExitCode::SUCCESS)
}

fn print_summary(report: &Report) {
    println!(
        "scene {}: {} demonstrations",
        report.scene,
        report.episodes.len()
    );
    for embodiment in Embodiment::ALL {
        let runs: Vec<&EpisodeReport> = report
            .episodes
            .iter()
            .filter(|e| e.embodiment == embodiment)
            .collect();
        if runs.is_empty() {
            continue;
        }
        let ok = runs.iter().filter(|e| e.success).count();
        let frames: usize = runs.iter().map(|e| e.frames).sum();
        println!(
            "  {embodiment:5}: {ok}/{} succeeded, {frames} frames",
            runs.len()
        );
        for phase in Phase::ALL {
            let n: u64 = runs
                .iter()
                .map(|e| e.phase_frames[phase.name()].as_u64().unwrap_or(0))
                .sum();
            println!(
                "    {:13} {:6} frames ({:5.1} %)",
                phase.name(),
                n,
                100.0 * n as f64 / frames.max(1) as f64
            );
        }
    }
    println!(
        "success rate {:.3}, label agreement {:.4}, {:.0} physics steps/s ({:.2} s wall)",
        report.success_rate, report.label_agreement, report.steps_per_s, report.wall_s
    );
}
