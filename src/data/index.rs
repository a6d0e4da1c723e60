//! The sample index: every labelled frame of the chosen camera of every episode under one or
//! more dataset roots, with where it came from.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::DataError;
use super::source::{DataSource, Mix, kind_index};
use crate::formats::episode::manifest::Manifest;
use crate::formats::episode::{Dataset, Episode, FrameSource, layout};
use crate::scene::Embodiment;
use crate::vocab::phase::Phase;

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
    /// `synthetic` or `rh20t` (what `--mix` weighs).
    pub source_kind: &'static str,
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

/// A root generated with `--oversample` ([`SampleIndex::oversampled_roots`]).
#[derive(Clone, Debug)]
pub struct OversampledRoot<'a> {
    pub path: &'a Path,
    /// Phase name -> frame factor, or why its manifest could not be read.
    pub factors: Result<BTreeMap<String, f64>, String>,
}

/// Which frames to index.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IndexOptions {
    /// Camera serial to use; `None`: the overhead RH20T camera 104122061850 where an episode
    /// has it, else its first camera in serial order.
    pub camera: Option<String>,
    /// Embodiments to index; empty: both.
    pub embodiments: Vec<Embodiment>,
    /// Per-source sampling weights in training (`--mix rh20t=1,synthetic=0.5`); empty: every
    /// training sample (or sequence) equally likely.
    #[serde(skip_serializing_if = "Mix::is_empty")]
    pub mix: Mix,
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
    /// Labelled robot frames without a depth frame (skipped: the robot models need depth).
    pub without_depth: usize,
    /// What RH20T sources reported (missing calib, unmatched timestamps, failed demos, ...).
    pub problems: Vec<crate::formats::episode::Problem>,
}

/// Opens the wanted episodes of an episode folder at `dir` (`--data` value `named`, for
/// errors): each one's frames checked against its timestamps, and the camera chosen.
fn open_folder(
    dir: &Path,
    named: &Path,
    options: &IndexOptions,
    wanted: &dyn Fn(bool) -> Option<Embodiment>,
) -> Result<Vec<(String, Embodiment, Episode, usize)>, DataError> {
    let dataset = Dataset::open(dir)?;
    if dataset.episodes.is_empty() {
        return Err(DataError::Invalid(format!(
            "--data {}: no episode folders (task_XXXX_user_XXXX_scene_XXXX_cfg_XXXX)",
            named.display()
        )));
    }
    let mut opened = Vec::new();
    for (name, parsed) in &dataset.episodes {
        let Some(embodiment) = wanted(parsed.human) else {
            continue;
        };
        let episode = dataset.open_episode(name)?;
        episode.check_frames()?;
        let camera = match &options.camera {
            Some(serial) => episode.camera_index(serial).map_err(|reason| {
                DataError::Invalid(format!("{}: {reason}", episode.dir.display()))
            })?,
            None if episode.cameras.is_empty() => {
                return Err(DataError::Invalid(format!(
                    "{}: no cam_<serial> folder",
                    episode.dir.display()
                )));
            }
            None => episode.default_camera(),
        };
        opened.push((name.clone(), embodiment, episode, camera));
    }
    Ok(opened)
}

impl SampleIndex {
    /// Every `--data` value may be a folder or an RH20T spec (see [`DataSource`]).
    pub fn build(roots: &[PathBuf], options: &IndexOptions) -> Result<SampleIndex, DataError> {
        if roots.is_empty() {
            return Err(DataError::Invalid("no --data folder given".into()));
        }
        let mut index = SampleIndex {
            roots: Vec::new(),
            episodes: Vec::new(),
            samples: Vec::new(),
            unlabelled: 0,
            without_depth: 0,
            problems: Vec::new(),
        };
        for (r, root) in roots.iter().enumerate() {
            let source = DataSource::parse(root)?;
            let wanted = |human: bool| {
                let embodiment = if human {
                    Embodiment::Human
                } else {
                    Embodiment::Robot
                };
                (options.embodiments.is_empty() || options.embodiments.contains(&embodiment))
                    .then_some(embodiment)
            };
            let mut opened: Vec<(String, Embodiment, Episode, usize)> = Vec::new();
            match &source {
                DataSource::Synthetic(root) => {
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
                        Some(crate::formats::episode::manifest::sha256_hex(&bytes))
                    } else {
                        None
                    };
                    // Absolute, so a run recorded with `--data data` matches `--data /abs/data`
                    // later (roots without a manifest are matched by path).
                    index.roots.push(RootInfo {
                        path: source.normalised(),
                        manifest_sha256,
                    });
                    opened = open_folder(root, root, options, &wanted)?;
                }
                DataSource::Lerobot(lrdir) => {
                    let cache_root = crate::vocab::fsio::cache_root().ok_or_else(|| {
                        DataError::Invalid(format!(
                            "--data {}: no cache folder for the import (set ALIGNSIM_CACHE or HOME)",
                            root.display()
                        ))
                    })?;
                    let cached =
                        crate::formats::lerobot::cached_import(lrdir, &cache_root, &|_, _| {})
                            .map_err(|e| DataError::Invalid(e.to_string()))?;
                    // The dataset's digest identifies it wherever it lies.
                    index.roots.push(RootInfo {
                        path: source.normalised(),
                        manifest_sha256: Some(cached.digest.clone()),
                    });
                    opened = open_folder(&cached.folder, root, options, &wanted)?;
                }
                DataSource::Rh20t {
                    root: rh20t_root,
                    options: read,
                } => {
                    let mut read = read.clone();
                    if read.camera.is_none() {
                        read.camera.clone_from(&options.camera);
                    }
                    let dataset =
                        crate::formats::rh20t::Dataset::open(rh20t_root, &read).map_err(|e| {
                            DataError::Invalid(format!("--data {}: {e}", root.display()))
                        })?;
                    index.roots.push(RootInfo {
                        path: source.normalised(),
                        manifest_sha256: None,
                    });
                    index.problems.extend(dataset.problems);
                    let mut usable = 0;
                    for scene in dataset.scenes {
                        let (Some(embodiment), Some(camera), None) = (
                            wanted(scene.entry.name.human),
                            scene.camera,
                            &scene.excluded,
                        ) else {
                            continue;
                        };
                        if scene.episode.cameras[camera].source != FrameSource::Extracted {
                            return Err(DataError::Invalid(format!(
                                "{}: raw release videos; run `alignsim rh20t extract {} --out DIR` \
                                 and use rh20t:DIR",
                                scene.entry.dir.display(),
                                rh20t_root.display()
                            )));
                        }
                        usable += 1;
                        opened.push((scene.entry.folder, embodiment, scene.episode, camera));
                    }
                    if usable == 0 {
                        return Err(DataError::Invalid(format!(
                            "--data {}: no usable scenes ({} problems; see `alignsim rh20t inspect`)",
                            root.display(),
                            index.problems.len()
                        )));
                    }
                }
            }
            for (name, embodiment, episode, camera) in opened {
                let e = index.episodes.len() as u32;
                let stream = &episode.cameras[camera];
                for (frame, (ts, _)) in stream.color.iter().enumerate() {
                    match episode.label_at(*ts) {
                        Some(_) if embodiment == Embodiment::Robot && !stream.has_depth(frame) => {
                            index.without_depth += 1;
                        }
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
                    name,
                    embodiment,
                    task: episode.name.task,
                    user: episode.name.user,
                    scene: episode.name.scene,
                    cfg: episode.name.cfg,
                    camera,
                    episode,
                    source_kind: source.kind(),
                });
            }
        }
        Ok(index)
    }

    /// The roots generated with `--oversample` (their `manifest.json` lists phase frame
    /// factors), with those factors: their frame spacing follows the true phase, so a frame
    /// accuracy over them weighs the oversampled phases up. A manifest that cannot be read is
    /// returned as an error string in place of the factors.
    pub fn oversampled_roots(&self) -> Vec<OversampledRoot<'_>> {
        self.roots
            .iter()
            .filter(|root| root.manifest_sha256.is_some())
            .filter_map(|root| {
                let path = root.path.join(layout::MANIFEST_FILE);
                if !path.is_file() {
                    return None;
                }
                match Manifest::read(&path) {
                    Ok(m) if m.job.oversample.is_empty() => None,
                    Ok(m) => Some(OversampledRoot {
                        path: &root.path,
                        factors: Ok(m.job.oversample),
                    }),
                    Err(e) => Some(OversampledRoot {
                        path: &root.path,
                        factors: Err(e.to_string()),
                    }),
                }
            })
            .collect()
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

    /// The source kind (see [`super::source::SOURCE_KINDS`]) of each sample.
    pub fn kinds_of(&self, samples: &[Sample]) -> Vec<usize> {
        samples
            .iter()
            .map(|s| kind_index(self.episodes[s.episode as usize].source_kind))
            .collect()
    }

    /// The same moments seen by another camera: a copy of the index whose episodes read camera
    /// `serial`, and each of `samples` moved to that camera's frame nearest in time (labels
    /// stay the samples' own). Every sample must have such a frame within the camera's join
    /// tolerance; the camera must be another one than the sample's own.
    pub fn in_camera(
        &self,
        serial: &str,
        samples: &[Sample],
    ) -> Result<(SampleIndex, Vec<Sample>), DataError> {
        let mut view = self.clone();
        let mut used = vec![false; self.episodes.len()];
        for s in samples {
            used[s.episode as usize] = true;
        }
        for (e, episode) in view.episodes.iter_mut().enumerate() {
            if !used[e] {
                continue;
            }
            let name = episode.episode.dir.display().to_string();
            let camera = episode
                .episode
                .camera_index(serial)
                .map_err(|reason| DataError::Invalid(format!("{name}: extra camera: {reason}")))?;
            if camera == episode.camera {
                return Err(DataError::Invalid(format!(
                    "{name}: extra camera {serial} is the camera the samples come from"
                )));
            }
            episode.camera = camera;
        }
        let moved = samples
            .iter()
            .map(|s| {
                let own = &self.episodes[s.episode as usize];
                let other = &view.episodes[s.episode as usize];
                let t = own.episode.cameras[own.camera].color[s.frame as usize].0;
                let stream = &other.episode.cameras[other.camera];
                let nearest = crate::formats::episode::read::nearest_in_sorted(
                    &stream.color,
                    t,
                    stream.tolerance_ms,
                    |c| c.0,
                );
                let frame = nearest.ok_or_else(|| DataError::Frame {
                    episode: own.episode.dir.display().to_string(),
                    frame: s.frame as usize,
                    message: format!(
                        "camera {serial} has no frame within {} ms of timestamp {t}",
                        stream.tolerance_ms
                    ),
                })?;
                Ok(Sample {
                    frame: frame as u32,
                    ..*s
                })
            })
            .collect::<Result<Vec<_>, DataError>>()?;
        Ok((view, moved))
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
