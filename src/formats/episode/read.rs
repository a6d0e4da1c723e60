//! Reading episodes back: lazily, frame by frame, into the types the training code consumes.
//! Works on alignsim's output and on RH20T's extracted layout (missing metadata keys and calib
//! folders are tolerated; what is missing is `None`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::Isometry3;

use super::layout::{self, CALIB_WIDTH, EpisodeName, parse_episode_name};
use super::manifest::Manifest;
use super::trace_io::trace_from_value;
use super::{EpisodeError, Problem};
use crate::formats::npy::{self, Value};
use crate::scene::Embodiment;
use crate::scene::camera::Intrinsics;
use crate::synth::sim::Trace;
use crate::vocab::phase::Phase;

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

/// Where a camera's frames are stored.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum FrameSource {
    /// `color/<ts>.jpg|png` and `depth/<ts>.png` (alignsim's output, RH20T's extracted layout).
    Extracted,
    /// RH20T's raw release: `color.mp4` (and `depth.mp4`) with `timestamps.npy`; frames are
    /// read after `alignsim rh20t extract`.
    Video {
        color: PathBuf,
        depth: Option<PathBuf>,
    },
}

/// What a colour frame is joined with: the nearest depth frame, TCP and gripper samples within
/// the stream's tolerance (half its median colour frame gap), `None` where nothing is that close.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FrameJoin {
    /// Index into [`CameraStream::depth`].
    pub depth: Option<usize>,
    /// TCP in this camera's frame: x, y, z, qw, qx, qy, qz.
    pub tcp: Option<[f64; 7]>,
    pub gripper_width_mm: Option<f64>,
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
    pub source: FrameSource,
    /// (timestamp, file) of every colour and depth frame, in timestamp order (the video file
    /// for every entry of a [`FrameSource::Video`] stream).
    pub color: Vec<(u64, PathBuf)>,
    pub depth: Vec<(u64, PathBuf)>,
    /// One per colour frame.
    pub joins: Vec<FrameJoin>,
    /// Largest timestamp difference (ms) a join accepts.
    pub tolerance_ms: u64,
}

impl CameraStream {
    /// Metres per stored depth unit (see [`layout::depth_units_per_m`]).
    pub fn depth_scale_m(&self) -> f64 {
        1.0 / layout::depth_units_per_m(&self.serial)
    }

    /// Whether colour frame `index` has a depth frame joined to it.
    pub fn has_depth(&self, index: usize) -> bool {
        self.joins.get(index).is_some_and(|j| j.depth.is_some())
    }
}

/// Half the median gap between consecutive timestamps (sorted input); 0 for fewer than two.
pub fn half_median_gap_ms(timestamps: &[u64]) -> u64 {
    let mut gaps: Vec<u64> = timestamps.windows(2).map(|w| w[1] - w[0]).collect();
    if gaps.is_empty() {
        return 0;
    }
    gaps.sort_unstable();
    gaps[gaps.len() / 2] / 2
}

/// The key of `map` nearest to `t` within `tolerance` (the earlier one on a tie).
pub fn nearest_within<V>(map: &BTreeMap<u64, V>, t: u64, tolerance: u64) -> Option<(u64, &V)> {
    let below = map.range(..=t).next_back();
    let above = map.range(t..).next();
    let best = match (below, above) {
        (Some(b), Some(a)) => {
            if t - b.0 <= a.0 - t {
                b
            } else {
                a
            }
        }
        (Some(b), None) => b,
        (None, Some(a)) => a,
        (None, None) => return None,
    };
    (best.0.abs_diff(t) <= tolerance).then_some((*best.0, best.1))
}

/// The index of the item of `sorted` (ascending by `key`) whose key is nearest to `t` within
/// `tolerance` (the earlier one on a tie).
pub fn nearest_in_sorted<T>(
    sorted: &[T],
    t: u64,
    tolerance: u64,
    key: impl Fn(&T) -> u64,
) -> Option<usize> {
    let after = sorted.partition_point(|item| key(item) < t);
    let distance = |k: usize| key(&sorted[k]).abs_diff(t);
    [
        after.checked_sub(1),
        (after < sorted.len()).then_some(after),
    ]
    .into_iter()
    .flatten()
    .min_by_key(|&k| distance(k))
    .filter(|&k| distance(k) <= tolerance)
}

/// How [`Episode::open_with`] reads.
#[derive(Clone, Debug, Default)]
pub struct OpenOptions {
    /// The episode's folder in a separate depth tree (RH20T ships depth apart); `None`: depth
    /// beside colour.
    pub depth_dir: Option<PathBuf>,
    /// Unreadable or malformed files become [`Episode::problems`] instead of errors (RH20T:
    /// one bad scene must not stop a dataset).
    pub lenient: bool,
}

/// Collects problems; in strict mode a fault is an error.
struct Problems {
    lenient: bool,
    list: Vec<Problem>,
}

impl Problems {
    fn notice(&mut self, path: &Path, reason: impl Into<String>) {
        self.list.push(Problem::new(path, reason));
    }

    /// `Ok(None)` and a problem for an error in lenient mode; the error otherwise.
    fn fault<T>(&mut self, result: Result<T, EpisodeError>) -> Result<Option<T>, EpisodeError> {
        match result {
            Ok(value) => Ok(Some(value)),
            Err(e) if self.lenient => {
                let (path, reason) = split_error(&e);
                self.list.push(Problem { path, reason });
                Ok(None)
            }
            Err(e) => Err(e),
        }
    }
}

/// (path, reason) of an error, for a [`Problem`].
fn split_error(e: &EpisodeError) -> (String, String) {
    let text = e.to_string();
    match e {
        EpisodeError::Io { path, .. }
        | EpisodeError::Invalid { path, .. }
        | EpisodeError::Npy { path, .. }
        | EpisodeError::Decode { path, .. }
        | EpisodeError::Version { path, .. } => {
            let reason = text
                .strip_prefix(path.as_str())
                .map(|r| r.trim_start_matches(':').trim().to_string())
                .unwrap_or(text.clone());
            (path.clone(), reason)
        }
        EpisodeError::Encode(_) => (String::new(), text),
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
    /// (timestamp, label) rows of `labels.csv` (or labels joined from elsewhere), sorted by
    /// timestamp; empty when absent.
    pub labels: Vec<(u64, Option<Phase>)>,
    pub cameras: Vec<CameraStream>,
    /// The calibration folder's poses (empty without one).
    pub calib: Calib,
    /// What was missing or wrong but did not stop the reading (missing calib, unmatched
    /// timestamps, NaN rows; in lenient mode also unreadable files).
    pub problems: Vec<Problem>,
}

/// What `calib/<metadata.calib>/` says of poses: every serial's extrinsics (also of cameras
/// without a `cam_<serial>` folder, such as an in-hand camera left out) and the calibration
/// TCP (`tcp.npy`, its raw values: RH20T's robots store different conventions).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Calib {
    pub world_to_camera: Vec<(String, Isometry3<f64>)>,
    pub tcp: Option<Vec<f64>>,
}

impl Calib {
    fn read(extrinsics: Option<&Value>, tcp: Option<&Value>) -> Calib {
        let world_to_camera = match extrinsics {
            Some(Value::Dict(entries)) => entries
                .iter()
                .filter_map(|(k, v)| Some((k.as_str()?.to_string(), isometry_from(v)?)))
                .collect(),
            _ => Vec::new(),
        };
        Calib {
            world_to_camera,
            tcp: tcp.and_then(array_f64),
        }
    }

    /// The calibration extrinsics (world to camera) of `serial`.
    pub fn world_to(&self, serial: &str) -> Option<&Isometry3<f64>> {
        self.world_to_camera
            .iter()
            .find(|(s, _)| s == serial)
            .map(|(_, pose)| pose)
    }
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
    let rows: [[f64; 4]; 4] = std::array::from_fn(|r| std::array::from_fn(|c| m[4 * r + c]));
    Some(crate::scene::camera::isometry_from_rows(&rows))
}

/// Open videos kept between frame requests (most recently used last), so reading an
/// episode's frames in order decodes each once; bounded, as each holds its file in memory.
static OPEN_VIDEOS: std::sync::Mutex<Vec<crate::formats::video::VideoFrames>> =
    std::sync::Mutex::new(Vec::new());
const OPEN_VIDEOS_MAX: usize = 24;

fn video_error(e: crate::formats::video::VideoError) -> EpisodeError {
    match e {
        crate::formats::video::VideoError::Io { path, source } => EpisodeError::Io { path, source },
        crate::formats::video::VideoError::Format { path, message } => {
            EpisodeError::Decode { path, message }
        }
    }
}

/// Frame `index` of a video, through [`OPEN_VIDEOS`]: a reader is taken out while it decodes
/// (other threads open their own), then put back.
fn video_frame(
    path: &Path,
    index: usize,
    rgb: bool,
) -> Result<crate::formats::video::DecodedFrame, EpisodeError> {
    let taken = {
        let mut open = OPEN_VIDEOS.lock().unwrap_or_else(|p| p.into_inner());
        open.iter()
            .rposition(|v| v.path() == path)
            .map(|i| open.remove(i))
    };
    let mut video = match taken {
        Some(video) => video,
        None => crate::formats::video::VideoFrames::open(path).map_err(video_error)?,
    };
    let frame = video.frame(index, rgb).map_err(video_error);
    let mut open = OPEN_VIDEOS.lock().unwrap_or_else(|p| p.into_inner());
    open.push(video);
    if open.len() > OPEN_VIDEOS_MAX {
        open.remove(0);
    }
    frame
}

/// Bytes that identify stored frame `index` of `path` (what content-addressed caches hash):
/// a frame file's own bytes, or for a video a record of the video's SHA-256 and the frame's
/// index (a video's digest is computed once per process).
pub fn stored_frame_bytes(path: &Path, index: usize) -> Result<Vec<u8>, EpisodeError> {
    use sha2::{Digest, Sha256};
    static DIGESTS: std::sync::Mutex<BTreeMap<PathBuf, [u8; 32]>> =
        std::sync::Mutex::new(BTreeMap::new());
    if path.extension().is_none_or(|e| e != "mp4") {
        return std::fs::read(path).map_err(|e| EpisodeError::io(path, e));
    }
    let known = DIGESTS
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .get(path)
        .copied();
    let digest = match known {
        Some(d) => d,
        None => {
            let bytes = std::fs::read(path).map_err(|e| EpisodeError::io(path, e))?;
            let d: [u8; 32] = Sha256::digest(&bytes).into();
            DIGESTS
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .insert(path.to_path_buf(), d);
            d
        }
    };
    let mut record = b"alignsim video frame ".to_vec();
    record.extend_from_slice(&digest);
    record.extend_from_slice(&(index as u64).to_le_bytes());
    Ok(record)
}

/// A raw-release video's container facts and its frames named by the listed timestamps (the
/// shorter of the two counts; a mismatch is noted).
fn video_frames(
    video: &Path,
    listed: Vec<u64>,
    problems: &mut Problems,
) -> Result<(crate::formats::video::VideoInfo, Vec<(u64, PathBuf)>), EpisodeError> {
    let info = crate::formats::video::probe(video).map_err(video_error)?;
    if info.frames != listed.len() {
        problems.notice(
            video,
            format!(
                "{} video frames, timestamps.npy lists {} (the shorter is used)",
                info.frames,
                listed.len()
            ),
        );
    }
    let frames = listed
        .into_iter()
        .take(info.frames)
        .map(|t| (t, video.to_path_buf()))
        .collect();
    Ok((info, frames))
}

/// One `cam_<serial>/` folder: extracted frames, or the raw release's videos.
fn open_stream(
    camera_dir: &Path,
    depth_camera_dir: &Path,
    serial: String,
    problems: &mut Problems,
) -> Result<CameraStream, EpisodeError> {
    let mut color = timestamped_files(&camera_dir.join("color"))?;
    let mut depth = timestamped_files(&depth_camera_dir.join("depth"))?;
    let color_video = camera_dir.join(layout::COLOR_VIDEO_FILE);
    let (source, width, height) = if color.is_empty() && color_video.exists() {
        let timestamps_path = camera_dir.join(layout::TIMESTAMPS_FILE);
        let listed = read_npy(&timestamps_path)?;
        let color_ts =
            listed_timestamps(&listed, "color").ok_or_else(|| EpisodeError::Invalid {
                path: timestamps_path.display().to_string(),
                field: "color".into(),
                expected: "a list of millisecond timestamps".into(),
            })?;
        let (info, frames) = video_frames(&color_video, color_ts, problems)?;
        color = frames;
        let depth_video = depth_camera_dir.join(layout::DEPTH_VIDEO_FILE);
        let depth_video = depth_video.exists().then_some(depth_video);
        if let Some(video) = &depth_video {
            let depth_ts = listed_timestamps(&listed, "depth").unwrap_or_default();
            depth = video_frames(video, depth_ts, problems)?.1;
        }
        (
            FrameSource::Video {
                color: color_video,
                depth: depth_video,
            },
            info.width,
            info.height,
        )
    } else {
        let (width, height) = match color.first() {
            Some((_, path)) => image::image_dimensions(path).map_err(|e| EpisodeError::Decode {
                path: path.display().to_string(),
                message: e.to_string(),
            })?,
            None => {
                problems.notice(camera_dir, "no colour frames (color/<ts>.jpg or color.mp4)");
                (0, 0)
            }
        };
        (FrameSource::Extracted, width, height)
    };
    Ok(CameraStream {
        serial,
        intrinsics: None,
        world_to_camera: None,
        width,
        height,
        source,
        color,
        depth,
        joins: Vec::new(),
        tolerance_ms: 0,
    })
}

/// Joins every colour frame with the nearest depth frame, TCP and gripper sample within half
/// the median colour frame gap; what stays unmatched is noted. Gripper data is taken from the
/// camera's own serial, else from whichever serial holds the most samples.
fn join_stream(
    stream: &mut CameraStream,
    tcp: &Streams<[f64; 7]>,
    gripper: &Streams<f64>,
    camera_dir: &Path,
    problems: &mut Problems,
) {
    let color_ts: Vec<u64> = stream.color.iter().map(|(t, _)| *t).collect();
    stream.tolerance_ms = half_median_gap_ms(&color_ts);
    let tolerance = stream.tolerance_ms;
    let depth: BTreeMap<u64, usize> = stream
        .depth
        .iter()
        .enumerate()
        .map(|(i, (t, _))| (*t, i))
        .collect();
    let own_tcp = tcp.get(&stream.serial);
    let own_gripper = gripper
        .get(&stream.serial)
        .filter(|m| !m.is_empty())
        .or_else(|| gripper.values().max_by_key(|m| m.len()));
    stream.joins = color_ts
        .iter()
        .map(|&t| FrameJoin {
            depth: nearest_within(&depth, t, tolerance).map(|(_, i)| *i),
            tcp: own_tcp.and_then(|m| nearest_within(m, t, tolerance).map(|(_, p)| *p)),
            gripper_width_mm: own_gripper
                .and_then(|m| nearest_within(m, t, tolerance).map(|(_, w)| *w)),
        })
        .collect();
    let frames = color_ts.len();
    if frames == 0 {
        return;
    }
    let unmatched = |f: fn(&FrameJoin) -> bool| stream.joins.iter().filter(|j| !f(j)).count();
    let note = |problems: &mut Problems, what: &str, count: usize| {
        if count > 0 {
            problems.notice(
                camera_dir,
                format!("{count} of {frames} colour frames have no {what} within {tolerance} ms"),
            );
        }
    };
    if depth.is_empty() {
        problems.notice(camera_dir, "no depth frames");
    } else {
        note(problems, "depth frame", unmatched(|j| j.depth.is_some()));
    }
    if !tcp.is_empty() {
        match own_tcp {
            Some(_) => note(problems, "TCP sample", unmatched(|j| j.tcp.is_some())),
            None => problems.notice(
                camera_dir,
                "transformed/tcp.npy has no entry for this serial",
            ),
        }
    }
    if !gripper.is_empty() {
        note(
            problems,
            "gripper sample",
            unmatched(|j| j.gripper_width_mm.is_some()),
        );
    }
}

/// Per-serial TCP poses and gripper widths of `transformed/`, NaN rows dropped.
type Streams<V> = BTreeMap<String, BTreeMap<u64, V>>;

fn read_tcp(value: &Value, path: &Path, problems: &mut Problems) -> Streams<[f64; 7]> {
    let mut tcp = Streams::new();
    let Value::Dict(per_camera) = value else {
        problems.notice(path, "expected a dict serial -> list of {timestamp, tcp}");
        return tcp;
    };
    for (serial, list) in per_camera {
        let (Some(serial), Some(list)) = (serial.as_str(), list.as_list()) else {
            problems.notice(path, "an entry is not serial -> list");
            continue;
        };
        let (mut nan, mut malformed) = (0, 0);
        let mut poses = BTreeMap::new();
        for entry in list {
            let row = (|| {
                let ts = entry.get("timestamp")?.as_i64()?;
                let v = array_f64(entry.get("tcp")?)?;
                (v.len() >= 7 && ts >= 0).then(|| (ts as u64, std::array::from_fn(|i| v[i])))
            })();
            match row {
                Some((_, pose)) if pose.iter().any(|x: &f64| !x.is_finite()) => nan += 1,
                Some((ts, pose)) => {
                    poses.insert(ts, pose);
                }
                None => malformed += 1,
            }
        }
        if nan > 0 {
            problems.notice(
                path,
                format!("{serial}: {nan} of {} rows hold NaN (dropped)", list.len()),
            );
        }
        if malformed > 0 {
            problems.notice(
                path,
                format!(
                    "{serial}: {malformed} of {} rows lack timestamp or a 7-value tcp (dropped)",
                    list.len()
                ),
            );
        }
        tcp.insert(serial.to_string(), poses);
    }
    tcp
}

fn read_gripper(value: &Value, path: &Path, problems: &mut Problems) -> Streams<f64> {
    let mut gripper = Streams::new();
    let Value::Dict(per_camera) = value else {
        problems.notice(path, "expected a dict serial -> {timestamp -> state}");
        return gripper;
    };
    for (serial, per_time) in per_camera {
        let (Some(serial), Value::Dict(per_time)) = (serial.as_str(), per_time) else {
            problems.notice(path, "an entry is not serial -> dict");
            continue;
        };
        let mut widths = BTreeMap::new();
        let (mut nan, mut malformed) = (0, 0);
        for (ts, state) in per_time {
            let width = state
                .get("gripper_info")
                .and_then(array_f64)
                .and_then(|v| v.first().copied());
            match (ts.as_i64(), width) {
                (Some(_), Some(w)) if !w.is_finite() => nan += 1,
                (Some(ts), Some(w)) if ts >= 0 => {
                    widths.insert(ts as u64, w);
                }
                _ => malformed += 1,
            }
        }
        if nan > 0 {
            problems.notice(
                path,
                format!(
                    "{serial}: {nan} of {} widths are NaN (dropped)",
                    per_time.len()
                ),
            );
        }
        if malformed > 0 {
            problems.notice(
                path,
                format!(
                    "{serial}: {malformed} of {} entries lack an integer timestamp or gripper_info[0] (dropped)",
                    per_time.len()
                ),
            );
        }
        gripper.insert(serial.to_string(), widths);
    }
    gripper
}

/// The timestamps `timestamps.npy` lists under `key`.
fn listed_timestamps(value: &Value, key: &str) -> Option<Vec<u64>> {
    let list = value.get(key)?.as_list()?;
    let mut out: Vec<u64> = list
        .iter()
        .filter_map(Value::as_i64)
        .filter(|t| *t >= 0)
        .map(|t| t as u64)
        .collect();
    out.sort_unstable();
    out.dedup();
    Some(out)
}

impl Episode {
    /// Opens an episode folder strictly: an unreadable or malformed file is an error; what is
    /// merely missing (calib, depth, `transformed/`) is `None` and noted in
    /// [`Episode::problems`].
    pub fn open(dir: &Path) -> Result<Episode, EpisodeError> {
        Episode::open_with(dir, &OpenOptions::default())
    }

    pub fn open_with(dir: &Path, options: &OpenOptions) -> Result<Episode, EpisodeError> {
        let mut problems = Problems {
            lenient: options.lenient,
            list: Vec::new(),
        };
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
            let parsed = std::fs::read(&metadata_path)
                .map_err(|e| EpisodeError::io(&metadata_path, e))
                .and_then(|bytes| {
                    serde_json::from_slice(&bytes).map_err(|e| EpisodeError::Invalid {
                        path: metadata_path.display().to_string(),
                        field: "metadata".into(),
                        expected: format!("JSON ({e})"),
                    })
                });
            problems.fault(parsed)?.unwrap_or(serde_json::Value::Null)
        } else {
            problems.notice(&metadata_path, "missing");
            serde_json::Value::Null
        };
        let labels_path = dir.join(layout::LABELS_FILE);
        let labels = if labels_path.exists() {
            problems
                .fault(parse_labels(&labels_path))?
                .unwrap_or_default()
        } else {
            Vec::new()
        };
        // Calibration: a sibling calib/<metadata.calib>/ folder (a number or a string).
        let calib_dir = match metadata.get("calib") {
            Some(serde_json::Value::Number(n)) => Some(n.to_string()),
            Some(serde_json::Value::String(s)) => Some(s.trim().to_string()),
            _ => None,
        }
        .map(|c| dir.parent().unwrap_or(dir).join(layout::CALIB_DIR).join(c));
        match &calib_dir {
            None => problems.notice(&metadata_path, "no calib key: no intrinsics or extrinsics"),
            Some(calib) if !calib.is_dir() => problems.notice(
                &metadata_path,
                format!("calib folder missing: {}", calib.display()),
            ),
            Some(_) => {}
        }
        let mut load_calib = |file: &str| -> Result<Option<Value>, EpisodeError> {
            match &calib_dir {
                Some(calib) if calib.join(file).exists() => {
                    Ok(problems.fault(read_npy(&calib.join(file)))?)
                }
                Some(calib) if calib.is_dir() => {
                    problems.notice(&calib.join(file), "missing");
                    Ok(None)
                }
                _ => Ok(None),
            }
        };
        let intrinsics = load_calib("intrinsics.npy")?;
        let extrinsics = load_calib("extrinsics.npy")?;
        // The calibration TCP only feeds the robot base frame: read when present, never a
        // problem when absent or unreadable (the base frame then names what it lacks).
        let calib_tcp = calib_dir
            .as_ref()
            .map(|c| c.join("tcp.npy"))
            .filter(|p| p.exists())
            .and_then(|p| read_npy(&p).ok());
        let calib = Calib::read(extrinsics.as_ref(), calib_tcp.as_ref());

        let tcp_path = dir.join(layout::TCP_FILE);
        let tcp = if tcp_path.exists() {
            match problems.fault(read_npy(&tcp_path))? {
                Some(value) => read_tcp(&value, &tcp_path, &mut problems),
                None => Streams::new(),
            }
        } else {
            Streams::new()
        };
        let gripper_path = dir.join(layout::GRIPPER_FILE);
        let gripper = if gripper_path.exists() {
            match problems.fault(read_npy(&gripper_path))? {
                Some(value) => read_gripper(&value, &gripper_path, &mut problems),
                None => Streams::new(),
            }
        } else {
            Streams::new()
        };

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
            let dir_name = camera_dir
                .file_name()
                .expect("named")
                .to_string_lossy()
                .to_string();
            let serial = dir_name["cam_".len()..].to_string();
            let depth_camera_dir = options
                .depth_dir
                .as_ref()
                .map_or(camera_dir.clone(), |d| d.join(&dir_name));
            let opened = open_stream(&camera_dir, &depth_camera_dir, serial, &mut problems);
            let Some(mut stream) = problems.fault(opened)? else {
                continue;
            };
            let key = Value::str(&stream.serial);
            let lookup = |v: &Option<Value>| match v {
                Some(Value::Dict(entries)) => entries
                    .iter()
                    .find(|(k, _)| *k == key)
                    .map(|(_, v)| v.clone()),
                _ => None,
            };
            stream.intrinsics =
                lookup(&intrinsics).and_then(|v| intrinsics_from(&v, stream.width, stream.height));
            stream.world_to_camera = calib.world_to(&stream.serial).copied();
            if calib_dir.as_ref().is_some_and(|c| c.is_dir())
                && (stream.intrinsics.is_none() || stream.world_to_camera.is_none())
            {
                problems.notice(
                    &camera_dir,
                    "no usable intrinsics (3x3 or 3x4) or extrinsics (4x4, element [0]) for this serial in the calib folder",
                );
            }
            join_stream(&mut stream, &tcp, &gripper, &camera_dir, &mut problems);
            cameras.push(stream);
        }
        Ok(Episode {
            dir: dir.to_path_buf(),
            name,
            metadata,
            labels,
            cameras,
            calib,
            problems: problems.list,
        })
    }

    /// The camera used when none is named: [`layout::OVERHEAD_SERIAL`] where present, else the
    /// first in serial order.
    pub fn default_camera(&self) -> usize {
        self.camera_index(layout::OVERHEAD_SERIAL).unwrap_or(0)
    }

    /// The index of the camera with this serial; `Err` names the serials there are.
    pub fn camera_index(&self, serial: &str) -> Result<usize, String> {
        self.cameras
            .iter()
            .position(|c| c.serial == serial)
            .ok_or_else(|| {
                let serials: Vec<&str> = self.cameras.iter().map(|c| c.serial.as_str()).collect();
                format!("no camera {serial} (has {})", serials.join(", "))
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
        // A stream's colour and depth may differ (colour video, extracted depth): by file.
        let is_video = |p: &Path| p.extension().is_some_and(|e| e == "mp4");
        let decode_error = |path: &Path, e: image::ImageError| EpisodeError::Decode {
            path: path.display().to_string(),
            message: e.to_string(),
        };
        let (mut width, mut height) = (stream.width, stream.height);
        let color_rgb = if !what.color() {
            Vec::new()
        } else if is_video(color_path) {
            let frame = video_frame(color_path, index, true)?;
            (width, height) = (frame.width, frame.height);
            frame.rgb
        } else {
            let color = image::open(color_path)
                .map_err(|e| decode_error(color_path, e))?
                .to_rgb8();
            (width, height) = color.dimensions();
            color.into_raw()
        };
        let join = stream.joins.get(index).copied().unwrap_or_default();
        let depth_m = if what.depth() {
            let i = join.depth.ok_or_else(|| EpisodeError::Invalid {
                path: color_path.display().to_string(),
                field: "depth".into(),
                expected: format!(
                    "a depth frame within {} ms of colour frame {} (none in {})",
                    stream.tolerance_ms,
                    color_path.display(),
                    stream
                        .depth
                        .first()
                        .and_then(|(_, p)| p.parent())
                        .map_or("depth/".into(), |p| p.display().to_string())
                ),
            })?;
            let path = &stream.depth[i].1;
            let (units, size) = if is_video(path) {
                let frame = video_frame(path, i, false)?;
                if frame.height % 2 != 0 {
                    return Err(EpisodeError::Decode {
                        path: path.display().to_string(),
                        message: format!("a two-plane depth frame of odd height {}", frame.height),
                    });
                }
                let h = frame.height / 2;
                (
                    crate::formats::video::depth_from_planes(&frame.luma, frame.width, h),
                    (frame.width, h),
                )
            } else {
                let depth = image::open(path)
                    .map_err(|e| decode_error(path, e))?
                    .to_luma16();
                let size = depth.dimensions();
                (depth.into_raw(), size)
            };
            if what.color() && size != (width, height) {
                return Err(EpisodeError::Invalid {
                    path: path.display().to_string(),
                    field: "size".into(),
                    expected: format!(
                        "{width}x{height} like its colour frame, found {}x{}",
                        size.0, size.1
                    ),
                });
            }
            (width, height) = size;
            let scale = stream.depth_scale_m();
            units
                .iter()
                .map(|&u| (f64::from(u) * scale) as f32)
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
            tcp: join.tcp,
            gripper_width_m: join.gripper_width_mm.map(|mm| mm / 1000.0),
        })
    }

    /// Checks that every camera's colour (and depth, where present) frames match the
    /// timestamps its `timestamps.npy` lists; an error names the episode and the file.
    pub fn check_frames(&self) -> Result<(), EpisodeError> {
        for stream in self
            .cameras
            .iter()
            .filter(|s| s.source == FrameSource::Extracted)
        {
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

#[cfg(test)]
mod tests {
    use super::nearest_in_sorted;

    #[test]
    fn nearest_in_sorted_takes_the_closest_within_tolerance_and_the_earlier_on_a_tie() {
        let ts = [100u64, 200, 300];
        let near = |t, tol| nearest_in_sorted(&ts, t, tol, |&x| x);
        assert_eq!(near(200, 0), Some(1), "exact");
        assert_eq!(near(240, 50), Some(1));
        assert_eq!(near(260, 50), Some(2));
        assert_eq!(near(250, 50), Some(1), "a tie goes to the earlier");
        assert_eq!(near(40, 50), None, "before the first, beyond the tolerance");
        assert_eq!(near(60, 50), Some(0));
        assert_eq!(near(340, 50), Some(2), "after the last");
        assert_eq!(near(360, 50), None);
        assert_eq!(nearest_in_sorted(&[] as &[u64], 5, 50, |&x| x), None);
    }
}
