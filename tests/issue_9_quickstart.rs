//! Issue 9: `alignsim quickstart` end to end on the tiny scene: paired data, the robot frames
//! run, joint and independent runs on one split, the held-out evaluation, the report and
//! `summary.json`; a second run reuses everything. Without pretrained weights it trains a small
//! CNN first, says so, and the joint run freezes that trained backbone.

#![cfg(feature = "render")]

use crate::common;

use std::path::Path;

use alignsim::formats::episode::manifest::sha256_hex;

/// A small budget: 10 pairs of the tiny scene, a few hundred robot draws.
fn quickstart(out: &Path, cache: Option<&Path>) -> std::process::Output {
    let mut cmd = common::alignsim();
    cmd.args([
        "quickstart",
        "--scene",
        "scenes/tiny.toml",
        "--episodes",
        "10",
        "--robot-samples",
        "300",
        "--robot-epochs",
        "2",
        "--joint-epochs",
        "6",
        "--out",
    ])
    .arg(out);
    if let Some(dir) = cache {
        cmd.env("ALIGNSIM_CACHE", dir);
    }
    cmd.output().unwrap()
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(
        &std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())),
    )
    .unwrap()
}

/// The MobileNetV2 checkpoint `tools/setup.sh` fetches, or a skip (a failure under CI=true).
fn have_mobilenet() -> bool {
    let path = alignsim::infer::default_mobilenet_weights().unwrap();
    if path.exists() {
        return true;
    }
    let reason = format!(
        "{} is missing: run `python3 tools/fetch_mobilenet_v2.py` (tools/setup.sh does)",
        path.display()
    );
    common::skip("have_mobilenet", &reason);
    false
}

/// What both variants must hold: summary, evaluation and report agree; both runs share the
/// split and the frames run.
fn check_outputs(out: &Path, stdout: &str) -> serde_json::Value {
    let summary = json(&out.join("summary.json"));
    assert!(summary["test_pairs"].as_u64().unwrap() >= 1, "{summary}");
    assert_eq!(summary["joint"]["lambda"], 1.0);
    assert_eq!(summary["independent"]["lambda"], 0.0);
    for variant in ["joint", "independent"] {
        let h = &summary[variant];
        let run = out.join(variant);
        let eval = json(&run.join("eval_test.json"));
        // The same file `alignsim eval` writes.
        assert_eq!(eval["split"], "test", "{variant}");
        assert_eq!(Path::new(eval["run"].as_str().unwrap()), run, "{variant}");
        assert_eq!(h["alignment_score"], eval["alignment_score"], "{variant}");
        assert_eq!(
            h["human_frame_accuracy"], eval["human"]["frame_accuracy"],
            "{variant}"
        );
        for key in [
            "alignment_score",
            "alignment_soft",
            "agreement",
            "human_frame_accuracy",
            "robot_frame_accuracy",
        ] {
            let v = h[key].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&v), "{variant}.{key} = {v}");
        }
        let rc = json(&run.join("config.json"));
        assert_eq!(rc["branch"], "joint");
        assert_eq!(rc["joint"]["config"]["alignment"], "progress");
        assert_eq!(
            Path::new(
                rc["joint"]["config"]["robot"]["frames_run"]
                    .as_str()
                    .unwrap()
            ),
            out.join("robot_frames")
        );
        assert_eq!(
            std::fs::read(run.join("split.json")).unwrap(),
            std::fs::read(out.join("joint/split.json")).unwrap(),
            "one split for both variants"
        );
        let (text, linked) = common::assert_report(&run);
        assert!(
            linked
                .iter()
                .any(|p| p.ends_with("plots/alignment_test_1.png")),
            "{linked:?}"
        );
        assert!(text.contains(&format!(
            "| alignment score S | {:.3} |",
            h["alignment_score"].as_f64().unwrap()
        )));
    }
    // The joint objective falls over its epochs.
    let curve = common::curve(&out.join("joint"));
    let loss = |e: &serde_json::Value| e["train_loss"].as_f64().unwrap();
    assert!(
        loss(curve.last().unwrap()) < loss(&curve[0]),
        "{:?}",
        curve.iter().map(loss).collect::<Vec<_>>()
    );
    let manifest = json(&out.join("data/manifest.json"));
    assert_eq!(manifest["episodes"].as_array().unwrap().len(), 10);
    assert!(stdout.contains("quickstart done"), "{stdout}");
    assert!(
        stdout.contains(&format!(
            "report: {}",
            out.join("joint/report.md").display()
        )),
        "{stdout}"
    );
    summary
}

#[test]
fn quickstart_runs_end_to_end_on_the_tiny_scene_and_reuses_its_work() {
    if !have_mobilenet() {
        return;
    }
    let dir = common::temp_dir("quickstart");
    let out = dir.join("qs");
    let output = quickstart(&out, None);
    common::assert_success(&output);
    let stdout = String::from_utf8_lossy(&output.stdout).to_string();
    let summary = check_outputs(&out.canonicalize().unwrap(), &stdout);
    assert!(
        summary["human_backbone"]
            .as_str()
            .unwrap()
            .starts_with("mobilenet_v2"),
        "{summary}"
    );
    assert!(
        !out.join("human").exists(),
        "no small CNN with pretrained weights"
    );

    // A second run generates nothing, trains no further epoch and reports the same numbers.
    let metrics = |run: &str| std::fs::read(out.join(run).join("metrics.jsonl")).unwrap();
    let before = [
        metrics("robot_frames"),
        metrics("joint"),
        metrics("independent"),
    ];
    let again = quickstart(&out, None);
    common::assert_success(&again);
    let stderr = String::from_utf8_lossy(&again.stderr);
    assert!(
        stderr.contains("0 camera frames written this time"),
        "{stderr}"
    );
    assert_eq!(
        before,
        [
            metrics("robot_frames"),
            metrics("joint"),
            metrics("independent")
        ]
    );
    let second = json(&out.join("summary.json"));
    assert_eq!(second["joint"], summary["joint"]);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn quickstart_without_pretrained_weights_trains_a_small_cnn_and_the_joint_run_freezes_it() {
    let dir = common::temp_dir("quickstart-no-weights");
    let out = dir.join("qs");
    let empty_cache = dir.join("empty-cache");
    std::fs::create_dir_all(&empty_cache).unwrap();
    let output = quickstart(&out, Some(&empty_cache));
    common::assert_success(&output);
    let stdout = String::from_utf8_lossy(&output.stdout).to_string();
    let out = out.canonicalize().unwrap();
    let summary = check_outputs(&out, &stdout);
    assert!(
        stdout.contains("human backbone: small_cnn trained end to end"),
        "{stdout}"
    );
    assert!(
        summary["human_backbone"]
            .as_str()
            .unwrap()
            .contains("no pretrained weights found"),
        "{summary}"
    );
    // The joint run's human branch is the human run's trained CNN, identified by its model.
    let human_model = std::fs::read(out.join("human/model.safetensors")).unwrap();
    let rc = json(&out.join("joint/config.json"));
    assert_eq!(
        Path::new(rc["joint"]["config"]["init_human"].as_str().unwrap()),
        out.join("human")
    );
    assert_eq!(
        rc["joint"]["config"]["human"]["backbone"]["kind"],
        "small_cnn"
    );
    // Its BatchNorm statistics are those of its final weights (PreciseBN), not a lagging
    // running average: the frozen CNN normalises as it was trained to.
    assert_eq!(
        json(&out.join("human/config.json"))["human"]["backbone"]["precise_bn"],
        true
    );
    assert_eq!(
        rc["joint"]["human_backbone_sha256"],
        sha256_hex(&human_model)
    );
    // A later evaluation loads that trained backbone again (not a fresh random one): the same
    // numbers as the quickstart's.
    let mut cmd = common::alignsim();
    let eval = cmd
        .args(["eval", "--json", "--run"])
        .arg(out.join("joint"))
        .env("ALIGNSIM_CACHE", &empty_cache)
        .output()
        .unwrap();
    common::assert_success(&eval);
    let report: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
    assert_eq!(
        report["alignment_score"],
        summary["joint"]["alignment_score"]
    );
    assert_eq!(
        report["human"]["frame_accuracy"],
        summary["joint"]["human_frame_accuracy"]
    );
    std::fs::remove_dir_all(&dir).ok();
}
