//! The RH20T dataset as released: a root of `RH20T_cfgN/` folders, one configuration folder, or
//! one scene folder; scenes paired with their `_human` twins by name; depth optionally in a
//! mirrored tree; the upstream label CSVs joined by timestamp. Every scene is opened leniently:
//! what is missing or malformed is a [`Problem`] of that scene, never fatal for the dataset.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::LazyLock;

use regex::Regex;
use serde::Serialize;

use super::labels::{LabelFile, LabelLookup, LabelMatch, Problem, Rh20tError};
use crate::formats::episode::layout::{self, EpisodeName, parse_episode_name};
use crate::formats::episode::{Episode, OpenOptions};
use crate::vocab::phase::Phase;

/// How to read a dataset.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReadOptions {
    /// A tree mirroring the root that holds the depth frames (RH20T ships depth apart).
    pub depth_root: Option<PathBuf>,
    /// A folder of upstream label CSVs (`*_Labelled_{Robot|Human}_TTTT.csv`).
    pub labels: Option<PathBuf>,
    /// The camera whose frames are labelled (and trained on); `None`: 104122061850 where a
    /// scene has it, else its first in serial order.
    pub camera: Option<String>,
    /// Keep demonstrations rated 0 (emergency stop) or 1 (failed); excluded by default.
    pub include_failed: bool,
}

/// A scene folder found under the root.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SceneEntry {
    pub dir: PathBuf,
    /// Its folder in the depth tree, when one was given.
    pub depth_dir: Option<PathBuf>,
    pub folder: String,
    pub name: EpisodeName,
}

/// Scene folders under `root` (a root of `RH20T_cfgN/` folders, a configuration folder or a
/// scene folder), sorted by path; folders that look like neither are ignored.
pub fn discover(root: &Path, depth_root: Option<&Path>) -> Result<Vec<SceneEntry>, Rh20tError> {
    let io = |path: &Path, source| Rh20tError::Io {
        path: path.display().to_string(),
        source,
    };
    let folder_name = |p: &Path| p.file_name().map(|n| n.to_string_lossy().to_string());
    let scene_dirs = |dir: &Path| -> Result<Vec<PathBuf>, Rh20tError> {
        let mut out = Vec::new();
        for entry in std::fs::read_dir(dir).map_err(|e| io(dir, e))? {
            let path = entry.map_err(|e| io(dir, e))?.path();
            if path.is_dir() && folder_name(&path).is_some_and(|n| parse_episode_name(&n).is_some())
            {
                out.push(path);
            }
        }
        Ok(out)
    };
    let mut dirs = Vec::new();
    if folder_name(root).is_some_and(|n| parse_episode_name(&n).is_some()) {
        dirs.push(root.to_path_buf());
    } else {
        dirs = scene_dirs(root)?;
        if dirs.is_empty() {
            for entry in std::fs::read_dir(root).map_err(|e| io(root, e))? {
                let path = entry.map_err(|e| io(root, e))?.path();
                if path.is_dir() && folder_name(&path).is_some_and(|n| n != layout::CALIB_DIR) {
                    dirs.extend(scene_dirs(&path)?);
                }
            }
        }
    }
    dirs.sort();
    if dirs.is_empty() {
        return Err(Rh20tError::Parse {
            path: root.display().to_string(),
            line: 0,
            message: "no RH20T scene folders (task_XXXX_user_XXXX_scene_XXXX_cfg_XXXX) here, in \
                      its subfolders (RH20T_cfgN/) or as the folder itself"
                .into(),
        });
    }
    Ok(dirs
        .into_iter()
        .map(|dir| {
            let folder = folder_name(&dir).expect("named");
            let name = parse_episode_name(&folder).expect("filtered");
            let depth_dir = depth_root.map(|d| match dir.strip_prefix(root) {
                Ok(rel) => d.join(rel),
                Err(_) => d.join(&folder),
            });
            SceneEntry {
                dir,
                depth_dir,
                folder,
                name,
            }
        })
        .collect())
}

static LABEL_FILE: LazyLock<Regex> =
    LazyLock::new(|| Regex::new(r"^(.+)_Labelled_(Robot|Human)_(\d+)\.csv$").expect("valid regex"));

/// Label lookups by (human demonstration, task).
type Lookups = BTreeMap<(bool, u32), LabelLookup>;

/// The label CSVs of a folder by (human, task), parsed; their problems and the number of files
/// read are returned too.
fn read_label_dir(dir: &Path) -> Result<(Lookups, Vec<Problem>, usize), Rh20tError> {
    let mut files: BTreeMap<(bool, u32), Vec<LabelFile>> = BTreeMap::new();
    let mut problems = Vec::new();
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|source| Rh20tError::Io {
            path: dir.display().to_string(),
            source,
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    paths.sort();
    let mut count = 0;
    for path in paths {
        let Some(name) = path.file_name().map(|n| n.to_string_lossy().to_string()) else {
            continue;
        };
        let Some(caps) = LABEL_FILE.captures(&name) else {
            if name.ends_with(".csv") {
                problems.push(Problem::new(
                    &path,
                    "not named CAMERA_Labelled_{Robot|Human}_TTTT.csv: ignored",
                ));
            }
            continue;
        };
        let human = &caps[2] == "Human";
        let Ok(task) = caps[3].parse::<u32>() else {
            continue;
        };
        match LabelFile::read(&path) {
            Ok(file) => {
                problems.extend(file.problems.iter().cloned());
                files.entry((human, task)).or_default().push(file);
                count += 1;
            }
            Err(e) => problems.push(Problem::new(&path, e.to_string())),
        }
    }
    if count == 0 {
        problems.push(Problem::new(
            dir,
            "no label CSVs (CAMERA_Labelled_{Robot|Human}_TTTT.csv)",
        ));
    }
    let lookups = files
        .into_iter()
        .map(|(key, files)| (key, LabelLookup::from_files(&files)))
        .collect();
    Ok((lookups, problems, count))
}

/// One scene, opened.
#[derive(Clone, Debug)]
pub struct Scene {
    pub entry: SceneEntry,
    pub episode: Episode,
    /// `metadata.json`'s rating (0 emergency stop, 1 failed, 2-9 quality), if present.
    pub rating: Option<i64>,
    /// Why it is left out of training (a failed demonstration), if it is.
    pub excluded: Option<String>,
    /// Index of the labelled camera in `episode.cameras`, if the scene has it.
    pub camera: Option<usize>,
    /// Colour frames of that camera with a label.
    pub labelled_frames: usize,
}

/// A dataset root, every scene opened.
#[derive(Clone, Debug)]
pub struct Dataset {
    pub root: PathBuf,
    pub options: ReadOptions,
    pub scenes: Vec<Scene>,
    /// Problems of the dataset as a whole (label files) and of every scene, in scene order.
    pub problems: Vec<Problem>,
    /// Label CSVs read.
    pub label_files: usize,
}

impl Dataset {
    pub fn open(root: &Path, options: &ReadOptions) -> Result<Dataset, Rh20tError> {
        let entries = discover(root, options.depth_root.as_deref())?;
        let (lookups, mut problems, label_files) = match &options.labels {
            Some(dir) => read_label_dir(dir)?,
            None => (BTreeMap::new(), Vec::new(), 0),
        };
        let mut scenes = Vec::new();
        for entry in entries {
            if let Some(depth_dir) = &entry.depth_dir
                && !depth_dir.is_dir()
            {
                problems.push(Problem::new(depth_dir, "depth folder missing"));
            }
            let open = OpenOptions {
                depth_dir: entry.depth_dir.clone().filter(|d| d.is_dir()),
                lenient: true,
            };
            let mut episode = match Episode::open_with(&entry.dir, &open) {
                Ok(episode) => episode,
                Err(e) => {
                    problems.push(Problem::new(&entry.dir, e.to_string()));
                    continue;
                }
            };
            problems.append(&mut episode.problems);
            let rating = episode.metadata.get("rating").and_then(|r| {
                r.as_i64()
                    .or_else(|| r.as_f64().map(|f| f as i64))
                    .or_else(|| r.as_str().and_then(|s| s.trim().parse().ok()))
            });
            let metadata_path = entry.dir.join(layout::METADATA_FILE);
            let excluded = match rating {
                Some(r @ (0 | 1)) if !options.include_failed => {
                    let what = if r == 0 { "emergency stop" } else { "failed" };
                    let reason = format!("rating {r} ({what}): excluded (include_failed keeps it)");
                    problems.push(Problem::new(&metadata_path, &reason));
                    Some(reason)
                }
                _ => None,
            };
            if rating.is_none() && !episode.metadata.is_null() {
                problems.push(Problem::new(&metadata_path, "no rating"));
            }
            let camera = match &options.camera {
                Some(serial) => match episode.camera_index(serial) {
                    Ok(c) => Some(c),
                    Err(reason) => {
                        problems.push(Problem::new(&entry.dir, reason));
                        None
                    }
                },
                None if episode.cameras.is_empty() => {
                    problems.push(Problem::new(&entry.dir, "no cam_<serial> folder"));
                    None
                }
                None => Some(episode.default_camera()),
            };
            if options.labels.is_some()
                && let Some(c) = camera
            {
                let stream = &episode.cameras[c];
                let lookup = lookups.get(&(entry.name.human, entry.name.task));
                let mut unmatched = 0;
                let mut blank = 0;
                let mut labels: Vec<(u64, Option<Phase>)> = Vec::new();
                for (ts, _) in &stream.color {
                    match lookup.map(|l| l.label_at(*ts, stream.tolerance_ms)) {
                        None | Some(LabelMatch::Unmatched) => unmatched += 1,
                        Some(m) => match m.phase() {
                            Some(phase) => labels.push((*ts, Some(phase))),
                            None => blank += 1,
                        },
                    }
                }
                let frames = stream.color.len();
                let labels_dir = options.labels.as_deref().expect("checked");
                if lookup.is_none() {
                    problems.push(Problem::new(
                        labels_dir,
                        format!(
                            "no label CSV for task {:04} ({}) used by {}",
                            entry.name.task,
                            if entry.name.human { "Human" } else { "Robot" },
                            entry.folder
                        ),
                    ));
                } else {
                    let cam_dir = entry.dir.join(layout::camera_dir(&stream.serial));
                    if unmatched > 0 {
                        problems.push(Problem::new(
                            &cam_dir,
                            format!(
                                "{unmatched} of {frames} colour frames have no label row within {} ms",
                                stream.tolerance_ms
                            ),
                        ));
                    }
                    if blank > 0 {
                        problems.push(Problem::new(
                            &cam_dir,
                            format!("{blank} of {frames} colour frames match a blank label"),
                        ));
                    }
                }
                episode.labels = labels;
            }
            let labelled_frames = camera.map_or(0, |c| {
                episode.cameras[c]
                    .color
                    .iter()
                    .filter(|(ts, _)| episode.label_at(*ts).is_some())
                    .count()
            });
            scenes.push(Scene {
                entry,
                episode,
                rating,
                excluded,
                camera,
                labelled_frames,
            });
        }
        Ok(Dataset {
            root: root.to_path_buf(),
            options: options.clone(),
            scenes,
            problems,
            label_files,
        })
    }

    /// (robot, human) scene indices of the same task/user/scene/cfg/repeat, by name only.
    pub fn pairs(&self) -> Vec<(usize, usize)> {
        let key = |n: &EpisodeName| (n.task, n.user, n.scene, n.cfg, n.repeat);
        let humans: BTreeMap<_, usize> = self
            .scenes
            .iter()
            .enumerate()
            .filter(|(_, s)| s.entry.name.human)
            .map(|(i, s)| (key(&s.entry.name), i))
            .collect();
        self.scenes
            .iter()
            .enumerate()
            .filter(|(_, s)| !s.entry.name.human)
            .filter_map(|(i, s)| humans.get(&key(&s.entry.name)).map(|&h| (i, h)))
            .collect()
    }

    /// What `rh20t inspect` reports.
    pub fn inspection(&self) -> Inspection {
        let mut cameras: Vec<String> = self
            .scenes
            .iter()
            .flat_map(|s| s.episode.cameras.iter().map(|c| c.serial.clone()))
            .collect();
        cameras.sort();
        cameras.dedup();
        let mut resolutions: BTreeMap<String, Vec<[u32; 2]>> = BTreeMap::new();
        let mut phase_frames: BTreeMap<String, usize> = Phase::ALL
            .iter()
            .map(|p| (p.name().to_string(), 0))
            .collect();
        let mut frames = 0;
        let mut labelled_frames = 0;
        let mut scene_rows = Vec::new();
        for scene in &self.scenes {
            for stream in &scene.episode.cameras {
                frames += stream.color.len();
                let sizes = resolutions.entry(stream.serial.clone()).or_default();
                if !sizes.contains(&[stream.width, stream.height]) {
                    sizes.push([stream.width, stream.height]);
                }
            }
            if let Some(c) = scene.camera {
                for (ts, _) in &scene.episode.cameras[c].color {
                    if let Some(phase) = scene.episode.label_at(*ts) {
                        *phase_frames.entry(phase.name().to_string()).or_default() += 1;
                        labelled_frames += 1;
                    }
                }
            }
            scene_rows.push(SceneSummary {
                name: scene.entry.folder.clone(),
                path: scene.entry.dir.display().to_string(),
                cameras: scene
                    .episode
                    .cameras
                    .iter()
                    .map(|c| CameraSummary {
                        serial: c.serial.clone(),
                        frames: c.color.len(),
                        depth_frames: c.depth.len(),
                        width: c.width,
                        height: c.height,
                        video: c.source != crate::formats::episode::FrameSource::Extracted,
                    })
                    .collect(),
                rating: scene.rating,
                excluded: scene.excluded.is_some(),
                labelled_frames: scene.labelled_frames,
            });
        }
        Inspection {
            root: self.root.display().to_string(),
            scenes: self.scenes.len(),
            pairs: self.pairs().len(),
            excluded: self.scenes.iter().filter(|s| s.excluded.is_some()).count(),
            cameras,
            resolutions,
            frames,
            labelled_camera: self.options.camera.clone(),
            label_files: self.label_files,
            labelled_frames,
            phase_frames,
            scene_list: scene_rows,
            problems: self.problems.clone(),
        }
    }
}

/// One camera of one scene in an [`Inspection`].
#[derive(Clone, Debug, Serialize)]
pub struct CameraSummary {
    pub serial: String,
    pub frames: usize,
    pub depth_frames: usize,
    pub width: u32,
    pub height: u32,
    /// Raw release (videos) rather than extracted frames.
    pub video: bool,
}

/// One scene in an [`Inspection`].
#[derive(Clone, Debug, Serialize)]
pub struct SceneSummary {
    pub name: String,
    pub path: String,
    pub cameras: Vec<CameraSummary>,
    pub rating: Option<i64>,
    pub excluded: bool,
    pub labelled_frames: usize,
}

/// The summary `rh20t inspect --json` prints.
#[derive(Clone, Debug, Serialize)]
pub struct Inspection {
    pub root: String,
    /// Scene folders opened (robot and human).
    pub scenes: usize,
    /// Robot scenes with a `_human` twin.
    pub pairs: usize,
    /// Scenes left out of training (failed demonstrations).
    pub excluded: usize,
    /// Camera serials seen, sorted.
    pub cameras: Vec<String>,
    /// Serial -> the [width, height] its frames have.
    pub resolutions: BTreeMap<String, Vec<[u32; 2]>>,
    /// Colour frames found, every camera of every scene.
    pub frames: usize,
    /// The labelled camera asked for (`None`: each scene's first).
    pub labelled_camera: Option<String>,
    pub label_files: usize,
    /// Frames of the labelled camera with a label.
    pub labelled_frames: usize,
    /// Phase name -> labelled frames.
    pub phase_frames: BTreeMap<String, usize>,
    #[serde(rename = "scene_details")]
    pub scene_list: Vec<SceneSummary>,
    pub problems: Vec<Problem>,
}
