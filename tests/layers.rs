//! The layering rules of ARCHITECTURE.md, checked on the sources: the reader and the learning
//! side never reach into rendering or generation (so `--no-default-features` builds them), and
//! CLI-only crates are used by the binary alone.

use std::path::{Path, PathBuf};

fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            sources(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

fn src() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src")
}

/// Lines of code (not comments) of a file that mention `needle`.
fn uses(path: &Path, needle: &str) -> Vec<String> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .filter(|l| !l.trim_start().starts_with("//") && l.contains(needle))
        .map(str::to_string)
        .collect()
}

#[test]
fn the_reader_and_the_learning_side_do_not_depend_on_rendering() {
    let mut files = Vec::new();
    for module in [
        "episode", "geometry", "data", "model", "train", "eval", "npy", "rh20t",
    ] {
        sources(&src().join(module), &mut files);
    }
    files.push(src().join("rgbd.rs"));
    files.push(src().join("fsio.rs"));
    files.push(src().join("video.rs"));
    files.push(src().join("sensor.rs"));
    assert!(files.len() > 20);
    for file in &files {
        for needle in ["crate::render", "crate::generate", "wgpu", "crate::cli"] {
            let found = uses(file, needle);
            assert!(
                found.is_empty(),
                "{} uses {needle}: {found:?}",
                file.display()
            );
        }
    }
}

#[test]
fn cli_only_crates_stay_in_the_binary() {
    let mut files = Vec::new();
    sources(&src(), &mut files);
    let cli = src().join("cli");
    let library: Vec<&PathBuf> = files
        .iter()
        .filter(|f| !f.starts_with(&cli) && !f.ends_with("main.rs"))
        .collect();
    assert!(library.len() > 30);
    for file in library {
        for needle in ["anyhow", "clap", "indicatif", "tracing_subscriber"] {
            let found = uses(file, needle);
            assert!(
                found.is_empty(),
                "{} uses {needle}: {found:?}",
                file.display()
            );
        }
    }
}

#[test]
fn the_episode_format_sits_below_the_rh20t_reader() {
    let mut files = Vec::new();
    sources(&src().join("episode"), &mut files);
    sources(&src().join("npy"), &mut files);
    files.push(src().join("video.rs"));
    files.push(src().join("sensor.rs"));
    for file in &files {
        for needle in ["crate::rh20t", "crate::data", "crate::train"] {
            let found = uses(file, needle);
            assert!(
                found.is_empty(),
                "{} uses {needle}: {found:?}",
                file.display()
            );
        }
    }
}
