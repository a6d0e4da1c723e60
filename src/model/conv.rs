//! Convolutions with eval-mode BatchNorm folded in, shared by the CNN backbones.

use candle_core::Tensor;

use super::params::Params;

/// PyTorch's BatchNorm epsilon.
pub const BN_EPS: f64 = 1e-5;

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
        Ok(FoldedConv {
            weight,
            bias,
            stride,
            padding,
            groups,
        })
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        x.conv2d(&self.weight, self.padding, self.stride, 1, self.groups)?
            .broadcast_add(&self.bias)
    }
}
