//! Issue 12, compact storage: `generate --video` writes per camera an H.264 `color.mp4` and a
//! two-plane `depth.mp4` (RH20T's raw-release encoding) with `timestamps.npy`; the episode
//! reader decodes them frame by frame; the depth error each episode's metadata records is the
//! error a reader sees.
#![cfg(feature = "render")]

use crate::common;

use std::path::Path;

use alignsim::FrameSampling;
use alignsim::data::SampleIndex;
use alignsim::data::index::IndexOptions;
use alignsim::formats::episode::read::stored_frame_bytes;
use alignsim::formats::episode::write::DepthVideoError;
use alignsim::formats::episode::{Dataset, FrameSource, ImageFormat, layout};
use alignsim::generate::{self, GenerateOptions};

fn options(format: ImageFormat) -> GenerateOptions {
    common::tiny_job(1, 3, format, FrameSampling::default())
}

#[test]
fn video_episodes_read_back_within_the_depth_error_they_record() {
    let root = common::temp_dir("video");
    let (exact_dir, video_dir) = (root.join("png"), root.join("mp4"));
    // Lossless PNG colour is the reference the video is measured against.
    generate::generate(&exact_dir, &options(ImageFormat::Png), &|_| {}).unwrap();
    generate::generate(&video_dir, &options(ImageFormat::Mp4), &|_| {}).unwrap();
    // Deterministic like the image layout: one worker writes the same bytes (the manifest
    // holds every file's SHA-256).
    let mut one_worker = options(ImageFormat::Mp4);
    one_worker.workers = 1;
    generate::generate(&root.join("mp4-1"), &one_worker, &|_| {}).unwrap();
    assert_eq!(
        std::fs::read(video_dir.join(layout::MANIFEST_FILE)).unwrap(),
        std::fs::read(root.join("mp4-1").join(layout::MANIFEST_FILE)).unwrap()
    );
    let (exact_bytes, video_bytes) = (
        alignsim::vocab::fsio::dir_bytes(&exact_dir),
        alignsim::vocab::fsio::dir_bytes(&video_dir),
    );
    println!("PNG layout {exact_bytes} bytes, video layout {video_bytes} bytes");
    assert!(
        video_bytes * 3 < exact_bytes,
        "{video_bytes} bytes of video against {exact_bytes} of PNG"
    );

    let exact = Dataset::open(&exact_dir).unwrap();
    let video = Dataset::open(&video_dir).unwrap();
    assert_eq!(video.episodes.len(), 2);
    let mut psnr_worst = f64::INFINITY;
    for (name, _) in &video.episodes {
        let a = exact.open_episode(name).unwrap();
        let b = video.open_episode(name).unwrap();
        assert_eq!(a.labels, b.labels, "{name}");
        let recorded: std::collections::BTreeMap<String, DepthVideoError> =
            serde_json::from_value(b.metadata["alignsim"]["video"]["depth_error"].clone()).unwrap();
        assert_eq!(
            b.metadata["alignsim"]["video"]["depth_qp"],
            serde_json::json!(0)
        );
        for (c, stream) in b.cameras.iter().enumerate() {
            let dir = b.dir.join(layout::camera_dir(&stream.serial));
            assert!(
                matches!(stream.source, FrameSource::Video { .. }),
                "{name}: {}",
                stream.serial
            );
            assert!(!dir.join("color").exists() && !dir.join("depth").exists());
            assert_eq!(stream.color.len(), a.cameras[c].color.len());
            assert_eq!(
                stream.color.iter().map(|(t, _)| *t).collect::<Vec<_>>(),
                a.cameras[c]
                    .color
                    .iter()
                    .map(|(t, _)| *t)
                    .collect::<Vec<_>>()
            );
            let frames = stream.color.len();
            let mut measured = DepthVideoError::default();
            let (mut squared, mut values) = (0.0f64, 0usize);
            let units = layout::depth_units_per_m(&stream.serial);
            // Backwards: every request jumps back, so each decodes from its key frame.
            let mut backwards = Vec::new();
            for k in (0..frames).rev() {
                let fa = a.frame(c, k).unwrap();
                let fb = b.frame(c, k).unwrap();
                backwards.push((fb.color_rgb.clone(), fb.depth_m.clone()));
                assert_eq!((fa.width, fa.height), (fb.width, fb.height));
                assert_eq!(
                    (fa.timestamp_ms, fa.label, fa.tcp),
                    (fb.timestamp_ms, fb.label, fb.tcp)
                );
                for (x, y) in fa.color_rgb.iter().zip(&fb.color_rgb) {
                    squared += (f64::from(*x) - f64::from(*y)).powi(2);
                }
                values += fa.color_rgb.len();
                for (x, y) in fa.depth_m.iter().zip(&fb.depth_m) {
                    let e = ((f64::from(*x) - f64::from(*y)) * units).round().abs() as u32;
                    measured.pixels += 1;
                    measured.exact += u64::from(e == 0);
                    measured.within_1_unit += u64::from(e <= 1);
                    measured.over_255_units += u64::from(e > 255);
                    measured.max_units = measured.max_units.max(e);
                }
            }
            // The writer's own measurement is exactly what a reader gets.
            assert_eq!(
                measured, recorded[&stream.serial],
                "{name}: {}",
                stream.serial
            );
            // The bound: at this scene's 96x54 a larger share of pixels lies on edges than at
            // 640x360 (where 0.01-0.09 % are over 255 units off).
            let share = |n: u64| n as f64 / measured.pixels as f64;
            assert!(share(measured.exact) > 0.95, "{measured:?}");
            assert!(share(measured.within_1_unit) > 0.99, "{measured:?}");
            assert!(share(measured.over_255_units) < 0.01, "{measured:?}");
            assert!(measured.max_units < 1024, "{measured:?}");
            let psnr = 10.0 * (255.0f64.powi(2) * values as f64 / squared).log10();
            psnr_worst = psnr_worst.min(psnr);
            // In order, frame by frame, gives the same pictures as jumping back each time.
            backwards.reverse();
            for (k, (color, depth)) in backwards.iter().enumerate() {
                let forward = b.frame(c, k).unwrap();
                assert_eq!(&forward.color_rgb, color, "{name}: frame {k}");
                assert_eq!(&forward.depth_m, depth, "{name}: frame {k}");
            }
            // Content-addressed caches see one key per frame, not one per video.
            let path = &stream.color[0].1;
            assert_eq!(path, &stream.color[1].1);
            assert_ne!(
                stored_frame_bytes(path, 0).unwrap(),
                stored_frame_bytes(path, 1).unwrap()
            );
            assert_eq!(
                stored_frame_bytes(path, 1).unwrap(),
                stored_frame_bytes(path, 1).unwrap()
            );
        }
    }
    println!("worst colour PSNR against lossless PNG: {psnr_worst:.1} dB");

    // The learning side indexes both layouts alike: every frame, robot frames with depth.
    let build =
        |dir: &Path| SampleIndex::build(&[dir.to_path_buf()], &IndexOptions::default()).unwrap();
    let (from_png, from_mp4) = (build(&exact_dir), build(&video_dir));
    assert_eq!(from_png.samples, from_mp4.samples);
    assert_eq!(from_mp4.without_depth, 0);
    assert!(!from_mp4.samples.is_empty());
    assert!(psnr_worst > 33.0, "colour PSNR {psnr_worst:.1} dB");

    // The manifest lists the videos with their hashes: inspect finds nothing wrong.
    let out = common::alignsim()
        .args(["inspect", video_dir.to_str().unwrap(), "--json"])
        .output()
        .unwrap();
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!("{e}: {}", String::from_utf8_lossy(&out.stderr));
    });
    assert_eq!(report["problems"], serde_json::json!([]), "{report}");
    let manifest = std::fs::read_to_string(video_dir.join(layout::MANIFEST_FILE)).unwrap();
    assert!(manifest.contains("cam_104122061850/color.mp4"));
    assert!(manifest.contains("\"image_format\": \"mp4\""), "{manifest}");
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn video_needs_even_sizes_and_excludes_an_image_format() {
    let mut tree = common::tree("tiny");
    *common::at(&mut tree, "cameras.0.width") = 95.into();
    *common::at(&mut tree, "cameras.0.cx") = 47.5.into();
    let mut odd = options(ImageFormat::Mp4);
    odd.scene = common::parse(&tree).unwrap();
    let dir = common::temp_dir("video-odd");
    let err = generate::generate(&dir, &odd, &|_| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("--video") && err.contains("95x54") && err.contains("even"),
        "{err}"
    );
    assert!(!dir.join(layout::MANIFEST_FILE).exists());

    let out = common::alignsim()
        .args([
            "generate",
            "--scene",
            "scenes/tiny.toml",
            "--out",
            dir.to_str().unwrap(),
            "--video",
            "--image-format",
            "png",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("--video") && stderr.contains("--image-format"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
