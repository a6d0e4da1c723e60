//! Decoding samples into model inputs, in parallel (rayon), one voxeliser per worker.
//!
//! Robot inputs are voxel tokens of the sample's frame ([`RobotInput::Voxels`], the paper's
//! 10 channels) or, for the motion variant, those 10 channels plus the mean x, y, z and
//! occupancy of the same cell `frames_back` frames earlier ([`RobotInput::Motion`], 14
//! channels): one frame alone cannot tell Holding from Transporting when only motion differs.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::DataError;
use super::cache::VoxelCache;
use super::index::{Sample, SampleIndex};
use crate::formats::episode::Decode;
use crate::geometry::{DepthView, VOXEL_CHANNELS, VoxelConfig, Voxelizer};

/// What the robot model sees per sample.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum RobotInput {
    /// The paper's input: dense voxel tokens of one frame.
    #[default]
    Voxels,
    /// Voxels plus the cell's mean position and occupancy `frames_back` frames earlier
    /// (clamped to the episode's first frame).
    Motion { frames_back: usize },
}

impl RobotInput {
    pub fn channels(&self) -> usize {
        match self {
            RobotInput::Voxels => VOXEL_CHANNELS,
            RobotInput::Motion { .. } => VOXEL_CHANNELS + 4,
        }
    }
}

/// Which voxel cells become tokens.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Tokens {
    /// All V^3 cells (the paper).
    #[default]
    Dense,
    /// Occupied cells only (with the motion input: occupied now or `frames_back` earlier),
    /// padded to the batch's largest sample and masked. Empty cells carry only their index, so
    /// dropping them changes what the latents average over: a different model from the paper's,
    /// and ~25x cheaper on tabletop scenes.
    Sparse,
}

/// The frame the voxel bounds are given in, and which cameras fill the grid.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum VoxelFrame {
    /// The sample's camera alone, in its own optical frame (the paper's setting): any camera
    /// move changes every voxel.
    #[default]
    Camera,
    /// The episode's workspace frame (the calibration's world, the table marker), fused from
    /// every fixed calibrated camera at the sample's moment (PerAct's input): each camera's
    /// points are mapped by the inverse of its stored extrinsics, so a moved camera with its
    /// calibration fills the same cells.
    Workspace {
        /// Camera serials to fuse; empty: every camera with extrinsics that is not mounted on
        /// the hand (`tcp_to_camera` in alignsim's metadata). Name them for RH20T data, whose
        /// in-hand camera the episode does not mark.
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        cameras: Vec<String>,
    },
    /// The robot's base frame (RH20T's aligned base, `Scene.extrinsics_base_aligned` in
    /// rh20t_api), fused as `workspace` is: the base pose comes from the in-hand camera's
    /// calibration, so the grid stays put when the table marker (the calibration's world)
    /// moves between RH20T configurations. alignsim's own episodes without an in-hand camera
    /// have their base at the world.
    Base {
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        cameras: Vec<String>,
    },
}

impl VoxelFrame {
    pub fn is_camera(&self) -> bool {
        *self == VoxelFrame::Camera
    }

    /// The `kind` as a config names it.
    pub fn name(&self) -> &'static str {
        match self {
            VoxelFrame::Camera => "camera",
            VoxelFrame::Workspace { .. } => "workspace",
            VoxelFrame::Base { .. } => "base",
        }
    }
}

/// Preprocessing of robot samples.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotInputs {
    pub voxels: VoxelConfig,
    pub input: RobotInput,
    pub tokens: Tokens,
    /// Where the grid is (default the sample's camera frame); absent from configs that keep
    /// the default, so those read and hash as before.
    #[serde(skip_serializing_if = "VoxelFrame::is_camera")]
    pub frame: VoxelFrame,
}

/// The workspace box [`RobotInputs::workspace`] uses: a 1 m cube over the table top of the
/// shipped scenes (world frame, table top at z = 0.75 m), from 5 cm below it.
pub const WORKSPACE_BOUNDS_M: ([f64; 3], [f64; 3]) = ([-0.5, -0.5, 0.7], [0.5, 0.5, 1.7]);

/// A decoded batch: tokens (batch, tokens, channels) row-major, labels in canonical order, and
/// for sparse tokens a mask (batch, tokens) with 1 for real tokens and 0 for padding.
#[derive(Clone, Debug, PartialEq)]
pub struct VoxelBatch {
    pub batch: usize,
    pub tokens: usize,
    pub channels: usize,
    pub values: Vec<f32>,
    pub labels: Vec<u32>,
    pub mask: Option<Vec<f32>>,
}

/// The bytes that identify a frame's stored colour and depth (what cache keys hash).
fn frame_bytes(
    index: &SampleIndex,
    episode: u32,
    frame: usize,
) -> Result<(Vec<u8>, Vec<u8>), DataError> {
    let camera = index.episodes[episode as usize].camera;
    camera_frame_bytes(index, episode, camera, frame)
}

/// [`frame_bytes`] of frame `frame` of camera stream `camera`.
fn camera_frame_bytes(
    index: &SampleIndex,
    episode: u32,
    camera: usize,
    frame: usize,
) -> Result<(Vec<u8>, Vec<u8>), DataError> {
    let e = &index.episodes[episode as usize];
    let stream = &e.episode.cameras[camera];
    let (ts, color_path) = &stream.color[frame];
    let depth_index = stream
        .depth
        .binary_search_by_key(ts, |(t, _)| *t)
        .map_err(|_| DataError::Frame {
            episode: e.episode.dir.display().to_string(),
            frame,
            message: format!("no depth image at timestamp {ts}"),
        })?;
    let read = |p: &std::path::Path, k: usize| {
        crate::formats::episode::read::stored_frame_bytes(p, k).map_err(|err| DataError::Frame {
            episode: e.episode.dir.display().to_string(),
            frame,
            message: err.to_string(),
        })
    };
    Ok((
        read(color_path, frame)?,
        read(&stream.depth[depth_index].1, depth_index)?,
    ))
}

/// One view of a grid: a camera stream of the episode, its frame, and for the workspace and
/// base frames the camera's pose in that frame.
struct ViewRef {
    camera: usize,
    frame: usize,
    camera_to_world: Option<nalgebra::Isometry3<f64>>,
}

/// The cameras whose frames at the moment of `frame` (of the sample's camera) fill its grid.
fn grid_views(
    index: &SampleIndex,
    frame_kind: &VoxelFrame,
    episode: u32,
    frame: usize,
) -> Result<Vec<ViewRef>, DataError> {
    let e = &index.episodes[episode as usize];
    let invalid = |message: String| DataError::Frame {
        episode: e.episode.dir.display().to_string(),
        frame,
        message,
    };
    let (cameras, world_to_frame) = match frame_kind {
        VoxelFrame::Camera => {
            return Ok(vec![ViewRef {
                camera: e.camera,
                frame,
                camera_to_world: None,
            }]);
        }
        VoxelFrame::Workspace { cameras } => (cameras, nalgebra::Isometry3::identity()),
        VoxelFrame::Base { cameras } => {
            let base = crate::formats::rh20t::robot_base(&e.episode)
                .map_err(|m| invalid(format!("no robot base frame: {m}")))?;
            (cameras, base.inverse())
        }
    };
    let chosen: Vec<usize> = if cameras.is_empty() {
        let in_hand = in_hand_serials(&e.episode.metadata, e.episode.name.cfg);
        (0..e.episode.cameras.len())
            .filter(|&c| {
                let stream = &e.episode.cameras[c];
                stream.world_to_camera.is_some() && !in_hand.contains(&stream.serial.as_str())
            })
            .collect()
    } else {
        cameras
            .iter()
            .map(|serial| e.episode.camera_index(serial).map_err(invalid))
            .collect::<Result<_, _>>()?
    };
    if chosen.is_empty() {
        return Err(invalid(
            "no fixed camera with extrinsics to fill a workspace grid".into(),
        ));
    }
    let t = e.episode.cameras[e.camera].color[frame].0;
    chosen
        .into_iter()
        .map(|camera| {
            let stream = &e.episode.cameras[camera];
            let pose = stream.world_to_camera.ok_or_else(|| {
                invalid(format!(
                    "camera {} has no extrinsics (calib/<metadata.calib>/extrinsics.npy)",
                    stream.serial
                ))
            })?;
            let nearest = crate::formats::episode::read::nearest_in_sorted(
                &stream.color,
                t,
                stream.tolerance_ms,
                |c| c.0,
            )
            .ok_or_else(|| {
                invalid(format!(
                    "camera {} has no frame within {} ms of timestamp {t}",
                    stream.serial, stream.tolerance_ms
                ))
            })?;
            Ok(ViewRef {
                camera,
                frame: nearest,
                camera_to_world: Some(world_to_frame * pose.inverse()),
            })
        })
        .collect()
}

/// Serials of the cameras on the hand: those alignsim's metadata marks (`tcp_to_camera`), or,
/// for an episode without that metadata (RH20T's own), its configuration's in-hand cameras.
fn in_hand_serials(metadata: &serde_json::Value, cfg: u32) -> Vec<&str> {
    match metadata["alignsim"]["cameras"].as_array() {
        Some(cameras) => cameras
            .iter()
            .filter(|c| !c["tcp_to_camera"].is_null())
            .filter_map(|c| c["serial"].as_str())
            .collect(),
        None => crate::formats::rh20t::in_hand_serials(cfg).to_vec(),
    }
}

/// Bytes of a pose for cache keys: its 4x4 matrix, row-major little-endian f64.
fn pose_bytes(pose: Option<&nalgebra::Isometry3<f64>>) -> Vec<u8> {
    pose.map(|p| {
        p.to_homogeneous()
            .transpose()
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect()
    })
    .unwrap_or_default()
}

/// The cache entry of a grid from `views` (a single camera-frame view keys as before).
fn grid_entry(
    cache: &VoxelCache,
    index: &SampleIndex,
    episode: u32,
    views: &[ViewRef],
) -> Result<std::path::PathBuf, DataError> {
    if let [view] = views
        && view.camera_to_world.is_none()
    {
        let (color, depth) = camera_frame_bytes(index, episode, view.camera, view.frame)?;
        return Ok(cache.entry(&color, &depth));
    }
    let mut parts = vec![b"workspace".to_vec()];
    for view in views {
        let (color, depth) = camera_frame_bytes(index, episode, view.camera, view.frame)?;
        parts.extend([pose_bytes(view.camera_to_world.as_ref()), color, depth]);
    }
    let parts: Vec<&[u8]> = parts.iter().map(Vec::as_slice).collect();
    Ok(cache.entry_of(&parts))
}

fn voxelize_frame(
    index: &SampleIndex,
    inputs: &RobotInputs,
    voxelizer: &mut Voxelizer,
    episode: u32,
    frame: usize,
    out: &mut [f32],
    cache: Option<&VoxelCache>,
) -> Result<(), DataError> {
    let e = &index.episodes[episode as usize];
    let frame_error = |message: String| DataError::Frame {
        episode: e.episode.dir.display().to_string(),
        frame,
        message,
    };
    let views = grid_views(index, &inputs.frame, episode, frame)?;
    let entry = match cache {
        Some(cache) => {
            let entry = grid_entry(cache, index, episode, &views)?;
            if cache.load(&entry, voxelizer.config(), out)? {
                return Ok(());
            }
            Some((cache, entry))
        }
        None => None,
    };
    let mut decoded = Vec::with_capacity(views.len());
    for view in &views {
        let frame_data = e.episode.decode(view.camera, view.frame, Decode::Both)?;
        let stream = &e.episode.cameras[view.camera];
        let intrinsics = stream.intrinsics.ok_or_else(|| {
            frame_error(format!(
                "camera {} has no intrinsics (missing calib/<metadata.calib>/intrinsics.npy)",
                stream.serial
            ))
        })?;
        let intrinsics = crate::scene::camera::Intrinsics {
            width: frame_data.width,
            height: frame_data.height,
            ..intrinsics
        };
        decoded.push((intrinsics, frame_data));
    }
    let depth_views: Vec<DepthView<'_>> = decoded
        .iter()
        .zip(&views)
        .map(|((intrinsics, frame_data), view)| DepthView {
            intrinsics,
            color_rgb: &frame_data.color_rgb,
            depth_m: &frame_data.depth_m,
            camera_to_world: view.camera_to_world.as_ref(),
        })
        .collect();
    voxelizer
        .dense_views_into(&depth_views, out)
        .map_err(|error| frame_error(error.to_string()))?;
    if let Some((cache, entry)) = entry {
        cache.store(&entry, voxelizer.config(), out)?;
    }
    Ok(())
}

impl RobotInputs {
    /// Dense voxels of `cells` per axis over [`WORKSPACE_BOUNDS_M`], fused from every fixed
    /// camera.
    pub fn workspace(cells: usize) -> RobotInputs {
        let (bounds_min_m, bounds_max_m) = WORKSPACE_BOUNDS_M;
        RobotInputs {
            voxels: VoxelConfig {
                bounds_min_m,
                bounds_max_m,
                cells,
            },
            frame: VoxelFrame::Workspace {
                cameras: Vec::new(),
            },
            ..RobotInputs::default()
        }
    }

    /// SHA-256 of every file a sample's input is computed from (its colour and depth images,
    /// and for the motion input those of the earlier frame too): a feature cache key that
    /// changes whenever the input could.
    pub fn frame_digest(
        &self,
        index: &SampleIndex,
        sample: &Sample,
    ) -> Result<[u8; 32], DataError> {
        use sha2::{Digest, Sha256};
        let frame = sample.frame as usize;
        let mut frames = vec![frame];
        if let RobotInput::Motion { frames_back } = self.input {
            frames.push(frame.saturating_sub(frames_back));
        }
        let mut hasher = Sha256::new();
        for f in frames {
            if self.frame.is_camera() {
                let (color, depth) = frame_bytes(index, sample.episode, f)?;
                hasher.update(Sha256::digest(&color));
                hasher.update(Sha256::digest(&depth));
                continue;
            }
            for view in grid_views(index, &self.frame, sample.episode, f)? {
                let (color, depth) =
                    camera_frame_bytes(index, sample.episode, view.camera, view.frame)?;
                hasher.update(Sha256::digest(pose_bytes(view.camera_to_world.as_ref())));
                hasher.update(Sha256::digest(&color));
                hasher.update(Sha256::digest(&depth));
            }
        }
        Ok(hasher.finalize().into())
    }

    /// Decodes and voxelises `samples` in parallel into one batch.
    pub fn batch(&self, index: &SampleIndex, samples: &[Sample]) -> Result<VoxelBatch, DataError> {
        self.batch_cached(index, samples, None)
    }

    /// [`RobotInputs::batch`] through an on-disk cache of voxelised frames.
    pub fn batch_cached(
        &self,
        index: &SampleIndex,
        samples: &[Sample],
        cache: Option<&VoxelCache>,
    ) -> Result<VoxelBatch, DataError> {
        self.voxels
            .validate()
            .map_err(|e| DataError::Invalid(e.to_string()))?;
        let n = self.voxels.voxel_count();
        let channels = self.input.channels();
        let mut values = vec![0.0f32; samples.len() * n * channels];
        values
            .par_chunks_mut(n * channels)
            .zip(samples.par_iter())
            .try_for_each_init(
                || {
                    (
                        Voxelizer::new(self.voxels.clone()).expect("validated"),
                        vec![0.0f32; n * VOXEL_CHANNELS],
                    )
                },
                |(voxelizer, scratch), (out, sample)| -> Result<(), DataError> {
                    match &self.input {
                        RobotInput::Voxels => voxelize_frame(
                            index,
                            self,
                            voxelizer,
                            sample.episode,
                            sample.frame as usize,
                            out,
                            cache,
                        ),
                        RobotInput::Motion { frames_back } => {
                            let frame = sample.frame as usize;
                            voxelize_frame(
                                index,
                                self,
                                voxelizer,
                                sample.episode,
                                frame,
                                scratch,
                                cache,
                            )?;
                            for (o, t) in out
                                .chunks_exact_mut(channels)
                                .zip(scratch.chunks_exact(VOXEL_CHANNELS))
                            {
                                o[..VOXEL_CHANNELS].copy_from_slice(t);
                            }
                            let earlier = frame.saturating_sub(*frames_back);
                            voxelize_frame(
                                index,
                                self,
                                voxelizer,
                                sample.episode,
                                earlier,
                                scratch,
                                cache,
                            )?;
                            for (o, t) in out
                                .chunks_exact_mut(channels)
                                .zip(scratch.chunks_exact(VOXEL_CHANNELS))
                            {
                                o[VOXEL_CHANNELS..VOXEL_CHANNELS + 3].copy_from_slice(&t[..3]);
                                o[VOXEL_CHANNELS + 3] = t[9];
                            }
                            Ok(())
                        }
                    }
                },
            )?;
        let labels = samples.iter().map(|s| s.label.index() as u32).collect();
        if self.tokens == Tokens::Dense {
            return Ok(VoxelBatch {
                batch: samples.len(),
                tokens: n,
                channels,
                values,
                labels,
                mask: None,
            });
        }
        // Keep occupied cells (channel 9, or the earlier frame's occupancy, the last channel).
        let occupied =
            |t: &[f32]| t[9] > 0.0 || (channels > VOXEL_CHANNELS && t[channels - 1] > 0.0);
        let kept: Vec<Vec<f32>> = values
            .par_chunks(n * channels)
            .map(|sample| {
                sample
                    .chunks_exact(channels)
                    .filter(|t| occupied(t))
                    .flatten()
                    .copied()
                    .collect()
            })
            .collect();
        let longest = kept
            .iter()
            .map(|k| k.len() / channels)
            .max()
            .unwrap_or(0)
            .max(1);
        let mut values = vec![0.0f32; samples.len() * longest * channels];
        let mut mask = vec![0.0f32; samples.len() * longest];
        for (i, k) in kept.iter().enumerate() {
            let count = k.len() / channels;
            values[i * longest * channels..i * longest * channels + k.len()].copy_from_slice(k);
            mask[i * longest..i * longest + count].fill(1.0);
        }
        Ok(VoxelBatch {
            batch: samples.len(),
            tokens: longest,
            channels,
            values,
            labels,
            mask: Some(mask),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::in_hand_serials;

    #[test]
    fn in_hand_cameras_come_from_the_metadata_or_the_rh20t_configuration() {
        let ours = serde_json::json!({"alignsim": {"cameras": [
            {"serial": "a", "tcp_to_camera": null},
            {"serial": "b", "tcp_to_camera": [[1.0]]},
        ]}});
        assert_eq!(in_hand_serials(&ours, 1), ["b"]);
        let rh20t = serde_json::Value::Null;
        assert_eq!(in_hand_serials(&rh20t, 1), ["043322070878"]);
        assert_eq!(in_hand_serials(&rh20t, 5), ["104422070042", "135122079702"]);
        assert!(in_hand_serials(&rh20t, 9).is_empty());
    }
}
