//! ResNet-18 without its classifier (the human branch's frozen backbone), with torchvision's
//! parameter names, so `resnet18-*.pth` (or a safetensors export of it) loads directly:
//! `conv1.weight`, `bn1.{weight,bias,running_mean,running_var}`,
//! `layer{1..4}.{0,1}.{conv1,bn1,conv2,bn2}.*`, `layer{2..4}.0.downsample.{0,1}.*`; `fc.*` and
//! `num_batches_tracked` in a checkpoint are ignored.
//!
//! Input: images (B, 3, H, W) already normalised (ImageNet mean/std); output: the 512-d global
//! average pool per image. BatchNorm runs in eval mode (running statistics, eps 1e-5), folded
//! into the preceding convolution when the model is [`ResNet18::frozen`]: W' = W s,
//! b' = beta - mean s with s = gamma / sqrt(var + eps), so a frozen forward is convolutions,
//! additions and ReLUs only.

use candle_core::{Device, Tensor};

use super::ModelError;
use super::conv::{FoldedConv, bn_specs, conv_spec};
use super::params::{Init, Params};

/// (prefix, in channels, out channels, stride) of every basic block, in order.
fn blocks() -> Vec<(String, usize, usize, usize)> {
    let mut out = Vec::new();
    let mut c_in = 64;
    for (layer, c_out) in [(1, 64), (2, 128), (3, 256), (4, 512)] {
        for block in 0..2 {
            let stride = if layer > 1 && block == 0 { 2 } else { 1 };
            out.push((format!("layer{layer}.{block}"), c_in, c_out, stride));
            c_in = c_out;
        }
    }
    out
}

/// Every tensor of the backbone (name, shape, torchvision's initialisation).
pub fn parameter_specs() -> Vec<(String, Vec<usize>, Init)> {
    let mut specs = vec![conv_spec("conv1", [64, 3, 7, 7])];
    specs.extend(bn_specs("bn1", 64));
    for (prefix, c_in, c_out, stride) in blocks() {
        specs.push(conv_spec(&format!("{prefix}.conv1"), [c_out, c_in, 3, 3]));
        specs.extend(bn_specs(&format!("{prefix}.bn1"), c_out));
        specs.push(conv_spec(&format!("{prefix}.conv2"), [c_out, c_out, 3, 3]));
        specs.extend(bn_specs(&format!("{prefix}.bn2"), c_out));
        if stride != 1 || c_in != c_out {
            specs.push(conv_spec(
                &format!("{prefix}.downsample.0"),
                [c_out, c_in, 1, 1],
            ));
            specs.extend(bn_specs(&format!("{prefix}.downsample.1"), c_out));
        }
    }
    specs
}

/// The backbone: its tensors (trainable or not) and, once frozen, the folded convolutions.
#[derive(Clone, Debug)]
pub struct ResNet18 {
    pub params: Params,
    folded: Option<Vec<FoldedConv>>,
}

impl ResNet18 {
    /// Randomly initialised as torchvision does (seeded).
    pub fn new(seed: u64, device: &Device) -> Result<ResNet18, ModelError> {
        Ok(ResNet18 {
            params: Params::init(&parameter_specs(), seed, device)?,
            folded: None,
        })
    }

    /// Loads torchvision weights (`.pth`) or safetensors with the same names; a missing tensor
    /// or a wrong shape is an error naming it.
    pub fn load(path: &std::path::Path, device: &Device) -> Result<ResNet18, ModelError> {
        let model = ResNet18::new(0, device)?;
        model.params.load_file(path)?;
        Ok(model)
    }

    /// Number of scalars in convolution and BatchNorm affine weights (torchvision's
    /// `parameters()` without `fc`), excluding the running statistics.
    pub fn trainable_count(&self) -> usize {
        self.params
            .vars()
            .filter(|(n, _)| !n.ends_with("running_mean") && !n.ends_with("running_var"))
            .map(|(_, v)| v.elem_count())
            .sum()
    }

    /// Folds every BatchNorm into its convolution for eval-mode inference.
    pub fn frozen(mut self) -> Result<ResNet18, ModelError> {
        let fold = |conv: &str, bn: &str, stride: usize, padding: usize| {
            FoldedConv::new(&self.params, conv, bn, stride, padding, 1)
        };
        let mut convs = vec![fold("conv1", "bn1", 2, 3)?];
        for (prefix, c_in, c_out, stride) in blocks() {
            convs.push(fold(
                &format!("{prefix}.conv1"),
                &format!("{prefix}.bn1"),
                stride,
                1,
            )?);
            convs.push(fold(
                &format!("{prefix}.conv2"),
                &format!("{prefix}.bn2"),
                1,
                1,
            )?);
            if stride != 1 || c_in != c_out {
                convs.push(fold(
                    &format!("{prefix}.downsample.0"),
                    &format!("{prefix}.downsample.1"),
                    stride,
                    0,
                )?);
            }
        }
        self.folded = Some(convs);
        Ok(self)
    }

    /// Pooled features (B, 512) of normalised images (B, 3, H, W), BatchNorm in eval mode.
    pub fn forward(&self, images: &Tensor) -> Result<Tensor, ModelError> {
        let (_, c, h, w) = images.dims4()?;
        if c != 3 || h < 32 || w < 32 {
            return Err(ModelError::Input(format!(
                "images must be (B, 3, H >= 32, W >= 32), got {:?}",
                images.dims()
            )));
        }
        let owned;
        let convs = match &self.folded {
            Some(f) => f,
            None => {
                owned = self.clone().frozen()?.folded.expect("just folded");
                &owned
            }
        };
        let mut next = convs.iter();
        let mut conv = |x: &Tensor| -> candle_core::Result<Tensor> {
            next.next()
                .expect("one folded conv per convolution")
                .forward(x)
        };
        let x = conv(images)?.relu()?;
        // Max pool 3x3, stride 2, padding 1: after the ReLU every value is >= 0, so zero
        // padding never wins a window that holds a real value.
        let mut x = x
            .pad_with_zeros(2, 1, 1)?
            .pad_with_zeros(3, 1, 1)?
            .max_pool2d_with_stride(3, 2)?;
        for (_, c_in, c_out, stride) in blocks() {
            let y = conv(&x)?.relu()?;
            let y = conv(&y)?;
            let shortcut = if stride != 1 || c_in != c_out {
                conv(&x)?
            } else {
                x.clone()
            };
            x = (y + shortcut)?.relu()?;
        }
        Ok(x.mean(3)?.mean(2)?)
    }
}

/// ImageNet normalisation of RGB bytes (H, W, 3) resized (aspect squashed, bilinear) to
/// `size` x `size`: the tensor (3, size, size) the backbone reads.
pub fn preprocess(rgb: &[u8], width: u32, height: u32, size: u32) -> Result<Vec<f32>, ModelError> {
    let image = image::RgbImage::from_raw(width, height, rgb.to_vec()).ok_or_else(|| {
        ModelError::Input(format!(
            "colour buffer of {} bytes is not {width}x{height} RGB",
            rgb.len()
        ))
    })?;
    let resized =
        image::imageops::resize(&image, size, size, image::imageops::FilterType::Triangle);
    const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
    const STD: [f32; 3] = [0.229, 0.224, 0.225];
    let plane = (size * size) as usize;
    let mut out = vec![0.0f32; 3 * plane];
    for (i, p) in resized.pixels().enumerate() {
        for c in 0..3 {
            out[c * plane + i] = (f32::from(p[c]) / 255.0 - MEAN[c]) / STD[c];
        }
    }
    Ok(out)
}
