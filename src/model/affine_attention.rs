//! The fused kernel of the Perceiver's fast path: softmax attention whose logits are linear in
//! the raw tokens, with its own backward.
//!
//! For one query column g (C values) and tokens x_n (C channels each) of one sample:
//! s_n = g . x_n, p = softmax_n(s) over valid tokens, y = sum_n p_n x_n. With dy = dL/dy,
//! dL/dg = sum_n p_n (dy . x_n) x_n - (dy . y) y. The backward recomputes p instead of storing
//! it (an N x Q matrix per sample), which costs one extra pass of the cheap part. Tokens are data
//! and get no gradient.
//!
//! Shapes: tokens (B, N, C), queries G (C, Q), mask (B, N) with 1 for a real token and 0 for
//! padding; output (B, Q, C). A sample without a valid token gives y = 0.

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

/// The op (stateless; shapes come from the inputs).
pub struct AffineAttention;

fn contiguous<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
    what: &str,
) -> candle_core::Result<&'a [f32]> {
    let data = storage.as_slice::<f32>()?;
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("affine attention: {what} must be contiguous"),
    }
}

/// C = A B with explicit strides (row stride, column stride) for A (m x k) and B (k x n);
/// C (m x n) row-major, overwritten.
#[allow(clippy::too_many_arguments)]
fn matmul(
    m: usize,
    n: usize,
    k: usize,
    out: &mut [f32],
    a: &[f32],
    a_rs: isize,
    a_cs: isize,
    b: &[f32],
    b_rs: isize,
    b_cs: isize,
) {
    assert_eq!(out.len(), m * n);
    let max_a = (m as isize - 1) * a_rs + (k as isize - 1) * a_cs;
    let max_b = (k as isize - 1) * b_rs + (n as isize - 1) * b_cs;
    assert!(
        m == 0 || n == 0 || k == 0 || ((max_a as usize) < a.len() && (max_b as usize) < b.len())
    );
    // SAFETY: the asserts above keep every index the strides reach inside the slices; `out`
    // is exclusively borrowed and holds m * n values in row-major order.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            a_cs,
            a_rs,
            b.as_ptr(),
            b_cs,
            b_rs,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Softmax weights (N x Q, row-major) of one sample, normalised per column over valid tokens;
/// returns false when no token is valid.
fn weights(
    x: &[f32],
    g: &[f32],
    mask: &[f32],
    n: usize,
    c: usize,
    q: usize,
    p: &mut [f32],
) -> bool {
    matmul(n, q, c, p, x, c as isize, 1, g, q as isize, 1);
    let mut max = vec![f32::NEG_INFINITY; q];
    let mut any = false;
    for (row, &valid) in p.chunks_exact(q).zip(mask) {
        if valid > 0.0 {
            any = true;
            for (m, &s) in max.iter_mut().zip(row) {
                *m = m.max(s);
            }
        }
    }
    if !any {
        return false;
    }
    let mut sum = vec![0.0f32; q];
    for (row, &valid) in p.chunks_exact_mut(q).zip(mask) {
        if valid > 0.0 {
            for ((s, &m), total) in row.iter_mut().zip(&max).zip(sum.iter_mut()) {
                *s = fast_exp(*s - m);
                *total += *s;
            }
        } else {
            row.fill(0.0);
        }
    }
    let inv: Vec<f32> = sum.iter().map(|s| 1.0 / s).collect();
    for row in p.chunks_exact_mut(q) {
        for (s, &i) in row.iter_mut().zip(&inv) {
            *s *= i;
        }
    }
    true
}

/// e^x for x <= 0 (softmax after subtracting the maximum), to ~2 ulp, written so the compiler
/// vectorises the loops that call it (std's `exp` is a libm call per element).
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    // e^x = 2^k e^r, k = round(x / ln 2), |r| <= ln2 / 2; degree-6 polynomial for e^r.
    // Rounding by adding and subtracting 1.5 * 2^23 (no SSE4.1 `roundps` on baseline x86-64);
    // ln 2 split in two (Cody-Waite) so k ln 2 is exact enough.
    const ROUND: f32 = 12_582_912.0;
    let x = x.max(-87.0);
    let k = (x * std::f32::consts::LOG2_E + ROUND) - ROUND;
    let r = x - k * 0.693_145_75;
    let r = r - k * 1.428_606_8e-6;
    let p = 1.0 / 720.0;
    let p = p * r + 1.0 / 120.0;
    let p = p * r + 1.0 / 24.0;
    let p = p * r + 1.0 / 6.0;
    let p = p * r + 0.5;
    let p = p * r + 1.0;
    let p = p * r + 1.0;
    let scale = f32::from_bits(((k as i32 + 127) << 23) as u32);
    p * scale
}

struct Dims {
    b: usize,
    n: usize,
    c: usize,
    q: usize,
}

fn dims(l1: &Layout, l2: &Layout, l3: &Layout) -> candle_core::Result<Dims> {
    let (b, n, c) = l1.shape().dims3()?;
    let (c2, q) = l2.shape().dims2()?;
    let (b3, n3) = l3.shape().dims2()?;
    if c2 != c || b3 != b || n3 != n {
        candle_core::bail!(
            "affine attention: tokens {:?}, queries {:?}, mask {:?} do not agree",
            l1.shape(),
            l2.shape(),
            l3.shape()
        );
    }
    Ok(Dims { b, n, c, q })
}

impl CustomOp3 for AffineAttention {
    fn name(&self) -> &'static str {
        "affine-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let Dims { b, n, c, q } = dims(l1, l2, l3)?;
        let x = contiguous(s1, l1, "tokens")?;
        let g = contiguous(s2, l2, "queries")?;
        let mask = contiguous(s3, l3, "mask")?;
        let mut out = vec![0.0f32; b * q * c];
        out.par_chunks_mut(q * c).enumerate().for_each(|(i, y)| {
            let xs = &x[i * n * c..(i + 1) * n * c];
            let mut p = vec![0.0f32; n * q];
            if weights(xs, g, &mask[i * n..(i + 1) * n], n, c, q, &mut p) {
                // y (Q x C) = P^T X.
                matmul(q, c, n, y, &p, 1, q as isize, xs, c as isize, 1);
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((b, q, c))))
    }

    fn bwd(
        &self,
        tokens: &Tensor,
        queries: &Tensor,
        mask: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, n, c) = tokens.dims3()?;
        let (_, q) = queries.dims2()?;
        let host =
            |t: &Tensor| -> candle_core::Result<Vec<f32>> { t.flatten_all()?.to_vec1::<f32>() };
        let (x, g, m, y, dy) = (
            host(tokens)?,
            host(queries)?,
            host(mask)?,
            host(res)?,
            host(grad_res)?,
        );
        let per_sample: Vec<Vec<f32>> = (0..b)
            .into_par_iter()
            .map(|i| {
                let xs = &x[i * n * c..(i + 1) * n * c];
                let ys = &y[i * q * c..(i + 1) * q * c];
                let dys = &dy[i * q * c..(i + 1) * q * c];
                let mut dg = vec![0.0f32; c * q];
                let mut p = vec![0.0f32; n * q];
                if !weights(xs, &g, &m[i * n..(i + 1) * n], n, c, q, &mut p) {
                    return dg;
                }
                // D (N x Q) = X dY^T; W = P o D; dG (C x Q) = X^T W - y (dy . y) per column.
                let mut d = vec![0.0f32; n * q];
                matmul(n, q, c, &mut d, xs, c as isize, 1, dys, 1, c as isize);
                for (w, &pv) in d.iter_mut().zip(&p) {
                    *w *= pv;
                }
                matmul(c, q, n, &mut dg, xs, 1, c as isize, &d, q as isize, 1);
                for col in 0..q {
                    let yq = &ys[col * c..(col + 1) * c];
                    let dyq = &dys[col * c..(col + 1) * c];
                    let dot: f32 = yq.iter().zip(dyq).map(|(a, b)| a * b).sum();
                    for ch in 0..c {
                        dg[ch * q + col] -= dot * yq[ch];
                    }
                }
                dg
            })
            .collect();
        let mut total = vec![0.0f32; c * q];
        for dg in per_sample {
            for (t, v) in total.iter_mut().zip(dg) {
                *t += v;
            }
        }
        let dg = Tensor::from_vec(total, (c, q), queries.device())?;
        Ok((None, Some(dg), None))
    }
}
