//! Issue 7: the learning side's foundation: voxels against a reference implementation and
//! analytic values, splits that never leak, bad data named, a model that overfits, runs that
//! resume exactly after kill -9, and eval figures consistent with their confusion matrix.

use crate::common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use alignsim::data::index::IndexOptions;
use alignsim::data::sampler::epoch_order;
use alignsim::data::{
    RobotInputs, SampleIndex, SamplerKind, Split, SplitBy, SplitConfig, SplitName,
};
use alignsim::geometry::{DepthView, VOXEL_CHANNELS, VoxelConfig, Voxelizer, reference};
use alignsim::model::{Adam, AdamConfig, AttentionPath, Perceiver, PerceiverConfig};
use alignsim::scene::camera::Intrinsics;
use alignsim::train::{inverse_frequency_weights, weighted_cross_entropy};
use alignsim::vocab::phase::Phase;
use candle_core::{Device, Tensor};
use common::dataset::{self, Spec};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn paper_intrinsics() -> Intrinsics {
    Intrinsics::RH20T_104122061850_640X360
}

/// Random depth (some 0, NaN and out of bounds) and colour.
fn random_frame(k: &Intrinsics, seed: u64) -> (Vec<u8>, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = (k.width * k.height) as usize;
    let depth = (0..n)
        .map(|_| match rng.random_range(0..20) {
            0 => 0.0,
            1 => f32::NAN,
            2 => rng.random_range(1.6..3.0),
            _ => rng.random_range(0.55..1.65),
        })
        .collect();
    let color = (0..3 * n).map(|_| rng.random()).collect();
    (color, depth)
}

fn assert_dense_matches(view: &DepthView<'_>, config: &VoxelConfig) {
    let fused = Voxelizer::new(config.clone()).unwrap().dense(view).unwrap();
    let slow = reference::dense(view, config).unwrap();
    assert_eq!(fused.len(), slow.len());
    for (i, (a, b)) in fused
        .chunks(VOXEL_CHANNELS)
        .zip(slow.chunks(VOXEL_CHANNELS))
        .enumerate()
    {
        assert_eq!(a[9], b[9], "cell {i}: occupancy differs");
        assert_eq!(&a[6..9], &b[6..9], "cell {i}: index channels differ");
        for c in 0..6 {
            assert!(
                (a[c] - b[c]).abs() <= 1e-6,
                "cell {i} channel {c}: {} vs {}",
                a[c],
                b[c]
            );
        }
    }
}

fn assert_sparse_matches(view: &DepthView<'_>, config: &VoxelConfig) {
    let sparse = Voxelizer::new(config.clone())
        .unwrap()
        .sparse(view, None, 0)
        .unwrap();
    let cloud = alignsim::geometry::back_project(view).unwrap();
    let cells = reference::bin(&cloud, config);
    assert_eq!(
        sparse.voxel_index,
        cells.keys().map(|&k| k as u32).collect::<Vec<_>>()
    );
    for (t, (&linear, (count, sums))) in sparse.tokens.chunks(VOXEL_CHANNELS).zip(&cells) {
        let expected = config.token(linear, *count, sums);
        for c in 0..VOXEL_CHANNELS {
            assert!((t[c] - expected[c]).abs() <= 1e-6);
        }
    }
}

#[test]
fn fused_voxeliser_matches_the_reference_on_random_frames() {
    let k = paper_intrinsics();
    let pose = Isometry3::from_parts(
        Translation3::new(0.1, -0.2, 0.05),
        UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.2),
    );
    for seed in 0..3 {
        let (color, depth) = random_frame(&k, seed);
        for transform in [None, Some(&pose)] {
            let view = DepthView {
                intrinsics: &k,
                color_rgb: &color,
                depth_m: &depth,
                camera_to_world: transform,
            };
            assert_dense_matches(&view, &VoxelConfig::default());
            assert_dense_matches(
                &view,
                &VoxelConfig {
                    cells: 7,
                    ..VoxelConfig::default()
                },
            );
            assert_sparse_matches(
                &view,
                &VoxelConfig {
                    cells: 100,
                    ..VoxelConfig::default()
                },
            );
        }
    }
}

#[test]
fn a_fronto_parallel_plane_fills_one_slab_with_analytic_means() {
    // Every pixel at z = 1.05 m: with the paper's bounds and V = 21 (cells of 1/21 m), z falls
    // in slab k = floor((1.05 - 0.6) * 21) = 9; cell (i, j) holds the pixels whose x, y fall in
    // it, so its mean z is exactly 1.05 and its mean colour the pixels' colour.
    let k = paper_intrinsics();
    let n = (k.width * k.height) as usize;
    let depth = vec![1.05f32; n];
    let color: Vec<u8> = (0..n).flat_map(|_| [255u8, 0, 128]).collect();
    let view = DepthView {
        intrinsics: &k,
        color_rgb: &color,
        depth_m: &depth,
        camera_to_world: None,
    };
    let config = VoxelConfig::default();
    let tokens = Voxelizer::new(config.clone())
        .unwrap()
        .dense(&view)
        .unwrap();
    let occupied: Vec<&[f32]> = tokens
        .chunks(VOXEL_CHANNELS)
        .filter(|t| t[9] == 1.0)
        .collect();
    assert!(!occupied.is_empty());
    for t in &occupied {
        assert!((t[2] - 1.05).abs() < 1e-6);
        assert!((t[8] - 9.0 / 21.0).abs() < 1e-7, "k/V = {}", t[8]);
        assert_eq!(&t[3..6], &[1.0, -1.0, 128.0 * 2.0 / 255.0 - 1.0]);
    }
    // The image spans x = +-0.74 m at 1.05 m: x cells from -0.3 to 0.7 m are all covered
    // (21 cells), y from -0.5 m to 0.5 m: the image spans y = -0.41 .. 0.42 m, cells 1..=19.
    let xs: std::collections::BTreeSet<u32> = occupied
        .iter()
        .map(|t| (t[6] * 21.0).round() as u32)
        .collect();
    let ys: std::collections::BTreeSet<u32> = occupied
        .iter()
        .map(|t| (t[7] * 21.0).round() as u32)
        .collect();
    assert_eq!(xs.len(), 21);
    assert_eq!((*ys.first().unwrap(), *ys.last().unwrap()), (1, 19));
    assert_eq!(occupied.len(), 21 * 19);
    // Empty cells keep their index channels and nothing else.
    let empty = &tokens[..VOXEL_CHANNELS];
    assert_eq!(empty, &[0.0; VOXEL_CHANNELS]);
    let last = &tokens[tokens.len() - VOXEL_CHANNELS..];
    assert_eq!(last[6..9], [20.0 / 21.0; 3]);
}

#[test]
fn sparse_subsampling_is_seeded_and_keeps_index_order() {
    let k = paper_intrinsics();
    let (color, depth) = random_frame(&k, 9);
    let view = DepthView {
        intrinsics: &k,
        color_rgb: &color,
        depth_m: &depth,
        camera_to_world: None,
    };
    let mut v = Voxelizer::new(VoxelConfig {
        cells: 100,
        ..VoxelConfig::default()
    })
    .unwrap();
    let a = v.sparse(&view, Some(500), 3).unwrap();
    let b = v.sparse(&view, Some(500), 3).unwrap();
    let c = v.sparse(&view, Some(500), 4).unwrap();
    assert_eq!(a, b);
    assert_ne!(a.voxel_index, c.voxel_index);
    assert_eq!(a.len(), 500);
    assert!(a.occupied > 500);
    assert!(a.voxel_index.windows(2).all(|w| w[0] < w[1]));
}

#[test]
fn bad_voxel_configs_and_buffers_are_errors() {
    let bad = VoxelConfig {
        cells: 0,
        ..VoxelConfig::default()
    };
    assert!(
        Voxelizer::new(bad)
            .unwrap_err()
            .to_string()
            .contains("cells = 0")
    );
    let flipped = VoxelConfig {
        bounds_min_m: [1.0, -0.5, 0.6],
        ..VoxelConfig::default()
    };
    assert!(Voxelizer::new(flipped).is_err());
    let k = paper_intrinsics();
    let view = DepthView {
        intrinsics: &k,
        color_rgb: &[0; 3],
        depth_m: &[1.0],
        camera_to_world: None,
    };
    assert!(
        Voxelizer::new(VoxelConfig::default())
            .unwrap()
            .dense(&view)
            .unwrap_err()
            .to_string()
            .contains("640x360")
    );
}

fn fabricated(name: &str, spec: &Spec) -> common::RemovedAfter {
    common::RemovedAfter(dataset::fabricate(&common::temp_dir(name), spec))
}

#[test]
fn splits_never_leak_an_episode_and_keep_pairs_together() {
    let root = fabricated(
        "split",
        &Spec {
            episodes: 20,
            frames: 4,
            human: true,
            users: vec![1, 2, 3, 4, 5],
        },
    );
    let index = SampleIndex::build(std::slice::from_ref(&root), &IndexOptions::default()).unwrap();
    assert_eq!(index.episodes.len(), 40);
    assert_eq!(index.samples.len(), 160);
    // Frames say where they came from; colour-only decoding skips the depth file.
    let human = index
        .episodes
        .iter()
        .find(|e| e.embodiment == alignsim::Embodiment::Human)
        .unwrap();
    let frame = human
        .episode
        .decode(
            human.camera,
            0,
            alignsim::formats::episode::Decode::ColorOnly,
        )
        .unwrap();
    assert_eq!(frame.embodiment, alignsim::Embodiment::Human);
    assert!(frame.episode.ends_with("_human") && frame.episode == human.name);
    assert_eq!(frame.camera, dataset::SERIAL);
    assert!(frame.depth_m.is_empty());
    assert_eq!(
        frame.color_rgb.len(),
        (3 * dataset::WIDTH * dataset::HEIGHT) as usize
    );
    assert_eq!(frame.label, Some(dataset::label(0)));
    for split_by in [SplitBy::Episode, SplitBy::Scene, SplitBy::User] {
        for seed in 0..4 {
            let config = SplitConfig {
                split_by,
                seed,
                ..SplitConfig::default()
            };
            let split = Split::new(&index, &config).unwrap();
            assert!(split.overlaps().is_empty());
            assert_eq!(split.train.len() + split.val.len() + split.test.len(), 40);
            assert!(!split.test.is_empty() && !split.val.is_empty());
            // A robot episode and its human twin are in the same part.
            for part in [SplitName::Train, SplitName::Val, SplitName::Test] {
                let ids = split.part(part);
                for id in ids.iter().filter(|id| !id.ends_with("_human")) {
                    assert!(
                        ids.contains(&format!("{id}_human")),
                        "{id} without its twin"
                    );
                }
            }
            if split_by == SplitBy::User {
                let user = |id: &String| id.split("user_").nth(1).unwrap()[..4].to_string();
                let train: std::collections::BTreeSet<_> = split.train.iter().map(user).collect();
                assert!(split.test.iter().all(|id| !train.contains(&user(id))));
            }
        }
    }
    // By episode: 20 groups -> 14 / 4 / 2 pairs; seeded.
    let split = Split::new(&index, &SplitConfig::default()).unwrap();
    assert_eq!(
        (split.train.len(), split.val.len(), split.test.len()),
        (28, 8, 4)
    );
    assert_eq!(split, Split::new(&index, &SplitConfig::default()).unwrap());
    // The split maps back onto an index of the same data, and refuses data that lacks it.
    let test = split.episodes_in(&index, SplitName::Test).unwrap();
    assert_eq!(test.len(), 4);
    let other = fabricated(
        "split-other",
        &Spec {
            episodes: 3,
            frames: 4,
            human: true,
            users: vec![1],
        },
    );
    let other_index =
        SampleIndex::build(std::slice::from_ref(&other), &IndexOptions::default()).unwrap();
    let error = split
        .episodes_in(&other_index, SplitName::Train)
        .unwrap_err()
        .to_string();
    assert!(error.contains("do not hold"), "{error}");
    // A train-only root (augmentation data): all its episodes go to train, and the first
    // root splits exactly as it does alone.
    let both =
        SampleIndex::build(&[root.clone(), other.clone()], &IndexOptions::default()).unwrap();
    let train_only = |split_by, roots: Vec<usize>| SplitConfig {
        split_by,
        train_only_roots: roots,
        ..SplitConfig::default()
    };
    let augmented = Split::new(&both, &train_only(SplitBy::Episode, vec![1])).unwrap();
    assert_eq!((&augmented.test, &augmented.val), (&split.test, &split.val));
    assert_eq!(augmented.train.len(), split.train.len() + 6);
    assert_eq!(
        augmented
            .train
            .iter()
            .filter(|id| id.starts_with("1/"))
            .count(),
        6
    );
    let error = Split::new(&both, &train_only(SplitBy::Episode, vec![2]))
        .unwrap_err()
        .to_string();
    assert!(error.contains("split.train_only_roots: root 2"), "{error}");
    // By user, user 1 has episodes in both kinds of root: refused, not silently tested on.
    let error = Split::new(&both, &train_only(SplitBy::User, vec![1]))
        .unwrap_err()
        .to_string();
    assert!(error.contains("train-only"), "{error}");
    // One user cannot be split three ways by user.
    let one_user = fabricated(
        "split-one-user",
        &Spec {
            episodes: 5,
            frames: 2,
            human: false,
            users: vec![1],
        },
    );
    let index = SampleIndex::build(&[one_user.to_path_buf()], &IndexOptions::default()).unwrap();
    let error = Split::new(
        &index,
        &SplitConfig {
            split_by: SplitBy::User,
            ..SplitConfig::default()
        },
    )
    .unwrap_err();
    assert!(error.to_string().contains("1 group(s)"), "{error}");
}

#[test]
fn samplers_are_seeded_per_epoch_and_balanced_draws_even_classes_out() {
    let root = fabricated(
        "sampler",
        &Spec {
            episodes: 2,
            frames: 40,
            human: false,
            users: vec![1],
        },
    );
    let index = SampleIndex::build(&[root.to_path_buf()], &IndexOptions::default()).unwrap();
    // Make the classes unequal: keep every nothing frame, one in three of the rest.
    let samples: Vec<_> = index
        .samples
        .iter()
        .enumerate()
        .filter(|(i, s)| s.label == Phase::Nothing || i % 3 == 0)
        .map(|(_, s)| *s)
        .collect();
    let a = epoch_order(&samples, SamplerKind::Uniform, None, 1, 3);
    assert_eq!(a, epoch_order(&samples, SamplerKind::Uniform, None, 1, 3));
    assert_ne!(a, epoch_order(&samples, SamplerKind::Uniform, None, 1, 4));
    let mut sorted = a.clone();
    sorted.sort();
    assert_eq!(sorted, (0..samples.len()).collect::<Vec<_>>());
    let nothing = samples.iter().filter(|s| s.label == Phase::Nothing).count();
    assert!(
        nothing * 5 > samples.len(),
        "nothing is over-represented before balancing"
    );
    let draws = epoch_order(&samples, SamplerKind::Balanced, Some(8000), 1, 1);
    let counts = SampleIndex::class_counts(&draws.iter().map(|&i| samples[i]).collect::<Vec<_>>());
    for (c, &n) in counts.iter().enumerate() {
        assert!(
            (n as f64 - 1000.0).abs() < 150.0,
            "class {c}: {n} of 8000 draws"
        );
    }
}

#[test]
fn bad_data_is_an_error_naming_the_episode_and_file() {
    let spec = Spec {
        episodes: 2,
        frames: 4,
        human: false,
        users: vec![1],
    };
    let episode = dataset::episode_name(0, 1, false);
    let cam = format!("cam_{}", dataset::SERIAL);
    // A colour frame missing against timestamps.npy.
    let root = fabricated("bad-missing", &spec);
    let color_dir = root.join(&episode).join(&cam).join("color");
    let first = std::fs::read_dir(&color_dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .min()
        .unwrap();
    std::fs::remove_file(&first).unwrap();
    let error = SampleIndex::build(std::slice::from_ref(&root), &IndexOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("timestamps.npy")
            && error.contains(&episode)
            && error.contains("first missing"),
        "{error}"
    );
    // A truncated colour image.
    let root = fabricated("bad-truncated", &spec);
    let color_dir = root.join(&episode).join(&cam).join("color");
    let second = std::fs::read_dir(&color_dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .max()
        .unwrap();
    let bytes = std::fs::read(&second).unwrap();
    std::fs::write(&second, &bytes[..bytes.len() / 2]).unwrap();
    let index = SampleIndex::build(std::slice::from_ref(&root), &IndexOptions::default()).unwrap();
    let inputs = RobotInputs::default();
    let bad = index
        .samples
        .iter()
        .find(|s| s.episode == 0 && s.frame == 3)
        .copied()
        .unwrap();
    let error = inputs.batch(&index, &[bad]).unwrap_err().to_string();
    assert!(error.contains(&second.display().to_string()), "{error}");
    // A depth frame missing beside its colour frame: an error, not zeros.
    let root = fabricated("bad-depth", &spec);
    let depth_dir = root.join(&episode).join(&cam).join("depth");
    let depth = std::fs::read_dir(&depth_dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .min()
        .unwrap();
    std::fs::remove_file(&depth).unwrap();
    let error = SampleIndex::build(&[root.to_path_buf()], &IndexOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("depth frames") && error.contains(&episode),
        "{error}"
    );
    // A camera that does not exist.
    let root = fabricated("bad-camera", &spec);
    let options = IndexOptions {
        camera: Some("side".into()),
        ..IndexOptions::default()
    };
    let error = SampleIndex::build(&[root.to_path_buf()], &options)
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("no camera side") && error.contains(dataset::SERIAL),
        "{error}"
    );
}

fn tiny_inputs() -> RobotInputs {
    RobotInputs {
        voxels: VoxelConfig {
            bounds_min_m: [-0.8, -0.5, 0.6],
            bounds_max_m: [0.8, 0.5, 1.6],
            cells: 8,
        },
        ..RobotInputs::default()
    }
}

#[test]
fn a_tiny_model_overfits_32_frames() {
    let root = fabricated(
        "overfit",
        &Spec {
            episodes: 2,
            frames: 16,
            human: false,
            users: vec![1],
        },
    );
    let index = SampleIndex::build(&[root.to_path_buf()], &IndexOptions::default()).unwrap();
    assert_eq!(index.samples.len(), 32);
    let inputs = tiny_inputs();
    let batch = inputs.batch(&index, &index.samples).unwrap();
    let device = Device::Cpu;
    let tokens = Tensor::from_vec(
        batch.values,
        (batch.batch, batch.tokens, batch.channels),
        &device,
    )
    .unwrap();
    let labels = Tensor::new(batch.labels.as_slice(), &device).unwrap();
    let weights = inverse_frequency_weights(&SampleIndex::class_counts(&index.samples));
    let weights = Tensor::new(
        weights
            .iter()
            .map(|&w| w as f32)
            .collect::<Vec<_>>()
            .as_slice(),
        &device,
    )
    .unwrap();
    let config = PerceiverConfig {
        width: 32,
        latents: 8,
        heads: 2,
        hidden: 32,
        ..PerceiverConfig::default()
    };
    let model = Perceiver::new(config, 0, &device).unwrap();
    let mut adam = Adam::new(
        &model.params,
        AdamConfig {
            lr: 3e-3,
            ..AdamConfig::default()
        },
    )
    .unwrap();
    let mut first_loss = None;
    let mut accuracy = 0.0;
    for _ in 0..300 {
        let logits = model.forward(&tokens, None, AttentionPath::Fused).unwrap();
        let loss = weighted_cross_entropy(&logits, &labels, &weights).unwrap();
        first_loss.get_or_insert(loss.to_scalar::<f32>().unwrap());
        let predicted = logits.argmax(1).unwrap().to_vec1::<u32>().unwrap();
        accuracy = predicted
            .iter()
            .zip(&batch.labels)
            .filter(|(a, b)| a == b)
            .count() as f64
            / 32.0;
        if accuracy == 1.0 {
            break;
        }
        adam.step(&loss.backward().unwrap()).unwrap();
    }
    assert_eq!(
        accuracy, 1.0,
        "train accuracy after 300 steps (first loss {first_loss:?})"
    );
}

fn write_config(dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let path = dir.join("tiny.toml");
    std::fs::write(&path, dataset::TINY_ROBOT_CONFIG).unwrap();
    path
}

fn train_command(data: &Path, run: &Path, config: &Path, epochs: usize) -> std::process::Command {
    let mut command = common::alignsim();
    command
        .args(["train", "robot", "--data"])
        .arg(data)
        .arg("--out")
        .arg(run)
        .arg("--config")
        .arg(config);
    command.args(["--epochs", &epochs.to_string(), "--seed", "5"]);
    command
}

fn epochs_done(run: &Path) -> Option<u64> {
    let text = std::fs::read_to_string(run.join("checkpoint/state.json")).ok()?;
    serde_json::from_str::<serde_json::Value>(&text).ok()?["epochs_done"].as_u64()
}

#[test]
fn a_run_killed_with_sigkill_resumes_to_the_same_curve_and_eval_is_consistent() {
    let dir = common::temp_dir("resume");
    let data = dataset::ten_pairs(&dir);
    let config = write_config(&dir);
    let epochs = 6;
    let straight = dir.join("straight");
    let status = train_command(&data, &straight, &config, epochs)
        .status()
        .unwrap();
    assert!(status.success());
    let expected = common::curve(&straight);
    assert_eq!(expected.len(), epochs);

    let killed = dir.join("killed");
    let mut child = train_command(&data, &killed, &config, epochs)
        .spawn()
        .unwrap();
    let started = Instant::now();
    while epochs_done(&killed).unwrap_or(0) < 2 {
        assert!(
            started.elapsed() < Duration::from_secs(300),
            "no checkpoint appeared"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let at_kill = epochs_done(&killed).unwrap();
    assert!(
        at_kill < epochs as u64,
        "the run finished before it could be killed"
    );
    // A plain rerun refuses the folder; --resume finishes it.
    let refused = train_command(&data, &killed, &config, epochs)
        .output()
        .unwrap();
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("--resume"));
    let status = train_command(&data, &killed, &config, epochs)
        .arg("--resume")
        .status()
        .unwrap();
    assert!(status.success());
    assert_eq!(
        common::curve(&killed),
        expected,
        "resumed after epoch {at_kill}"
    );
    assert_eq!(
        std::fs::read(killed.join("model.safetensors")).unwrap(),
        std::fs::read(straight.join("model.safetensors")).unwrap()
    );

    // eval: figures follow from the confusion matrix; plots are written.
    let output = common::alignsim()
        .args(["eval", "--run"])
        .arg(&straight)
        .args(["--split", "test", "--json"])
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let confusion: Vec<Vec<u64>> = serde_json::from_value(report["confusion"].clone()).unwrap();
    let order: Vec<String> = serde_json::from_value(report["class_order"].clone()).unwrap();
    assert_eq!(
        order,
        Phase::ALL
            .iter()
            .map(|p| p.name().to_string())
            .collect::<Vec<_>>()
    );
    let frames: u64 = confusion.iter().flatten().sum();
    assert_eq!(report["frames"].as_u64(), Some(frames));
    assert_eq!(frames, 16, "one test pair: its 16 robot frames");
    let diagonal: u64 = (0..8).map(|i| confusion[i][i]).sum();
    assert!(
        (report["frame_accuracy"].as_f64().unwrap() - diagonal as f64 / frames as f64).abs()
            < 1e-12
    );
    let mut recalls = Vec::new();
    for (i, name) in order.iter().enumerate() {
        let row: u64 = confusion[i].iter().sum();
        let value = report["per_class_accuracy"][name].as_f64();
        if row == 0 {
            assert!(value.is_none());
        } else {
            let recall = confusion[i][i] as f64 / row as f64;
            assert!((value.unwrap() - recall).abs() < 1e-12);
            recalls.push(recall);
        }
    }
    let macro_mean = recalls.iter().sum::<f64>() / recalls.len() as f64;
    assert!((report["macro_accuracy"].as_f64().unwrap() - macro_mean).abs() < 1e-12);
    // The report links every plot (confusion, mean softmax, per-class bars against the
    // paper, curves) and states this evaluation's numbers.
    let (text, linked) = common::assert_report(&straight);
    for plot in [
        "confusion_test.png",
        "probabilities_test.png",
        "class_accuracy_test.png",
        "curves.png",
    ] {
        assert!(
            linked.contains(&straight.join("plots").join(plot)),
            "{plot}"
        );
    }
    let accuracy = report["frame_accuracy"].as_f64().unwrap();
    assert!(
        text.contains(&format!(
            "| frame accuracy | {accuracy:.3} | 0.760 (selected config, 10 test samples per \
             class; 0.696 on 2,084 frame-split val frames) |"
        )),
        "{text}"
    );
    // The split file lists the test episodes and train never contains them.
    let split: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(straight.join("split.json")).unwrap())
            .unwrap();
    let train: Vec<String> = serde_json::from_value(split["train"].clone()).unwrap();
    let test: Vec<String> = serde_json::from_value(split["test"].clone()).unwrap();
    assert!(test.iter().all(|t| !train.contains(t)));
    std::fs::remove_dir_all(&dir).ok();
}

#[cfg(feature = "render")]
#[test]
fn fused_voxeliser_matches_the_reference_on_rendered_frames() {
    let dir = common::temp_dir("voxel-rendered");
    let status = common::alignsim()
        .args([
            "generate",
            "--scene",
            "scenes/tiny.toml",
            "--episodes",
            "1",
            "--embodiment",
            "robot",
            "--out",
        ])
        .arg(&dir)
        .status()
        .unwrap();
    assert!(status.success());
    let index = SampleIndex::build(std::slice::from_ref(&dir), &IndexOptions::default()).unwrap();
    let episode = &index.episodes[0];
    let frames = episode.episode.frame_count();
    for k in [0, frames / 2, frames - 1] {
        let frame = episode.episode.frame(episode.camera, k).unwrap();
        assert_eq!(frame.episode, "task_0004_user_0001_scene_0001_cfg_0002");
        assert_eq!(frame.embodiment, alignsim::Embodiment::Robot);
        let intrinsics = frame.intrinsics.unwrap();
        let view = DepthView {
            intrinsics: &intrinsics,
            color_rgb: &frame.color_rgb,
            depth_m: &frame.depth_m,
            camera_to_world: None,
        };
        let dense = Voxelizer::new(VoxelConfig::default())
            .unwrap()
            .dense(&view)
            .unwrap();
        let occupied = dense.chunks(VOXEL_CHANNELS).filter(|t| t[9] > 0.0).count();
        assert!(
            occupied > 50,
            "frame {k}: only {occupied} occupied cells in the paper's bounds"
        );
        assert_dense_matches(&view, &VoxelConfig::default());
        assert_sparse_matches(
            &view,
            &VoxelConfig {
                cells: 100,
                ..VoxelConfig::default()
            },
        );
        // World frame too (bounds around the table).
        let pose = frame.world_to_camera.unwrap().inverse();
        let world = DepthView {
            camera_to_world: Some(&pose),
            ..view
        };
        let table = VoxelConfig {
            bounds_min_m: [-0.5, -0.5, 0.5],
            bounds_max_m: [0.5, 0.5, 1.5],
            cells: 21,
        };
        assert_dense_matches(&world, &table);
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_voxel_cache_returns_what_voxelising_returns_and_follows_file_changes() {
    use alignsim::data::cache::VoxelCache;
    let dir = common::temp_dir("cache");
    let root = dataset::fabricate(
        &dir.join("data"),
        &Spec {
            episodes: 2,
            frames: 6,
            human: false,
            users: vec![1],
        },
    );
    let index = SampleIndex::build(std::slice::from_ref(&root), &IndexOptions::default()).unwrap();
    let inputs = RobotInputs {
        input: alignsim::data::RobotInput::Motion { frames_back: 2 },
        ..tiny_inputs()
    };
    let cache = VoxelCache::new(&dir.join("cache"), &inputs.voxels);
    let plain = inputs.batch(&index, &index.samples).unwrap();
    let stored = inputs
        .batch_cached(&index, &index.samples, Some(&cache))
        .unwrap();
    let entries = || walk(&dir.join("cache"));
    // Frames f and f + 1 show the same class and are byte-identical: content addressing stores
    // 3 entries per episode.
    assert_eq!(entries(), 6, "one entry per distinct frame");
    let loaded = inputs
        .batch_cached(&index, &index.samples, Some(&cache))
        .unwrap();
    assert_eq!(stored, plain);
    assert_eq!(loaded, plain);
    // Another grid is another key.
    let other = VoxelCache::new(
        &dir.join("cache"),
        &VoxelConfig {
            cells: 6,
            ..tiny_inputs().voxels
        },
    );
    let coarse = RobotInputs {
        voxels: VoxelConfig {
            cells: 6,
            ..tiny_inputs().voxels
        },
        ..RobotInputs::default()
    };
    coarse
        .batch_cached(&index, &index.samples[..1], Some(&other))
        .unwrap();
    assert_eq!(entries(), 7);
    // A changed depth file misses the cache and gives the new voxels.
    let episode = &index.episodes[0].episode;
    let depth_path = episode.cameras[0].depth[0].1.clone();
    let flat = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_pixel(
        dataset::WIDTH,
        dataset::HEIGHT,
        image::Luma([1000]),
    );
    flat.save(&depth_path).unwrap();
    let first = &index.samples[..1];
    let fresh = inputs.batch(&index, first).unwrap();
    assert_ne!(fresh.values, plain.values[..fresh.values.len()]);
    assert_eq!(
        inputs.batch_cached(&index, first, Some(&cache)).unwrap(),
        fresh
    );
    // A corrupt entry is an error naming it.
    let some_entry = first_file(&dir.join("cache"));
    std::fs::write(&some_entry, b"junk").unwrap();
    let error = (0..index.samples.len())
        .find_map(|i| {
            inputs
                .batch_cached(&index, &index.samples[i..i + 1], Some(&cache))
                .err()
        })
        .expect("one sample reads the corrupt entry")
        .to_string();
    assert!(error.contains(&some_entry.display().to_string()), "{error}");
    std::fs::remove_dir_all(&dir).ok();
}

fn walk(dir: &Path) -> usize {
    std::fs::read_dir(dir)
        .map(|entries| {
            entries
                .map(|e| e.unwrap().path())
                .map(|p| {
                    if p.is_dir() {
                        walk(&p)
                    } else {
                        usize::from(p.extension().is_some_and(|x| x == "voxels"))
                    }
                })
                .sum()
        })
        .unwrap_or(0)
}

fn first_file(dir: &Path) -> PathBuf {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    paths.sort();
    let p = paths.into_iter().next().unwrap();
    if p.is_dir() { first_file(&p) } else { p }
}

#[test]
fn concurrent_writers_of_one_cache_entry_all_succeed() {
    // Regression: two workers storing the same frame's entry at once used one temporary name,
    // and the second rename failed ("No such file or directory").
    use alignsim::data::cache::VoxelCache;
    let dir = common::temp_dir("cache-race");
    let root = dataset::fabricate(
        &dir.join("data"),
        &Spec {
            episodes: 1,
            frames: 2,
            human: false,
            users: vec![1],
        },
    );
    let index = SampleIndex::build(std::slice::from_ref(&root), &IndexOptions::default()).unwrap();
    let inputs = tiny_inputs();
    let cache = VoxelCache::new(&dir.join("cache"), &inputs.voxels);
    // Frames 0 and 1 are byte-identical (same class): 64 copies of them in one batch all write
    // the same entry in parallel.
    let samples: Vec<_> = (0..64).map(|i| index.samples[i % 2]).collect();
    for _ in 0..5 {
        std::fs::remove_dir_all(dir.join("cache")).ok();
        let batch = inputs.batch_cached(&index, &samples, Some(&cache)).unwrap();
        assert_eq!(batch, inputs.batch(&index, &samples).unwrap());
    }
    std::fs::remove_dir_all(&dir).ok();
}
