//! rerun recordings of episodes (`alignsim view`, feature `rerun`): per frame each camera's
//! pinhole, colour and depth image and back-projected point cloud, the TCP as a transform and
//! as scalars, the gripper width, the phase label as a state timeline; with a joint run, both
//! heads' class probabilities and the pair's alignment trace.
//!
//! ```text
//! <robot|human>/world                      the table marker's frame (z up)
//! <robot|human>/world/cam_<serial>         camera pose (Transform3D) + Pinhole
//!     .../cam_<serial>/color               JPEG (EncodedImage)
//!     .../cam_<serial>/depth               EncodedDepthImage (16-bit PNG, `meter` units per m)
//! <robot|human>/world/points/<serial>      Points3D in the world frame (every N-th point)
//! <robot|human>/world/tcp                  Transform3D (RH20T's TCP axes)
//! <robot|human>/tcp/{x_m, y_m, z_m}, gripper_width_mm   Scalars
//! <robot|human>/phase                      StateChange (labels.csv), on change
//! <robot|human>/probability/<phase>        Scalars (with a run), predicted_phase StateChange
//! alignment/{human_frame, robot_frame, expected_agreement}   Scalars on `alignment_step`
//! ```
//! Timelines: `frame` (the episode's frame index) and `time` (seconds from its first frame), so
//! a robot episode and its human twin play side by side.

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, UnitQuaternion};
use re_sdk::{RecordingStream, RecordingStreamBuilder};
use re_sdk_types::archetypes::{
    EncodedDepthImage, EncodedImage, Pinhole, Points3D, Scalars, StateChange, Transform3D,
    ViewCoordinates,
};
use re_sdk_types::components::{Color, MediaType};
use re_sdk_types::datatypes::Quaternion;

use crate::formats::episode::{Dataset, Decode, Episode, EpisodeError, layout};
use crate::geometry::{DepthView, back_project};
use crate::train::TrainError;
use crate::vocab::phase::Phase;

#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    #[error(transparent)]
    Episode(#[from] EpisodeError),
    #[error(transparent)]
    Train(#[from] TrainError),
    #[error("rerun: {0}")]
    Rerun(String),
    #[error("{0}")]
    Invalid(String),
}

fn rerun_error(e: impl std::fmt::Display) -> ViewError {
    ViewError::Rerun(e.to_string())
}

/// What to record.
#[derive(Clone, Debug, Default)]
pub struct ViewOptions {
    /// An episode folder name (robot or human); its twin is recorded too. `None`: the first
    /// episode (and its twin).
    pub episode: Option<String>,
    /// A joint run whose predictions (and alignment) to add.
    pub run: Option<PathBuf>,
    /// Camera serials (empty: all).
    pub cameras: Vec<String>,
    /// Every N-th back-projected point is logged (1: all).
    pub point_stride: usize,
    /// Feature cache of the run's frozen models (as `eval --cache`).
    pub cache: Option<PathBuf>,
}

/// What a recording holds.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ViewSummary {
    pub episodes: Vec<String>,
    pub frames: usize,
    pub cameras: Vec<String>,
    pub predictions: bool,
    pub bytes: u64,
}

fn quaternion(q: &UnitQuaternion<f64>) -> Quaternion {
    Quaternion::from_wxyz([q.w as f32, q.i as f32, q.j as f32, q.k as f32])
}

fn transform(pose: &Isometry3<f64>) -> Transform3D {
    let t = pose.translation.vector;
    Transform3D::from_translation([t.x as f32, t.y as f32, t.z as f32])
        .with_quaternion(quaternion(&pose.rotation))
}

/// A pose from the 7-vector the reader joins (x y z qw qx qy qz).
fn pose7(v: &[f64; 7]) -> Isometry3<f64> {
    Isometry3::from_parts(
        nalgebra::Translation3::new(v[0], v[1], v[2]),
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(v[3], v[4], v[5], v[6])),
    )
}

/// Per-frame probabilities a run predicted for one episode: frame index -> probabilities.
type Probabilities = Vec<(usize, [f32; Phase::COUNT])>;

fn log_episode(
    rec: &RecordingStream,
    prefix: &str,
    episode: &Episode,
    cameras: &[usize],
    options: &ViewOptions,
    probabilities: Option<&Probabilities>,
    progress: &dyn Fn(usize, usize),
) -> Result<usize, ViewError> {
    let err = rerun_error;
    rec.log_static(
        format!("{prefix}/world"),
        &ViewCoordinates::RIGHT_HAND_Z_UP(),
    )
    .map_err(err)?;
    let reference = episode.default_camera();
    let frames = episode.cameras[reference].color.len();
    let t0 = episode.cameras[reference]
        .color
        .first()
        .map_or(0, |(t, _)| *t);
    for &c in cameras {
        let stream = &episode.cameras[c];
        let path = format!("{prefix}/world/{}", layout::camera_dir(&stream.serial));
        if let Some(k) = stream.intrinsics {
            rec.log_static(
                path.as_str(),
                &Pinhole::from_focal_length_and_resolution(
                    [k.fx as f32, k.fy as f32],
                    [stream.width as f32, stream.height as f32],
                )
                .with_principal_point([k.cx as f32, k.cy as f32]),
            )
            .map_err(err)?;
        }
    }
    let mut previous_phase = None;
    let mut previous_predicted = None;
    for k in 0..frames {
        let (t, _) = episode.cameras[reference].color[k];
        rec.set_time_sequence("frame", k as i64);
        rec.set_duration_secs("time", (t - t0) as f64 / 1000.0);
        // The TCP in the world: through the reference camera, fixed at its calibration pose.
        // (Its join holds the TCP and gripper; the label is the frame's timestamp's.)
        let join = episode.cameras[reference].joins[k];
        let world_tcp = match (join.tcp, episode.cameras[reference].world_to_camera) {
            (Some(tcp), Some(w2c)) => Some(w2c.inverse() * pose7(&tcp)),
            _ => None,
        };
        if let Some(tcp) = &world_tcp {
            let p = tcp.translation.vector;
            rec.log(format!("{prefix}/world/tcp"), &transform(tcp))
                .map_err(err)?;
            for (axis, v) in [("x_m", p.x), ("y_m", p.y), ("z_m", p.z)] {
                rec.log(format!("{prefix}/tcp/{axis}"), &Scalars::single(v))
                    .map_err(err)?;
            }
        }
        if let Some(width_mm) = join.gripper_width_mm {
            rec.log(
                format!("{prefix}/gripper_width_mm"),
                &Scalars::single(width_mm),
            )
            .map_err(err)?;
        }
        if let Some(phase) = episode.label_at(t)
            && previous_phase != Some(phase)
        {
            rec.log(
                format!("{prefix}/phase"),
                &StateChange::new().with_state([phase.name()]),
            )
            .map_err(err)?;
            previous_phase = Some(phase);
        }
        if let Some(probs) = probabilities
            && let Some((_, p)) = probs.iter().find(|(f, _)| *f == k)
        {
            for phase in Phase::ALL {
                rec.log(
                    format!("{prefix}/probability/{}", phase.name()),
                    &Scalars::single(f64::from(p[phase.index()])),
                )
                .map_err(err)?;
            }
            let best = Phase::ALL
                .into_iter()
                .max_by(|a, b| p[a.index()].total_cmp(&p[b.index()]))
                .expect("eight phases");
            if previous_predicted != Some(best) {
                rec.log(
                    format!("{prefix}/predicted_phase"),
                    &StateChange::new().with_state([best.name()]),
                )
                .map_err(err)?;
                previous_predicted = Some(best);
            }
        }
        for &c in cameras {
            log_camera_frame(rec, prefix, episode, (c, k), world_tcp.as_ref(), options)?;
        }
        progress(k + 1, frames);
    }
    Ok(frames)
}

/// Frame `k` of camera `c`: its pose (following the TCP for a camera riding on the gripper),
/// colour, depth and back-projected points.
fn log_camera_frame(
    rec: &RecordingStream,
    prefix: &str,
    episode: &Episode,
    (c, k): (usize, usize),
    world_tcp: Option<&Isometry3<f64>>,
    options: &ViewOptions,
) -> Result<(), ViewError> {
    let err = rerun_error;
    let stream = &episode.cameras[c];
    let path = format!("{prefix}/world/{}", layout::camera_dir(&stream.serial));
    let frame = episode.decode(c, k, Decode::Both)?;
    // The camera's pose: for one riding on the gripper it follows the TCP (the world
    // TCP through this camera's view of it); else its calibration pose.
    let camera_to_world = match (world_tcp, frame.tcp) {
        (Some(world), Some(in_camera)) => Some(world * pose7(&in_camera).inverse()),
        _ => stream.world_to_camera.map(|w| w.inverse()),
    };
    if let Some(pose) = &camera_to_world {
        rec.log(path.as_str(), &transform(pose)).map_err(err)?;
    }
    let jpeg = crate::vocab::rgbd::color_jpeg(&frame.color_rgb, frame.width, frame.height, 90)
        .map_err(ViewError::Invalid)?;
    rec.log(
        format!("{path}/color"),
        &EncodedImage::new(jpeg).with_media_type(MediaType::jpeg()),
    )
    .map_err(err)?;
    if !frame.depth_m.is_empty() {
        let units = layout::depth_units_per_m(&stream.serial);
        let depth: Vec<u16> = frame
            .depth_m
            .iter()
            .map(|&z| (f64::from(z) * units).round().clamp(0.0, 65535.0) as u16)
            .collect();
        // As a 16-bit PNG: a fifth of the raw image's bytes.
        let png = crate::vocab::rgbd::depth_png(&depth, frame.width, frame.height)
            .map_err(|e| ViewError::Invalid(e.to_string()))?;
        rec.log(
            format!("{path}/depth"),
            &EncodedDepthImage::new(png)
                .with_media_type(MediaType::png())
                .with_meter(units as f32),
        )
        .map_err(err)?;
        if let (Some(intrinsics), Some(pose)) = (stream.intrinsics, &camera_to_world) {
            let intrinsics = crate::scene::camera::Intrinsics {
                width: frame.width,
                height: frame.height,
                ..intrinsics
            };
            let cloud = back_project(&DepthView {
                intrinsics: &intrinsics,
                color_rgb: &frame.color_rgb,
                depth_m: &frame.depth_m,
                camera_to_world: Some(pose),
            })
            .map_err(|e| ViewError::Invalid(e.to_string()))?;
            let stride = options.point_stride.max(1);
            let points: Vec<[f32; 3]> = cloud.xyz_m.iter().step_by(stride).copied().collect();
            let colors: Vec<Color> = cloud
                .rgb
                .iter()
                .step_by(stride)
                .map(|c| {
                    let byte = |v: f32| ((v + 1.0) * 127.5).round().clamp(0.0, 255.0) as u8;
                    Color::from_rgb(byte(c[0]), byte(c[1]), byte(c[2]))
                })
                .collect();
            rec.log(
                format!("{prefix}/world/points/{}", stream.serial),
                &Points3D::new(points).with_colors(colors),
            )
            .map_err(err)?;
        }
    }
    Ok(())
}

/// Records episodes of `dir` into the rerun file `out` (written beside it and renamed when
/// complete). `progress(done, total)` counts frames of the episode being logged.
pub fn record(
    dir: &Path,
    out: &Path,
    options: &ViewOptions,
    progress: &dyn Fn(usize, usize),
) -> Result<ViewSummary, ViewError> {
    let dataset = Dataset::open(dir)?;
    let first = dataset
        .episodes
        .first()
        .ok_or_else(|| ViewError::Invalid(format!("{}: no episode folders", dir.display())))?;
    let name = options.episode.clone().unwrap_or_else(|| first.0.clone());
    if !dataset.episodes.iter().any(|(n, _)| *n == name) {
        return Err(ViewError::Invalid(format!(
            "{}: no episode {name} (episodes: {})",
            dir.display(),
            dataset
                .episodes
                .iter()
                .map(|(n, _)| n.as_str())
                .take(6)
                .collect::<Vec<_>>()
                .join(", ")
                + if dataset.episodes.len() > 6 {
                    ", ..."
                } else {
                    ""
                }
        )));
    }
    // The pair: the robot episode and its human twin, whichever was named.
    let robot_name = name.strip_suffix("_human").unwrap_or(&name).to_string();
    let human_name = format!("{robot_name}_human");
    let present = |n: &str| dataset.episodes.iter().any(|(e, _)| e == n);
    let mut episodes: Vec<(&str, String)> = Vec::new();
    if present(&robot_name) {
        episodes.push(("robot", robot_name.clone()));
    }
    if present(&human_name) {
        episodes.push(("human", human_name.clone()));
    }

    // A joint run's predictions for this pair.
    let trace = match &options.run {
        Some(run) => {
            if !(present(&robot_name) && present(&human_name)) {
                return Err(ViewError::Invalid(format!(
                    "--run needs the pair {robot_name} and {human_name} in {}",
                    dir.display()
                )));
            }
            let result = crate::train::joint::evaluate_joint_pair(
                run,
                &[dir.to_path_buf()],
                &robot_name,
                options.cache.as_deref(),
                &mut |_| {},
            )?;
            Some(result.traces.into_iter().next().ok_or_else(|| {
                ViewError::Invalid(format!("{}: no trace for {robot_name}", run.display()))
            })?)
        }
        None => None,
    };

    let partial = out.with_file_name(format!(
        "{}.partial",
        out.file_name()
            .map_or("recording.rrd".into(), |n| n.to_string_lossy())
    ));
    let written = (|| -> Result<(usize, Vec<String>), ViewError> {
        let rec = RecordingStreamBuilder::new("alignsim")
            .save(&partial)
            .map_err(rerun_error)?;
        let mut frames = 0;
        let mut serials = Vec::new();
        for (prefix, name) in &episodes {
            let episode = dataset.open_episode(name)?;
            let cameras: Vec<usize> = if options.cameras.is_empty() {
                (0..episode.cameras.len()).collect()
            } else {
                options
                    .cameras
                    .iter()
                    .map(|s| {
                        episode
                            .camera_index(s)
                            .map_err(|e| ViewError::Invalid(format!("{name}: {e}")))
                    })
                    .collect::<Result<_, _>>()?
            };
            serials = cameras
                .iter()
                .map(|&c| episode.cameras[c].serial.clone())
                .collect();
            let probabilities: Option<Probabilities> = trace.as_ref().map(|t| {
                let (frames, probs) = if *prefix == "robot" {
                    (&t.robot_frames, &t.robot_probs)
                } else {
                    (&t.human_frames, &t.human_probs)
                };
                frames.iter().copied().zip(probs.iter().copied()).collect()
            });
            frames += log_episode(
                &rec,
                prefix,
                &episode,
                &cameras,
                options,
                probabilities.as_ref(),
                progress,
            )?;
        }
        if let Some(trace) = &trace {
            for (step, &(h, r)) in trace.timeline.iter().enumerate() {
                rec.set_time_sequence("alignment_step", step as i64);
                let values = [
                    ("human_frame", trace.human_frames[h] as f64),
                    ("robot_frame", trace.robot_frames[r] as f64),
                    (
                        "expected_agreement",
                        crate::align::expected_agreement(
                            &trace.human_probs[h],
                            &trace.robot_probs[r],
                        ),
                    ),
                ];
                for (key, v) in values {
                    rec.log(format!("alignment/{key}"), &Scalars::single(v))
                        .map_err(rerun_error)?;
                }
            }
        }
        rec.flush_blocking().map_err(rerun_error)?;
        drop(rec);
        Ok((frames, serials))
    })();
    let (frames, cameras) = match written {
        Ok(x) => x,
        Err(e) => {
            std::fs::remove_file(&partial).ok();
            return Err(e);
        }
    };
    std::fs::rename(&partial, out).map_err(|e| EpisodeError::io(out, e))?;
    Ok(ViewSummary {
        episodes: episodes.into_iter().map(|(_, n)| n).collect(),
        frames,
        cameras,
        predictions: trace.is_some(),
        bytes: std::fs::metadata(out).map_or(0, |m| m.len()),
    })
}
