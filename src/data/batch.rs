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

/// Preprocessing of robot samples.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotInputs {
    pub voxels: VoxelConfig,
    pub input: RobotInput,
    pub tokens: Tokens,
}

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
    let e = &index.episodes[episode as usize];
    let stream = &e.episode.cameras[e.camera];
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

fn voxelize_frame(
    index: &SampleIndex,
    voxelizer: &mut Voxelizer,
    episode: u32,
    frame: usize,
    out: &mut [f32],
    cache: Option<&VoxelCache>,
) -> Result<(), DataError> {
    let e = &index.episodes[episode as usize];
    let entry = match cache {
        Some(cache) => {
            let (color, depth) = frame_bytes(index, episode, frame)?;
            let entry = cache.entry(&color, &depth);
            if cache.load(&entry, voxelizer.config(), out)? {
                return Ok(());
            }
            Some((cache, entry))
        }
        None => None,
    };
    let frame_data = e.episode.decode(e.camera, frame, Decode::Both)?;
    let stream = &e.episode.cameras[e.camera];
    let intrinsics = stream.intrinsics.ok_or_else(|| DataError::Frame {
        episode: e.episode.dir.display().to_string(),
        frame,
        message: format!(
            "camera {} has no intrinsics (missing calib/<metadata.calib>/intrinsics.npy)",
            stream.serial
        ),
    })?;
    let intrinsics = crate::scene::camera::Intrinsics {
        width: frame_data.width,
        height: frame_data.height,
        ..intrinsics
    };
    let view = DepthView {
        intrinsics: &intrinsics,
        color_rgb: &frame_data.color_rgb,
        depth_m: &frame_data.depth_m,
        camera_to_world: None,
    };
    voxelizer
        .dense_into(&view, out)
        .map_err(|error| DataError::Frame {
            episode: e.episode.dir.display().to_string(),
            frame,
            message: error.to_string(),
        })?;
    if let Some((cache, entry)) = entry {
        cache.store(&entry, voxelizer.config(), out)?;
    }
    Ok(())
}

impl RobotInputs {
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
            let (color, depth) = frame_bytes(index, sample.episode, f)?;
            hasher.update(Sha256::digest(&color));
            hasher.update(Sha256::digest(&depth));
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
