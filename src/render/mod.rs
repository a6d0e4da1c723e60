//! Headless rendering of RGB and metric depth with wgpu (Vulkan: a GPU, or Mesa's lavapipe on
//! machines without one). [`RenderScene`] says what to draw for an episode (meshes from the sim's
//! shapes, materials, the appearance draw, cameras); [`Renderer`] draws views of it.
//!
//! Depth is z in the camera optical frame (x right, y down, z forward), in metres, 0 where
//! nothing was drawn.

mod gpu;
pub mod mesh;
mod scene;
pub mod texture;

use std::path::Path;

pub use gpu::{FRAMES_IN_FLIGHT, NEAR_M, Renderer, View, camera_view_proj};
pub use scene::{Attachment, Lighting, Material, RenderObject, RenderScene};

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
    #[error("cannot write {path}: {source}")]
    Write {
        path: String,
        source: std::io::Error,
    },
    #[error("cannot encode {path}: {message}")]
    Encode { path: String, message: String },
}

/// One rendered view read back to host memory.
#[derive(Clone, Debug, PartialEq)]
pub struct RgbdImage {
    pub width: u32,
    pub height: u32,
    /// Row-major RGB8 (sRGB).
    pub color_rgb: Vec<u8>,
    /// Row-major z in metres, 0 for background.
    pub depth_m: Vec<f32>,
}

impl RgbdImage {
    pub fn depth_at(&self, u: u32, v: u32) -> f32 {
        self.depth_m[(v * self.width + u) as usize]
    }

    /// Depth in whole millimetres (0 = background, saturating at 65.535 m), as RH20T stores it.
    pub fn depth_mm(&self) -> Vec<u16> {
        self.depth_units(1000.0)
    }

    /// Depth in whole units of 1 / `units_per_m` metres (0 = background, saturating).
    pub fn depth_units(&self, units_per_m: f64) -> Vec<u16> {
        self.depth_m
            .iter()
            .map(|&z| (f64::from(z) * units_per_m).round().clamp(0.0, 65535.0) as u16)
            .collect()
    }

    /// PNG bytes of the colour image (RGB8).
    pub fn color_png(&self) -> Result<Vec<u8>, RenderError> {
        encode_png(
            &self.color_rgb,
            self.width,
            self.height,
            image::ExtendedColorType::Rgb8,
        )
    }

    /// PNG bytes of the depth image (16-bit grey, millimetres).
    pub fn depth_png_mm(&self) -> Result<Vec<u8>, RenderError> {
        self.depth_png(1000.0)
    }

    /// PNG bytes of the depth image in units of 1 / `units_per_m` metres.
    pub fn depth_png(&self, units_per_m: f64) -> Result<Vec<u8>, RenderError> {
        let bytes: Vec<u8> = self
            .depth_units(units_per_m)
            .iter()
            .flat_map(|v| v.to_be_bytes())
            .collect();
        encode_png(
            &bytes,
            self.width,
            self.height,
            image::ExtendedColorType::L16,
        )
    }
}

fn encode_png(
    data: &[u8],
    width: u32,
    height: u32,
    color: image::ExtendedColorType,
) -> Result<Vec<u8>, RenderError> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    // L16 data is big-endian as PNG stores it; the encoder takes native-endian u16 samples.
    let samples: Vec<u8> = if color == image::ExtendedColorType::L16 {
        data.chunks_exact(2)
            .flat_map(|b| u16::from_be_bytes([b[0], b[1]]).to_ne_bytes())
            .collect()
    } else {
        data.to_vec()
    };
    // Fast deflate with the Paeth filter: ~0.5 ms for a 640x360 depth map against ~3.7 ms for
    // the default settings, at ~50 KB instead of ~10 KB for a far-reaching view.
    image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Paeth,
    )
    .write_image(&samples, width, height, color)
    .map_err(|error| RenderError::Encode {
        path: "<memory>".into(),
        message: error.to_string(),
    })?;
    Ok(out)
}

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename, so a
/// reader never sees a half-written file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), RenderError> {
    let error = |source| RenderError::Write {
        path: path.display().to_string(),
        source,
    };
    let file_name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let temporary = path.with_file_name(format!(".{file_name}.partial"));
    std::fs::write(&temporary, bytes).map_err(error)?;
    std::fs::rename(&temporary, path).map_err(error)
}
