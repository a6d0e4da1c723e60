//! Issue 2: the `simulate` command's JSON contract and its errors on bad input.

use crate::common;

use common::alignsim;

#[test]
fn simulate_json_has_the_contract_keys() {
    let output = alignsim()
        .args([
            "simulate",
            "--scene",
            "scenes/tiny.toml",
            "--episodes",
            "2",
            "--seed",
            "4",
            "--embodiment",
            "both",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let report: serde_json::Value =
        serde_json::from_slice(&output.stdout).expect("stdout is one JSON object");
    for key in ["success_rate", "label_agreement", "steps_per_s", "episodes"] {
        assert!(report.get(key).is_some(), "missing {key}: {report}");
    }
    let episodes = report["episodes"].as_array().unwrap();
    assert_eq!(episodes.len(), 4);
    let embodiments: Vec<&str> = episodes
        .iter()
        .map(|e| e["embodiment"].as_str().unwrap())
        .collect();
    assert_eq!(embodiments, ["robot", "human", "robot", "human"]);
    for episode in episodes {
        for key in ["seed", "embodiment", "success", "frames", "phase_frames"] {
            assert!(episode.get(key).is_some(), "missing {key}: {episode}");
        }
        let counted: u64 = episode["phase_frames"]
            .as_object()
            .unwrap()
            .values()
            .map(|v| v.as_u64().unwrap())
            .sum();
        assert_eq!(counted, episode["frames"].as_u64().unwrap());
        assert_eq!(episode["phase_frames"].as_object().unwrap().len(), 8);
    }
    // Same seed of the same episode index: robot and human share it.
    assert_eq!(episodes[0]["seed"], episodes[1]["seed"]);
    assert!(report["steps_per_s"].as_f64().unwrap() > 0.0);
}

#[test]
fn bad_scene_fails_with_the_field_and_no_panic() {
    let dir = std::env::temp_dir().join(format!("alignsim-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/tiny.toml")).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, text.replace("friction = 0.6", "friction = -0.6")).unwrap();
    let output = alignsim()
        .args(["simulate", "--scene"])
        .arg(&bad)
        .output()
        .unwrap();
    assert_eq!(output.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("table.friction") && stderr.contains("bad.toml"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    std::fs::remove_dir_all(&dir).ok();
}
