//! `alignsim inspect` as a library call: what a dataset folder holds (episodes, successes,
//! frames per phase, cameras, pairs, a video's depth loss, a LeRobot import's record) and
//! every problem found in it, without rendering anything.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Serialize;

use super::PipelineError;
use crate::formats::episode::write::DepthVideoError;
use crate::formats::episode::{Dataset, Episode, layout};
use crate::{Embodiment, Phase};

#[derive(Clone, Debug, Serialize, Default)]
pub struct EmbodimentSummary {
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
    pub frames: usize,
    pub phase_frames: BTreeMap<String, usize>,
}

#[derive(Clone, Debug, Serialize)]
pub struct Inspection {
    pub dir: String,
    pub episodes: usize,
    pub success_rate: f64,
    pub robot: EmbodimentSummary,
    pub human: EmbodimentSummary,
    pub cameras: Vec<String>,
    pub resolution: Option<[u32; 2]>,
    pub pairs: usize,
    /// Over every camera of every episode stored as video: what its depth video loses.
    pub video_depth_error: Option<DepthVideoError>,
    /// `lerobot_import.json` of a folder written by `alignsim import lerobot`.
    pub imported: Option<serde_json::Value>,
    pub problems: Vec<String>,
}

/// An episode's camera streams against its labels, each other and the calibration; the
/// cameras and resolution seen so far are updated.
fn check_cameras(
    name: &str,
    episode: &Episode,
    cameras: &mut Vec<String>,
    resolution: &mut Option<[u32; 2]>,
    problems: &mut Vec<String>,
) {
    for camera in &episode.cameras {
        if !cameras.contains(&camera.serial) {
            cameras.push(camera.serial.clone());
        }
        if camera.color.len() != episode.labels.len() {
            problems.push(format!(
                "{name}: cam_{} has {} colour frames, labels.csv {} rows",
                camera.serial,
                camera.color.len(),
                episode.labels.len()
            ));
        }
        if camera.depth.len() != camera.color.len() {
            problems.push(format!(
                "{name}: cam_{} has {} depth and {} colour frames",
                camera.serial,
                camera.depth.len(),
                camera.color.len()
            ));
        }
        if camera.intrinsics.is_none() {
            problems.push(format!(
                "{name}: cam_{}: no intrinsics in calib",
                camera.serial
            ));
        }
        match *resolution {
            None => *resolution = Some([camera.width, camera.height]),
            Some(r) if r != [camera.width, camera.height] => problems.push(format!(
                "{name}: cam_{} is {}x{}, others {}x{}",
                camera.serial, camera.width, camera.height, r[0], r[1]
            )),
            _ => {}
        }
    }
}

/// Inspects the dataset folder `dir`.
pub fn inspect(dir: &Path) -> Result<Inspection, PipelineError> {
    let dataset = Dataset::open(dir)?;
    let mut problems = Vec::new();
    let import_path = dir.join(crate::formats::lerobot::import::IMPORT_FILE);
    let imported: Option<serde_json::Value> = if import_path.exists() {
        let bytes = std::fs::read(&import_path).map_err(|source| PipelineError::Io {
            path: import_path.clone(),
            source,
        })?;
        let value = serde_json::from_slice(&bytes).map_err(|source| PipelineError::Json {
            path: import_path.clone(),
            source,
        })?;
        Some(value)
    } else {
        None
    };
    if dataset.manifest.is_none() && imported.is_none() {
        problems.push(format!(
            "no {} (not written by alignsim, or the job did not finish)",
            layout::MANIFEST_FILE
        ));
    }
    let entries = std::fs::read_dir(dir).map_err(|source| PipelineError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().to_string();
        if name.starts_with(layout::PARTIAL_PREFIX) {
            problems.push(format!(
                "{name}: an unfinished episode (run generate --resume)"
            ));
        }
    }
    let mut summaries: BTreeMap<Embodiment, EmbodimentSummary> = BTreeMap::new();
    let mut cameras: Vec<String> = Vec::new();
    let mut resolution = None;
    let mut video_depth_error: Option<DepthVideoError> = None;
    for (name, parsed) in &dataset.episodes {
        let episode = match dataset.open_episode(name) {
            Ok(e) => e,
            Err(e) => {
                problems.push(e.to_string());
                continue;
            }
        };
        let embodiment = if parsed.human {
            Embodiment::Human
        } else {
            Embodiment::Robot
        };
        let summary = summaries.entry(embodiment).or_default();
        summary.episodes += 1;
        let recorded = &episode.metadata["alignsim"]["video"]["depth_error"];
        if !recorded.is_null() {
            match serde_json::from_value::<BTreeMap<String, DepthVideoError>>(recorded.clone()) {
                Ok(per_camera) => {
                    for error in per_camera.into_values() {
                        video_depth_error =
                            Some(video_depth_error.unwrap_or_default().merged(error));
                    }
                }
                Err(e) => problems.push(format!("{name}: alignsim.video.depth_error: {e}")),
            }
        }
        let success = episode.metadata["alignsim"]["success"]
            .as_bool()
            .or_else(|| episode.metadata["rating"].as_u64().map(|r| r >= 2));
        match success {
            Some(true) => summary.successes += 1,
            Some(false) => {}
            // A LeRobot dataset need not say; the import records none then.
            None if imported.is_some() => {}
            None => problems.push(format!("{name}: metadata says nothing about success")),
        }
        summary.frames += episode.labels.len();
        for (_, label) in &episode.labels {
            if let Some(phase) = label {
                *summary
                    .phase_frames
                    .entry(phase.name().to_string())
                    .or_insert(0) += 1;
            }
        }
        check_cameras(name, &episode, &mut cameras, &mut resolution, &mut problems);
    }
    for summary in summaries.values_mut() {
        summary.success_rate = summary.successes as f64 / summary.episodes.max(1) as f64;
        for phase in Phase::ALL {
            summary
                .phase_frames
                .entry(phase.name().to_string())
                .or_insert(0);
        }
    }
    let episodes: usize = summaries.values().map(|s| s.episodes).sum();
    let successes: usize = summaries.values().map(|s| s.successes).sum();
    let report = Inspection {
        dir: dir.display().to_string(),
        episodes,
        success_rate: successes as f64 / episodes.max(1) as f64,
        robot: summaries.remove(&Embodiment::Robot).unwrap_or_default(),
        human: summaries.remove(&Embodiment::Human).unwrap_or_default(),
        cameras,
        resolution,
        pairs: dataset.pairs().len(),
        video_depth_error,
        imported,
        problems,
    };
    Ok(report)
}
