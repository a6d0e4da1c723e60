//! The commands' work as library calls, above every other layer: what `alignsim eval` does
//! with a run folder ([`evaluate`]), what `alignsim inspect` finds in a dataset folder
//! ([`inspect`]) and the main job end to end ([`quickstart`], feature `render`), so the CLI
//! only parses flags and prints.

use std::path::PathBuf;

pub mod evaluate;
pub mod inspect;
#[cfg(feature = "render")]
pub mod quickstart;

/// An error of a pipeline: one of its stages', or a file it could not create.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Train(#[from] crate::train::TrainError),
    #[cfg(feature = "render")]
    #[error(transparent)]
    Generate(#[from] crate::generate::GenerateError),
    #[error(transparent)]
    Scene(#[from] crate::scene::SceneError),
    #[error(transparent)]
    Write(#[from] crate::vocab::fsio::WriteError),
    #[error(transparent)]
    Episode(#[from] crate::formats::episode::EpisodeError),
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: {source}", path.display())]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
}
