//! Issue 10: the proprioception labeller against the full-state labels on simulated robot
//! demonstrations with RH20T-like noise, and `label --proprio` on an RH20T tree, read back as
//! labels.

use crate::common;

use std::path::PathBuf;

use alignsim::formats::rh20t::{Dataset, ReadOptions};
use alignsim::label::proprio::{ProprioNoise, ProprioParams};
use alignsim::vocab::phase::Phase;

#[test]
fn noisy_10hz_proprioception_agrees_with_the_full_state_labels() {
    let scene = common::load("pick_place");
    let noises = [0.0, 0.003].map(ProprioNoise::rh20t);
    let report =
        alignsim::demo::proprio_agreement(&scene, 12, 1, &noises, &ProprioParams::default());
    for r in &report {
        println!(
            "{} mm: {:.3} per phase {:?}",
            r.noise.position_sd_m * 1000.0,
            r.agreement,
            r.phase_agreement
        );
        // Every phase of a pick-and-place occurs and is mostly found.
        for (phase, a) in Phase::ALL.iter().zip(&r.phase_agreement) {
            let a = a.unwrap_or_else(|| panic!("no {phase:?} samples"));
            assert!(a > 0.6, "{phase:?}: {a}");
        }
        // The confusion matrix holds the same counts: rows sum to each phase's samples, the
        // diagonal over them is the phase's agreement, the whole diagonal the overall one.
        let diagonal: usize = (0..Phase::COUNT).map(|i| r.confusion[i][i]).sum();
        assert_eq!(diagonal as f64 / r.samples as f64, r.agreement);
        for (i, row) in r.confusion.iter().enumerate() {
            assert_eq!(row.iter().sum::<usize>(), r.phase_samples[i]);
            assert_eq!(
                Some(row[i] as f64 / r.phase_samples[i] as f64),
                r.phase_agreement[i]
            );
        }
    }
    // 0.958 and 0.929 here, with motion starts and ends and the closing onset placed by the
    // labeller's rest-then-departure fit (0.932 and 0.914 before it). Grasping, the scarce
    // phase, is 0.973 and 0.957 (0.880 and 0.853 with the onset at the band crossing).
    assert!(report[0].agreement >= 0.95, "{}", report[0].agreement);
    assert!(report[1].agreement >= 0.92, "{}", report[1].agreement);
    let grasping = Phase::Grasping.index();
    for r in &report {
        let a = r.phase_agreement[grasping].unwrap();
        assert!(a >= 0.9, "grasping {a}");
    }
    // Seeded: the same figures again.
    let again =
        alignsim::demo::proprio_agreement(&scene, 12, 1, &noises, &ProprioParams::default());
    assert_eq!(report, again);
}

#[test]
fn label_proprio_writes_csvs_the_reader_takes_as_labels() {
    let Some(py) = common::numpy_python() else {
        return;
    };
    let dir = common::temp_dir("rh20t-proprio");
    let (root, _) = common::rh20t::build(&dir, &py);
    let out = dir.join("proprio_labels");
    let output = common::alignsim()
        .args(["label", "--proprio"])
        .arg(&root)
        .arg("--out")
        .arg(&out)
        .args(["--camera", common::rh20t::CAM_A, "--json"])
        .output()
        .unwrap();
    common::assert_success(&output);
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    // The robot scene: 8 frames, frame 7's TCP is NaN; the failed one is excluded; the broken
    // one has no usable TCP or gripper and is reported.
    assert_eq!(report["scenes"], 1);
    assert_eq!(report["labelled_frames"], 7);
    assert_eq!(report["unlabelled_frames"], 1);
    let file: PathBuf = out.join(format!("{}_Labelled_Robot_0004.csv", common::rh20t::CAM_A));
    assert_eq!(report["files"][0], file.display().to_string());
    let text = std::fs::read_to_string(&file).unwrap();
    assert_eq!(text.lines().count(), 8);
    let options = ReadOptions {
        labels: Some(out.clone()),
        camera: Some(common::rh20t::CAM_A.into()),
        ..ReadOptions::default()
    };
    let dataset = Dataset::open(&root, &options).unwrap();
    assert_eq!(dataset.scenes[0].labelled_frames, 7);
    // A path that is neither a scene nor a folder is named.
    let output = common::alignsim()
        .args(["label", "--proprio", "/nonexistent/x"])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&output.stderr).contains("/nonexistent/x"));
    std::fs::remove_dir_all(&dir).ok();
}
