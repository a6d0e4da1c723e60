//! The RGB-D image buffer shared by the renderer (which fills it), the episode writer (which
//! encodes it) and the learning side (which back-projects it). Vocabulary level: no GPU code.

/// One RGB-D view in host memory.
#[derive(Clone, Debug, PartialEq)]
pub struct RgbdImage {
    pub width: u32,
    pub height: u32,
    /// Row-major RGB8 (sRGB).
    pub color_rgb: Vec<u8>,
    /// Row-major z in metres, 0 for background (or no reading).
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
    pub fn color_png(&self) -> Result<Vec<u8>, image::ImageError> {
        color_png(&self.color_rgb, self.width, self.height)
    }

    /// PNG bytes of the depth image (16-bit grey, millimetres).
    pub fn depth_png_mm(&self) -> Result<Vec<u8>, image::ImageError> {
        self.depth_png(1000.0)
    }

    /// PNG bytes of the depth image in units of 1 / `units_per_m` metres.
    pub fn depth_png(&self, units_per_m: f64) -> Result<Vec<u8>, image::ImageError> {
        depth_png(&self.depth_units(units_per_m), self.width, self.height)
    }
}

/// 16-bit grey PNG bytes of row-major depth units.
pub fn depth_png(units: &[u16], width: u32, height: u32) -> Result<Vec<u8>, image::ImageError> {
    let samples: Vec<u8> = units.iter().flat_map(|v| v.to_ne_bytes()).collect();
    encode_png(&samples, width, height, image::ExtendedColorType::L16)
}

/// PNG bytes of row-major RGB8.
pub fn color_png(rgb: &[u8], width: u32, height: u32) -> Result<Vec<u8>, image::ImageError> {
    encode_png(rgb, width, height, image::ExtendedColorType::Rgb8)
}

/// JPEG bytes of row-major RGB8 (jpeg-encoder's SIMD path: ~2.3 ms a 640x360 frame against
/// ~6 ms for image's). An error says why (the only one: sides above 65535).
pub fn color_jpeg(rgb: &[u8], width: u32, height: u32, quality: u8) -> Result<Vec<u8>, String> {
    let mut out = Vec::new();
    let side =
        |v: u32| u16::try_from(v).map_err(|_| format!("{width}x{height} is too large for JPEG"));
    jpeg_encoder::Encoder::new(&mut out, quality)
        .encode(
            rgb,
            side(width)?,
            side(height)?,
            jpeg_encoder::ColorType::Rgb,
        )
        .map_err(|e| e.to_string())?;
    Ok(out)
}

/// `samples` are native-endian for 16-bit types, as the encoder takes them.
fn encode_png(
    samples: &[u8],
    width: u32,
    height: u32,
    color: image::ExtendedColorType,
) -> Result<Vec<u8>, image::ImageError> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    // Fast deflate with the Paeth filter: ~0.5 ms for a 640x360 depth map against ~3.7 ms for
    // the default settings, at ~50 KB instead of ~10 KB for a far-reaching view.
    image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Paeth,
    )
    .write_image(samples, width, height, color)?;
    Ok(out)
}
