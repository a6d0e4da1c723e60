//! Per-frame features of a frozen frame model, their on-disk cache, and sequence batches for a
//! sequence head.
//!
//! A cache entry holds one frame's feature vector. Its key is the SHA-256 of the extractor's
//! identity (the frozen weights' hash and the preprocessing) and of the frame's input files, so
//! changed weights, settings or images never hit a stale entry; runs share the folder.
//!
//! Entry layout: `ASFT` magic, u32 length n, then n little-endian f32.

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::DataError;
use super::index::Sample;

const MAGIC: &[u8; 4] = b"ASFT";

/// A cache folder for one feature extractor.
#[derive(Clone, Debug)]
pub struct FeatureCache {
    dir: PathBuf,
    extractor: [u8; 32],
}

impl FeatureCache {
    /// `extractor`: bytes that identify the extractor (weights hash, preprocessing); hashed.
    pub fn new(dir: &Path, extractor: &[u8]) -> FeatureCache {
        FeatureCache {
            dir: dir.to_path_buf(),
            extractor: Sha256::digest(extractor).into(),
        }
    }

    /// The entry path of a frame given the digest of its input files.
    pub fn entry(&self, frame_digest: &[u8; 32]) -> PathBuf {
        let mut hasher = Sha256::new();
        hasher.update(self.extractor);
        hasher.update(frame_digest);
        let key = format!("{:x}", hasher.finalize());
        self.dir.join(&key[..2]).join(format!("{key}.features"))
    }

    /// The stored vector, `Ok(None)` when there is none; a corrupt entry or one of another
    /// length is an error naming it.
    pub fn load(&self, path: &Path, len: usize) -> Result<Option<Vec<f32>>, DataError> {
        let Ok(bytes) = std::fs::read(path) else {
            return Ok(None);
        };
        if bytes.len() != 8 + 4 * len
            || &bytes[..4] != MAGIC
            || u32::from_le_bytes(bytes[4..8].try_into().expect("4 bytes")) as usize != len
        {
            return Err(DataError::Invalid(format!(
                "feature cache entry {}: not a feature vector of length {len}; delete it",
                path.display()
            )));
        }
        Ok(Some(
            bytes[8..]
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
                .collect(),
        ))
    }

    /// Writes a vector (atomically; concurrent writers of one entry both succeed).
    pub fn store(&self, path: &Path, values: &[f32]) -> Result<(), DataError> {
        let mut bytes = Vec::with_capacity(8 + 4 * values.len());
        bytes.extend_from_slice(MAGIC);
        bytes.extend_from_slice(&(values.len() as u32).to_le_bytes());
        for v in values {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        let parent = path.parent().expect("entries live in a subfolder");
        std::fs::create_dir_all(parent)
            .map_err(|e| DataError::Invalid(format!("cannot create {}: {e}", parent.display())))?;
        crate::vocab::fsio::write_atomic_shared(path, &bytes)
            .map_err(|e| DataError::Invalid(e.to_string()))
    }
}

/// Sequences over `samples`: positions into it, grouped by episode in frame order, cut into
/// consecutive windows of at most `window` frames (`None`: whole episodes). Episodes keep the
/// order of their first sample.
pub fn sequences(samples: &[Sample], window: Option<usize>) -> Vec<Vec<usize>> {
    let mut by_episode: Vec<(u32, Vec<usize>)> = Vec::new();
    let mut slot = std::collections::HashMap::new();
    for (i, s) in samples.iter().enumerate() {
        let k = *slot.entry(s.episode).or_insert_with(|| {
            by_episode.push((s.episode, Vec::new()));
            by_episode.len() - 1
        });
        by_episode[k].1.push(i);
    }
    let mut out = Vec::new();
    for (_, mut positions) in by_episode {
        positions.sort_by_key(|&i| samples[i].frame);
        match window {
            Some(w) if w > 0 => out.extend(positions.chunks(w).map(<[usize]>::to_vec)),
            _ => out.push(positions),
        }
    }
    out
}

/// A padded batch of sequences: features (batch, steps, dim), mask (batch, steps) with 1 for
/// real frames, labels (batch, steps) in canonical order (0 at padding).
#[derive(Clone, Debug, PartialEq)]
pub struct SequenceBatch {
    pub batch: usize,
    pub steps: usize,
    pub dim: usize,
    pub features: Vec<f32>,
    pub mask: Vec<f32>,
    pub labels: Vec<u32>,
}

impl SequenceBatch {
    /// `features`: row-major (samples.len(), dim), aligned with `samples`; `sequences`:
    /// positions into both.
    pub fn new(
        features: &[f32],
        dim: usize,
        samples: &[Sample],
        sequences: &[&[usize]],
    ) -> SequenceBatch {
        let steps = sequences.iter().map(|s| s.len()).max().unwrap_or(0).max(1);
        let batch = sequences.len();
        let mut out = SequenceBatch {
            batch,
            steps,
            dim,
            features: vec![0.0; batch * steps * dim],
            mask: vec![0.0; batch * steps],
            labels: vec![0; batch * steps],
        };
        for (b, seq) in sequences.iter().enumerate() {
            for (t, &i) in seq.iter().enumerate() {
                let row = b * steps + t;
                out.features[row * dim..(row + 1) * dim]
                    .copy_from_slice(&features[i * dim..(i + 1) * dim]);
                out.mask[row] = 1.0;
                out.labels[row] = samples[i].label.index() as u32;
            }
        }
        out
    }

    /// Flat (batch * steps) positions of the real frames, in batch-major order.
    pub fn real_rows(&self) -> Vec<u32> {
        (0..self.batch * self.steps)
            .filter(|&r| self.mask[r] > 0.0)
            .map(|r| r as u32)
            .collect()
    }
}

/// SHA-256 of a sample's stored colour frame (the human branch's feature cache key; see
/// [`crate::formats::episode::read::stored_frame_bytes`]).
pub fn color_digest(index: &super::SampleIndex, sample: &Sample) -> Result<[u8; 32], DataError> {
    let e = &index.episodes[sample.episode as usize];
    let (_, path) = &e.episode.cameras[e.camera].color[sample.frame as usize];
    let bytes = crate::formats::episode::read::stored_frame_bytes(path, sample.frame as usize)
        .map_err(|err| DataError::Frame {
            episode: e.episode.dir.display().to_string(),
            frame: sample.frame as usize,
            message: err.to_string(),
        })?;
    Ok(Sha256::digest(&bytes).into())
}
