//! Frozen 3x3 stride-1 convolutions (padding 1) by Winograd's minimal filtering F(2x2, 3x3)
//! (Lavin and Gray, "Fast Algorithms for Convolutional Neural Networks", 2016), for the eval
//! forward of the pretrained backbones on the CPU. Each 2x2 output tile costs 16
//! multiply-adds per (input, output) channel pair instead of 36, which is 2.25x fewer in the
//! GEMMs that dominate ResNet-18 (83 % of its multiply-adds are 3x3 stride-1 convolutions).
//!
//! Per group of images: every 4x4 input tile d (tiles overlap by 2) becomes V = B^T d B; the
//! 16 entries of V form 16 matrices (Ci, tiles); each is multiplied by the matching entry of
//! the transformed filters U = G g G^T, (Co, Ci), in one GEMM; each output tile is
//! Y = A^T M A, plus the bias, and optionally a residual and a ReLU (the epilogue that would
//! otherwise be three more passes over the activations).
//!
//! The transforms are exact in real arithmetic (F(2x2, 3x3) uses only 0, +-1 and 1/2), so the
//! result differs from a direct convolution by f32 rounding only; the test compares against
//! candle's convolution.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Shape, Tensor};
use rayon::prelude::*;

thread_local! {
    /// Each worker thread's transformed inputs and GEMM outputs, kept between calls (a fresh
    /// allocation per call costs page faults on every layer).
    static SCRATCH: std::cell::RefCell<(Vec<f32>, Vec<f32>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

/// Tiles one GEMM should see at least (the deep layers' small images are grouped).
const MIN_TILES_PER_GEMM: usize = 256;

/// The filters transformed once (16 matrices (Co, Ci), entry-major) and the bias (Co).
#[derive(Clone, Debug)]
pub struct WinogradFilter {
    u: Arc<[f32]>,
    bias: Arc<[f32]>,
    co: usize,
    ci: usize,
}

impl WinogradFilter {
    /// From folded weights (Co, Ci, 3, 3), row-major, and a bias (Co).
    pub fn new(weight: &[f32], bias: &[f32], co: usize, ci: usize) -> WinogradFilter {
        assert_eq!(weight.len(), co * ci * 9, "weight is (Co, Ci, 3, 3)");
        assert_eq!(bias.len(), co, "bias is (Co)");
        let mut u = vec![0.0f32; 16 * co * ci];
        for o in 0..co {
            for i in 0..ci {
                let g = &weight[(o * ci + i) * 9..(o * ci + i + 1) * 9];
                // G g: (4, 3); then (G g) G^T: (4, 4).
                let mut gg = [[0.0f32; 3]; 4];
                for c in 0..3 {
                    let (g0, g1, g2) = (g[c], g[3 + c], g[6 + c]);
                    gg[0][c] = g0;
                    gg[1][c] = 0.5 * (g0 + g1 + g2);
                    gg[2][c] = 0.5 * (g0 - g1 + g2);
                    gg[3][c] = g2;
                }
                for (r, row) in gg.iter().enumerate() {
                    let t = [
                        row[0],
                        0.5 * (row[0] + row[1] + row[2]),
                        0.5 * (row[0] - row[1] + row[2]),
                        row[2],
                    ];
                    for (c, v) in t.into_iter().enumerate() {
                        u[((r * 4 + c) * co + o) * ci + i] = v;
                    }
                }
            }
        }
        WinogradFilter {
            u: u.into(),
            bias: bias.into(),
            co,
            ci,
        }
    }

    /// conv3x3(x, stride 1, padding 1) + bias [+ residual] [then ReLU], x (B, Ci, H, W) on
    /// the CPU in f32.
    pub fn forward(
        &self,
        x: &Tensor,
        residual: Option<&Tensor>,
        relu: bool,
    ) -> candle_core::Result<Tensor> {
        let x = x.contiguous()?;
        match residual {
            None => x.apply_op1(Winograd {
                filter: self.clone(),
                relu,
            }),
            Some(r) => x.apply_op2(
                &r.contiguous()?,
                Winograd {
                    filter: self.clone(),
                    relu,
                },
            ),
        }
    }
}

struct Winograd {
    filter: WinogradFilter,
    relu: bool,
}

/// Where one image's tiles sit in a group's tile matrices.
#[derive(Clone, Copy)]
struct Tiles {
    h: usize,
    w: usize,
    th: usize,
    tw: usize,
}

impl Tiles {
    fn per_image(&self) -> usize {
        self.th * self.tw
    }
}

/// V = B^T d B of every 4x4 tile of `image` (Ci, H, W) into `v` (16, Ci, n) at columns
/// `first..first + tiles`. Separable: first along each row (tiles in a row are contiguous
/// lanes), then down the columns.
#[inline(always)]
fn input_transform(image: &[f32], ci: usize, t: Tiles, v: &mut [f32], n: usize, first: usize) {
    let (tw, th) = (t.tw, t.th);
    // Padded rows y = -1 ..= 2 th (index y + 1); per row the four row-transform outputs.
    let rows = 2 * th + 2;
    let mut horizontal = vec![0.0f32; 4 * rows * tw];
    let (mut even, mut odd) = (vec![0.0f32; tw + 1], vec![0.0f32; tw + 1]);
    for c in 0..ci {
        let plane = &image[c * t.h * t.w..(c + 1) * t.h * t.w];
        for yy in 0..rows {
            let span = |k: usize| (k * rows + yy) * tw..(k * rows + yy + 1) * tw;
            if yy == 0 || yy > t.h {
                for k in 0..4 {
                    horizontal[span(k)].fill(0.0);
                }
                continue;
            }
            // The row padded by one zero on the left: p[i] = x[i - 1]; even[j] = p[2j],
            // odd[j] = p[2j + 1].
            let line = &plane[(yy - 1) * t.w..yy * t.w];
            even.fill(0.0);
            odd.fill(0.0);
            for (i, &value) in line.iter().enumerate() {
                let p = i + 1;
                if p % 2 == 0 {
                    even[p / 2] = value;
                } else {
                    odd[p / 2] = value;
                }
            }
            // d0..d3 of tile column j are even[j], odd[j], even[j + 1], odd[j + 1].
            let (e0, e1, o0, o1) = (&even[..tw], &even[1..], &odd[..tw], &odd[1..]);
            let (h0, rest) = horizontal[span(0).start..span(3).end].split_at_mut(rows * tw);
            let (h1, rest) = rest.split_at_mut(rows * tw);
            let (h2, h3) = rest.split_at_mut(rows * tw);
            let (h0, h1, h2, h3) = (&mut h0[..tw], &mut h1[..tw], &mut h2[..tw], &mut h3[..tw]);
            for j in 0..tw {
                h0[j] = e0[j] - e1[j];
                h1[j] = o0[j] + e1[j];
                h2[j] = e1[j] - o0[j];
                h3[j] = o0[j] - o1[j];
            }
        }
        for ty in 0..th {
            let at = first + ty * tw;
            for k in 0..4 {
                let row = |r: usize| {
                    let yy = 2 * ty + r;
                    &horizontal[(k * rows + yy) * tw..(k * rows + yy + 1) * tw]
                };
                let (r0, r1, r2, r3) = (row(0), row(1), row(2), row(3));
                let at = |r: usize| ((r * 4 + k) * ci + c) * n + at;
                let (a0, a1, a2, a3) = (at(0), at(1), at(2), at(3));
                // Rows of V are `n` apart in `v`; split so the four are separate borrows.
                let (lo, hi) = v.split_at_mut(a2);
                let (lo0, lo1) = lo.split_at_mut(a1);
                let (hi0, hi1) = hi.split_at_mut(a3 - a2);
                let (v0, v1, v2, v3) = (
                    &mut lo0[a0..a0 + tw],
                    &mut lo1[..tw],
                    &mut hi0[..tw],
                    &mut hi1[..tw],
                );
                for j in 0..tw {
                    v0[j] = r0[j] - r2[j];
                    v1[j] = r1[j] + r2[j];
                    v2[j] = r2[j] - r1[j];
                    v3[j] = r1[j] - r3[j];
                }
            }
        }
    }
}

widest_simd!(input_transform_simd => input_transform(
    image: &[f32], ci: usize, t: Tiles, v: &mut [f32], n: usize, first: usize
));

/// Y = A^T M A of every tile of one image, plus bias, residual and ReLU, into `out` (Co, H, W).
/// Down the columns first (tiles in a row are contiguous lanes), then along the rows.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn output_transform(
    m: &[f32],
    co: usize,
    n: usize,
    first: usize,
    t: Tiles,
    bias: &[f32],
    residual: Option<&[f32]>,
    relu: bool,
    out: &mut [f32],
) {
    let (tw, plane) = (t.tw, t.h * t.w);
    let mut vertical = vec![0.0f32; 8 * tw];
    let (mut left, mut right) = (vec![0.0f32; tw], vec![0.0f32; tw]);
    for o in 0..co {
        let b = bias[o];
        for ty in 0..t.th {
            let at = first + ty * tw;
            let entry = |k: usize| &m[(k * co + o) * n + at..][..tw];
            for c in 0..4 {
                let (m0, m1, m2, m3) = (entry(c), entry(4 + c), entry(8 + c), entry(12 + c));
                let (top, bottom) = vertical[c * 2 * tw..(c + 1) * 2 * tw].split_at_mut(tw);
                for j in 0..tw {
                    top[j] = m0[j] + m1[j] + m2[j];
                    bottom[j] = m1[j] - m2[j] - m3[j];
                }
            }
            for r in 0..2 {
                let y = 2 * ty + r;
                if y >= t.h {
                    continue;
                }
                let s = |c: usize| &vertical[(c * 2 + r) * tw..(c * 2 + r + 1) * tw];
                let (s0, s1, s2, s3) = (s(0), s(1), s(2), s(3));
                for j in 0..tw {
                    left[j] = s0[j] + s1[j] + s2[j] + b;
                    right[j] = s1[j] - s2[j] - s3[j] + b;
                }
                let row = o * plane + y * t.w;
                let line = &mut out[row..row + t.w];
                for (x, value) in line.iter_mut().enumerate() {
                    let mut y = if x % 2 == 0 {
                        left[x / 2]
                    } else {
                        right[x / 2]
                    };
                    if let Some(r) = residual {
                        y += r[row + x];
                    }
                    *value = if relu { y.max(0.0) } else { y };
                }
            }
        }
    }
}

widest_simd!(output_transform_simd => output_transform(
    m: &[f32], co: usize, n: usize, first: usize, t: Tiles, bias: &[f32],
    residual: Option<&[f32]>, relu: bool, out: &mut [f32]
));

impl Winograd {
    fn run(
        &self,
        x: &[f32],
        shape: &Shape,
        residual: Option<&[f32]>,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (b, ci, h, w) = shape.dims4()?;
        let f = &self.filter;
        if ci != f.ci {
            candle_core::bail!(
                "winograd conv: input has {ci} channels, the filter {}",
                f.ci
            );
        }
        let co = f.co;
        let t = Tiles {
            h,
            w,
            th: h.div_ceil(2),
            tw: w.div_ceil(2),
        };
        let p = t.per_image();
        // Images per group: enough tiles per GEMM, and at least as many groups as threads.
        let threads = rayon::current_num_threads().max(1);
        let wanted = MIN_TILES_PER_GEMM.div_ceil(p).max(1);
        let mut groups = b.div_ceil(wanted).max(threads.min(b));
        groups = groups.div_ceil(threads) * threads;
        let per_group = b.div_ceil(groups.min(b)).max(1);
        let image_in = ci * h * w;
        let image_out = co * h * w;
        let mut out = vec![0.0f32; b * image_out];
        out.par_chunks_mut(per_group * image_out)
            .enumerate()
            .for_each(|(g, out)| {
                let images = out.len() / image_out;
                let first_image = g * per_group;
                let n = images * p;
                SCRATCH.with_borrow_mut(|(v, m)| {
                    // Both are overwritten whole before they are read (every tile's 16 entries;
                    // the GEMMs do not accumulate), so stale contents from an earlier call are fine.
                    v.resize(v.len().max(16 * ci * n), 0.0);
                    m.resize(m.len().max(16 * co * n), 0.0);
                    let (v, m) = (&mut v[..16 * ci * n], &mut m[..16 * co * n]);
                    for i in 0..images {
                        let image =
                            &x[(first_image + i) * image_in..(first_image + i + 1) * image_in];
                        input_transform_simd(image, ci, t, v, n, i * p);
                    }
                    for k in 0..16 {
                        super::im2col::gemm_into(
                            &mut m[k * co * n..(k + 1) * co * n],
                            false,
                            (co, n, ci),
                            &f.u[k * co * ci..(k + 1) * co * ci],
                            (ci, 1),
                            &v[k * ci * n..(k + 1) * ci * n],
                            (n, 1),
                        );
                    }
                    for i in 0..images {
                        let r = residual.map(|r| {
                            &r[(first_image + i) * image_out..(first_image + i + 1) * image_out]
                        });
                        output_transform_simd(
                            m,
                            co,
                            n,
                            i * p,
                            t,
                            &f.bias,
                            r,
                            self.relu,
                            &mut out[i * image_out..(i + 1) * image_out],
                        );
                    }
                });
            });
        Ok((CpuStorage::F32(out), Shape::from((b, co, h, w))))
    }
}

impl CustomOp1 for Winograd {
    fn name(&self) -> &'static str {
        "conv3x3-winograd"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = super::contiguous_f32(s, l, "winograd conv", "input")?;
        self.run(x, l.shape(), None)
    }
}

impl CustomOp2 for Winograd {
    fn name(&self) -> &'static str {
        "conv3x3-winograd-residual"
    }

    fn cpu_fwd(
        &self,
        s: &CpuStorage,
        l: &Layout,
        rs: &CpuStorage,
        rl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = super::contiguous_f32(s, l, "winograd conv", "input")?;
        let r = super::contiguous_f32(rs, rl, "winograd conv", "residual")?;
        let (b, _, h, w) = l.shape().dims4()?;
        if rl.shape().dims() != [b, self.filter.co, h, w] {
            candle_core::bail!(
                "winograd conv: residual {:?} is not the output's shape",
                rl.shape()
            );
        }
        self.run(x, l.shape(), Some(r))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::WinogradFilter;

    fn random(shape: &[usize], rng: &mut ChaCha8Rng) -> Tensor {
        let n = shape.iter().product();
        let values: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        Tensor::from_vec(values, shape, &Device::Cpu).unwrap()
    }

    /// Against candle's direct convolution, on odd and even sizes (partial edge tiles), one
    /// image and groups of several, with and without the residual and the ReLU.
    #[test]
    fn matches_the_direct_convolution() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for (b, ci, co, h, w) in [(1, 3, 5, 7, 9), (5, 8, 6, 4, 4), (3, 16, 12, 11, 6)] {
            let x = random(&[b, ci, h, w], &mut rng);
            let weight = random(&[co, ci, 3, 3], &mut rng);
            let bias = random(&[co], &mut rng);
            let residual = random(&[b, co, h, w], &mut rng);
            let filter = WinogradFilter::new(
                &weight.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                &bias.to_vec1::<f32>().unwrap(),
                co,
                ci,
            );
            let direct = x
                .conv2d(&weight, 1, 1, 1, 1)
                .unwrap()
                .broadcast_add(&bias.reshape((1, co, 1, 1)).unwrap())
                .unwrap();
            for (with_residual, relu) in
                [(false, false), (true, false), (false, true), (true, true)]
            {
                let mut expected = direct.clone();
                if with_residual {
                    expected = (expected + &residual).unwrap();
                }
                if relu {
                    expected = expected.relu().unwrap();
                }
                let got = filter
                    .forward(&x, with_residual.then_some(&residual), relu)
                    .unwrap();
                assert_eq!(got.dims(), expected.dims());
                let worst = crate::model::max_abs_diff(&got, &expected);
                assert!(
                    worst < 1e-4 * (ci as f32 * 9.0).sqrt(),
                    "{b}x{ci}x{h}x{w} -> {co}, residual {with_residual}, relu {relu}: {worst}"
                );
                if relu {
                    let min = got.flatten_all().unwrap().min(0).unwrap();
                    assert!(min.to_scalar::<f32>().unwrap() >= 0.0);
                }
            }
        }
    }
}
