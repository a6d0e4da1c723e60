//! Motion features of a colour frame: block-wise Lucas-Kanade optical flow between the frame
//! and the one before it in its camera stream, at the stored resolution.
//!
//! The labeller's phases are defined by the effector's motion (still, up, down, horizontal),
//! and a phase's first frame often shows the hand only a pixel or less from where it was: a
//! pooled appearance feature at 224 x 224 cannot see that, a flow estimate at 640 x 360 can.
//!
//! Per scale (the stored frame, and the frame box-averaged over `COARSE_FACTOR` x
//! `COARSE_FACTOR` pixels for motions too large for one linearisation), the luma image is cut
//! into a `cols` x `rows` grid. Each cell gives three numbers:
//! - `u_px`, `v_px`: the least-squares solution of the brightness-constancy constraint
//!   `Ix u + Iy v + It = 0` over the cell's pixels (Lucas & Kanade 1981), with the spatial
//!   gradients averaged over both frames (second-order accurate for a translation) and a
//!   Tikhonov term `LAMBDA_PER_PIXEL` per pixel on the diagonal, so an untextured cell reads 0
//!   rather than noise; in stored-frame pixels per frame, x right and y down. The term shrinks
//!   the flow where the cell's gradient energy is small against it: a cell textured
//!   throughout reads its translation, a small moving object in a large static cell reads a
//!   fraction of its motion (the direction kept), a faint one almost none;
//! - `energy`: the cell's mean |It| (luma in 0..1), which also sees motion the linearisation
//!   cannot follow.
//!
//! A stream's first frame has no predecessor: its features are all zero (no motion seen).

/// Part of the feature cache's key: bump it when the features' definition changes.
pub const VERSION: &str = "lk-v1";

/// How much coarser the second scale is (box average over this many pixels each way).
pub const COARSE_FACTOR: usize = 4;

/// Tikhonov regularisation of each cell's 2 x 2 structure tensor, per pixel of the cell: a
/// gradient floor of 0.01 luma per pixel, squared.
pub const LAMBDA_PER_PIXEL: f64 = 1e-4;

/// Features per cell and scale: `u_px`, `v_px`, `energy`.
pub const PER_CELL: usize = 3;

/// Scales per view.
pub const SCALES: usize = 2;

/// Motion features of one view: `cols * rows * PER_CELL * SCALES`.
pub fn dim(cols: usize, rows: usize) -> usize {
    cols * rows * PER_CELL * SCALES
}

/// Rec. 601 luma in 0..1 of RGB bytes (H, W, 3).
pub fn luma(rgb: &[u8]) -> Vec<f32> {
    rgb.chunks_exact(3)
        .map(|p| {
            (0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2])) / 255.0
        })
        .collect()
}

/// `image` (width x height, row-major) averaged over `factor` x `factor` blocks (the partial
/// blocks at the right and bottom edges are dropped).
pub fn box_downsample(
    image: &[f32],
    width: usize,
    height: usize,
    factor: usize,
) -> (Vec<f32>, usize, usize) {
    let (w, h) = (width / factor, height / factor);
    let mut out = vec![0.0f32; w * h];
    let scale = 1.0 / (factor * factor) as f32;
    for y in 0..h {
        for x in 0..w {
            let mut sum = 0.0f32;
            for dy in 0..factor {
                let row = &image[(y * factor + dy) * width + x * factor..][..factor];
                sum += row.iter().sum::<f32>();
            }
            out[y * w + x] = sum * scale;
        }
    }
    (out, w, h)
}

/// Per cell of a `cols` x `rows` grid over two luma images of one size, row-major cells:
/// (`u_px`, `v_px`, `energy`) as the module describes, the flow in this image's pixels per
/// frame. Border pixels (no central difference) are left out of the sums.
pub fn block_flow(
    prev: &[f32],
    cur: &[f32],
    width: usize,
    height: usize,
    cols: usize,
    rows: usize,
) -> Vec<f32> {
    assert_eq!(prev.len(), width * height, "prev is width x height");
    assert_eq!(cur.len(), width * height, "cur is width x height");
    let mut out = Vec::with_capacity(cols * rows * PER_CELL);
    for r in 0..rows {
        let (y0, y1) = (
            (r * height / rows).max(1),
            ((r + 1) * height / rows).min(height - 1),
        );
        for c in 0..cols {
            let (x0, x1) = (
                (c * width / cols).max(1),
                ((c + 1) * width / cols).min(width - 1),
            );
            // Sums in f64: a cell holds up to ~10^5 pixels.
            let (mut sxx, mut sxy, mut syy, mut sxt, mut syt, mut sabs) =
                (0.0f64, 0.0, 0.0, 0.0, 0.0, 0.0);
            let mut n = 0usize;
            for y in y0..y1 {
                let row = y * width;
                for x in x0..x1 {
                    let i = row + x;
                    let ix = 0.25 * (cur[i + 1] - cur[i - 1] + prev[i + 1] - prev[i - 1]);
                    let iy = 0.25
                        * (cur[i + width] - cur[i - width] + prev[i + width] - prev[i - width]);
                    let it = cur[i] - prev[i];
                    let (ix, iy, it) = (f64::from(ix), f64::from(iy), f64::from(it));
                    sxx += ix * ix;
                    sxy += ix * iy;
                    syy += iy * iy;
                    sxt += ix * it;
                    syt += iy * it;
                    sabs += it.abs();
                    n += 1;
                }
            }
            if n == 0 {
                out.extend_from_slice(&[0.0; PER_CELL]);
                continue;
            }
            let lambda = LAMBDA_PER_PIXEL * n as f64;
            let (a, b, d) = (sxx + lambda, sxy, syy + lambda);
            let det = a * d - b * b;
            // [a b; b d] [u v]^T = -[sxt syt]^T; det > lambda^2 > 0.
            let u = (-d * sxt + b * syt) / det;
            let v = (b * sxt - a * syt) / det;
            out.extend_from_slice(&[u as f32, v as f32, (sabs / n as f64) as f32]);
        }
    }
    out
}

/// The motion features of one view (`dim(cols, rows)` values): the stored-resolution block
/// flow between `prev` and `cur` (RGB bytes, width x height), then the coarse scale's with its
/// flow scaled back to stored-frame pixels. `prev = None` (a stream's first frame): zeros.
pub fn motion_features(
    prev: Option<&[u8]>,
    cur: &[u8],
    width: usize,
    height: usize,
    cols: usize,
    rows: usize,
) -> Vec<f32> {
    let Some(prev) = prev else {
        return vec![0.0; dim(cols, rows)];
    };
    let (p, c) = (luma(prev), luma(cur));
    let mut out = block_flow(&p, &c, width, height, cols, rows);
    let (pc, w, h) = box_downsample(&p, width, height, COARSE_FACTOR);
    let (cc, _, _) = box_downsample(&c, width, height, COARSE_FACTOR);
    let coarse = block_flow(&pc, &cc, w, h, cols, rows);
    for cell in coarse.chunks_exact(PER_CELL) {
        let f = COARSE_FACTOR as f32;
        out.extend_from_slice(&[cell[0] * f, cell[1] * f, cell[2]]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth texture sampled at (x - dx, y - dy): the pattern moved by (dx, dy). Its
    /// gradients (about 0.05 luma per pixel) are well above the Tikhonov floor (0.01).
    fn texture(width: usize, height: usize, dx: f64, dy: f64) -> Vec<f32> {
        let mut out = Vec::with_capacity(width * height);
        for y in 0..height {
            for x in 0..width {
                let (x, y) = (x as f64 - dx, y as f64 - dy);
                let v = 0.5
                    + 0.2 * (x / 3.0).sin() * (y / 4.0).cos()
                    + 0.15 * ((x + 2.0 * y) / 5.0).sin()
                    + 0.1 * ((3.0 * x - y) / 7.0).cos();
                out.push(v as f32);
            }
        }
        out
    }

    #[test]
    fn block_flow_recovers_a_sub_pixel_translation() {
        let (w, h) = (160, 90);
        for &(dx, dy) in &[(0.3, -0.2), (-0.05, 0.1), (0.8, 0.6), (0.0, 0.0)] {
            let prev = texture(w, h, 0.0, 0.0);
            let cur = texture(w, h, dx, dy);
            let cells = block_flow(&prev, &cur, w, h, 4, 3);
            for cell in cells.chunks_exact(PER_CELL) {
                // The Tikhonov term shrinks the flow by well under 1 % on this texture; the
                // linearisation error grows with the square of the shift.
                let tol = 0.01 + 0.06 * (dx * dx + dy * dy);
                assert!(
                    (f64::from(cell[0]) - dx).abs() < tol,
                    "u {} for dx {dx}",
                    cell[0]
                );
                assert!(
                    (f64::from(cell[1]) - dy).abs() < tol,
                    "v {} for dy {dy}",
                    cell[1]
                );
                if dx == 0.0 && dy == 0.0 {
                    assert_eq!(cell[2], 0.0);
                } else {
                    assert!(cell[2] > 0.0);
                }
            }
        }
    }

    #[test]
    fn untextured_cells_read_no_flow_and_a_moving_patch_is_found_in_its_cell() {
        let (w, h) = (120, 60);
        let flat = vec![0.5f32; w * h];
        let cells = block_flow(&flat, &flat, w, h, 3, 2);
        assert!(cells.iter().all(|&v| v == 0.0));
        // A textured patch fading smoothly into the flat background (a raised-cosine window
        // on the texture, both moving with the patch), centred in the bottom-right cell and
        // moved up by 0.25 px.
        let patch = |dy: f64| {
            let t = texture(w, h, 0.0, dy);
            (0..w * h)
                .map(|i| {
                    let (x, y) = ((i % w) as f64 - 100.0, (i / w) as f64 - 45.0 - dy);
                    let r = (x * x + y * y).sqrt() / 12.0;
                    let window = if r < 1.0 {
                        0.5 + 0.5 * (std::f64::consts::PI * r).cos()
                    } else {
                        0.0
                    };
                    (0.5 + window * (f64::from(t[i]) - 0.5)) as f32
                })
                .collect::<Vec<f32>>()
        };
        let cells = block_flow(&patch(0.0), &patch(-0.25), w, h, 3, 2);
        let cell = |k: usize| &cells[k * PER_CELL..(k + 1) * PER_CELL];
        // The Tikhonov term is per pixel of the cell, and the patch is a small part of its
        // cell: the motion is found, shrunk (a full-cell texture is not; see above).
        assert!(cell(5)[1] < -0.15 && cell(5)[1] > -0.25, "v {}", cell(5)[1]);
        // Shrunk more along the texture's weaker gradient direction, so a little of the
        // motion leaks across.
        assert!(
            cell(5)[0].abs() < cell(5)[1].abs() / 3.0,
            "u {}",
            cell(5)[0]
        );
        for k in 0..5 {
            assert!(cell(k).iter().all(|&v| v == 0.0), "cell {k}: {:?}", cell(k));
        }
        // Below the gradient floor the flow is shrunk towards zero, not amplified: the same
        // patch at a twentieth of the contrast reads a small fraction of the motion.
        let faint =
            |dy: f64| -> Vec<f32> { patch(dy).iter().map(|&v| 0.5 + (v - 0.5) / 20.0).collect() };
        let cells = block_flow(&faint(0.0), &faint(-0.25), w, h, 3, 2);
        let v = cells[5 * PER_CELL + 1];
        assert!(v < 0.0 && v > -0.02, "faint v {v}");
    }

    #[test]
    fn motion_features_lay_out_both_scales_and_zero_without_a_previous_frame() {
        let (w, h) = (128, 64);
        // A texture of long wavelengths, so the 4x coarser image still resolves it.
        let coarse_texture = |dx: f64| -> Vec<u8> {
            let mut out = Vec::with_capacity(w * h * 3);
            for y in 0..h {
                for x in 0..w {
                    let (x, y) = (x as f64 - dx, y as f64);
                    let v = 0.5
                        + 0.25 * (x / 10.0).sin() * (y / 12.0).cos()
                        + 0.15 * ((x + 2.0 * y) / 15.0).sin();
                    out.extend([(v * 255.0).round() as u8; 3]);
                }
            }
            out
        };
        assert_eq!(
            motion_features(None, &coarse_texture(0.0), w, h, 2, 1),
            vec![0.0; dim(2, 1)]
        );
        let f = motion_features(Some(&coarse_texture(0.0)), &coarse_texture(2.0), w, h, 2, 1);
        assert_eq!(f.len(), 12);
        // The coarse scale sees the 2-pixel shift as half a pixel and reports it back in
        // stored pixels; the stored scale, linearised over 2 pixels, underestimates it.
        for cell in f[6..].chunks_exact(3) {
            assert!((cell[0] - 2.0).abs() < 0.2, "coarse u {}", cell[0]);
            assert!(cell[1].abs() < 0.2, "coarse v {}", cell[1]);
            assert!(cell[2] > 0.0);
        }
        for cell in f[..6].chunks_exact(3) {
            assert!(cell[0] > 0.5 && cell[0] < 2.2, "stored-scale u {}", cell[0]);
        }
        let (down, dw, dh) = box_downsample(&[1.0, 3.0, 5.0, 7.0, 2.0, 4.0, 6.0, 8.0], 4, 2, 2);
        assert_eq!((down, dw, dh), (vec![2.5, 6.5], 2, 1));
    }
}
