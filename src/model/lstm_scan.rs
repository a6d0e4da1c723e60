//! The fused recurrence of one LSTM layer direction, with its own backward (back-propagation
//! through time), for the CPU. The stock-op recurrence costs ~20 small candle ops per time step
//! forward and as many backward, each allocating, so a 340-step episode batch is dominated by
//! op overhead; here a step is a handful of axpy loops per sequence.
//!
//! Inputs: `xw` (B, T, 4H), the input part of the gates for every step (x W_ih^T + b_ih + b_hh,
//! computed by ordinary ops, so W_ih and the biases get their gradients from autograd);
//! `w_hh` (4H, H); `mask` (B, T), 1 for a real step and 0 for padding. Output: hidden states
//! (B, T, H). Gate order i, f, g, o (PyTorch's). A padded step leaves the state unchanged and
//! outputs it; `reverse` runs from the last step to the first.
//!
//! Backward: the forward is recomputed per sequence keeping the gates and cell states, then for
//! each real step, latest first, with dh = dout + carried dh and dc the carried dc:
//! do = dh tanh(c), dc += dh o (1 - tanh(c)^2), di = dc g, df = dc c_prev, dg = dc i; the
//! pre-activation gradients dz (sigmoid' or tanh') are d(xw) at that step, dW_hh += dz h_prev^T,
//! and the carries become dh = W_hh^T dz, dc = dc f.

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

use super::affine_attention::fast_exp;

/// The op; shapes come from the inputs.
pub struct LstmScan {
    pub reverse: bool,
}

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

/// Gates of one step: `z` starts as the input part and gets W_hh h added (as axpys along the
/// 4H contiguous columns of W_hh^T), then the activations in place: z = [i, f, g, o].
#[inline(always)]
fn gates_body(z: &mut [f32], w_hh_t: &[f32], h_prev: &[f32]) {
    let g4 = z.len();
    for (k, &hk) in h_prev.iter().enumerate() {
        if hk == 0.0 {
            continue;
        }
        for (o, &w) in z.iter_mut().zip(&w_hh_t[k * g4..(k + 1) * g4]) {
            *o += w * hk;
        }
    }
}

widest_simd!(gates => gates_body(z: &mut [f32], w_hh_t: &[f32], h_prev: &[f32]));

/// dW_hh += dz h_prev^T and dh_prev = W_hh^T dz, as axpys along rows of W_hh (H contiguous).
#[inline(always)]
fn backward_body(dz: &[f32], w_hh: &[f32], h_prev: &[f32], dw: &mut [f32], dh_prev: &mut [f32]) {
    let h = h_prev.len();
    dh_prev.fill(0.0);
    for (j, &d) in dz.iter().enumerate() {
        if d == 0.0 {
            continue;
        }
        let row = &w_hh[j * h..(j + 1) * h];
        for (o, &w) in dh_prev.iter_mut().zip(row) {
            *o += w * d;
        }
        for (o, &hp) in dw[j * h..(j + 1) * h].iter_mut().zip(h_prev) {
            *o += d * hp;
        }
    }
}

widest_simd!(backward_step => backward_body(
    dz: &[f32], w_hh: &[f32], h_prev: &[f32], dw: &mut [f32], dh_prev: &mut [f32],
));

#[inline(always)]
fn activate_body(z: &mut [f32], h: usize) {
    for v in &mut z[..2 * h] {
        *v = sigmoid(*v);
    }
    for v in &mut z[2 * h..3 * h] {
        *v = tanh(*v);
    }
    for v in &mut z[3 * h..] {
        *v = sigmoid(*v);
    }
}

widest_simd!(activate => activate_body(z: &mut [f32], h: usize));

/// What the backward needs of one real step.
struct Saved {
    z: Vec<f32>,
    c_prev: Vec<f32>,
    tanh_c: Vec<f32>,
    h_prev: Vec<f32>,
}

/// Runs one sequence forward; writes hidden states into `out` (T x H) and, when `saved` is
/// given, keeps every real step's activations (indexed by step).
fn run_sequence(
    xw: &[f32],
    w_hh_t: &[f32],
    mask: &[f32],
    h: usize,
    reverse: bool,
    out: &mut [f32],
    mut saved: Option<&mut Vec<Option<Saved>>>,
) {
    let t = mask.len();
    let mut hs = vec![0.0f32; h];
    let mut cs = vec![0.0f32; h];
    let mut z = vec![0.0f32; 4 * h];
    for s in steps(t, reverse) {
        if mask[s] > 0.0 {
            z.copy_from_slice(&xw[s * 4 * h..(s + 1) * 4 * h]);
            gates(&mut z, w_hh_t, &hs);
            activate(&mut z, h);
            let c_prev = cs.clone();
            let h_prev = hs.clone();
            let mut tanh_c = vec![0.0f32; h];
            for k in 0..h {
                cs[k] = z[h + k] * cs[k] + z[k] * z[2 * h + k];
                tanh_c[k] = tanh(cs[k]);
                hs[k] = z[3 * h + k] * tanh_c[k];
            }
            if let Some(saved) = saved.as_deref_mut() {
                saved[s] = Some(Saved {
                    z: z.clone(),
                    c_prev,
                    tanh_c,
                    h_prev,
                });
            }
        }
        out[s * h..(s + 1) * h].copy_from_slice(&hs);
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
        let mut out = vec![0.0f32; b * t * h];
        out.par_chunks_mut(t * h).enumerate().for_each(|(i, o)| {
            run_sequence(
                &xw[i * t * g4..(i + 1) * t * g4],
                &w_hh_t,
                &mask[i * t..(i + 1) * t],
                h,
                self.reverse,
                o,
                None,
            );
        });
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
        let host =
            |x: &Tensor| -> candle_core::Result<Vec<f32>> { x.flatten_all()?.to_vec1::<f32>() };
        let (xw_v, w, m, dout) = (host(xw)?, host(w_hh)?, host(mask)?, host(grad_res)?);
        let w_t = transpose(&w, g4, h);
        let per_sequence: Vec<(Vec<f32>, Vec<f32>)> = (0..b)
            .into_par_iter()
            .map(|i| {
                let mask = &m[i * t..(i + 1) * t];
                let mut out = vec![0.0f32; t * h];
                let mut saved: Vec<Option<Saved>> = (0..t).map(|_| None).collect();
                run_sequence(
                    &xw_v[i * t * g4..(i + 1) * t * g4],
                    &w_t,
                    mask,
                    h,
                    self.reverse,
                    &mut out,
                    Some(&mut saved),
                );
                let dout = &dout[i * t * h..(i + 1) * t * h];
                let mut dxw = vec![0.0f32; t * g4];
                let mut dw = vec![0.0f32; g4 * h];
                let mut dh_carry = vec![0.0f32; h];
                let mut dc = vec![0.0f32; h];
                let mut dz = vec![0.0f32; g4];
                let mut dh_prev = vec![0.0f32; h];
                for s in steps(t, !self.reverse) {
                    for (d, &g) in dh_carry.iter_mut().zip(&dout[s * h..(s + 1) * h]) {
                        *d += g;
                    }
                    let Some(step) = &saved[s] else {
                        continue; // padding: the state (and its gradient) passes through
                    };
                    let z = &step.z;
                    for k in 0..h {
                        let (ig, fg, gg, og) = (z[k], z[h + k], z[2 * h + k], z[3 * h + k]);
                        let tc = step.tanh_c[k];
                        let dh = dh_carry[k];
                        let d_o = dh * tc;
                        let dck = dc[k] + dh * og * (1.0 - tc * tc);
                        dz[k] = dck * gg * ig * (1.0 - ig);
                        dz[h + k] = dck * step.c_prev[k] * fg * (1.0 - fg);
                        dz[2 * h + k] = dck * ig * (1.0 - gg * gg);
                        dz[3 * h + k] = d_o * og * (1.0 - og);
                        dc[k] = dck * fg;
                    }
                    dxw[s * g4..(s + 1) * g4].copy_from_slice(&dz);
                    backward_step(&dz, &w, &step.h_prev, &mut dw, &mut dh_prev);
                    dh_carry.copy_from_slice(&dh_prev);
                }
                (dxw, dw)
            })
            .collect();
        let mut dxw = Vec::with_capacity(b * t * g4);
        let mut dw = vec![0.0f32; g4 * h];
        for (dx, d) in per_sequence {
            dxw.extend_from_slice(&dx);
            for (a, v) in dw.iter_mut().zip(d) {
                *a += v;
            }
        }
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
    xw.contiguous()?.apply_op3(
        &w_hh.contiguous()?,
        &mask.contiguous()?,
        LstmScan { reverse },
    )
}

/// `x W^T + b` for an input that needs no gradient (frozen, cached frame features): candle's
/// matmul backward computes the input's gradient whether or not anything wants it, a third
/// GEMM as large as the forward plus an accumulation pass; this op's backward gives only `dW`
/// and `db`. Rows are split across the rayon pool.
struct FrozenInputLinear;

/// Rows per parallel GEMM task.
const ROWS_PER_TASK: usize = 64;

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
        out.par_chunks_mut(ROWS_PER_TASK * o)
            .enumerate()
            .for_each(|(task, rows)| {
                for row in rows.chunks_exact_mut(o) {
                    row.copy_from_slice(b);
                }
                let first = task * ROWS_PER_TASK;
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
        let x_v = x.flatten_all()?.to_vec1::<f32>()?;
        let grad = grad_res.flatten_all()?.to_vec1::<f32>()?;
        // dW (o, f) = grad^T (o, n) x (n, f), split by rows of dW.
        let mut dw = vec![0.0f32; o * f];
        dw.par_chunks_mut(ROWS_PER_TASK * f)
            .enumerate()
            .for_each(|(task, rows)| {
                let first = task * ROWS_PER_TASK;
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
