//! Issue 9: `alignsim train joint` on a fabricated paired dataset: both heads train on
//! CE_human + CE_robot - lambda S_soft, the run records the pairing and alignment, resumes to
//! the same curve, refuses leaking source runs, and `eval` reports both branches and the
//! alignment.

use crate::common;

use std::path::Path;

use candle_core::Device;
use common::dataset::{self, Spec};

use common::joint::{JOINT_CONFIG, Setup, alignsim, setup};

#[test]
fn train_joint_fits_both_branches_aligns_resumes_and_evaluates() {
    let dir = common::temp_dir("joint-run");
    let Setup {
        data,
        frames,
        weights,
        ..
    } = setup(&dir);
    let cache = dir.join("cache");
    let joint = |out: &Path, epochs: &str, extra: &[&str]| {
        let mut args = vec!["train", "joint", "--epochs", epochs];
        args.extend_from_slice(extra);
        alignsim(
            &args,
            &[
                ("--data", &data),
                ("--out", out),
                ("--config", &dir.join("joint.toml")),
                ("--frames-run", &frames),
                ("--backbone-weights", &weights),
                ("--cache", &cache),
            ],
        )
    };
    let straight = dir.join("straight");
    common::assert_success(&joint(&straight, "8", &[]));
    let rc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(straight.join("config.json")).unwrap())
            .unwrap();
    assert_eq!(rc["branch"], "joint");
    let record = &rc["joint"];
    assert_eq!(record["config"]["alignment"], "progress");
    assert_eq!(record["config"]["lambda"], 2.0);
    assert_eq!(record["human_head"]["input"], 512);
    assert_eq!(record["robot_head"]["input"], 32);
    assert_eq!(record["train_pairs"], 7);
    let curve = common::curve(&straight);
    let loss = |e: &serde_json::Value| e["train_loss"].as_f64().unwrap();
    let (first, last) = (loss(&curve[0]), loss(curve.last().unwrap()));
    assert!(
        last < first - 0.5,
        "the joint loss falls: {first} -> {last}"
    );
    let soft = |e: &serde_json::Value| e["val_alignment_soft"].as_f64().unwrap();
    assert!(
        soft(curve.last().unwrap()) > soft(&curve[0]),
        "the val pairs' soft alignment rises"
    );
    // One parameter set holds both heads.
    let model =
        alignsim::model::params::read_tensors(&straight.join("model.safetensors"), &Device::Cpu)
            .unwrap();
    assert!(
        model.contains_key("human.head.4.bias") && model.contains_key("robot.lstm.weight_ih_l0")
    );

    // Resumed after 3 epochs (features from the cache): the same curve and model.
    let resumed = dir.join("resumed");
    common::assert_success(&joint(&resumed, "3", &[]));
    common::assert_success(&joint(&resumed, "8", &["--resume"]));
    assert_eq!(common::curve(&resumed), curve);
    assert_eq!(
        std::fs::read(resumed.join("model.safetensors")).unwrap(),
        std::fs::read(straight.join("model.safetensors")).unwrap()
    );

    let output = alignsim(
        &["eval", "--split", "test", "--json"],
        &[("--run", &straight)],
    );
    common::assert_success(&output);
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    // The run's own test split of data generated without --oversample: nothing to warn of.
    assert_eq!(report["warnings"], serde_json::json!([]), "{report}");
    assert!(
        !String::from_utf8_lossy(&output.stderr).contains("warning:"),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    for key in ["alignment_score", "alignment_soft", "agreement"] {
        let v = report[key]
            .as_f64()
            .unwrap_or_else(|| panic!("{key}: {report}"));
        assert!((0.0..=1.0).contains(&v), "{key} = {v}");
    }
    assert_eq!(report["pairs"], 1);
    // DTW on the predictions, measured against the progress timeline.
    let dtw_error = report["dtw_error"]["mean_robot_frames"].as_f64().unwrap();
    assert!((0.0..16.0).contains(&dtw_error), "{dtw_error}");
    for branch in ["human", "robot"] {
        for key in [
            "frame_accuracy",
            "macro_accuracy",
            "per_class_accuracy",
            "confusion",
        ] {
            assert!(report[branch].get(key).is_some(), "{branch}.{key}");
        }
        assert_eq!(report[branch]["frames"], 16);
    }
    assert!(straight.join("plots/confusion_human_test.png").exists());
    assert_joint_report(&straight, &report);
    // Each branch's figures within episodes: one episode per pair, and a prediction right
    // on its own frame is right within a frame.
    for branch in ["human", "robot"] {
        let segments = &report[format!("{branch}_segments")];
        assert_eq!(segments["episodes"], report["pairs"], "{branch}");
        let near = segments["tolerant_accuracy"].as_f64().unwrap();
        assert!(near >= report[branch]["frame_accuracy"].as_f64().unwrap() && near <= 1.0);
    }

    // DTW alignment trains too (timelines from the branches' own predictions).
    let dtw = dir.join("dtw");
    common::assert_success(&joint(&dtw, "2", &["--alignment", "dtw"]));
    let rc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dtw.join("config.json")).unwrap()).unwrap();
    assert_eq!(rc["joint"]["config"]["alignment"], "dtw");

    // A frames run trained on another split would leak the joint test pair: refused.
    let leaky = dir.join("leaky");
    std::fs::write(
        dir.join("leaky.toml"),
        format!("{JOINT_CONFIG}\n[split]\nseed = 99\n"),
    )
    .unwrap();
    let output = alignsim(
        &["train", "joint", "--epochs", "1"],
        &[
            ("--data", &data),
            ("--out", &leaky),
            ("--config", &dir.join("leaky.toml")),
            ("--frames-run", &frames),
            ("--backbone-weights", &weights),
        ],
    );
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("test episode of this joint split"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn experiment_joint_vs_independent_tabulates_both_variants_over_seeds() {
    let dir = common::temp_dir("joint-vs-independent");
    let s = setup(&dir);
    let out = dir.join("experiment");
    let experiment = || {
        alignsim(
            &[
                "experiment",
                "joint-vs-independent",
                "--seeds",
                "2",
                "--epochs",
                "3",
            ],
            &[
                ("--data", &s.data),
                ("--out", &out),
                ("--config", &s.config),
                ("--frames-run", &s.frames),
                ("--backbone-weights", &s.weights),
            ],
        )
    };
    let output = experiment();
    common::assert_success(&output);
    let table: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("joint_vs_independent.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(table["seeds"], 2);
    assert_eq!(table["runs"].as_array().unwrap().len(), 4);
    for variant in ["independent", "joint"] {
        let agreement = &table["metrics"]["agreement"][variant];
        assert!(agreement["mean"].as_f64().unwrap() >= 0.0, "{variant}");
        assert!(agreement["std"].as_f64().unwrap() >= 0.0, "{variant}");
        assert!(table["metrics"]["robot grasping"][variant]["mean"].is_number());
    }
    assert_runs(&table, &out, &s.frames);
    let md = std::fs::read_to_string(out.join("joint_vs_independent.md")).unwrap();
    assert!(
        md.contains("| alignment_score |") && md.contains("| human reaching |"),
        "{md}"
    );
    // Its provenance: when, the commit, the machine, the exact command, the data and seeds.
    let provenance: Vec<String> = serde_json::from_value(table["provenance"].clone()).unwrap();
    assert_provenance(&provenance, &md, "experiment joint-vs-independent");
    assert!(
        provenance.contains(&format!(
            "data (train and test): `{}`: no manifest.json (real RH20T, imported or hand-made \
             data)",
            s.data.display()
        )),
        "{provenance:?}"
    );
    assert!(
        provenance.iter().any(
            |l| l.starts_with("seeds: 2 (train seeds 0..=1), split seeds 0..=1 (one per seed)")
        ),
        "{provenance:?}"
    );
    assert!(out.join("per_class_accuracy.png").exists());
    // Run again: every run is already finished and is only re-evaluated.
    let again = experiment();
    common::assert_success(&again);
    let again: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("joint_vs_independent.json")).unwrap(),
    )
    .unwrap();
    // The same table; only its provenance's date may differ (a minute may have passed).
    let undated = |t: &serde_json::Value| {
        let mut t = t.clone();
        let lines = t["provenance"].as_array_mut().unwrap();
        lines.retain(|l| !l.as_str().unwrap().starts_with("date: "));
        t
    };
    assert_eq!(undated(&again), undated(&table), "the same table");

    // Cross-scene in the same folder: the trained runs are reused (no further epoch), the
    // train-scene columns are the table above, and the other scene is evaluated whole.
    let other = dataset::fabricate(
        &dir.join("other"),
        &Spec {
            episodes: 3,
            frames: 12,
            human: true,
            users: vec![2],
        },
    );
    let curves_before = common::curve(&out.join("seed-0-joint"));
    let output = alignsim(
        &["experiment", "cross-scene", "--seeds", "2", "--epochs", "3"],
        &[
            ("--train", &s.data),
            ("--test", &other),
            ("--out", &out),
            ("--config", &s.config),
            ("--frames-run", &s.frames),
            ("--backbone-weights", &s.weights),
        ],
    );
    common::assert_success(&output);
    assert_eq!(common::curve(&out.join("seed-0-joint")), curves_before);
    let cross: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("cross_scene.json")).unwrap())
            .unwrap();
    assert_eq!(cross["experiment"], "cross-scene");
    let provenance: Vec<String> = serde_json::from_value(cross["provenance"].clone()).unwrap();
    assert_provenance(
        &provenance,
        &std::fs::read_to_string(out.join("cross_scene.md")).unwrap(),
        "experiment cross-scene",
    );
    assert!(
        provenance
            .iter()
            .any(|l| l.starts_with(&format!("data (other scene): `{}`: ", other.display()))),
        "{provenance:?}"
    );
    let columns: Vec<String> = serde_json::from_value(cross["columns"].clone()).unwrap();
    assert_eq!(
        columns,
        [
            "independent, train scene",
            "joint, train scene",
            "independent, other scene",
            "joint, other scene"
        ]
    );
    for variant in ["independent", "joint"] {
        assert_eq!(
            cross["metrics"]["agreement"][format!("{variant}, train scene")],
            table["metrics"]["agreement"][variant],
            "{variant}"
        );
    }
    let runs = cross["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 8, "2 seeds x 2 variants x 2 evaluation sets");
    for run in runs {
        let expected = if run["column"].as_str().unwrap().ends_with("other scene") {
            3
        } else {
            1
        };
        assert_eq!(run["evaluation"]["pairs"], expected, "{}", run["column"]);
    }
    let md = std::fs::read_to_string(out.join("cross_scene.md")).unwrap();
    assert!(
        md.contains("| metric | independent, train scene | joint, train scene |"),
        "{md}"
    );
    assert!(out.join("cross_scene_per_class.png").exists());

    check_generalise(&dir, &s, &out, &other, &cross, &curves_before);

    check_joint_start_independent(&dir, &s);
    std::fs::remove_dir_all(&dir).ok();
}

/// `--joint-start independent`: the joint variant starts from the independent variant's two
/// single-branch runs of its seed and split, and trains on from there.
fn check_joint_start_independent(dir: &Path, s: &Setup) {
    let fine = dir.join("fine-tuned");
    let output = alignsim(
        &[
            "experiment",
            "joint-vs-independent",
            "--seeds",
            "1",
            "--epochs",
            "3",
            "--joint-start",
            "independent",
        ],
        &[
            ("--data", &s.data),
            ("--out", &fine),
            ("--config", &s.config),
            ("--frames-run", &s.frames),
            ("--backbone-weights", &s.weights),
        ],
    );
    common::assert_success(&output);
    let rc: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fine.join("seed-0-joint/config.json")).unwrap(),
    )
    .unwrap();
    let config = &rc["joint"]["config"];
    assert_eq!(
        Path::new(config["init_human"].as_str().unwrap()),
        fine.join("seed-0-independent-human")
    );
    assert_eq!(
        Path::new(config["init_robot"].as_str().unwrap()),
        fine.join("seed-0-independent-robot")
    );
    assert_eq!(common::curve(&fine.join("seed-0-joint")).len(), 3);
    let md = std::fs::read_to_string(fine.join("joint_vs_independent.md")).unwrap();
    assert!(md.contains("fine-tuned from the independent runs"), "{md}");
}

#[test]
fn an_early_stopped_run_is_done_and_a_run_short_of_its_epochs_is_not() {
    use alignsim::run::{RunState, config::TrainSettings};
    use alignsim::train::epochs::already_done;
    let t = TrainSettings {
        epochs: 60,
        early_stopping_patience: 30,
        ..TrainSettings::default()
    };
    // Stopped early at epoch 57 (best 27): resuming must not train epoch 58.
    let mut state = RunState::fresh(1e-3);
    state.epochs_done = 57;
    state.best_epoch = 27;
    state.finished = true;
    assert!(already_done(&mut state, &t));
    // Finished all epochs: done.
    let mut full = RunState::fresh(1e-3);
    full.epochs_done = 60;
    full.best_epoch = 50;
    full.finished = true;
    assert!(already_done(&mut full, &t));
    // Finished its earlier 60 epochs, now extended to 80 and still improving: continues.
    let longer = TrainSettings {
        epochs: 80,
        ..t.clone()
    };
    assert!(!already_done(&mut full, &longer));
    assert!(!full.finished, "marked unfinished so the loop continues");
}

#[test]
fn experiment_augment_adds_train_only_synthetic_pairs_and_tests_on_the_target() {
    let dir = common::temp_dir("augment");
    let s = setup(&dir);
    let synthetic = dataset::fabricate(
        &dir.join("synthetic"),
        &Spec {
            episodes: 6,
            frames: 16,
            human: true,
            users: vec![3],
        },
    );
    let out = dir.join("augment");
    let output = alignsim(
        &["experiment", "augment", "--seeds", "2", "--epochs", "2"],
        &[
            ("--target", &s.data),
            ("--synthetic", &synthetic),
            ("--out", &out),
            ("--config", &s.config),
            ("--robot-config", &dir.join("frames.toml")),
            ("--backbone-weights", &s.weights),
        ],
    );
    common::assert_success(&output);
    let table: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("augment.json")).unwrap()).unwrap();
    assert_eq!(
        table["columns"],
        serde_json::json!(["target only", "target + synthetic"])
    );
    let runs = table["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 4);
    let json = |p: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };
    // Each variant trained its own frames run; the synthetic root (1) is train-only there and
    // in the joint run, and both variants test on the same target pair.
    let target_split = json(&out.join("seed-0-target/split.json"));
    let augmented_split = json(&out.join("seed-0-augmented/split.json"));
    assert_eq!(target_split["test"], augmented_split["test"]);
    assert_eq!(
        augmented_split["config"]["train_only_roots"],
        serde_json::json!([1])
    );
    let synthetic_ids = |split: &serde_json::Value, part: &str| {
        split[part]
            .as_array()
            .unwrap()
            .iter()
            .filter(|id| id.as_str().unwrap().starts_with("1/"))
            .count()
    };
    assert_eq!(
        synthetic_ids(&augmented_split, "train"),
        12,
        "6 pairs, both embodiments"
    );
    assert_eq!(synthetic_ids(&augmented_split, "val"), 0);
    assert_eq!(synthetic_ids(&augmented_split, "test"), 0);
    let frames_split = json(&out.join("frames-augmented/split.json"));
    assert_eq!(
        synthetic_ids(&frames_split, "train"),
        6,
        "robot episodes only"
    );
    let rc = json(&out.join("seed-0-augmented/config.json"));
    assert_eq!(
        Path::new(
            rc["joint"]["config"]["robot"]["frames_run"]
                .as_str()
                .unwrap()
        ),
        out.join("frames-augmented")
    );
    let pairs =
        |run: &str| json(&out.join(run).join("config.json"))["joint"]["train_pairs"].clone();
    assert_eq!(pairs("seed-0-target"), 7);
    assert_eq!(pairs("seed-0-augmented"), 13);
    for run in runs {
        assert_eq!(run["evaluation"]["pairs"], 1, "{}", run["column"]);
    }
    let md = std::fs::read_to_string(out.join("augment.md")).unwrap();
    for expected in [
        "| metric | target only | target + synthetic |",
        "domain-shifted scene",
        "train-only",
        "target + synthetic, seed 0: 13 train pairs, 1 test pairs",
    ] {
        assert!(md.contains(expected), "{expected}: {md}");
    }
    // Seed 1 splits the target with split seed 1, both variants alike, and each variant
    // trains its per-frame robot model on that split.
    for slug in ["target", "augmented"] {
        let split = json(&out.join(format!("seed-1-{slug}/split.json")));
        assert_eq!(split["config"]["seed"], 1, "{slug}");
        let frames = out.join(format!("frames-{slug}-split-1"));
        assert_eq!(json(&frames.join("split.json"))["config"]["seed"], 1);
        let rc = json(&out.join(format!("seed-1-{slug}/config.json")));
        assert_eq!(
            Path::new(
                rc["joint"]["config"]["robot"]["frames_run"]
                    .as_str()
                    .unwrap()
            ),
            frames
        );
    }
    assert_eq!(
        json(&out.join("seed-1-target/split.json"))["test"],
        json(&out.join("seed-1-augmented/split.json"))["test"]
    );
    assert!(
        table["provenance"].as_array().unwrap().iter().any(|l| l
            .as_str()
            .unwrap()
            .contains("split seeds 0..=1 (one per seed)")),
        "{}",
        table["provenance"]
    );
    assert!(out.join("augment_per_class.png").exists());
    // The frames run must come from the experiment itself.
    let output = alignsim(
        &["experiment", "augment", "--seeds", "1"],
        &[
            ("--target", &s.data),
            ("--synthetic", &synthetic),
            ("--out", &dir.join("refused")),
            ("--frames-run", &s.frames),
        ],
    );
    assert!(!output.status.success());
    assert!(
        String::from_utf8_lossy(&output.stderr).contains("leave robot.frames_run"),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_joint_run_gives_its_human_head_the_extra_camera_features() {
    const SIDE: &str = "036422060215";
    let dir = common::temp_dir("joint-views");
    let s = setup(&dir);
    // A second, mirrored view of every episode, in step with the labelled camera.
    dataset::add_view(&s.data, SIDE, 0, 16);
    let out = two_epoch_joint_run(
        &dir,
        &s,
        &JOINT_CONFIG.replace(
            r#"backbone = { kind = "resnet18", image_size = 32 }"#,
            r#"backbone = { kind = "resnet18", image_size = 32, extra_cameras = ["036422060215"] }"#,
        ),
    );
    let rc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("config.json")).unwrap()).unwrap();
    // ResNet-18's 512 features per camera, labelled camera first.
    assert_eq!(rc["joint"]["human_head"]["input"], 1024);
    assert_eq!(
        rc["joint"]["config"]["human"]["backbone"]["extra_cameras"][0],
        SIDE
    );
    common::assert_success(&alignsim(
        &["eval"],
        &[("--run", &out), ("--data", &s.data)],
    ));
    assert!(out.join("eval_test.json").exists());
    std::fs::remove_dir_all(&dir).ok();
}

/// A 2-epoch joint run (config `toml`) on the setup's data, in `dir/run`.
fn two_epoch_joint_run(dir: &Path, s: &Setup, toml: &str) -> std::path::PathBuf {
    let config = dir.join("joint-run.toml");
    std::fs::write(&config, toml).unwrap();
    let out = dir.join("run");
    common::assert_success(&alignsim(
        &["train", "joint", "--epochs", "2"],
        &[
            ("--data", &s.data),
            ("--out", &out),
            ("--config", &config),
            ("--frames-run", &s.frames),
            ("--backbone-weights", &s.weights),
        ],
    ));
    out
}

/// A human run (`human_toml`, 2 epochs) on the setup's data, then a joint run (3 epochs)
/// started from it: their folders `dir/human` and `dir/run`.
fn human_then_joint(
    dir: &Path,
    s: &Setup,
    human_toml: &str,
    extra: &[(&str, &Path)],
) -> (std::path::PathBuf, std::path::PathBuf) {
    let human_config = dir.join("human.toml");
    std::fs::write(&human_config, human_toml).unwrap();
    let human = dir.join("human");
    let mut paths = vec![
        ("--data", s.data.as_path()),
        ("--out", &human),
        ("--config", &human_config),
    ];
    paths.extend_from_slice(extra);
    common::assert_success(&alignsim(&["train", "human", "--epochs", "2"], &paths));
    let out = dir.join("run");
    common::assert_success(&alignsim(
        &["train", "joint", "--epochs", "3"],
        &[
            ("--data", &s.data),
            ("--out", &out),
            ("--config", &s.config),
            ("--frames-run", &s.frames),
            ("--init-human", &human),
        ],
    ));
    (human, out)
}

/// A joint run started from a standardised human run (`init_human`, `[head] standardize` and
/// `deltas`): its human head keeps that run's input statistics bit for bit through training,
/// and evaluation normalises with them (scaling the saved standard deviations changes the
/// human branch's loss, and putting them back restores it).
#[test]
fn a_joint_run_from_a_standardised_human_run_keeps_and_uses_its_statistics() {
    use alignsim::model::sequence::{NORM_DELTA_RMS, NORM_MEAN, NORM_STD};

    let dir = common::temp_dir("joint-standardize");
    let s = setup(&dir);
    let (human, out) = human_then_joint(
        &dir,
        &s,
        "[backbone]\nkind = \"resnet18\"\nimage_size = 32\n\n[head]\nhidden = 16\n\
         dropout = 0.1\ndeltas = true\nstandardize = true\n\n[train]\nbatch_size = 4\n",
        &[("--backbone-weights", &s.weights)],
    );
    let load = |path: &Path| candle_core::safetensors::load(path, &Device::Cpu).unwrap();
    let values = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let initial = load(&human.join("model.safetensors"));
    let joint_path = out.join("model.safetensors");
    let mut joint = load(&joint_path);
    for name in [NORM_MEAN, NORM_STD, NORM_DELTA_RMS] {
        let key = format!("human.{name}");
        let got = joint
            .get(&key)
            .unwrap_or_else(|| panic!("{key}: {:?}", joint.keys()));
        assert_eq!(values(got), values(&initial[name]), "{key}");
    }
    // The head itself trained on.
    assert_ne!(
        values(&joint["human.head.4.bias"]),
        values(&initial["head.4.bias"])
    );

    let human_loss = || {
        let output = alignsim(&["eval", "--json"], &[("--run", &out), ("--data", &s.data)]);
        common::assert_success(&output);
        let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
        report["human"]["loss"].as_f64().unwrap()
    };
    let loss = human_loss();
    let key = format!("human.{NORM_STD}");
    let std = joint[&key].clone();
    joint.insert(key.clone(), (&std * 10.0).unwrap());
    candle_core::safetensors::save(&joint, &joint_path).unwrap();
    let scaled = human_loss();
    assert!((scaled - loss).abs() > 1e-4, "{loss} vs {scaled}");
    joint.insert(key, std);
    candle_core::safetensors::save(&joint, &joint_path).unwrap();
    assert_eq!(human_loss(), loss);
    std::fs::remove_dir_all(&dir).ok();
}

/// Per (episode, frame): the probabilities of a predictions CSV's rows; with `branch`, only
/// that branch's rows of a file that must have a branch column.
fn predicted(
    csv: &Path,
    branch: Option<&str>,
) -> std::collections::BTreeMap<(String, u32), Vec<f64>> {
    let text = std::fs::read_to_string(csv).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let column = |name: &str| header.iter().position(|&h| h == name);
    let (episode, frame) = (column("episode").unwrap(), column("frame").unwrap());
    let first_p = column("p_reaching").unwrap();
    assert_eq!(header.len(), first_p + 8, "{header:?}");
    let branch_column = column("branch");
    lines
        .map(|line| line.split(',').collect::<Vec<&str>>())
        .filter(|row| match branch {
            Some(b) => row[branch_column.expect("a branch column")] == b,
            None => true,
        })
        .map(|row| {
            (
                (row[episode].to_string(), row[frame].parse().unwrap()),
                row[first_p..].iter().map(|p| p.parse().unwrap()).collect(),
            )
        })
        .collect()
}

/// A joint run started from a small CNN trained end to end with motion features and
/// `standardize`: the frozen CNN's features and the motion block reach its human head as they
/// reached the human run's, so the joint run's trained human head, put back into the human
/// run, predicts every frame as the joint run's evaluation did. The joint run's
/// `eval --predictions` file holds both branches' frames.
#[test]
fn a_joint_run_from_a_small_cnn_with_motion_features_feeds_its_head_as_the_human_run_did() {
    let dir = common::RemovedAfter(common::temp_dir("joint-cnn-motion"));
    let s = setup(&dir);
    let (human, joint) = human_then_joint(
        &dir,
        &s,
        "[backbone]\nkind = \"small_cnn\"\nimage_size = 32\nmotion_grid = [4, 3]\n\n\
         [head]\nhidden = 16\ndropout = 0.1\ndeltas = true\nstandardize = true\n\n\
         [train]\nbatch_size = 4\n",
        &[],
    );
    let rc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(joint.join("config.json")).unwrap()).unwrap();
    let backbone = &rc["joint"]["config"]["human"]["backbone"];
    assert_eq!(backbone["kind"], "small_cnn");
    assert_eq!(backbone["motion_grid"], serde_json::json!([4, 3]));
    assert_eq!(
        rc["joint"]["human_head"]["input"],
        256 + alignsim::data::motion::dim(4, 3)
    );

    let joint_csv = dir.join("joint.csv");
    let output = alignsim(
        &["eval", "--split", "all", "--json"],
        &[
            ("--run", &joint),
            ("--data", &s.data),
            ("--predictions", &joint_csv),
        ],
    );
    common::assert_success(&output);
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_trained_on_warning(&output, &report);
    let joint_human = predicted(&joint_csv, Some("human"));
    let joint_robot = predicted(&joint_csv, Some("robot"));
    assert_eq!(
        joint_human.len() as u64,
        report["human"]["frames"].as_u64().unwrap()
    );
    assert_eq!(
        joint_robot.len() as u64,
        report["robot"]["frames"].as_u64().unwrap()
    );
    assert!(joint_human.keys().all(|(e, _)| e.ends_with("_human")));
    assert!(joint_robot.keys().all(|(e, _)| !e.ends_with("_human")));

    // The joint run's human head (and the statistics it kept) with the human run's CNN.
    let read = |path: &Path| alignsim::model::params::read_tensors(path, &Device::Cpu).unwrap();
    let initial = read(&human.join("model.safetensors"));
    let trained = read(&joint.join("model.safetensors"));
    let mut swapped: std::collections::HashMap<String, candle_core::Tensor> = initial
        .iter()
        .filter(|(k, _)| k.starts_with("backbone."))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    for (key, value) in &trained {
        if let Some(name) = key.strip_prefix("human.") {
            assert!(initial.contains_key(name), "{name} is a human-run tensor");
            assert!(swapped.insert(name.to_string(), value.clone()).is_none());
        }
    }
    assert_eq!(swapped.len(), initial.len(), "every human-run tensor");
    assert_ne!(
        trained["human.head.4.bias"].to_vec1::<f32>().unwrap(),
        initial["head.4.bias"].to_vec1::<f32>().unwrap(),
        "the joint run trained the head"
    );
    candle_core::safetensors::save(&swapped, human.join("model.safetensors")).unwrap();
    let human_csv = dir.join("human.csv");
    let output = alignsim(
        &["eval", "--split", "all", "--json"],
        &[
            ("--run", &human),
            ("--data", &s.data),
            ("--predictions", &human_csv),
        ],
    );
    common::assert_success(&output);
    assert_trained_on_warning(&output, &serde_json::from_slice(&output.stdout).unwrap());
    let alone = predicted(&human_csv, None);
    assert_eq!(
        alone.keys().collect::<Vec<_>>(),
        joint_human.keys().collect::<Vec<_>>()
    );
    let mut worst = 0.0f64;
    for (key, p) in &alone {
        for (a, b) in p.iter().zip(&joint_human[key]) {
            worst = worst.max((a - b).abs());
        }
    }
    assert!(
        worst <= 2e-5,
        "the two paths' probabilities differ by {worst}"
    );
    assert_oversampled_warning(&human, &s.data);

    // An init run was trained on one split: seeds that vary the split are refused before any
    // training, naming the way out.
    let refused = alignsim(
        &["experiment", "joint-vs-independent", "--seeds", "2"],
        &[
            ("--data", &s.data),
            ("--out", &dir.join("experiment")),
            ("--config", &s.config),
            ("--frames-run", &s.frames),
            ("--init-human", &human),
        ],
    );
    assert!(!refused.status.success());
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(stderr.contains("pass --same-split"), "{stderr}");
    assert!(!dir.join("experiment/seed-0-joint").exists());
}

/// `eval --split all` on the run's own data: a warning (stderr and the JSON) that the scored
/// episodes hold the run's training split, with how many: every episode of the fabricated
/// data is scored, and the run trained on 60 % of the pairs.
fn assert_trained_on_warning(output: &std::process::Output, report: &serde_json::Value) {
    let warnings = report["warnings"].as_array().unwrap();
    assert_eq!(warnings.len(), 1, "{report}");
    let text = warnings[0].as_str().unwrap();
    assert!(
        text.contains("episodes scored are in the run's training split"),
        "{text}"
    );
    let (trained, scored): (usize, usize) = {
        let words: Vec<&str> = text.split_whitespace().collect();
        (words[0].parse().unwrap(), words[3].parse().unwrap())
    };
    assert!(trained > 0 && trained < scored, "{text}");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains(&format!("warning: {text}")), "{stderr}");
}

/// Data whose manifest says it was generated with `--oversample` makes `eval` warn, naming
/// the folder and the factors, on any split.
fn assert_oversampled_warning(run: &Path, data: &Path) {
    use alignsim::formats::episode::manifest::{JobSettings, Manifest};
    let manifest = Manifest {
        format_version: 1,
        alignsim_version: "test".into(),
        job: JobSettings {
            scene_file: "scenes/pick_place.toml".into(),
            scene_name: "pick_place".into(),
            scene_sha256: String::new(),
            generator_seed: 1,
            episodes: 0,
            embodiments: Vec::new(),
            image_format: "png".into(),
            oversample: [("grasping".to_string(), 3.0), ("lifting".to_string(), 2.0)].into(),
            retry_failed: false,
        },
        shard: None,
        episodes: Vec::new(),
        files: Default::default(),
    };
    let path = data.join("manifest.json");
    std::fs::write(&path, serde_json::to_vec(&manifest).unwrap()).unwrap();
    let output = alignsim(
        &["eval", "--split", "test", "--json"],
        &[("--run", run), ("--data", data)],
    );
    std::fs::remove_file(&path).unwrap();
    common::assert_success(&output);
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let warnings = report["warnings"].as_array().unwrap();
    assert_eq!(warnings.len(), 1, "{report}");
    let text = warnings[0].as_str().unwrap();
    let folder = data.file_name().unwrap().to_string_lossy();
    assert!(
        text.contains(&format!(
            "{folder} was generated with --oversample grasping=3,lifting=2: "
        )),
        "{text}"
    );
    assert!(
        String::from_utf8_lossy(&output.stderr).contains(text),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
}

/// Issue 38: `experiment generalise` in the joint-vs-independent folder (after cross-scene).
fn check_generalise(
    dir: &Path,
    s: &Setup,
    out: &Path,
    other: &Path,
    cross: &serde_json::Value,
    curves_before: &[serde_json::Value],
) {
    // Issue 38: generalise in the same folder reuses the runs and tabulates one row per
    // evaluation set and variant, with its provenance and the majority-class baseline.
    let second = dataset::fabricate(
        &dir.join("second"),
        &Spec {
            episodes: 2,
            frames: 12,
            human: true,
            users: vec![3],
        },
    );
    let held_out = |name: &str, path: &Path| format!("{name}={}", path.display());
    let output = alignsim(
        &[
            "experiment",
            "generalise",
            "--seeds",
            "2",
            "--epochs",
            "3",
            "--held-out",
            &held_out("other", other),
            "--held-out",
            &held_out("second", &second),
        ],
        &[
            ("--train", &s.data),
            ("--out", out),
            ("--config", &s.config),
            ("--frames-run", &s.frames),
            ("--backbone-weights", &s.weights),
        ],
    );
    common::assert_success(&output);
    assert_eq!(common::curve(&out.join("seed-0-joint")), curves_before);
    let page: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("generalise.json")).unwrap())
            .unwrap();
    let rows = page["rows"].as_array().unwrap();
    let sets: Vec<(&str, &str, u64)> = rows
        .iter()
        .map(|r| {
            (
                r["variant"].as_str().unwrap(),
                r["set"].as_str().unwrap(),
                r["pairs"].as_u64().unwrap(),
            )
        })
        .collect();
    let own = alignsim::train::generalise::OWN_TEST;
    assert_eq!(
        sets,
        [
            ("independent", own, 1),
            ("independent", "other", 3),
            ("independent", "second", 2),
            ("joint", own, 1),
            ("joint", "other", 3),
            ("joint", "second", 2)
        ]
    );
    // The same evaluations as the cross-scene table's.
    assert_eq!(
        rows[4]["metrics"]["agreement"],
        cross["metrics"]["agreement"]["joint, other scene"]
    );
    for row in rows {
        let majority = row["metrics"]["robot majority"]["mean"].as_f64().unwrap();
        assert!(majority > 0.0 && majority <= 1.0, "{row}");
    }
    let provenance: Vec<String> = serde_json::from_value(page["provenance"].clone()).unwrap();
    for key in ["date: ", "commit: ", "machine: ", "command: "] {
        assert!(
            provenance.iter().any(|l| l.starts_with(key)),
            "{provenance:?}"
        );
    }
    assert!(
        provenance[3].contains("experiment generalise"),
        "{provenance:?}"
    );
    let md = std::fs::read_to_string(out.join("generalise.md")).unwrap();
    assert!(md.contains("- commit: "), "{md}");
    assert!(
        md.contains("| evaluation set | pairs | frames (human / robot) | robot acc |"),
        "{md}"
    );
    assert!(
        md.contains("| second | 2 |") && md.contains("robot majority"),
        "{md}"
    );
    // A held-out scene that is training data is refused before anything trains.
    let output = alignsim(
        &[
            "experiment",
            "generalise",
            "--seeds",
            "2",
            "--held-out",
            &held_out("same", &s.data),
        ],
        &[
            ("--train", &s.data),
            ("--out", &dir.join("refused")),
            ("--config", &s.config),
            ("--frames-run", &s.frames),
            ("--backbone-weights", &s.weights),
        ],
    );
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("held-out scene same") && stderr.contains("never trained on"),
        "{stderr}"
    );
    assert!(!dir.join("refused").join("seed-0-joint").exists());
}

/// A fresh joint run with `standardize` on both heads (no init runs): each head's saved
/// statistics are the per-feature mean and (floored) standard deviation of its branch's
/// frozen features over the train pairs' frames, recomputed here from the backbone and the
/// frames run; eval runs on them.
#[test]
fn a_fresh_joint_run_fits_each_standardised_heads_statistics_on_its_train_pairs() {
    use alignsim::data::pairs::{AlignmentMethod, aligned_pairs};
    use alignsim::data::{SampleIndex, Split, SplitName, index::IndexOptions};
    use alignsim::infer::ImageBackbone;
    use alignsim::model::InputNorm;
    use alignsim::run::config::HumanConfig;
    use alignsim::train::sequence::FrameModel;

    let dir = common::RemovedAfter(common::temp_dir("joint-fresh-standardize"));
    let s = setup(&dir);
    let text = JOINT_CONFIG.replace(
        "head = { hidden = 16, dropout = 0.1 }",
        "head = { hidden = 16, dropout = 0.1, standardize = true }",
    );
    assert_eq!(text.matches("standardize = true").count(), 2);
    let out = two_epoch_joint_run(&dir, &s, &text);

    let index =
        SampleIndex::build(std::slice::from_ref(&s.data), &IndexOptions::default()).unwrap();
    let split: Split =
        serde_json::from_str(&std::fs::read_to_string(out.join("split.json")).unwrap()).unwrap();
    let pairs = aligned_pairs(&index, &split, SplitName::Train, AlignmentMethod::Progress).unwrap();
    assert_eq!(pairs.len(), 7);
    let human: Vec<_> = pairs.iter().flat_map(|p| p.human.clone()).collect();
    let robot: Vec<_> = pairs.iter().flat_map(|p| p.robot.clone()).collect();
    let mut human_config = HumanConfig::default();
    human_config.backbone.kind = alignsim::run::config::BackboneKind::Resnet18;
    human_config.backbone.image_size = Some(32);
    human_config.backbone.weights = Some(s.weights.clone());
    let backbone = ImageBackbone::load(&human_config, 0, &Device::Cpu).unwrap();
    let human_features = backbone.features(&index, &human, None, |_, _| {}).unwrap();
    let frames = FrameModel::load(&s.frames, &Device::Cpu).unwrap();
    let robot_features = frames.features(&index, &robot, None, |_, _| {}).unwrap();

    let saved =
        candle_core::safetensors::load(out.join("model.safetensors"), &Device::Cpu).unwrap();
    for (branch, features, frames_n) in [
        ("human", &human_features, human.len()),
        ("robot", &robot_features, robot.len()),
    ] {
        let dim = features.len() / frames_n;
        assert_eq!(dim * frames_n, features.len());
        let column = |j: usize| (0..frames_n).map(move |k| features[k * dim + j] as f64);
        let n = frames_n as f64;
        let mean: Vec<f64> = (0..dim).map(|j| column(j).sum::<f64>() / n).collect();
        let std: Vec<f64> = (0..dim)
            .map(|j| (column(j).map(|x| (x - mean[j]).powi(2)).sum::<f64>() / n).sqrt())
            .collect();
        let floor = InputNorm::FLOOR * std.iter().sum::<f64>() / dim as f64;
        assert!(std.iter().any(|&v| v > 1e-3), "{branch}: the features vary");
        for (name, want) in [
            ("mean", mean),
            ("std", std.iter().map(|v| v.max(floor)).collect()),
        ] {
            let key = format!("{branch}.input_norm.{name}");
            let got = saved[&key].to_vec1::<f32>().unwrap();
            assert_eq!(got.len(), dim, "{key}");
            for j in 0..dim {
                let tolerance = 1e-4 * (1.0 + want[j].abs());
                assert!(
                    (got[j] as f64 - want[j]).abs() < tolerance,
                    "{key}[{j}]: {} vs {}",
                    got[j],
                    want[j]
                );
            }
        }
    }
    let output = alignsim(&["eval", "--json"], &[("--run", &out), ("--data", &s.data)]);
    common::assert_success(&output);
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert!(report["human"]["frames"].as_u64().unwrap() > 0);
}

/// `init_human` may be a human run on another dataset (more human episodes than the pairs
/// hold): its episodes are provably not the joint run's (their folder's manifest is no joint
/// root's), so the leak check passes them over instead of asking for them in `--data`.
#[test]
fn a_joint_run_starts_from_a_human_run_on_another_dataset() {
    let dir = common::RemovedAfter(common::temp_dir("joint-init-elsewhere"));
    let s = setup(&dir);
    let other = dataset::fabricate(
        &dir.join("other"),
        &Spec {
            episodes: 4,
            frames: 12,
            human: true,
            users: vec![1],
        },
    );
    // A manifest (no entries needed) makes the folder a dataset told apart by its hash.
    let manifest = alignsim::formats::episode::manifest::Manifest {
        format_version: 1,
        alignsim_version: "test".into(),
        job: alignsim::formats::episode::manifest::JobSettings {
            scene_file: "other.toml".into(),
            scene_name: "other".into(),
            scene_sha256: String::new(),
            generator_seed: 5,
            episodes: 4,
            embodiments: vec![alignsim::scene::Embodiment::Human],
            image_format: "png".into(),
            oversample: Default::default(),
            retry_failed: false,
        },
        shard: None,
        episodes: Vec::new(),
        files: Default::default(),
    };
    std::fs::write(other.join("manifest.json"), manifest.to_json()).unwrap();
    let human_config = dir.join("human.toml");
    std::fs::write(
        &human_config,
        "[backbone]\nkind = \"resnet18\"\nimage_size = 32\n\n[head]\nhidden = 16\n\n\
         [train]\nbatch_size = 4\n",
    )
    .unwrap();
    let human = dir.join("human");
    // With augmentation, which the joint run leaves to the human run (it reads clean frames).
    common::assert_success(&alignsim(
        &["train", "human", "--epochs", "1", "--augment-views", "1"],
        &[
            ("--data", &other),
            ("--out", &human),
            ("--config", &human_config),
            ("--backbone-weights", &s.weights),
        ],
    ));
    let out = dir.join("run");
    common::assert_success(&alignsim(
        &["train", "joint", "--epochs", "1"],
        &[
            ("--data", &s.data),
            ("--out", &out),
            ("--config", &s.config),
            ("--frames-run", &s.frames),
            ("--init-human", &human),
        ],
    ));
    let rc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("config.json")).unwrap()).unwrap();
    assert_eq!(
        rc["joint"]["config"]["init_human"].as_str().map(Path::new),
        Some(human.as_path())
    );
    assert!(
        rc["joint"]["config"]["human"]["backbone"]
            .get("augment")
            .is_none(),
        "{rc}"
    );
}

/// The joint report of `run`: headline numbers from this evaluation, the paper's next to them,
/// and every picture it links (side-by-side confusions, mean softmax, per-class bars, curves,
/// the test pair's alignment trace).
fn assert_joint_report(run: &Path, report: &serde_json::Value) {
    let (text, linked) = common::assert_report(run);
    let names: Vec<String> = linked
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().to_string())
        .collect();
    for expected in [
        "confusion_pair_test.png",
        "probabilities_human_test.png",
        "probabilities_robot_test.png",
        "class_accuracy_test.png",
        "curves.png",
        "alignment_test_1.png",
    ] {
        assert!(names.iter().any(|n| n == expected), "{expected}: {names:?}");
    }
    let s = report["alignment_score"].as_f64().unwrap();
    assert!(
        text.contains(&format!("| alignment score S | {s:.3} |")),
        "{text}"
    );
    let h = report["human"]["frame_accuracy"].as_f64().unwrap();
    assert!(
        text.contains(&format!(
            "| human frame accuracy | {h:.3} | 0.639 (selected config, 233 test frames) |"
        )),
        "{text}"
    );
    // The paper's robot figure comes with its protocol, and no frame count beside ours.
    let r = report["robot"]["frame_accuracy"].as_f64().unwrap();
    assert!(
        text.contains(&format!(
            "| robot frame accuracy | {r:.3} | 0.760 (selected config, 10 test samples per \
             class; 0.696 on 2,084 frame-split val frames) |"
        )),
        "{text}"
    );
    assert!(!text.contains("2084"), "{text}");
    // The sanity rows and the calibration of both heads.
    let prior = &report["baselines"]["prior"];
    assert!(
        text.contains(&format!(
            "| prior | {:.3} | {:.3} | {:.3} |",
            prior["alignment_score"].as_f64().unwrap(),
            prior["alignment_soft"].as_f64().unwrap(),
            prior["agreement"].as_f64().unwrap()
        )),
        "{text}"
    );
    assert!(text.contains("| labels | "), "{text}");
    assert!(
        text.contains(&format!(
            "Expected calibration error (top class, 15 bins): human {:.3}, robot {:.3}.",
            report["human"]["calibration_error"].as_f64().unwrap(),
            report["robot"]["calibration_error"].as_f64().unwrap()
        )),
        "{text}"
    );
    assert_baselines(report);
}

/// The sanity rows of a joint evaluation (JSON) against their definitions: the prior heads'
/// constant argmax agrees on every step or none, its S is that agreement times the two
/// majority shares, and its accuracy is the majority share of the confusion matrix; perfect
/// heads score 1 and S equal to their agreement; calibration errors lie in [0, 1].
fn assert_baselines(evaluation: &serde_json::Value) {
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or_else(|| panic!("{evaluation}"));
    let majority = |branch: &str| {
        let rows: Vec<u64> = evaluation[branch]["confusion"]
            .as_array()
            .unwrap()
            .iter()
            .map(|row| {
                row.as_array()
                    .unwrap()
                    .iter()
                    .map(|c| c.as_u64().unwrap())
                    .sum()
            })
            .collect();
        *rows.iter().max().unwrap() as f64 / rows.iter().sum::<u64>() as f64
    };
    let prior = &evaluation["baselines"]["prior"];
    let agreement = f(&prior["agreement"]);
    assert!(agreement == 0.0 || agreement == 1.0, "{prior}");
    let (h, r) = (majority("human"), majority("robot"));
    assert!(
        (f(&prior["human_frame_accuracy"]) - h).abs() < 1e-9,
        "{prior}"
    );
    assert!(
        (f(&prior["robot_frame_accuracy"]) - r).abs() < 1e-9,
        "{prior}"
    );
    assert!(
        (f(&prior["alignment_score"]) - agreement * h * r).abs() < 1e-6,
        "{prior}"
    );
    let labels = &evaluation["baselines"]["labels"];
    for key in [
        "human_frame_accuracy",
        "human_macro_accuracy",
        "robot_frame_accuracy",
        "robot_macro_accuracy",
    ] {
        assert_eq!(f(&labels[key]), 1.0, "{key}: {labels}");
    }
    assert_eq!(f(&labels["alignment_score"]), f(&labels["agreement"]));
    assert!(f(&labels["agreement"]) > 0.0, "{labels}");
    for branch in ["human", "robot"] {
        let ece = f(&evaluation[branch]["calibration_error"]);
        assert!((0.0..=1.0).contains(&ece), "{branch}: {ece}");
    }
}

/// A results page's provenance (its JSON lines and the Markdown): date, commit, machine (with
/// its core count) and the exact command, each also a bullet of the page.
fn assert_provenance(provenance: &[String], md: &str, command: &str) {
    for key in ["date: ", "commit: ", "machine: ", "command: "] {
        let line = provenance
            .iter()
            .find(|l| l.starts_with(key))
            .unwrap_or_else(|| panic!("{key}: {provenance:?}"));
        assert!(md.contains(&format!("- {line}\n")), "{line}: {md}");
    }
    // The commit is the one the binary was built from (tools/build.rs): in a checkout, HEAD's
    // (the test and the binary are built from the same tree).
    let commit = provenance
        .iter()
        .find(|l| l.starts_with("commit: "))
        .unwrap();
    let head = std::process::Command::new("git")
        .args(["rev-parse", "--short=12", "HEAD"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string());
    match head {
        Some(head) => assert!(
            commit == &format!("commit: {head}") || commit == &format!("commit: {head} +changes"),
            "{commit} (HEAD {head})"
        ),
        None => assert_eq!(commit, "commit: unknown"),
    }
    let machine = provenance
        .iter()
        .find(|l| l.starts_with("machine: "))
        .unwrap();
    assert!(machine.contains(" cores, "), "{machine}");
    let line = provenance
        .iter()
        .find(|l| l.starts_with("command: "))
        .unwrap();
    assert!(line.contains(command), "{line}");
}

/// The independent variant is two single-branch runs beside it, each with its own curve and
/// best epoch, assembled without a joint epoch; the human run's test episodes are the joint
/// split's human test episodes.
fn assert_independent(run: &Path, rc: &serde_json::Value) {
    let name = run.file_name().unwrap().to_str().unwrap();
    let human = run.with_file_name(format!("{name}-human"));
    let robot = run.with_file_name(format!("{name}-robot"));
    assert_eq!(rc["joint"]["assembled"], true, "{rc}");
    let config = &rc["joint"]["config"];
    assert_eq!(Path::new(config["init_human"].as_str().unwrap()), human);
    assert_eq!(Path::new(config["init_robot"].as_str().unwrap()), robot);
    assert!(common::curve(run).is_empty(), "no joint epoch");
    let read = |dir: &Path, file: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(dir.join(file)).unwrap()).unwrap()
    };
    assert_eq!(read(&human, "config.json")["branch"], "human");
    assert!(read(&robot, "config.json")["sequence"].is_object());
    for single in [&human, &robot] {
        assert!(!common::curve(single).is_empty(), "{}", single.display());
        let state = read(single, "checkpoint/state.json");
        assert!(state["best_epoch"].as_u64().unwrap() >= 1, "{state}");
    }
    let tests = |dir: &Path| -> std::collections::BTreeSet<String> {
        read(dir, "split.json")["test"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e.as_str().unwrap().to_string())
            .collect()
    };
    let joint_tests = tests(run);
    let human_tests = tests(&human);
    assert!(!human_tests.is_empty());
    assert!(
        human_tests.is_subset(&joint_tests),
        "{human_tests:?} {joint_tests:?}"
    );
}

/// The experiment's runs: the independent variant really ran with lambda 0 and the joint one
/// with the config's 2; seed k split with split seed k, the second from a per-frame robot model
/// trained on its own split.
fn assert_runs(table: &serde_json::Value, out: &Path, frames: &Path) {
    // The independent variant really ran with lambda 0, the joint one with the config's 2.
    for run in table["runs"].as_array().unwrap() {
        let path = run["run"].as_str().unwrap();
        let rc: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(Path::new(path).join("config.json")).unwrap(),
        )
        .unwrap();
        let expected = if run["variant"] == "joint" { 2.0 } else { 0.0 };
        assert_eq!(rc["joint"]["config"]["lambda"], expected, "{path}");
        assert_baselines(&run["evaluation"]);
        if run["variant"] == "independent" {
            assert_independent(Path::new(path), &rc);
        }
        // Seed k splits with split seed k, the second from a per-frame robot model trained
        // on its own split (the first keeps the given frames run).
        let seed = run["seed"].as_u64().unwrap();
        assert_eq!(rc["joint"]["config"]["split"]["seed"], seed, "{path}");
        let used = rc["joint"]["config"]["robot"]["frames_run"]
            .as_str()
            .unwrap();
        if seed == 0 {
            assert_eq!(Path::new(used), frames);
        } else {
            assert_eq!(Path::new(used), out.join("frames-split-1").as_path());
            let split: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(out.join("frames-split-1/split.json")).unwrap(),
            )
            .unwrap();
            assert_eq!(split["config"]["seed"], 1);
        }
    }
    // The two splits differ, so the spread covers the choice of test pairs.
    let test_of = |seed: u64| {
        let split: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.join(format!("seed-{seed}-joint/split.json"))).unwrap(),
        )
        .unwrap();
        split["test"].clone()
    };
    assert_ne!(test_of(0), test_of(1));
    // Cells with an interval from two seeds on.
    assert!(
        table["metrics"]["agreement"]["joint"]["ci95"].is_array(),
        "{}",
        table["metrics"]["agreement"]
    );
}
