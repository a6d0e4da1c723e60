//! `manifest.json`: alignsim's own record of a generated folder (format version, generator
//! settings, per-episode seed/success/phase histogram, and the SHA-256 of every file written).

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::EpisodeError;
use crate::scene::Embodiment;

/// One written episode (one embodiment).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeEntry {
    pub dir: String,
    pub embodiment: Embodiment,
    pub success: bool,
    pub frames: usize,
    pub label_agreement: f64,
    /// Frames per phase name, every phase present.
    pub phase_frames: BTreeMap<String, usize>,
}

/// An episode index: the robot and human demonstrations of one scene seed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairEntry {
    pub index: u64,
    pub seed: u64,
    /// 0 for the first try; `--retry-failed` counts up.
    pub attempt: u32,
    pub calib: String,
    pub episodes: Vec<EpisodeEntry>,
}

/// Which shard of a job wrote a partial manifest.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub index: u64,
    pub count: u64,
}

/// The generator settings that must agree between shards of one job.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobSettings {
    pub scene_file: String,
    pub scene_name: String,
    pub scene_sha256: String,
    pub generator_seed: u64,
    pub episodes: u64,
    pub embodiments: Vec<Embodiment>,
    pub image_format: String,
    /// Phase name -> frame factor, only phases that are oversampled.
    pub oversample: BTreeMap<String, f64>,
    pub retry_failed: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format_version: u32,
    pub alignsim_version: String,
    pub job: JobSettings,
    /// Present on a shard's partial manifest, absent on a whole job's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
    pub episodes: Vec<PairEntry>,
    /// Path relative to the folder -> SHA-256 (hex) of its bytes.
    pub files: BTreeMap<String, String>,
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    format!("{:x}", Sha256::digest(bytes))
}

impl Manifest {
    pub fn read(path: &Path) -> Result<Manifest, EpisodeError> {
        let bytes = std::fs::read(path).map_err(|source| EpisodeError::io(path, source))?;
        let manifest: Manifest =
            serde_json::from_slice(&bytes).map_err(|error| EpisodeError::Invalid {
                path: path.display().to_string(),
                field: "manifest".into(),
                expected: error.to_string(),
            })?;
        if manifest.format_version > super::FORMAT_VERSION {
            return Err(EpisodeError::Version {
                path: path.display().to_string(),
                found: manifest.format_version,
            });
        }
        Ok(manifest)
    }

    pub fn to_json(&self) -> Vec<u8> {
        let mut text = serde_json::to_string_pretty(self).expect("manifest serialises");
        text.push('\n');
        text.into_bytes()
    }

    /// Per embodiment: (episodes, successes, frames, frames per phase).
    pub fn totals(&self, embodiment: Embodiment) -> (usize, usize, usize, BTreeMap<String, usize>) {
        let mut totals = (0, 0, 0, BTreeMap::new());
        for entry in self
            .episodes
            .iter()
            .flat_map(|p| &p.episodes)
            .filter(|e| e.embodiment == embodiment)
        {
            totals.0 += 1;
            totals.1 += usize::from(entry.success);
            totals.2 += entry.frames;
            for (phase, n) in &entry.phase_frames {
                *totals.3.entry(phase.clone()).or_insert(0) += n;
            }
        }
        totals
    }
}
