//! Convolutions with eval-mode BatchNorm folded in, shared by the CNN backbones.

use candle_core::Tensor;

use super::params::{Init, Params};

/// `{name}.weight` of shape (out, in / groups, k, k), initialised as torchvision does
/// (Kaiming normal, fan out): N(0, 2 / (out k k)).
pub fn conv_spec(name: &str, shape: [usize; 4]) -> (String, Vec<usize>, Init) {
    let fan_out = shape[0] * shape[2] * shape[3];
    (
        format!("{name}.weight"),
        shape.to_vec(),
        Init::Normal((2.0 / fan_out as f64).sqrt()),
    )
}

/// A BatchNorm's four tensors at their initial values (weight 1, bias 0, mean 0, var 1).
pub fn bn_specs(name: &str, c: usize) -> Vec<(String, Vec<usize>, Init)> {
    vec![
        (format!("{name}.weight"), vec![c], Init::Constant(1.0)),
        (format!("{name}.bias"), vec![c], Init::Zeros),
        (format!("{name}.running_mean"), vec![c], Init::Zeros),
        (format!("{name}.running_var"), vec![c], Init::Constant(1.0)),
    ]
}

/// PyTorch's BatchNorm epsilon.
pub const BN_EPS: f64 = 1e-5;

/// Host f32 values shared between a layer and the ops it launches.
type HostValues = std::sync::Arc<[f32]>;

/// The CPU kernels of frozen convolutions that candle runs slowly.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum HostKernel {
    /// 3x3, padding 1, one filter per channel ([`Depthwise3x3`]).
    Depthwise,
    /// 1x1, stride 1, groups 1 ([`Pointwise`]).
    Pointwise,
}

/// conv(x, W s) + (beta - mean s) with s = gamma / sqrt(var + eps): a convolution followed by
/// eval-mode BatchNorm, as one convolution with a bias.
#[derive(Clone, Debug)]
pub struct FoldedConv {
    weight: Tensor,
    /// (1, C, 1, 1).
    bias: Tensor,
    stride: usize,
    padding: usize,
    groups: usize,
    /// Host copies of the folded weight and bias when this convolution has its own CPU kernel
    /// (taken once here, not per forward).
    host: Option<(HostKernel, HostValues, HostValues)>,
    /// The Winograd-transformed filter when this is a dense 3x3 stride-1 convolution on the
    /// CPU (transformed once here).
    winograd: Option<Box<super::winograd::WinogradFilter>>,
}

impl FoldedConv {
    /// Folds `{bn}.{weight,bias,running_mean,running_var}` into `{conv}.weight`.
    pub fn new(
        params: &Params,
        conv: &str,
        bn: &str,
        stride: usize,
        padding: usize,
        groups: usize,
    ) -> candle_core::Result<FoldedConv> {
        let p = |n: &str| params.get(&format!("{bn}.{n}")).detach();
        let scale = p("weight").div(&p("running_var").affine(1.0, BN_EPS)?.sqrt()?)?;
        let c = scale.dim(0)?;
        let weight = params
            .get(&format!("{conv}.weight"))
            .detach()
            .broadcast_mul(&scale.reshape((c, 1, 1, 1))?)?;
        let bias = p("bias")
            .sub(&p("running_mean").mul(&scale)?)?
            .reshape((1, c, 1, 1))?;
        let (_, _, kh, kw) = weight.dims4()?;
        let on_host = weight.device().is_cpu() && weight.dtype() == candle_core::DType::F32;
        let kernel = if groups > 1 && groups == c && (kh, kw) == (3, 3) && padding == 1 {
            Some(HostKernel::Depthwise)
        } else if groups == 1 && (kh, kw) == (1, 1) && (stride, padding) == (1, 0) {
            Some(HostKernel::Pointwise)
        } else {
            None
        };
        let host = match kernel {
            Some(kind) if on_host => Some((
                kind,
                weight.flatten_all()?.to_vec1::<f32>()?.into(),
                bias.flatten_all()?.to_vec1::<f32>()?.into(),
            )),
            _ => None,
        };
        let winograd = if groups == 1
            && (kh, kw) == (3, 3)
            && (stride, padding) == (1, 1)
            && weight.device().is_cpu()
            && weight.dtype() == candle_core::DType::F32
        {
            let (co, ci, _, _) = weight.dims4()?;
            Some(Box::new(super::winograd::WinogradFilter::new(
                &weight.flatten_all()?.to_vec1::<f32>()?,
                &bias.flatten_all()?.to_vec1::<f32>()?,
                co,
                ci,
            )))
        } else {
            None
        };
        Ok(FoldedConv {
            weight,
            bias,
            stride,
            padding,
            groups,
            host,
            winograd,
        })
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.forward_epilogue(x, None, false)
    }

    /// [`FoldedConv::forward`] clamped to [lo, hi] (ReLU6: 0, 6), in the convolution's own
    /// pass where its kernel allows (depthwise and 1x1 on the CPU).
    pub fn forward_clamped(&self, x: &Tensor, lo: f32, hi: f32) -> candle_core::Result<Tensor> {
        if let Some(op) = self.host_op(x, (lo, hi)) {
            return x.contiguous()?.apply_op1_arc(op);
        }
        self.forward_general(x)?.clamp(lo, hi)
    }

    /// The depthwise or 1x1 kernel for this convolution on `x`, if it has one.
    fn host_op(
        &self,
        x: &Tensor,
        clamp: (f32, f32),
    ) -> Option<std::sync::Arc<Box<dyn candle_core::CustomOp1 + Send + Sync>>> {
        if !x.device().is_cpu() || x.dtype() != candle_core::DType::F32 {
            return None;
        }
        let (kind, weight, bias) = self.host.as_ref()?;
        let (weight, bias) = (weight.clone(), bias.clone());
        let op: Box<dyn candle_core::CustomOp1 + Send + Sync> = match kind {
            HostKernel::Depthwise => Box::new(Depthwise3x3 {
                weight,
                bias,
                stride: self.stride,
                clamp,
            }),
            HostKernel::Pointwise => Box::new(Pointwise {
                weight,
                bias,
                clamp,
            }),
        };
        Some(std::sync::Arc::new(op))
    }

    /// The convolution by the depthwise or 1x1 kernel, im2col or candle's grouped convolution.
    fn forward_general(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        if let Some(op) = self.host_op(x, (f32::NEG_INFINITY, f32::INFINITY)) {
            return x.contiguous()?.apply_op1_arc(op);
        }
        if self.groups == 1 {
            return super::im2col::conv2d(x, &self.weight, self.stride, self.padding)?
                .broadcast_add(&self.bias);
        }
        x.conv2d(&self.weight, self.padding, self.stride, 1, self.groups)?
            .broadcast_add(&self.bias)
    }

    /// [`FoldedConv::forward`] followed by `+ residual` and a ReLU where asked, in one pass
    /// over the output where the convolution runs by Winograd's algorithm.
    pub fn forward_epilogue(
        &self,
        x: &Tensor,
        residual: Option<&Tensor>,
        relu: bool,
    ) -> candle_core::Result<Tensor> {
        if let Some(filter) = &self.winograd
            && x.device().is_cpu()
            && x.dtype() == candle_core::DType::F32
        {
            return filter.forward(x, residual, relu);
        }
        let mut y = self.forward_general(x)?;
        if let Some(r) = residual {
            y = (y + r)?;
        }
        if relu { y.relu() } else { Ok(y) }
    }

    /// [`FoldedConv::forward`] with candle's own convolution, whatever the groups (the
    /// reference the depthwise kernel is tested against).
    pub fn forward_stock(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        x.conv2d(&self.weight, self.padding, self.stride, 1, self.groups)?
            .broadcast_add(&self.bias)
    }
}

/// Depthwise 3x3 convolution (one filter per channel) for frozen inference on the CPU: candle
/// runs a grouped convolution as one convolution per group, ~1000 tiny ones per MobileNetV2
/// block. Weights (C, 1, 3, 3) and bias (C) are constants of the op (no gradient); the output
/// is clamped to `clamp` in the same pass.
struct Depthwise3x3 {
    weight: HostValues,
    bias: HostValues,
    stride: usize,
    clamp: (f32, f32),
}

/// `out[j] += k in[j]` over the common length (vectorisable).
#[inline(always)]
fn axpy(out: &mut [f32], k: f32, input: &[f32]) {
    for (o, &v) in out.iter_mut().zip(input) {
        *o += k * v;
    }
}

/// One channel plane of [`Depthwise3x3`]: `src` (H, W) into `o` (Oh, Ow). Output column ox
/// reads input columns s ox - 1 ..= s ox + 1; the first output column alone has no left
/// neighbour, the right edge is where the input ends. Stride 2 reads de-interleaved rows
/// (even and odd columns), so every tap is a contiguous run.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn depthwise_plane(
    src: &[f32],
    (h, w): (usize, usize),
    o: &mut [f32],
    (oh, ow): (usize, usize),
    stride: usize,
    k: &[f32],
    bias: f32,
    (lo, hi): (f32, f32),
    halves: &mut [f32],
) {
    o.fill(bias);
    let (even, odd) = halves.split_at_mut(w.div_ceil(2));
    for oy in 0..oh {
        let orow = &mut o[oy * ow..(oy + 1) * ow];
        for dy in 0..3 {
            let iy = (oy * stride + dy) as isize - 1;
            if iy < 0 || iy >= h as isize {
                continue;
            }
            let row = &src[iy as usize * w..(iy as usize + 1) * w];
            let (k0, k1, k2) = (k[dy * 3], k[dy * 3 + 1], k[dy * 3 + 2]);
            if stride == 1 {
                // ix = ox - 1, ox, ox + 1.
                axpy(&mut orow[1..], k0, &row[..w - 1]);
                axpy(orow, k1, row);
                axpy(orow, k2, &row[1..]);
            } else {
                for (j, pair) in row.chunks(2).enumerate() {
                    even[j] = pair[0];
                    if let Some(&v) = pair.get(1) {
                        odd[j] = v;
                    }
                }
                // ix = 2 ox - 1 (odd[ox - 1]), 2 ox (even[ox]), 2 ox + 1 (odd[ox]).
                let odd_len = w / 2;
                axpy(&mut orow[1..], k0, &odd[..odd_len]);
                axpy(orow, k1, &even[..w.div_ceil(2)]);
                axpy(orow, k2, &odd[..odd_len]);
            }
        }
        for v in orow.iter_mut() {
            *v = v.clamp(lo, hi);
        }
    }
}

widest_simd!(depthwise_plane_simd => depthwise_plane(
    src: &[f32], hw: (usize, usize), o: &mut [f32], ohw: (usize, usize), stride: usize,
    k: &[f32], bias: f32, clamp: (f32, f32), halves: &mut [f32],
));

impl candle_core::CustomOp1 for Depthwise3x3 {
    fn name(&self) -> &'static str {
        "depthwise-3x3"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let (b, c, h, w) = layout.shape().dims4()?;
        let x = super::contiguous_f32(storage, layout, "depthwise conv", "input")?;
        if self.bias.len() != c {
            candle_core::bail!("depthwise conv: {c} channels, {} filters", self.bias.len());
        }
        let s = self.stride;
        if !(1..=2).contains(&s) {
            candle_core::bail!("depthwise conv: stride {s}, expected 1 or 2");
        }
        let (oh, ow) = ((h + 2 - 3) / s + 1, (w + 2 - 3) / s + 1);
        let mut out = vec![0.0f32; b * c * oh * ow];
        out.par_chunks_mut(oh * ow)
            .zip(x.par_chunks(h * w))
            .enumerate()
            .for_each_init(
                || vec![0.0f32; w + 1],
                |halves, (plane, (o, src))| {
                    let ch = plane % c;
                    depthwise_plane_simd(
                        src,
                        (h, w),
                        o,
                        (oh, ow),
                        s,
                        &self.weight[ch * 9..ch * 9 + 9],
                        self.bias[ch],
                        self.clamp,
                        halves,
                    );
                },
            );
        Ok((
            candle_core::CpuStorage::F32(out),
            candle_core::Shape::from((b, c, oh, ow)),
        ))
    }
}

/// A 1x1 stride-1 convolution for frozen inference on the CPU: per image one GEMM on the input
/// as it lies (no im2col copy), then the bias and the clamp in the same pass.
struct Pointwise {
    weight: HostValues,
    bias: HostValues,
    clamp: (f32, f32),
}

impl candle_core::CustomOp1 for Pointwise {
    fn name(&self) -> &'static str {
        "pointwise-conv"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let (b, ci, h, w) = layout.shape().dims4()?;
        let x = super::contiguous_f32(storage, layout, "pointwise conv", "input")?;
        let co = self.bias.len();
        if self.weight.len() != co * ci {
            candle_core::bail!(
                "pointwise conv: {ci} input channels, weights for {}",
                self.weight.len() / co.max(1)
            );
        }
        let hw = h * w;
        let (lo, hi) = self.clamp;
        let mut out = vec![0.0f32; b * co * hw];
        out.par_chunks_mut(co * hw)
            .zip(x.par_chunks(ci * hw))
            .for_each(|(o, image)| {
                super::im2col::gemm_into(
                    o,
                    false,
                    (co, hw, ci),
                    &self.weight,
                    (ci, 1),
                    image,
                    (hw, 1),
                );
                for (plane, &bias) in o.chunks_exact_mut(hw).zip(self.bias.iter()) {
                    for v in plane {
                        *v = (*v + bias).clamp(lo, hi);
                    }
                }
            });
        Ok((
            candle_core::CpuStorage::F32(out),
            candle_core::Shape::from((b, co, h, w)),
        ))
    }
}

/// How BatchNorm runs in a trainable forward.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BnMode {
    /// Batch statistics; the running statistics move towards them (PyTorch's `train()`).
    Train,
    /// Running statistics (PyTorch's `eval()`).
    Eval,
    /// Batch statistics, as in `Train`, but the running statistics become the plain average
    /// over batches: this is batch `k` (from 0), so running = (k running + batch) / (k + 1)
    /// (PyTorch's `momentum=None`). Batch 0 replaces them. Recomputing them this way over the
    /// train set with fixed weights is PreciseBN.
    Cumulative(usize),
}

impl BnMode {
    /// How far the running statistics move towards the batch's (running = (1 - m) running +
    /// m batch); `None` in eval mode, which normalises with them instead.
    fn running_momentum(self) -> Option<f64> {
        match self {
            BnMode::Train => Some(BN_MOMENTUM),
            BnMode::Cumulative(k) => Some(1.0 / (k as f64 + 1.0)),
            BnMode::Eval => None,
        }
    }
}

/// PyTorch's BatchNorm momentum: running = (1 - m) running + m batch.
pub const BN_MOMENTUM: f64 = 0.1;

/// A convolution (bias-free, groups 1) followed by BatchNorm in `mode`, on live parameters
/// (gradients reach `{conv}.weight`, `{bn}.weight` and `{bn}.bias`). In train mode the running
/// statistics are updated as PyTorch does: the unbiased batch variance (n / (n - 1)) with
/// momentum [`BN_MOMENTUM`]; in cumulative mode with momentum 1 / (k + 1).
pub fn conv_bn(
    params: &Params,
    conv: &str,
    bn: &str,
    x: &Tensor,
    stride: usize,
    padding: usize,
    mode: BnMode,
) -> candle_core::Result<Tensor> {
    let y = super::im2col::conv2d(x, params.get(&format!("{conv}.weight")), stride, padding)?;
    let p = |n: &str| params.get(&format!("{bn}.{n}"));
    match mode.running_momentum() {
        Some(momentum) => {
            let stats = super::im2col::BatchStats::default();
            let out = super::im2col::batch_norm_train(&y, p("weight"), p("bias"), BN_EPS, &stats)?;
            let (b, _, h, w) = y.dims4()?;
            let n = (b * h * w) as f64;
            let (mean, var) = stats
                .lock()
                .expect("stats lock")
                .take()
                .expect("a train-mode forward records its statistics");
            let device = y.device();
            let update = |name: &str, batch: Vec<f32>, correction: f64| {
                let var = params
                    .var(&format!("{bn}.{name}"))
                    .expect("BatchNorm running statistics are parameters");
                let batch = Tensor::from_vec(batch, var.dims(), device)?;
                let next =
                    ((var.as_tensor() * (1.0 - momentum))? + (batch * (momentum * correction))?)?;
                var.set(&next)
            };
            update("running_mean", mean, 1.0)?;
            update(
                "running_var",
                var,
                if n > 1.0 { n / (n - 1.0) } else { 1.0 },
            )?;
            Ok(out)
        }
        None => {
            let c = y.dim(1)?;
            let shape = (1, c, 1, 1);
            let scale = p("weight")
                .div(&p("running_var").detach().affine(1.0, BN_EPS)?.sqrt()?)?
                .reshape(shape)?;
            y.broadcast_sub(&p("running_mean").detach().reshape(shape)?)?
                .broadcast_mul(&scale)?
                .broadcast_add(&p("bias").reshape(shape)?)
        }
    }
}
