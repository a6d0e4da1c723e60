//! Headless rendering of RGB and metric depth with wgpu (Vulkan: a GPU, or Mesa's lavapipe on
//! machines without one). [`RenderScene`] says what to draw for an episode (meshes from the sim's
//! shapes, materials, the appearance draw, cameras); [`Renderer`] draws views of it.
//!
//! Depth is z in the camera optical frame (x right, y down, z forward), in metres, 0 where
//! nothing was drawn.

mod gpu;
pub mod hand;
pub mod mesh;
mod scene;
pub mod texture;

pub use gpu::{FRAMES_IN_FLIGHT, NEAR_M, Renderer, View, camera_view_proj};
pub use scene::{Attachment, Lighting, Material, RenderObject, RenderScene};

pub use crate::vocab::fsio::write_atomic;
pub use crate::vocab::rgbd::RgbdImage;

/// Why rendering failed.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error(
        "no Vulkan adapter found ({0}); on a machine without a GPU install Mesa's software Vulkan: \
         `apt-get install mesa-vulkan-drivers` (or run tools/setup.sh)"
    )]
    NoAdapter(String),
    #[error("the render device failed: {0}")]
    Device(String),
    #[error("no scene loaded into the renderer")]
    NotLoaded,
    #[error("a view gives {got} object poses, the loaded scene has {expected} objects")]
    PoseCount { expected: usize, got: usize },
    #[error(transparent)]
    Write(#[from] crate::vocab::fsio::WriteError),
}
