//! Issue 12: `alignsim export lerobot` writes a LeRobot v3.0 dataset that an independent reader
//! (pyarrow + pandas: `tools/check_lerobot.py`) finds complete and self-consistent, and whose
//! contents are the episodes' own: phase labels, TCP, subtask spans, lossless depth, colour
//! video within codec tolerance, every episode starting at its video span.
#![cfg(feature = "render")]

mod common;

use std::path::Path;
use std::process::Command;

use alignsim::FrameSampling;
use alignsim::episode::manifest::sha256_hex;
use alignsim::episode::{Dataset, Decode, ImageFormat, layout};
use alignsim::generate::{self, GenerateOptions};
use alignsim::video::VideoFrames;

fn options(sampling: FrameSampling) -> GenerateOptions {
    common::tiny_job(2, 5, ImageFormat::Jpg, sampling)
}

/// The python of tools/pyarrow_venv.sh; `None` (a printed skip) only outside CI.
fn pyarrow_python() -> Option<String> {
    let out = Command::new("bash")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/pyarrow_venv.sh"))
        .output()
        .expect("bash runs");
    if out.status.success() {
        return Some(String::from_utf8_lossy(&out.stdout).trim().to_string());
    }
    let reason = format!(
        "tools/pyarrow_venv.sh failed (no PyPI?): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(std::env::var("CI").as_deref() != Ok("true"), "{reason}");
    println!("skipped: {reason}");
    None
}

fn export(dir: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    common::alignsim()
        .args(["export", "lerobot", dir.to_str().unwrap(), "--out"])
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

#[test]
fn export_is_complete_for_an_independent_reader_and_holds_the_episodes() {
    let Some(python) = pyarrow_python() else {
        return;
    };
    let root = common::temp_dir("lerobot");
    let dir = root.join("episodes");
    generate::generate(&dir, &options(FrameSampling::default()), &|_| {}).unwrap();
    let out = root.join("lerobot");
    let run = export(&dir, &out, &[]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(!root.join("lerobot.partial").exists());

    let check = Command::new(&python)
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/check_lerobot.py"))
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        check.status.success(),
        "the independent reader found problems:\n{}",
        String::from_utf8_lossy(&check.stderr)
    );
    let found: serde_json::Value = serde_json::from_slice(&check.stdout).unwrap();

    // What the source episodes hold, in the export's order (folder names sorted).
    let dataset = Dataset::open(&dir).unwrap();
    let mut phases = Vec::new();
    let mut lengths = Vec::new();
    let mut subtasks = Vec::new();
    for (e, (name, parsed)) in dataset.episodes.iter().enumerate() {
        let episode = dataset.open_episode(name).unwrap();
        // Provenance: which episode, whose, its seed (all 64 bits) and success.
        let provenance = &found["episode_provenance"][e];
        assert_eq!(provenance["episode"], serde_json::json!(name));
        assert_eq!(
            provenance["embodiment"],
            serde_json::json!(if parsed.human { "human" } else { "robot" })
        );
        assert_eq!(
            provenance["seed"],
            episode.metadata["alignsim"]["episode_seed"]
        );
        assert_eq!(
            provenance["success"],
            episode.metadata["alignsim"]["success"]
        );
        let labels: Vec<usize> = episode
            .labels
            .iter()
            .map(|(_, l)| l.unwrap().index())
            .collect();
        let mut starts = vec![0];
        for k in 1..labels.len() {
            if labels[k] != labels[k - 1] {
                starts.push(k);
            }
        }
        subtasks.push(starts);
        lengths.push(labels.len());
        phases.extend(labels);
    }
    assert_eq!(found["episodes"], serde_json::json!(dataset.episodes.len()));
    assert_eq!(found["frames"], serde_json::json!(phases.len()));
    // The scene's frame rate (tiny: 20 frames/s), from the first episode's frame gap.
    let first = dataset.open_episode(&dataset.episodes[0].0).unwrap();
    let fps = (1000.0 / (first.labels[1].0 - first.labels[0].0) as f64).round();
    assert_eq!(found["fps"], serde_json::json!(fps as u32));
    assert_eq!(found["row_groups"], serde_json::json!(lengths));
    assert_eq!(found["phase_index"], serde_json::json!(phases));
    for (e, starts) in subtasks.iter().enumerate() {
        assert_eq!(found["subtasks"][e]["starts"], serde_json::json!(starts));
    }
    assert_eq!(found["tasks"], serde_json::json!([alignsim::lerobot::TASK]));

    // The first episode's state is its trace's TCP and opening at the frame ticks.
    let (trace, ticks) = first.trace().unwrap();
    for k in 0..3 {
        let r = &trace.ticks[ticks[k]];
        let want = [
            r.effector_position_m[0],
            r.effector_position_m[1],
            r.effector_position_m[2],
            r.effector_rotation_wxyz[0],
            r.effector_rotation_wxyz[1],
            r.effector_rotation_wxyz[2],
            r.effector_rotation_wxyz[3],
            r.aperture_m,
        ];
        for (got, want) in found["state_first_rows"][k]
            .as_array()
            .unwrap()
            .iter()
            .zip(want)
        {
            assert!(
                (got.as_f64().unwrap() - want).abs() < 1e-6,
                "{got} vs {want}"
            );
        }
    }

    // Depth is lossless: the first frame's PNG is the encoding of the source depth.
    for stream in &first.cameras {
        let frame = first
            .decode(
                first.camera_index(&stream.serial).unwrap(),
                0,
                Decode::DepthOnly,
            )
            .unwrap();
        let units = layout::depth_units_per_m(&stream.serial);
        let depth: Vec<u16> = frame
            .depth_m
            .iter()
            .map(|&z| (f64::from(z) * units).round() as u16)
            .collect();
        let png = alignsim::rgbd::depth_png(&depth, frame.width, frame.height).unwrap();
        assert_eq!(
            found["first_depth_png_sha256"][format!("observation.depth.{}", stream.serial)],
            serde_json::json!(sha256_hex(&png))
        );
    }

    // Each camera's video holds every frame in episode order; an episode's first frame is
    // at its from_timestamp and looks like the source frame.
    for stream in &first.cameras {
        let key = format!("observation.images.{}", stream.serial);
        let path = out.join(format!("videos/{key}/chunk-000/file-000.mp4"));
        let mut video = VideoFrames::open(&path).unwrap();
        assert_eq!(video.len(), phases.len());
        let from = found["video_from_timestamps"][&key].as_array().unwrap();
        let e = 1;
        let at = (from[e].as_f64().unwrap() * fps).round() as usize;
        assert_eq!(at, lengths[0]);
        let episode = dataset.open_episode(&dataset.episodes[e].0).unwrap();
        let source = episode
            .decode(
                episode.camera_index(&stream.serial).unwrap(),
                0,
                Decode::ColorOnly,
            )
            .unwrap();
        let decoded = video.frame(at, true).unwrap();
        let squared: f64 = source
            .color_rgb
            .iter()
            .zip(&decoded.rgb)
            .map(|(a, b)| (f64::from(*a) - f64::from(*b)).powi(2))
            .sum();
        let psnr = 10.0 * (255.0f64.powi(2) * source.color_rgb.len() as f64 / squared).log10();
        assert!(psnr > 30.0, "{key}: episode {e} frame 0 at {psnr:.1} dB");
    }

    // Refusals: an existing folder, an unknown camera, uneven frame times.
    let again = export(&dir, &out, &[]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("already exists"));
    let unknown = export(&dir, &root.join("other"), &["--cameras", "123"]);
    let stderr = String::from_utf8_lossy(&unknown.stderr);
    assert!(stderr.contains("no camera 123"), "{stderr}");
    assert!(!root.join("other").exists() && !root.join("other.partial").exists());
    // A frame file gone from the last episode: the export fails there, naming the frame, and
    // leaves neither the output nor its partial folder.
    let last = dataset
        .open_episode(&dataset.episodes.last().unwrap().0)
        .unwrap();
    std::fs::remove_file(&last.cameras[0].color[1].1).unwrap();
    let broken = export(&dir, &root.join("broken"), &[]);
    let stderr = String::from_utf8_lossy(&broken.stderr);
    assert!(!broken.status.success());
    let missing = last.cameras[0].color[1].0.to_string();
    assert!(
        stderr.contains(&format!("first missing: {missing}")),
        "{stderr}"
    );
    assert!(!root.join("broken").exists() && !root.join("broken.partial").exists());
    let dense = root.join("dense");
    let mut sampling = FrameSampling::default();
    sampling.factors[alignsim::Phase::Grasping.index()] = 2.0;
    generate::generate(&dense, &options(sampling), &|_| {}).unwrap();
    let uneven = export(&dense, &root.join("dense-lr"), &[]);
    let stderr = String::from_utf8_lossy(&uneven.stderr);
    assert!(stderr.contains("--oversample"), "{stderr}");
    std::fs::remove_dir_all(&root).ok();
}
