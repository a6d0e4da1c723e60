//! The fused recurrence of one LSTM layer direction, with its own backward (back-propagation
//! through time), for the CPU. The stock-op recurrence costs ~20 small candle ops per time step
//! forward and as many backward, each allocating, so a 340-step episode batch is dominated by
//! op overhead; here a step is one small matrix product per block of sequences.
//!
//! Inputs: `xw` (B, T, 4H), the input part of the gates for every step (x W_ih^T + b_ih + b_hh,
//! computed by ordinary ops, so W_ih and the biases get their gradients from autograd);
//! `w_hh` (4H, H); `mask` (B, T), 1 for a real step and 0 for padding. Output: hidden states
//! (B, T, H). Gate order i, f, g, o (PyTorch's). A padded step leaves the state unchanged and
//! outputs it; `reverse` runs from the last step to the first.
//!
//! Each rayon task runs a block of sequences through time together, so a step is
//! Z (S, 4H) += H_prev (S, H) W_hh^T: W_hh is read once per block and step, and
//! [`rows_times`] keeps a 4 x 64 tile of the product in registers.
//!
//! The forward keeps every step's gates, cell states and previous hidden state (when a gradient
//! is wanted) for the backward, which runs each block latest step first with dh = dout + carried
//! dh and dc the carried dc: do = dh tanh(c), dc += dh o (1 - tanh(c)^2), di = dc g,
//! df = dc c_prev, dg = dc i; the pre-activation gradients dz (sigmoid' or tanh') are d(xw) at
//! that step, and the carries become dh = dz W_hh, dc = dc f. dW_hh = sum dz h_prev^T over all
//! real steps is one GEMM afterwards (padded steps have dz = 0).

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

use super::affine_attention::fast_exp;

/// The op; shapes come from the inputs.
pub struct LstmScan {
    reverse: bool,
    /// Whether the forward keeps what the backward needs.
    save: bool,
    /// The forward's saved steps: per sequence and step, [`SAVED`] x H values.
    saved: Mutex<Option<Vec<f32>>>,
}

/// Values saved per step, in units of H: the activated gates (4), c_prev, tanh(c), h_prev.
const SAVED: usize = 7;

/// 1 / (1 + e^-x) through [`fast_exp`] of a non-positive argument (vectorisable; within a few
/// ulp of std's).
#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    let e = fast_exp(-x.abs());
    let p = 1.0 / (1.0 + e);
    if x >= 0.0 { p } else { e * p }
}

/// tanh x = 2 sigmoid(2x) - 1.
#[inline(always)]
fn tanh(x: f32) -> f32 {
    2.0 * sigmoid(2.0 * x) - 1.0
}

fn steps(t: usize, reverse: bool) -> Box<dyn Iterator<Item = usize>> {
    if reverse {
        Box::new((0..t).rev())
    } else {
        Box::new(0..t)
    }
}

/// Rows of the register tile of [`rows_times`].
const TILE_ROWS: usize = 4;
/// Columns of the register tile (four 16-lane or eight 8-lane vectors per row).
const TILE_COLS: usize = 64;

/// out (rows, n) += a (rows, k) b (k, n): `a` with row stride `a_rs`, `b` and `out` row-major.
/// Full 4 x 64 tiles accumulate in registers over all of k; the edges take a plain loop.
#[inline(always)]
fn rows_times_body(
    out: &mut [f32],
    a: &[f32],
    a_rs: usize,
    b: &[f32],
    rows: usize,
    k: usize,
    n: usize,
) {
    let mut r0 = 0;
    while r0 < rows {
        let rr = TILE_ROWS.min(rows - r0);
        let mut c0 = 0;
        while c0 < n {
            let cc = TILE_COLS.min(n - c0);
            if rr == TILE_ROWS && cc == TILE_COLS {
                let mut acc = [[0.0f32; TILE_COLS]; TILE_ROWS];
                for kk in 0..k {
                    let brow: &[f32; TILE_COLS] = b[kk * n + c0..kk * n + c0 + TILE_COLS]
                        .try_into()
                        .expect("a full tile row");
                    for (r, acc) in acc.iter_mut().enumerate() {
                        let av = a[(r0 + r) * a_rs + kk];
                        for (o, &bv) in acc.iter_mut().zip(brow) {
                            *o += av * bv;
                        }
                    }
                }
                for (r, acc) in acc.iter().enumerate() {
                    let row = &mut out[(r0 + r) * n + c0..(r0 + r) * n + c0 + TILE_COLS];
                    for (o, &v) in row.iter_mut().zip(acc) {
                        *o += v;
                    }
                }
            } else {
                // The same sums in the same order as a full tile's (from zero over k, then
                // added to `out`), so a row's result does not depend on which block it is in.
                let mut acc = [0.0f32; TILE_COLS];
                for r in r0..r0 + rr {
                    let acc = &mut acc[..cc];
                    acc.fill(0.0);
                    for kk in 0..k {
                        let av = a[r * a_rs + kk];
                        for (o, &bv) in acc.iter_mut().zip(&b[kk * n + c0..kk * n + c0 + cc]) {
                            *o += av * bv;
                        }
                    }
                    for (o, &v) in out[r * n + c0..r * n + c0 + cc].iter_mut().zip(acc.iter()) {
                        *o += v;
                    }
                }
            }
            c0 += cc;
        }
        r0 += rr;
    }
}

widest_simd!(rows_times => rows_times_body(
    out: &mut [f32], a: &[f32], a_rs: usize, b: &[f32], rows: usize, k: usize, n: usize,
));

/// The gate activations in place, z = [i, f, g, o] per row of 4H.
#[inline(always)]
fn activate_body(z: &mut [f32], h: usize) {
    for row in z.chunks_exact_mut(4 * h) {
        for v in &mut row[..2 * h] {
            *v = sigmoid(*v);
        }
        for v in &mut row[2 * h..3 * h] {
            *v = tanh(*v);
        }
        for v in &mut row[3 * h..] {
            *v = sigmoid(*v);
        }
    }
}

widest_simd!(activate => activate_body(z: &mut [f32], h: usize));

/// Shapes of one scan.
#[derive(Clone, Copy)]
struct Dims {
    t: usize,
    h: usize,
}

/// Runs a block of sequences forward: `xw` (S, T, 4H), `mask` (S, T), `out` (S, T, H) and,
/// when given, `saved` (S, T, 7H).
fn forward_block(
    d: Dims,
    xw: &[f32],
    w_hh_t: &[f32],
    mask: &[f32],
    reverse: bool,
    out: &mut [f32],
    mut saved: Option<&mut [f32]>,
) {
    let Dims { t, h } = d;
    let g4 = 4 * h;
    let seqs = mask.len() / t;
    let mut hs = vec![0.0f32; seqs * h];
    let mut cs = vec![0.0f32; seqs * h];
    let mut z = vec![0.0f32; seqs * g4];
    for s in steps(t, reverse) {
        for (q, zq) in z.chunks_exact_mut(g4).enumerate() {
            zq.copy_from_slice(&xw[(q * t + s) * g4..(q * t + s + 1) * g4]);
        }
        rows_times(&mut z, &hs, h, w_hh_t, seqs, h, g4);
        activate(&mut z, h);
        for q in 0..seqs {
            let (hq, cq) = (&mut hs[q * h..(q + 1) * h], &mut cs[q * h..(q + 1) * h]);
            let at = q * t + s;
            if mask[at] > 0.0 {
                let zq = &z[q * g4..(q + 1) * g4];
                if let Some(saved) = saved.as_deref_mut() {
                    let step = &mut saved[at * SAVED * h..(at + 1) * SAVED * h];
                    step[..g4].copy_from_slice(zq);
                    step[g4..g4 + h].copy_from_slice(cq);
                    step[g4 + 2 * h..].copy_from_slice(hq);
                }
                for k in 0..h {
                    cq[k] = zq[h + k] * cq[k] + zq[k] * zq[2 * h + k];
                    let tc = tanh(cq[k]);
                    hq[k] = zq[3 * h + k] * tc;
                    if let Some(saved) = saved.as_deref_mut() {
                        saved[at * SAVED * h + g4 + h + k] = tc;
                    }
                }
            }
            out[at * h..(at + 1) * h].copy_from_slice(hq);
        }
    }
}
/// Runs a block of sequences backward from the forward's `saved` (S, T, 7H): writes d(xw)
/// into `dxw` (S, T, 4H, zero on entry).
fn backward_block(
    d: Dims,
    saved: &[f32],
    w_hh: &[f32],
    mask: &[f32],
    dout: &[f32],
    reverse: bool,
    dxw: &mut [f32],
) {
    let Dims { t, h } = d;
    let g4 = 4 * h;
    let seqs = mask.len() / t;
    let mut dh = vec![0.0f32; seqs * h];
    let mut dc = vec![0.0f32; seqs * h];
    let mut dz = vec![0.0f32; seqs * g4];
    let mut dh_prev = vec![0.0f32; seqs * h];
    for s in steps(t, !reverse) {
        for q in 0..seqs {
            let at = q * t + s;
            let dhq = &mut dh[q * h..(q + 1) * h];
            for (d, &g) in dhq.iter_mut().zip(&dout[at * h..(at + 1) * h]) {
                *d += g;
            }
            let dzq = &mut dz[q * g4..(q + 1) * g4];
            if mask[at] <= 0.0 {
                // Padding: the state, and its gradient, pass through.
                dzq.fill(0.0);
                continue;
            }
            let step = &saved[at * SAVED * h..(at + 1) * SAVED * h];
            let (z, c_prev, tanh_c) = (&step[..g4], &step[g4..g4 + h], &step[g4 + h..g4 + 2 * h]);
            let dcq = &mut dc[q * h..(q + 1) * h];
            for k in 0..h {
                let (ig, fg, gg, og) = (z[k], z[h + k], z[2 * h + k], z[3 * h + k]);
                let tc = tanh_c[k];
                let d_o = dhq[k] * tc;
                let dck = dcq[k] + dhq[k] * og * (1.0 - tc * tc);
                dzq[k] = dck * gg * ig * (1.0 - ig);
                dzq[h + k] = dck * c_prev[k] * fg * (1.0 - fg);
                dzq[2 * h + k] = dck * ig * (1.0 - gg * gg);
                dzq[3 * h + k] = d_o * og * (1.0 - og);
                dcq[k] = dck * fg;
            }
            dxw[at * g4..(at + 1) * g4].copy_from_slice(dzq);
        }
        // dh_prev (S, H) = dz (S, 4H) W_hh (4H, H); padded sequences keep their carry.
        dh_prev.fill(0.0);
        rows_times(&mut dh_prev, &dz, g4, w_hh, seqs, g4, h);
        for q in 0..seqs {
            if mask[q * t + s] > 0.0 {
                dh[q * h..(q + 1) * h].copy_from_slice(&dh_prev[q * h..(q + 1) * h]);
            }
        }
    }
}

fn transpose(w: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0.0f32; w.len()];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = w[r * cols + c];
        }
    }
    t
}

/// Sequences per rayon task: the batch split evenly over the pool (a sequence's result does
/// not depend on its block, see [`rows_times`]).
fn block_len(b: usize) -> usize {
    b.div_ceil(rayon::current_num_threads().max(1)).max(1)
}

impl CustomOp3 for LstmScan {
    fn name(&self) -> &'static str {
        "lstm-scan"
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
        let (b, t, g4) = l1.shape().dims3()?;
        let (w_rows, h) = l2.shape().dims2()?;
        if w_rows != g4 || g4 != 4 * h || l3.shape().dims2()? != (b, t) {
            candle_core::bail!(
                "lstm scan: xw {:?}, w_hh {:?}, mask {:?} do not agree",
                l1.shape(),
                l2.shape(),
                l3.shape()
            );
        }
        let xw = super::contiguous_f32(s1, l1, "lstm scan", "xw")?;
        let w_hh_t = transpose(super::contiguous_f32(s2, l2, "lstm scan", "w_hh")?, g4, h);
        let mask = super::contiguous_f32(s3, l3, "lstm scan", "mask")?;
        let d = Dims { t, h };
        let per = block_len(b);
        let mut out = vec![0.0f32; b * t * h];
        let blocks = out
            .par_chunks_mut(per * t * h)
            .zip(xw.par_chunks(per * t * g4))
            .zip(mask.par_chunks(per * t));
        if self.save {
            let mut saved = vec![0.0f32; b * t * SAVED * h];
            blocks
                .zip(saved.par_chunks_mut(per * t * SAVED * h))
                .for_each(|(((o, x), m), sv)| {
                    forward_block(d, x, &w_hh_t, m, self.reverse, o, Some(sv))
                });
            *self.saved.lock().expect("lstm scan state") = Some(saved);
        } else {
            blocks.for_each(|((o, x), m)| forward_block(d, x, &w_hh_t, m, self.reverse, o, None));
        }
        Ok((CpuStorage::F32(out), Shape::from((b, t, h))))
    }

    fn bwd(
        &self,
        xw: &Tensor,
        w_hh: &Tensor,
        mask: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, t, g4) = xw.dims3()?;
        let h = g4 / 4;
        let guard = self.saved.lock().expect("lstm scan state");
        let Some(saved) = guard.as_deref() else {
            candle_core::bail!("lstm scan: backward of a forward that kept no state");
        };
        let host = super::host_f32;
        let (w, m, dout) = (host(w_hh)?, host(mask)?, host(grad_res)?);
        let d = Dims { t, h };
        let per = block_len(b);
        let mut dxw = vec![0.0f32; b * t * g4];
        dxw.par_chunks_mut(per * t * g4)
            .zip(saved.par_chunks(per * t * SAVED * h))
            .zip(m.par_chunks(per * t))
            .zip(dout.par_chunks(per * t * h))
            .for_each(|(((dx, sv), mk), go)| backward_block(d, sv, &w, mk, go, self.reverse, dx));
        // dW_hh (4H, H) = dxw^T (4H, B T) h_prev (B T, H), split by rows of dW_hh.
        let mut dw = vec![0.0f32; g4 * h];
        let per_task = ROWS_PER_TASK;
        dw.par_chunks_mut(per_task * h)
            .enumerate()
            .for_each(|(task, rows)| {
                let first = task * per_task;
                super::im2col::gemm_into(
                    rows,
                    false,
                    (rows.len() / h, h, b * t),
                    &dxw[first..],
                    (1, g4),
                    &saved[g4 + 2 * h..],
                    (SAVED * h, 1),
                );
            });
        Ok((
            Some(Tensor::from_vec(dxw, (b, t, g4), xw.device())?),
            Some(Tensor::from_vec(dw, (g4, h), w_hh.device())?),
            None,
        ))
    }
}

/// Hidden states (B, T, H) of one LSTM direction; differentiable in `xw` and `w_hh`.
pub fn lstm_scan(
    xw: &Tensor,
    w_hh: &Tensor,
    mask: &Tensor,
    reverse: bool,
) -> candle_core::Result<Tensor> {
    let save = xw.track_op() || w_hh.track_op();
    xw.contiguous()?.apply_op3(
        &w_hh.contiguous()?,
        &mask.contiguous()?,
        LstmScan {
            reverse,
            save,
            saved: Mutex::new(None),
        },
    )
}

/// `x W^T + b` for an input that needs no gradient (frozen, cached frame features): candle's
/// matmul backward computes the input's gradient whether or not anything wants it, a third
/// GEMM as large as the forward plus an accumulation pass; this op's backward gives only `dW`
/// and `db`. Rows are split across the rayon pool.
struct FrozenInputLinear;

/// Rows per parallel GEMM task: each task's GEMM packs the whole other operand again, so
/// tasks are large; the size is fixed so that sums do not depend on the number of threads.
const ROWS_PER_TASK: usize = 128;

impl CustomOp3 for FrozenInputLinear {
    fn name(&self) -> &'static str {
        "frozen-input-linear"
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
        let (n, f) = l1.shape().dims2()?;
        let (o, wf) = l2.shape().dims2()?;
        if wf != f || l3.shape().dims1()? != o {
            candle_core::bail!(
                "frozen-input linear: x {:?}, w {:?}, b {:?} do not agree",
                l1.shape(),
                l2.shape(),
                l3.shape()
            );
        }
        let x = super::contiguous_f32(s1, l1, "frozen-input linear", "x")?;
        let w = super::contiguous_f32(s2, l2, "frozen-input linear", "w")?;
        let b = super::contiguous_f32(s3, l3, "frozen-input linear", "b")?;
        let mut out = vec![0.0f32; n * o];
        let per_task = ROWS_PER_TASK;
        out.par_chunks_mut(per_task * o)
            .enumerate()
            .for_each(|(task, rows)| {
                for row in rows.chunks_exact_mut(o) {
                    row.copy_from_slice(b);
                }
                let first = task * per_task;
                let m = rows.len() / o;
                // rows = x[first..first + m] (m, f) x W^T (f, o), added to the bias.
                super::im2col::gemm_into(
                    rows,
                    true,
                    (m, o, f),
                    &x[first * f..(first + m) * f],
                    (f, 1),
                    w,
                    (1, f),
                );
            });
        Ok((CpuStorage::F32(out), Shape::from((n, o))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (n, f) = x.dims2()?;
        let o = w.dim(0)?;
        let x_v = super::host_f32(x)?;
        let grad = super::host_f32(grad_res)?;
        // dW (o, f) = grad^T (o, n) x (n, f), split by rows of dW.
        let mut dw = vec![0.0f32; o * f];
        let per_task = ROWS_PER_TASK;
        dw.par_chunks_mut(per_task * f)
            .enumerate()
            .for_each(|(task, rows)| {
                let first = task * per_task;
                let m = rows.len() / f;
                super::im2col::gemm_into(
                    rows,
                    false,
                    (m, f, n),
                    &grad[first..],
                    (1, o),
                    &x_v,
                    (f, 1),
                );
            });
        let mut db = vec![0.0f32; o];
        for row in grad.chunks_exact(o) {
            for (d, g) in db.iter_mut().zip(row) {
                *d += g;
            }
        }
        Ok((
            None,
            Some(Tensor::from_vec(dw, (o, f), w.device())?),
            Some(Tensor::from_vec(db, o, w.device())?),
        ))
    }
}

/// `x W^T + b` over the last axis of `x` (B, T, F) -> (B, T, O), with gradients for `w` and `b`
/// only: for inputs nothing differentiates (see [`FrozenInputLinear`]).
pub fn frozen_input_linear(x: &Tensor, w: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    let (batch, steps, f) = x.dims3()?;
    let o = w.dim(0)?;
    x.reshape((batch * steps, f))?
        .contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, FrozenInputLinear)?
        .reshape((batch, steps, o))
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Var};

    use super::*;

    /// The register-tiled product against a plain triple loop: full tiles, ragged rows and
    /// columns, a row stride wider than k, and accumulation into what `out` held.
    #[test]
    fn rows_times_matches_the_plain_product() {
        let value = |i: usize, seed: usize| ((i * 7919 + seed * 104729) % 997) as f32 / 498.5 - 1.0;
        for (rows, k, n, a_rs) in [
            (4, 64, 64, 64),
            (9, 13, 130, 20),
            (3, 256, 64, 256),
            (8, 1, 200, 1),
        ] {
            let a: Vec<f32> = (0..rows * a_rs).map(|i| value(i, 1)).collect();
            let b: Vec<f32> = (0..k * n).map(|i| value(i, 2)).collect();
            let start: Vec<f32> = (0..rows * n).map(|i| value(i, 3)).collect();
            let mut got = start.clone();
            rows_times(&mut got, &a, a_rs, &b, rows, k, n);
            // Each row alone (an edge row, never in a full tile) gives the same bits.
            for r in 0..rows {
                let mut alone = start[r * n..(r + 1) * n].to_vec();
                rows_times(&mut alone, &a[r * a_rs..], a_rs, &b, 1, k, n);
                assert_eq!(
                    alone,
                    got[r * n..(r + 1) * n],
                    "{rows}x{k}x{n}: row {r} alone"
                );
            }
            for r in 0..rows {
                for c in 0..n {
                    let expected: f32 = start[r * n + c]
                        + (0..k)
                            .map(|kk| a[r * a_rs + kk] * b[kk * n + c])
                            .sum::<f32>();
                    let diff = (got[r * n + c] - expected).abs();
                    assert!(
                        diff < 1e-4 * (k as f32).sqrt(),
                        "{rows}x{k}x{n} at ({r}, {c}): {diff}"
                    );
                }
            }
        }
    }

    /// Forward and the gradients of W and b against candle's matmul on the same numbers; the
    /// input gets no gradient.
    #[test]
    fn frozen_input_linear_matches_the_matmul() {
        let device = Device::Cpu;
        let values = |count: usize, seed: u32| -> Vec<f32> {
            (0..count)
                .map(|i| (((i as u32).wrapping_mul(2654435761) ^ seed) % 1000) as f32 / 500.0 - 1.0)
                .collect()
        };
        // 3 x 70 rows: more than one parallel task, and a ragged last one.
        let (b, t, f, o) = (3, 70, 37, 130);
        let x = Tensor::from_vec(values(b * t * f, 1), (b, t, f), &device).unwrap();
        let w = Var::from_tensor(&Tensor::from_vec(values(o * f, 2), (o, f), &device).unwrap())
            .unwrap();
        let bias = Var::from_tensor(&Tensor::from_vec(values(o, 3), o, &device).unwrap()).unwrap();
        let upstream = Tensor::from_vec(values(b * t * o, 4), (b, t, o), &device).unwrap();
        let reference = x
            .reshape((b * t, f))
            .unwrap()
            .matmul(&w.as_tensor().t().unwrap())
            .unwrap()
            .broadcast_add(bias.as_tensor())
            .unwrap()
            .reshape((b, t, o))
            .unwrap();
        let fused = frozen_input_linear(&x, w.as_tensor(), bias.as_tensor()).unwrap();
        let max_diff = crate::model::max_abs_diff;
        assert!(max_diff(&reference, &fused) < 1e-4);
        let grads_ref = (reference * &upstream)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let grads = (fused * &upstream)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for var in [&w, &bias] {
            let (a, c) = (grads_ref.get(var).unwrap(), grads.get(var).unwrap());
            assert!(max_diff(a, c) < 1e-3, "{}", max_diff(a, c));
        }
        assert!(grads.get(&x).is_none());
    }
}
