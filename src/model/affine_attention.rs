//! The fused kernel of the Perceiver's fast path: softmax attention whose logits are linear in
//! the raw tokens, with its own backward.
//!
//! For one query column g (C values) and tokens x_n (C channels each) of one sample:
//! s_n = g . x_n, p = softmax_n(s) over valid tokens, y = sum_n p_n x_n. With dy = dL/dy,
//! dL/dg = sum_n p_n (dy . x_n) x_n - (dy . y) y. The forward keeps only the softmax maximum and
//! sum per query (in two extra output channels); the backward recomputes p from them instead of
//! storing an N x Q matrix per sample. Tokens are data and get no gradient.
//!
//! Shapes: tokens (B, N, C), queries G (C, Q), mask (B, N) with 1 for a real token and 0 for
//! padding; output (B, Q, C). A sample without a valid token gives y = 0.

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

/// The op (stateless; shapes come from the inputs).
pub struct AffineAttention;

/// Tokens per block: a block's logits (BLOCK x Q) stay in L2 while they are used.
const BLOCK: usize = 64;

/// Forward of one sample. Online softmax over token blocks: per query column, the running
/// maximum `max`, the running sum `sum` of exp(s - max) and the running weighted token sum
/// `acc` (C x Q, column q = query q) are rescaled when a block raises the maximum. Every inner
/// loop is an axpy along the Q contiguous query columns. Returns acc / sum transposed into `y`
/// (Q x C) and the softmax statistics (max, sum) per query; with no valid token y = 0,
/// sum = 0.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn forward_body(
    x: &[f32],
    g: &[f32],
    mask: &[f32],
    c: usize,
    q: usize,
    y: &mut [f32],
    max: &mut [f32],
    sum: &mut [f32],
) {
    max.fill(f32::NEG_INFINITY);
    sum.fill(0.0);
    let mut acc = vec![0.0f32; c * q];
    let mut s = vec![0.0f32; BLOCK * q];
    let mut block_max = vec![0.0f32; q];
    let mut scale = vec![0.0f32; q];
    for (xb, mb) in x.chunks(BLOCK * c).zip(mask.chunks(BLOCK)) {
        let rows = mb.len();
        block_max.copy_from_slice(max);
        let mut any = false;
        for r in 0..rows {
            if mb[r] <= 0.0 {
                continue;
            }
            any = true;
            let sr = &mut s[r * q..(r + 1) * q];
            sr.fill(0.0);
            for ch in 0..c {
                let xv = xb[r * c + ch];
                for (o, &gv) in sr.iter_mut().zip(&g[ch * q..(ch + 1) * q]) {
                    *o += xv * gv;
                }
            }
            for (m, &v) in block_max.iter_mut().zip(sr.iter()) {
                *m = m.max(v);
            }
        }
        if !any {
            continue;
        }
        for ((sc, &old), &new) in scale.iter_mut().zip(max.iter()).zip(&block_max) {
            *sc = fast_exp(old - new);
        }
        for ((total, &sc), _) in sum.iter_mut().zip(&scale).zip(0..q) {
            *total *= sc;
        }
        for row in acc.chunks_exact_mut(q) {
            for (a, &sc) in row.iter_mut().zip(&scale) {
                *a *= sc;
            }
        }
        max.copy_from_slice(&block_max);
        for r in 0..rows {
            if mb[r] <= 0.0 {
                continue;
            }
            let sr = &mut s[r * q..(r + 1) * q];
            for ((v, &m), total) in sr.iter_mut().zip(max.iter()).zip(sum.iter_mut()) {
                *v = fast_exp(*v - m);
                *total += *v;
            }
            for ch in 0..c {
                let xv = xb[r * c + ch];
                for (a, &p) in acc[ch * q..(ch + 1) * q].iter_mut().zip(sr.iter()) {
                    *a += xv * p;
                }
            }
        }
    }
    for col in 0..q {
        let inv = if sum[col] > 0.0 { 1.0 / sum[col] } else { 0.0 };
        for ch in 0..c {
            y[col * c + ch] = acc[ch * q + col] * inv;
        }
    }
}

/// Backward of one sample: with p_nq = exp(s_nq - max_q) / sum_q from the forward's
/// statistics, dG[:, q] = sum_n p_nq (dy_q . x_n) x_n - (dy_q . y_q) y_q, accumulated into
/// `dg` (C x Q).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn backward_body(
    x: &[f32],
    g: &[f32],
    mask: &[f32],
    c: usize,
    q: usize,
    y: &[f32],
    dy: &[f32],
    max: &[f32],
    sum: &[f32],
    dg: &mut [f32],
) {
    // dY transposed to C x Q so that dy_q . x_n is an axpy along q too.
    let mut dyt = vec![0.0f32; c * q];
    for col in 0..q {
        for ch in 0..c {
            dyt[ch * q + col] = dy[col * c + ch];
        }
    }
    let inv: Vec<f32> = sum
        .iter()
        .map(|&s| if s > 0.0 { 1.0 / s } else { 0.0 })
        .collect();
    let mut s = vec![0.0f32; q];
    let mut d = vec![0.0f32; q];
    for (r, &valid) in mask.iter().enumerate() {
        if valid <= 0.0 {
            continue;
        }
        let xr = &x[r * c..(r + 1) * c];
        s.fill(0.0);
        d.fill(0.0);
        for ch in 0..c {
            let xv = xr[ch];
            let gq = &g[ch * q..(ch + 1) * q];
            let dq = &dyt[ch * q..(ch + 1) * q];
            for ((sv, dv), (&gv, &dyv)) in s.iter_mut().zip(d.iter_mut()).zip(gq.iter().zip(dq)) {
                *sv += xv * gv;
                *dv += xv * dyv;
            }
        }
        // w = p o (dy . x).
        for (((dv, &sv), &m), &i) in d.iter_mut().zip(&s).zip(max).zip(&inv) {
            *dv *= fast_exp(sv - m) * i;
        }
        for ch in 0..c {
            let xv = xr[ch];
            for (o, &w) in dg[ch * q..(ch + 1) * q].iter_mut().zip(&d) {
                *o += xv * w;
            }
        }
    }
    for col in 0..q {
        let yq = &y[col * c..(col + 1) * c];
        let dyq = &dy[col * c..(col + 1) * c];
        let dot: f32 = yq.iter().zip(dyq).map(|(a, b)| a * b).sum();
        for ch in 0..c {
            dg[ch * q + col] -= dot * yq[ch];
        }
    }
}

widest_simd!(forward_sample => forward_body(
    x: &[f32], g: &[f32], mask: &[f32], c: usize, q: usize,
    y: &mut [f32], max: &mut [f32], sum: &mut [f32],
));

widest_simd!(backward_sample => backward_body(
    x: &[f32], g: &[f32], mask: &[f32], c: usize, q: usize,
    y: &[f32], dy: &[f32], max: &[f32], sum: &[f32], dg: &mut [f32],
));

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

    /// Output (B, Q, C + 2): per query the weighted token mean (C values), then the softmax
    /// maximum and sum the backward reuses. [`affine_attention`] narrows to the first C.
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
        let x = super::contiguous_f32(s1, l1, "affine attention", "tokens")?;
        let g = super::contiguous_f32(s2, l2, "affine attention", "queries")?;
        let mask = super::contiguous_f32(s3, l3, "affine attention", "mask")?;
        let width = c + 2;
        let mut out = vec![0.0f32; b * q * width];
        out.par_chunks_mut(q * width)
            .enumerate()
            .for_each(|(i, o)| {
                let mut y = vec![0.0f32; q * c];
                let mut max = vec![0.0f32; q];
                let mut sum = vec![0.0f32; q];
                forward_sample(
                    &x[i * n * c..(i + 1) * n * c],
                    g,
                    &mask[i * n..(i + 1) * n],
                    c,
                    q,
                    &mut y,
                    &mut max,
                    &mut sum,
                );
                for col in 0..q {
                    o[col * width..col * width + c].copy_from_slice(&y[col * c..(col + 1) * c]);
                    o[col * width + c] = max[col];
                    o[col * width + c + 1] = sum[col];
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((b, q, width))))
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
        let width = c + 2;
        let host = super::host_f32;
        let (x, g, m, out, dout) = (
            host(tokens)?,
            host(queries)?,
            host(mask)?,
            host(res)?,
            host(grad_res)?,
        );
        let per_sample: Vec<Vec<f32>> = (0..b)
            .into_par_iter()
            .map(|i| {
                let o = &out[i * q * width..(i + 1) * q * width];
                let d = &dout[i * q * width..(i + 1) * q * width];
                let mut y = vec![0.0f32; q * c];
                let mut dy = vec![0.0f32; q * c];
                let mut max = vec![0.0f32; q];
                let mut sum = vec![0.0f32; q];
                for col in 0..q {
                    y[col * c..(col + 1) * c].copy_from_slice(&o[col * width..col * width + c]);
                    dy[col * c..(col + 1) * c].copy_from_slice(&d[col * width..col * width + c]);
                    max[col] = o[col * width + c];
                    sum[col] = o[col * width + c + 1];
                }
                let mut dg = vec![0.0f32; c * q];
                backward_sample(
                    &x[i * n * c..(i + 1) * n * c],
                    &g,
                    &m[i * n..(i + 1) * n],
                    c,
                    q,
                    &y,
                    &dy,
                    &max,
                    &sum,
                    &mut dg,
                );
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

/// Softmax-weighted token means (B, Q, C) of tokens (B, N, C) under query columns G (C, Q), with
/// `mask` (B, N); differentiable in G.
pub fn affine_attention(
    tokens: &Tensor,
    queries: &Tensor,
    mask: &Tensor,
) -> candle_core::Result<Tensor> {
    let c = tokens.dim(2)?;
    tokens
        .contiguous()?
        .apply_op3(&queries.contiguous()?, &mask.contiguous()?, AffineAttention)?
        .narrow(2, 0, c)
}
