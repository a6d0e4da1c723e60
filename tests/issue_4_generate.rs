//! Issue 4: the generator writes RH20T's layout deterministically (any worker count, any
//! sharding), survives SIGKILL with `--resume`, reads back exactly, and NumPy reads its files.
#![cfg(feature = "render")]

use crate::common;

use common::{alignsim, temp_dir};

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use alignsim::formats::episode::manifest::sha256_hex;
use alignsim::formats::episode::{Dataset, ImageFormat, Shard, layout};
use alignsim::generate::{self, GenerateOptions};
use alignsim::render::{RenderScene, Renderer, View};
use alignsim::{Embodiment, FrameSampling, Phase, Scene, run_demo_sampled};

fn options(scene: Scene, episodes: u64, workers: usize) -> GenerateOptions {
    let text = std::fs::read(common::scene_path(&scene.name)).unwrap_or_default();
    GenerateOptions {
        scene_file: format!("scenes/{}.toml", scene.name),
        scene_sha256: sha256_hex(&text),
        scene,
        episodes,
        seed: 7,
        embodiments: Embodiment::ALL.to_vec(),
        workers,
        shard: None,
        resume: false,
        image_format: ImageFormat::Jpg,
        sampling: FrameSampling::default(),
        retry_failed: false,
    }
}

fn run(out: &Path, options: &GenerateOptions) -> alignsim::formats::episode::Manifest {
    generate::generate(out, options, &|_| {}).unwrap()
}

/// Every file under `root`: relative path -> bytes hash.
fn tree(root: &Path) -> BTreeMap<String, String> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<String, String>) {
        for entry in std::fs::read_dir(dir).unwrap().flatten() {
            let path = entry.path();
            if path.is_dir() {
                walk(root, &path, out);
            } else {
                let relative = path
                    .strip_prefix(root)
                    .unwrap()
                    .to_string_lossy()
                    .to_string();
                out.insert(relative, sha256_hex(&std::fs::read(&path).unwrap()));
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(root, root, &mut out);
    out
}

fn assert_same_tree(a: &Path, b: &Path) {
    let (ta, tb) = (tree(a), tree(b));
    let only_a: Vec<&String> = ta.keys().filter(|k| !tb.contains_key(*k)).collect();
    let only_b: Vec<&String> = tb.keys().filter(|k| !ta.contains_key(*k)).collect();
    assert!(
        only_a.is_empty() && only_b.is_empty(),
        "only in {}: {only_a:?}\nonly in {}: {only_b:?}",
        a.display(),
        b.display()
    );
    let differ: Vec<&String> = ta
        .iter()
        .filter(|(k, v)| tb[*k] != **v)
        .map(|(k, _)| k)
        .collect();
    assert!(differ.is_empty(), "files differ: {differ:?}");
}

#[test]
fn round_trip_reads_back_what_was_rendered() {
    let scene = common::load("tiny");
    let out = temp_dir("roundtrip");
    let manifest = run(&out, &options(scene.clone(), 2, 2));
    assert_eq!(manifest.episodes.len(), 2);
    let dataset = Dataset::open(&out).unwrap();
    assert_eq!(dataset.pairs().len(), 2);
    let pair = &manifest.episodes[1];
    for entry in &pair.episodes {
        let episode = dataset.open_episode(&entry.dir).unwrap();
        // Re-run the same demonstration and re-render its frames to compare.
        let demo = run_demo_sampled(
            &scene,
            pair.seed,
            entry.embodiment,
            &FrameSampling::default(),
        );
        let labels: Vec<Phase> = episode.labels.iter().map(|(_, l)| l.unwrap()).collect();
        assert_eq!(labels, demo.labels, "{}: labels", entry.dir);
        let (trace, frame_ticks) = episode.trace().unwrap();
        assert_eq!(
            trace, demo.trace,
            "{}: the stored trace is the simulated one",
            entry.dir
        );
        assert_eq!(frame_ticks, demo.frame_ticks);
        let render_scene =
            RenderScene::for_episode(&scene, &demo.layout, entry.embodiment, pair.seed);
        let mut renderer = Renderer::new().unwrap();
        renderer.load(&render_scene);
        let frame_index = demo
            .labels
            .iter()
            .position(|&p| p == Phase::Lifting)
            .unwrap();
        let poses = render_scene.poses(Some(&demo.trace.ticks[demo.frame_ticks[frame_index]]));
        for camera in &render_scene.cameras {
            let c = episode.camera_index(&camera.name).unwrap();
            let stream = &episode.cameras[c];
            assert_eq!(stream.serial, camera.name);
            let k = stream.intrinsics.unwrap();
            let e = &camera.intrinsics;
            for (a, b) in [(k.fx, e.fx), (k.fy, e.fy), (k.cx, e.cx), (k.cy, e.cy)] {
                assert!((a - b).abs() < 1e-9, "intrinsics {a} vs {b}");
            }
            let extrinsics = stream.world_to_camera.unwrap();
            assert!(
                (extrinsics.to_homogeneous() - camera.world_to_camera.to_homogeneous())
                    .abs()
                    .max()
                    < 1e-12
            );
            let view = View {
                camera,
                poses: &poses,
                shadows: true,
                reuse_shadow_map: false,
                noise_seed: 0,
            };
            let rendered = renderer.render(&render_scene, &[view]).unwrap().remove(0);
            let frame = episode.frame(c, frame_index).unwrap();
            assert_eq!(frame.label, Some(Phase::Lifting));
            assert_eq!(
                (frame.width, frame.height),
                (rendered.width, rendered.height)
            );
            let worst = frame
                .depth_m
                .iter()
                .zip(&rendered.depth_m)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            // Rounding to whole millimetres (quarter-millimetres for letter serials).
            assert!(
                worst <= 0.0005 + 1e-6,
                "{}: depth differs by {worst} m",
                entry.dir
            );
            // JPEG is lossy: the mean colour error stays small.
            let colour_error: f64 = frame
                .color_rgb
                .iter()
                .zip(&rendered.color_rgb)
                .map(|(a, b)| f64::from(a.abs_diff(*b)))
                .sum::<f64>()
                / frame.color_rgb.len() as f64;
            assert!(colour_error < 6.0, "mean colour error {colour_error}");
            if entry.embodiment == Embodiment::Robot {
                let width = frame.gripper_width_m.unwrap();
                assert!(
                    (width - demo.trace.ticks[demo.frame_ticks[frame_index]].aperture_m).abs()
                        < 1e-9
                );
            }
            let tcp = frame.tcp.unwrap();
            let tick = &demo.trace.ticks[demo.frame_ticks[frame_index]];
            let in_camera =
                camera.world_to_camera * nalgebra::Point3::from(tick.effector_position_m);
            assert!((in_camera.x - tcp[0]).abs() < 1e-9 && (in_camera.z - tcp[2]).abs() < 1e-9);
        }
        assert_eq!(
            episode.metadata["alignsim"]["embodiment"],
            entry.embodiment.name()
        );
        assert_eq!(
            episode.metadata["calib"].as_u64().unwrap().to_string(),
            pair.calib
        );
    }
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn numpy_reads_every_generated_npy() {
    let Some(python) = common::numpy_python() else {
        return;
    };
    let out = temp_dir("numpy");
    run(&out, &options(common::load("tiny"), 1, 1));
    let script = r#"
import glob, json, os, sys
import numpy as np
root = sys.argv[1]
checked = 0
for path in sorted(glob.glob(os.path.join(root, "**", "*.npy"), recursive=True)):
    name = os.path.basename(path)
    if name == "tcp.npy" and os.sep + "calib" + os.sep in path:
        # RH20T's calib_tcp: a plain array, loaded without allow_pickle.
        v = np.load(path)
        assert v.shape == (7,) and v.dtype == np.float64, (v.shape, v.dtype)
        assert abs(np.linalg.norm(v[3:]) - 1.0) < 1e-9
        checked += 1
        continue
    d = np.load(path, allow_pickle=True).item()
    assert isinstance(d, dict), path
    name = os.path.basename(path)
    episode = os.path.dirname(os.path.dirname(path))
    if name == "timestamps.npy":
        frames = len(open(os.path.join(episode, "labels.csv")).read().strip().splitlines()) - 1
        assert sorted(d) == ["color", "depth"], d.keys()
        assert len(d["color"]) == frames and all(isinstance(t, int) and len(str(t)) == 13 for t in d["color"])
        assert d["color"] == d["depth"]
    elif name == "intrinsics.npy":
        for serial, k in d.items():
            assert isinstance(k, np.ndarray) and k.shape == (3, 4) and k.dtype == np.float64, (serial, k)
            assert abs(k[2, 2] - 1.0) < 1e-12 and k[0, 0] > 0
    elif name == "extrinsics.npy":
        for serial, m in d.items():
            assert m.shape == (1, 4, 4), m.shape
            r = m[0, :3, :3]
            assert np.allclose(r @ r.T, np.eye(3), atol=1e-9) and np.allclose(m[0, 3], [0, 0, 0, 1])
    elif name == "tcp.npy" and "transformed" in path:
        for serial, items in d.items():
            assert isinstance(items, list) and items
            assert isinstance(items[0]["timestamp"], int) and items[0]["tcp"].shape == (7,)
            q = items[0]["tcp"][3:]
            assert abs(np.linalg.norm(q) - 1.0) < 1e-9
    elif name == "tcp_base.npy":
        for serial, items in d.items():
            assert isinstance(items, list) and items and items[0]["tcp"].shape == (7,)
            assert isinstance(items[0]["timestamp"], int)
    elif name in ("force_torque.npy", "force_torque_base.npy"):
        for serial, items in d.items():
            assert isinstance(items, list) and items
            for item in items:
                assert item["zeroed"].shape == (6,) and item["raw"].shape == (6,)
                assert item["zeroed"].dtype == np.float64 and isinstance(item["timestamp"], int)
    elif name == "gripper.npy":
        for serial, by_time in d.items():
            for ts, state in by_time.items():
                assert isinstance(ts, int)
                assert state["gripper_info"].shape == (3,) and 0 <= state["gripper_info"][0] <= 200
                assert state["gripper_command"].shape == (3,)
    elif name == "trace.npy":
        n = d["time_s"].shape[0]
        assert d["effector_position_m"].shape == (n, 3) and d["digit_touch"].dtype == np.bool_
        assert d["distractor_poses"].shape[0] == n and d["distractor_poses"].shape[2] == 7
        assert d["frame_ticks"].dtype == np.int64 and d["phase_names"][0] == "reaching"
        assert d["context"]["embodiment"] in ("robot", "human")
    else:
        raise AssertionError("unexpected npy " + path)
    checked += 1
print(checked)
"#;
    let output = Command::new(python)
        .args(["-c", script])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let checked: usize = String::from_utf8_lossy(&output.stdout)
        .trim()
        .parse()
        .unwrap();
    // calib (3) + per episode: 2 cameras' timestamps, tcp, tcp_base, trace; + robot gripper
    // and both force/torque files.
    assert_eq!(checked, 3 + 2 * 5 + 3, "npy files checked");
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn output_is_byte_identical_across_workers_and_shards() {
    let scene = common::load("tiny");
    let one = temp_dir("workers1");
    let two = temp_dir("workers2");
    let sharded = temp_dir("sharded");
    let base = options(scene, 3, 1);
    run(&one, &base);
    run(
        &two,
        &GenerateOptions {
            workers: 2,
            ..base.clone()
        },
    );
    for index in [1, 0] {
        run(
            &sharded,
            &GenerateOptions {
                workers: 1,
                shard: Some(Shard { index, count: 2 }),
                ..base.clone()
            },
        );
    }
    assert!(sharded.join("manifest.shard-0-of-2.json").exists());
    generate::merge(&sharded).unwrap();
    assert_same_tree(&one, &two);
    assert_same_tree(&one, &sharded);
    for dir in [one, two, sharded] {
        std::fs::remove_dir_all(dir).ok();
    }
}

fn generate_command(out: &Path, resume: bool) -> Command {
    let mut command = alignsim();
    command.args([
        "generate",
        "--scene",
        "scenes/tiny.toml",
        "--episodes",
        "4",
        "--seed",
        "3",
        "--workers",
        "2",
        "--out",
    ]);
    command.arg(out);
    if resume {
        command.arg("--resume");
    }
    command.stdout(Stdio::null()).stderr(Stdio::null());
    command
}

fn published_episodes(out: &Path) -> usize {
    std::fs::read_dir(out)
        .map(|d| {
            d.flatten()
                .filter(|e| layout::parse_episode_name(&e.file_name().to_string_lossy()).is_some())
                .count()
        })
        .unwrap_or(0)
}

fn partial_exists(out: &Path) -> bool {
    std::fs::read_dir(out)
        .map(|d| {
            d.flatten().any(|e| {
                e.file_name()
                    .to_string_lossy()
                    .starts_with(layout::PARTIAL_PREFIX)
            })
        })
        .unwrap_or(false)
}

#[test]
fn sigkill_at_any_point_then_resume_gives_the_uninterrupted_bytes() {
    let reference = temp_dir("uninterrupted");
    assert!(
        generate_command(&reference, false)
            .status()
            .unwrap()
            .success()
    );
    // Kill points: while the first episode is being written, after 1 and after 5 of the 8
    // episodes are published, and once everything but the manifest may be done.
    type Reached = Box<dyn Fn(&Path) -> bool>;
    let points: [(&str, Reached); 4] = [
        ("first partial", Box::new(partial_exists)),
        (
            "1 published",
            Box::new(|p: &Path| published_episodes(p) >= 1),
        ),
        (
            "5 published",
            Box::new(|p: &Path| published_episodes(p) >= 5),
        ),
        (
            "8 published",
            Box::new(|p: &Path| published_episodes(p) >= 8),
        ),
    ];
    for (name, reached) in points {
        let out = temp_dir(&format!("killed-{}", name.replace(' ', "-")));
        let mut child = generate_command(&out, false).spawn().unwrap();
        let started = Instant::now();
        while !reached(&out) && started.elapsed() < Duration::from_secs(60) {
            if child.try_wait().unwrap().is_some() {
                break;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        let still_running = child.try_wait().unwrap().is_none();
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        if name != "8 published" {
            assert!(
                still_running,
                "{name}: the generator finished before it could be killed"
            );
        }
        // Nothing half-written is visible: every published episode is complete.
        for entry in std::fs::read_dir(&out).unwrap().flatten() {
            let name = entry.file_name().to_string_lossy().to_string();
            if layout::parse_episode_name(&name).is_some() {
                assert!(
                    entry.path().join(layout::METADATA_FILE).exists(),
                    "{name} published without metadata"
                );
            }
        }
        if published_episodes(&out) > 0 {
            // A plain run refuses a folder holding part of a job.
            assert!(
                !generate_command(&out, false).status().unwrap().success(),
                "{name}: a plain run must not overwrite"
            );
        }
        assert!(
            generate_command(&out, true).status().unwrap().success(),
            "{name}: resume failed"
        );
        assert!(!partial_exists(&out));
        assert_same_tree(&reference, &out);
        std::fs::remove_dir_all(&out).ok();
    }
    std::fs::remove_dir_all(&reference).ok();
}

#[test]
fn oversampling_multiplies_the_named_phases_frames() {
    let scene = common::load("pick_place");
    let mut sampling = FrameSampling::default();
    sampling.factors[Phase::Grasping.index()] = 3.0;
    sampling.factors[Phase::Lifting.index()] = 3.0;
    sampling.check(scene.ticks_per_frame()).unwrap();
    let mut uniform = [0usize; Phase::COUNT];
    let mut dense = [0usize; Phase::COUNT];
    for e in 0..6 {
        let seed = alignsim::vocab::seed::episode_seed(1, e);
        for embodiment in Embodiment::ALL {
            let a = run_demo_sampled(&scene, seed, embodiment, &FrameSampling::default());
            let b = run_demo_sampled(&scene, seed, embodiment, &sampling);
            assert_eq!(a.trace, b.trace, "sampling changes frames, not physics");
            for (c, n) in uniform
                .iter_mut()
                .zip(alignsim::vocab::phase::histogram(&a.labels))
            {
                *c += n;
            }
            for (c, n) in dense
                .iter_mut()
                .zip(alignsim::vocab::phase::histogram(&b.labels))
            {
                *c += n;
            }
            // Timestamps stay strictly increasing.
            assert!(b.frame_ticks.windows(2).all(|w| w[0] < w[1]));
        }
    }
    for phase in Phase::ALL {
        let ratio = dense[phase.index()] as f64 / uniform[phase.index()] as f64;
        let expected = sampling.factors[phase.index()];
        assert!(
            (ratio / expected - 1.0).abs() < 0.15,
            "{phase}: {} -> {} frames, ratio {ratio:.2}, expected {expected}",
            uniform[phase.index()],
            dense[phase.index()]
        );
    }
    // And the generator honours it end to end.
    let out = temp_dir("oversample");
    let manifest = run(
        &out,
        &GenerateOptions {
            sampling,
            ..options(common::load("tiny"), 1, 1)
        },
    );
    assert_eq!(manifest.job.oversample.get("grasping"), Some(&3.0));
    assert!(
        FrameSampling {
            factors: [30.0; Phase::COUNT]
        }
        .check(12)
        .is_err(),
        "more than ticks per frame is refused"
    );
    std::fs::remove_dir_all(&out).ok();
}

/// Tiny with a target so slippery that some grasps fail.
fn slippery_tiny() -> Scene {
    let mut table = common::tree("tiny");
    *common::at(&mut table, "target.friction") =
        toml::Value::Array(vec![toml::Value::from(0.0), toml::Value::from(0.2)]);
    *common::at(&mut table, "target.mass_kg") =
        toml::Value::Array(vec![toml::Value::from(0.15), toml::Value::from(0.2)]);
    common::parse(&table).unwrap()
}

#[test]
fn failed_episodes_are_kept_flagged_or_retried() {
    let scene = slippery_tiny();
    let kept = temp_dir("failed-kept");
    let base = GenerateOptions {
        scene_file: "slippery".into(),
        ..options(scene, 8, 2)
    };
    let manifest = run(&kept, &base);
    let failed: Vec<&alignsim::formats::episode::EpisodeEntry> = manifest
        .episodes
        .iter()
        .flat_map(|p| &p.episodes)
        .filter(|e| !e.success)
        .collect();
    assert!(
        !failed.is_empty(),
        "the slippery scene should drop some objects"
    );
    for entry in &failed {
        let episode = Dataset::open(&kept)
            .unwrap()
            .open_episode(&entry.dir)
            .unwrap();
        assert_eq!(episode.metadata["alignsim"]["failed"], true);
        assert_eq!(episode.metadata["rating"], 1);
        // Honest labels: whatever was carried was off the table while it was.
        let (trace, frame_ticks) = episode.trace().unwrap();
        for ((_, label), &tick) in episode.labels.iter().zip(&frame_ticks) {
            let supported =
                trace.ticks[tick].object_on_table || trace.ticks[tick].object_on_distractor;
            assert!(
                !(supported && matches!(label, Some(Phase::Transporting | Phase::Holding))),
                "{}: {label:?} on the table",
                entry.dir
            );
        }
    }
    let retried = temp_dir("failed-retried");
    let manifest = run(
        &retried,
        &GenerateOptions {
            retry_failed: true,
            ..base
        },
    );
    assert!(
        manifest
            .episodes
            .iter()
            .flat_map(|p| &p.episodes)
            .all(|e| e.success)
    );
    let replaced: Vec<&alignsim::formats::episode::PairEntry> =
        manifest.episodes.iter().filter(|p| p.attempt > 0).collect();
    assert!(!replaced.is_empty());
    for pair in replaced {
        assert_ne!(
            pair.seed,
            alignsim::vocab::seed::episode_seed(7, pair.index),
            "a retry uses a fresh seed"
        );
    }
    std::fs::remove_dir_all(&kept).ok();
    std::fs::remove_dir_all(&retried).ok();
}

#[test]
fn inspect_and_verify_report_on_the_folder() {
    let out = temp_dir("inspect");
    run(&out, &options(common::load("tiny"), 2, 2));
    let output = alignsim()
        .args(["inspect", "--json"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(output.status.success());
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(report["episodes"], 4);
    assert_eq!(report["success_rate"], 1.0);
    for embodiment in ["robot", "human"] {
        let frames = report[embodiment]["frames"].as_u64().unwrap();
        let counted: u64 = report[embodiment]["phase_frames"]
            .as_object()
            .unwrap()
            .values()
            .map(|v| v.as_u64().unwrap())
            .sum();
        assert_eq!(frames, counted);
        assert!(frames > 0);
    }
    assert_eq!(report["problems"].as_array().unwrap().len(), 0, "{report}");
    assert_eq!(report["resolution"], serde_json::json!([96, 54]));
    let ok = alignsim().arg("verify").arg(&out).output().unwrap();
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stdout)
    );
    // Corrupt one label file: verify names it and exits 1.
    let victim = out
        .join(layout::episode_dir_name(1, Embodiment::Human))
        .join(layout::LABELS_FILE);
    let mut text = std::fs::read_to_string(&victim).unwrap();
    text.push_str("1700000000000,nothing\n");
    std::fs::write(&victim, text).unwrap();
    let bad = alignsim().arg("verify").arg(&out).output().unwrap();
    assert_eq!(bad.status.code(), Some(1));
    let stdout = String::from_utf8_lossy(&bad.stdout);
    assert!(
        stdout.contains("task_0004_user_0001_scene_0002_cfg_0002_human/labels.csv"),
        "{stdout}"
    );
    // A second plain run into the folder is refused.
    let again = alignsim()
        .args([
            "generate",
            "--scene",
            "scenes/tiny.toml",
            "--episodes",
            "2",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(again.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&again.stderr).contains("--resume"));
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn shard_auto_reads_the_cluster_array_variables() {
    let out = temp_dir("shard-auto");
    let status = alignsim()
        .args([
            "generate",
            "--scene",
            "scenes/tiny.toml",
            "--episodes",
            "3",
            "--shard",
            "auto",
            "--out",
        ])
        .arg(&out)
        .env("SLURM_ARRAY_TASK_ID", "2")
        .env("SLURM_ARRAY_TASK_MIN", "1")
        .env("SLURM_ARRAY_TASK_COUNT", "2")
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());
    // Task 2 of an array numbered from 1 is shard 1 of 2: episode 1 only.
    let manifest =
        alignsim::formats::episode::Manifest::read(&out.join("manifest.shard-1-of-2.json"))
            .unwrap();
    assert_eq!(
        manifest
            .episodes
            .iter()
            .map(|p| p.index)
            .collect::<Vec<_>>(),
        vec![1]
    );
    assert_eq!(manifest.shard, Some(Shard { index: 1, count: 2 }));
    let k8s = alignsim()
        .args([
            "generate",
            "--scene",
            "scenes/tiny.toml",
            "--episodes",
            "3",
            "--shard",
            "auto",
            "--out",
        ])
        .arg(&out)
        .env_remove("SLURM_ARRAY_TASK_ID")
        .env("JOB_COMPLETION_INDEX", "0")
        .env("ALIGNSIM_SHARD_COUNT", "2")
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(k8s.success());
    generate::merge(&out).unwrap();
    let merged = alignsim::formats::episode::Manifest::read(&out.join("manifest.json")).unwrap();
    assert_eq!(
        merged.episodes.iter().map(|p| p.index).collect::<Vec<_>>(),
        vec![0, 1, 2]
    );
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn bad_generator_flags_are_named() {
    let out = temp_dir("bad-flags");
    for (flag, value, needle) in [
        ("--oversample", "grab=3", "grab"),
        ("--oversample", "grasping=100", "Grasping by 100"),
        ("--shard", "2/2", "0 <= I < N"),
        ("--shard", "auto", "SLURM_ARRAY_TASK_ID"),
    ] {
        let output = alignsim()
            .args([
                "generate",
                "--scene",
                "scenes/tiny.toml",
                flag,
                value,
                "--out",
            ])
            .arg(&out)
            .env_remove("SLURM_ARRAY_TASK_ID")
            .env_remove("JOB_COMPLETION_INDEX")
            .output()
            .unwrap();
        assert_eq!(output.status.code(), Some(1), "{flag} {value}");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(stderr.contains(needle), "{flag} {value}: {stderr}");
    }
    assert!(!out.exists(), "nothing written for bad flags");
}

#[test]
fn resume_refuses_another_jobs_folder() {
    let out = temp_dir("other-job");
    let first = options(common::load("tiny"), 1, 1);
    run(&out, &first);
    let other = GenerateOptions {
        seed: 8,
        resume: true,
        ..first.clone()
    };
    let error = generate::generate(&out, &other, &|_| {})
        .unwrap_err()
        .to_string();
    assert!(error.contains("different settings"), "{error}");
    // Even without the manifest (killed before writing it), the episodes say whose they are.
    std::fs::remove_file(out.join("manifest.json")).unwrap();
    let error = generate::generate(&out, &other, &|_| {})
        .unwrap_err()
        .to_string();
    assert!(error.contains("another job"), "{error}");
    std::fs::remove_dir_all(&out).ok();
}
