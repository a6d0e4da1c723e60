//! Issue 12: `alignsim view` writes a rerun recording that the matching rerun-sdk accepts
//! (`rerun rrd verify`) and reads back holding the episode pair: every camera's pinhole, colour,
//! depth and point cloud per frame, the TCP and gripper, the phases as state changes, and with a
//! joint run both heads' probabilities and the alignment trace.
#![cfg(all(feature = "rerun", feature = "render"))]

use crate::common;

use std::path::Path;
use std::process::Command;

use alignsim::FrameSampling;
use alignsim::formats::episode::{Dataset, ImageFormat};
use alignsim::generate;

/// The python of tools/rerun_venv.sh; `None` (a printed skip) only outside CI.
fn rerun_python() -> Option<String> {
    let out = Command::new("bash")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/rerun_venv.sh"))
        .output()
        .expect("bash runs");
    if out.status.success() {
        return Some(String::from_utf8_lossy(&out.stdout).trim().to_string());
    }
    let reason = format!(
        "tools/rerun_venv.sh failed (no PyPI?): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    common::skip("rerun_python", &reason);
    None
}

fn check(python: &str, file: &Path) -> serde_json::Value {
    let out = Command::new(python)
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/check_rrd.py"))
        .arg(file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "the rerun reader refused {}:\n{}",
        file.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn a_recording_is_valid_and_holds_the_pair() {
    let Some(python) = rerun_python() else {
        return;
    };
    let root = common::temp_dir("rerun");
    let dir = root.join("episodes");
    generate::generate(
        &dir,
        &common::tiny_job(1, 3, ImageFormat::Jpg, FrameSampling::default()),
        &|_| {},
    )
    .unwrap();
    let file = root.join("pair.rrd");
    let run = common::alignsim()
        .arg("view")
        .arg(&dir)
        .arg("--out")
        .arg(&file)
        .output()
        .unwrap();
    common::assert_success(&run);
    assert!(!root.join("pair.rrd.partial").exists());
    let found = check(&python, &file);
    let entities = &found["entities"];

    let dataset = Dataset::open(&dir).unwrap();
    for (prefix, name) in [
        ("robot", &dataset.episodes[0].0),
        ("human", &dataset.episodes[1].0),
    ] {
        let episode = dataset.open_episode(name).unwrap();
        let frames = episode.frame_count();
        for stream in &episode.cameras {
            let cam = format!("{prefix}/world/cam_{}", stream.serial);
            let has = |entity: &str, component: &str| {
                entities[entity]["components"]
                    .as_array()
                    .is_some_and(|c| c.iter().any(|x| x.as_str().unwrap().ends_with(component)))
            };
            assert!(
                has(&cam, "Pinhole:image_from_camera"),
                "{cam}: {}",
                entities[&cam]
            );
            assert!(has(&cam, "Transform3D:translation"), "{cam}");
            assert!(has(&format!("{cam}/color"), "EncodedImage:blob"), "{cam}");
            assert!(
                has(&format!("{cam}/depth"), "EncodedDepthImage:blob"),
                "{cam}"
            );
            let points = format!("{prefix}/world/points/{}", stream.serial);
            assert!(has(&points, "Points3D:positions"), "{points}");
            for entity in [format!("{cam}/color"), format!("{cam}/depth"), points] {
                assert_eq!(
                    entities[&entity]["rows"],
                    serde_json::json!(frames),
                    "{entity}"
                );
            }
        }
        // The phases: one state change per run of labels.csv, at the run's first frame.
        let mut runs = Vec::new();
        for (k, (_, label)) in episode.labels.iter().enumerate() {
            let name = label.unwrap().name();
            if runs.last().is_none_or(|(_, n): &(usize, &str)| *n != name) {
                runs.push((k, name));
            }
        }
        let states: Vec<(usize, String)> = found["states"][format!("{prefix}/phase")]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| {
                (
                    s[0].as_u64().unwrap() as usize,
                    s[1].as_str().unwrap().to_string(),
                )
            })
            .collect();
        let want: Vec<(usize, String)> = runs.iter().map(|(k, n)| (*k, n.to_string())).collect();
        assert_eq!(states, want, "{prefix}");
        // The TCP height per frame, as the reader joins it (world = overhead camera pose^-1 *
        // TCP in its frame).
        let z = found["scalars"][format!("{prefix}/tcp/z_m")]
            .as_array()
            .unwrap();
        assert_eq!(z.len(), frames);
        let c = episode.default_camera();
        let stream = &episode.cameras[c];
        for (k, row) in z.iter().enumerate().step_by(7) {
            let t = stream.joins[k].tcp.unwrap();
            let in_world =
                stream.world_to_camera.unwrap().inverse() * nalgebra::Point3::new(t[0], t[1], t[2]);
            assert!(
                (row[1].as_f64().unwrap() - in_world.z).abs() < 1e-9,
                "{prefix} frame {k}"
            );
        }
    }
    // A gripper width for the robot only (human episodes have no gripper.npy).
    assert!(
        found["scalars"]["robot/gripper_width_mm"]
            .as_array()
            .is_some()
    );
    assert!(found["scalars"]["human/gripper_width_mm"].is_null());

    // Refusals name the cause: an unknown episode, an unknown camera; nothing is left.
    let bad = common::alignsim()
        .args(["view", dir.to_str().unwrap(), "--episode", "nope", "--out"])
        .arg(root.join("bad.rrd"))
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&bad.stderr).contains("no episode nope"));
    let bad = common::alignsim()
        .args(["view", dir.to_str().unwrap(), "--cameras", "123", "--out"])
        .arg(root.join("bad.rrd"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(stderr.contains("123"), "{stderr}");
    assert!(!root.join("bad.rrd").exists() && !root.join("bad.rrd.partial").exists());
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn a_recording_with_a_joint_run_holds_both_heads_and_the_alignment() {
    let Some(python) = rerun_python() else {
        return;
    };
    let dir = common::temp_dir("rerun-joint");
    let s = common::joint::setup(&dir);
    let run = dir.join("joint");
    common::assert_success(&common::joint::alignsim(
        &["train", "joint", "--epochs", "2"],
        &[
            ("--data", &s.data),
            ("--out", &run),
            ("--config", &s.config),
            ("--frames-run", &s.frames),
            ("--backbone-weights", &s.weights),
        ],
    ));
    let dataset = Dataset::open(&s.data).unwrap();
    let (robot, human) = dataset.pairs()[0].clone();
    let file = dir.join("pair.rrd");
    common::assert_success(&common::joint::alignsim(
        &["view", s.data.to_str().unwrap(), "--episode", &human],
        &[("--run", &run), ("--out", &file)],
    ));
    let found = check(&python, &file);
    for (prefix, name) in [("robot", &robot), ("human", &human)] {
        let episode = dataset.open_episode(name).unwrap();
        let labelled = episode.labels.iter().filter(|(_, l)| l.is_some()).count();
        // Eight probabilities per labelled frame, summing to 1.
        let mut sums = vec![0.0; labelled];
        for phase in alignsim::Phase::ALL {
            let series = found["scalars"][format!("{prefix}/probability/{}", phase.name())]
                .as_array()
                .unwrap_or_else(|| panic!("{prefix}: no {} probabilities", phase.name()));
            assert_eq!(series.len(), labelled, "{prefix}");
            for (k, row) in series.iter().enumerate() {
                sums[k] += row[1].as_f64().unwrap();
            }
        }
        assert!(
            sums.iter().all(|s| (s - 1.0).abs() < 1e-4),
            "{prefix}: {sums:?}"
        );
        assert!(
            found["states"][format!("{prefix}/predicted_phase")]
                .as_array()
                .is_some()
        );
    }
    // The alignment trace: monotone on both sides, every step's agreement in [0, 1].
    let h = found["scalars"]["alignment/human_frame"]
        .as_array()
        .unwrap();
    let r = found["scalars"]["alignment/robot_frame"]
        .as_array()
        .unwrap();
    let a = found["scalars"]["alignment/expected_agreement"]
        .as_array()
        .unwrap();
    assert!(!h.is_empty() && h.len() == r.len() && r.len() == a.len());
    for w in h.windows(2).chain(r.windows(2)) {
        assert!(w[1][1].as_f64().unwrap() >= w[0][1].as_f64().unwrap());
    }
    assert!(
        a.iter()
            .all(|x| (0.0..=1.0).contains(&x[1].as_f64().unwrap()))
    );
    std::fs::remove_dir_all(&dir).ok();
}
