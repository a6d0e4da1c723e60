//! Issue 10: the RH20T reader on a tree the tests make (NumPy-written .npy, JPEG/PNG frames,
//! OpenH264-encoded videos, dirty labels, broken variants): discovery, pairs, calibration,
//! timestamp joins, label coverage, every problem reported and none fatal; `rh20t extract`;
//! `rh20t inspect --json`.

use crate::common;

use std::path::Path;

use alignsim::formats::episode::{Decode, FrameSource};
use alignsim::formats::rh20t::{Dataset, ReadOptions};
use alignsim::vocab::phase::Phase;
use common::rh20t::*;
use common::{alignsim, assert_success, numpy_python, other_numpy_python, temp_dir};

/// Mean absolute difference of two byte images, in levels.
fn mean_abs_error(got: &[u8], want: &[u8]) -> f64 {
    got.iter()
        .zip(want)
        .map(|(a, b)| f64::from(a.abs_diff(*b)))
        .sum::<f64>()
        / want.len() as f64
}

fn has_problem(dataset: &Dataset, path_part: &str, reason_part: &str) -> bool {
    dataset
        .problems
        .iter()
        .any(|p| p.path.contains(path_part) && p.reason.contains(reason_part))
}

fn check_dataset(root: &Path, labels: &Path) {
    let options = ReadOptions {
        labels: Some(labels.to_path_buf()),
        camera: Some(CAM_A.into()),
        ..ReadOptions::default()
    };
    let dataset = Dataset::open(root, &options).unwrap();
    let problems: Vec<String> = dataset
        .problems
        .iter()
        .map(|p| format!("{}: {}", p.path, p.reason))
        .collect();
    let names: Vec<&str> = dataset
        .scenes
        .iter()
        .map(|s| s.entry.folder.as_str())
        .collect();
    assert_eq!(names, [ROBOT, HUMAN, FAILED, BROKEN], "{problems:#?}");
    assert_eq!(dataset.pairs(), [(0, 1)]);

    // Every broken variant is a reported problem, none fatal.
    for (path, reason) in [
        (FAILED, "calib folder missing: "),
        (FAILED, "rating 1 (failed): excluded"),
        (&format!("{BROKEN}/metadata.json"), "missing"),
        (&format!("{BROKEN}/transformed/tcp.npy"), "truncated"),
        (&format!("{BROKEN}/transformed/gripper.npy"), "os.system"),
        (
            ROBOT,
            "1 of 8 colour frames have no depth frame within 50 ms",
        ),
        (ROBOT, "104122061850: 1 of 8 rows hold NaN (dropped)"),
        (
            ROBOT,
            "1 of 8 colour frames have no TCP sample within 50 ms",
        ),
        ("labels", "blank"),
    ] {
        assert!(
            has_problem(&dataset, path, reason),
            "no problem ({path}, {reason}) in {problems:#?}"
        );
    }
    assert!(dataset.scenes[2].excluded.is_some());
    assert_eq!(dataset.scenes[0].rating, Some(7));

    // Calibration: 3x4 intrinsics scaled by 64 / 1280, extrinsics element [0].
    let robot = &dataset.scenes[0].episode;
    let a = &robot.cameras[0];
    assert_eq!((a.serial.as_str(), a.width, a.height), (CAM_A, W, H));
    let k = a.intrinsics.unwrap();
    let s = f64::from(W) / 1280.0;
    for (got, want) in [
        (k.fx, 912.0 * s),
        (k.fy, 910.0 * s),
        (k.cx, 640.0 * s),
        (k.cy, 360.0 * s),
    ] {
        assert!((got - want).abs() < 1e-9, "{got} vs {want}");
    }
    let e = a.world_to_camera.unwrap();
    assert!((e.translation.vector - nalgebra::Vector3::new(0.1, 0.2, 1.5)).norm() < 1e-12);
    assert_eq!(a.tolerance_ms, 50);

    // Joins: depth 2 ms late, TCP 4 ms late from shuffled rows, gripper from camera B only.
    for (k, label) in ROBOT_LABELS.iter().enumerate() {
        let frame = robot.decode(0, k, Decode::ColorOnly).unwrap();
        assert_eq!(frame.timestamp_ms, color_ts(k));
        assert_eq!(
            frame.gripper_width_m,
            Some(width_mm_of(k) / 1000.0),
            "frame {k}"
        );
        if k == NAN_TCP_FRAME {
            assert_eq!(frame.tcp, None);
        } else {
            assert_eq!(frame.tcp, Some(tcp_of(k)), "frame {k}");
        }
        assert_eq!(a.has_depth(k), k != NO_DEPTH_FRAME);
        let expected = label.map(|id| Phase::parse_label(id).unwrap().unwrap());
        assert_eq!(frame.label, expected, "frame {k}");
    }
    let full = robot.decode(0, 1, Decode::Both).unwrap();
    let want: Vec<f32> = depth_units(1, 1)
        .iter()
        .map(|&u| f32::from(u) / 1000.0)
        .collect();
    assert_eq!(full.depth_m, want);
    let err = robot
        .decode(0, NO_DEPTH_FRAME, Decode::Both)
        .unwrap_err()
        .to_string();
    assert!(err.contains("depth") && err.contains("50 ms"), "{err}");
    // The L515 camera stores quarter-millimetres.
    let b = robot.decode(1, 2, Decode::DepthOnly).unwrap();
    let want: Vec<f32> = depth_units(2, 1)
        .iter()
        .map(|&u| (f64::from(u) / 1000.0) as f32)
        .collect();
    assert!(
        b.depth_m
            .iter()
            .zip(&want)
            .all(|(x, y)| (x - y).abs() < 1e-6)
    );

    // The raw-release human scene: frames counted from timestamps.npy and the video index.
    let human = &dataset.scenes[1].episode;
    let stream = &human.cameras[0];
    assert!(matches!(stream.source, FrameSource::Video { .. }));
    assert_eq!(
        (
            stream.color.len(),
            stream.depth.len(),
            stream.width,
            stream.height
        ),
        (FRAMES, FRAMES, W, H)
    );
    // Raw videos decode frame by frame (the training index still asks for `rh20t extract`).
    for k in [3, 0, FRAMES - 1] {
        let frame = human.decode(0, k, Decode::ColorOnly).unwrap();
        assert_eq!((frame.width, frame.height), (W, H));
        let mean_error = mean_abs_error(&frame.color_rgb, &picture(k, 0x22));
        assert!(
            mean_error < 8.0,
            "frame {k}: mean colour error {mean_error}"
        );
    }

    // Inspection numbers.
    let summary = dataset.inspection();
    assert_eq!((summary.scenes, summary.pairs, summary.excluded), (4, 1, 1));
    assert_eq!(summary.cameras, [CAM_A, CAM_B]);
    assert_eq!(summary.frames, FRAMES * 3 + 3 + 2);
    assert_eq!(summary.labelled_frames, 7 + FRAMES);
    let count = |p: &str| summary.phase_frames[p];
    assert_eq!(
        [
            count("reaching"),
            count("grasping"),
            count("lifting"),
            count("holding"),
            count("transporting"),
            count("placing"),
            count("releasing"),
            count("nothing")
        ],
        [2 + 4, 1 + 4, 1, 1, 1, 1, 0, 0]
    );
}

#[test]
fn a_numpy_written_tree_reads_with_every_problem_reported() {
    let Some(py) = numpy_python() else { return };
    let dir = temp_dir("rh20t-tree");
    let (root, labels) = build(&dir, &py);
    check_dataset(&root, &labels);
    // Also a single configuration folder and a single scene folder as the root.
    let cfg = root.join("RH20T_cfg2");
    let dataset = Dataset::open(&cfg, &ReadOptions::default()).unwrap();
    assert_eq!(dataset.scenes.len(), 4);
    let dataset = Dataset::open(&cfg.join(ROBOT), &ReadOptions::default()).unwrap();
    assert_eq!(dataset.scenes.len(), 1);
    assert!(dataset.scenes[0].episode.cameras[0].intrinsics.is_some());
    let err = Dataset::open(&cfg.join("calib"), &ReadOptions::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("no RH20T scene folders"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_other_numpy_major_writes_what_we_read_too() {
    let Some(py) = numpy_python() else { return };
    let Some(other) = other_numpy_python(&py) else {
        return;
    };
    let dir = temp_dir("rh20t-tree-other-numpy");
    let (root, labels) = build(&dir, &other);
    check_dataset(&root, &labels);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn extract_decodes_the_videos_and_inspect_prints_json() {
    let Some(py) = numpy_python() else { return };
    let dir = temp_dir("rh20t-extract");
    let (root, labels) = build(&dir, &py);
    let out = dir.join("extracted");
    let summary =
        alignsim::formats::rh20t::extract::extract(&root, None, &out, &mut |_, _, _| {}).unwrap();
    assert_eq!(
        (summary.scenes, summary.color_frames, summary.depth_frames),
        (4, FRAMES, FRAMES)
    );
    assert!(
        out.join("RH20T_cfg2/calib")
            .join(CALIB)
            .join("intrinsics.npy")
            .exists()
    );
    let dataset = Dataset::open(
        &out,
        &ReadOptions {
            labels: Some(labels.clone()),
            ..Default::default()
        },
    )
    .unwrap();
    let human = &dataset.scenes[1].episode;
    assert_eq!(human.cameras[0].source, FrameSource::Extracted);
    assert!(!human.dir.join(format!("cam_{CAM_A}/color.mp4")).exists());
    let (mut color_err, mut depth_err) = (Vec::new(), Vec::new());
    for k in 0..FRAMES {
        let frame = human.decode(0, k, Decode::Both).unwrap();
        assert_eq!(frame.timestamp_ms, human_ts(k));
        color_err.push(mean_abs_error(&frame.color_rgb, &picture(k, 0x22)));
        let want = depth_units(k, 1);
        depth_err.extend(
            frame
                .depth_m
                .iter()
                .zip(&want)
                .map(|(d, u)| ((f64::from(*d) * 1000.0).round() - f64::from(*u)).abs()),
        );
    }
    depth_err.sort_by(f64::total_cmp);
    let median = depth_err[depth_err.len() / 2];
    let close = depth_err.iter().filter(|e| **e <= 8.0).count() as f64 / depth_err.len() as f64;
    println!(
        "colour mean abs error per frame {color_err:?}; depth median {median} mm, \
         {:.1} % within 8 mm",
        100.0 * close
    );
    assert!(color_err.iter().all(|&e| e < 8.0), "{color_err:?}");
    // Lossy two-plane depth: the low byte is off by a few levels, the high byte by at most one
    // at its own edges (an error near 256 mm); anything else means the planes are misread.
    assert!(
        median <= 1.0 && close >= 0.9,
        "median {median}, {close} within 8 mm"
    );
    for e in &depth_err {
        let off_plane = (e - 256.0 * (e / 256.0).round()).abs();
        assert!(
            off_plane <= 16.0,
            "a depth error of {e} mm is no plane error"
        );
    }
    assert_eq!(dataset.inspection().labelled_frames, 7 + FRAMES);
    // A rerun skips what is there.
    let again =
        alignsim::formats::rh20t::extract::extract(&root, None, &out, &mut |_, _, _| {}).unwrap();
    assert_eq!((again.scenes, again.skipped), (0, 4));

    let output = alignsim()
        .args(["rh20t", "inspect"])
        .arg(&root)
        .arg("--labels")
        .arg(&labels)
        .arg("--json")
        .output()
        .unwrap();
    assert_success(&output);
    let json: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(json["scenes"], 4);
    assert_eq!(json["pairs"], 1);
    assert_eq!(json["cameras"], serde_json::json!([CAM_A, CAM_B]));
    assert_eq!(json["frames"], FRAMES * 3 + 5);
    assert_eq!(json["labelled_frames"], 7 + FRAMES);
    assert_eq!(json["phase_frames"]["reaching"], 6);
    let problems = json["problems"].as_array().unwrap();
    assert!(
        problems
            .iter()
            .all(|p| p["path"].is_string() && p["reason"].is_string())
    );
    assert!(problems.iter().any(|p| {
        p["reason"]
            .as_str()
            .unwrap()
            .contains("calib folder missing")
    }));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn truncated_and_mutated_videos_are_errors_not_panics_or_hangs() {
    let dir = temp_dir("rh20t-mp4-mutations");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("color.mp4");
    let mut writer = alignsim::formats::video::Mp4H264Writer::create(&path, W, H, 10).unwrap();
    for k in 0..FRAMES {
        writer.push_rgb(&picture(k, 1)).unwrap();
    }
    writer.finish().unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let bad = dir.join("bad.mp4");
    // A box size pointing past its parent once sent the mp4 crate into an endless loop.
    let mut state = 1u64;
    let (mut errors, mut decoded) = (0, 0);
    for case in 0..300usize {
        let mut b = bytes.clone();
        if case % 2 == 0 {
            b.truncate((case * 37) % bytes.len());
        } else {
            for _ in 0..4 {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let i = (state >> 33) as usize % b.len();
                b[i] ^= (state >> 20) as u8 | 1;
            }
        }
        std::fs::write(&bad, &b).unwrap();
        let outcome = std::panic::catch_unwind(|| {
            let probe = alignsim::formats::video::probe(&bad);
            let decode = alignsim::formats::video::decode_each(&bad, true, |_, _| Ok(()));
            (probe.is_ok(), decode)
        });
        let (_, decode) = outcome.unwrap_or_else(|_| panic!("case {case} panicked"));
        match decode {
            Ok(_) => decoded += 1,
            Err(e) => {
                errors += 1;
                assert!(e.to_string().contains("bad.mp4"), "{e}");
            }
        }
    }
    println!("{errors} errors, {decoded} decoded (mutations inside frame data decode lossily)");
    assert!(errors > 100);
    // The unmutated file decodes every frame.
    assert_eq!(
        alignsim::formats::video::decode_each(&path, false, |_, _| Ok(())).unwrap(),
        FRAMES
    );
    std::fs::remove_dir_all(&dir).ok();
}
