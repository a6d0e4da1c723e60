//! Colour frames as image models read them: resized (aspect squashed, bilinear) to a square,
//! ImageNet-normalised; and [`ImageStore`], the resized frames of a run held in memory as
//! bytes for end-to-end training (decoded once, normalised per batch).

use rayon::prelude::*;

use super::{DataError, Sample, SampleIndex};

/// ImageNet mean and standard deviation per RGB channel.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// RGB bytes (H, W, 3) resized (aspect squashed, bilinear) to `size` x `size`, still bytes.
pub fn resize_rgb(rgb: &[u8], width: u32, height: u32, size: u32) -> Result<Vec<u8>, DataError> {
    let image = rgb_image(rgb, width, height)?;
    Ok(
        image::imageops::resize(&image, size, size, image::imageops::FilterType::Triangle)
            .into_raw(),
    )
}

/// RGB bytes (H, W, 3) as an image; an error naming the sizes when they do not match.
pub fn rgb_image(rgb: &[u8], width: u32, height: u32) -> Result<image::RgbImage, DataError> {
    image::RgbImage::from_raw(width, height, rgb.to_vec()).ok_or_else(|| {
        DataError::Invalid(format!(
            "colour buffer of {} bytes is not {width}x{height} RGB",
            rgb.len()
        ))
    })
}

/// ImageNet normalisation of square RGB bytes (S, S, 3) into the planar tensor (3, S, S),
/// appended to `out`.
pub fn normalize_into(resized: &[u8], out: &mut Vec<f32>) {
    let plane = resized.len() / 3;
    let start = out.len();
    out.resize(start + 3 * plane, 0.0);
    let dst = &mut out[start..];
    for (i, p) in resized.chunks_exact(3).enumerate() {
        for c in 0..3 {
            dst[c * plane + i] = (f32::from(p[c]) / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
        }
    }
}

/// The normalised tensor (3, size, size) of one colour frame.
pub fn preprocess(rgb: &[u8], width: u32, height: u32, size: u32) -> Result<Vec<f32>, DataError> {
    let mut out = Vec::new();
    normalize_into(&resize_rgb(rgb, width, height, size)?, &mut out);
    Ok(out)
}

/// The decoded colour frame of a sample (its camera's stored frame, colour only).
pub fn color_frame(
    index: &SampleIndex,
    sample: &Sample,
) -> Result<crate::formats::episode::Frame, DataError> {
    let e = &index.episodes[sample.episode as usize];
    Ok(e.episode.decode(
        e.camera,
        sample.frame as usize,
        crate::formats::episode::Decode::ColorOnly,
    )?)
}

/// The colour frame of a sample, resized.
pub fn resized_frame(
    index: &SampleIndex,
    sample: &Sample,
    size: u32,
) -> Result<Vec<u8>, DataError> {
    let frame = color_frame(index, sample)?;
    resize_rgb(&frame.color_rgb, frame.width, frame.height, size)
}

/// Resized colour frames of a list of samples, in its order.
#[derive(Clone, Debug)]
pub struct ImageStore {
    side: u32,
    pixels: Vec<u8>,
}

impl ImageStore {
    /// Decodes and resizes every sample's colour frame (rayon-parallel, `on_batch(done,
    /// batches)` after each batch of 256).
    pub fn decode(
        index: &SampleIndex,
        samples: &[Sample],
        side: u32,
        mut on_batch: impl FnMut(usize, usize),
    ) -> Result<ImageStore, DataError> {
        let row = (side * side * 3) as usize;
        let mut pixels = Vec::with_capacity(samples.len() * row);
        let batches = samples.len().div_ceil(256);
        for (b, chunk) in samples.chunks(256).enumerate() {
            let images: Vec<Vec<u8>> = chunk
                .par_iter()
                .map(|s| resized_frame(index, s, side))
                .collect::<Result<_, _>>()?;
            for image in images {
                pixels.extend_from_slice(&image);
            }
            on_batch(b + 1, batches);
        }
        Ok(ImageStore { side, pixels })
    }

    pub fn side(&self) -> u32 {
        self.side
    }

    pub fn len(&self) -> usize {
        self.pixels.len() / (self.side * self.side * 3) as usize
    }

    pub fn is_empty(&self) -> bool {
        self.pixels.is_empty()
    }

    /// Normalised planar images (rows.len(), 3, S, S), row-major.
    pub fn normalized(&self, rows: &[usize]) -> Vec<f32> {
        let row = (self.side * self.side * 3) as usize;
        let mut out = Vec::with_capacity(rows.len() * row);
        for &r in rows {
            normalize_into(&self.pixels[r * row..(r + 1) * row], &mut out);
        }
        out
    }
}
