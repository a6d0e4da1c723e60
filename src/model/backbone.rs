//! The human branch's image backbones behind one type: frozen (pretrained MobileNetV2 or
//! ResNet-18, BatchNorm folded) or trained end to end with the head (ResNet-18 from scratch,
//! the small CNN).

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::ModelError;
use super::conv::BnMode;
use super::mobilenet::MobileNetV2;
use super::params::Params;
use super::resnet::ResNet18;
use super::small_cnn::SmallCnn;

/// How a frozen backbone's last feature map (B, C, h, w) becomes one vector per image.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Pool {
    /// The global average (C values): torchvision's and the paper's.
    #[default]
    Average,
    /// The global average, then the global maximum of each channel (2 C values). A hand a
    /// few cells wide of the map is a small share of the average; its strongest responses
    /// survive the maximum.
    AverageMax,
}

impl Pool {
    /// The name configs use.
    pub fn name(self) -> &'static str {
        match self {
            Pool::Average => "average",
            Pool::AverageMax => "average_max",
        }
    }

    /// Values per channel.
    pub fn factor(self) -> usize {
        match self {
            Pool::Average => 1,
            Pool::AverageMax => 2,
        }
    }

    /// (B, C, h, w) -> (B, C x [`Pool::factor`]).
    pub fn apply(self, map: &Tensor) -> candle_core::Result<Tensor> {
        let average = map.mean(3)?.mean(2)?;
        match self {
            Pool::Average => Ok(average),
            Pool::AverageMax => Tensor::cat(&[&average, &map.flatten_from(2)?.max(2)?], 1),
        }
    }
}

/// Normalised images (B, 3, S, S) -> pooled features (B, dim).
#[derive(Clone, Debug)]
pub enum Backbone {
    ResNet18(ResNet18),
    MobileNetV2(MobileNetV2),
    SmallCnn(SmallCnn),
}

impl Backbone {
    /// Features per image.
    pub fn dim(&self) -> usize {
        match self {
            Backbone::ResNet18(_) => 512,
            Backbone::MobileNetV2(_) => super::mobilenet::FEATURES,
            Backbone::SmallCnn(_) => super::small_cnn::FEATURES,
        }
    }

    /// Eval-mode features (BatchNorm from running statistics), no gradient needed.
    pub fn forward(&self, images: &Tensor) -> Result<Tensor, ModelError> {
        match self {
            Backbone::ResNet18(m) => m.forward(images),
            Backbone::MobileNetV2(m) => m.forward(images),
            Backbone::SmallCnn(m) => Ok(m.forward_t(images, BnMode::Eval)?.detach()),
        }
    }

    /// Eval-mode features pooled by `pool` ([`Backbone::dim`] x [`Pool::factor`] per image).
    /// Pools other than the average are for the frozen backbones.
    pub fn forward_pooled(&self, images: &Tensor, pool: Pool) -> Result<Tensor, ModelError> {
        let map = match (self, pool) {
            (_, Pool::Average) => return self.forward(images),
            (Backbone::ResNet18(m), _) => m.feature_map(images)?,
            (Backbone::MobileNetV2(m), _) => m.feature_map(images)?,
            (Backbone::SmallCnn(_), _) => {
                return Err(ModelError::Input(format!(
                    "pool {} is for the frozen backbones (resnet18, mobilenet_v2)",
                    pool.name()
                )));
            }
        };
        Ok(pool.apply(&map)?)
    }

    /// Features with live parameters, BatchNorm in `mode` (end-to-end training). MobileNetV2
    /// is a frozen feature extractor only.
    pub fn forward_t(&self, images: &Tensor, mode: BnMode) -> Result<Tensor, ModelError> {
        match self {
            Backbone::ResNet18(m) => m.forward_t(images, mode),
            Backbone::SmallCnn(m) => m.forward_t(images, mode),
            Backbone::MobileNetV2(_) => Err(ModelError::Input(
                "mobilenet_v2 is a frozen backbone; it is not trained end to end".into(),
            )),
        }
    }

    pub fn params(&self) -> &Params {
        match self {
            Backbone::ResNet18(m) => &m.params,
            Backbone::MobileNetV2(m) => &m.params,
            Backbone::SmallCnn(m) => &m.params,
        }
    }

    pub fn device(&self) -> &Device {
        self.params()
            .vars()
            .next()
            .map_or(&Device::Cpu, |(_, v)| v.device())
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor};

    use super::{Backbone, Pool};
    use crate::model::mobilenet::MobileNetV2;
    use crate::model::resnet::ResNet18;
    use crate::model::small_cnn::SmallCnn;

    /// Per image, each channel's mean then each channel's maximum over the map (B, C, h, w),
    /// by loops over its values.
    fn average_max_by_loops(map: &Tensor) -> Vec<Vec<f32>> {
        let (b, c, h, w) = map.dims4().unwrap();
        let values = map.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        (0..b)
            .map(|i| {
                let cell = |k: usize| &values[(i * c + k) * h * w..(i * c + k + 1) * h * w];
                let means = (0..c).map(|k| {
                    (cell(k).iter().map(|&v| f64::from(v)).sum::<f64>() / (h * w) as f64) as f32
                });
                let maxima = (0..c).map(|k| cell(k).iter().copied().fold(f32::MIN, f32::max));
                means.chain(maxima).collect()
            })
            .collect()
    }

    /// The average-max pool of both frozen backbones is [their own average-pooled forward |
    /// each channel's maximum of their last feature map], at a size whose map has 4 cells
    /// (ResNet-18, 64 px) and 6 (MobileNetV2, 96 x 64 px).
    #[test]
    fn average_max_pool_is_the_average_then_each_channels_maximum() {
        let device = Device::Cpu;
        let cases = [
            (
                Backbone::ResNet18(ResNet18::new(3, &device).unwrap().frozen().unwrap()),
                (64, 64),
            ),
            (
                Backbone::MobileNetV2(MobileNetV2::new(4, &device).unwrap()),
                (96, 64),
            ),
        ];
        for (backbone, (h, w)) in cases {
            let images = Tensor::randn(0f32, 1.0, (2, 3, h, w), &device).unwrap();
            let map = match &backbone {
                Backbone::ResNet18(m) => m.feature_map(&images).unwrap(),
                Backbone::MobileNetV2(m) => m.feature_map(&images).unwrap(),
                Backbone::SmallCnn(_) => unreachable!(),
            };
            assert_eq!(map.dims()[2] * map.dims()[3], h * w / 1024, "cells");
            let dim = backbone.dim();
            let pooled = backbone
                .forward_pooled(&images, Pool::AverageMax)
                .unwrap()
                .to_vec2::<f32>()
                .unwrap();
            let average = backbone.forward(&images).unwrap().to_vec2::<f32>().unwrap();
            let expected = average_max_by_loops(&map);
            for i in 0..2 {
                assert_eq!(pooled[i].len(), 2 * dim);
                assert_eq!(pooled[i][..dim], average[i][..], "the average block");
                for (k, (&got, &want)) in pooled[i].iter().zip(&expected[i]).enumerate() {
                    assert!(
                        (got - want).abs() <= 1e-5 * want.abs() + 1e-12,
                        "image {i} feature {k}: {got} vs {want}"
                    );
                }
                // The maximum differs from the mean somewhere: the map is not constant.
                let (mean, max) = pooled[i].split_at(dim);
                assert!(
                    (0..dim).any(|k| max[k] > mean[k] * 1.01 && max[k] > 0.0),
                    "{:?} / {:?}",
                    &mean[..4],
                    &max[..4]
                );
            }
            let plain = backbone.forward_pooled(&images, Pool::Average).unwrap();
            assert_eq!(plain.to_vec2::<f32>().unwrap(), average);
        }
        let cnn = Backbone::SmallCnn(SmallCnn::new(0, &device).unwrap());
        let images = Tensor::zeros((1, 3, 64, 64), candle_core::DType::F32, &device).unwrap();
        let error = cnn
            .forward_pooled(&images, Pool::AverageMax)
            .unwrap_err()
            .to_string();
        assert!(
            error.contains("pool average_max is for the frozen"),
            "{error}"
        );
    }
}
