//! A factory for tiny RH20T-layout datasets written directly (no physics, no renderer), so the
//! learning side is tested without Vulkan. Each frame's class decides where a box stands on a
//! tilted table plane, so a model can learn the labels from the voxels.

use std::path::{Path, PathBuf};

use alignsim::formats::npy::{self, Array, Value};
use alignsim::vocab::phase::Phase;

pub const SERIAL: &str = "104122061850";
pub const WIDTH: u32 = 64;
pub const HEIGHT: u32 = 36;
/// Paper intrinsics scaled to 64 px wide.
pub const FX: f64 = 454.24841 * 0.1;
pub const FY: f64 = 453.82758 * 0.1;
pub const CX: f64 = 320.31549 * 0.1;
pub const CY: f64 = 175.66505 * 0.1;

/// What to fabricate.
#[derive(Clone, Debug)]
pub struct Spec {
    pub episodes: usize,
    pub frames: usize,
    /// Also write a `_human` twin of every episode.
    pub human: bool,
    /// User id of episode e: `users[e % users.len()]`.
    pub users: Vec<u32>,
}

impl Default for Spec {
    fn default() -> Spec {
        Spec {
            episodes: 10,
            frames: 16,
            human: true,
            users: vec![1],
        }
    }
}

/// The label of frame f: the eight phases in turn, two frames each.
pub fn label(frame: usize) -> Phase {
    Phase::ALL[(frame / 2) % Phase::COUNT]
}

/// Depth (m) and colour of pixel (u, v) of a frame of class `class`, episode `episode`.
fn pixel(u: u32, v: u32, class: usize, episode: usize) -> (f32, [u8; 3]) {
    let table = 1.0 + 0.3 * f64::from(v) / f64::from(HEIGHT);
    let box_u = 4 + 7 * class as u32;
    let in_box = (box_u..box_u + 6).contains(&u) && (12..22).contains(&v);
    if in_box {
        (0.9, [200, 40 + 20 * class as u8, 30])
    } else {
        let shade = 120 + ((u + v + episode as u32) % 7) as u8 * 5;
        (table as f32, [shade, shade, shade - 20])
    }
}

fn write(path: &Path, bytes: &[u8]) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, bytes).unwrap();
}

pub fn episode_name(e: usize, user: u32, human: bool) -> String {
    format!(
        "task_0004_user_{user:04}_scene_{:04}_cfg_0001{}",
        e + 1,
        if human { "_human" } else { "" }
    )
}

/// Writes the dataset under `root` and returns it.
const CALIB: &str = "1700000000000";

/// Writes the calibration's intrinsics (the paper's, for every one of `serials`).
fn write_intrinsics(root: &Path, serials: &[&str]) {
    let scale = 1280.0 / f64::from(WIDTH);
    let k = vec![
        FX * scale,
        0.0,
        CX * scale,
        0.0,
        0.0,
        FY * scale,
        CY * scale,
        0.0,
        0.0,
        0.0,
        1.0,
        0.0,
    ];
    let intrinsics = Value::dict(
        serials
            .iter()
            .map(|&s| (s, Value::Array(Array::f64(vec![3, 4], k.clone())))),
    );
    write(
        &root.join("calib").join(CALIB).join("intrinsics.npy"),
        &npy::write_object(&intrinsics),
    );
}

/// Ten episode pairs (robot and human) of 16 frames, one user, in `dir/data`.
pub fn ten_pairs(dir: &Path) -> PathBuf {
    fabricate(
        &dir.join("data"),
        &Spec {
            episodes: 10,
            frames: 16,
            human: true,
            users: vec![1],
        },
    )
}

pub fn fabricate(root: &Path, spec: &Spec) -> PathBuf {
    std::fs::remove_dir_all(root).ok();
    let calib = CALIB;
    write_intrinsics(root, &[SERIAL]);
    for e in 0..spec.episodes {
        let user = spec.users[e % spec.users.len()];
        for human in [false, true] {
            if human && !spec.human {
                continue;
            }
            let dir = root.join(episode_name(e, user, human));
            write(
                &dir.join("metadata.json"),
                format!("{{\"calib\": {calib}}}").as_bytes(),
            );
            let start =
                1_700_000_000_000u64 + e as u64 * 3_600_000 + if human { 1_800_000 } else { 0 };
            let stamps: Vec<u64> = (0..spec.frames as u64).map(|f| start + 100 * f).collect();
            let mut labels = String::from("Timestamp,ID\n");
            let cam = dir.join(format!("cam_{SERIAL}"));
            for (f, &ts) in stamps.iter().enumerate() {
                let class = label(f).index();
                labels.push_str(&format!("{ts},{}\n", label(f).name()));
                let mut color = image::RgbImage::new(WIDTH, HEIGHT);
                let mut depth =
                    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::new(WIDTH, HEIGHT);
                for v in 0..HEIGHT {
                    for u in 0..WIDTH {
                        let (z, c) = pixel(u, v, class, e);
                        color.put_pixel(u, v, image::Rgb(c));
                        depth.put_pixel(u, v, image::Luma([(z * 1000.0).round() as u16]));
                    }
                }
                std::fs::create_dir_all(cam.join("color")).unwrap();
                std::fs::create_dir_all(cam.join("depth")).unwrap();
                color
                    .save(cam.join("color").join(format!("{ts}.png")))
                    .unwrap();
                depth
                    .save(cam.join("depth").join(format!("{ts}.png")))
                    .unwrap();
            }
            write(&dir.join("labels.csv"), labels.as_bytes());
            let list = Value::List(stamps.iter().map(|&t| Value::Int(t as i64)).collect());
            let timestamps = Value::dict([("color", list.clone()), ("depth", list)]);
            write(&cam.join("timestamps.npy"), &npy::write_object(&timestamps));
        }
    }
    root.to_path_buf()
}

/// Adds camera `serial` to every episode of a fabricated dataset: the first `frames` frames of
/// the fabricated camera, mirrored left to right, each stamped `offset_ms` later.
pub fn add_view(root: &Path, serial: &str, offset_ms: u64, frames: usize) {
    write_intrinsics(root, &[SERIAL, serial]);
    for entry in std::fs::read_dir(root).unwrap() {
        let dir = entry.unwrap().path();
        if !dir
            .file_name()
            .unwrap()
            .to_string_lossy()
            .starts_with("task_")
        {
            continue;
        }
        let from = dir.join(format!("cam_{SERIAL}"));
        let to = dir.join(format!("cam_{serial}"));
        std::fs::remove_dir_all(&to).ok();
        let mut stamps: Vec<u64> = std::fs::read_dir(from.join("color"))
            .unwrap()
            .map(|e| {
                let name = e.unwrap().file_name().to_string_lossy().into_owned();
                name.trim_end_matches(".png").parse().unwrap()
            })
            .collect();
        stamps.sort_unstable();
        stamps.truncate(frames);
        std::fs::create_dir_all(to.join("color")).unwrap();
        std::fs::create_dir_all(to.join("depth")).unwrap();
        for &ts in &stamps {
            let color = image::open(from.join("color").join(format!("{ts}.png"))).unwrap();
            image::imageops::flip_horizontal(&color.to_rgb8())
                .save(to.join("color").join(format!("{}.png", ts + offset_ms)))
                .unwrap();
            std::fs::copy(
                from.join("depth").join(format!("{ts}.png")),
                to.join("depth").join(format!("{}.png", ts + offset_ms)),
            )
            .unwrap();
        }
        let list = Value::List(
            stamps
                .iter()
                .map(|&t| Value::Int((t + offset_ms) as i64))
                .collect(),
        );
        let timestamps = Value::dict([("color", list.clone()), ("depth", list)]);
        write(&to.join("timestamps.npy"), &npy::write_object(&timestamps));
    }
}

/// A robot run small enough for the test suite over these datasets (8^3 voxels, width 32).
pub const TINY_ROBOT_CONFIG: &str = r#"
[model]
width = 32
latents = 8
heads = 2
hidden = 32

[inputs.voxels]
bounds_min_m = [-0.8, -0.5, 0.6]
bounds_max_m = [0.8, 0.5, 1.6]
cells = 8

[train]
batch_size = 8
samples_per_epoch = 48
early_stopping_patience = 100
optimizer = { lr = 0.003 }
"#;
