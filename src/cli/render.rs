//! `alignsim render`: colour, depth and camera parameters of one frame, for every camera.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, bail};
use clap::Args;
use serde::Serialize;

use alignsim::render::{RenderScene, Renderer, View, write_atomic};
use alignsim::{Embodiment, Phase, Scene, run_demo, vocab::seed};

#[derive(Args)]
pub struct RenderArgs {
    /// Scene file (TOML).
    #[arg(long)]
    scene: PathBuf,
    /// Run seed; the episode's seed is derived from (seed, episode) as in `simulate`.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Episode index within the run.
    #[arg(long, default_value_t = 0)]
    episode: u64,
    /// Folder for each camera's `<name>_color.png`, `<name>_depth.png` (millimetres, 16-bit)
    /// and `<name>.json` (intrinsics and pose); created if missing.
    #[arg(long)]
    out: PathBuf,
    /// Whose demonstration to draw: the gripper's or the human hand's.
    #[arg(long, value_parser = super::choice::<Embodiment>(), default_value = "robot")]
    embodiment: Embodiment,
    /// Frame index (default: the first Grasping frame).
    #[arg(long)]
    frame: Option<usize>,
    /// Render without the shadow pass.
    #[arg(long)]
    no_shadows: bool,
}

#[derive(Serialize)]
struct CameraFile<'a> {
    name: &'a str,
    width: u32,
    height: u32,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    /// Row-major 4x4, world to camera optical frame (x right, y down, z forward).
    world_to_camera: [[f64; 4]; 4],
    frame: usize,
    episode_seed: u64,
    embodiment: Embodiment,
    phase: Phase,
}

pub fn run(args: &RenderArgs) -> anyhow::Result<ExitCode> {
    let scene = Scene::load(&args.scene)?;
    let embodiment = args.embodiment;
    let episode_seed = seed::episode_seed(args.seed, args.episode);
    let arm = alignsim::synth::arm::Arm::for_scene(&scene)?;
    let mut demo = run_demo(&scene, episode_seed, embodiment);
    if let Some(arm) = &arm {
        demo = alignsim::demo::with_arm(demo, arm)?;
    }
    let frame = match args.frame {
        Some(frame) if frame < demo.frame_count() => frame,
        Some(frame) => bail!(
            "--frame {frame}: the episode has {} frames (0..{})",
            demo.frame_count(),
            demo.frame_count() - 1
        ),
        None => demo
            .labels
            .iter()
            .position(|&p| p == Phase::Grasping)
            .unwrap_or_else(|| {
                tracing::warn!("no Grasping frame in this episode; rendering frame 0");
                0
            }),
    };
    let tick = demo.frame_ticks[frame];
    let mut render_scene = RenderScene::for_episode(&scene, &demo.layout, embodiment, episode_seed);
    if let Some(arm) = &arm {
        render_scene.add_arm(arm)?;
        if embodiment == Embodiment::Human {
            render_scene.add_parked_gripper(&alignsim::synth::sim::EffectorGeometry::gripper(
                &scene.gripper,
            ));
        }
    }
    let poses = render_scene.frame_poses(&demo, frame);
    let mut renderer = Renderer::new()?;
    tracing::info!("adapter {}", renderer.adapter_summary());
    renderer.load(&render_scene);
    // Riding cameras where they are at this frame (parked at the start in human episodes).
    let cameras = alignsim::scene::camera::cameras_at_frame(
        &render_scene.cameras,
        embodiment,
        &match &arm {
            Some(arm) => arm.tcp(&arm.park_rad)?,
            None => alignsim::scene::camera::rh20t_tcp(&demo.plan.start_tcp()),
        },
        &alignsim::scene::camera::rh20t_tcp(&demo.trace.ticks[tick].effector_pose()),
    );
    let views: Vec<View<'_>> = cameras
        .iter()
        .enumerate()
        .map(|(i, camera)| View {
            camera,
            poses: &poses,
            shadows: !args.no_shadows,
            reuse_shadow_map: i > 0,
            noise_seed: episode_seed ^ ((frame as u64) << 8) ^ i as u64,
        })
        .collect();
    let images = renderer.render(&render_scene, &views)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    for (camera, image) in cameras.iter().zip(&images) {
        let k = &camera.intrinsics;
        let file = CameraFile {
            name: &camera.name,
            width: k.width,
            height: k.height,
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            world_to_camera: camera.world_to_camera_rows(),
            frame,
            episode_seed,
            embodiment,
            phase: demo.labels[frame],
        };
        write_atomic(
            &args.out.join(format!("{}_color.png", camera.name)),
            &image.color_png()?,
        )?;
        write_atomic(
            &args.out.join(format!("{}_depth.png", camera.name)),
            &image.depth_png_mm()?,
        )?;
        write_atomic(
            &args.out.join(format!("{}.json", camera.name)),
            serde_json::to_string_pretty(&file)?.as_bytes(),
        )?;
    }
    eprintln!(
        "wrote {} cameras of frame {frame} ({}) to {}",
        images.len(),
        demo.labels[frame].name(),
        args.out.display()
    );
    Ok(ExitCode::SUCCESS)
}
