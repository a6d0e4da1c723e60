//! From episodes on disk to model inputs: the sample index over one or many dataset roots
//! ([`index`]), splits that never cut an episode pair ([`split`]), samplers ([`sampler`]) and
//! parallel batch decoding into voxel tokens ([`batch`]). Everything is deterministic given its
//! seed. [`cache`] optionally keeps voxelised frames on disk across runs; [`features`] keeps a
//! frozen frame model's per-frame features and batches them as sequences. [`source`] parses
//! `--data` values (alignsim folders or `rh20t:ROOT[:labels=DIR]...`) and `--mix` weights.

pub mod augment;
pub mod batch;
pub mod cache;
pub mod features;
pub mod images;
pub mod index;
pub mod motion;
pub mod pairs;
pub mod sampler;
pub mod source;
pub mod split;

pub use batch::{RobotInput, RobotInputs, Tokens, VoxelBatch, VoxelFrame};
pub use index::{EpisodeRef, Sample, SampleIndex};
pub use sampler::SamplerKind;
pub use source::{DataSource, Mix};
pub use split::{Split, SplitBy, SplitConfig, SplitName};

use crate::formats::episode::EpisodeError;

/// Why data could not be indexed, split or decoded.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error(transparent)]
    Episode(#[from] EpisodeError),
    #[error("{0}")]
    Invalid(String),
    #[error("{episode}: frame {frame}: {message}")]
    Frame {
        episode: String,
        frame: usize,
        message: String,
    },
}
