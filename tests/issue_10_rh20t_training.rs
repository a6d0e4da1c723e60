//! Issue 10: `--data rh20t:ROOT[:labels=DIR][:camera=SERIAL]` next to synthetic `--data DIR` in
//! training and evaluation, with `--mix` weights that the sampler honours.

use crate::common;

use std::path::{Path, PathBuf};

use alignsim::data::index::IndexOptions;
use alignsim::data::sampler::{epoch_order_mixed, mixed_order};
use alignsim::data::{DataSource, SampleIndex, SamplerKind};
use alignsim::vocab::phase::Phase;
use common::dataset::{self, Spec};
use common::rh20t as fixture;
use rand::SeedableRng;

fn rh20t_spec(root: &Path) -> PathBuf {
    PathBuf::from(format!("rh20t:{}", root.display()))
}

#[test]
fn an_rh20t_source_indexes_like_the_same_folder_and_records_its_spec() {
    let dir = common::temp_dir("rh20t-index");
    let spec = Spec {
        episodes: 4,
        frames: 8,
        human: true,
        users: vec![2],
    };
    let synthetic = dataset::fabricate(&dir.join("a"), &spec);
    let real = dataset::fabricate(&dir.join("b"), &spec);
    let plain =
        SampleIndex::build(&[synthetic.clone(), real.clone()], &IndexOptions::default()).unwrap();
    let mixed =
        SampleIndex::build(&[synthetic, rh20t_spec(&real)], &IndexOptions::default()).unwrap();
    assert_eq!(plain.samples, mixed.samples);
    assert_eq!(plain.episodes.len(), mixed.episodes.len());
    let kinds = mixed.kinds_of(&mixed.samples);
    let half = mixed.samples.len() / 2;
    assert!(kinds[..half].iter().all(|&k| k == 0) && kinds[half..].iter().all(|&k| k == 1));
    let recorded = mixed.roots[1].path.to_string_lossy().to_string();
    assert!(recorded.starts_with("rh20t:/"), "{recorded}");
    assert_eq!(
        DataSource::parse(&mixed.roots[1].path).unwrap().root(),
        real.canonicalize().unwrap()
    );
    for (a, b) in plain.episodes.iter().zip(&mixed.episodes) {
        for k in 0..a.episode.frame_count() {
            assert_eq!(
                a.episode.frame(a.camera, k).unwrap(),
                b.episode.frame(b.camera, k).unwrap()
            );
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn robot_frames_without_depth_are_skipped_and_failed_demos_left_out() {
    let Some(py) = common::numpy_python() else {
        return;
    };
    let dir = common::temp_dir("rh20t-index-fixture");
    let (root, labels) = fixture::build(&dir, &py);
    let spec = PathBuf::from(format!(
        "rh20t:{}:labels={}:camera={}",
        root.display(),
        labels.display(),
        fixture::CAM_A
    ));
    // The raw-release human scene must be extracted first: the error says how.
    let err = SampleIndex::build(&[spec], &IndexOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("rh20t extract") && err.contains(fixture::HUMAN),
        "{err}"
    );
    let extracted = dir.join("extracted");
    alignsim::formats::rh20t::extract::extract(&root, None, &extracted, &mut |_, _, _| {}).unwrap();
    let spec = PathBuf::from(format!(
        "rh20t:{}:labels={}:camera={}",
        extracted.display(),
        labels.display(),
        fixture::CAM_A
    ));
    let index = SampleIndex::build(&[spec], &IndexOptions::default()).unwrap();
    let names: Vec<&str> = index.episodes.iter().map(|e| e.name.as_str()).collect();
    assert_eq!(names, [fixture::ROBOT, fixture::HUMAN, fixture::BROKEN]);
    let per_episode = |e: u32| index.samples.iter().filter(|s| s.episode == e).count();
    // Robot: 8 frames, one blank label, one without depth (skipped: the robot models need it).
    assert_eq!((per_episode(0), per_episode(1), per_episode(2)), (6, 8, 0));
    assert_eq!(index.without_depth, 1);
    assert!(
        !index
            .samples
            .iter()
            .any(|s| s.episode == 0 && s.frame == fixture::NO_DEPTH_FRAME as u32)
    );
    assert!(index.problems.iter().any(|p| p.reason.contains("rating 1")));
    // include_failed keeps the failed demonstration.
    let spec = PathBuf::from(format!("rh20t:{}:include_failed", extracted.display()));
    let index = SampleIndex::build(&[spec], &IndexOptions::default()).unwrap();
    assert!(index.episodes.iter().any(|e| e.name == fixture::FAILED));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn mixed_sampling_follows_the_weights() {
    // 100 items of kind 0, 10 of kind 1: weights 1 : 3 give kind 1 three quarters of draws.
    let kinds: Vec<usize> = (0..110).map(|i| usize::from(i >= 100)).collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let order = mixed_order(&kinds, &[1.0, 3.0], 40_000, &mut rng);
    let share = order.iter().filter(|&&i| kinds[i] == 1).count() as f64 / order.len() as f64;
    assert!((share - 0.75).abs() < 0.01, "{share}");
    // Every item of a kind is drawn about equally often.
    let mut counts = [0usize; 110];
    for &i in &order {
        counts[i] += 1;
    }
    assert!(
        counts[100..].iter().all(|&c| (2700..3300).contains(&c)),
        "{:?}",
        &counts[100..]
    );
    // A zero weight never draws its kind; a kind absent from the data is ignored.
    let order = mixed_order(&kinds, &[0.0, 1.0], 1000, &mut rng);
    assert!(order.iter().all(|&i| kinds[i] == 1));
    assert!(
        mixed_order(&kinds[..100], &[1.0, 5.0], 10, &mut rng)
            .iter()
            .all(|&i| i < 100)
    );

    // Balanced within a kind: kind 1's single 'grasping' sample gets half of kind 1's draws.
    let samples: Vec<alignsim::data::Sample> = (0..110)
        .map(|i| alignsim::data::Sample {
            episode: 0,
            frame: i,
            label: if i == 109 {
                Phase::Grasping
            } else {
                Phase::Reaching
            },
        })
        .collect();
    let order = epoch_order_mixed(
        &samples,
        &kinds,
        &[1.0, 1.0],
        SamplerKind::Balanced,
        Some(20_000),
        1,
        1,
    );
    let grasping = order.iter().filter(|&&i| i == 109).count() as f64 / order.len() as f64;
    assert!((grasping - 0.25).abs() < 0.015, "{grasping}");
    // Deterministic per (seed, epoch).
    assert_eq!(
        order,
        epoch_order_mixed(
            &samples,
            &kinds,
            &[1.0, 1.0],
            SamplerKind::Balanced,
            Some(20_000),
            1,
            1
        )
    );
}

#[test]
fn train_and_eval_take_rh20t_next_to_synthetic_data_with_a_mix() {
    let dir = common::temp_dir("rh20t-train");
    let synthetic = dataset::fabricate(
        &dir.join("a"),
        &Spec {
            episodes: 6,
            frames: 8,
            human: false,
            users: vec![1, 2],
        },
    );
    let real = dataset::fabricate(
        &dir.join("b"),
        &Spec {
            episodes: 4,
            frames: 8,
            human: false,
            users: vec![3, 4],
        },
    );
    let config = dir.join("tiny.toml");
    std::fs::write(&config, dataset::TINY_ROBOT_CONFIG).unwrap();
    let run = dir.join("run");
    let output = common::alignsim()
        .args(["train", "robot", "--data"])
        .arg(&synthetic)
        .arg("--data")
        .arg(rh20t_spec(&real))
        .args([
            "--mix",
            "rh20t=1,synthetic=0.5",
            "--epochs",
            "2",
            "--split-by",
            "user",
        ])
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    common::assert_success(&output);
    let split: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("split.json")).unwrap()).unwrap();
    assert!(
        split["roots"][1]["path"]
            .as_str()
            .unwrap()
            .starts_with("rh20t:/")
    );
    let recorded: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(recorded["robot"]["data"]["mix"]["synthetic"], 0.5);
    let output = common::alignsim()
        .args(["eval", "--run"])
        .arg(&run)
        .arg("--data")
        .arg(&synthetic)
        .arg("--data")
        .arg(rh20t_spec(&real))
        .args(["--json"])
        .output()
        .unwrap();
    common::assert_success(&output);
    // A bad spec and a bad mix are named.
    let output = common::alignsim()
        .args(["train", "robot", "--data", "rh20t:/x:colour=1", "--out"])
        .arg(dir.join("bad"))
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&output.stderr).contains("colour=1"));
    let output = common::alignsim()
        .args(["train", "robot", "--data"])
        .arg(&synthetic)
        .args(["--mix", "real=1", "--out"])
        .arg(dir.join("bad"))
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&output.stderr).contains("real=1"));
    assert!(!dir.join("bad").exists());
    std::fs::remove_dir_all(&dir).ok();
}
