//! Standard image augmentation of the human branch's training frames: a random crop (a small
//! shift and zoom, what a camera moved a few centimetres does to the image) and colour jitter
//! (brightness, contrast, saturation, hue). One draw per (episode, view) applies to every frame
//! of that episode, as a re-rendered episode under another light and camera would look; the
//! frozen-feature path caches the features of each drawn view (`infer::ImageBackbone`).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::DataError;

/// `[backbone] augment`: how many augmented views of every train episode, and the ranges each
/// draw comes from. Defaults: no views; when views are asked for, torchvision-like
/// `ColorJitter(0.3, 0.3, 0.3, 0.03)` and crops keeping 85-100 % of each side.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AugmentConfig {
    /// Augmented views of every train episode besides the clean one; each epoch trains on one
    /// of the 1 + `views` (drawn per epoch from the run's seed). 0 (default): none.
    pub views: usize,
    /// Brightness factor, uniform in [1 - x, 1 + x].
    pub brightness: f64,
    /// Contrast factor about the image's mean grey, uniform in [1 - x, 1 + x].
    pub contrast: f64,
    /// Saturation factor about each pixel's grey, uniform in [1 - x, 1 + x].
    pub saturation: f64,
    /// Hue rotation, a fraction of a turn, uniform in [-x, x].
    pub hue: f64,
    /// The crop keeps a fraction of each side uniform in [min_scale, 1], at a uniform offset.
    pub min_scale: f64,
}

impl Default for AugmentConfig {
    fn default() -> AugmentConfig {
        AugmentConfig {
            views: 0,
            brightness: 0.3,
            contrast: 0.3,
            saturation: 0.3,
            hue: 0.03,
            min_scale: 0.85,
        }
    }
}

impl AugmentConfig {
    /// Whether nothing is augmented (the default).
    pub fn is_off(&self) -> bool {
        self.views == 0
    }

    /// The field that is out of range (name, value, expected), if any.
    pub fn invalid(&self) -> Option<(&'static str, String, &'static str)> {
        let unit = |x: f64| x.is_finite() && (0.0..1.0).contains(&x);
        if self.views > 16 {
            return Some(("views", self.views.to_string(), "0 to 16"));
        }
        for (name, value) in [
            ("brightness", self.brightness),
            ("contrast", self.contrast),
            ("saturation", self.saturation),
        ] {
            if !unit(value) {
                return Some((name, value.to_string(), "in [0, 1)"));
            }
        }
        if !(self.hue.is_finite() && (0.0..=0.5).contains(&self.hue)) {
            return Some((
                "hue",
                self.hue.to_string(),
                "in [0, 0.5] (a fraction of a turn)",
            ));
        }
        if !(self.min_scale.is_finite() && self.min_scale > 0.0 && self.min_scale <= 1.0) {
            return Some(("min_scale", self.min_scale.to_string(), "in (0, 1]"));
        }
        None
    }

    /// The draw of view `view` (1-based) of the episode named `episode` under run seed `seed`.
    pub fn draw(&self, seed: u64, episode: &str, view: usize) -> Augmentation {
        use sha2::Digest;
        let digest = sha2::Sha256::digest(episode.as_bytes());
        let name = u64::from_le_bytes(digest[..8].try_into().expect("8 bytes"));
        let stream =
            crate::vocab::seed::derive(crate::vocab::seed::derive(seed, name), view as u64);
        let mut rng = ChaCha8Rng::seed_from_u64(stream);
        let mut factor = |x: f64| 1.0 + rng.random_range(-1.0..=1.0) * x;
        let (brightness, contrast, saturation) = (
            factor(self.brightness),
            factor(self.contrast),
            factor(self.saturation),
        );
        let hue = rng.random_range(-1.0..=1.0) * self.hue;
        let scale = [
            rng.random_range(self.min_scale..=1.0),
            rng.random_range(self.min_scale..=1.0),
        ];
        let origin = [
            rng.random_range(0.0..=1.0) * (1.0 - scale[0]),
            rng.random_range(0.0..=1.0) * (1.0 - scale[1]),
        ];
        Augmentation {
            crop: [origin[0], origin[1], scale[0], scale[1]],
            brightness,
            contrast,
            saturation,
            hue,
        }
    }
}

/// One drawn augmentation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Augmentation {
    /// The kept rectangle as fractions of the frame: left, top, width, height.
    pub crop: [f64; 4],
    pub brightness: f64,
    pub contrast: f64,
    pub saturation: f64,
    /// Fraction of a turn.
    pub hue: f64,
}

impl Augmentation {
    /// Changes nothing.
    pub const IDENTITY: Augmentation = Augmentation {
        crop: [0.0, 0.0, 1.0, 1.0],
        brightness: 1.0,
        contrast: 1.0,
        saturation: 1.0,
        hue: 0.0,
    };

    /// The parameters as bytes (what a cache key adds for this view).
    pub fn key_bytes(&self) -> Vec<u8> {
        let values = [
            self.crop[0],
            self.crop[1],
            self.crop[2],
            self.crop[3],
            self.brightness,
            self.contrast,
            self.saturation,
            self.hue,
        ];
        values.iter().flat_map(|v| v.to_le_bytes()).collect()
    }

    /// RGB bytes (H, W, 3): the crop resized (aspect squashed, bilinear) to `size` x `size`,
    /// then brightness, contrast, saturation and hue, clamped to bytes.
    pub fn apply(
        &self,
        rgb: &[u8],
        width: u32,
        height: u32,
        size: u32,
    ) -> Result<Vec<u8>, DataError> {
        let image = super::images::rgb_image(rgb, width, height)?;
        let px = |fraction: f64, side: u32| (fraction * f64::from(side)).round() as u32;
        let (x, y) = (px(self.crop[0], width), px(self.crop[1], height));
        let w = px(self.crop[2], width).clamp(1, width - x.min(width - 1));
        let h = px(self.crop[3], height).clamp(1, height - y.min(height - 1));
        let cropped = image::imageops::crop_imm(&image, x, y, w, h).to_image();
        let resized =
            image::imageops::resize(&cropped, size, size, image::imageops::FilterType::Triangle);
        let mut pixels: Vec<[f32; 3]> = resized
            .pixels()
            .map(|p| p.0.map(|c| f32::from(c) * self.brightness as f32))
            .collect();
        // Contrast about the (brightened) image's mean grey.
        let grey = |p: &[f32; 3]| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
        let mean = pixels.iter().map(grey).sum::<f32>() / pixels.len().max(1) as f32;
        let (c, s) = (self.contrast as f32, self.saturation as f32);
        let rotate = hue_rotation(self.hue);
        let mut out = Vec::with_capacity(pixels.len() * 3);
        for p in &mut pixels {
            *p = p.map(|v| (v - mean) * c + mean);
            let g = grey(p);
            *p = p.map(|v| (v - g) * s + g);
            let rotated: [f32; 3] =
                std::array::from_fn(|i| (0..3).map(|j| rotate[i][j] * p[j]).sum());
            out.extend(rotated.map(|v| v.round().clamp(0.0, 255.0) as u8));
        }
        Ok(out)
    }
}

/// The RGB matrix that turns hues by `turns` of a full turn about the grey axis, keeping each
/// pixel's luma (a rotation of the YIQ chroma plane).
fn hue_rotation(turns: f64) -> [[f32; 3]; 3] {
    const TO_YIQ: [[f64; 3]; 3] = [
        [0.299, 0.587, 0.114],
        [0.595_716, -0.274_453, -0.321_263],
        [0.211_456, -0.522_591, 0.311_135],
    ];
    let to_yiq = nalgebra::Matrix3::from_row_slice(&TO_YIQ.concat());
    let inverse = to_yiq.try_inverse().expect("the YIQ matrix is invertible");
    let (sin, cos) = (turns * std::f64::consts::TAU).sin_cos();
    let turn = nalgebra::Matrix3::new(1.0, 0.0, 0.0, 0.0, cos, -sin, 0.0, sin, cos);
    let m = inverse * turn * to_yiq;
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)] as f32))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 40 x 30 frame: a horizontal red ramp, green by row, blue constant.
    fn frame() -> Vec<u8> {
        (0..30u32)
            .flat_map(|y| (0..40u32).flat_map(move |x| [(x * 6) as u8, (y * 8) as u8, 90]))
            .collect()
    }

    #[test]
    fn the_identity_is_the_plain_resize() {
        let rgb = frame();
        let plain = crate::data::images::resize_rgb(&rgb, 40, 30, 16).unwrap();
        assert_eq!(
            Augmentation::IDENTITY.apply(&rgb, 40, 30, 16).unwrap(),
            plain
        );
    }

    #[test]
    fn the_crop_is_the_resize_of_the_kept_rectangle() {
        let rgb = frame();
        // The right half, rows 10..25.
        let a = Augmentation {
            crop: [0.5, 10.0 / 30.0, 0.5, 0.5],
            ..Augmentation::IDENTITY
        };
        let kept: Vec<u8> = (10..25u32)
            .flat_map(|y| (20..40u32).flat_map(move |x| [(x * 6) as u8, (y * 8) as u8, 90]))
            .collect();
        let want = crate::data::images::resize_rgb(&kept, 20, 15, 16).unwrap();
        assert_eq!(a.apply(&rgb, 40, 30, 16).unwrap(), want);
    }

    #[test]
    fn colour_jitter_matches_its_definitions() {
        let grey_pixel = |v: u8| vec![v; 4 * 4 * 3];
        let bright = Augmentation {
            brightness: 1.25,
            ..Augmentation::IDENTITY
        };
        assert_eq!(
            bright.apply(&grey_pixel(100), 4, 4, 4).unwrap(),
            grey_pixel(125)
        );
        // Contrast about the mean grey: a two-level image spreads by the factor.
        let two: Vec<u8> = (0..16)
            .flat_map(|i| [if i < 8 { 100 } else { 140 }; 3])
            .collect();
        let contrast = Augmentation {
            contrast: 1.5,
            ..Augmentation::IDENTITY
        };
        let out = Augmentation::apply(&contrast, &two, 4, 4, 4).unwrap();
        assert_eq!(&out[..3], &[90, 90, 90]);
        assert_eq!(&out[45..], &[150, 150, 150]);
        // Saturation 0 leaves each pixel's grey; hue leaves greys alone and a whole turn is
        // the identity.
        let colour: Vec<u8> = [200u8, 40, 10].repeat(16);
        let grey = Augmentation {
            saturation: 0.0,
            ..Augmentation::IDENTITY
        };
        let g = (0.299f32 * 200.0 + 0.587 * 40.0 + 0.114 * 10.0).round() as u8;
        assert_eq!(grey.apply(&colour, 4, 4, 4).unwrap(), [g; 3].repeat(16));
        // A muted colour, so no channel clamps and the luma is kept.
        let colour: Vec<u8> = [160u8, 110, 90].repeat(16);
        for turns in [0.1, -0.25] {
            let hue = Augmentation {
                hue: turns,
                ..Augmentation::IDENTITY
            };
            assert_eq!(hue.apply(&grey_pixel(77), 4, 4, 4).unwrap(), grey_pixel(77));
            let turned = hue.apply(&colour, 4, 4, 4).unwrap();
            assert_ne!(turned, colour);
            let luma = |p: &[u8]| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32;
            assert!((luma(&turned[..3]) - luma(&colour[..3])).abs() < 1.5);
        }
        let m = hue_rotation(1.0);
        for (i, row) in m.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                assert!((v - f32::from(u8::from(i == j))).abs() < 1e-5, "{m:?}");
            }
        }
    }

    #[test]
    fn draws_are_seeded_per_episode_and_view_and_stay_in_range() {
        let config = AugmentConfig {
            views: 2,
            ..AugmentConfig::default()
        };
        let a = config.draw(1, "scene_0001", 1);
        assert_eq!(a, config.draw(1, "scene_0001", 1));
        assert_ne!(a, config.draw(1, "scene_0001", 2));
        assert_ne!(a, config.draw(1, "scene_0002", 1));
        assert_ne!(a, config.draw(2, "scene_0001", 1));
        for view in 1..200 {
            let d = config.draw(3, "e", view);
            for f in [d.brightness, d.contrast, d.saturation] {
                assert!((0.7..=1.3).contains(&f), "{d:?}");
            }
            assert!(d.hue.abs() <= 0.03);
            assert!((0.85..=1.0).contains(&d.crop[2]) && (0.85..=1.0).contains(&d.crop[3]));
            assert!(d.crop[0] + d.crop[2] <= 1.0 + 1e-12 && d.crop[1] + d.crop[3] <= 1.0 + 1e-12);
        }
        let bad = AugmentConfig {
            min_scale: 0.0,
            ..config.clone()
        };
        assert_eq!(bad.invalid().map(|(f, _, _)| f), Some("min_scale"));
        assert_eq!(config.invalid(), None);
    }
}
