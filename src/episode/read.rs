//! Reading episodes back: lazily, frame by frame, into the types the training code consumes.
//! Works on alignsim's output and on RH20T's extracted layout (missing metadata keys and calib
//! folders are tolerated; what is missing is `None`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion};

use super::EpisodeError;
use super::layout::{self, CALIB_WIDTH, EpisodeName, parse_episode_name};
use super::manifest::Manifest;
use super::trace_io::trace_from_value;
use crate::camera::Intrinsics;
use crate::npy::{self, Value};
use crate::phase::Phase;
use crate::scene::Embodiment;
use crate::sim::Trace;

/// A folder of episodes (one RH20T configuration folder).
#[derive(Clone, Debug)]
pub struct Dataset {
    pub root: PathBuf,
    /// alignsim's manifest, absent for real RH20T folders.
    pub manifest: Option<Manifest>,
    /// Episode folders, sorted by name.
    pub episodes: Vec<(String, EpisodeName)>,
}

fn read_npy(path: &Path) -> Result<Value, EpisodeError> {
    let bytes = std::fs::read(path).map_err(|e| EpisodeError::io(path, e))?;
    npy::read(&bytes).map_err(|e| EpisodeError::Npy {
        path: path.display().to_string(),
        source: e,
    })
}

impl Dataset {
    pub fn open(root: &Path) -> Result<Dataset, EpisodeError> {
        let entries = std::fs::read_dir(root).map_err(|e| EpisodeError::io(root, e))?;
        let mut episodes = Vec::new();
        for entry in entries {
            let entry = entry.map_err(|e| EpisodeError::io(root, e))?;
            let name = entry.file_name().to_string_lossy().to_string();
            if let Some(parsed) = parse_episode_name(&name)
                && entry.path().is_dir()
            {
                episodes.push((name, parsed));
            }
        }
        episodes.sort_by(|a, b| a.0.cmp(&b.0));
        let manifest_path = root.join(layout::MANIFEST_FILE);
        let manifest = if manifest_path.exists() {
            Some(Manifest::read(&manifest_path)?)
        } else {
            None
        };
        Ok(Dataset {
            root: root.to_path_buf(),
            manifest,
            episodes,
        })
    }

    pub fn open_episode(&self, name: &str) -> Result<Episode, EpisodeError> {
        Episode::open(&self.root.join(name))
    }

    /// (robot, human) folder names of the same task/user/scene/cfg, paired by name only.
    pub fn pairs(&self) -> Vec<(String, String)> {
        self.episodes
            .iter()
            .filter(|(_, n)| !n.human)
            .filter_map(|(robot, _)| {
                let human = format!("{robot}_human");
                self.episodes
                    .iter()
                    .any(|(n, _)| *n == human)
                    .then(|| (robot.clone(), human))
            })
            .collect()
    }
}

/// One camera's stream within an episode.
#[derive(Clone, Debug)]
pub struct CameraStream {
    pub serial: String,
    /// Intrinsics at the stored image size (`None` without a calib folder).
    pub intrinsics: Option<Intrinsics>,
    pub world_to_camera: Option<Isometry3<f64>>,
    pub width: u32,
    pub height: u32,
    /// (timestamp, file) of every colour and depth frame, in timestamp order.
    pub color: Vec<(u64, PathBuf)>,
    pub depth: Vec<(u64, PathBuf)>,
}

impl CameraStream {
    /// Metres per stored depth unit (see [`layout::depth_units_per_m`]).
    pub fn depth_scale_m(&self) -> f64 {
        1.0 / layout::depth_units_per_m(&self.serial)
    }
}

/// One decoded frame of one camera.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// The episode folder's name it came from, and its embodiment.
    pub episode: String,
    pub embodiment: Embodiment,
    /// Serial of the camera.
    pub camera: String,
    pub timestamp_ms: u64,
    pub label: Option<Phase>,
    pub width: u32,
    pub height: u32,
    /// Row-major RGB8.
    pub color_rgb: Vec<u8>,
    /// Row-major metres, 0 = no reading.
    pub depth_m: Vec<f32>,
    pub intrinsics: Option<Intrinsics>,
    pub world_to_camera: Option<Isometry3<f64>>,
    /// TCP in this camera's frame: x, y, z, qw, qx, qy, qz.
    pub tcp: Option<[f64; 7]>,
    pub gripper_width_m: Option<f64>,
}

/// Which parts of a frame to decode (the robot branch needs both, the human branch colour).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Decode {
    Both,
    ColorOnly,
    DepthOnly,
}

impl Decode {
    pub fn color(self) -> bool {
        self != Decode::DepthOnly
    }

    pub fn depth(self) -> bool {
        self != Decode::ColorOnly
    }
}

/// An episode folder, its small files read, frames decoded on demand.
#[derive(Clone, Debug)]
pub struct Episode {
    pub dir: PathBuf,
    pub name: EpisodeName,
    /// `metadata.json`, `Null` when absent.
    pub metadata: serde_json::Value,
    /// (timestamp, label) rows of `labels.csv`, empty when absent.
    pub labels: Vec<(u64, Option<Phase>)>,
    pub cameras: Vec<CameraStream>,
    tcp: BTreeMap<String, BTreeMap<u64, [f64; 7]>>,
    gripper_width_mm: BTreeMap<u64, f64>,
}

fn parse_labels(path: &Path) -> Result<Vec<(u64, Option<Phase>)>, EpisodeError> {
    let text = std::fs::read_to_string(path).map_err(|e| EpisodeError::io(path, e))?;
    let mut rows = Vec::new();
    for (line_no, line) in text.lines().enumerate() {
        if line_no == 0 && line.trim_start().starts_with("Timestamp") {
            continue;
        }
        if line.trim().is_empty() {
            continue;
        }
        let bad = |expected: &str| EpisodeError::Invalid {
            path: path.display().to_string(),
            field: format!("line {}", line_no + 1),
            expected: expected.to_string(),
        };
        let (ts, id) = line.split_once(',').unwrap_or((line, ""));
        let ts = ts
            .trim()
            .parse()
            .map_err(|_| bad("a 13-digit millisecond timestamp"))?;
        let label = Phase::parse_label(id).map_err(|e| bad(&e.to_string()))?;
        rows.push((ts, label));
    }
    Ok(rows)
}

fn timestamped_files(dir: &Path) -> Result<Vec<(u64, PathBuf)>, EpisodeError> {
    if !dir.is_dir() {
        return Ok(Vec::new());
    }
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| EpisodeError::io(dir, e))? {
        let path = entry.map_err(|e| EpisodeError::io(dir, e))?.path();
        if let Some(ts) = path
            .file_stem()
            .and_then(|s| s.to_str())
            .and_then(|s| s.parse::<u64>().ok())
        {
            files.push((ts, path));
        }
    }
    files.sort();
    Ok(files)
}

fn array_f64(value: &Value) -> Option<Vec<f64>> {
    value.as_array().and_then(|a| a.data.to_f64())
}

fn intrinsics_from(value: &Value, width: u32, height: u32) -> Option<Intrinsics> {
    let k = array_f64(value)?;
    // 3x3 or 3x4, row-major, at 1280 pixels wide.
    let stride = if k.len() >= 12 { 4 } else { 3 };
    if k.len() < 3 * stride {
        return None;
    }
    let scale = f64::from(width) / CALIB_WIDTH;
    Some(Intrinsics {
        width,
        height,
        fx: k[0] * scale,
        fy: k[stride + 1] * scale,
        cx: k[2] * scale,
        cy: k[stride + 2] * scale,
    })
}

fn isometry_from(value: &Value) -> Option<Isometry3<f64>> {
    let m = array_f64(value)?;
    if m.len() < 16 {
        return None;
    }
    let m = Matrix4::from_row_slice(&m[..16]);
    let rotation: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    Some(Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&rotation)),
    ))
}

impl Episode {
    pub fn open(dir: &Path) -> Result<Episode, EpisodeError> {
        let folder = dir
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        let name = parse_episode_name(&folder).ok_or_else(|| EpisodeError::Invalid {
            path: dir.display().to_string(),
            field: "folder name".into(),
            expected: "task_XXXX_user_XXXX_scene_XXXX_cfg_XXXX[_human]".into(),
        })?;
        let metadata_path = dir.join(layout::METADATA_FILE);
        let metadata = if metadata_path.exists() {
            let bytes =
                std::fs::read(&metadata_path).map_err(|e| EpisodeError::io(&metadata_path, e))?;
            serde_json::from_slice(&bytes).map_err(|e| EpisodeError::Invalid {
                path: metadata_path.display().to_string(),
                field: "metadata".into(),
                expected: format!("JSON ({e})"),
            })?
        } else {
            serde_json::Value::Null
        };
        let labels_path = dir.join(layout::LABELS_FILE);
        let labels = if labels_path.exists() {
            parse_labels(&labels_path)?
        } else {
            Vec::new()
        };
        // Calibration: a sibling calib/<metadata.calib>/ folder, when both exist.
        let calib_dir = metadata
            .get("calib")
            .map(|c| c.to_string().trim_matches('"').to_string())
            .map(|c| dir.parent().unwrap_or(dir).join(layout::CALIB_DIR).join(c));
        let load_calib = |file: &str| -> Result<Option<Value>, EpisodeError> {
            match &calib_dir {
                Some(calib) if calib.join(file).exists() => read_npy(&calib.join(file)).map(Some),
                _ => Ok(None),
            }
        };
        let intrinsics = load_calib("intrinsics.npy")?;
        let extrinsics = load_calib("extrinsics.npy")?;
        let mut camera_dirs: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(|e| EpisodeError::io(dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.is_dir()
                    && p.file_name()
                        .is_some_and(|n| n.to_string_lossy().starts_with("cam_"))
            })
            .collect();
        camera_dirs.sort();
        let mut cameras = Vec::new();
        for camera_dir in camera_dirs {
            let serial = camera_dir.file_name().expect("named").to_string_lossy()["cam_".len()..]
                .to_string();
            let color = timestamped_files(&camera_dir.join("color"))?;
            let depth = timestamped_files(&camera_dir.join("depth"))?;
            let (width, height) = match color.first() {
                Some((_, path)) => {
                    image::image_dimensions(path).map_err(|e| EpisodeError::Decode {
                        path: path.display().to_string(),
                        message: e.to_string(),
                    })?
                }
                None => (0, 0),
            };
            let key = Value::str(&serial);
            let lookup = |v: &Option<Value>| match v {
                Some(Value::Dict(entries)) => entries
                    .iter()
                    .find(|(k, _)| *k == key)
                    .map(|(_, v)| v.clone()),
                _ => None,
            };
            cameras.push(CameraStream {
                intrinsics: lookup(&intrinsics).and_then(|v| intrinsics_from(&v, width, height)),
                world_to_camera: lookup(&extrinsics).and_then(|v| isometry_from(&v)),
                serial,
                width,
                height,
                color,
                depth,
            });
        }
        let mut tcp = BTreeMap::new();
        let tcp_path = dir.join(layout::TCP_FILE);
        if tcp_path.exists()
            && let Value::Dict(per_camera) = read_npy(&tcp_path)?
        {
            for (serial, list) in per_camera {
                let (Value::Str(serial), Some(list)) =
                    (serial, list.as_list().map(<[Value]>::to_vec))
                else {
                    continue;
                };
                let poses = list
                    .iter()
                    .filter_map(|entry| {
                        let ts = entry.get("timestamp")?.as_i64()? as u64;
                        let v = array_f64(entry.get("tcp")?)?;
                        (v.len() >= 7).then(|| (ts, std::array::from_fn(|i| v[i])))
                    })
                    .collect();
                tcp.insert(serial, poses);
            }
        }
        let mut gripper_width_mm = BTreeMap::new();
        let gripper_path = dir.join(layout::GRIPPER_FILE);
        if gripper_path.exists()
            && let Value::Dict(per_camera) = read_npy(&gripper_path)?
            && let Some((_, Value::Dict(per_time))) = per_camera.first()
        {
            for (ts, state) in per_time {
                if let (Some(ts), Some(width)) = (
                    ts.as_i64(),
                    state
                        .get("gripper_info")
                        .and_then(array_f64)
                        .and_then(|v| v.first().copied()),
                ) {
                    gripper_width_mm.insert(ts as u64, width);
                }
            }
        }
        Ok(Episode {
            dir: dir.to_path_buf(),
            name,
            metadata,
            labels,
            cameras,
            tcp,
            gripper_width_mm,
        })
    }

    /// Frames of the first camera (every camera has the same count in alignsim output).
    pub fn frame_count(&self) -> usize {
        self.cameras.first().map_or(0, |c| c.color.len())
    }

    /// The label of the frame with this timestamp.
    pub fn label_at(&self, timestamp_ms: u64) -> Option<Phase> {
        self.labels
            .binary_search_by_key(&timestamp_ms, |(t, _)| *t)
            .ok()
            .and_then(|i| self.labels[i].1)
    }

    /// Decodes frame `index` of camera `camera` (colour and depth); depth is paired by
    /// timestamp.
    pub fn frame(&self, camera: usize, index: usize) -> Result<Frame, EpisodeError> {
        self.decode(camera, index, Decode::Both)
    }

    /// Decodes what `what` asks for of frame `index` of camera `camera`; the part not asked for
    /// is left empty. A missing depth file for a colour frame is an error naming both, never a
    /// zero-filled frame.
    pub fn decode(&self, camera: usize, index: usize, what: Decode) -> Result<Frame, EpisodeError> {
        let stream = self
            .cameras
            .get(camera)
            .ok_or_else(|| EpisodeError::Invalid {
                path: self.dir.display().to_string(),
                field: format!("camera {camera}"),
                expected: format!("an index below {}", self.cameras.len()),
            })?;
        let (timestamp_ms, color_path) =
            stream
                .color
                .get(index)
                .ok_or_else(|| EpisodeError::Invalid {
                    path: self.dir.display().to_string(),
                    field: format!("frame {index}"),
                    expected: format!("an index below {}", stream.color.len()),
                })?;
        let decode_error = |path: &Path, e: image::ImageError| EpisodeError::Decode {
            path: path.display().to_string(),
            message: e.to_string(),
        };
        let (mut width, mut height) = (stream.width, stream.height);
        let color_rgb = if what.color() {
            let color = image::open(color_path)
                .map_err(|e| decode_error(color_path, e))?
                .to_rgb8();
            (width, height) = color.dimensions();
            color.into_raw()
        } else {
            Vec::new()
        };
        let depth_m = if what.depth() {
            let i = stream
                .depth
                .binary_search_by_key(timestamp_ms, |(t, _)| *t)
                .map_err(|_| EpisodeError::Invalid {
                    path: color_path.display().to_string(),
                    field: "depth".into(),
                    expected: format!(
                        "a depth frame depth/{timestamp_ms}.png beside colour frame {}",
                        color_path.display()
                    ),
                })?;
            let path = &stream.depth[i].1;
            let depth = image::open(path)
                .map_err(|e| decode_error(path, e))?
                .to_luma16();
            if what.color() && depth.dimensions() != (width, height) {
                return Err(EpisodeError::Invalid {
                    path: path.display().to_string(),
                    field: "size".into(),
                    expected: format!(
                        "{width}x{height} like its colour frame, found {}x{}",
                        depth.width(),
                        depth.height()
                    ),
                });
            }
            (width, height) = depth.dimensions();
            let scale = stream.depth_scale_m();
            depth
                .pixels()
                .map(|p| (f64::from(p[0]) * scale) as f32)
                .collect()
        } else {
            Vec::new()
        };
        Ok(Frame {
            episode: self
                .dir
                .file_name()
                .map(|n| n.to_string_lossy().to_string())
                .unwrap_or_default(),
            embodiment: if self.name.human {
                Embodiment::Human
            } else {
                Embodiment::Robot
            },
            camera: stream.serial.clone(),
            timestamp_ms: *timestamp_ms,
            label: self.label_at(*timestamp_ms),
            width,
            height,
            color_rgb,
            depth_m,
            intrinsics: stream.intrinsics,
            world_to_camera: stream.world_to_camera,
            tcp: self
                .tcp
                .get(&stream.serial)
                .and_then(|m| m.get(timestamp_ms))
                .copied(),
            gripper_width_m: self
                .gripper_width_mm
                .get(timestamp_ms)
                .map(|mm| mm / 1000.0),
        })
    }

    /// Checks that every camera's colour (and depth, where present) frames match the
    /// timestamps its `timestamps.npy` lists; an error names the episode and the file.
    pub fn check_frames(&self) -> Result<(), EpisodeError> {
        for stream in &self.cameras {
            let path = self
                .dir
                .join(layout::camera_dir(&stream.serial))
                .join(layout::TIMESTAMPS_FILE);
            if !path.exists() {
                continue;
            }
            let value = read_npy(&path)?;
            for (key, files) in [("color", &stream.color), ("depth", &stream.depth)] {
                let Some(list) = value.get(key).and_then(Value::as_list) else {
                    continue;
                };
                let listed: Vec<u64> = list
                    .iter()
                    .filter_map(|v| v.as_i64())
                    .map(|t| t as u64)
                    .collect();
                if key == "depth" && files.is_empty() {
                    continue;
                }
                let found: Vec<u64> = files.iter().map(|(t, _)| *t).collect();
                if listed != found {
                    let missing = listed.iter().find(|t| !found.contains(t));
                    return Err(EpisodeError::Invalid {
                        path: path.display().to_string(),
                        field: format!("{key} frames"),
                        expected: format!(
                            "{} {key} files as listed, found {} in {}{}",
                            listed.len(),
                            found.len(),
                            self.dir
                                .join(layout::camera_dir(&stream.serial))
                                .join(key)
                                .display(),
                            missing.map_or(String::new(), |t| format!(" (first missing: {t})"))
                        ),
                    });
                }
            }
        }
        Ok(())
    }

    /// The simulated trace and its frame ticks (alignsim episodes only).
    pub fn trace(&self) -> Result<(Trace, Vec<usize>), EpisodeError> {
        let path = self.dir.join(layout::TRACE_FILE);
        trace_from_value(&read_npy(&path)?, &path.display().to_string())
    }
}
