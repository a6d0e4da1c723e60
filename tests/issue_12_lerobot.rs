//! Issue 12: `alignsim export lerobot` writes a LeRobot v3.0 dataset that an independent reader
//! (pyarrow + pandas: `tools/check_lerobot.py`) finds complete and self-consistent, and whose
//! contents are the episodes' own: phase labels, TCP, subtask spans, lossless depth, colour
//! video within codec tolerance, every episode starting at its video span; and that
//! `alignsim import lerobot` gives those episodes back.
#![cfg(feature = "render")]

use crate::common;

use std::path::Path;
use std::process::Command;

use alignsim::FrameSampling;
use alignsim::formats::episode::manifest::sha256_hex;
use alignsim::formats::episode::{CameraStream, Dataset, Decode, Episode, ImageFormat, layout};
use alignsim::formats::video::VideoFrames;
use alignsim::generate::{self, GenerateOptions};

fn options(sampling: FrameSampling) -> GenerateOptions {
    common::tiny_job(2, 5, ImageFormat::Jpg, sampling)
}

/// The python of tools/pyarrow_venv.sh; `None` (a printed skip) only outside CI.
fn pyarrow_python() -> Option<String> {
    let out = Command::new("bash")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/pyarrow_venv.sh"))
        .output()
        .expect("bash runs");
    if out.status.success() {
        return Some(String::from_utf8_lossy(&out.stdout).trim().to_string());
    }
    let reason = format!(
        "tools/pyarrow_venv.sh failed (no PyPI?): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    common::skip("pyarrow_python", &reason);
    None
}

fn export(dir: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    common::alignsim()
        .args(["export", "lerobot", dir.to_str().unwrap(), "--out"])
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

/// The first frame's depth PNG of every camera is the encoding of the source depth.
fn assert_first_depth_is_lossless(first: &Episode, found: &serde_json::Value) {
    for stream in &first.cameras {
        let frame = first
            .decode(
                first.camera_index(&stream.serial).unwrap(),
                0,
                Decode::DepthOnly,
            )
            .unwrap();
        let units = layout::depth_units_per_m(&stream.serial);
        let depth: Vec<u16> = frame
            .depth_m
            .iter()
            .map(|&z| (f64::from(z) * units).round() as u16)
            .collect();
        let png = alignsim::vocab::rgbd::depth_png(&depth, frame.width, frame.height).unwrap();
        assert_eq!(
            found["first_depth_png_sha256"][format!("observation.depth.{}", stream.serial)],
            serde_json::json!(sha256_hex(&png))
        );
    }
}

/// Each camera's video holds all `frames` frames in episode order; the second episode's first
/// frame is at its from_timestamp (`first_length` frames in) and looks like the source frame.
fn assert_videos_hold_every_frame(
    out: &Path,
    dataset: &Dataset,
    found: &serde_json::Value,
    (frames, first_length, fps): (usize, usize, f64),
) {
    let first = dataset.open_episode(&dataset.episodes[0].0).unwrap();
    for stream in &first.cameras {
        let key = format!("observation.images.{}", stream.serial);
        let path = out.join(format!("videos/{key}/chunk-000/file-000.mp4"));
        let mut video = VideoFrames::open(&path).unwrap();
        assert_eq!(video.len(), frames);
        let from = found["video_from_timestamps"][&key].as_array().unwrap();
        let e = 1;
        let at = (from[e].as_f64().unwrap() * fps).round() as usize;
        assert_eq!(at, first_length);
        let episode = dataset.open_episode(&dataset.episodes[e].0).unwrap();
        let source = episode
            .decode(
                episode.camera_index(&stream.serial).unwrap(),
                0,
                Decode::ColorOnly,
            )
            .unwrap();
        let decoded = video.frame(at, true).unwrap();
        let squared: f64 = source
            .color_rgb
            .iter()
            .zip(&decoded.rgb)
            .map(|(a, b)| (f64::from(*a) - f64::from(*b)).powi(2))
            .sum();
        let psnr = 10.0 * (255.0f64.powi(2) * source.color_rgb.len() as f64 / squared).log10();
        assert!(psnr > 30.0, "{key}: episode {e} frame 0 at {psnr:.1} dB");
    }
}

#[test]
fn export_is_complete_for_an_independent_reader_and_holds_the_episodes() {
    let Some(python) = pyarrow_python() else {
        return;
    };
    let root = common::temp_dir("lerobot");
    let dir = root.join("episodes");
    generate::generate(&dir, &options(FrameSampling::default()), &|_| {}).unwrap();
    let out = root.join("lerobot");
    let run = export(&dir, &out, &[]);
    common::assert_success(&run);
    assert!(!root.join("lerobot.partial").exists());

    let check = Command::new(&python)
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/check_lerobot.py"))
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        check.status.success(),
        "the independent reader found problems:\n{}",
        String::from_utf8_lossy(&check.stderr)
    );
    let found: serde_json::Value = serde_json::from_slice(&check.stdout).unwrap();

    // What the source episodes hold, in the export's order (folder names sorted).
    let dataset = Dataset::open(&dir).unwrap();
    let mut phases = Vec::new();
    let mut lengths = Vec::new();
    let mut subtasks = Vec::new();
    for (e, (name, parsed)) in dataset.episodes.iter().enumerate() {
        let episode = dataset.open_episode(name).unwrap();
        // Provenance: which episode, whose, its seed (all 64 bits) and success.
        let provenance = &found["episode_provenance"][e];
        assert_eq!(provenance["episode"], serde_json::json!(name));
        assert_eq!(
            provenance["embodiment"],
            serde_json::json!(if parsed.human { "human" } else { "robot" })
        );
        assert_eq!(
            provenance["seed"],
            episode.metadata["alignsim"]["episode_seed"]
        );
        assert_eq!(
            provenance["success"],
            episode.metadata["alignsim"]["success"]
        );
        let labels: Vec<usize> = episode
            .labels
            .iter()
            .map(|(_, l)| l.unwrap().index())
            .collect();
        let mut starts = vec![0];
        for k in 1..labels.len() {
            if labels[k] != labels[k - 1] {
                starts.push(k);
            }
        }
        subtasks.push(starts);
        lengths.push(labels.len());
        phases.extend(labels);
    }
    assert_eq!(found["episodes"], serde_json::json!(dataset.episodes.len()));
    assert_eq!(found["frames"], serde_json::json!(phases.len()));
    // The scene's frame rate (tiny: 20 frames/s), from the first episode's frame gap.
    let first = dataset.open_episode(&dataset.episodes[0].0).unwrap();
    let fps = (1000.0 / (first.labels[1].0 - first.labels[0].0) as f64).round();
    assert_eq!(found["fps"], serde_json::json!(fps as u32));
    assert_eq!(found["row_groups"], serde_json::json!(lengths));
    assert_eq!(found["phase_index"], serde_json::json!(phases));
    for (e, starts) in subtasks.iter().enumerate() {
        assert_eq!(found["subtasks"][e]["starts"], serde_json::json!(starts));
    }
    assert_eq!(
        found["tasks"],
        serde_json::json!([alignsim::formats::lerobot::TASK])
    );

    // The first episode's state is its trace's TCP (in RH20T's axes, as tcp_base.npy) and
    // opening at the frame ticks.
    let (trace, ticks) = first.trace().unwrap();
    for k in 0..3 {
        let r = &trace.ticks[ticks[k]];
        let tcp = alignsim::scene::camera::rh20t_tcp(&r.effector_pose());
        let (p, q) = (tcp.translation.vector, tcp.rotation);
        let want = [p.x, p.y, p.z, q.w, q.i, q.j, q.k, r.aperture_m];
        for (got, want) in found["state_first_rows"][k]
            .as_array()
            .unwrap()
            .iter()
            .zip(want)
        {
            assert!(
                (got.as_f64().unwrap() - want).abs() < 1e-6,
                "{got} vs {want}"
            );
        }
    }

    // Depth is lossless: the first frame's PNG is the encoding of the source depth.
    assert_first_depth_is_lossless(&first, &found);

    // Each camera's video holds every frame in episode order; an episode's first frame is
    // at its from_timestamp and looks like the source frame.
    assert_videos_hold_every_frame(&out, &dataset, &found, (phases.len(), lengths[0], fps));

    // Refusals: an existing folder, an unknown camera, uneven frame times.
    let again = export(&dir, &out, &[]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("already exists"));
    let unknown = export(&dir, &root.join("other"), &["--cameras", "123"]);
    let stderr = String::from_utf8_lossy(&unknown.stderr);
    assert!(stderr.contains("no camera 123"), "{stderr}");
    assert!(!root.join("other").exists() && !root.join("other.partial").exists());
    // A frame file gone from the last episode: the export fails there, naming the frame, and
    // leaves neither the output nor its partial folder.
    let last = dataset
        .open_episode(&dataset.episodes.last().unwrap().0)
        .unwrap();
    std::fs::remove_file(&last.cameras[0].color[1].1).unwrap();
    let broken = export(&dir, &root.join("broken"), &[]);
    let stderr = String::from_utf8_lossy(&broken.stderr);
    assert!(!broken.status.success());
    let missing = last.cameras[0].color[1].0.to_string();
    assert!(
        stderr.contains(&format!("first missing: {missing}")),
        "{stderr}"
    );
    assert!(!root.join("broken").exists() && !root.join("broken.partial").exists());
    let dense = root.join("dense");
    let mut sampling = FrameSampling::default();
    sampling.factors[alignsim::Phase::Grasping.index()] = 2.0;
    generate::generate(&dense, &options(sampling), &|_| {}).unwrap();
    let uneven = export(&dense, &root.join("dense-lr"), &[]);
    let stderr = String::from_utf8_lossy(&uneven.stderr);
    assert!(stderr.contains("--oversample"), "{stderr}");
    std::fs::remove_dir_all(&root).ok();
}

/// PSNR (dB) of one RGB8 image against another.
fn psnr(a: &[u8], b: &[u8]) -> f64 {
    let squared: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (f64::from(*x) - f64::from(*y)).powi(2))
        .sum();
    10.0 * (255.0f64.powi(2) * a.len() as f64 / squared.max(1e-9)).log10()
}

fn import(lrdir: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    common::alignsim()
        .args(["import", "lerobot", lrdir.to_str().unwrap(), "--out"])
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

/// A quaternion and its negation are one rotation: compare x y z and the rotation.
fn same_pose(a: &[f64; 7], b: &[f64; 7]) -> bool {
    let sign = if a[3..].iter().zip(&b[3..]).map(|(x, y)| x * y).sum::<f64>() < 0.0 {
        -1.0
    } else {
        1.0
    };
    (0..7).all(|i| (a[i] - if i >= 3 { sign * b[i] } else { b[i] }).abs() < 1e-6)
}

/// One camera of a source episode against its import: intrinsics and pose within 1e-9, the
/// same joins (TCP, gripper), depth exact and colour nearest its own source frame; returns the
/// worst colour PSNR of the frames compared.
fn assert_same_camera(
    name: &str,
    (a, b): (&Episode, &Episode),
    (ca, cb): (&CameraStream, &CameraStream),
) -> f64 {
    let mut worst = f64::INFINITY;
    assert_eq!(ca.serial, cb.serial);
    let (ka, kb) = (ca.intrinsics.unwrap(), cb.intrinsics.unwrap());
    assert_eq!((ka.width, ka.height), (kb.width, kb.height));
    for (x, y) in [
        (ka.fx, kb.fx),
        (ka.fy, kb.fy),
        (ka.cx, kb.cx),
        (ka.cy, kb.cy),
    ] {
        assert!((x - y).abs() < 1e-9, "{name} {}: {x} vs {y}", ca.serial);
    }
    let (pa, pb) = (ca.world_to_camera.unwrap(), cb.world_to_camera.unwrap());
    assert!((pa.to_homogeneous() - pb.to_homogeneous()).abs().max() < 1e-9);
    assert_eq!(ca.joins.len(), cb.joins.len());
    for (ja, jb) in ca.joins.iter().zip(&cb.joins) {
        assert!(
            same_pose(&ja.tcp.unwrap(), &jb.tcp.unwrap()),
            "{name}: {ja:?} {jb:?}"
        );
        match (ja.gripper_width_mm, jb.gripper_width_mm) {
            (Some(x), Some(y)) => assert!((x - y).abs() < 1e-2, "{x} vs {y} mm"),
            (None, None) => {}
            other => panic!("{name}: gripper {other:?}"),
        }
    }
    let c = a.camera_index(&ca.serial).unwrap();
    for k in [0, a.frame_count() / 2, a.frame_count() - 1] {
        let fa = a.decode(c, k, Decode::Both).unwrap();
        let fb = b.decode(c, k, Decode::Both).unwrap();
        assert_eq!(fa.depth_m, fb.depth_m, "{name} {} frame {k}", ca.serial);
        let own = psnr(&fa.color_rgb, &fb.color_rgb);
        worst = worst.min(own);
        // Its own frame, not a neighbour (a neighbour alone can pass a PSNR bound):
        // where a neighbour differs from it by more than the codec's loss, the frame
        // read back is nearer its own source.
        for j in [k.wrapping_sub(1), k + 1] {
            if let Ok(next) = a.decode(c, j, Decode::ColorOnly)
                && psnr(&next.color_rgb, &fa.color_rgb) < own - 3.0
            {
                let to_neighbour = psnr(&next.color_rgb, &fb.color_rgb);
                assert!(own > to_neighbour, "{name} frame {k}: {own} {to_neighbour}");
            }
        }
    }
    worst
}

#[test]
fn import_gives_back_the_exported_episodes_and_reads_other_label_sources() {
    let Some(python) = pyarrow_python() else {
        return;
    };
    let root = common::temp_dir("lerobot-import");
    let dir = root.join("episodes");
    generate::generate(&dir, &options(FrameSampling::default()), &|_| {}).unwrap();
    let lrdir = root.join("lerobot");
    let run = export(&dir, &lrdir, &["--language"]);
    common::assert_success(&run);

    // The language rows, as pyarrow reads them: one subtask per phase run, from its start.
    let check = Command::new(&python)
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/check_lerobot.py"))
        .arg(&lrdir)
        .output()
        .unwrap();
    assert!(
        check.status.success(),
        "{}",
        String::from_utf8_lossy(&check.stderr)
    );
    let found: serde_json::Value = serde_json::from_slice(&check.stdout).unwrap();
    let fps = found["fps"].as_f64().unwrap();
    for (e, subtasks) in found["subtasks"].as_array().unwrap().iter().enumerate() {
        let rows = found["language_subtasks"][e].as_array().unwrap();
        assert_eq!(rows.len(), subtasks["names"].as_array().unwrap().len());
        for (k, row) in rows.iter().enumerate() {
            assert_eq!(row[0], subtasks["names"][k]);
            let start = subtasks["starts"][k].as_f64().unwrap();
            assert!((row[1].as_f64().unwrap() - start / fps).abs() < 1e-5);
        }
    }

    let back = root.join("back");
    let run = import(&lrdir, &back, &[]);
    common::assert_success(&run);
    assert!(!root.join("back.partial").exists());
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(stdout.contains("labels from phase_index"), "{stdout}");

    // The same episodes, labels and timestamps, cameras (intrinsics and poses), joins (TCP in
    // each camera's frame, gripper width) and frames: depth exact, colour within the codec's
    // loss.
    let source = Dataset::open(&dir).unwrap();
    let imported = Dataset::open(&back).unwrap();
    assert_eq!(source.episodes, imported.episodes);
    let mut worst_psnr = f64::INFINITY;
    for (name, _) in &source.episodes {
        let a = source.open_episode(name).unwrap();
        let b = imported.open_episode(name).unwrap();
        b.check_frames().unwrap();
        assert_eq!(a.labels, b.labels, "{name}");
        assert_eq!(
            a.metadata["alignsim"]["episode_seed"],
            b.metadata["alignsim"]["episode_seed"]
        );
        assert_eq!(a.cameras.len(), b.cameras.len());
        for (ca, cb) in a.cameras.iter().zip(&b.cameras) {
            worst_psnr = worst_psnr.min(assert_same_camera(name, (&a, &b), (ca, cb)));
        }
    }
    assert!(worst_psnr > 30.0, "colour at {worst_psnr:.1} dB");
    // The learning side indexes the same labelled frames (robot ones with depth).
    let options = alignsim::data::index::IndexOptions::default();
    let a = alignsim::data::SampleIndex::build(std::slice::from_ref(&dir), &options).unwrap();
    let b = alignsim::data::SampleIndex::build(std::slice::from_ref(&back), &options).unwrap();
    assert_eq!(
        (a.samples.len(), a.without_depth),
        (b.samples.len(), b.without_depth)
    );
    assert_eq!(b.unlabelled, 0);
    // inspect reads the folder as an import, not as an unfinished job.
    let inspect = common::alignsim()
        .arg("inspect")
        .arg(&back)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&inspect.stdout);
    assert!(text.contains("imported from LeRobot"), "{text}");
    assert!(!text.contains("problem"), "{text}");

    // Other label sources: without phase_index the subtask columns give the same labels;
    // without those too, the language rows do. pyarrow rewrites the export.
    let strip = |drop_subtasks: bool, to: &Path| {
        let script = r#"
import json, shutil, sys, pyarrow.parquet as pq
src, dst, drop_subtasks = sys.argv[1], sys.argv[2], sys.argv[3] == "1"
shutil.copytree(src, dst)
info = json.load(open(f"{dst}/meta/info.json"))
del info["features"]["phase_index"]
json.dump(info, open(f"{dst}/meta/info.json", "w"))
for path in __import__("glob").glob(f"{dst}/data/*/*.parquet"):
    pq.write_table(pq.read_table(path).drop_columns(["phase_index"]), path)
if drop_subtasks:
    for path in __import__("glob").glob(f"{dst}/meta/episodes/*/*.parquet"):
        t = pq.read_table(path)
        pq.write_table(t.drop_columns([c for c in t.column_names if c.startswith("subtask_")]), path)
"#;
        let out = Command::new(&python)
            .args(["-c", script])
            .arg(&lrdir)
            .arg(to)
            .arg(if drop_subtasks { "1" } else { "0" })
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    for (drop_subtasks, expected) in [(false, "subtask columns"), (true, "language_persistent")] {
        let stripped = root.join(format!("stripped-{drop_subtasks}"));
        strip(drop_subtasks, &stripped);
        let again = root.join(format!("again-{drop_subtasks}"));
        let run = import(&stripped, &again, &["--image-format", "jpg"]);
        common::assert_success(&run);
        assert!(String::from_utf8_lossy(&run.stdout).contains(&format!("labels from {expected}")));
        let again = Dataset::open(&again).unwrap();
        for (name, _) in &source.episodes {
            let a = source.open_episode(name).unwrap();
            assert_eq!(
                a.labels,
                again.open_episode(name).unwrap().labels,
                "{expected}: {name}"
            );
        }
    }

    // Refusals: an existing output, an older format, a codec other than H.264; none leaves a
    // partial folder.
    let exists = import(&lrdir, &back, &[]);
    assert!(String::from_utf8_lossy(&exists.stderr).contains("already exists"));
    let old = root.join("old");
    strip(false, &old);
    let info_path = old.join("meta/info.json");
    let text = std::fs::read_to_string(&info_path).unwrap();
    std::fs::write(&info_path, text.replace("\"v3.0\"", "\"v2.1\"")).unwrap();
    let refused = import(&old, &root.join("old-back"), &[]);
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(stderr.contains("codebase_version `v2.1`"), "{stderr}");
    std::fs::write(&info_path, text.replace("\"h264\"", "\"av1\"")).unwrap();
    let video = old.join(format!(
        "videos/observation.images.{}/chunk-000/file-000.mp4",
        layout::OVERHEAD_SERIAL
    ));
    std::fs::write(&video, b"not a video").unwrap();
    let refused = import(&old, &root.join("old-back"), &[]);
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(
        stderr.contains("only H.264 is read") && stderr.contains("av1"),
        "{stderr}"
    );
    assert!(!root.join("old-back").exists() && !root.join("old-back.partial").exists());
    std::fs::remove_dir_all(&root).ok();
}

/// `--data lerobot:LRDIR`: the dataset is read through a content-addressed import in the cache
/// folder. The first use imports (and says so), later uses reuse it, a changed file imports
/// afresh, and training reads the same samples as from the episode folder itself.
#[test]
fn data_lerobot_reads_a_dataset_through_a_cached_import() {
    use alignsim::data::{SampleIndex, index::IndexOptions};
    let root = common::RemovedAfter(common::temp_dir("lerobot-data"));
    let dir = root.join("episodes");
    let job = common::tiny_job(4, 5, ImageFormat::Jpg, FrameSampling::default());
    generate::generate(&dir, &job, &|_| {}).unwrap();
    let lrdir = root.join("lerobot");
    let run = export(&dir, &lrdir, &[]);
    common::assert_success(&run);

    let cache = root.join("cache");
    let first = alignsim::formats::lerobot::cached_import(&lrdir, &cache, &|_, _| {}).unwrap();
    assert_eq!(first.imported.as_ref().map(|s| s.episodes), Some(8));
    let again = alignsim::formats::lerobot::cached_import(&lrdir, &cache, &|_, _| {}).unwrap();
    assert!(again.imported.is_none());
    assert_eq!(
        (&again.folder, &again.digest),
        (&first.folder, &first.digest)
    );
    // The same labelled frames, episode by episode, as the folder the export came from.
    let options = IndexOptions::default();
    let a = SampleIndex::build(std::slice::from_ref(&dir), &options).unwrap();
    let b = SampleIndex::build(std::slice::from_ref(&first.folder), &options).unwrap();
    let labels = |index: &SampleIndex| -> Vec<(String, u32, alignsim::vocab::phase::Phase)> {
        index
            .samples
            .iter()
            .map(|s| {
                (
                    index.episodes[s.episode as usize].name.clone(),
                    s.frame,
                    s.label,
                )
            })
            .collect()
    };
    assert_eq!(labels(&a), labels(&b));

    // Through the CLI, with the cache above: reused, and the run records the lerobot: source.
    let train = |data: &Path, out: &Path| {
        common::alignsim()
            .env("ALIGNSIM_CACHE", &cache)
            .args([
                "train",
                "human",
                "--backbone",
                "small-cnn",
                "--epochs",
                "1",
                "--data",
            ])
            .arg(format!("lerobot:{}", data.display()))
            .arg("--out")
            .arg(out)
            .output()
            .unwrap()
    };
    let out = train(&lrdir, &root.join("run"));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(!stderr.contains("imported"), "{stderr}");
    let config = std::fs::read_to_string(root.join("run/config.json")).unwrap();
    let recorded = format!("lerobot:{}", lrdir.canonicalize().unwrap().display());
    assert!(config.contains(&recorded), "{config}");
    // A changed file is another dataset: imported afresh, into its own folder.
    let changed = root.join("lerobot-changed");
    let copy = Command::new("cp")
        .arg("-r")
        .arg(&lrdir)
        .arg(&changed)
        .status()
        .unwrap();
    assert!(copy.success());
    let info = changed.join("meta/info.json");
    let text = std::fs::read_to_string(&info).unwrap();
    std::fs::write(&info, format!("{text}\n")).unwrap();
    let out = train(&changed, &root.join("run-changed"));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("imported 8 episodes"), "{stderr}");
    let mut folders: Vec<String> = std::fs::read_dir(cache.join("lerobot"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .collect();
    folders.sort();
    assert_eq!(folders.len(), 2, "{folders:?}");
    assert!(folders.iter().all(|f| f.len() == 32), "{folders:?}");

    // Not a LeRobot dataset: the error names the folder and what is missing.
    let out = train(&dir, &root.join("run-bad"));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("no meta/info.json"), "{stderr}");
    assert!(!root.join("run-bad").exists());
}
