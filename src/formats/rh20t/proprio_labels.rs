//! `label --proprio` on RH20T scenes: each robot scene's TCP (through the camera's extrinsics
//! into the marker frame, z up) and gripper width at the labelled camera's colour frames, fed
//! to [`crate::label::proprio::label_proprio`], written as the upstream label CSVs
//! (`SERIAL_Labelled_Robot_TTTT.csv`, `Timestamp,ID`) that `rh20t:ROOT:labels=DIR` reads.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::labels::Problem;
use super::reader::Dataset;
use crate::formats::episode::Episode;
use crate::label::proprio::{ProprioParams, ProprioSample, label_proprio};
use crate::vocab::phase::Phase;

/// Proprioceptive samples of one camera's colour frames: (frame timestamp, sample) for every
/// frame with a TCP and a gripper width joined; `Err` says what is missing.
pub fn frame_samples(
    episode: &Episode,
    camera: usize,
) -> Result<Vec<(u64, ProprioSample)>, String> {
    let stream = &episode.cameras[camera];
    let camera_to_world = stream
        .world_to_camera
        .ok_or("no extrinsics for the camera (needed to put the TCP in the table frame)")?
        .inverse();
    let samples: Vec<(u64, ProprioSample)> = stream
        .color
        .iter()
        .zip(&stream.joins)
        .filter_map(|((ts, _), join)| {
            let (tcp, width_mm) = (join.tcp?, join.gripper_width_mm?);
            let p = camera_to_world * nalgebra::Point3::new(tcp[0], tcp[1], tcp[2]);
            Some((
                *ts,
                ProprioSample {
                    time_s: *ts as f64 / 1000.0,
                    tcp_m: [p.x, p.y, p.z],
                    gripper_width_m: width_mm / 1000.0,
                },
            ))
        })
        .collect();
    if samples.len() < 3 {
        return Err(format!(
            "{} of {} colour frames have both a TCP and a gripper sample",
            samples.len(),
            stream.color.len()
        ));
    }
    Ok(samples)
}

/// What `label --proprio` wrote.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct ProprioLabelling {
    /// Label files written.
    pub files: Vec<PathBuf>,
    /// Robot scenes labelled.
    pub scenes: usize,
    pub labelled_frames: usize,
    /// Frames left unlabelled (no TCP or gripper sample joined).
    pub unlabelled_frames: usize,
    pub phase_frames: BTreeMap<String, usize>,
    pub problems: Vec<Problem>,
}

/// Labels every robot scene of `dataset` (the labelled camera of its options) from
/// proprioception and writes one CSV per task into `out` (atomically; existing files of the
/// same name are replaced).
pub fn label_dataset(
    dataset: &Dataset,
    out: &Path,
    params: &ProprioParams,
) -> Result<ProprioLabelling, crate::vocab::fsio::WriteError> {
    let mut report = ProprioLabelling {
        phase_frames: Phase::ALL
            .iter()
            .map(|p| (p.name().to_string(), 0))
            .collect(),
        problems: dataset.problems.clone(),
        ..ProprioLabelling::default()
    };
    let mut rows: BTreeMap<(String, u32), String> = BTreeMap::new();
    for scene in &dataset.scenes {
        if scene.entry.name.human || scene.excluded.is_some() {
            continue;
        }
        let Some(camera) = scene.camera else { continue };
        let samples = match frame_samples(&scene.episode, camera) {
            Ok(samples) => samples,
            Err(reason) => {
                report.problems.push(Problem::new(&scene.entry.dir, reason));
                continue;
            }
        };
        let proprio: Vec<ProprioSample> = samples.iter().map(|(_, s)| *s).collect();
        let phases = label_proprio(&proprio, params);
        let serial = scene.episode.cameras[camera].serial.clone();
        let text = rows
            .entry((serial, scene.entry.name.task))
            .or_insert_with(|| "Timestamp,ID\n".to_string());
        for ((ts, _), phase) in samples.iter().zip(&phases) {
            text.push_str(&format!("{ts},{}\n", phase.name()));
            *report
                .phase_frames
                .entry(phase.name().to_string())
                .or_default() += 1;
        }
        report.scenes += 1;
        report.labelled_frames += samples.len();
        report.unlabelled_frames += scene.episode.cameras[camera].color.len() - samples.len();
    }
    for ((serial, task), text) in rows {
        let path = out.join(format!("{serial}_Labelled_Robot_{task:04}.csv"));
        crate::vocab::fsio::write_atomic(&path, text.as_bytes())?;
        report.files.push(path);
    }
    Ok(report)
}
