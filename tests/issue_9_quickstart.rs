//! Issue 9 (issue 39: the best recipe, the independent baseline as two single-branch runs):
//! `alignsim quickstart` end to end on the tiny scene: paired data, the robot frames run, the
//! human and robot sequence runs assembled as the independent baseline, the joint run
//! fine-tuned from them on one split, the held-out evaluation beside the prior baseline, the
//! report and `summary.json`; a second run reuses everything. Without pretrained weights it
//! trains a small CNN first, says so, and the joint run freezes that trained backbone.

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

/// A `--json` evaluation of `run` on its test split.
fn eval_json(run: &Path, cache: Option<&Path>) -> serde_json::Value {
    let mut cmd = common::alignsim();
    cmd.args(["eval", "--json", "--run"]).arg(run);
    if let Some(dir) = cache {
        cmd.env("ALIGNSIM_CACHE", dir);
    }
    let output = cmd.output().unwrap();
    common::assert_success(&output);
    serde_json::from_slice(&output.stdout).unwrap()
}

/// What both variants must hold: summary, evaluation and report agree; both runs share the
/// split and the frames run; the independent run is the two single-branch runs exactly, the
/// joint run fine-tuned from them.
fn check_outputs(
    out: &Path,
    stdout: &str,
    human_run: &Path,
    cache: Option<&Path>,
) -> serde_json::Value {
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
        assert_eq!(summary["test_human_frames"], eval["human"]["frames"]);
        assert_eq!(summary["test_robot_frames"], eval["robot"]["frames"]);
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
        // Both variants start from the same two single-branch runs.
        assert_eq!(
            Path::new(rc["joint"]["config"]["init_human"].as_str().unwrap()),
            human_run
        );
        assert_eq!(
            Path::new(rc["joint"]["config"]["init_robot"].as_str().unwrap()),
            out.join("robot_sequence")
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
    // The prior baseline: each head predicting its class frequencies scores the majority
    // share, below both trained variants on the robot branch.
    let prior = &summary["prior"];
    let eval = json(&out.join("joint/eval_test.json"));
    assert_eq!(
        prior["robot_frame_accuracy"],
        eval["baselines"]["prior"]["robot_frame_accuracy"]
    );
    assert!(prior.get("run").is_none(), "{prior}");
    // The independent baseline is the two single-branch runs as they were selected: no joint
    // epoch, and each branch scores on the test pairs exactly what its own run scores alone.
    let independent = out.join("independent");
    assert!(
        std::fs::read_to_string(independent.join("metrics.jsonl"))
            .unwrap()
            .trim()
            .is_empty()
    );
    let state = json(&independent.join("checkpoint/state.json"));
    assert!(
        state["stop_reason"].as_str().unwrap().contains("assembled"),
        "{state}"
    );
    let human_alone = eval_json(human_run, cache);
    let robot_alone = eval_json(&out.join("robot_sequence"), cache);
    let i = &summary["independent"];
    assert_eq!(
        i["human_frame_accuracy"], human_alone["frame_accuracy"],
        "{human_alone}"
    );
    assert_eq!(
        i["robot_frame_accuracy"], robot_alone["frame_accuracy"],
        "{robot_alone}"
    );
    // The results page: its provenance (when, which commit, the machine, the command, the
    // data's manifest, the split) and the table of summary.json.
    let page = std::fs::read_to_string(out.join("quickstart.md")).unwrap();
    let provenance: Vec<String> = serde_json::from_value(summary["provenance"].clone()).unwrap();
    for start in [
        "date: ",
        "commit: ",
        "machine: ",
        "command: ",
        "data (train, val and test): ",
        "split: by episode pair",
    ] {
        let line = provenance
            .iter()
            .find(|l| l.starts_with(start))
            .unwrap_or_else(|| panic!("no {start:?} line: {provenance:?}"));
        assert!(page.contains(&format!("- {line}\n")), "{page}");
    }
    assert!(
        provenance
            .iter()
            .any(|l| l.starts_with("command: ") && l.contains("quickstart")),
        "{provenance:?}"
    );
    let manifest_sha = alignsim::formats::episode::manifest::sha256_hex(
        &std::fs::read(out.join("data/manifest.json")).unwrap(),
    );
    assert!(
        provenance.iter().any(|l| l.contains(&manifest_sha[..12])),
        "{provenance:?}"
    );
    let j = &summary["joint"];
    let f = |v: &serde_json::Value| format!("{:.3}", v.as_f64().unwrap());
    assert!(
        page.contains(&format!(
            "| joint | {} | {} | {} / {} |",
            f(&j["alignment_score"]),
            f(&j["agreement"]),
            f(&j["human_frame_accuracy"]),
            f(&j["human_macro_accuracy"])
        )),
        "{page}"
    );
    assert!(page.contains("| prior | "), "{page}");
    assert!(stdout.contains("results page: "), "{stdout}");
    // The joint run trained: at least one epoch from the independent heads.
    assert!(!common::curve(&out.join("joint")).is_empty());
    let manifest = json(&out.join("data/manifest.json"));
    assert_eq!(manifest["episodes"].as_array().unwrap().len(), 10);
    assert!(stdout.contains("quickstart done"), "{stdout}");
    assert!(stdout.contains("prior (class frequencies):"), "{stdout}");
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
    let out = out.canonicalize().unwrap();
    let summary = check_outputs(&out, &stdout, &out.join("human"), None);
    assert!(
        summary["human_backbone"]
            .as_str()
            .unwrap()
            .starts_with("mobilenet_v2"),
        "{summary}"
    );
    // The best human recipe: pretrained appearance and motion features of both fixed
    // cameras, standardised, with frame-to-frame changes.
    let human = json(&out.join("human/config.json"));
    let backbone = &human["human"]["backbone"];
    assert_eq!(backbone["kind"], "mobilenet_v2", "{human}");
    assert_eq!(backbone["motion_grid"], serde_json::json!([16, 9]));
    assert_eq!(
        backbone["extra_cameras"],
        serde_json::json!(["036422060215"])
    );
    assert_eq!(human["human"]["head"]["standardize"], true);

    // A second run generates nothing, trains no further epoch and reports the same numbers.
    let metrics = |run: &str| std::fs::read(out.join(run).join("metrics.jsonl")).unwrap();
    let runs = ["robot_frames", "human", "robot_sequence", "joint"];
    let before = runs.map(metrics);
    let again = quickstart(&out, None);
    common::assert_success(&again);
    let stderr = String::from_utf8_lossy(&again.stderr);
    assert!(
        stderr.contains("0 camera frames written this time"),
        "{stderr}"
    );
    assert_eq!(before, runs.map(metrics));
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
    let summary = check_outputs(&out, &stdout, &out.join("human"), Some(&empty_cache));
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
