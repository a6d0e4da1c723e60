//! `alignsim bench voxelize`, `bench perceiver`, `bench lstm` and `bench backbone`: the learning
//! side's hot loops.

use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use candle_core::{Device, Tensor};
use clap::Args;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use alignsim::geometry::{DepthView, VoxelConfig, Voxelizer};
use alignsim::model::resnet::ResNet18;
use alignsim::model::{
    Adam, AdamConfig, AttentionPath, Perceiver, PerceiverConfig, RecurrencePath, SequenceHead,
    SequenceHeadConfig,
};
use alignsim::scene::camera::Intrinsics;

#[derive(Args)]
pub struct VoxelizeBenchArgs {
    /// Frames voxelised per configuration.
    #[arg(long, default_value_t = 200)]
    frames: usize,
    /// Print the figures as one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct VoxelizeFigure {
    cells: usize,
    output: &'static str,
    tokens: usize,
    ms_per_frame: f64,
}

#[derive(Serialize)]
struct VoxelizeBench {
    width: u32,
    height: u32,
    points_in_bounds: usize,
    threads: usize,
    dense_v21: VoxelizeFigure,
    sparse_v100: VoxelizeFigure,
    /// Two cameras fused in a workspace frame (each point mapped by its camera's pose): the
    /// robot input of `inputs.frame = { kind = "workspace" }`; `ms_per_frame` is per grid.
    fused_two_cameras_v21: VoxelizeFigure,
}

/// A 640x360 view at the paper's intrinsics of a table plane tilted away from the camera
/// (0.95-1.35 m) with a box standing on it, textured so colours vary per pixel; every pixel is
/// inside the default bounds, the worst case for the voxeliser.
pub fn synthetic_frame() -> (Intrinsics, Vec<u8>, Vec<f32>) {
    let k = Intrinsics::RH20T_104122061850_640X360;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut depth = Vec::with_capacity(640 * 360);
    let mut color = Vec::with_capacity(3 * 640 * 360);
    for v in 0..360u32 {
        for u in 0..640u32 {
            let in_box = (260..380).contains(&u) && (140..230).contains(&v);
            let z = if in_box {
                1.05
            } else {
                0.95 + 0.4 * f64::from(v) / 360.0
            };
            depth.push(z as f32 + rng.random_range(-0.002..0.002));
            let shade = if in_box { 60 } else { 170 };
            for _ in 0..3 {
                color.push(shade + rng.random_range(0..40u8));
            }
        }
    }
    (k, color, depth)
}

pub fn voxelize(args: &VoxelizeBenchArgs) -> anyhow::Result<ExitCode> {
    let (k, color, depth) = synthetic_frame();
    let view = DepthView {
        intrinsics: &k,
        color_rgb: &color,
        depth_m: &depth,
        camera_to_world: None,
    };
    let frames = args.frames.max(1);
    let dense_config = VoxelConfig::default();
    let mut dense = Voxelizer::new(dense_config.clone())?;
    let mut out = vec![0.0f32; dense_config.voxel_count() * alignsim::geometry::VOXEL_CHANNELS];
    dense.dense_into(&view, &mut out)?;
    let started = Instant::now();
    for _ in 0..frames {
        dense.dense_into(&view, &mut out)?;
    }
    let dense_ms = started.elapsed().as_secs_f64() * 1e3 / frames as f64;
    let sparse_config = VoxelConfig {
        cells: 100,
        ..VoxelConfig::default()
    };
    let mut sparse = Voxelizer::new(sparse_config)?;
    let mut tokens = sparse.sparse(&view, None, 0)?.len();
    let started = Instant::now();
    for i in 0..frames {
        tokens = sparse.sparse(&view, None, i as u64)?.len();
    }
    let sparse_ms = started.elapsed().as_secs_f64() * 1e3 / frames as f64;
    // The same frame from two poses, both keeping the points inside the default box.
    let poses = [
        nalgebra::Isometry3::identity(),
        nalgebra::Isometry3::rotation(nalgebra::Vector3::y() * 0.1),
    ];
    let views = poses.each_ref().map(|pose| DepthView {
        camera_to_world: Some(pose),
        ..view
    });
    dense.dense_views_into(&views, &mut out)?;
    let started = Instant::now();
    for _ in 0..frames {
        dense.dense_views_into(&views, &mut out)?;
    }
    let fused_ms = started.elapsed().as_secs_f64() * 1e3 / frames as f64;
    let report = VoxelizeBench {
        width: k.width,
        height: k.height,
        points_in_bounds: alignsim::geometry::back_project(&view)?.xyz_m.len(),
        threads: 1,
        dense_v21: VoxelizeFigure {
            cells: 21,
            output: "dense",
            tokens: 21usize.pow(3),
            ms_per_frame: dense_ms,
        },
        sparse_v100: VoxelizeFigure {
            cells: 100,
            output: "sparse",
            tokens,
            ms_per_frame: sparse_ms,
        },
        fused_two_cameras_v21: VoxelizeFigure {
            cells: 21,
            output: "dense",
            tokens: 21usize.pow(3),
            ms_per_frame: fused_ms,
        },
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "640x360 frame, one core: V=21 dense {dense_ms:.3} ms/frame, V=100 sparse \
             {sparse_ms:.3} ms/frame ({tokens} occupied voxels); two cameras fused in a \
             workspace frame, V=21 dense {fused_ms:.3} ms/grid ({:.3} ms per camera)",
            fused_ms / 2.0
        );
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(Args)]
pub struct PerceiverBenchArgs {
    /// Tokens per sample (9261 = 21^3, the paper's run).
    #[arg(long, default_value_t = 9261)]
    tokens: usize,
    /// Samples per training step.
    #[arg(long, default_value_t = 10)]
    batch: usize,
    /// Timed training steps (after one untimed warm-up step).
    #[arg(long, default_value_t = 5)]
    steps: usize,
    /// Attention path: fused (the CPU training path), folded or reference.
    #[arg(long, value_enum, default_value = "fused")]
    path: PathChoice,
    /// Print the figures as one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum PathChoice {
    Fused,
    Folded,
    Reference,
}

#[derive(Serialize)]
struct PerceiverBench {
    tokens: usize,
    batch: usize,
    path: AttentionPath,
    parameters: usize,
    threads: usize,
    samples_per_s: f64,
    forward_samples_per_s: f64,
}

pub fn perceiver(args: &PerceiverBenchArgs) -> anyhow::Result<ExitCode> {
    let path = match args.path {
        PathChoice::Fused => AttentionPath::Fused,
        PathChoice::Folded => AttentionPath::Folded,
        PathChoice::Reference => AttentionPath::Reference,
    };
    let device = Device::Cpu;
    let model = Perceiver::new(PerceiverConfig::default(), 0, &device)?;
    let mut adam = Adam::new(&model.params, AdamConfig::default())?;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (b, n) = (args.batch.max(1), args.tokens.max(1));
    let values: Vec<f32> = (0..b * n * 10)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let tokens = Tensor::from_vec(values, (b, n, 10), &device)?;
    let targets: Vec<u32> = (0..b).map(|i| (i % 8) as u32).collect();
    let targets = Tensor::new(targets.as_slice(), &device)?;
    let mut step = || -> anyhow::Result<()> {
        let logits = model.forward(&tokens, None, path)?;
        let loss = candle_nn::loss::cross_entropy(&logits, &targets)?;
        let grads = loss.backward()?;
        adam.step(&grads)?;
        Ok(())
    };
    step().context("warm-up step")?;
    let started = Instant::now();
    for _ in 0..args.steps.max(1) {
        step()?;
    }
    let train_s = started.elapsed().as_secs_f64();
    let started = Instant::now();
    for _ in 0..args.steps.max(1) {
        model.forward(&tokens, None, path)?;
    }
    let forward_s = started.elapsed().as_secs_f64();
    let samples = (b * args.steps.max(1)) as f64;
    let report = PerceiverBench {
        tokens: n,
        batch: b,
        path,
        parameters: model.params.count(),
        threads: rayon::current_num_threads(),
        samples_per_s: samples / train_s,
        forward_samples_per_s: samples / forward_s,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "Perceiver ({} parameters, {n} tokens, batch {b}, {path:?} path): {:.1} training \
             samples/s, {:.1} forward-only samples/s",
            report.parameters, report.samples_per_s, report.forward_samples_per_s
        );
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(Args)]
pub struct LstmBenchArgs {
    /// Sequences per step.
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Time steps per sequence.
    #[arg(long, default_value_t = 32)]
    steps: usize,
    /// Features per frame (512: ResNet-18's pooled output).
    #[arg(long, default_value_t = 512)]
    input: usize,
    /// LSTM hidden size (64: the reference figure; the human head's default is 128).
    #[arg(long, default_value_t = 64)]
    hidden: usize,
    /// Timed training steps (after one untimed warm-up step).
    #[arg(long, default_value_t = 50)]
    iterations: usize,
    /// Recurrence: fused (the CPU path) or stock (candle ops per time step).
    #[arg(long, value_enum, default_value = "fused")]
    path: RecurrenceChoice,
    /// Print the figures as one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum RecurrenceChoice {
    Fused,
    Stock,
}

#[derive(Serialize)]
struct LstmBench {
    batch: usize,
    steps: usize,
    input: usize,
    hidden: usize,
    path: &'static str,
    parameters: usize,
    threads: usize,
    ms_per_step: f64,
}

/// One training step of the sequence head (LSTM + dropout head): forward, class-weighted loss
/// on every frame, backward, Adam.
pub fn lstm(args: &LstmBenchArgs) -> anyhow::Result<ExitCode> {
    let device = Device::Cpu;
    let (b, t) = (args.batch.max(1), args.steps.max(1));
    let config = SequenceHeadConfig {
        input: args.input.max(1),
        hidden: args.hidden.max(1),
        ..SequenceHeadConfig::default()
    };
    let head = SequenceHead::new(config, 0, &device)?;
    let mut adam = Adam::new(&head.params, AdamConfig::default())?;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let values: Vec<f32> = (0..b * t * args.input.max(1))
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let x = Tensor::from_vec(values, (b, t, args.input.max(1)), &device)?;
    let mask = Tensor::ones((b, t), candle_core::DType::F32, &device)?;
    let targets: Vec<u32> = (0..b * t).map(|i| (i % 8) as u32).collect();
    let targets = Tensor::new(targets.as_slice(), &device)?;
    let weights = Tensor::ones(8, candle_core::DType::F32, &device)?;
    let (path, name) = match args.path {
        RecurrenceChoice::Fused => (RecurrencePath::Fused, "fused"),
        RecurrenceChoice::Stock => (RecurrencePath::Stock, "stock"),
    };
    let mut step = || -> anyhow::Result<()> {
        let logits = head
            .forward_with(&x, &mask, Some(&mut rng), path)?
            .reshape((b * t, 8))?;
        let loss = alignsim::train::weighted_cross_entropy(&logits, &targets, &weights)?;
        adam.step(&loss.backward()?)?;
        Ok(())
    };
    step().context("warm-up step")?;
    let started = Instant::now();
    for _ in 0..args.iterations.max(1) {
        step()?;
    }
    let report = LstmBench {
        batch: b,
        steps: t,
        input: args.input,
        hidden: args.hidden,
        path: name,
        parameters: head.params.count(),
        threads: rayon::current_num_threads(),
        ms_per_step: 1e3 * started.elapsed().as_secs_f64() / args.iterations.max(1) as f64,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "LSTM head ({} parameters; batch {b}, {t} steps, {} -> {}, {name} recurrence): {:.2} ms \
             per training step",
            report.parameters, report.input, report.hidden, report.ms_per_step
        );
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum BackboneBenchChoice {
    Resnet18,
    #[value(name = "mobilenet_v2")]
    MobilenetV2,
    #[value(name = "small-cnn", alias = "small_cnn")]
    SmallCnn,
}

#[derive(Args)]
pub struct BackboneBenchArgs {
    /// Which backbone (random weights; speed does not depend on them).
    #[arg(long, value_enum, default_value = "resnet18")]
    backbone: BackboneBenchChoice,
    /// Images per forward pass.
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Side of the square input (224: the paper's).
    #[arg(long, default_value_t = 224)]
    size: usize,
    /// Time an end-to-end training pass instead: forward with train-mode BatchNorm and the
    /// backward to every weight (resnet18, small-cnn).
    #[arg(long)]
    train: bool,
    /// Timed batches (after one untimed warm-up batch).
    #[arg(long, default_value_t = 3)]
    iterations: usize,
    /// Print the figures as one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Serialize)]
struct BackboneBench {
    backbone: &'static str,
    batch: usize,
    size: usize,
    threads: usize,
    /// "frozen" (eval forward, BatchNorm folded where the model allows) or "train" (forward
    /// and backward).
    mode: &'static str,
    frames_per_s: f64,
}

/// Frozen backbone forward (BatchNorm folded) on random normalised images, or with `--train`
/// an end-to-end training pass.
pub fn backbone(args: &BackboneBenchArgs) -> anyhow::Result<ExitCode> {
    let device = Device::Cpu;
    let (model, name) = match args.backbone {
        BackboneBenchChoice::Resnet18 if args.train => (
            alignsim::model::Backbone::ResNet18(ResNet18::new(0, &device)?),
            "resnet18",
        ),
        BackboneBenchChoice::Resnet18 => (
            alignsim::model::Backbone::ResNet18(ResNet18::new(0, &device)?.frozen()?),
            "resnet18",
        ),
        BackboneBenchChoice::SmallCnn => (
            alignsim::model::Backbone::SmallCnn(alignsim::model::small_cnn::SmallCnn::new(
                0, &device,
            )?),
            "small_cnn",
        ),
        BackboneBenchChoice::MobilenetV2 => (
            alignsim::model::Backbone::MobileNetV2(alignsim::model::mobilenet::MobileNetV2::new(
                0, &device,
            )?),
            "mobilenet_v2",
        ),
    };
    let (b, s) = (args.batch.max(1), args.size.max(32));
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let values: Vec<f32> = (0..b * 3 * s * s)
        .map(|_| rng.random_range(-2.0..2.0))
        .collect();
    let images = Tensor::from_vec(values, (b, 3, s, s), &device)?;
    let pass = || -> anyhow::Result<()> {
        if args.train {
            let features = model.forward_t(&images, alignsim::model::conv::BnMode::Train)?;
            features.sum_all()?.backward()?;
        } else {
            model.forward(&images)?;
        }
        Ok(())
    };
    pass().context("warm-up batch")?;
    let started = Instant::now();
    for _ in 0..args.iterations.max(1) {
        pass()?;
    }
    let report = BackboneBench {
        backbone: name,
        batch: b,
        size: s,
        threads: rayon::current_num_threads(),
        mode: if args.train { "train" } else { "frozen" },
        frames_per_s: (b * args.iterations.max(1)) as f64 / started.elapsed().as_secs_f64(),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        let what = if args.train {
            "training pass (forward + backward, train-mode BatchNorm)"
        } else {
            "forward (eval mode; BatchNorm folded for the pretrained models)"
        };
        println!(
            "{name} {what}, {s}x{s}, batch {b}: {:.1} frames/s",
            report.frames_per_s
        );
    }
    Ok(ExitCode::SUCCESS)
}
