//! Trainable CPU convolution (groups 1) as im2col + GEMM, with its own backward, and
//! train-mode BatchNorm as one fused op with the closed-form backward.
//!
//! candle's CPU backward of `conv2d` runs `conv_transpose2d` as a direct loop nest (~7x the
//! forward's time for a small CNN); here each image's gradient is two GEMMs and a col2im. Off the
//! CPU (or for other dtypes) [`conv2d`] is candle's own op, so CUDA keeps cuDNN.

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

/// conv2d(x (B, Ci, H, W), w (Co, Ci, K, K)), square kernel, `stride`, zero `padding`.
pub fn conv2d(
    x: &Tensor,
    w: &Tensor,
    stride: usize,
    padding: usize,
) -> candle_core::Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        return x
            .contiguous()?
            .apply_op2(&w.contiguous()?, Conv { stride, padding });
    }
    x.conv2d(w, padding, stride, 1, 1)
}

#[derive(Clone, Copy, Debug)]
struct Geometry {
    ci: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    padding: usize,
    oh: usize,
    ow: usize,
}

impl Geometry {
    fn new(
        x: &Shape,
        w: &Shape,
        stride: usize,
        padding: usize,
    ) -> candle_core::Result<(usize, usize, Geometry)> {
        let (b, ci, h, wd) = x.dims4()?;
        let (co, ci_w, kh, kw) = w.dims4()?;
        if ci_w != ci || kh != kw {
            candle_core::bail!("conv: input {x:?} and kernel {w:?} do not match");
        }
        if h + 2 * padding < kh || wd + 2 * padding < kw || stride == 0 {
            candle_core::bail!("conv: kernel {kh} larger than padded input {h}x{wd}");
        }
        let oh = (h + 2 * padding - kh) / stride + 1;
        let ow = (wd + 2 * padding - kw) / stride + 1;
        Ok((
            b,
            co,
            Geometry {
                ci,
                h,
                w: wd,
                k: kh,
                stride,
                padding,
                oh,
                ow,
            },
        ))
    }

    /// Rows of one image's column matrix (Ci K K).
    fn rows(&self) -> usize {
        self.ci * self.k * self.k
    }

    fn cols(&self) -> usize {
        self.oh * self.ow
    }

    /// The input pixel a (row, output position) reads, if inside the image.
    fn for_each_tap(&self, mut f: impl FnMut(usize, usize, std::ops::Range<usize>, usize)) {
        // For each (channel, ky, kx) row and output row oy: the span of output columns whose
        // input x lies inside the image, with the input offset of its first column.
        for c in 0..self.ci {
            for ky in 0..self.k {
                for kx in 0..self.k {
                    let row = (c * self.k + ky) * self.k + kx;
                    for oy in 0..self.oh {
                        let iy = (oy * self.stride + ky) as isize - self.padding as isize;
                        if iy < 0 || iy >= self.h as isize {
                            continue;
                        }
                        // ix = ox s + kx - p in [0, w)
                        let first = (self.padding.saturating_sub(kx)).div_ceil(self.stride);
                        let last_exclusive = if self.w + self.padding > kx {
                            ((self.w + self.padding - kx - 1) / self.stride + 1).min(self.ow)
                        } else {
                            0
                        };
                        if first >= last_exclusive {
                            continue;
                        }
                        let ix0 = first * self.stride + kx - self.padding;
                        f(
                            row,
                            oy,
                            first..last_exclusive,
                            (c * self.h + iy as usize) * self.w + ix0,
                        );
                    }
                }
            }
        }
    }

    /// One image (Ci, H, W) into its column matrix (Ci K K, Oh Ow), zeros at padding.
    fn im2col(&self, image: &[f32], col: &mut [f32]) {
        col.fill(0.0);
        let (cols, ow, s) = (self.cols(), self.ow, self.stride);
        self.for_each_tap(|row, oy, span, src| {
            let dst = &mut col[row * cols + oy * ow..row * cols + (oy + 1) * ow];
            for (j, ox) in span.enumerate() {
                dst[ox] = image[src + j * s];
            }
        });
    }

    /// The adjoint of [`Geometry::im2col`]: adds the column matrix into the image gradient.
    fn col2im(&self, col: &[f32], image: &mut [f32]) {
        let (cols, ow, s) = (self.cols(), self.ow, self.stride);
        self.for_each_tap(|row, oy, span, dst| {
            let src = &col[row * cols + oy * ow..row * cols + (oy + 1) * ow];
            for (j, ox) in span.enumerate() {
                image[dst + j * s] += src[ox];
            }
        });
    }
}

/// C (m x n, row-major, leading dimension n) = [C +] A B with A, B given by (row, column)
/// strides; one thread (images are the parallel dimension).
#[allow(clippy::too_many_arguments)]
pub(super) fn gemm_into(
    c: &mut [f32],
    accumulate: bool,
    (m, n, k): (usize, usize, usize),
    a: &[f32],
    (a_rs, a_cs): (usize, usize),
    b: &[f32],
    (b_rs, b_cs): (usize, usize),
) {
    assert!(c.len() >= m * n);
    assert!(m == 0 || k == 0 || a.len() > (m - 1) * a_rs + (k - 1) * a_cs);
    assert!(n == 0 || k == 0 || b.len() > (k - 1) * b_rs + (n - 1) * b_cs);
    // SAFETY: the asserts above bound every index gemm reads or writes; the slices do not
    // alias (c is borrowed mutably).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.as_ptr(),
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            if accumulate { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

struct Conv {
    stride: usize,
    padding: usize,
}

impl CustomOp2 for Conv {
    fn name(&self) -> &'static str {
        "conv2d-im2col"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = super::contiguous_f32(xs, xl, "conv", "input")?;
        let w = super::contiguous_f32(ws, wl, "conv", "kernel")?;
        let (b, co, g) = Geometry::new(xl.shape(), wl.shape(), self.stride, self.padding)?;
        let (rows, cols) = (g.rows(), g.cols());
        let mut out = vec![0.0f32; b * co * cols];
        let plane = g.ci * g.h * g.w;
        out.par_chunks_mut(co * cols)
            .zip(x.par_chunks(plane))
            .for_each_init(
                || vec![0.0f32; rows * cols],
                |col, (o, image)| {
                    g.im2col(image, col);
                    gemm_into(o, false, (co, cols, rows), w, (rows, 1), col, (cols, 1));
                },
            );
        Ok((CpuStorage::F32(out), Shape::from((b, co, g.oh, g.ow))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (b, co, g) = Geometry::new(x.shape(), w.shape(), self.stride, self.padding)?;
        let (rows, cols) = (g.rows(), g.cols());
        let plane = g.ci * g.h * g.w;
        let grad = grad.contiguous()?;
        let (xv, wv, gv) = (
            super::host_f32(x)?,
            super::host_f32(w)?,
            super::host_f32(&grad)?,
        );
        let mut dx = vec![0.0f32; b * plane];
        // Per image: dW += dY col^T, dcol = W^T dY, dX = col2im(dcol). Images go in fixed
        // groups whose partial dW are added in group order, so the sum does not depend on how
        // rayon schedules them (resumed runs reproduce their curves bit for bit).
        const GROUP: usize = 4;
        let partials: Vec<Vec<f32>> = dx
            .par_chunks_mut(plane * GROUP)
            .zip(xv.par_chunks(plane * GROUP))
            .zip(gv.par_chunks(co * cols * GROUP))
            .map(|((dxg, images), dys)| {
                let mut dw = vec![0.0f32; co * rows];
                let mut col = vec![0.0f32; rows * cols];
                for ((dxi, image), dy) in dxg
                    .chunks_mut(plane)
                    .zip(images.chunks(plane))
                    .zip(dys.chunks(co * cols))
                {
                    g.im2col(image, &mut col);
                    gemm_into(
                        &mut dw,
                        true,
                        (co, rows, cols),
                        dy,
                        (cols, 1),
                        &col,
                        (1, cols),
                    );
                    gemm_into(
                        &mut col,
                        false,
                        (rows, cols, co),
                        &wv,
                        (1, rows),
                        dy,
                        (cols, 1),
                    );
                    g.col2im(&col, dxi);
                }
                dw
            })
            .collect();
        let mut dw = vec![0.0f32; co * rows];
        for p in &partials {
            dw.iter_mut().zip(p).for_each(|(a, b)| *a += b);
        }
        let device = x.device();
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), device)?),
            Some(Tensor::from_vec(dw, w.shape(), device)?),
        ))
    }
}

/// Batch statistics of the last train-mode BatchNorm forward: per-channel mean and biased
/// variance, for the running-statistics update.
pub type BatchStats = Arc<Mutex<Option<(Vec<f32>, Vec<f32>)>>>;

/// Train-mode BatchNorm of x (B, C, H, W) with affine `gamma`, `beta` (C): normalised by the
/// batch's own per-channel mean and biased variance (PyTorch's training forward). The batch
/// statistics land in `stats`.
pub fn batch_norm_train(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
    stats: &BatchStats,
) -> candle_core::Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        return x.contiguous()?.apply_op3(
            gamma,
            beta,
            BatchNormTrain {
                eps,
                stats: stats.clone(),
            },
        );
    }
    let c = x.dim(1)?;
    let mean = x.mean_keepdim(0)?.mean_keepdim(2)?.mean_keepdim(3)?;
    let centred = x.broadcast_sub(&mean)?;
    let var = centred
        .sqr()?
        .mean_keepdim(0)?
        .mean_keepdim(2)?
        .mean_keepdim(3)?;
    *stats.lock().expect("stats lock") = Some((
        mean.flatten_all()?.to_vec1()?,
        var.flatten_all()?.to_vec1()?,
    ));
    centred
        .broadcast_div(&(var + eps)?.sqrt()?)?
        .broadcast_mul(&gamma.reshape((1, c, 1, 1))?)?
        .broadcast_add(&beta.reshape((1, c, 1, 1))?)
}

struct BatchNormTrain {
    eps: f64,
    stats: BatchStats,
}

/// Per channel: mean and biased variance over (B, H, W) of a contiguous (B, C, H, W) buffer.
fn channel_stats(x: &[f32], b: usize, c: usize, hw: usize) -> (Vec<f32>, Vec<f32>) {
    (0..c)
        .into_par_iter()
        .map(|ch| {
            let (mut s, mut s2) = (0.0f64, 0.0f64);
            for i in 0..b {
                let p = &x[(i * c + ch) * hw..(i * c + ch + 1) * hw];
                let (mut a, mut a2) = (0.0f32, 0.0f32);
                for &v in p {
                    a += v;
                    a2 += v * v;
                }
                s += f64::from(a);
                s2 += f64::from(a2);
            }
            let n = (b * hw) as f64;
            let mean = s / n;
            ((mean) as f32, ((s2 / n) - mean * mean).max(0.0) as f32)
        })
        .unzip()
}

impl CustomOp3 for BatchNormTrain {
    fn name(&self) -> &'static str {
        "batch-norm-train"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = super::contiguous_f32(xs, xl, "batch norm", "input")?;
        let gamma = super::contiguous_f32(gs, gl, "batch norm", "weight")?;
        let beta = super::contiguous_f32(bs, bl, "batch norm", "bias")?;
        let (b, c, h, w) = xl.shape().dims4()?;
        if gamma.len() != c || beta.len() != c {
            candle_core::bail!("batch norm: {c} channels, affine of {}", gamma.len());
        }
        let hw = h * w;
        let (mean, var) = channel_stats(x, b, c, hw);
        let mut out = vec![0.0f32; x.len()];
        out.par_chunks_mut(hw)
            .zip(x.par_chunks(hw))
            .enumerate()
            .for_each(|(plane, (o, p))| {
                let ch = plane % c;
                let scale = gamma[ch] / (var[ch] + self.eps as f32).sqrt();
                let shift = beta[ch] - mean[ch] * scale;
                for (o, &v) in o.iter_mut().zip(p) {
                    *o = v * scale + shift;
                }
            });
        *self.stats.lock().expect("stats lock") = Some((mean, var));
        Ok((CpuStorage::F32(out), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, c, h, w) = x.dims4()?;
        let hw = h * w;
        let grad = grad.contiguous()?;
        let (xv, gv) = (super::host_f32(x)?, super::host_f32(&grad)?);
        let gamma_v = gamma.to_vec1::<f32>()?;
        let (mean, var) = channel_stats(&xv, b, c, hw);
        let n = (b * hw) as f32;
        // x_hat = (x - mean) / sigma; dbeta = sum dy; dgamma = sum dy x_hat;
        // dx = gamma / sigma (dy - dbeta / n - x_hat dgamma / n).
        let sums: Vec<(f32, f32)> = (0..c)
            .into_par_iter()
            .map(|ch| {
                let inv = 1.0 / (var[ch] + self.eps as f32).sqrt();
                let (mut db, mut dg) = (0.0f64, 0.0f64);
                for i in 0..b {
                    let r = (i * c + ch) * hw..(i * c + ch + 1) * hw;
                    let (mut a, mut a2) = (0.0f32, 0.0f32);
                    for (&dy, &v) in gv[r.clone()].iter().zip(&xv[r]) {
                        a += dy;
                        a2 += dy * (v - mean[ch]) * inv;
                    }
                    db += f64::from(a);
                    dg += f64::from(a2);
                }
                (db as f32, dg as f32)
            })
            .collect();
        let mut dx = vec![0.0f32; xv.len()];
        dx.par_chunks_mut(hw)
            .zip(xv.par_chunks(hw).zip(gv.par_chunks(hw)))
            .enumerate()
            .for_each(|(plane, (d, (p, dy)))| {
                let ch = plane % c;
                let inv = 1.0 / (var[ch] + self.eps as f32).sqrt();
                let (db, dg) = sums[ch];
                let k = gamma_v[ch] * inv;
                for ((d, &v), &g) in d.iter_mut().zip(p).zip(dy) {
                    let x_hat = (v - mean[ch]) * inv;
                    *d = k * (g - db / n - x_hat * dg / n);
                }
            });
        let device = x.device();
        let (db, dg): (Vec<f32>, Vec<f32>) = sums.into_iter().unzip();
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), device)?),
            Some(Tensor::from_vec(dg, c, device)?),
            Some(Tensor::from_vec(db, c, device)?),
        ))
    }
}
