//! Factories shared by the integration tests: the shipped scenes, and variants of them made by
//! editing the TOML tree, so every variant goes through the real parser and validator.

#![allow(dead_code)]

pub mod dataset;
pub mod joint;
pub mod rh20t;
pub mod torch;

use std::path::{Path, PathBuf};
use std::process::Command;

use alignsim::Scene;
use alignsim::scene::SceneError;

pub fn scene_path(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenes")
        .join(format!("{name}.toml"))
}

pub fn load(name: &str) -> Scene {
    Scene::load(&scene_path(name)).unwrap_or_else(|e| panic!("shipped scene {name}: {e}"))
}

/// The TOML tree of a shipped scene.
pub fn tree(name: &str) -> toml::Table {
    let text = std::fs::read_to_string(scene_path(name)).expect("shipped scene is readable");
    text.parse().expect("shipped scene is TOML")
}

/// Walks a dotted path (`target.spawn.center_m`) to a mutable value; numeric parts index arrays.
pub fn at<'a>(table: &'a mut toml::Table, path: &str) -> &'a mut toml::Value {
    let mut parts = path.split('.');
    let first = parts.next().expect("non-empty path");
    let mut value = table
        .get_mut(first)
        .unwrap_or_else(|| panic!("no field {first}"));
    for part in parts {
        value = match part.parse::<usize>() {
            Ok(index) => &mut value.as_array_mut().expect("array")[index],
            Err(_) => value
                .get_mut(part)
                .unwrap_or_else(|| panic!("no field {part} in {path}")),
        };
    }
    value
}

pub fn parse(table: &toml::Table) -> Result<Scene, SceneError> {
    Scene::parse(&toml::to_string(table).expect("tree serialises"))
}

/// The default scene with its target made a `shape` of the given radius and height ranges.
pub fn round_target(shape: &str, radius_m: [f64; 2], height_m: Option<[f64; 2]>) -> Scene {
    let mut tree = tree("pick_place");
    let target = at(&mut tree, "target").as_table_mut().unwrap();
    target.remove("size_m");
    target.insert("shape".into(), shape.into());
    let range = |r: [f64; 2]| toml::Value::Array(vec![r[0].into(), r[1].into()]);
    target.insert("radius_m".into(), range(radius_m));
    if let Some(h) = height_m {
        target.insert("height_m".into(), range(h));
    }
    parse(&tree).unwrap()
}

/// The `alignsim` binary, run from the repository root.
pub fn alignsim() -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_alignsim"));
    command.current_dir(env!("CARGO_MANIFEST_DIR"));
    command
}

/// A fresh, empty-to-be temporary folder unique to this test process.
pub fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("alignsim-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    dir
}

/// A folder removed when the guard drops, unless the test is panicking: a failed test keeps
/// its files for inspection.
pub struct RemovedAfter(pub PathBuf);

impl std::ops::Deref for RemovedAfter {
    type Target = PathBuf;
    fn deref(&self) -> &PathBuf {
        &self.0
    }
}

impl Drop for RemovedAfter {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            std::fs::remove_dir_all(&self.0).ok();
        }
    }
}

/// A run's metrics.jsonl without the wall-clock field: what must not change on resume.
pub fn curve(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            v.as_object_mut().unwrap().remove("seconds");
            v
        })
        .collect()
}

/// The human sample index of `data` and the train samples of a human run's `split.json`, in
/// index order (the order `train human` holds them in).
pub fn human_train_samples(
    data: &Path,
    run: &Path,
) -> (alignsim::data::SampleIndex, Vec<alignsim::data::Sample>) {
    use alignsim::data::{SampleIndex, Split, SplitName, index::IndexOptions};
    let index = SampleIndex::build(
        std::slice::from_ref(&data.to_path_buf()),
        &IndexOptions {
            embodiments: vec![alignsim::scene::Embodiment::Human],
            ..IndexOptions::default()
        },
    )
    .unwrap();
    let split: Split =
        serde_json::from_str(&std::fs::read_to_string(run.join("split.json")).unwrap()).unwrap();
    let train = index.samples_of(&split.episodes_in(&index, SplitName::Train).unwrap());
    (index, train)
}

/// Panics with the command's stderr unless it succeeded.
pub fn assert_success(output: &std::process::Output) {
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
}

/// Checks `RUN/report.md`: every image it links exists, decodes as a PNG of a readable size
/// and is not blank; returns the report's text and the linked paths.
pub fn assert_report(run: &Path) -> (String, Vec<PathBuf>) {
    let text = std::fs::read_to_string(run.join("report.md")).unwrap();
    let mut linked = Vec::new();
    for part in text.split("](").skip(1) {
        let target = &part[..part.find(')').expect("closed link")];
        let path = run.join(target);
        let image = image::open(&path)
            .unwrap_or_else(|e| panic!("{} does not decode: {e}", path.display()))
            .to_rgb8();
        assert!(
            image.width() >= 800 && image.height() >= 500,
            "{}: {}x{}",
            path.display(),
            image.width(),
            image.height()
        );
        let distinct: std::collections::BTreeSet<[u8; 3]> =
            image.pixels().step_by(7).map(|p| p.0).collect();
        assert!(distinct.len() > 8, "{} looks blank", path.display());
        linked.push(path);
    }
    (text, linked)
}

/// The one way a test skips: a missing prerequisite (a python, a venv, the shared data, a
/// fetched checkpoint) is printed with its reason and recorded in
/// `target/tmp/skipped-tests.txt` (tools/test.sh counts them), and is a failure under
/// `CI=true`, where tools/setup.sh must have installed everything.
pub fn skip(test: &str, reason: &str) {
    assert!(
        std::env::var("CI").as_deref() != Ok("true"),
        "{test}: cannot skip under CI=true: {reason}"
    );
    println!("skipped {test}: {reason}");
    let log = Path::new(env!("CARGO_TARGET_TMPDIR")).join("skipped-tests.txt");
    let line = format!("{test}: {}\n", reason.replace('\n', " "));
    use std::io::Write;
    if let Ok(mut f) = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log)
    {
        let _ = f.write_all(line.as_bytes());
    }
}

/// The shared RH20T phase labels (`../shared/data/rh20t_phase_labels`, beside a checkout and
/// in CI), or a [`skip`].
pub fn shared_label_dir(test: &str) -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/rh20t_phase_labels");
    if dir.is_dir() {
        return Some(dir);
    }
    skip(
        test,
        &format!("{} not found (the shared RH20T labels)", dir.display()),
    );
    None
}

/// A python3 that can import numpy; `None` (with a printed reason) without one, which under
/// CI=true is a failure (tools/setup.sh installs python3-numpy).
pub fn numpy_python() -> Option<String> {
    for candidate in ["python3", "/usr/bin/python3"] {
        let ok = Command::new(candidate)
            .args(["-c", "import numpy"])
            .output()
            .map(|o| o.status.success())
            .unwrap_or(false);
        if ok {
            return Some(candidate.to_string());
        }
    }
    skip("numpy_python", "no python3 with numpy (run tools/setup.sh)");
    None
}

/// The major version of a python's NumPy.
pub fn numpy_major(python: &str) -> Option<u32> {
    let out = Command::new(python)
        .args(["-c", "import numpy; print(numpy.__version__.split('.')[0])"])
        .output()
        .ok()?;
    String::from_utf8_lossy(&out.stdout).trim().parse().ok()
}

/// A python with the other NumPy major version than `python`'s, from the cached venv that
/// tools/numpy_venv.sh makes (pip, PyPI); `None` with a printed reason where it cannot be made.
pub fn other_numpy_python(python: &str) -> Option<String> {
    let other = if numpy_major(python)? >= 2 { 1 } else { 2 };
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/numpy_venv.sh");
    match Command::new(&script).arg(other.to_string()).output() {
        Ok(out) if out.status.success() => {
            Some(String::from_utf8_lossy(&out.stdout).trim().to_string())
        }
        Ok(out) => {
            skip(
                &format!("NumPy {other}.x"),
                &format!(
                    "tools/numpy_venv.sh failed: {}",
                    String::from_utf8_lossy(&out.stderr)
                ),
            );
            None
        }
        Err(e) => {
            skip(
                &format!("NumPy {other}.x"),
                &format!("cannot run {}: {e}", script.display()),
            );
            None
        }
    }
}

/// A generation job on the `tiny` scene: `episodes` pairs, both embodiments, two workers.
#[cfg(feature = "render")]
pub fn tiny_job(
    episodes: u64,
    seed: u64,
    format: alignsim::formats::episode::ImageFormat,
    sampling: alignsim::FrameSampling,
) -> alignsim::generate::GenerateOptions {
    let text = std::fs::read(scene_path("tiny")).expect("shipped scene is readable");
    alignsim::generate::GenerateOptions {
        scene_file: "scenes/tiny.toml".into(),
        scene_sha256: alignsim::formats::episode::manifest::sha256_hex(&text),
        scene: load("tiny"),
        episodes,
        seed,
        embodiments: alignsim::Embodiment::ALL.to_vec(),
        workers: 2,
        shard: None,
        resume: false,
        image_format: format,
        sampling,
        retry_failed: false,
    }
}
