//! `alignsim view`: a rerun recording (.rrd) of an episode pair (feature `rerun`).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;

use alignsim::viz::recording::{self, ViewOptions};

#[derive(Args)]
pub struct ViewArgs {
    /// An episode folder (alignsim's, an import, or RH20T's extracted layout).
    dir: PathBuf,
    /// The episode to record (robot or human folder name); its twin is recorded beside it.
    /// Default: the first episode.
    #[arg(long)]
    episode: Option<String>,
    /// A joint run: add both heads' class probabilities and the pair's alignment trace.
    #[arg(long)]
    run: Option<PathBuf>,
    /// Camera serials to record, comma-separated (default: all).
    #[arg(long, value_delimiter = ',')]
    cameras: Vec<String>,
    /// Log every N-th back-projected point of each depth frame (1: all; a 640x360 frame has
    /// up to 230 k).
    #[arg(long, default_value_t = 32)]
    point_stride: usize,
    /// Feature cache of the run's frozen models (as `eval --cache`).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// The recording to write (.rrd; written beside it and renamed when complete).
    #[arg(long)]
    out: PathBuf,
}

pub fn run(args: &ViewArgs) -> anyhow::Result<ExitCode> {
    let bar = super::count_bar("frames");
    let started = std::time::Instant::now();
    let summary = recording::record(
        &args.dir,
        &args.out,
        &ViewOptions {
            episode: args.episode.clone(),
            run: args.run.clone(),
            cameras: args.cameras.clone(),
            point_stride: args.point_stride,
            cache: args.cache.clone(),
        },
        &super::bar_progress(&bar),
    )?;
    bar.finish_and_clear();
    println!(
        "{}: {} ({} frames, cameras {}{}), {:.1} MB in {:.1} s",
        args.out.display(),
        summary.episodes.join(" + "),
        summary.frames,
        summary.cameras.join(", "),
        if summary.predictions {
            ", with the run's predictions and alignment"
        } else {
            ""
        },
        summary.bytes as f64 / 1e6,
        started.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}
