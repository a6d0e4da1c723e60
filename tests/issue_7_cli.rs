//! Issue 7: `train robot` and `eval` refuse bad input with errors that name what is wrong, and
//! leave nothing half-made behind.

use crate::common;

use common::dataset::{self, Spec};

fn stderr_of(args: &[&str]) -> String {
    let output = common::alignsim().args(args).output().unwrap();
    assert!(!output.status.success(), "{args:?} succeeded");
    String::from_utf8_lossy(&output.stderr).to_string()
}

#[test]
fn bad_training_input_is_refused_with_a_named_reason() {
    let dir = common::temp_dir("train-cli");
    let data = dataset::fabricate(
        &dir.join("data"),
        &Spec {
            episodes: 4,
            frames: 4,
            human: false,
            users: vec![1],
        },
    );
    let data = data.to_str().unwrap();
    let run = dir.join("run");
    let run = run.to_str().unwrap();
    // A missing data folder.
    let error = stderr_of(&[
        "train",
        "robot",
        "--data",
        "/nonexistent/alignsim",
        "--out",
        run,
    ]);
    assert!(
        error.contains("/nonexistent/alignsim") && error.contains("not a folder"),
        "{error}"
    );
    // An unknown config field names the field and the file.
    let config = dir.join("bad.toml");
    std::fs::write(&config, "[train]\nepoch = 3\n").unwrap();
    let error = stderr_of(&[
        "train",
        "robot",
        "--data",
        data,
        "--out",
        run,
        "--config",
        config.to_str().unwrap(),
    ]);
    assert!(
        error.contains("bad.toml") && error.contains("epoch"),
        "{error}"
    );
    // A value out of range names the field and the expectation.
    std::fs::write(&config, "[model]\nheads = 3\n").unwrap();
    let error = stderr_of(&[
        "train",
        "robot",
        "--data",
        data,
        "--out",
        run,
        "--config",
        config.to_str().unwrap(),
    ]);
    assert!(
        error.contains("model.heads = 3") && error.contains("divisor of model.width = 512"),
        "{error}"
    );
    // CUDA in a build without it.
    if !cfg!(feature = "cuda") {
        let error = stderr_of(&[
            "train", "robot", "--data", data, "--out", run, "--device", "cuda",
        ]);
        assert!(error.contains("--features cuda"), "{error}");
    }
    // Nothing was written for any of the refused runs.
    assert!(!std::path::Path::new(run).exists());
    // eval of a folder that is no run.
    let error = stderr_of(&["eval", "--run", dir.join("data").to_str().unwrap()]);
    assert!(error.contains("config.json"), "{error}");
    std::fs::remove_dir_all(&dir).ok();
}
