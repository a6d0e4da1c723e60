//! Writing episodes: everything goes into a `.partial-` folder that is renamed into place only
//! when complete, so a crash at any moment leaves no partial episode visible.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Vector3};
use serde_json::json;

use super::layout::{self, CALIB_WIDTH};
use super::manifest::{EpisodeEntry, sha256_hex};
use super::trace_io::trace_to_value;
use super::{EpisodeError, ImageFormat};
use crate::demo::{Demo, FrameSampling};
use crate::formats::npy::{self, Array, Value};
use crate::scene::Embodiment;
use crate::scene::camera::Camera;
use crate::vocab::phase::{self, Phase};
use crate::vocab::rgbd::RgbdImage;

/// JPEG quality of colour frames (RH20T's extracted frames are JPEG too).
pub const JPEG_QUALITY: u8 = 90;

/// `generate --video`: colour quantiser (PSNR about 42 dB against the JPEG frames on the
/// default scene, a twentieth of their bytes), depth quantiser (the finest: see
/// [`DepthVideoError`]) and key-frame interval (random access decodes at most this many frames).
pub const VIDEO_COLOR_QP: u8 = 20;
pub const VIDEO_DEPTH_QP: u8 = 0;
pub const VIDEO_KEY_FRAME_INTERVAL: u32 = 30;

/// What a two-plane `depth.mp4` loses, measured while writing it (every frame is decoded back
/// and compared with the exact depth): H.264 is lossy even at quantiser 0, and where the high
/// byte comes back one level off the error is 256 units.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DepthVideoError {
    pub pixels: u64,
    /// Pixels decoded exactly, and within one depth unit.
    pub exact: u64,
    pub within_1_unit: u64,
    /// Pixels off by 256 units or more (a high byte one level off).
    pub over_255_units: u64,
    pub max_units: u32,
}

impl DepthVideoError {
    /// The counts of both (the larger maximum).
    pub fn merged(self, other: DepthVideoError) -> DepthVideoError {
        DepthVideoError {
            pixels: self.pixels + other.pixels,
            exact: self.exact + other.exact,
            within_1_unit: self.within_1_unit + other.within_1_unit,
            over_255_units: self.over_255_units + other.over_255_units,
            max_units: self.max_units.max(other.max_units),
        }
    }

    fn add(&mut self, exact: &[u16], decoded: &[u16]) {
        for (&a, &b) in exact.iter().zip(decoded) {
            let e = u32::from(a.abs_diff(b));
            self.pixels += 1;
            self.exact += u64::from(e == 0);
            self.within_1_unit += u64::from(e <= 1);
            self.over_255_units += u64::from(e > 255);
            self.max_units = self.max_units.max(e);
        }
    }
}

/// One camera's videos being written.
struct CameraVideo {
    color: crate::formats::video::Mp4H264Writer,
    depth: crate::formats::video::Mp4H264Writer,
    next_frame: usize,
    /// Exact depth of frames not yet decoded back.
    pending: std::collections::VecDeque<Vec<u16>>,
    error: DepthVideoError,
}

/// Files written so far: relative path -> SHA-256.
pub type FileHashes = BTreeMap<String, String>;

fn write_file(
    root: &Path,
    relative: &str,
    bytes: &[u8],
    hashes: &mut FileHashes,
    prefix: &str,
) -> Result<(), EpisodeError> {
    let path = root.join(relative);
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|e| EpisodeError::io(parent, e))?;
    }
    std::fs::write(&path, bytes).map_err(|e| EpisodeError::io(&path, e))?;
    hashes.insert(format!("{prefix}{relative}"), sha256_hex(bytes));
    Ok(())
}

/// Renames a finished `.partial-NAME` folder to `NAME`.
fn publish(partial: &Path, final_path: &Path) -> Result<(), EpisodeError> {
    if final_path.exists() {
        std::fs::remove_dir_all(final_path).map_err(|e| EpisodeError::io(final_path, e))?;
    }
    std::fs::rename(partial, final_path).map_err(|e| EpisodeError::io(final_path, e))
}

fn partial_dir(root: &Path, name: &str) -> Result<PathBuf, EpisodeError> {
    let partial = root.join(format!("{}{name}", layout::PARTIAL_PREFIX));
    if partial.exists() {
        std::fs::remove_dir_all(&partial).map_err(|e| EpisodeError::io(&partial, e))?;
    }
    std::fs::create_dir_all(&partial).map_err(|e| EpisodeError::io(&partial, e))?;
    Ok(partial)
}

fn matrix_array(rows: &[[f64; 4]], shape: Vec<usize>) -> Value {
    Value::Array(Array::f64(shape, rows.iter().flatten().copied().collect()))
}

/// Pose as RH20T's `tcp`: x, y, z, then quaternion w, x, y, z.
fn pose_vector(pose: &Isometry3<f64>) -> Value {
    let t = pose.translation.vector;
    let q = pose.rotation;
    Value::Array(Array::f64(vec![7], vec![t.x, t.y, t.z, q.w, q.i, q.j, q.k]))
}

/// RH20T's timestamped TCP list (`tcp.npy`, `tcp_base.npy` per serial):
/// `[{timestamp, tcp: [x, y, z, qw, qx, qy, qz]}]`.
pub fn tcp_samples(timestamps_ms: &[u64], poses: &[Isometry3<f64>]) -> Value {
    Value::List(
        timestamps_ms
            .iter()
            .zip(poses)
            .map(|(&t, pose)| {
                Value::dict([
                    ("timestamp", Value::Int(t as i64)),
                    ("tcp", pose_vector(pose)),
                ])
            })
            .collect(),
    )
}

/// RH20T's gripper samples (`gripper.npy` per serial): timestamp -> `{gripper_command,
/// gripper_info}`, element 0 of each the width in mm (commanded; measured).
pub fn gripper_samples(timestamps_ms: &[u64], width_mm: &[f64], command_mm: &[f64]) -> Value {
    Value::Dict(
        timestamps_ms
            .iter()
            .zip(width_mm.iter().zip(command_mm))
            .map(|(&t, (&width, &command))| {
                let vector = |mm: f64| Value::Array(Array::f64(vec![3], vec![mm, 0.0, 0.0]));
                (
                    Value::Int(t as i64),
                    Value::dict([
                        ("gripper_command", vector(command)),
                        ("gripper_info", vector(width)),
                    ]),
                )
            })
            .collect(),
    )
}

/// The same samples under every camera serial, as RH20T keys robot samples.
pub fn per_serial(serials: &[String], per_time: &Value) -> Value {
    Value::Dict(
        serials
            .iter()
            .map(|s| (Value::str(s), per_time.clone()))
            .collect(),
    )
}

/// Writes `calib/<calib>/` (intrinsics at RH20T's 1280-wide scale, world-to-camera extrinsics
/// with the TCP at `home_tcp`, which places a camera riding on the gripper, and `home_tcp`
/// itself in RH20T's TCP axes) unless it exists. Returns the files' hashes.
pub fn write_calib(
    root: &Path,
    name: &str,
    cameras: &[Camera],
    home_tcp: &Isometry3<f64>,
) -> Result<FileHashes, EpisodeError> {
    let prefix = format!("{}/{name}/", layout::CALIB_DIR);
    let calib_root = root.join(layout::CALIB_DIR);
    let final_path = calib_root.join(name);
    let mut hashes = FileHashes::new();
    let intrinsics = Value::Dict(
        cameras
            .iter()
            .map(|c| {
                let k = &c.intrinsics;
                let scale = CALIB_WIDTH / f64::from(k.width);
                let rows = [
                    [k.fx * scale, 0.0, k.cx * scale, 0.0],
                    [0.0, k.fy * scale, k.cy * scale, 0.0],
                    [0.0, 0.0, 1.0, 0.0],
                ];
                (
                    Value::str(&c.name),
                    Value::Array(Array::f64(
                        vec![3, 4],
                        rows.iter().flatten().copied().collect(),
                    )),
                )
            })
            .collect(),
    );
    let extrinsics = Value::Dict(
        cameras
            .iter()
            .map(|c| {
                (
                    Value::str(&c.name),
                    matrix_array(&c.at_tcp(home_tcp).world_to_camera_rows(), vec![1, 4, 4]),
                )
            })
            .collect(),
    );
    // RH20T's calib tcp.npy is a plain float64 array: the TCP at calibration time in the
    // robot base frame (x y z + quaternion w x y z). Without an arm the base frame is the
    // table marker's (world) frame.
    let t = home_tcp.translation.vector;
    let q = home_tcp.rotation;
    let tcp = npy::write_f64(&[7], &[t.x, t.y, t.z, q.w, q.i, q.j, q.k]);
    let files = [
        ("intrinsics.npy", npy::write_object(&intrinsics)),
        ("extrinsics.npy", npy::write_object(&extrinsics)),
        ("tcp.npy", tcp),
    ];
    if final_path.exists() {
        // Written by an earlier (interrupted) run of the same job: same bytes, recompute hashes.
        for (file, bytes) in &files {
            hashes.insert(format!("{prefix}{file}"), sha256_hex(bytes));
        }
        return Ok(hashes);
    }
    std::fs::create_dir_all(&calib_root).map_err(|e| EpisodeError::io(&calib_root, e))?;
    let partial = partial_dir(&calib_root, name)?;
    for (file, bytes) in &files {
        write_file(&partial, file, bytes, &mut hashes, &prefix)?;
    }
    publish(&partial, &final_path)?;
    Ok(hashes)
}

/// Everything about an episode the writer records besides its frames.
pub struct EpisodeInfo<'a> {
    pub index: u64,
    pub attempt: u32,
    pub demo: &'a Demo,
    pub cameras: &'a [Camera],
    pub sampling: &'a FrameSampling,
}

/// An episode being written.
pub struct PartialEpisode {
    root: PathBuf,
    partial: PathBuf,
    name: String,
    format: ImageFormat,
    start_ms: u64,
    timestamps: Vec<u64>,
    serials: Vec<String>,
    hashes: FileHashes,
    /// With [`ImageFormat::Mp4`]: frames per second of the containers, and per camera its
    /// videos (opened at its first frame).
    video_fps: u32,
    videos: Vec<Option<CameraVideo>>,
}

impl PartialEpisode {
    /// Writes `file` as RH20T keys robot samples: the same `per_time` under every camera serial.
    fn write_per_serial(
        &mut self,
        file: &str,
        per_time: &Value,
        prefix: &str,
    ) -> Result<(), EpisodeError> {
        let value = per_serial(&self.serials, per_time);
        write_file(
            &self.partial,
            file,
            &npy::write_object(&value),
            &mut self.hashes,
            prefix,
        )
    }

    /// `transformed/force_torque_base.npy` (base frame) and `force_torque.npy` (each camera's
    /// axes): serial -> [{timestamp, zeroed, raw}], 6-vectors force N + torque N m about the
    /// TCP, from [`crate::synth::sim::trace::wrist_wrench`] at the frame ticks. No sensor offset is
    /// simulated, so `raw` equals `zeroed`.
    fn write_force_torque(
        &mut self,
        demo: &Demo,
        cameras: &[Camera],
        ts: &[u64],
        tcps: &[Isometry3<f64>],
        prefix: &str,
    ) -> Result<(), EpisodeError> {
        // +-10 ms of velocity differences at 240 Hz.
        let half_window = ((0.01 / demo.trace.context.dt_s).round() as usize).max(1);
        let wrench = crate::synth::sim::trace::wrist_wrench(
            &demo.trace,
            demo.layout.target.mass_kg,
            half_window,
        );
        // `rotate(frame, v)`: a world vector in the output's axes at that frame.
        let rows = |rotate: &dyn Fn(usize, [f64; 3]) -> [f64; 3]| {
            Value::List(
                ts.iter()
                    .zip(&demo.frame_ticks)
                    .enumerate()
                    .map(|(frame, (&t, &tick))| {
                        let w = wrench[tick];
                        let f = rotate(frame, [w[0], w[1], w[2]]);
                        let m = rotate(frame, [w[3], w[4], w[5]]);
                        let six = vec![f[0], f[1], f[2], m[0], m[1], m[2]];
                        Value::dict([
                            ("timestamp", Value::Int(t as i64)),
                            ("zeroed", Value::Array(Array::f64(vec![6], six.clone()))),
                            ("raw", Value::Array(Array::f64(vec![6], six))),
                        ])
                    })
                    .collect(),
            )
        };
        let base = rows(&|_, v| v);
        let in_base = Value::Dict(
            cameras
                .iter()
                .map(|c| (Value::str(&c.name), base.clone()))
                .collect(),
        );
        let in_cameras = Value::Dict(
            cameras
                .iter()
                .map(|c| {
                    // A camera riding on the gripper turns with it, frame by frame.
                    let rotate = |frame: usize, v: [f64; 3]| {
                        let x = c.at_tcp(&tcps[frame]).world_to_camera.rotation * Vector3::from(v);
                        [x.x, x.y, x.z]
                    };
                    (Value::str(&c.name), rows(&rotate))
                })
                .collect(),
        );
        for (file, value) in [
            (layout::FORCE_TORQUE_BASE_FILE, in_base),
            (layout::FORCE_TORQUE_FILE, in_cameras),
        ] {
            write_file(
                &self.partial,
                file,
                &npy::write_object(&value),
                &mut self.hashes,
                prefix,
            )?;
        }
        Ok(())
    }

    /// Starts episode `index` of `embodiment` under `root`, frames at the given ticks.
    pub fn begin(
        root: &Path,
        index: u64,
        embodiment: Embodiment,
        demo: &Demo,
        cameras: &[Camera],
        format: ImageFormat,
    ) -> Result<PartialEpisode, EpisodeError> {
        let name = layout::episode_dir_name(index, embodiment);
        let partial = partial_dir(root, &name)?;
        let start_ms = layout::episode_start_ms(index, embodiment);
        let timestamps = demo
            .frame_ticks
            .iter()
            .map(|&t| start_ms + (demo.trace.ticks[t].time_s * 1000.0).round() as u64)
            .collect();
        Ok(PartialEpisode {
            root: root.to_path_buf(),
            partial,
            name,
            format,
            start_ms,
            timestamps,
            serials: cameras.iter().map(|c| c.name.clone()).collect(),
            hashes: FileHashes::new(),
            // The nominal rate (frames inside oversampled phases come faster; timestamps.npy
            // holds the true times, as in RH20T's raw release).
            video_fps: (1.0 / (demo.trace.context.ticks_per_frame as f64 * demo.trace.context.dt_s))
                .round()
                .max(1.0) as u32,
            videos: cameras.iter().map(|_| None).collect(),
        })
    }

    /// Timestamp (ms) of every frame.
    pub fn timestamps(&self) -> &[u64] {
        &self.timestamps
    }

    /// Encodes and writes one camera's colour and depth of one frame.
    pub fn write_frame(
        &mut self,
        frame: usize,
        camera: usize,
        image: &RgbdImage,
    ) -> Result<(), EpisodeError> {
        let ts = self.timestamps[frame];
        let cam = layout::camera_dir(&self.serials[camera]);
        let color_name = format!("{cam}/color/{ts}.{}", self.format.extension());
        let color = match self.format {
            ImageFormat::Mp4 => return self.write_video_frame(frame, camera, image),
            ImageFormat::Jpg => crate::vocab::rgbd::color_jpeg(
                &image.color_rgb,
                image.width,
                image.height,
                JPEG_QUALITY,
            )
            .map_err(|e| EpisodeError::Encode(format!("{color_name}: {e}")))?,
            ImageFormat::Png => image
                .color_png()
                .map_err(|e| EpisodeError::Encode(format!("{color_name}: {e}")))?,
        };
        let prefix = format!("{}/", self.name);
        write_file(
            &self.partial,
            &color_name,
            &color,
            &mut self.hashes,
            &prefix,
        )?;
        let depth_name = format!("{cam}/depth/{ts}.png");
        let units = layout::depth_units_per_m(&self.serials[camera]);
        let depth = image
            .depth_png(units)
            .map_err(|e| EpisodeError::Encode(format!("{depth_name}: {e}")))?;
        write_file(
            &self.partial,
            &depth_name,
            &depth,
            &mut self.hashes,
            &prefix,
        )
    }

    fn write_video_frame(
        &mut self,
        frame: usize,
        camera: usize,
        image: &RgbdImage,
    ) -> Result<(), EpisodeError> {
        let cam = layout::camera_dir(&self.serials[camera]);
        let video_error =
            |e: crate::formats::video::VideoError| EpisodeError::Encode(e.to_string());
        if self.videos[camera].is_none() {
            let dir = self.partial.join(&cam);
            std::fs::create_dir_all(&dir).map_err(|e| EpisodeError::io(&dir, e))?;
            let (w, h) = (image.width, image.height);
            let color = crate::formats::video::Mp4H264Writer::create_with(
                &dir.join(layout::COLOR_VIDEO_FILE),
                w,
                h,
                self.video_fps,
                crate::formats::video::Encoding::FixedQp {
                    qp: VIDEO_COLOR_QP,
                    key_frame_interval: VIDEO_KEY_FRAME_INTERVAL,
                },
            )
            .map_err(video_error)?;
            let depth = crate::formats::video::Mp4H264Writer::create_with(
                &dir.join(layout::DEPTH_VIDEO_FILE),
                w,
                2 * h,
                self.video_fps,
                crate::formats::video::Encoding::FixedQp {
                    qp: VIDEO_DEPTH_QP,
                    key_frame_interval: VIDEO_KEY_FRAME_INTERVAL,
                },
            )
            .and_then(|writer| writer.with_readback())
            .map_err(video_error)?;
            self.videos[camera] = Some(CameraVideo {
                color,
                depth,
                next_frame: 0,
                pending: Default::default(),
                error: DepthVideoError::default(),
            });
        }
        let units = image.depth_units(layout::depth_units_per_m(&self.serials[camera]));
        let video = self.videos[camera].as_mut().expect("opened above");
        if frame != video.next_frame {
            return Err(EpisodeError::Encode(format!(
                "{cam}: frame {frame} written after frame {} (videos are written in order)",
                video.next_frame as i64 - 1
            )));
        }
        video
            .color
            .push_rgb(&image.color_rgb)
            .map_err(video_error)?;
        video
            .depth
            .push_luma(&crate::formats::video::planes_from_depth(&units))
            .map_err(video_error)?;
        video.pending.push_back(units);
        video.next_frame += 1;
        while let Some(decoded) = video.depth.take_decoded() {
            let exact = video
                .pending
                .pop_front()
                .expect("one pending frame per decoded one");
            let back =
                crate::formats::video::depth_from_planes(&decoded.luma, image.width, image.height);
            video.error.add(&exact, &back);
        }
        Ok(())
    }

    /// Closes the videos, checks every frame was written and decoded back, hashes the files;
    /// returns each camera's depth error.
    fn finish_videos(
        &mut self,
        prefix: &str,
    ) -> Result<BTreeMap<String, DepthVideoError>, EpisodeError> {
        let mut errors = BTreeMap::new();
        let frames = self.timestamps.len();
        for (serial, video) in self
            .serials
            .clone()
            .iter()
            .zip(std::mem::take(&mut self.videos))
        {
            let cam = layout::camera_dir(serial);
            let video =
                video.ok_or_else(|| EpisodeError::Encode(format!("{cam}: no frames written")))?;
            if video.next_frame != frames || !video.pending.is_empty() {
                return Err(EpisodeError::Encode(format!(
                    "{cam}: {} of {frames} frames written, {} not decoded back",
                    video.next_frame,
                    video.pending.len()
                )));
            }
            let video_error =
                |e: crate::formats::video::VideoError| EpisodeError::Encode(e.to_string());
            video.color.finish().map_err(video_error)?;
            video.depth.finish().map_err(video_error)?;
            for file in [layout::COLOR_VIDEO_FILE, layout::DEPTH_VIDEO_FILE] {
                let relative = format!("{cam}/{file}");
                let path = self.partial.join(&relative);
                let bytes = std::fs::read(&path).map_err(|e| EpisodeError::io(&path, e))?;
                self.hashes
                    .insert(format!("{prefix}{relative}"), sha256_hex(&bytes));
            }
            errors.insert(serial.clone(), video.error);
        }
        Ok(errors)
    }

    /// Writes the per-episode files and publishes the folder.
    pub fn finish(
        mut self,
        info: &EpisodeInfo<'_>,
    ) -> Result<(EpisodeEntry, FileHashes), EpisodeError> {
        let demo = info.demo;
        let prefix = format!("{}/", self.name);
        let ts = self.timestamps.clone();
        let video_errors = if self.format == ImageFormat::Mp4 {
            Some(self.finish_videos(&prefix)?)
        } else {
            None
        };
        let ts_values = || Value::List(ts.iter().map(|&t| Value::Int(t as i64)).collect());
        // Per camera: timestamps.npy.
        for serial in &self.serials.clone() {
            let value = Value::dict([("color", ts_values()), ("depth", ts_values())]);
            let file = format!("{}/{}", layout::camera_dir(serial), layout::TIMESTAMPS_FILE);
            write_file(
                &self.partial,
                &file,
                &npy::write_object(&value),
                &mut self.hashes,
                &prefix,
            )?;
        }
        // labels.csv: header Timestamp,ID; lower-case phase names.
        let mut labels = String::from("Timestamp,ID\n");
        for (t, phase) in ts.iter().zip(&demo.labels) {
            labels.push_str(&format!("{t},{}\n", phase.name()));
        }
        write_file(
            &self.partial,
            layout::LABELS_FILE,
            labels.as_bytes(),
            &mut self.hashes,
            &prefix,
        )?;
        // transformed/tcp.npy: per camera, the TCP (RH20T's axes) in that camera's frame; for
        // a camera riding on the gripper that is its constant mount.
        let frame_tcp = demo.frame_tcps();
        let tcp = Value::Dict(
            info.cameras
                .iter()
                .map(|c| {
                    let in_camera: Vec<Isometry3<f64>> = frame_tcp
                        .iter()
                        .map(|pose| c.at_tcp(pose).world_to_camera * pose)
                        .collect();
                    (Value::str(&c.name), tcp_samples(&ts, &in_camera))
                })
                .collect(),
        );
        write_file(
            &self.partial,
            layout::TCP_FILE,
            &npy::write_object(&tcp),
            &mut self.hashes,
            &prefix,
        )?;
        // transformed/tcp_base.npy: the same samples in the base frame (the table marker's
        // frame until an arm defines a base), under every serial as RH20T keys it.
        let tcp_base = per_serial(&self.serials, &tcp_samples(&ts, &frame_tcp));
        write_file(
            &self.partial,
            layout::TCP_BASE_FILE,
            &npy::write_object(&tcp_base),
            &mut self.hashes,
            &prefix,
        )?;
        if demo.embodiment == Embodiment::Robot {
            self.write_robot_signals(info, &ts, &frame_tcp, &prefix)?;
        }
        let trace = trace_to_value(&demo.trace, &demo.frame_ticks);
        write_file(
            &self.partial,
            layout::TRACE_FILE,
            &npy::write_object(&trace),
            &mut self.hashes,
            &prefix,
        )?;

        let counts = phase::histogram(&demo.labels);
        let phase_frames: BTreeMap<String, usize> = Phase::ALL
            .iter()
            .map(|p| (p.name().to_string(), counts[p.index()]))
            .collect();
        let start = ts.first().copied().unwrap_or(self.start_ms);
        let end = ts.last().copied().unwrap_or(self.start_ms);
        let finish = if demo.outcome.success {
            demo.labels
                .iter()
                .rposition(|&p| p == Phase::Releasing)
                .map_or(end, |i| ts[i])
        } else {
            end
        };
        let cameras = camera_metadata(info.cameras);
        let oversample: BTreeMap<&str, f64> = Phase::ALL
            .iter()
            .filter(|p| info.sampling.factors[p.index()] != 1.0)
            .map(|p| (p.name(), info.sampling.factors[p.index()]))
            .collect();
        let mut metadata = json!({
            "calib": layout::calib_name(info.index).parse::<u64>().expect("numeric calib name"),
            "calib_quality": 5,
            "start_time": start,
            "end_time": end,
            "finish_time": finish,
            "rating": if demo.outcome.success { 9 } else { 1 },
            "alignsim": {
                "format_version": layout::FORMAT_VERSION,
                "index": info.index,
                "episode_seed": demo.episode_seed,
                "attempt": info.attempt,
                "embodiment": demo.embodiment,
                "success": demo.outcome.success,
                "failed": !demo.outcome.success,
                "frames": demo.labels.len(),
                "label_agreement": demo.label_agreement(),
                "phase_frames": phase_frames,
                "oversample": oversample,
                "pair": layout::episode_dir_name(info.index, demo.embodiment.other()),
                "cameras": cameras,
                "outcome": demo.outcome,
                "timing": demo.plan.timing,
                "variation": demo.plan.variation,
                "layout": demo.layout,
            }
        });
        if let Some(errors) = video_errors {
            metadata["alignsim"]["video"] = json!({
                "color_qp": VIDEO_COLOR_QP,
                "depth_qp": VIDEO_DEPTH_QP,
                "key_frame_interval": VIDEO_KEY_FRAME_INTERVAL,
                "fps": self.video_fps,
                "depth_error": errors,
            });
        }
        let mut text = serde_json::to_string_pretty(&metadata).expect("metadata serialises");
        text.push('\n');
        write_file(
            &self.partial,
            layout::METADATA_FILE,
            text.as_bytes(),
            &mut self.hashes,
            &prefix,
        )?;
        let final_path = self.root.join(&self.name);
        publish(&self.partial, &final_path)?;
        let entry = EpisodeEntry {
            dir: self.name.clone(),
            embodiment: demo.embodiment,
            success: demo.outcome.success,
            frames: demo.labels.len(),
            label_agreement: demo.label_agreement(),
            phase_frames,
        };
        Ok((entry, self.hashes))
    }

    /// A robot episode's gripper, force-torque and (with an arm) joint files.
    fn write_robot_signals(
        &mut self,
        info: &EpisodeInfo<'_>,
        ts: &[u64],
        frame_tcp: &[Isometry3<f64>],
        prefix: &str,
    ) -> Result<(), EpisodeError> {
        let demo = info.demo;
        {
            // transformed/gripper.npy: element 0 is the width in mm (measured; commanded).
            let max_mm = demo.trace.context.max_opening_m * 1000.0;
            let (width_mm, command_mm): (Vec<f64>, Vec<f64>) = demo
                .frame_ticks
                .iter()
                .map(|&tick| {
                    let record = &demo.trace.ticks[tick];
                    (
                        record.aperture_m * 1000.0,
                        (2000.0 * record.digit_target_m).clamp(0.0, max_mm),
                    )
                })
                .unzip();
            let per_time = gripper_samples(ts, &width_mm, &command_mm);
            self.write_per_serial(layout::GRIPPER_FILE, &per_time, prefix)?;
        }
        self.write_force_torque(demo, info.cameras, ts, frame_tcp, prefix)?;
        if !demo.arm_q_rad.is_empty() {
            // transformed/joint.npy: the arm's joint angles per frame, keyed as gripper.npy.
            let per_time = Value::Dict(
                ts.iter()
                    .zip(&demo.arm_q_rad)
                    .map(|(&t, q)| {
                        (
                            Value::Int(t as i64),
                            Value::Array(Array::f64(vec![q.len()], q.clone())),
                        )
                    })
                    .collect(),
            );
            self.write_per_serial(layout::JOINT_FILE, &per_time, prefix)?;
        }
        Ok(())
    }
}

/// Each camera's exact intrinsics and calibration pose for `metadata.json` (and, for a camera
/// riding on the gripper, its mount).
fn camera_metadata(cameras: &[Camera]) -> Vec<serde_json::Value> {
    cameras
            .iter()
            .map(|c| {
                let k = &c.intrinsics;
                let mut entry = json!({"serial": c.name, "width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "world_to_camera": c.world_to_camera_rows(), "depth_units_per_m": layout::depth_units_per_m(&c.name)});
                if let Some(mount) = &c.tcp_to_camera {
                    // world_to_camera is then the calibration pose; per frame it is
                    // tcp_to_camera times the inverse of that frame's TCP.
                    let m = mount.to_homogeneous();
                    let rows: [[f64; 4]; 4] =
                        std::array::from_fn(|r| std::array::from_fn(|col| m[(r, col)]));
                    entry["tcp_to_camera"] = json!(rows);
                }
                entry
            })
            .collect()
}
