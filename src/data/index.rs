//! The sample index: every labelled frame of the chosen camera of every episode under one or
//! more dataset roots, with where it came from.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::DataError;
use crate::episode::{Dataset, Episode, layout};
use crate::phase::Phase;
use crate::scene::Embodiment;

/// One episode of the index.
#[derive(Clone, Debug)]
pub struct EpisodeRef {
    /// Index of its root in [`SampleIndex::roots`].
    pub root: usize,
    /// Folder name (`task_..._cfg_...[_human]`).
    pub name: String,
    pub embodiment: Embodiment,
    pub task: u32,
    pub user: u32,
    pub scene: u32,
    pub cfg: u32,
    /// Camera stream used (index into `episode.cameras`).
    pub camera: usize,
    pub episode: Episode,
}

impl EpisodeRef {
    /// The key its robot/human twin shares: root, task, user, scene, cfg and repeat.
    pub fn pair_key(&self) -> String {
        let repeat = self
            .episode
            .name
            .repeat
            .map_or(String::new(), |r| format!("_{r}"));
        format!(
            "{}/task_{:04}_user_{:04}_scene_{:04}_cfg_{:04}{repeat}",
            self.root, self.task, self.user, self.scene, self.cfg
        )
    }

    /// "ROOT_INDEX/NAME", how splits and errors name it.
    pub fn id(&self) -> String {
        format!("{}/{}", self.root, self.name)
    }
}

/// One labelled frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Sample {
    /// Index into [`SampleIndex::episodes`].
    pub episode: u32,
    /// Frame index within the episode's camera stream.
    pub frame: u32,
    pub label: Phase,
}

/// A dataset root and what identifies its content.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct RootInfo {
    pub path: PathBuf,
    /// SHA-256 of its `manifest.json` (absent for folders without one, such as real RH20T).
    pub manifest_sha256: Option<String>,
}

/// Which frames to index.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IndexOptions {
    /// Camera serial to use; `None`: each episode's first camera in serial order (the overhead
    /// RH20T camera 104122061850 in the shipped scenes).
    pub camera: Option<String>,
    /// Embodiments to index; empty: both.
    pub embodiments: Vec<Embodiment>,
}

/// All labelled frames of all episodes of the given roots, in (root, episode name, frame)
/// order.
#[derive(Clone, Debug)]
pub struct SampleIndex {
    pub roots: Vec<RootInfo>,
    pub episodes: Vec<EpisodeRef>,
    pub samples: Vec<Sample>,
    /// Frames without a label (skipped).
    pub unlabelled: usize,
}

impl SampleIndex {
    pub fn build(roots: &[PathBuf], options: &IndexOptions) -> Result<SampleIndex, DataError> {
        if roots.is_empty() {
            return Err(DataError::Invalid("no --data folder given".into()));
        }
        let mut index = SampleIndex {
            roots: Vec::new(),
            episodes: Vec::new(),
            samples: Vec::new(),
            unlabelled: 0,
        };
        for (r, root) in roots.iter().enumerate() {
            if !root.is_dir() {
                return Err(DataError::Invalid(format!(
                    "--data {}: not a folder",
                    root.display()
                )));
            }
            let manifest = root.join(layout::MANIFEST_FILE);
            let manifest_sha256 = if manifest.exists() {
                let bytes = std::fs::read(&manifest).map_err(|e| {
                    DataError::Invalid(format!("cannot read {}: {e}", manifest.display()))
                })?;
                Some(crate::episode::manifest::sha256_hex(&bytes))
            } else {
                None
            };
            // Absolute, so a run recorded with `--data data` matches `--data /abs/data` later
            // (roots without a manifest are matched by path).
            index.roots.push(RootInfo {
                path: root.canonicalize().unwrap_or_else(|_| root.clone()),
                manifest_sha256,
            });
            let dataset = Dataset::open(root)?;
            if dataset.episodes.is_empty() {
                return Err(DataError::Invalid(format!(
                    "--data {}: no episode folders (task_XXXX_user_XXXX_scene_XXXX_cfg_XXXX)",
                    root.display()
                )));
            }
            for (name, parsed) in &dataset.episodes {
                let embodiment = if parsed.human {
                    Embodiment::Human
                } else {
                    Embodiment::Robot
                };
                if !options.embodiments.is_empty() && !options.embodiments.contains(&embodiment) {
                    continue;
                }
                let episode = dataset.open_episode(name)?;
                episode.check_frames()?;
                let camera = match &options.camera {
                    Some(serial) => episode
                        .cameras
                        .iter()
                        .position(|c| &c.serial == serial)
                        .ok_or_else(|| {
                            DataError::Invalid(format!(
                                "{}: no camera {serial} (has {})",
                                episode.dir.display(),
                                episode
                                    .cameras
                                    .iter()
                                    .map(|c| c.serial.as_str())
                                    .collect::<Vec<_>>()
                                    .join(", ")
                            ))
                        })?,
                    None if episode.cameras.is_empty() => {
                        return Err(DataError::Invalid(format!(
                            "{}: no cam_<serial> folder",
                            episode.dir.display()
                        )));
                    }
                    None => 0,
                };
                let e = index.episodes.len() as u32;
                for (frame, (ts, _)) in episode.cameras[camera].color.iter().enumerate() {
                    match episode.label_at(*ts) {
                        Some(label) => index.samples.push(Sample {
                            episode: e,
                            frame: frame as u32,
                            label,
                        }),
                        None => index.unlabelled += 1,
                    }
                }
                index.episodes.push(EpisodeRef {
                    root: r,
                    name: name.clone(),
                    embodiment,
                    task: parsed.task,
                    user: parsed.user,
                    scene: parsed.scene,
                    cfg: parsed.cfg,
                    camera,
                    episode,
                });
            }
        }
        Ok(index)
    }

    /// Samples of the given episodes (by index), in index order.
    pub fn samples_of(&self, episodes: &[u32]) -> Vec<Sample> {
        let mut keep = vec![false; self.episodes.len()];
        for &e in episodes {
            keep[e as usize] = true;
        }
        self.samples
            .iter()
            .filter(|s| keep[s.episode as usize])
            .copied()
            .collect()
    }

    /// Frames per class of a sample list, canonical class order.
    pub fn class_counts(samples: &[Sample]) -> [usize; Phase::COUNT] {
        let mut counts = [0; Phase::COUNT];
        for s in samples {
            counts[s.label.index()] += 1;
        }
        counts
    }
}
