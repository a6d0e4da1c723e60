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

use super::conv::{BnMode, FoldedConv, bn_specs, conv_bn, conv_spec};
use super::params::{Init, Params};
use super::{ModelError, Pool};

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
            if stride != 1 || c_in != c_out {
                convs.push(fold(
                    &format!("{prefix}.downsample.0"),
                    &format!("{prefix}.downsample.1"),
                    stride,
                    0,
                )?);
            }
            convs.push(fold(
                &format!("{prefix}.conv2"),
                &format!("{prefix}.bn2"),
                1,
                1,
            )?);
        }
        self.folded = Some(convs);
        Ok(self)
    }

    /// Pooled features (B, 512) of normalised images (B, 3, H, W), BatchNorm in eval mode:
    /// the global average of [`ResNet18::feature_map`].
    pub fn forward(&self, images: &Tensor) -> Result<Tensor, ModelError> {
        Ok(Pool::Average.apply(&self.feature_map(images)?)?)
    }

    /// `layer4`'s output (B, 512, H/32, W/32) before pooling, BatchNorm in eval mode.
    pub fn feature_map(&self, images: &Tensor) -> Result<Tensor, ModelError> {
        check_images(images)?;
        let owned;
        let convs = match &self.folded {
            Some(f) => f,
            None => {
                owned = self.clone().frozen()?.folded.expect("just folded");
                &owned
            }
        };
        let mut next = convs.iter();
        body(images, false, |x, _, after| {
            next.next()
                .expect("one folded conv per convolution")
                .forward_epilogue(x, after.residual, after.relu)
        })
    }

    /// Pooled features with live parameters (gradients reach every convolution and BatchNorm
    /// affine), BatchNorm in `mode`: the path of `--backbone resnet18-scratch`.
    pub fn forward_t(&self, images: &Tensor, mode: BnMode) -> Result<Tensor, ModelError> {
        check_images(images)?;
        let map = body(images, true, |x, c, after| {
            let y = conv_bn(&self.params, c.conv, c.bn, x, c.stride, c.padding, mode)?;
            let y = match after.residual {
                Some(r) => (y + r)?,
                None => y,
            };
            if after.relu { y.relu() } else { Ok(y) }
        })?;
        Ok(Pool::Average.apply(&map)?)
    }
}

fn check_images(images: &Tensor) -> Result<(), ModelError> {
    let (_, c, h, w) = images.dims4()?;
    if c != 3 || h < 32 || w < 32 {
        return Err(ModelError::Input(format!(
            "images must be (B, 3, H >= 32, W >= 32), got {:?}",
            images.dims()
        )));
    }
    Ok(())
}

/// The stem's max pool (3x3, stride 2, padding 1) of non-negative x as the maximum of nine
/// strided views, so it has a gradient (candle's pooling backward needs kernel = stride). Zero
/// padding is exact after the ReLU: every window holds a real value >= 0.
fn max_pool_3x3_s2_differentiable(x: &Tensor) -> candle_core::Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let (oh, ow) = ((h - 1) / 2 + 1, (w - 1) / 2 + 1);
    // Padded to 2 oh + 2 rows (>= h + 2), so each offset's strided view is a reshape.
    let padded = x
        .pad_with_zeros(2, 1, 2 * oh + 1 - h)?
        .pad_with_zeros(3, 1, 2 * ow + 1 - w)?;
    let mut out: Option<Tensor> = None;
    for dy in 0..3 {
        let rows = padded
            .narrow(2, dy, 2 * oh)?
            .reshape((b, c, oh, 2, 2 * ow + 2))?
            .narrow(3, 0, 1)?
            .squeeze(3)?;
        for dx in 0..3 {
            let view = rows
                .narrow(3, dx, 2 * ow)?
                .reshape((b, c, oh, ow, 2))?
                .narrow(4, 0, 1)?
                .squeeze(4)?;
            out = Some(match out {
                None => view,
                Some(m) => m.maximum(&view)?,
            });
        }
    }
    Ok(out.expect("nine views"))
}

/// The stem's max pool (3x3, stride 2, padding 1) in one pass for the frozen forward, where
/// the padded copies and candle's pooling cost a tenth of the network. Padding never wins: a
/// window always holds a real value.
struct MaxPool3x3S2;

impl candle_core::CustomOp1 for MaxPool3x3S2 {
    fn name(&self) -> &'static str {
        "max-pool-3x3-s2"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let (b, c, h, w) = layout.shape().dims4()?;
        let x = super::contiguous_f32(storage, layout, "max pool", "input")?;
        let (oh, ow) = ((h - 1) / 2 + 1, (w - 1) / 2 + 1);
        let mut out = vec![0.0f32; b * c * oh * ow];
        out.par_chunks_mut(oh * ow)
            .zip(x.par_chunks(h * w))
            .for_each(|(o, plane)| {
                // Per output row: the maximum over the window's rows, then over its columns.
                let mut rows = vec![f32::NEG_INFINITY; w];
                for (oy, orow) in o.chunks_exact_mut(ow).enumerate() {
                    rows.fill(f32::NEG_INFINITY);
                    for iy in (2 * oy).saturating_sub(1)..(2 * oy + 2).min(h) {
                        for (m, &v) in rows.iter_mut().zip(&plane[iy * w..(iy + 1) * w]) {
                            *m = m.max(v);
                        }
                    }
                    for (ox, ov) in orow.iter_mut().enumerate() {
                        let (lo, hi) = ((2 * ox).saturating_sub(1), (2 * ox + 2).min(w));
                        *ov = rows[lo..hi]
                            .iter()
                            .fold(f32::NEG_INFINITY, |a, &v| a.max(v));
                    }
                }
            });
        Ok((
            candle_core::CpuStorage::F32(out),
            candle_core::Shape::from((b, c, oh, ow)),
        ))
    }
}

/// One convolution + BatchNorm of the network, as [`body`] asks for it.
struct ConvRef<'a> {
    conv: &'a str,
    bn: &'a str,
    stride: usize,
    padding: usize,
}

/// What follows a convolution + BatchNorm: `+ residual`, then a ReLU, where given.
struct Epilogue<'a> {
    residual: Option<&'a Tensor>,
    relu: bool,
}

const RELU: Epilogue<'static> = Epilogue {
    residual: None,
    relu: true,
};

const NOTHING: Epilogue<'static> = Epilogue {
    residual: None,
    relu: false,
};

/// ResNet-18's topology: `conv` runs one convolution + BatchNorm (folded or live) and its
/// epilogue, in the order of [`ResNet18::frozen`]'s list; returns `layer4`'s output.
fn body(
    images: &Tensor,
    differentiable: bool,
    mut conv: impl FnMut(&Tensor, ConvRef<'_>, Epilogue<'_>) -> candle_core::Result<Tensor>,
) -> Result<Tensor, ModelError> {
    let stem = ConvRef {
        conv: "conv1",
        bn: "bn1",
        stride: 2,
        padding: 3,
    };
    let x = conv(images, stem, RELU)?;
    let mut x = if differentiable {
        max_pool_3x3_s2_differentiable(&x)?
    } else {
        x.apply_op1_no_bwd(&MaxPool3x3S2)?
    };
    for (prefix, c_in, c_out, stride) in blocks() {
        let names = |a: &str| format!("{prefix}.{a}");
        let (c1, b1, c2, b2) = (names("conv1"), names("bn1"), names("conv2"), names("bn2"));
        let y = conv(
            &x,
            ConvRef {
                conv: &c1,
                bn: &b1,
                stride,
                padding: 1,
            },
            RELU,
        )?;
        let shortcut = if stride != 1 || c_in != c_out {
            let (cd, bd) = (names("downsample.0"), names("downsample.1"));
            conv(
                &x,
                ConvRef {
                    conv: &cd,
                    bn: &bd,
                    stride,
                    padding: 0,
                },
                NOTHING,
            )?
        } else {
            x.clone()
        };
        x = conv(
            &y,
            ConvRef {
                conv: &c2,
                bn: &b2,
                stride: 1,
                padding: 1,
            },
            Epilogue {
                residual: Some(&shortcut),
                relu: true,
            },
        )?;
    }
    Ok(x)
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor};

    use super::{MaxPool3x3S2, max_pool_3x3_s2_differentiable};

    /// The one-pass pool against a brute-force window maximum (signed values: padding must
    /// never win) and against the differentiable pool (non-negative values), on odd and even
    /// sizes.
    #[test]
    fn frozen_max_pool_matches_the_window_maximum() {
        for (h, w) in [(7, 9), (8, 8), (5, 2)] {
            let n = 2 * 3 * h * w;
            let values: Vec<f32> = (0..n)
                .map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0)
                .collect();
            let x = Tensor::from_vec(values.clone(), (2, 3, h, w), &Device::Cpu).unwrap();
            let got = x.apply_op1_no_bwd(&MaxPool3x3S2).unwrap();
            let (oh, ow) = ((h - 1) / 2 + 1, (w - 1) / 2 + 1);
            assert_eq!(got.dims(), &[2, 3, oh, ow]);
            let got = got.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for plane in 0..6 {
                for oy in 0..oh {
                    for ox in 0..ow {
                        let mut best = f32::NEG_INFINITY;
                        for iy in (2 * oy) as isize - 1..=(2 * oy) as isize + 1 {
                            for ix in (2 * ox) as isize - 1..=(2 * ox) as isize + 1 {
                                if (0..h as isize).contains(&iy) && (0..w as isize).contains(&ix) {
                                    let at = plane * h * w + iy as usize * w + ix as usize;
                                    best = best.max(values[at]);
                                }
                            }
                        }
                        assert_eq!(
                            got[(plane * oh + oy) * ow + ox],
                            best,
                            "{h}x{w} ({oy}, {ox})"
                        );
                    }
                }
            }
            let relu = x.relu().unwrap();
            let a = relu.apply_op1_no_bwd(&MaxPool3x3S2).unwrap();
            let b = max_pool_3x3_s2_differentiable(&relu).unwrap();
            assert_eq!(crate::model::max_abs_diff(&a, &b), 0.0);
        }
    }
}
