//! A small CNN for end-to-end training with the human branch's head (synthetic-only
//! experiments where no pretrained backbone applies): four stride-2 convolutions
//! (5x5 then 3x3), each followed by BatchNorm and ReLU, then a global average pool.
//! Names: `conv{1..4}.weight`, `bn{1..4}.{weight,bias,running_mean,running_var}`.

use candle_core::{Device, Tensor};

use super::ModelError;
use super::conv::{BnMode, bn_specs, conv_bn, conv_spec};
use super::params::{Init, Params};

/// (in channels, out channels, kernel) per layer; every layer has stride 2 and padding k / 2.
pub const LAYERS: [(usize, usize, usize); 4] =
    [(3, 32, 5), (32, 64, 3), (64, 128, 3), (128, 256, 3)];

/// Features per image (the last layer's channels).
pub const FEATURES: usize = LAYERS[LAYERS.len() - 1].1;

/// Input side the small CNN is meant for when the config names none.
pub const DEFAULT_IMAGE_SIZE: u32 = 64;

pub fn parameter_specs() -> Vec<(String, Vec<usize>, Init)> {
    let mut specs = Vec::new();
    for (i, &(c_in, c_out, k)) in LAYERS.iter().enumerate() {
        specs.push(conv_spec(&format!("conv{}", i + 1), [c_out, c_in, k, k]));
        specs.extend(bn_specs(&format!("bn{}", i + 1), c_out));
    }
    specs
}

#[derive(Clone, Debug)]
pub struct SmallCnn {
    pub params: Params,
}

impl SmallCnn {
    /// Kaiming-normal convolutions (torchvision's), BatchNorm at weight 1 / bias 0; seeded.
    pub fn new(seed: u64, device: &Device) -> Result<SmallCnn, ModelError> {
        Ok(SmallCnn {
            params: Params::init(&parameter_specs(), seed, device)?,
        })
    }

    /// Pooled features (B, 256) of normalised images (B, 3, S, S).
    pub fn forward_t(&self, images: &Tensor, mode: BnMode) -> Result<Tensor, ModelError> {
        let (_, c, h, w) = images.dims4()?;
        if c != 3 || h < 16 || w < 16 {
            return Err(ModelError::Input(format!(
                "images must be (B, 3, H >= 16, W >= 16), got {:?}",
                images.dims()
            )));
        }
        let mut x = images.clone();
        for (i, &(_, _, k)) in LAYERS.iter().enumerate() {
            let (conv, bn) = (format!("conv{}", i + 1), format!("bn{}", i + 1));
            x = conv_bn(&self.params, &conv, &bn, &x, 2, k / 2, mode)?.relu()?;
        }
        Ok(x.mean(3)?.mean(2)?)
    }
}
