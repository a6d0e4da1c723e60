//! `alignsim bench render` and `bench generate` (feature `render`).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use clap::Args;
use serde::Serialize;

use alignsim::render::{RenderScene, Renderer, View};
use alignsim::{Embodiment, Scene, run_demo, vocab::seed};

#[derive(Args)]
pub struct GenerateBenchArgs {
    /// Scene file (TOML).
    #[arg(long)]
    scene: PathBuf,
    /// Episode pairs generated (robot and human each).
    #[arg(long, default_value_t = 4)]
    episodes: u64,
    /// Parallel workers (default: one per core).
    #[arg(long)]
    workers: Option<usize>,
    /// Store H.264 videos (`generate --video`) instead of JPEG + PNG frames.
    #[arg(long)]
    video: bool,
    /// Print the figures as one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct GenerateBench {
    episode_pairs: usize,
    workers: usize,
    /// `jpg` (JPEG colour + PNG depth) or `mp4` (H.264 colour + two-plane depth).
    storage: String,
    frames_written: usize,
    bytes_written: u64,
    bytes_per_pair: u64,
    wall_s: f64,
    frames_per_s: f64,
}

pub fn generate(args: &GenerateBenchArgs) -> anyhow::Result<ExitCode> {
    let out = std::env::temp_dir().join(format!("alignsim-bench-generate-{}", std::process::id()));
    let generate_args = super::super::generate::GenerateArgs {
        scene: args.scene.clone(),
        episodes: args.episodes,
        seed: 0,
        out: out.clone(),
        embodiment: super::super::EmbodimentChoice::Both,
        workers: args.workers,
        shard: None,
        resume: false,
        image_format: super::super::generate::FormatChoice::Jpg,
        video: args.video,
        oversample: None,
        retry_failed: false,
    };
    let options = super::super::generate::options(&generate_args)?;
    let started = Instant::now();
    let result = super::super::generate::run_job(&out, &options);
    let wall_s = started.elapsed().as_secs_f64();
    let bytes_written = alignsim::vocab::fsio::dir_bytes(&out);
    std::fs::remove_dir_all(&out).ok();
    let (manifest, frames_written, frames_per_s) = result?;
    let report = GenerateBench {
        episode_pairs: manifest.episodes.len(),
        workers: options.workers,
        storage: options.image_format.extension().to_string(),
        frames_written,
        bytes_written,
        bytes_per_pair: bytes_written / manifest.episodes.len().max(1) as u64,
        wall_s,
        frames_per_s,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "{} episode pairs, {} workers, {} storage: {} camera frames ({:.1} MB, {:.1} MB per pair) in {:.1} s = {:.1} frames/s written",
            report.episode_pairs,
            report.workers,
            report.storage,
            report.frames_written,
            report.bytes_written as f64 / 1e6,
            report.bytes_per_pair as f64 / 1e6,
            report.wall_s,
            report.frames_per_s
        );
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(Args)]
pub struct RenderBenchArgs {
    /// Scene file (TOML).
    #[arg(long)]
    scene: PathBuf,
    /// Views timed per setting (after a short warm-up).
    #[arg(long, default_value_t = 200)]
    frames: usize,
    /// Camera to render (default: the scene's first).
    #[arg(long)]
    camera: Option<String>,
    /// Leave the scene's robot arm out (the floating gripper), for before/after figures.
    #[arg(long)]
    no_arm: bool,
    /// Whose demonstration to draw: the gripper (on its arm) or the drawn human hand (the arm
    /// parked).
    #[arg(long, value_parser = crate::cli::choice::<alignsim::Embodiment>(), default_value = "robot")]
    embodiment: alignsim::Embodiment,
    /// Print the figures as one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct RenderBench {
    adapter: String,
    camera: String,
    width: u32,
    height: u32,
    frames: usize,
    fps_rgbd: f64,
    fps_rgbd_shadows_off: f64,
    /// Whether the scene's arm was drawn (`--no-arm` leaves it out, as scenes without one).
    arm: bool,
    embodiment: Embodiment,
    triangles: usize,
}

pub fn render(args: &RenderBenchArgs) -> anyhow::Result<ExitCode> {
    let scene = Scene::load(&args.scene)?;
    let episode_seed = seed::episode_seed(0, 0);
    let arm = if args.no_arm {
        None
    } else {
        alignsim::synth::arm::Arm::for_scene(&scene)?
    };
    let embodiment = args.embodiment;
    let mut demo = run_demo(&scene, episode_seed, embodiment);
    let mut render_scene = RenderScene::for_episode(&scene, &demo.layout, embodiment, episode_seed);
    if let Some(arm) = &arm {
        demo = alignsim::demo::with_arm(demo, arm)?;
        render_scene.add_arm(arm)?;
        if embodiment == Embodiment::Human {
            render_scene.add_parked_gripper(&alignsim::synth::sim::EffectorGeometry::gripper(
                &scene.gripper,
            ));
        }
    }
    let triangles = render_scene
        .objects
        .iter()
        .map(|o| o.mesh.indices.len() / 3)
        .sum();
    let camera = match &args.camera {
        Some(name) => render_scene
            .cameras
            .iter()
            .find(|c| &c.name == name)
            .ok_or_else(|| anyhow::anyhow!("--camera {name}: the scene has no such camera"))?,
        None => &render_scene.cameras[0],
    };
    // The demonstration's frames, cycled: a realistic mix of poses.
    let poses: Vec<_> = (0..demo.frame_ticks.len())
        .map(|frame| render_scene.frame_poses(&demo, frame))
        .collect();
    let mut renderer = Renderer::new()?;
    renderer.load(&render_scene);
    let mut time = |shadows: bool| -> anyhow::Result<f64> {
        let views: Vec<View<'_>> = (0..args.frames + 10)
            .map(|i| View {
                camera,
                poses: &poses[i % poses.len()],
                shadows,
                reuse_shadow_map: false,
                noise_seed: i as u64,
            })
            .collect();
        renderer.render(&render_scene, &views[..10])?;
        let started = Instant::now();
        let mut checksum = 0u64;
        renderer.render_each(&render_scene, &views[10..], |_, image| {
            checksum = checksum.wrapping_add(u64::from(image.color_rgb[image.color_rgb.len() / 2]));
            Ok::<(), alignsim::render::RenderError>(())
        })?;
        std::hint::black_box(checksum);
        Ok(args.frames as f64 / started.elapsed().as_secs_f64())
    };
    let fps_rgbd = time(true)?;
    let fps_rgbd_shadows_off = time(false)?;
    let report = RenderBench {
        adapter: renderer.adapter_summary(),
        camera: camera.name.clone(),
        width: camera.intrinsics.width,
        height: camera.intrinsics.height,
        frames: args.frames,
        fps_rgbd,
        fps_rgbd_shadows_off,
        arm: arm.is_some(),
        embodiment,
        triangles,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "{} on {}: {}x{}, {} triangles{}, {:.1} frames/s colour + depth with shadows, {:.1} \
             without",
            report.camera,
            report.adapter,
            report.width,
            report.height,
            report.triangles,
            if report.arm { " (arm drawn)" } else { "" },
            report.fps_rgbd,
            report.fps_rgbd_shadows_off
        );
    }
    Ok(ExitCode::SUCCESS)
}
