//! The on-disk episode format: RH20T's configuration-folder layout plus alignsim's manifest.
//! This module owns the path templates and format version ([`layout`]), the writer ([`write`]),
//! the reader ([`read`]) and the manifest ([`manifest`]); `.npy` files go through
//! [`crate::formats::npy`].

pub mod layout;
pub mod manifest;
pub mod read;
mod trace_io;
pub mod write;

use std::path::Path;

pub use layout::FORMAT_VERSION;
pub use manifest::{EpisodeEntry, JobSettings, Manifest, PairEntry, Shard};
pub use read::{
    Calib, CameraStream, Dataset, Decode, Episode, Frame, FrameJoin, FrameSource, OpenOptions,
};
pub use write::{EpisodeInfo, PartialEpisode, write_calib};

/// Something wrong that does not stop the reading: a file and why (the `problems` of
/// `rh20t inspect`).
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct Problem {
    pub path: String,
    pub reason: String,
}

impl Problem {
    pub fn new(path: &Path, reason: impl Into<String>) -> Problem {
        Problem {
            path: path.display().to_string(),
            reason: reason.into(),
        }
    }
}

/// How frames are stored: per-frame files (JPEG or PNG colour, PNG depth), or per camera an
/// H.264 `color.mp4` and a two-plane `depth.mp4` (RH20T's raw-release encoding).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageFormat {
    Jpg,
    Png,
    Mp4,
}

impl ImageFormat {
    pub fn extension(self) -> &'static str {
        match self {
            ImageFormat::Jpg => "jpg",
            ImageFormat::Png => "png",
            ImageFormat::Mp4 => "mp4",
        }
    }
}

/// Why an episode could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {field}: expected {expected}")]
    Invalid {
        path: String,
        field: String,
        expected: String,
    },
    #[error(
        "{path}: format version {found} is newer than this alignsim reads ({})",
        FORMAT_VERSION
    )]
    Version { path: String, found: u32 },
    #[error("{path}: {source}")]
    Npy {
        path: String,
        source: crate::formats::npy::NpyError,
    },
    #[error("{path}: cannot decode image: {message}")]
    Decode { path: String, message: String },
    #[error("cannot encode {0}")]
    Encode(String),
}

impl EpisodeError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> EpisodeError {
        EpisodeError::Io {
            path: path.display().to_string(),
            source,
        }
    }
}
