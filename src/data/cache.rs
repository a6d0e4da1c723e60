//! An optional on-disk cache of voxelised frames, shared by runs. An entry's key is the SHA-256
//! of the voxel configuration and of the colour and depth files' bytes, so a changed file or a
//! changed grid never hits a stale entry. Entries hold occupied cells only (index channels and
//! occupancy are implied), written through a temporary name unique to the writer and a rename:
//! two workers voxelising the same frame at once (frame t of one sample is frame t - K of
//! another) both succeed.
//!
//! Entry layout: `ASVX` magic, u32 cell count V, u32 occupied count n, then n records of u32
//! linear cell index and 6 f32 means (x, y, z, r, g, b), little-endian.

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::DataError;
use crate::geometry::{VOXEL_CHANNELS, VoxelConfig};

const MAGIC: &[u8; 4] = b"ASVX";

/// A cache folder for one voxel configuration.
#[derive(Clone, Debug)]
pub struct VoxelCache {
    dir: PathBuf,
    config_digest: [u8; 32],
}

impl VoxelCache {
    pub fn new(dir: &Path, config: &VoxelConfig) -> VoxelCache {
        let json = serde_json::to_vec(config).expect("serialisable");
        VoxelCache {
            dir: dir.to_path_buf(),
            config_digest: Sha256::digest(&json).into(),
        }
    }

    /// The entry path for a frame given its colour and depth file bytes.
    pub fn entry(&self, color: &[u8], depth: &[u8]) -> PathBuf {
        self.entry_of(&[color, depth])
    }

    /// The entry of a grid computed from several byte strings (a fused grid: each view's
    /// pose, colour and depth), each hashed in turn after the config.
    pub fn entry_of(&self, parts: &[&[u8]]) -> PathBuf {
        let mut hasher = Sha256::new();
        hasher.update(self.config_digest);
        for part in parts {
            hasher.update(Sha256::digest(part));
        }
        let key = format!("{:x}", hasher.finalize());
        self.dir.join(&key[..2]).join(format!("{key}.voxels"))
    }

    /// Fills `out` (dense tokens) from an entry; `Ok(false)` when there is none. A corrupt entry
    /// is an error naming it.
    pub fn load(
        &self,
        path: &Path,
        config: &VoxelConfig,
        out: &mut [f32],
    ) -> Result<bool, DataError> {
        let Ok(bytes) = std::fs::read(path) else {
            return Ok(false);
        };
        let corrupt = |what: &str| {
            DataError::Invalid(format!(
                "voxel cache entry {}: {what}; delete it",
                path.display()
            ))
        };
        if bytes.len() < 12 || &bytes[..4] != MAGIC {
            return Err(corrupt("not a voxel cache entry"));
        }
        let word = |i: usize| u32::from_le_bytes(bytes[i..i + 4].try_into().expect("4 bytes"));
        let (cells, count) = (word(4) as usize, word(8) as usize);
        if cells != config.cells || bytes.len() != 12 + count * 28 {
            return Err(corrupt("size does not match its header"));
        }
        for (linear, token) in out.chunks_exact_mut(VOXEL_CHANNELS).enumerate() {
            token.copy_from_slice(&config.token(linear, 0, &[0.0; 6]));
        }
        for r in 0..count {
            let base = 12 + r * 28;
            let linear = word(base) as usize;
            if linear >= config.voxel_count() {
                return Err(corrupt("cell index out of range"));
            }
            let token = &mut out[linear * VOXEL_CHANNELS..(linear + 1) * VOXEL_CHANNELS];
            for c in 0..6 {
                token[c] = f32::from_le_bytes(
                    bytes[base + 4 + 4 * c..base + 8 + 4 * c]
                        .try_into()
                        .expect("4 bytes"),
                );
            }
            token[9] = 1.0;
        }
        Ok(true)
    }

    /// Writes the occupied cells of dense tokens `tokens` to `path` (atomically).
    pub fn store(
        &self,
        path: &Path,
        config: &VoxelConfig,
        tokens: &[f32],
    ) -> Result<(), DataError> {
        let occupied: Vec<(usize, &[f32])> = tokens
            .chunks_exact(VOXEL_CHANNELS)
            .enumerate()
            .filter(|(_, t)| t[9] > 0.0)
            .collect();
        let mut bytes = Vec::with_capacity(12 + occupied.len() * 28);
        bytes.extend_from_slice(MAGIC);
        bytes.extend_from_slice(&(config.cells as u32).to_le_bytes());
        bytes.extend_from_slice(&(occupied.len() as u32).to_le_bytes());
        for (linear, t) in occupied {
            bytes.extend_from_slice(&(linear as u32).to_le_bytes());
            for v in &t[..6] {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        let parent = path.parent().expect("entries live in a subfolder");
        std::fs::create_dir_all(parent)
            .map_err(|e| DataError::Invalid(format!("cannot create {}: {e}", parent.display())))?;
        crate::vocab::fsio::write_atomic_shared(path, &bytes)
            .map_err(|e| DataError::Invalid(e.to_string()))
    }
}
