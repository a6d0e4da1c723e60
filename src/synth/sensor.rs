//! The depth camera model: what an active-stereo RealSense D400-series camera (RH20T's D415 and
//! D435) records where the renderer gives exact z. Vocabulary level (no GPU): it works on an
//! [`RgbdImage`] and the camera's intrinsics, so the renderer, tests and offline tools share it.
//!
//! Stereo depth is `z = f b / d` for the disparity `d` (pixels at the matching resolution, focal
//! length `f` there, baseline `b`). The model:
//! - **noise**: `d` gets Gaussian noise of `disparity_noise_px`, so the z noise is
//!   `z^2 sigma_d / (f b)` to first order, growing with z squared;
//! - **quantisation**: `d` is rounded to `1 / subpixel_steps` pixel before `z = f b / d`;
//! - **occlusion**: a point the second imager (at `+x`, one baseline away) cannot see has no
//!   depth: the band beside the left edge of a nearer surface, `f b (1/z_near - 1/z_far)` pixels
//!   wide, as in D400 depth images;
//! - **steep surfaces**: an angle between the view ray and the surface normal (from the depth
//!   map's own neighbours) beyond `max_incidence_deg` gives no depth; depth edges are such
//!   surfaces too, so their pixels drop out;
//! - **dark surfaces**: pixels whose linear luminance is below `dark_luminance` drop out with
//!   probability `dark_invalid_fraction` (the projected pattern does not come back);
//! - **range**: z outside `[min_range_m, max_range_m]` is invalid.
//!
//! Invalid pixels are 0, as RealSense and RH20T store them. Seeded: the same image, intrinsics
//! and seed give the same result.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::scene::camera::Intrinsics;
use crate::scene::{DepthModelKind, DepthSpec};
use crate::vocab::rgbd::RgbdImage;

/// Linear luminance of an sRGB8 pixel.
fn luminance(rgb: &[u8]) -> f64 {
    let linear = |c: u8| {
        let c = f64::from(c) / 255.0;
        if c <= 0.04045 {
            c / 12.92
        } else {
            ((c + 0.055) / 1.055).powf(2.4)
        }
    };
    0.2126 * linear(rgb[0]) + 0.7152 * linear(rgb[1]) + 0.0722 * linear(rgb[2])
}

/// Applies the depth model of `spec` to `image` (a view with intrinsics `k`), seeded by `seed`.
/// `ideal` leaves the image as it is.
pub fn apply(spec: &DepthSpec, image: &mut RgbdImage, k: &Intrinsics, seed: u64) {
    if spec.model == DepthModelKind::Ideal {
        return;
    }
    let (w, h) = (image.width as usize, image.height as usize);
    let depth = &image.depth_m;
    let z_at = |u: usize, v: usize| f64::from(depth[v * w + u]);
    let mut valid: Vec<bool> = depth
        .iter()
        .map(|&z| {
            let z = f64::from(z);
            z > 0.0 && z >= spec.min_range_m && z <= spec.max_range_m
        })
        .collect();

    // Occlusion: in the second imager a point at column u lands at u - f b / z. Scanning each
    // row from the right, a point is hidden when a point to its right lands at or left of it
    // (that point is nearer: its disparity is larger by more than their distance in pixels).
    let fb_image = k.fx * spec.baseline_m;
    for v in 0..h {
        let mut leftmost = f64::INFINITY;
        for u in (0..w).rev() {
            let z = z_at(u, v);
            if z <= 0.0 {
                continue;
            }
            let landing = u as f64 - fb_image / z;
            if leftmost <= landing {
                valid[v * w + u] = false;
            }
            leftmost = leftmost.min(landing);
        }
    }

    // Steep surfaces (and depth edges): the normal from central differences of back-projected
    // neighbours against the view ray.
    let cos_limit = spec.max_incidence_deg.to_radians().cos();
    let point = |u: usize, v: usize| {
        let p = k.back_project(u as f64, v as f64, z_at(u, v));
        nalgebra::Vector3::new(p.x, p.y, p.z)
    };
    for v in 1..h.saturating_sub(1) {
        for u in 1..w.saturating_sub(1) {
            let i = v * w + u;
            if !valid[i] {
                continue;
            }
            let neighbours = [(u - 1, v), (u + 1, v), (u, v - 1), (u, v + 1)];
            if neighbours.iter().any(|&(a, b)| z_at(a, b) <= 0.0) {
                continue;
            }
            let du = point(u + 1, v) - point(u - 1, v);
            let dv = point(u, v + 1) - point(u, v - 1);
            let normal = du.cross(&dv);
            let ray = point(u, v);
            let norm = normal.norm() * ray.norm();
            if norm > 0.0 && normal.dot(&ray).abs() / norm < cos_limit {
                valid[i] = false;
            }
        }
    }

    // Dark surfaces, then disparity noise and quantisation, in row-major order.
    let mut rng = ChaCha8Rng::seed_from_u64(crate::vocab::seed::derive(seed, 0xDE9_7A00));
    let fb_sensor =
        k.fx * f64::from(spec.sensor_width_px) / f64::from(image.width) * spec.baseline_m;
    let steps = f64::from(spec.subpixel_steps);
    for (i, z) in image.depth_m.iter_mut().enumerate() {
        if valid[i]
            && spec.dark_invalid_fraction > 0.0
            && luminance(&image.color_rgb[3 * i..3 * i + 3]) < spec.dark_luminance
            && rng.random::<f64>() < spec.dark_invalid_fraction
        {
            valid[i] = false;
        }
        if !valid[i] {
            *z = 0.0;
            continue;
        }
        let gaussian: f64 = StandardNormal.sample(&mut rng);
        let disparity = fb_sensor / f64::from(*z) + spec.disparity_noise_px * gaussian;
        let quantised = (disparity * steps).round() / steps;
        *z = if quantised > 0.0 {
            (fb_sensor / quantised) as f32
        } else {
            0.0
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const K: Intrinsics = Intrinsics::RH20T_104122061850_640X360;

    fn realsense() -> DepthSpec {
        DepthSpec {
            model: DepthModelKind::Realsense,
            ..DepthSpec::default()
        }
    }

    /// An image of grey surfaces at the given z per pixel.
    fn image(z: impl Fn(usize, usize) -> f32) -> RgbdImage {
        let (w, h) = (K.width as usize, K.height as usize);
        RgbdImage {
            width: K.width,
            height: K.height,
            color_rgb: vec![128; 3 * w * h],
            depth_m: (0..w * h).map(|i| z(i % w, i / w)).collect(),
        }
    }

    #[test]
    fn ideal_leaves_the_image_alone() {
        let mut a = image(|u, _| 0.8 + 0.001 * u as f32);
        let b = a.clone();
        apply(&DepthSpec::default(), &mut a, &K, 1);
        assert_eq!(a, b);
    }

    #[test]
    fn noise_on_a_wall_grows_with_z_squared_as_stereo_predicts() {
        let spec = realsense();
        let f_sensor = K.fx * 1280.0 / 640.0;
        for z in [0.6f32, 1.0, 2.0] {
            let mut im = image(|_, _| z);
            apply(&spec, &mut im, &K, 7);
            let errors: Vec<f64> = im
                .depth_m
                .iter()
                .map(|&d| f64::from(d) - f64::from(z))
                .collect();
            assert!(
                im.depth_m.iter().all(|&d| d > 0.0),
                "a facing grey wall stays valid"
            );
            let n = errors.len() as f64;
            let mean = errors.iter().sum::<f64>() / n;
            let sd = (errors.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / n).sqrt();
            let expected =
                f64::from(z).powi(2) * spec.disparity_noise_px / (f_sensor * spec.baseline_m);
            assert!(
                (sd / expected - 1.0).abs() < 0.05,
                "z {z}: sd {sd} vs {expected}"
            );
            assert!(mean.abs() < 0.1 * expected, "z {z}: bias {mean}");
        }
        // Without noise only the disparity quantisation is left: z = f b / (k / 32).
        let spec = DepthSpec {
            disparity_noise_px: 0.0,
            ..realsense()
        };
        let mut im = image(|_, _| 1.0);
        apply(&spec, &mut im, &K, 7);
        let fb = f_sensor * spec.baseline_m;
        let expected = fb / ((fb * 32.0).round() / 32.0);
        assert!(
            im.depth_m
                .iter()
                .all(|&d| (f64::from(d) - expected).abs() < 1e-6)
        );
    }

    #[test]
    fn the_second_imager_leaves_a_shadow_left_of_a_nearer_surface() {
        let spec = DepthSpec {
            disparity_noise_px: 0.0,
            ..realsense()
        };
        // A wall at 1 m with a box face at 0.8 m over columns 300..400.
        let mut im = image(|u, _| if (300..400).contains(&u) { 0.8 } else { 1.0 });
        apply(&spec, &mut im, &K, 3);
        let width = K.fx * spec.baseline_m * (1.0 / 0.8 - 1.0 / 1.0);
        let row = 180 * K.width as usize;
        let invalid: Vec<usize> = (0..K.width as usize)
            .filter(|&u| im.depth_m[row + u] == 0.0)
            .collect();
        // The shadow: the wall columns whose view from the second imager the box hides (plus
        // the edge columns the incidence test drops).
        let shadow: Vec<usize> = invalid.iter().copied().filter(|&u| u < 300).collect();
        assert!(
            !shadow.is_empty() && *shadow.last().unwrap() == 299,
            "{invalid:?}"
        );
        let measured = shadow.len() as f64;
        assert!(
            (measured - width).abs() <= 1.5,
            "shadow {measured} px, expected {width:.1}"
        );
        // Beyond the shadow only the edge columns on either side of each step drop out.
        assert!(
            invalid
                .iter()
                .all(|&u| u <= 300 || (399..=400).contains(&u)),
            "{invalid:?}"
        );
    }

    #[test]
    fn steep_surfaces_dark_surfaces_and_range_drop_out() {
        let spec = DepthSpec {
            disparity_noise_px: 0.0,
            ..realsense()
        };
        // A floor tilted away from the camera: z grows along v so that the surface makes a
        // given angle with the optical axis at the image centre.
        let tilted = |angle_deg: f64| {
            let t = angle_deg.to_radians().tan();
            image(move |_, v| {
                // Plane through (0, 0, 1) with normal (0, -sin, cos) rotated by angle: along the
                // ray at pixel v, z = 1 / (1 - t y/z).
                let y_over_z = (v as f64 - K.cy) / K.fy;
                (1.0 / (1.0 - t * y_over_z)) as f32
            })
        };
        let centre = 180 * K.width as usize + 320;
        let mut mild = tilted(60.0);
        apply(&spec, &mut mild, &K, 1);
        assert!(mild.depth_m[centre] > 0.0, "60 degrees is seen");
        let mut steep = tilted(85.0);
        apply(&spec, &mut steep, &K, 1);
        assert_eq!(steep.depth_m[centre], 0.0, "85 degrees is not");
        // Black pixels: about the configured fraction drops out; grey ones stay.
        let mut dark = image(|_, _| 1.0);
        dark.color_rgb.iter_mut().for_each(|c| *c = 10);
        apply(&spec, &mut dark, &K, 5);
        let dropped =
            dark.depth_m.iter().filter(|&&d| d == 0.0).count() as f64 / dark.depth_m.len() as f64;
        assert!((dropped - 0.5).abs() < 0.01, "{dropped}");
        // Beyond the working range.
        let mut far = image(|_, _| 7.0);
        apply(&spec, &mut far, &K, 1);
        assert!(far.depth_m.iter().all(|&d| d == 0.0));
        // Seeded.
        let mut again = image(|_, _| 1.0);
        again.color_rgb.iter_mut().for_each(|c| *c = 10);
        apply(&spec, &mut again, &K, 5);
        assert_eq!(again, dark);
    }
}
