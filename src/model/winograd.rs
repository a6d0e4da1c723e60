//! Frozen 3x3 stride-1 convolutions (padding 1) by Winograd's minimal filtering F(4x4, 3x3)
//! (Lavin and Gray, "Fast Algorithms for Convolutional Neural Networks", 2016; interpolation
//! points 0, +-1, +-2 and infinity), for the eval forward of the pretrained backbones on the
//! CPU. Each 4x4 output tile costs 36 multiply-adds per (input, output) channel pair instead
//! of 144, 4x fewer in the GEMMs that dominate ResNet-18 (83 % of its multiply-adds are 3x3
//! stride-1 convolutions).
//!
//! Per group of images: every 6x6 input tile d (tiles overlap by 2) becomes V = B^T d B; the
//! 36 entries of V form 36 matrices (Ci, tiles); each is multiplied by the matching entry of
//! the transformed filters U = G g G^T, (Co, Ci), in one GEMM; each output tile is
//! Y = A^T M A, plus the bias, and optionally a residual and a ReLU (the epilogue that would
//! otherwise be three more passes over the activations).
//!
//! The transforms are exact in real arithmetic, so the result differs from a direct
//! convolution by f32 rounding only (amplified by the transforms' coefficients up to 8 and
//! 1/24: a few 1e-6 relative); the test compares against candle's convolution.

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

/// Output tile side.
const OUT: usize = 4;
/// Input tile side (OUT + 2).
const IN: usize = 6;
/// Entries of a transformed tile: one GEMM each.
const ENTRIES: usize = IN * IN;

/// The filters transformed once (36 matrices (Co, Ci), entry-major) and the bias (Co).
#[derive(Clone, Debug)]
pub struct WinogradFilter {
    u: Arc<[f32]>,
    bias: Arc<[f32]>,
    co: usize,
    ci: usize,
}

/// G x of a 3-vector: the filter transform along one axis.
fn g3(x: [f32; 3]) -> [f32; IN] {
    let [a, b, c] = x;
    [
        a / 4.0,
        -(a + b + c) / 6.0,
        -(a - b + c) / 6.0,
        a / 24.0 + b / 12.0 + c / 6.0,
        a / 24.0 - b / 12.0 + c / 6.0,
        c,
    ]
}

impl WinogradFilter {
    /// From folded weights (Co, Ci, 3, 3), row-major, and a bias (Co).
    pub fn new(weight: &[f32], bias: &[f32], co: usize, ci: usize) -> WinogradFilter {
        assert_eq!(weight.len(), co * ci * 9, "weight is (Co, Ci, 3, 3)");
        assert_eq!(bias.len(), co, "bias is (Co)");
        let mut u = vec![0.0f32; ENTRIES * co * ci];
        for o in 0..co {
            for i in 0..ci {
                let g = &weight[(o * ci + i) * 9..(o * ci + i + 1) * 9];
                // G g: (6, 3), a column of g at a time; then (G g) G^T: (6, 6), a row at a time.
                let mut gg = [[0.0f32; 3]; IN];
                for c in 0..3 {
                    for (r, v) in g3([g[c], g[3 + c], g[6 + c]]).into_iter().enumerate() {
                        gg[r][c] = v;
                    }
                }
                for (r, row) in gg.iter().enumerate() {
                    for (c, v) in g3(*row).into_iter().enumerate() {
                        u[((r * IN + c) * co + o) * ci + i] = v;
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

/// B^T d along one axis for a run of tiles at once (lane j of every slice is tile j): six
/// input rows to six output rows.
#[inline(always)]
fn input_rows(d: [&[f32]; IN], o: [&mut [f32]; IN]) {
    let [d0, d1, d2, d3, d4, d5] = d;
    let [o0, o1, o2, o3, o4, o5] = o;
    let n = o0.len();
    for j in 0..n {
        let (a0, a1, a2, a3, a4, a5) = (d0[j], d1[j], d2[j], d3[j], d4[j], d5[j]);
        o0[j] = 4.0 * a0 - 5.0 * a2 + a4;
        o1[j] = a3 + a4 - 4.0 * (a1 + a2);
        o2[j] = 4.0 * (a1 - a2) - a3 + a4;
        o3[j] = 2.0 * (a3 - a1) - a2 + a4;
        o4[j] = 2.0 * (a1 - a3) - a2 + a4;
        o5[j] = 4.0 * a1 - 5.0 * a3 + a5;
    }
}

/// A^T m along one axis for a run of tiles at once: six rows to four, plus `add`.
#[inline(always)]
fn output_rows(m: [&[f32]; IN], o: [&mut [f32]; OUT], add: f32) {
    let [m0, m1, m2, m3, m4, m5] = m;
    let [o0, o1, o2, o3] = o;
    let n = o0.len();
    for j in 0..n {
        let (p12, d12) = (m1[j] + m2[j], m1[j] - m2[j]);
        let (p34, d34) = (m3[j] + m4[j], m3[j] - m4[j]);
        o0[j] = m0[j] + p12 + p34 + add;
        o1[j] = d12 + 2.0 * d34 + add;
        o2[j] = p12 + 4.0 * p34 + add;
        o3[j] = d12 + 8.0 * d34 + m5[j] + add;
    }
}

/// Six disjoint rows `stride` apart in `v`, the first at `at`, each `len` long.
fn rows_mut<const K: usize>(
    v: &mut [f32],
    at: usize,
    stride: usize,
    len: usize,
) -> [&mut [f32]; K] {
    let mut rest = &mut v[at..];
    std::array::from_fn(|r| {
        let taken = std::mem::take(&mut rest);
        let (row, tail) = taken.split_at_mut(if r + 1 < K { stride } else { len });
        rest = tail;
        &mut row[..len]
    })
}

/// V = B^T d B of every 6x6 tile of `image` (Ci, H, W) into `v` (36, Ci, n) at columns
/// `first..first + tiles`. Separable: first along each row (tiles in a row are contiguous
/// lanes), then down the columns.
#[inline(always)]
fn input_transform(image: &[f32], ci: usize, t: Tiles, v: &mut [f32], n: usize, first: usize) {
    let (tw, th) = (t.tw, t.th);
    // Padded rows y = -1 ..= 4 th (index y + 1); per row the six row-transform outputs.
    let rows = OUT * th + 2;
    let mut horizontal = vec![0.0f32; IN * rows * tw];
    // The row padded by one zero on the left, p[i] = x[i - 1], split by phase:
    // phase[r][j] = p[4 j + r]. Tile j's d0..d5 are phase 0..3 at j, then phase 0, 1 at j + 1.
    let lanes = tw + 1;
    let mut phase = vec![0.0f32; OUT * lanes];
    for c in 0..ci {
        let plane = &image[c * t.h * t.w..(c + 1) * t.h * t.w];
        for yy in 0..rows {
            let outputs = rows_mut::<IN>(&mut horizontal, yy * tw, rows * tw, tw);
            if yy == 0 || yy > t.h {
                for o in outputs {
                    o.fill(0.0);
                }
                continue;
            }
            phase.fill(0.0);
            for (i, &value) in plane[(yy - 1) * t.w..yy * t.w].iter().enumerate() {
                let p = i + 1;
                phase[(p % OUT) * lanes + p / OUT] = value;
            }
            let ph = |r: usize, shift: usize| &phase[r * lanes + shift..r * lanes + shift + tw];
            input_rows(
                [ph(0, 0), ph(1, 0), ph(2, 0), ph(3, 0), ph(0, 1), ph(1, 1)],
                outputs,
            );
        }
        for ty in 0..th {
            for k in 0..IN {
                let row = |r: usize| {
                    let yy = OUT * ty + r;
                    &horizontal[(k * rows + yy) * tw..(k * rows + yy + 1) * tw]
                };
                // Entries r * 6 + k, r = 0..6, are 6 Ci n apart in `v`.
                let at = (k * ci + c) * n + first + ty * tw;
                input_rows(
                    [row(0), row(1), row(2), row(3), row(4), row(5)],
                    rows_mut::<IN>(v, at, IN * ci * n, tw),
                );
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
    // vertical[c][r]: column c of the tiles' A^T M, output row r.
    let mut vertical = vec![0.0f32; IN * OUT * tw];
    let mut columns = vec![0.0f32; OUT * tw];
    for o in 0..co {
        let b = bias[o];
        for ty in 0..t.th {
            let at = first + ty * tw;
            for c in 0..IN {
                let entry = |r: usize| &m[((r * IN + c) * co + o) * n + at..][..tw];
                output_rows(
                    [entry(0), entry(1), entry(2), entry(3), entry(4), entry(5)],
                    rows_mut::<OUT>(&mut vertical, c * OUT * tw, tw, tw),
                    0.0,
                );
            }
            for r in 0..OUT {
                let y = OUT * ty + r;
                if y >= t.h {
                    break;
                }
                let s = |c: usize| &vertical[(c * OUT + r) * tw..(c * OUT + r + 1) * tw];
                output_rows(
                    [s(0), s(1), s(2), s(3), s(4), s(5)],
                    rows_mut::<OUT>(&mut columns, 0, tw, tw),
                    b,
                );
                let row = o * plane + y * t.w;
                let line = &mut out[row..row + t.w];
                for (x, value) in line.iter_mut().enumerate() {
                    let mut y = columns[(x % OUT) * tw + x / OUT];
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
            th: h.div_ceil(OUT),
            tw: w.div_ceil(OUT),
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
                    // Both are overwritten whole before they are read (every tile's 36 entries;
                    // the GEMMs do not accumulate), so stale contents from an earlier call are fine.
                    v.resize(v.len().max(ENTRIES * ci * n), 0.0);
                    m.resize(m.len().max(ENTRIES * co * n), 0.0);
                    let (v, m) = (&mut v[..ENTRIES * ci * n], &mut m[..ENTRIES * co * n]);
                    for i in 0..images {
                        let image =
                            &x[(first_image + i) * image_in..(first_image + i + 1) * image_in];
                        input_transform_simd(image, ci, t, v, n, i * p);
                    }
                    for k in 0..ENTRIES {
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
