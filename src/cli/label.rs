//! `alignsim label --proprio SCENE_OR_ROOT`: phase labels from TCP and gripper width alone.
//! On a scene TOML it validates the labeller on simulated demonstrations with RH20T-like
//! noise; on an RH20T tree it labels every robot scene and writes label CSVs.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, bail};
use clap::Args;

use alignsim::formats::rh20t::{Dataset, ReadOptions};
use alignsim::label::proprio::{ProprioNoise, ProprioParams};
use alignsim::vocab::phase::Phase;

#[derive(Args)]
pub struct LabelArgs {
    /// Label from proprioception (transformed/tcp.npy and gripper.npy) alone.
    #[arg(long, required = true)]
    proprio: bool,
    /// A scene TOML (validate on simulated robot demos with noise) or an RH20T tree (label it).
    target: PathBuf,
    /// Where the label CSVs go (RH20T tree; default TARGET/proprio_labels).
    #[arg(long)]
    out: Option<PathBuf>,
    /// The camera whose frames are labelled (default: 104122061850 where present, else the first serial).
    #[arg(long)]
    camera: Option<String>,
    /// Validation: robot demonstrations to simulate.
    #[arg(long, default_value_t = 30)]
    episodes: u64,
    /// Validation: run seed of the demonstrations (and their noise).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Validation: TCP jitter levels in millimetres (10 Hz sampling, 0.5 mm width jitter,
    /// whole-millimetre widths at every level).
    #[arg(long, value_delimiter = ',', default_value = "0,1,2,3,5")]
    noise_mm: Vec<f64>,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Labeller threshold: span of the line fits that give velocity (default 1.5).
    #[arg(long)]
    fit_window_s: Option<f64>,
    /// Labeller threshold: multiple of the estimated noise below which the TCP is still and
    /// within which it has not left a grasp or release position (default 3.5).
    #[arg(long)]
    noise_factor: Option<f64>,
    /// Labeller threshold: shortest stillness that is a pause (default 0.25).
    #[arg(long)]
    min_pause_s: Option<f64>,
}

/// The labeller's thresholds: the defaults, with what the flags override.
fn params_of(args: &LabelArgs) -> anyhow::Result<ProprioParams> {
    let mut params = ProprioParams::default();
    for (flag, value, slot) in [
        (
            "--fit-window-s",
            args.fit_window_s,
            &mut params.fit_window_s,
        ),
        (
            "--noise-factor",
            args.noise_factor,
            &mut params.noise_factor,
        ),
        ("--min-pause-s", args.min_pause_s, &mut params.min_pause_s),
    ] {
        if let Some(v) = value {
            if !(v.is_finite() && v > 0.0) {
                bail!("{flag} {v}: expected a positive number");
            }
            *slot = v;
        }
    }
    Ok(params)
}

pub fn run(args: &LabelArgs) -> anyhow::Result<ExitCode> {
    let params = params_of(args)?;
    if args.target.extension().is_some_and(|e| e == "toml") {
        validate(args, &params)
    } else if args.target.is_dir() {
        label(args, &params)
    } else {
        bail!(
            "{}: expected a scene .toml (validation) or an RH20T folder",
            args.target.display()
        )
    }
}

fn validate(args: &LabelArgs, params: &ProprioParams) -> anyhow::Result<ExitCode> {
    let scene = alignsim::Scene::load(&args.target)?;
    if let Some(bad) = args.noise_mm.iter().find(|n| !n.is_finite() || **n < 0.0) {
        bail!("--noise-mm {bad}: expected non-negative millimetres");
    }
    let noises: Vec<ProprioNoise> = args
        .noise_mm
        .iter()
        .map(|mm| ProprioNoise::rh20t(mm / 1000.0))
        .collect();
    eprintln!(
        "simulating {} robot demonstrations of {} ...",
        args.episodes,
        args.target.display()
    );
    let report =
        alignsim::demo::proprio_agreement(&scene, args.episodes, args.seed, &noises, params);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    print!("{:>9} {:>9}", "jitter", "overall");
    for phase in Phase::ALL {
        print!(" {:>12}", phase.name());
    }
    println!();
    for r in &report {
        print!(
            "{:>6.1} mm {:>8.1}%",
            r.noise.position_sd_m * 1000.0,
            100.0 * r.agreement
        );
        for a in &r.phase_agreement {
            match a {
                Some(a) => print!(" {:>11.1}%", 100.0 * a),
                None => print!(" {:>12}", "-"),
            }
        }
        println!();
    }
    println!(
        "agreement with the full-state labels per 10 Hz sample; {} samples per level",
        report.first().map_or(0, |r| r.samples)
    );
    Ok(ExitCode::SUCCESS)
}

fn label(args: &LabelArgs, params: &ProprioParams) -> anyhow::Result<ExitCode> {
    let options = ReadOptions {
        camera: args.camera.clone(),
        ..ReadOptions::default()
    };
    let dataset = Dataset::open(&args.target, &options)?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| args.target.join("proprio_labels"));
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let report = alignsim::formats::rh20t::proprio_labels::label_dataset(&dataset, &out, params)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "labelled {} robot scenes: {} frames ({} without TCP or gripper data) -> {}",
        report.scenes,
        report.labelled_frames,
        report.unlabelled_frames,
        out.display()
    );
    for phase in Phase::ALL.map(|p| p.name()) {
        let count = report.phase_frames.get(phase).copied().unwrap_or(0);
        println!("  {phase:<12} {count:>7}");
    }
    for problem in &report.problems {
        println!("  {}: {}", problem.path, problem.reason);
    }
    Ok(ExitCode::SUCCESS)
}
