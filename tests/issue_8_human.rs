//! Issue 8: `alignsim train human` end to end on a fabricated dataset: the paper's class
//! weights, the run layout and split rule of the robot branch, resume to the same curve, the
//! feature cache, eval JSON, and clear errors when no weights are given.

use crate::common;

use std::path::{Path, PathBuf};

use alignsim::data::SampleIndex;
use alignsim::data::index::IndexOptions;
use alignsim::infer::ImageBackbone;
use alignsim::model::params::save_tensors;
use alignsim::model::resnet::ResNet18;
use alignsim::run::config::HumanConfig;
use alignsim::scene::Embodiment;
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

/// Seeded random ResNet-18 weights in `dir/NAME.safetensors`.
fn resnet18_weights(dir: &Path, name: &str, seed: u64) -> PathBuf {
    let path = dir.join(format!("{name}.safetensors"));
    save_tensors(
        &ResNet18::new(seed, &Device::Cpu).unwrap().params.tensors(),
        &path,
    )
    .unwrap();
    path
}

fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// `alignsim eval --run RUN --split test --json`, which must succeed.
fn eval_test(run: &Path) -> serde_json::Value {
    let output = common::alignsim()
        .args(["eval", "--run"])
        .arg(run)
        .args(["--split", "test", "--json"])
        .output()
        .unwrap();
    common::assert_success(&output);
    serde_json::from_slice(&output.stdout).unwrap()
}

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
    let data = dataset::ten_pairs(&dir);
    let config = dir.join("human.toml");
    std::fs::write(&config, CONFIG).unwrap();
    let weights = resnet18_weights(&dir, "resnet18-random", 7);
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
    let rc = read_json(&straight.join("config.json"));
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
    let split = read_json(&straight.join("split.json"));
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

    let report = eval_test(&straight);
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
    let other = resnet18_weights(&dir, "resnet18-other", 8);
    let output = train(&data, &resumed, &config, &other, 6, &["--resume"]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("keeps its backbone")
            && stderr.contains("backbone.weights = \"")
            && stderr.contains("resnet18-other")
            && !stderr.contains("backbone.kind"),
        "{stderr}"
    );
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

/// The NaN guard: a learning rate of 1e30 blows the head's weights up in one Adam step (each
/// moves by about the rate), so the next batch's logits overflow and its loss is not finite.
/// The run stops there with an error naming the epoch, the batch and the loss, and the
/// checkpoint to go back to (none yet in the first epoch), and writes no checkpoint or model.
/// A step that breaks the weights at the end of an epoch is caught by the validation pass.
#[test]
fn a_loss_that_is_not_finite_stops_the_run_naming_where() {
    let dir = common::RemovedAfter(common::temp_dir("human-nan-guard"));
    let data = dataset::ten_pairs(&dir);
    let weights = resnet18_weights(&dir, "resnet18-random", 7);
    // Trains NAME with lr 1e30 and the batch size given; it must fail, saving nothing. Returns
    // its stderr.
    let diverge = |name: &str, batch_size: usize| -> String {
        let config = dir.join(format!("{name}.toml"));
        let text = CONFIG
            .replace("lr = 0.003", "lr = 1e30")
            .replace("batch_size = 4", &format!("batch_size = {batch_size}"));
        std::fs::write(&config, text).unwrap();
        let run = dir.join(name);
        let output = train(&data, &run, &config, &weights, 3, &[]);
        assert!(!output.status.success(), "{name} must fail");
        let written: Vec<_> = std::fs::read_dir(run.join("checkpoint"))
            .map(|d| d.map(|e| e.unwrap().file_name()).collect())
            .unwrap_or_default();
        assert!(
            written.is_empty(),
            "{name}: no checkpoint was written: {written:?}"
        );
        assert!(
            !run.join("model.safetensors").exists(),
            "{name}: nor a model"
        );
        String::from_utf8_lossy(&output.stderr).into_owned()
    };
    // 7 train episodes in batches of 4: the first batch is finite, the second is not.
    let stderr = diverge("two-batches", 4);
    assert!(
        stderr.contains("training diverged at epoch 1, batch 2: the loss is")
            && stderr.contains("last good checkpoint is none (first epoch)"),
        "{stderr}"
    );
    // One batch per epoch: the first epoch's only batch is finite, and its step breaks the
    // weights. The validation pass after it sees non-finite predictions (its loss would not:
    // it clamps probabilities), so the epoch is not saved and the error says so.
    let stderr = diverge("one-batch", 16);
    assert!(
        stderr.contains("training diverged in epoch 1: its validation predictions are not finite")
            && stderr.contains("last good checkpoint is none (first epoch)"),
        "{stderr}"
    );
}

#[test]
fn sweep_trains_every_grid_point_tabulates_and_continues() {
    let dir = common::temp_dir("human-sweep");
    let data = dataset::ten_pairs(&dir);
    let weights = resnet18_weights(&dir, "resnet18-random", 7);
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
    let report = read_json(&out.join("sweep.json"));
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
    for (i, r) in rows.iter().enumerate() {
        let name = r["run"].as_str().unwrap();
        assert_eq!(r["epochs"].as_u64(), Some(2));
        assert!(out.join(name).join("model.safetensors").exists());
        // Only the configuration chosen on validation is scored on test.
        if i == best {
            let t = r["test_frame_accuracy"].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&t));
        } else {
            assert!(r["test_frame_accuracy"].is_null(), "{r}");
            assert!(r["test_macro_accuracy"].is_null(), "{r}");
        }
    }
    let md = std::fs::read_to_string(out.join("sweep.md")).unwrap();
    assert!(md.contains(&format!("**{}**", report["best_run"].as_str().unwrap())));
    assert_eq!(md.lines().filter(|l| l.starts_with("| ")).count(), 1 + 4);
    // Run again: the finished runs are kept as they are and the table is the same.
    let before = common::curve(&out.join("run-001"));
    common::assert_success(&run());
    assert_eq!(common::curve(&out.join("run-001")), before);
    let again = read_json(&out.join("sweep.json"));
    for key in ["rows", "best", "best_run"] {
        assert_eq!(again[key], report[key], "{key}");
    }
    // The page opens with its provenance: the command and the data folder (with its manifest
    // when it has one).
    let provenance: Vec<String> = serde_json::from_value(report["provenance"].clone()).unwrap();
    assert!(
        provenance
            .iter()
            .any(|l| l.starts_with("command: ") && l.contains("sweep --config")),
        "{provenance:?}"
    );
    assert!(
        provenance
            .iter()
            .any(|l| l.starts_with("data (sweep): ") && l.contains(&data.display().to_string())),
        "{provenance:?}"
    );
    assert!(md.contains(&format!("- {}", provenance[0])), "{md}");
    assert_selection_ignores_the_test_split(&dir, &data, &file, &report);
    std::fs::remove_dir_all(&dir).ok();
}

/// `[[variants]]`: each is laid over `[base]` and crossed with the grid, in order, named in
/// its rows; the page gets a variant column; a repeated name or a bad key is refused, naming it.
#[test]
fn sweep_variants_overlay_the_base_and_cross_the_grid() {
    use alignsim::train::sweep::{SweepConfig, SweepReport, SweepRow, markdown};
    let dir = common::RemovedAfter(common::temp_dir("sweep-variants"));
    std::fs::create_dir_all(&*dir).unwrap();
    let file = dir.join("sweep.toml");
    let write = |variants: &str| {
        std::fs::write(
            &file,
            format!(
                "data = [\"d\"]\n[base]\nbackbone = {{ kind = \"mobilenet_v2\" }}\n\
                 head = {{ dropout = 0.5 }}\n[grid]\nhidden = [8, 16]\n{variants}"
            ),
        )
        .unwrap();
    };
    write(
        "[[variants]]\nname = \"frozen\"\n[[variants]]\nname = \"motion\"\n\
         backbone = { motion_grid = [16, 9] }\nhead = { standardize = true }\n",
    );
    let config = SweepConfig::load(&file).unwrap();
    let combos = config.combinations().unwrap();
    type Point<'a> = (Option<&'a str>, usize, Option<[u32; 2]>, bool, f64);
    let seen: Vec<Point> = combos
        .iter()
        .map(|(name, c)| {
            (
                name.as_deref(),
                c.head.hidden,
                c.backbone.motion_grid,
                c.head.standardize,
                c.head.dropout,
            )
        })
        .collect();
    assert_eq!(
        seen,
        [
            (Some("frozen"), 8, None, false, 0.5),
            (Some("frozen"), 16, None, false, 0.5),
            (Some("motion"), 8, Some([16, 9]), true, 0.5),
            (Some("motion"), 16, Some([16, 9]), true, 0.5),
        ]
    );
    write("[[variants]]\nname = \"a\"\n[[variants]]\nname = \"a\"\n");
    let e = SweepConfig::load(&file).unwrap_err().to_string();
    assert!(e.contains("\"a\" is used twice"), "{e}");
    write("[[variants]]\nname = \"bad\"\nhead = { hiden = 4 }\n");
    let e = SweepConfig::load(&file)
        .unwrap()
        .combinations()
        .unwrap_err()
        .to_string();
    assert!(e.contains("variant \"bad\"") && e.contains("hiden"), "{e}");

    let row = |run: &str, variant: &str| SweepRow {
        run: run.into(),
        variant: Some(variant.into()),
        hidden: 8,
        lr: 1e-3,
        batch_size: 4,
        layers: 1,
        epochs: 3,
        best_epoch: 2,
        val_loss: 0.5,
        val_frame_accuracy: 0.8,
        val_macro_accuracy: 0.7,
        test_frame_accuracy: None,
        test_macro_accuracy: None,
    };
    let md = markdown(&SweepReport {
        rows: vec![row("run-001", "frozen"), row("run-002", "motion")],
        best: 1,
        best_run: "run-002".into(),
        provenance: vec!["commit: abc".into()],
    });
    assert!(md.contains("- commit: abc\n"), "{md}");
    assert!(md.contains("| run | variant | hidden |"), "{md}");
    assert!(md.contains("| **run-002** | motion | 8 |"), "{md}");
    let table: Vec<&str> = md.lines().filter(|l| l.starts_with('|')).collect();
    assert!(
        table.iter().all(|l| l.matches('|').count() == 13),
        "{table:?}"
    );
}

/// Selection never reads the test split: with every test episode relabelled `nothing`, a fresh
/// sweep trains the same curves, keeps the same best epochs, validation figures and best
/// configuration; only the chosen row's test figures may move.
fn assert_selection_ignores_the_test_split(
    dir: &Path,
    data: &Path,
    file: &Path,
    report: &serde_json::Value,
) {
    let split = read_json(&dir.join("sweep/run-001/split.json"));
    let test: Vec<String> = serde_json::from_value(split["test"].clone()).unwrap();
    assert!(!test.is_empty());
    for id in &test {
        let name = id.split_once('/').unwrap().1;
        let labels = data.join(name).join("labels.csv");
        let text = std::fs::read_to_string(&labels).unwrap();
        let relabelled: Vec<String> = text
            .lines()
            .enumerate()
            .map(|(i, line)| match line.split_once(',') {
                Some((ts, _)) if i > 0 => format!("{ts},nothing"),
                _ => line.to_string(),
            })
            .collect();
        std::fs::write(&labels, relabelled.join("\n") + "\n").unwrap();
    }
    let out = dir.join("sweep-relabelled");
    common::assert_success(
        &common::alignsim()
            .args(["sweep", "--config"])
            .arg(file)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap(),
    );
    let other = read_json(&out.join("sweep.json"));
    assert_eq!(other["best"], report["best"]);
    let rows = |r: &serde_json::Value| {
        let mut rows = r["rows"].as_array().unwrap().clone();
        for row in &mut rows {
            let row = row.as_object_mut().unwrap();
            row.remove("test_frame_accuracy");
            row.remove("test_macro_accuracy");
        }
        rows
    };
    assert_eq!(rows(&other), rows(report), "selection read the test split");
    assert_eq!(
        common::curve(&out.join("run-001")),
        common::curve(&dir.join("sweep/run-001"))
    );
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
    let c = alignsim::run::config::HumanConfig::load(&path).unwrap();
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
    let error = alignsim::run::config::HumanConfig::load(&path)
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("hiden") && error.contains("h.toml"),
        "{error}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Four fabricated human episodes of `frames` frames (one user) in `dir/data`.
fn four_human_episodes(dir: &Path, frames: usize) -> (PathBuf, Spec) {
    let spec = Spec {
        episodes: 4,
        frames,
        human: true,
        users: vec![1],
    };
    (dataset::fabricate(&dir.join("data"), &spec), spec)
}

/// Index options that keep the human episodes.
fn human_options() -> IndexOptions {
    IndexOptions {
        embodiments: vec![Embodiment::Human],
        ..IndexOptions::default()
    }
}

/// The human episodes of `data`, indexed.
fn human_index(data: &Path) -> SampleIndex {
    SampleIndex::build(&[data.to_path_buf()], &human_options()).unwrap()
}

/// The side camera of the shipped scenes.
const SIDE: &str = "036422060215";

/// The frozen backbone's feature cache: what it holds is what comes back (an entry rewritten
/// behind its back is returned as written), and it misses where the key's inputs change: a
/// frame file whose bytes change gets a fresh entry and fresh features while the other frames
/// keep theirs, and other weights get entries of their own.
#[test]
fn the_feature_cache_is_read_back_and_misses_when_a_frame_or_the_weights_change() {
    use alignsim::data::features::color_digest;

    let dir = common::RemovedAfter(common::temp_dir("human-cache-invalidation"));
    let (data, _) = four_human_episodes(&dir, 12);
    let index = human_index(&data);
    let samples = &index.samples[..24];
    let mut config = HumanConfig::default();
    config.backbone.kind = alignsim::run::config::BackboneKind::Resnet18;
    config.backbone.weights = Some(resnet18_weights(&dir, "resnet18-a", 5));
    config.backbone.image_size = Some(32);
    let a = ImageBackbone::load(&config, 0, &Device::Cpu).unwrap();
    config.backbone.weights = Some(resnet18_weights(&dir, "resnet18-b", 6));
    let b = ImageBackbone::load(&config, 0, &Device::Cpu).unwrap();
    let cache = dir.join("cache");
    let cached = |m: &ImageBackbone| {
        m.features(
            &index,
            samples,
            Some((cache.as_path(), m.weights_sha256.as_str())),
            |_, _| {},
        )
        .unwrap()
    };
    let fresh = |m: &ImageBackbone| m.features(&index, samples, None, |_, _| {}).unwrap();
    let distinct = |samples: &[alignsim::data::Sample]| {
        samples
            .iter()
            .map(|s| color_digest(&index, s).unwrap())
            .collect::<std::collections::BTreeSet<_>>()
            .len()
    };
    let worst = |x: &[f32], y: &[f32]| {
        assert_eq!(x.len(), y.len());
        x.iter()
            .zip(y)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0f32, f32::max)
    };
    let frames = distinct(samples);
    assert!(
        frames > 2 && frames < samples.len(),
        "{frames} distinct frames"
    );

    let before = cached(&a);
    assert_eq!(before, fresh(&a), "a miss stores what it computes");
    assert_eq!(walk(&cache), frames);

    // Read back, not recomputed: sample 0's entry, rewritten, is what comes out for it (and
    // for every sample with the same frame bytes).
    let store = a.feature_cache(&cache, &a.weights_sha256);
    let entry = store.entry(&color_digest(&index, &samples[0]).unwrap());
    assert!(entry.exists(), "{}", entry.display());
    let dim = a.dim();
    let planted: Vec<f32> = (0..dim).map(|i| i as f32).collect();
    store.store(&entry, &planted).unwrap();
    assert_eq!(&cached(&a)[..dim], planted.as_slice());
    std::fs::remove_file(&entry).unwrap();
    // Recomputed alone rather than in a batch of 16: the same up to float rounding (the
    // convolutions' sums are grouped by batch).
    let again = cached(&a);
    assert!(
        worst(&again, &before) < 1e-5,
        "a deleted entry is recomputed"
    );
    assert_eq!(walk(&cache), frames);

    // One frame file changes: it misses, the others hit.
    let changed = samples.len() - 1;
    let s = &samples[changed];
    let e = &index.episodes[s.episode as usize];
    let path = e.episode.cameras[e.camera].color[s.frame as usize]
        .1
        .clone();
    let mut image = image::open(&path).unwrap().to_rgb8();
    image.pixels_mut().for_each(|p| p.0 = p.0.map(|c| 255 - c));
    image.save(&path).unwrap();
    let after = cached(&a);
    assert!(
        worst(&after, &fresh(&a)) < 1e-5,
        "the changed frame's features are its new bytes'"
    );
    assert_eq!(walk(&cache), frames + 1, "one new entry");
    for i in 0..samples.len() {
        let (was, is) = (
            &again[i * dim..(i + 1) * dim],
            &after[i * dim..(i + 1) * dim],
        );
        if i == changed {
            assert!(worst(was, is) > 1e-3, "the changed frame");
        } else if color_digest(&index, &samples[i]).unwrap()
            != color_digest(&index, &samples[changed]).unwrap()
        {
            assert_eq!(was, is, "sample {i}: read from the cache");
        }
    }

    // Other weights: entries of their own, and their own features.
    let now = distinct(samples);
    let other = cached(&b);
    assert_eq!(walk(&cache), frames + 1 + now, "a full set of new entries");
    assert_eq!(other, fresh(&b));
    assert_ne!(other, after);
    assert_eq!(
        cached(&a),
        after,
        "the first weights' entries are untouched"
    );
}

#[test]
fn extra_cameras_add_the_same_moments_seen_by_another_camera() {
    let dir = common::temp_dir("human-views");
    let (data, spec) = four_human_episodes(&dir, 16);
    // Mirrored, 60 ms after each frame of the labelled camera: the nearest moment to a frame
    // is the side camera's previous frame, 40 ms earlier (half the 100 ms gap accepted).
    dataset::add_view(&data, SIDE, 60, spec.frames);
    let human = |camera: Option<&str>| IndexOptions {
        camera: camera.map(String::from),
        embodiments: vec![Embodiment::Human],
        ..IndexOptions::default()
    };
    let index = SampleIndex::build(std::slice::from_ref(&data), &human(None)).unwrap();
    let later: Vec<_> = index
        .samples
        .iter()
        .filter(|s| s.frame > 0)
        .copied()
        .collect();
    let (view, moved) = index.in_camera(SIDE, &later).unwrap();
    assert_eq!(moved.len(), later.len());
    for (s, m) in later.iter().zip(&moved) {
        assert_eq!((m.episode, m.label), (s.episode, s.label));
        let own = &index.episodes[s.episode as usize];
        let other = &view.episodes[m.episode as usize];
        assert_eq!(other.episode.cameras[other.camera].serial, SIDE);
        let t_own = own.episode.cameras[own.camera].color[s.frame as usize].0;
        let t_other = other.episode.cameras[other.camera].color[m.frame as usize].0;
        assert_eq!(t_other + 40, t_own, "the nearest moment");
    }
    // A first frame has none within 50 ms (the side camera's first is 60 ms later).
    let error = index
        .in_camera(SIDE, &index.samples)
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("frame 0")
            && error.contains(&format!("camera {SIDE} has no frame within 50 ms")),
        "{error}"
    );

    // Features: the labelled camera's block, then the side camera's, each as a one-camera
    // index of that camera gives them (at the labels' own timestamps, as alignsim writes).
    dataset::add_view(&data, SIDE, 0, spec.frames);
    let index = SampleIndex::build(std::slice::from_ref(&data), &human(None)).unwrap();
    let weights = resnet18_weights(&dir, "resnet18-random", 7);
    let mut config = HumanConfig::default();
    config.backbone.kind = alignsim::run::config::BackboneKind::Resnet18;
    config.backbone.weights = Some(weights.clone());
    config.backbone.image_size = Some(32);
    let one = ImageBackbone::load(&config, 0, &Device::Cpu).unwrap();
    config.backbone.extra_cameras = vec![SIDE.into()];
    config.validate().unwrap();
    let two = ImageBackbone::load(&config, 0, &Device::Cpu).unwrap();
    assert_eq!((one.dim(), two.dim()), (512, 1024));
    let samples = &index.samples[..20];
    let both = two.features(&index, samples, None, |_, _| {}).unwrap();
    let own = one.features(&index, samples, None, |_, _| {}).unwrap();
    let side_index = SampleIndex::build(std::slice::from_ref(&data), &human(Some(SIDE))).unwrap();
    assert_eq!(side_index.samples[..20], index.samples[..20]);
    let side = one
        .features(&side_index, &side_index.samples[..20], None, |_, _| {})
        .unwrap();
    for i in 0..samples.len() {
        assert_eq!(both[i * 1024..i * 1024 + 512], own[i * 512..(i + 1) * 512]);
        assert_eq!(
            both[i * 1024 + 512..(i + 1) * 1024],
            side[i * 512..(i + 1) * 512]
        );
    }
    assert_ne!(own, side, "the mirrored view gives other features");

    // Errors name the camera and what is wrong.
    let error = index
        .in_camera("999", &index.samples)
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("no camera 999") && error.contains(SIDE),
        "{error}"
    );
    let error = index
        .in_camera(dataset::SERIAL, &index.samples)
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("is the camera the samples come from"),
        "{error}"
    );
    dataset::add_view(&data, SIDE, 30, spec.frames - 3);
    let short = SampleIndex::build(std::slice::from_ref(&data), &human(None)).unwrap();
    let error = short
        .in_camera(SIDE, &short.samples)
        .unwrap_err()
        .to_string();
    assert!(
        error.contains(&format!("camera {SIDE} has no frame within 50 ms")),
        "{error}"
    );
    config.backbone.kind = alignsim::run::config::BackboneKind::SmallCnn;
    let error = config.validate().unwrap_err().to_string();
    assert!(error.contains("backbone.extra_cameras"), "{error}");

    // The CLI: the head reads both blocks, and eval sees both cameras again.
    dataset::add_view(&data, SIDE, 0, spec.frames);
    let cfg = dir.join("human.toml");
    std::fs::write(&cfg, CONFIG).unwrap();
    let run = dir.join("run");
    common::assert_success(&train(
        &data,
        &run,
        &cfg,
        &weights,
        2,
        &["--extra-camera", SIDE],
    ));
    let rc = read_json(&run.join("config.json"));
    assert_eq!(rc["sequence"]["head"]["input"], 1024);
    assert_eq!(rc["human"]["backbone"]["extra_cameras"][0], SIDE);
    let test_episodes = read_json(&run.join("split.json"))["test"]
        .as_array()
        .unwrap()
        .len();
    assert!(test_episodes > 0);
    let report = eval_test(&run);
    assert_eq!(
        report["frames"].as_u64(),
        Some((test_episodes * spec.frames) as u64),
        "every test frame predicted from both cameras"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `[backbone] pool = "average_max"`: twice the features, the average block as before, the
/// maximum block never below it (ReLU maps); its own cache entries (a cache filled by the
/// average pool is not read for it, and its entries are read back); refused for end-to-end
/// kinds; `--pool average-max` from the CLI reaches config.json and the head's input.
/// `pool = "grid_2x2"` likewise: four times the features, on a 2 x 2 map the cells
/// themselves, so their mean is the average pool's; its own cache entries; `--pool grid-2x2`.
#[test]
fn other_pools_widen_the_features_with_their_own_cache_entries() {
    use alignsim::model::Pool;
    use alignsim::run::config::BackboneKind;

    let dir = common::temp_dir("human-pool");
    let (data, _) = four_human_episodes(&dir, 12);
    let index = human_index(&data);
    let samples = &index.samples[..10];
    let weights = resnet18_weights(&dir, "resnet18-random", 5);
    let mut config = HumanConfig::default();
    config.backbone.kind = BackboneKind::Resnet18;
    config.backbone.weights = Some(weights.clone());
    // 64 px: a 2 x 2 map, so the maximum is not the average.
    config.backbone.image_size = Some(64);
    let average = ImageBackbone::load(&config, 0, &Device::Cpu).unwrap();
    config.backbone.pool = Pool::AverageMax;
    config.validate().unwrap();
    let both = ImageBackbone::load(&config, 0, &Device::Cpu).unwrap();
    assert_eq!((average.dim(), both.dim()), (512, 1024));

    // One entry per distinct frame file (the fabricated frames repeat).
    let frames: std::collections::BTreeSet<_> = samples
        .iter()
        .map(|s| alignsim::data::features::color_digest(&index, s).unwrap())
        .collect();
    assert!(frames.len() > 2);
    let cache = dir.join("cache");
    let key = (cache.as_path(), average.weights_sha256.as_str());
    let features = |backbone: &ImageBackbone| {
        backbone
            .features(&index, samples, Some(key), |_, _| {})
            .unwrap()
    };
    let a = features(&average);
    assert_eq!(walk(&cache), frames.len());
    let b = features(&both);
    assert_eq!(walk(&cache), 2 * frames.len(), "entries of its own");
    let mut larger = 0;
    for i in 0..samples.len() {
        let (mean, max) = b[i * 1024..(i + 1) * 1024].split_at(512);
        assert_eq!(mean, &a[i * 512..(i + 1) * 512], "the average block");
        for k in 0..512 {
            assert!(max[k] >= mean[k] * (1.0 - 1e-6), "frame {i} channel {k}");
            larger += usize::from(max[k] > mean[k] * 1.01);
        }
    }
    assert!(
        larger > 100,
        "{larger} features have a maximum above their mean"
    );
    let again = features(&both);
    assert_eq!(
        (again, walk(&cache)),
        (b.clone(), 2 * frames.len()),
        "read back"
    );

    config.backbone.pool = Pool::Grid2x2;
    config.validate().unwrap();
    let grid = ImageBackbone::load(&config, 0, &Device::Cpu).unwrap();
    assert_eq!(grid.dim(), 2048);
    let g = features(&grid);
    assert_eq!(walk(&cache), 3 * frames.len(), "entries of its own");
    let mut uneven = 0;
    for i in 0..samples.len() {
        let cells = &g[i * 2048..(i + 1) * 2048];
        for k in 0..512 {
            let four = &cells[4 * k..4 * k + 4];
            let mean = four.iter().map(|&v| f64::from(v)).sum::<f64>() / 4.0;
            let average = f64::from(a[i * 512 + k]);
            assert!(
                (mean - average).abs() <= 1e-5 * average.abs().max(1e-3),
                "frame {i} channel {k}: cells {four:?}, average {average}"
            );
            // Each cell is one map value, so the largest is the average-max pool's maximum.
            let largest = four.iter().copied().fold(f32::MIN, f32::max);
            assert_eq!(largest, b[i * 1024 + 512 + k], "frame {i} channel {k}");
            uneven += usize::from(largest > four.iter().copied().fold(f32::MAX, f32::min));
        }
    }
    assert!(uneven > 100, "{uneven} channels differ between cells");
    config.backbone.pool = Pool::AverageMax;

    config.backbone.kind = BackboneKind::Resnet18Scratch;
    let error = config.validate().unwrap_err().to_string();
    assert!(
        error.contains("backbone.pool = \"average_max\"") && error.contains("frozen"),
        "{error}"
    );
    let toml = dir.join("pool.toml");
    std::fs::write(&toml, "[backbone]\npool = \"max\"\n").unwrap();
    let error = HumanConfig::load(&toml).unwrap_err().to_string();
    assert!(
        error.contains("max") && error.contains("average_max"),
        "{error}"
    );

    let cfg = dir.join("human.toml");
    std::fs::write(&cfg, CONFIG.replace("image_size = 32", "image_size = 64")).unwrap();
    for (flag, name, input) in [
        ("average-max", "average_max", 1024),
        ("grid-2x2", "grid_2x2", 2048),
    ] {
        let run = dir.join(format!("run-{name}"));
        common::assert_success(&train(&data, &run, &cfg, &weights, 2, &["--pool", flag]));
        let rc = read_json(&run.join("config.json"));
        assert_eq!(rc["sequence"]["head"]["input"], input);
        assert_eq!(rc["human"]["backbone"]["pool"], name);
        let report = eval_test(&run);
        assert!(report["frames"].as_u64().unwrap() > 0);
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// `[head] standardize = true` (with `deltas`): the run's model holds the train split's
/// per-feature mean and standard deviation and its frame-to-frame changes' root mean square,
/// recomputed here from the frozen features of the split's train episodes; they never train
/// (the same in every epoch's checkpoint and after a resume); eval runs; refused for an
/// end-to-end backbone.
#[test]
fn standardize_keeps_the_train_splits_statistics_with_the_weights() {
    use alignsim::model::InputNorm;

    let dir = common::temp_dir("human-standardize");
    let (data, _) = four_human_episodes(&dir, 12);
    let weights = resnet18_weights(&dir, "resnet18-random", 6);
    let cfg = dir.join("human.toml");
    std::fs::write(
        &cfg,
        CONFIG.replace(
            "dropout = 0.2",
            "dropout = 0.2\nstandardize = true\ndeltas = true",
        ),
    )
    .unwrap();
    let run = dir.join("run");
    common::assert_success(&train(&data, &run, &cfg, &weights, 2, &[]));
    let rc = read_json(&run.join("config.json"));
    assert_eq!(rc["sequence"]["head"]["standardize"], true);

    // The statistics from scratch: the split's train frames, in index order.
    let (index, train_samples) = common::human_train_samples(&data, &run);
    let mut config = HumanConfig::load(&cfg).unwrap();
    config.backbone.weights = Some(weights.clone());
    let backbone = ImageBackbone::load(&config, 0, &Device::Cpu).unwrap();
    let features = backbone
        .features(&index, &train_samples, None, |_, _| {})
        .unwrap();
    let dim = backbone.dim();
    let n = train_samples.len() as f64;
    let features = features.as_slice();
    let column = |j: usize| (0..train_samples.len()).map(move |k| features[k * dim + j] as f64);
    let mean: Vec<f64> = (0..dim).map(|j| column(j).sum::<f64>() / n).collect();
    let std: Vec<f64> = (0..dim)
        .map(|j| (column(j).map(|x| (x - mean[j]).powi(2)).sum::<f64>() / n).sqrt())
        .collect();
    let rms: Vec<f64> = (0..dim)
        .map(|j| {
            let changes: Vec<f64> = (1..train_samples.len())
                .filter(|&k| train_samples[k].episode == train_samples[k - 1].episode)
                .map(|k| (features[k * dim + j] - features[(k - 1) * dim + j]) as f64)
                .collect();
            (changes.iter().map(|d| d * d).sum::<f64>() / changes.len() as f64).sqrt()
        })
        .collect();
    let floored = |v: &[f64]| -> Vec<f64> {
        let floor = InputNorm::FLOOR * v.iter().sum::<f64>() / v.len() as f64;
        v.iter().map(|s| s.max(floor)).collect()
    };
    // The best model's tensors, or a checkpoint's (named `param.*` beside Adam's moments).
    let stats_in = |path: &Path, prefix: &str| {
        let t = candle_core::safetensors::load(path, &Device::Cpu).unwrap();
        ["input_norm.mean", "input_norm.std", "input_norm.delta_rms"].map(|name| {
            let v = t[&format!("{prefix}{name}")].to_vec1::<f32>().unwrap();
            v.into_iter().map(f64::from).collect::<Vec<f64>>()
        })
    };
    let stats = |path: &Path| stats_in(path, "");
    let last_checkpoint = || {
        let entries = std::fs::read_dir(run.join("checkpoint")).unwrap();
        let paths: Vec<PathBuf> = entries
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "safetensors"))
            .collect();
        assert_eq!(paths.len(), 1, "{paths:?}");
        stats_in(&paths[0], "param.")
    };
    let saved = stats(&run.join("model.safetensors"));
    for (name, got, want) in [
        ("mean", &saved[0], mean),
        ("std", &saved[1], floored(&std)),
        ("delta_rms", &saved[2], floored(&rms)),
    ] {
        assert_eq!(got.len(), dim);
        for j in 0..dim {
            let tolerance = 1e-5 * (1.0 + want[j].abs());
            assert!(
                (got[j] - want[j]).abs() < tolerance,
                "{name}[{j}]: {} vs {}",
                got[j],
                want[j]
            );
        }
    }
    assert!(std.iter().any(|&s| s > 1e-3), "the features vary");
    assert_eq!(last_checkpoint(), saved, "epoch 2 kept the statistics");
    common::assert_success(&train(&data, &run, &cfg, &weights, 3, &["--resume"]));
    assert_eq!(
        read_json(&run.join("checkpoint/state.json"))["epochs_done"],
        3
    );
    assert_eq!(last_checkpoint(), saved, "and so did the resumed epoch 3");
    assert_eq!(stats(&run.join("model.safetensors")), saved);
    assert!(eval_test(&run)["frames"].as_u64().unwrap() > 0);

    let mut e2e = HumanConfig::load(&cfg).unwrap();
    e2e.backbone.kind = alignsim::run::config::BackboneKind::SmallCnn;
    e2e.backbone.image_size = Some(32);
    let error = e2e.validate().unwrap_err().to_string();
    assert!(
        error.contains("head.standardize") && error.contains("frozen"),
        "{error}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn best_by_picks_the_epoch_of_the_named_validation_figure() {
    let dir = common::temp_dir("human-best-by");
    let data = dataset::fabricate(&dir.join("data"), &Spec::default());
    let weights = resnet18_weights(&dir, "resnet18-random", 7);
    let cache = dir.join("cache");
    let mut best_epochs = Vec::new();
    for (best_by, key, lower_is_better) in [
        ("loss", "val_loss", true),
        ("accuracy", "val_accuracy", false),
        ("macro_accuracy", "val_macro_accuracy", false),
    ] {
        let cfg = dir.join(format!("{best_by}.toml"));
        std::fs::write(
            &cfg,
            CONFIG.replace("[train]\n", &format!("[train]\nbest_by = \"{best_by}\"\n")),
        )
        .unwrap();
        let run = dir.join(best_by);
        common::assert_success(&train(
            &data,
            &run,
            &cfg,
            &weights,
            8,
            &["--cache", cache.to_str().unwrap()],
        ));
        let curve = common::curve(&run);
        let figures: Vec<f64> = curve.iter().map(|m| m[key].as_f64().unwrap()).collect();
        // The first epoch with the best figure, and every epoch flagged best improved on all
        // before it.
        let mut expected = 0;
        for (k, &f) in figures.iter().enumerate() {
            let better = if lower_is_better {
                f < figures[expected]
            } else {
                f > figures[expected]
            };
            assert_eq!(
                curve[k]["best"].as_bool().unwrap(),
                k == 0 || better,
                "{best_by}: epoch {}",
                k + 1
            );
            if better {
                expected = k;
            }
        }
        let state = read_json(&run.join("checkpoint/state.json"));
        assert_eq!(state["best_epoch"], expected + 1, "{best_by}: {figures:?}");
        assert_eq!(state["best_val_loss"], curve[expected]["val_loss"]);
        best_epochs.push(expected + 1);
    }
    // The loss falls through all 8 epochs while the accuracy peaks at epoch 7 (deterministic
    // runs), so the choice matters here.
    assert_ne!(best_epochs[0], best_epochs[1], "{best_epochs:?}");
    let cfg = dir.join("bad.toml");
    std::fs::write(&cfg, "[train]\nbest_by = \"f1\"\n").unwrap();
    let error = alignsim::run::config::HumanConfig::load(&cfg)
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("train.best_by")
            && error.contains("`f1`")
            && error.contains("`macro_accuracy`"),
        "{error}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Each row of `f` (motion features after the 512 backbone features `a`) against
/// `data::motion` on the decoded frames: zeros on a stream's first frame, no energy where a
/// frame repeats the one before it, and both kinds present.
fn assert_motion_blocks(index: &SampleIndex, f: &[f32], a: &[f32], m: usize) {
    use alignsim::data::motion;
    let decode =
        |s: &alignsim::data::Sample| alignsim::data::images::color_frame(index, s).unwrap();
    let (w, h) = (dataset::WIDTH as usize, dataset::HEIGHT as usize);
    let samples = &index.samples[..];
    let (mut moved, mut still) = (0, 0);
    for (i, s) in samples.iter().enumerate() {
        let row = &f[i * (512 + m)..(i + 1) * (512 + m)];
        assert_eq!(
            &row[..512],
            &a[i * 512..(i + 1) * 512],
            "the backbone block"
        );
        let cur = decode(s);
        let expected = if s.frame == 0 {
            vec![0.0; m]
        } else {
            let prev = decode(&alignsim::data::Sample {
                frame: s.frame - 1,
                ..*s
            });
            motion::motion_features(Some(&prev.color_rgb), &cur.color_rgb, w, h, 4, 3)
        };
        assert_eq!(&row[512..], expected.as_slice(), "frame {}", s.frame);
        if s.frame > 0 {
            // Energy is every third value; a repeated frame has none anywhere.
            let energy: f32 = row[512..].iter().skip(2).step_by(3).sum();
            if energy > 0.0 {
                moved += 1;
            } else {
                still += 1;
            }
        }
    }
    assert!(moved > 0 && still > 0, "moved {moved}, still {still}");
}

/// With the side camera as an extra view (`data` holds it), each view carries its own motion
/// block from its own stream: the side view's equals what a side-camera index gives alone.
fn assert_each_view_has_its_own_motion(
    data: &Path,
    samples: &[alignsim::data::Sample],
    config: &mut HumanConfig,
    moving: &ImageBackbone,
    m: usize,
) {
    use alignsim::run::config::BackboneKind;
    let index = human_index(data);
    let side_index = SampleIndex::build(
        &[data.to_path_buf()],
        &IndexOptions {
            camera: Some(SIDE.into()),
            ..human_options()
        },
    )
    .unwrap();
    assert_eq!(side_index.samples, index.samples);
    let own = moving.features(&index, samples, None, |_, _| {}).unwrap();
    let side = moving
        .features(&side_index, &side_index.samples, None, |_, _| {})
        .unwrap();
    config.backbone.kind = BackboneKind::Resnet18;
    config.backbone.extra_cameras = vec![SIDE.into()];
    config.validate().unwrap();
    let two = ImageBackbone::load(config, 0, &Device::Cpu).unwrap();
    assert_eq!(two.dim(), 2 * (512 + m));
    let both = two.features(&index, samples, None, |_, _| {}).unwrap();
    let v = 512 + m;
    for i in 0..samples.len() {
        assert_eq!(both[2 * v * i..2 * v * i + v], own[i * v..(i + 1) * v]);
        assert_eq!(
            both[2 * v * i + v..2 * v * (i + 1)],
            side[i * v..(i + 1) * v]
        );
    }
    let motion_of = |f: &[f32]| -> Vec<f32> {
        f.chunks_exact(v)
            .flat_map(|row| row[512..].to_vec())
            .collect()
    };
    assert_ne!(
        motion_of(&own),
        motion_of(&side),
        "the mirrored view moves otherwise"
    );
}

/// `[backbone] motion_grid = [cols, rows]`: each view's backbone features, then its block flow
/// against the previous frame of its stream, exactly as `data::motion` computes it from the
/// decoded frames (zeros on a stream's first frame; zero energy where a frame repeats the one
/// before it); cache entries of their own, keyed by both frames, read back; refused for
/// end-to-end kinds and outside 1-64 cells; `--motion-grid 4x3` reaches config.json, the
/// head's input and eval, and a resume with another grid is refused naming both.
#[test]
fn motion_grid_appends_flow_against_the_previous_frame_with_cache_entries_of_its_own() {
    use alignsim::data::motion;
    use alignsim::run::config::BackboneKind;

    let dir = common::temp_dir("human-motion");
    let (data, spec) = four_human_episodes(&dir, 12);
    let index = human_index(&data);
    let samples = &index.samples[..];
    let weights = resnet18_weights(&dir, "resnet18-random", 5);
    let mut config = HumanConfig::default();
    config.backbone.kind = BackboneKind::Resnet18;
    config.backbone.weights = Some(weights.clone());
    config.backbone.image_size = Some(32);
    let plain = ImageBackbone::load(&config, 0, &Device::Cpu).unwrap();
    config.backbone.motion_grid = Some([4, 3]);
    config.validate().unwrap();
    let moving = ImageBackbone::load(&config, 0, &Device::Cpu).unwrap();
    let m = motion::dim(4, 3);
    assert_eq!((plain.dim(), moving.dim(), m), (512, 512 + 72, 72));

    let cache = dir.join("cache");
    let key = (cache.as_path(), plain.weights_sha256.as_str());
    let a = plain
        .features(&index, samples, Some(key), |_, _| {})
        .unwrap();
    let appearance_entries = walk(&cache);
    let mut reported = Vec::new();
    let f = moving
        .features(&index, samples, Some(key), |done, total| {
            reported.push((done, total))
        })
        .unwrap();
    // 48 samples: 3 appearance batches of 16 and 1 motion batch of 64, counted as one job.
    let expected: Vec<_> = (1..=4).map(|done| (done, 4)).collect();
    assert_eq!(reported, expected, "progress over both passes");
    let digest = |s: &alignsim::data::Sample| alignsim::data::features::color_digest(&index, s);
    let pairs: std::collections::BTreeSet<_> = samples
        .iter()
        .map(|s| {
            let prev = (s.frame > 0).then(|| {
                digest(&alignsim::data::Sample {
                    frame: s.frame - 1,
                    ..*s
                })
                .unwrap()
            });
            (prev, digest(s).unwrap())
        })
        .collect();
    assert_eq!(
        walk(&cache),
        appearance_entries + pairs.len(),
        "one entry per distinct (previous, current) frame pair; the backbone's are reused"
    );
    assert_motion_blocks(&index, &f, &a, m);
    let again = moving
        .features(&index, samples, Some(key), |_, _| {})
        .unwrap();
    assert_eq!(again, f, "read back");
    assert_eq!(walk(&cache), appearance_entries + pairs.len());

    // With an extra camera each view carries its own motion block, from its own stream: the
    // side view's equals what a side-camera index gives alone (mirrored frames, other flow).
    dataset::add_view(&data, SIDE, 0, spec.frames);
    assert_each_view_has_its_own_motion(&data, samples, &mut config, &moving, m);
    config.backbone.extra_cameras.clear();

    config.backbone.motion_grid = Some([0, 3]);
    let error = config.validate().unwrap_err().to_string();
    assert!(
        error.contains("backbone.motion_grid = [0, 3]") && error.contains("1 to 64"),
        "{error}"
    );
    config.backbone.motion_grid = Some([4, 3]);
    config.backbone.kind = BackboneKind::SmallCnn;
    config.backbone.image_size = None;
    config
        .validate()
        .expect("an end-to-end backbone takes motion features too");

    let cfg = dir.join("human.toml");
    std::fs::write(&cfg, CONFIG).unwrap();
    let run = dir.join("run");
    common::assert_success(&train(
        &data,
        &run,
        &cfg,
        &weights,
        2,
        &["--motion-grid", "4x3"],
    ));
    let rc = read_json(&run.join("config.json"));
    assert_eq!(rc["sequence"]["head"]["input"], 512 + 72);
    assert_eq!(
        rc["human"]["backbone"]["motion_grid"],
        serde_json::json!([4, 3])
    );
    let report = eval_test(&run);
    let test_episodes = read_json(&run.join("split.json"))["test"]
        .as_array()
        .unwrap()
        .len();
    assert_eq!(
        report["frames"].as_u64(),
        Some((test_episodes * spec.frames) as u64)
    );
    let output = train(
        &data,
        &run,
        &cfg,
        &weights,
        3,
        &["--resume", "--motion-grid", "2x2"],
    );
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("backbone.motion_grid = [2,2] (the run has [4,3])"),
        "{stderr}"
    );
    let output = train(
        &data,
        &dir.join("bad"),
        &cfg,
        &weights,
        1,
        &["--motion-grid", "4by3"],
    );
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("COLSxROWS") && stderr.contains("4by3"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// The counts of `tools/onset_visibility.py`'s summary that a branch's rows reproduce.
const SUMMARY_COUNTS: [&str; 5] = [
    "right",
    "wrong",
    "first_frames_below",
    "right_below",
    "wrong_below",
];

/// A joint run's predictions file made from a single-branch one: a leading branch column, the
/// rows as human rows, and one robot row of an episode the data folder does not hold.
fn joint_predictions(predictions: &Path, out: &Path) -> PathBuf {
    let mut joint = String::from("branch,");
    for (k, line) in std::fs::read_to_string(predictions)
        .unwrap()
        .lines()
        .enumerate()
    {
        joint += &format!("{}{line}\n", if k == 0 { "" } else { "human," });
    }
    joint += "robot,0,task_0001_user_0001_scene_0001_cfg_0001,0,lifting,grasping\n";
    std::fs::write(out, joint).unwrap();
    out.to_path_buf()
}

/// One first frame of a phase as `tools/onset_visibility.py` reports it: (episode, frame,
/// displacement mm, aperture change mm, displacement px per camera).
type OnsetRow = (String, usize, f64, f64, Vec<f64>);

/// Expected, from the library: the phase's frames over `episodes`, and a row per first frame
/// of the phase (the effector projected through each camera's calibration).
fn first_frame_rows(
    names: &[String],
    episodes: &[alignsim::formats::episode::Episode],
    cameras: &[&str],
    phase: alignsim::vocab::phase::Phase,
) -> (usize, Vec<OnsetRow>) {
    use alignsim::vocab::phase::Phase;
    use nalgebra::Point3;
    let (mut frames, mut rows) = (0, Vec::new());
    for (name, episode) in names.iter().zip(episodes) {
        let (trace, ticks) = episode.trace().unwrap();
        let labels: Vec<Phase> = episode.labels.iter().map(|(_, l)| l.unwrap()).collect();
        assert_eq!(labels.len(), ticks.len(), "{name}");
        frames += labels.iter().filter(|&&l| l == phase).count();
        for i in 1..labels.len() {
            if labels[i] != phase || labels[i - 1] == phase {
                continue;
            }
            let tick = |f: usize| &trace.ticks[ticks[f]];
            let (a, b) = (
                Point3::from(tick(i - 1).effector_position_m),
                Point3::from(tick(i).effector_position_m),
            );
            let px = cameras
                .iter()
                .map(|serial| {
                    let stream = &episode.cameras[episode.camera_index(serial).unwrap()];
                    let (k, pose) = (stream.intrinsics.unwrap(), stream.world_to_camera.unwrap());
                    let (pa, pb) = (
                        k.project(&(pose * a)).unwrap(),
                        k.project(&(pose * b)).unwrap(),
                    );
                    (pb[0] - pa[0]).hypot(pb[1] - pa[1])
                })
                .collect();
            let aperture_mm = (tick(i).aperture_m - tick(i - 1).aperture_m) * 1000.0;
            rows.push((name.clone(), i, (b - a).norm() * 1000.0, aperture_mm, px));
        }
    }
    (frames, rows)
}

/// The tool's JSON against the expected rows of `episodes` episodes, sorted by the better
/// view's displacement.
fn check_onsets(
    json: &serde_json::Value,
    (frames, expected): &(usize, Vec<OnsetRow>),
    episodes: usize,
) {
    let summary = &json["summary"];
    assert_eq!(summary["phase_frames"], *frames);
    assert_eq!(summary["first_frames"], expected.len());
    assert_eq!(summary["episodes"], episodes);
    let rows = json["first_frames"].as_array().unwrap();
    assert_eq!(rows.len(), expected.len());
    for (name, frame, mm, aperture_mm, px) in expected {
        let row = rows
            .iter()
            .find(|r| r["episode"] == name.as_str() && r["frame"] == *frame)
            .unwrap_or_else(|| panic!("{name} frame {frame} missing: {rows:?}"));
        let close = |got: &serde_json::Value, want: f64| {
            let got = got.as_f64().unwrap();
            let tolerance = 1e-6 * want.abs().max(1.0);
            assert!(
                (got - want).abs() <= tolerance,
                "{name} {frame}: {got} vs {want}"
            );
        };
        close(&row["moved_mm"], *mm);
        close(&row["aperture_mm"], *aperture_mm);
        for (c, want) in px.iter().enumerate() {
            close(&row["px"][c], *want);
        }
    }
    // Sorted by the better view's displacement.
    let best: Vec<f64> = rows
        .iter()
        .map(|r| {
            let px = r["px"].as_array().unwrap();
            px.iter().map(|p| p.as_f64().unwrap()).fold(0.0, f64::max)
        })
        .collect();
    assert!(best.windows(2).all(|w| w[0] <= w[1]), "{best:?}");
}

/// `tools/onset_visibility.py` against the library's own reading of the same episodes: each
/// first frame of a phase, its effector displacement and aperture change since the previous
/// frame in millimetres, the displacement in each camera's stored pixels (the episode's
/// calibration, `Intrinsics::project`), and with a predictions file the right and wrong counts.
#[test]
fn onset_visibility_measures_each_first_frame_as_the_library_projects_it() {
    use alignsim::formats::episode::Episode;
    use alignsim::vocab::phase::Phase;

    let Some(python) = common::numpy_python() else {
        return;
    };
    let dir = common::RemovedAfter(common::temp_dir("onset-visibility"));
    let data = dir.join("data");
    common::assert_success(
        &common::alignsim()
            .args(["generate", "--scene", "scenes/tiny.toml", "--episodes", "3"])
            .args(["--seed", "11", "--embodiment", "human", "--out"])
            .arg(&data)
            .output()
            .unwrap(),
    );
    let cameras = ["104122061850", SIDE];
    let mut names: Vec<String> = std::fs::read_dir(&data)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with("_human"))
        .collect();
    names.sort();
    let episodes: Vec<Episode> = names
        .iter()
        .map(|n| Episode::open(&data.join(n)).unwrap())
        .collect();
    let labels_of =
        |e: &Episode| -> Vec<Phase> { e.labels.iter().map(|(_, l)| l.unwrap()).collect() };

    // Expected, from the library: the phase's frames, and per first frame (episode, frame,
    // displacement mm, aperture change mm, displacement px per camera).
    let measure = |phase: Phase| first_frame_rows(&names, &episodes, &cameras, phase);
    let tool = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/onset_visibility.py");
    let tool_output = |extra: &[&str]| {
        std::process::Command::new(&python)
            .arg(&tool)
            .arg("--data")
            .arg(&data)
            .args(extra)
            .output()
            .unwrap()
    };
    let run = |extra: &[&str]| {
        let output = tool_output(extra);
        common::assert_success(&output);
        serde_json::from_slice::<serde_json::Value>(&output.stdout).unwrap()
    };
    let check = |json: &serde_json::Value, expected: &(usize, Vec<OnsetRow>)| {
        check_onsets(json, expected, names.len());
    };

    let lifts = measure(Phase::Lifting);
    assert!(!lifts.1.is_empty(), "the tiny episodes lift");
    // A threshold between the smallest and the largest better-view displacement (above all
    // of them with a single lift), so the counts below it are not all or nothing.
    let best: Vec<f64> = lifts
        .1
        .iter()
        .map(|r| r.4.iter().copied().fold(0.0, f64::max))
        .collect();
    let (lo, hi) = best.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &b| {
        (lo.min(b), hi.max(b))
    });
    let threshold = if best.len() > 1 {
        (lo + hi) / 2.0
    } else {
        hi + 1.0
    };
    let below = |rows: &[f64]| rows.iter().filter(|&&b| b < threshold).count();
    // Predictions: the lift that moved least right (below the threshold wherever two differ),
    // every other first frame wrong.
    let right = (0..best.len())
        .min_by(|&a, &b| best[a].total_cmp(&best[b]))
        .unwrap();
    let mut csv = String::from("root,episode,frame,label,predicted\n");
    for (name, episode) in names.iter().zip(&episodes) {
        for (f, label) in labels_of(episode).into_iter().enumerate() {
            let predicted = match lifts.1.iter().position(|e| &e.0 == name && e.1 == f) {
                Some(k) if k == right => Phase::Lifting,
                Some(_) => Phase::Grasping,
                None => label,
            };
            csv += &format!("0,{name},{f},{},{}\n", label.name(), predicted.name());
        }
    }
    let predictions = dir.join("predictions.csv");
    std::fs::write(&predictions, csv).unwrap();
    let json = run(&[
        "--predictions",
        predictions.to_str().unwrap(),
        "--json",
        "--below-px",
        &threshold.to_string(),
    ]);
    check(&json, &lifts);
    let summary = &json["summary"];
    assert_eq!(summary["right"], 1);
    assert_eq!(summary["wrong"], lifts.1.len() - 1);
    assert_eq!(summary["first_frames_below"], below(&best));
    let right_below = below(&best[right..=right]);
    assert_eq!(summary["right_below"], right_below);
    assert_eq!(summary["wrong_below"], below(&best) - right_below);

    // A joint run's file: a leading branch column, and robot rows of episodes this folder does
    // not hold. It needs --branch; --branch human measures the human rows as above, and a
    // single-branch file refuses --branch.
    let joint_file = joint_predictions(&predictions, &dir.join("joint.csv"));
    let joint_args = ["--predictions", joint_file.to_str().unwrap(), "--json"];
    let refused = tool_output(&joint_args);
    assert!(!refused.status.success());
    let error = String::from_utf8_lossy(&refused.stderr);
    assert!(
        error.contains("pass --branch human or --branch robot"),
        "{error}"
    );
    let threshold_arg = threshold.to_string();
    let human = run(&[
        &joint_args[..],
        &["--branch", "human", "--below-px", &threshold_arg],
    ]
    .concat());
    check(&human, &lifts);
    assert_eq!(human["summary"]["branch"], "human");
    for key in SUMMARY_COUNTS {
        assert_eq!(human["summary"][key], summary[key], "{key}");
    }
    let robot = tool_output(&[&joint_args[..], &["--branch", "robot"]].concat());
    assert!(
        !robot.status.success(),
        "the robot rows' episode is not in this folder"
    );
    let error = String::from_utf8_lossy(&robot.stderr);
    assert!(error.contains("is not in"), "{error}");
    let single = tool_output(&[
        "--predictions",
        predictions.to_str().unwrap(),
        "--branch",
        "human",
    ]);
    assert!(!single.status.success());
    let error = String::from_utf8_lossy(&single.stderr);
    assert!(error.contains("no branch column"), "{error}");
    // Without predictions, --branch picks episodes by name: this folder's are all human.
    check(&run(&["--branch", "human", "--json"]), &lifts);
    assert_eq!(
        run(&["--branch", "robot", "--json"])["summary"]["episodes"],
        0
    );

    // Another phase, over every episode: the grasps, whose first frames close the digits.
    let grasps = measure(Phase::Grasping);
    assert!(
        grasps.1.iter().any(|r| r.3 < 0.0),
        "a grasp's first frame closes the digits"
    );
    check(&run(&["--phase", "grasping", "--json"]), &grasps);

    // A camera the calibration does not have is named.
    let bad = tool_output(&["--camera", "999"]);
    assert!(!bad.status.success());
    let error = String::from_utf8_lossy(&bad.stderr);
    assert!(error.contains("extrinsics.npy: no camera 999"), "{error}");
}

/// Issue 38 item 3: `[backbone] augment = { views = 2 }` (or `--augment-views 2`). The run
/// caches the frozen features of exactly the views `AugmentConfig::draw` names for its seed
/// and train episodes (recomputing them through the library adds no cache entry, while
/// another seed's draws do), records the setting, trains (the loss falls), is deterministic
/// (a second run from the cache writes the same model) and evaluates on clean frames. Out of
/// range fields, an end-to-end backbone and a joint run are refused, each naming the field.
#[test]
fn augmented_views_are_the_drawn_ones_cached_and_trained_on() {
    use alignsim::data::augment::AugmentConfig;

    let dir = common::RemovedAfter(common::temp_dir("human-augment"));
    let (data, _) = four_human_episodes(&dir, 12);
    let weights = resnet18_weights(&dir, "resnet18-random", 6);
    let cfg = dir.join("human.toml");
    std::fs::write(&cfg, CONFIG).unwrap();
    let cache = dir.join("cache");
    let run = dir.join("run");
    let flags = ["--augment-views", "2", "--cache", cache.to_str().unwrap()];
    let output = train(&data, &run, &cfg, &weights, 6, &flags);
    common::assert_success(&output);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("2 augmented views of each train episode"),
        "{stderr}"
    );
    let rc = read_json(&run.join("config.json"));
    assert_eq!(rc["human"]["backbone"]["augment"]["views"], 2);
    let curve = common::curve(&run);
    let loss = |e: &serde_json::Value| e["train_loss"].as_f64().unwrap();
    assert!(loss(curve.last().unwrap()) < loss(&curve[0]), "{curve:?}");

    let (index, train_samples) = common::human_train_samples(&data, &run);
    let mut config = HumanConfig::load(&cfg).unwrap();
    config.backbone.weights = Some(weights.clone());
    let backbone = ImageBackbone::load(&config, 0, &Device::Cpu).unwrap();
    let augment = AugmentConfig {
        views: 2,
        ..AugmentConfig::default()
    };
    let draws = |seed: u64, view: usize| -> Vec<_> {
        train_samples
            .iter()
            .map(|s| {
                let dir = &index.episodes[s.episode as usize].episode.dir;
                augment.draw(seed, &dir.file_name().unwrap().to_string_lossy(), view)
            })
            .collect()
    };
    let identity = backbone.weights_sha256.clone();
    let cached = Some((cache.as_path(), identity.as_str()));
    let before = walk(&cache);
    let clean = backbone
        .features(&index, &train_samples, cached, |_, _| {})
        .unwrap();
    for view in [1, 2] {
        let d = draws(rc["human"]["train"]["seed"].as_u64().unwrap(), view);
        let from_cache = backbone
            .features_augmented(&index, &train_samples, Some(&d), cached, |_, _| {})
            .unwrap();
        let fresh = backbone
            .features_augmented(&index, &train_samples, Some(&d), None, |_, _| {})
            .unwrap();
        assert_eq!(from_cache, fresh, "view {view}");
        assert_ne!(fresh, clean, "view {view} is not the clean frames");
    }
    assert_eq!(walk(&cache), before, "the run cached these views");
    let other = draws(99, 1);
    backbone
        .features_augmented(&index, &train_samples, Some(&other), cached, |_, _| {})
        .unwrap();
    assert!(walk(&cache) > before, "another seed's draws are new");

    let again = dir.join("again");
    common::assert_success(&train(&data, &again, &cfg, &weights, 6, &flags));
    assert_eq!(
        std::fs::read(again.join("model.safetensors")).unwrap(),
        std::fs::read(run.join("model.safetensors")).unwrap()
    );
    assert!(eval_test(&run)["frames"].as_u64().unwrap() > 0);

    let mut bad = config.clone();
    bad.backbone.augment = AugmentConfig {
        min_scale: 1.5,
        ..augment.clone()
    };
    let error = bad.validate().unwrap_err().to_string();
    assert!(error.contains("backbone.augment.min_scale"), "{error}");
    bad.backbone.augment = augment.clone();
    bad.backbone.kind = alignsim::run::config::BackboneKind::SmallCnn;
    let error = bad.validate().unwrap_err().to_string();
    assert!(error.contains("backbone.augment.views"), "{error}");
    let mut joint = alignsim::run::config::JointConfig::default();
    joint.robot.frames_run = Some(dir.join("frames-run"));
    joint.human.backbone.augment = augment;
    let error = joint.validate().unwrap_err().to_string();
    assert!(
        error.contains("human.backbone.augment") && error.contains("init_human"),
        "{error}"
    );
}
