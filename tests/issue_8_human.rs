//! Issue 8: `alignsim train human` end to end on a fabricated dataset: the paper's class
//! weights, the run layout and split rule of the robot branch, resume to the same curve, the
//! feature cache, eval JSON, and clear errors when no weights are given.

mod common;

use std::path::Path;

use alignsim::model::params::save_tensors;
use alignsim::model::resnet::ResNet18;
use alignsim::train::human::human_class_weights;
use candle_core::Device;
use common::dataset::{self, Spec};

#[test]
fn human_class_weights_are_total_over_eight_counts() {
    let counts = [10, 30, 0, 20, 20, 10, 5, 5];
    let w = human_class_weights(&counts);
    let total = 100.0;
    for (c, (&n, &v)) in counts.iter().zip(&w).enumerate() {
        let expected = if n == 0 {
            0.0
        } else {
            total / (8.0 * n as f64)
        };
        assert!((v - expected).abs() < 1e-12, "class {c}: {v} vs {expected}");
    }
}

const CONFIG: &str = r#"
[backbone]
kind = "resnet18"
image_size = 32

[head]
hidden = 16
dropout = 0.2

[train]
batch_size = 4
optimizer = { lr = 0.003 }
"#;

fn train(
    data: &Path,
    out: &Path,
    config: &Path,
    weights: &Path,
    epochs: usize,
    extra: &[&str],
) -> std::process::Output {
    common::alignsim()
        .args(["train", "human", "--data"])
        .arg(data)
        .arg("--out")
        .arg(out)
        .arg("--config")
        .arg(config)
        .arg("--backbone-weights")
        .arg(weights)
        .args(["--epochs", &epochs.to_string()])
        .args(extra)
        .output()
        .unwrap()
}

#[test]
fn train_human_runs_resumes_caches_and_evaluates() {
    let dir = common::temp_dir("human-run");
    let data = dataset::fabricate(
        &dir.join("data"),
        &Spec {
            episodes: 10,
            frames: 16,
            human: true,
            users: vec![1],
        },
    );
    let config = dir.join("human.toml");
    std::fs::write(&config, CONFIG).unwrap();
    let weights = dir.join("resnet18-random.safetensors");
    save_tensors(
        &ResNet18::new(7, &Device::Cpu).unwrap().params.tensors(),
        &weights,
    )
    .unwrap();
    let cache = dir.join("cache");
    let straight = dir.join("straight");
    common::assert_success(&train(
        &data,
        &straight,
        &config,
        &weights,
        4,
        &["--cache", cache.to_str().unwrap()],
    ));
    let rc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(straight.join("config.json")).unwrap())
            .unwrap();
    assert_eq!(rc["branch"], "human");
    assert!(
        rc.get("robot").is_none(),
        "a human run has no robot section"
    );
    assert_eq!(rc["human"]["backbone"]["kind"], "resnet18");
    assert_eq!(rc["sequence"]["head"]["input"], 512);
    // The paper's weights total / (8 count) over the training frames.
    let counts: Vec<f64> = serde_json::from_value(rc["train_class_counts"].clone()).unwrap();
    let total: f64 = counts.iter().sum();
    let w: Vec<f64> = serde_json::from_value(rc["class_weights"].clone()).unwrap();
    for (n, v) in counts.iter().zip(&w) {
        assert!((v - total / (8.0 * n)).abs() < 1e-9);
    }
    // Content-addressed: identical frames share an entry (the fabricated episodes repeat).
    let entries = walk(&cache.join("features"));
    assert!(entries > 0, "features were cached");
    // The split keeps pairs together: the human test episodes are the twins of the robot ones.
    let split: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(straight.join("split.json")).unwrap())
            .unwrap();
    let test: Vec<String> = serde_json::from_value(split["test"].clone()).unwrap();
    assert!(!test.is_empty());

    // Resumed from epoch 2 (features from the cache, which changes nothing): the same curve.
    let resumed = dir.join("resumed");
    common::assert_success(&train(
        &data,
        &resumed,
        &config,
        &weights,
        2,
        &["--cache", cache.to_str().unwrap()],
    ));
    common::assert_success(&train(&data, &resumed, &config, &weights, 4, &["--resume"]));
    assert_eq!(
        walk(&cache.join("features")),
        entries,
        "every feature came from the cache"
    );
    assert_eq!(common::curve(&resumed), common::curve(&straight));
    assert_eq!(
        std::fs::read(resumed.join("model.safetensors")).unwrap(),
        std::fs::read(straight.join("model.safetensors")).unwrap()
    );

    let output = common::alignsim()
        .args(["eval", "--run"])
        .arg(&straight)
        .args(["--split", "test", "--json"])
        .output()
        .unwrap();
    common::assert_success(&output);
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(
        report["frames"].as_u64(),
        Some(16),
        "one test pair: 16 human frames"
    );
    for key in [
        "frame_accuracy",
        "per_class_accuracy",
        "macro_accuracy",
        "confusion",
        "class_order",
    ] {
        assert!(report.get(key).is_some(), "{key}");
    }
    assert!(straight.join("plots/confusion_test.png").exists());

    // Other weights than the run's: refused.
    let other = dir.join("resnet18-other.safetensors");
    save_tensors(
        &ResNet18::new(8, &Device::Cpu).unwrap().params.tensors(),
        &other,
    )
    .unwrap();
    let output = train(&data, &resumed, &config, &other, 6, &["--resume"]);
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("keeps its backbone"));
    // The run's own weights file changed on disk: refused too.
    std::fs::copy(&other, &weights).unwrap();
    let output = train(&data, &resumed, &config, &weights, 6, &["--resume"]);
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("differ"));

    // resnet18 without weights: an error that says what to do, never random features.
    let output = common::alignsim()
        .args(["train", "human", "--data"])
        .arg(&data)
        .arg("--out")
        .arg(dir.join("no-weights"))
        .args(["--backbone", "resnet18"])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("--backbone-weights"), "{stderr}");
    assert!(!dir.join("no-weights").join("config.json").exists());
    std::fs::remove_dir_all(&dir).ok();
}

fn walk(dir: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .map(|e| {
            let p = e.unwrap().path();
            if p.is_dir() { walk(&p) } else { 1 }
        })
        .sum()
}

#[test]
fn sweep_trains_every_grid_point_tabulates_and_continues() {
    let dir = common::temp_dir("human-sweep");
    let data = dataset::fabricate(
        &dir.join("data"),
        &Spec {
            episodes: 10,
            frames: 16,
            human: true,
            users: vec![1],
        },
    );
    let weights = dir.join("resnet18-random.safetensors");
    save_tensors(
        &ResNet18::new(7, &Device::Cpu).unwrap().params.tensors(),
        &weights,
    )
    .unwrap();
    let file = dir.join("sweep.toml");
    std::fs::write(
        &file,
        format!(
            "data = [{:?}]\ncache = {:?}\n\n[base]\nbackbone = {{ kind = \"resnet18\", weights = {:?}, image_size = 32 }}\n\
             train = {{ epochs = 2, optimizer = {{ lr = 0.003 }} }}\n\n[grid]\nhidden = [8, 16]\nbatch_size = [2, 4]\n",
            data.display().to_string(),
            dir.join("cache").display().to_string(),
            weights.display().to_string()
        ),
    )
    .unwrap();
    let out = dir.join("sweep");
    let run = || {
        common::alignsim()
            .args(["sweep", "--config"])
            .arg(&file)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap()
    };
    let first = run();
    common::assert_success(&first);
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("sweep.json")).unwrap()).unwrap();
    let rows = report["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 4, "2 hidden sizes x 2 batch sizes");
    let points: Vec<(u64, u64)> = rows
        .iter()
        .map(|r| {
            (
                r["hidden"].as_u64().unwrap(),
                r["batch_size"].as_u64().unwrap(),
            )
        })
        .collect();
    assert_eq!(points, vec![(8, 2), (8, 4), (16, 2), (16, 4)]);
    let best = report["best"].as_u64().unwrap() as usize;
    let best_macro = rows[best]["val_macro_accuracy"].as_f64().unwrap();
    assert!(
        rows.iter()
            .all(|r| r["val_macro_accuracy"].as_f64().unwrap() <= best_macro)
    );
    assert_eq!(report["best_run"], rows[best]["run"]);
    for r in rows {
        let name = r["run"].as_str().unwrap();
        assert_eq!(r["epochs"].as_u64(), Some(2));
        assert!(out.join(name).join("model.safetensors").exists());
        let t = r["test_frame_accuracy"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&t));
    }
    let md = std::fs::read_to_string(out.join("sweep.md")).unwrap();
    assert!(md.contains(&format!("**{}**", report["best_run"].as_str().unwrap())));
    assert_eq!(md.lines().filter(|l| l.starts_with("| ")).count(), 1 + 4);
    // Run again: the finished runs are kept as they are and the table is the same.
    let before = common::curve(&out.join("run-001"));
    common::assert_success(&run());
    assert_eq!(common::curve(&out.join("run-001")), before);
    let again: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("sweep.json")).unwrap()).unwrap();
    assert_eq!(again, report);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_partial_config_keeps_the_human_defaults_and_unknown_keys_are_named() {
    let dir = common::temp_dir("human-config");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("h.toml");
    std::fs::write(
        &path,
        "[head]\nbidirectional = true\n[train]\noptimizer = { lr = 0.001 }\n",
    )
    .unwrap();
    let c = alignsim::train::HumanConfig::load(&path).unwrap();
    assert!(c.head.bidirectional);
    assert_eq!(c.head.hidden, 128);
    assert_eq!(c.train.optimizer.lr, 0.001);
    // Left out, so the human branch's values (not the robot branch's 60 / 1e-5 / 30 / 0.5).
    assert_eq!(c.train.batch_size, 16);
    assert_eq!(c.train.optimizer.weight_decay, 1e-3);
    assert_eq!(c.train.early_stopping_patience, 50);
    assert_eq!(c.train.plateau_factor, 1.0);
    assert_eq!(c.train.epochs, 500);
    std::fs::write(&path, "[head]\nhiden = 64\n").unwrap();
    let error = alignsim::train::HumanConfig::load(&path)
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("hiden") && error.contains("h.toml"),
        "{error}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
