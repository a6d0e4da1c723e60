//! The robot branch's "Perceiver" exactly as the paper's code builds it (reference.md section 1),
//! with PyTorch's parameter names, so a state dict of this module loads directly:
//!
//! ```python
//! class Perceiver(nn.Module):  # c=10, d=512, latents=128, heads=8, hidden=256, classes=8
//!     def __init__(self, c, d, latents, heads, hidden, classes):
//!         super().__init__()
//!         self.input_proj = nn.Linear(c, d)
//!         self.latents = nn.Parameter(torch.randn(latents, d))
//!         self.cross_attn = nn.MultiheadAttention(d, heads, batch_first=True)
//!         self.head = nn.Sequential(nn.Linear(d, hidden), nn.ReLU(), nn.Linear(hidden, classes))
//!     def forward(self, x):                                  # x: (B, N, c) voxel tokens
//!         e = self.input_proj(x)
//!         q = self.latents.unsqueeze(0).expand(x.shape[0], -1, -1)
//!         o, _ = self.cross_attn(q, e, e)
//!         return self.head(o.mean(dim=1))                    # (B, classes) logits
//! ```
//!
//! Three exact ways to run it ([`AttentionPath`]). Nothing non-linear sits between `input_proj`
//! and the key/value projections, so keys and values are affine in the c raw channels: per head
//! h the logits are x_n . (A_kh^T q_hl) / sqrt(d_h) plus a term constant over tokens (which
//! softmax ignores: the key bias never matters), and the attention output is
//! A_vh (sum_n p_n x_n) + c_vh. The mean over latents commutes with everything after the
//! softmax, so the model needs the softmax-weighted mean of the raw tokens per (head, latent)
//! and nothing of size N x d.

use candle_core::{D, DType, Device, Tensor};

use super::ModelError;
use super::affine_attention::affine_attention;
use super::params::{Init, Params};

/// Sizes; defaults are the paper's.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PerceiverConfig {
    /// Channels per input token. Default 10 (the voxel channels); the motion variant adds 4.
    pub channels: usize,
    /// Token embedding and latent width. Default 512.
    pub width: usize,
    /// Learned latents. Default 128.
    pub latents: usize,
    /// Attention heads (must divide `width`). Default 8.
    pub heads: usize,
    /// Hidden units of the classifier head. Default 256.
    pub hidden: usize,
    /// Output classes. Default 8.
    pub classes: usize,
}

impl Default for PerceiverConfig {
    fn default() -> PerceiverConfig {
        PerceiverConfig {
            channels: 10,
            width: 512,
            latents: 128,
            heads: 8,
            hidden: 256,
            classes: 8,
        }
    }
}

impl PerceiverConfig {
    pub fn validate(&self) -> Result<(), ModelError> {
        let positive = [
            ("channels", self.channels),
            ("width", self.width),
            ("latents", self.latents),
            ("heads", self.heads),
            ("hidden", self.hidden),
            ("classes", self.classes),
        ];
        for (field, value) in positive {
            if value == 0 {
                return Err(ModelError::Config {
                    field: format!("model.{field}"),
                    value: value.to_string(),
                    expected: "a positive count".into(),
                });
            }
        }
        if !self.width.is_multiple_of(self.heads) {
            return Err(ModelError::Config {
                field: "model.heads".into(),
                value: self.heads.to_string(),
                expected: format!("a divisor of model.width = {}", self.width),
            });
        }
        Ok(())
    }

    /// (name, shape, PyTorch's default initialisation) of every parameter.
    pub fn parameter_specs(&self) -> Vec<(String, Vec<usize>, Init)> {
        let (c, d, h, k) = (self.channels, self.width, self.hidden, self.classes);
        let linear = |fan_in: usize| Init::Uniform(1.0 / (fan_in as f64).sqrt());
        vec![
            ("input_proj.weight".into(), vec![d, c], linear(c)),
            ("input_proj.bias".into(), vec![d], linear(c)),
            ("latents".into(), vec![self.latents, d], Init::Normal(1.0)),
            // nn.MultiheadAttention: xavier_uniform_ over the stacked (3d, d) matrix.
            (
                "cross_attn.in_proj_weight".into(),
                vec![3 * d, d],
                Init::Uniform((6.0 / (4 * d) as f64).sqrt()),
            ),
            ("cross_attn.in_proj_bias".into(), vec![3 * d], Init::Zeros),
            ("cross_attn.out_proj.weight".into(), vec![d, d], linear(d)),
            ("cross_attn.out_proj.bias".into(), vec![d], Init::Zeros),
            ("head.0.weight".into(), vec![h, d], linear(d)),
            ("head.0.bias".into(), vec![h], linear(d)),
            ("head.2.weight".into(), vec![k, h], linear(h)),
            ("head.2.bias".into(), vec![k], linear(h)),
        ]
    }
}

/// How the attention is evaluated; all three are the same function.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AttentionPath {
    /// Embed every token to `width`, project keys and values, attend: what PyTorch runs.
    Reference,
    /// The affine fold with stock candle ops (any device, autograd through the softmax).
    Folded,
    /// The affine fold with the fused CPU kernel and its own backward (the training path on CPU).
    Fused,
}

/// The model: configuration plus parameters.
#[derive(Clone, Debug)]
pub struct Perceiver {
    pub config: PerceiverConfig,
    pub params: Params,
}

/// Large negative logit for padded tokens in the stock-op paths.
const MASKED_LOGIT: f64 = -1e9;

impl Perceiver {
    /// A freshly initialised model (seeded, PyTorch's default initialisers).
    pub fn new(
        config: PerceiverConfig,
        seed: u64,
        device: &Device,
    ) -> Result<Perceiver, ModelError> {
        config.validate()?;
        let params = Params::init(&config.parameter_specs(), seed, device)?;
        Ok(Perceiver { config, params })
    }

    fn split_in_proj(&self) -> Result<[(Tensor, Tensor); 3], ModelError> {
        let d = self.config.width;
        let w = self.params.get("cross_attn.in_proj_weight");
        let b = self.params.get("cross_attn.in_proj_bias");
        let part = |i: usize| -> candle_core::Result<(Tensor, Tensor)> {
            Ok((w.narrow(0, i * d, d)?, b.narrow(0, i * d, d)?))
        };
        Ok([part(0)?, part(1)?, part(2)?])
    }

    /// Latent queries per head: (heads, latents, head_dim).
    fn queries(&self, w_q: &Tensor, b_q: &Tensor) -> candle_core::Result<Tensor> {
        let (l, h) = (self.config.latents, self.config.heads);
        let hd = self.config.width / h;
        self.params
            .get("latents")
            .matmul(&w_q.t()?)?
            .broadcast_add(b_q)?
            .reshape((l, h, hd))?
            .transpose(0, 1)?
            .contiguous()
    }

    /// Class logits (B, classes) for tokens (B, N, channels); `mask` (B, N) is 1 for real tokens
    /// and 0 for padding (`None`: all real). A sample needs at least one real token.
    pub fn forward(
        &self,
        tokens: &Tensor,
        mask: Option<&Tensor>,
        path: AttentionPath,
    ) -> Result<Tensor, ModelError> {
        let pooled = self.features(tokens, mask, path)?;
        let hidden = pooled
            .broadcast_matmul(&self.params.get("head.0.weight").t()?)?
            .broadcast_add(self.params.get("head.0.bias"))?
            .relu()?;
        Ok(hidden
            .broadcast_matmul(&self.params.get("head.2.weight").t()?)?
            .broadcast_add(self.params.get("head.2.bias"))?)
    }

    /// The latent-mean attention output (B, width) that the classifier head reads: the
    /// per-frame features a sequence head consumes.
    pub fn features(
        &self,
        tokens: &Tensor,
        mask: Option<&Tensor>,
        path: AttentionPath,
    ) -> Result<Tensor, ModelError> {
        let (b, n, c) = tokens.dims3()?;
        if c != self.config.channels {
            return Err(ModelError::Input(format!(
                "tokens have {c} channels, the model takes {}",
                self.config.channels
            )));
        }
        let pooled = match path {
            AttentionPath::Reference => self.pooled_reference(tokens, mask)?,
            AttentionPath::Folded | AttentionPath::Fused => {
                let ones;
                let mask = match mask {
                    Some(m) => m,
                    None => {
                        ones = Tensor::ones((b, n), DType::F32, tokens.device())?;
                        &ones
                    }
                };
                self.pooled_folded(tokens, mask, path == AttentionPath::Fused)?
            }
        };
        Ok(pooled)
    }

    /// The latent-mean attention output (B, width) the straightforward way.
    fn pooled_reference(
        &self,
        tokens: &Tensor,
        mask: Option<&Tensor>,
    ) -> Result<Tensor, ModelError> {
        let (b, n, _) = tokens.dims3()?;
        let (d, h) = (self.config.width, self.config.heads);
        let hd = d / h;
        let [(w_q, b_q), (w_k, b_k), (w_v, b_v)] = self.split_in_proj()?;
        let e = tokens
            .broadcast_matmul(&self.params.get("input_proj.weight").t()?)?
            .broadcast_add(self.params.get("input_proj.bias"))?;
        let heads = |w: &Tensor, bias: &Tensor| -> candle_core::Result<Tensor> {
            e.broadcast_matmul(&w.t()?)?
                .broadcast_add(bias)?
                .reshape((b, n, h, hd))?
                .transpose(1, 2)?
                .contiguous()
        };
        let k = heads(&w_k, &b_k)?;
        let v = heads(&w_v, &b_v)?;
        let q = self.queries(&w_q, &b_q)?.unsqueeze(0)?;
        let mut logits = q
            .broadcast_matmul(&k.transpose(2, 3)?.contiguous()?)?
            .affine(1.0 / (hd as f64).sqrt(), 0.0)?;
        if let Some(mask) = mask {
            let bias = mask
                .affine(-MASKED_LOGIT, MASKED_LOGIT)?
                .reshape((b, 1, 1, n))?;
            logits = logits.broadcast_add(&bias)?;
        }
        let attention = candle_nn::ops::softmax(&logits, D::Minus1)?;
        let o = attention
            .matmul(&v)?
            .transpose(1, 2)?
            .reshape((b, self.config.latents, d))?;
        let o = o
            .broadcast_matmul(&self.params.get("cross_attn.out_proj.weight").t()?)?
            .broadcast_add(self.params.get("cross_attn.out_proj.bias"))?;
        Ok(o.mean(1)?)
    }

    /// The same output through the affine fold (see the module docs).
    fn pooled_folded(
        &self,
        tokens: &Tensor,
        mask: &Tensor,
        fused: bool,
    ) -> Result<Tensor, ModelError> {
        let (b, n, c) = tokens.dims3()?;
        let (d, h, l) = (self.config.width, self.config.heads, self.config.latents);
        let hd = d / h;
        let [(w_q, b_q), (w_k, _), (w_v, b_v)] = self.split_in_proj()?;
        let w_e = self.params.get("input_proj.weight");
        let b_e = self.params.get("input_proj.bias");
        // Keys in token space: A_k = W_k W_e, (heads, head_dim, c).
        let a_k = w_k.matmul(w_e)?.reshape((h, hd, c))?;
        // Query columns g_(h,l) = A_kh^T q_hl / sqrt(head_dim): (c, heads * latents).
        let g = self
            .queries(&w_q, &b_q)?
            .matmul(&a_k)?
            .affine(1.0 / (hd as f64).sqrt(), 0.0)?
            .reshape((h * l, c))?
            .t()?
            .contiguous()?;
        let weighted = if fused {
            affine_attention(tokens, &g, mask)?
        } else {
            let bias = mask
                .affine(-MASKED_LOGIT, MASKED_LOGIT)?
                .reshape((b, n, 1))?;
            let logits = tokens.broadcast_matmul(&g)?.broadcast_add(&bias)?;
            let p = candle_nn::ops::softmax(&logits, 1)?;
            p.transpose(1, 2)?.contiguous()?.matmul(tokens)?
        };
        // Mean over latents of the softmax-weighted tokens: (B, heads, 1, c).
        let mean = weighted.reshape((b, h, l, c))?.mean_keepdim(2)?;
        // Values: A_v = W_v W_e (heads, head_dim, c); c_v = W_v b_e + b_v.
        let a_v = w_v.matmul(w_e)?.reshape((h, hd, c))?;
        let c_v = w_v.matmul(&b_e.unsqueeze(1)?)?.squeeze(1)?.add(&b_v)?;
        let o = mean
            .broadcast_matmul(&a_v.transpose(1, 2)?.contiguous()?)?
            .reshape((b, d))?
            .broadcast_add(&c_v)?;
        Ok(
            o.broadcast_matmul(&self.params.get("cross_attn.out_proj.weight").t()?)?
                .broadcast_add(self.params.get("cross_attn.out_proj.bias"))?,
        )
    }
}
