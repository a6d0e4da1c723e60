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
    #[serde(alias = "average-max")]
    AverageMax,
    /// The average over each cell of a 2 x 2 grid on the map (4 C values, channel-major:
    /// channel k's cells top-left, top-right, bottom-left, bottom-right), cells bounded as
    /// PyTorch's `adaptive_avg_pool2d` bounds them (on MobileNetV2's 7 x 7 map, rows and
    /// columns 0..4 and 3..7). Keeps where in the image a response is: a hand that moves a
    /// pixel or two shifts weight between cells, which the global average hides.
    #[serde(rename = "grid_2x2", alias = "grid-2x2")]
    Grid2x2,
}

impl crate::vocab::choice::Choice for Pool {
    const CHOICES: &'static [crate::vocab::choice::Named<Self>] = &[
        crate::vocab::choice::Named {
            value: Pool::Average,
            name: "average",
            aliases: &[],
            help: "The global average of each channel (the paper's)",
        },
        crate::vocab::choice::Named {
            value: Pool::AverageMax,
            name: "average_max",
            aliases: &["average-max"],
            help: "The global average, then each channel's maximum (twice the features)",
        },
        crate::vocab::choice::Named {
            value: Pool::Grid2x2,
            name: "grid_2x2",
            aliases: &["grid-2x2"],
            help: "The average over each cell of a 2 x 2 grid on the map (four times the features)",
        },
    ];
}

impl Pool {
    /// The name configs use.
    pub fn name(self) -> &'static str {
        crate::vocab::choice::Choice::choice_name(self)
    }

    /// Values per channel.
    pub fn factor(self) -> usize {
        match self {
            Pool::Average => 1,
            Pool::AverageMax => 2,
            Pool::Grid2x2 => 4,
        }
    }

    /// (B, C, h, w) -> (B, C x [`Pool::factor`]).
    pub fn apply(self, map: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Pool::Average => map.mean(3)?.mean(2),
            Pool::AverageMax => {
                Tensor::cat(&[&map.mean(3)?.mean(2)?, &map.flatten_from(2)?.max(2)?], 1)
            }
            Pool::Grid2x2 => {
                let (_, _, h, w) = map.dims4()?;
                let mut cells = Vec::with_capacity(4);
                // Row-major over the grid: top-left, top-right, bottom-left, bottom-right.
                for rows in adaptive_bounds(h, 2) {
                    let band = map.narrow(2, rows.0, rows.1 - rows.0)?;
                    for columns in adaptive_bounds(w, 2) {
                        let cell = band.narrow(3, columns.0, columns.1 - columns.0)?;
                        cells.push(cell.mean(3)?.mean(2)?.unsqueeze(2)?);
                    }
                }
                // (B, C, 4) -> (B, 4 C), channel-major.
                Tensor::cat(&cells, 2)?.flatten_from(1)
            }
        }
    }
}

/// PyTorch's adaptive pooling bounds: `cells` half-open ranges over `0..len`, cell i from
/// floor(i len / cells) to ceil((i + 1) len / cells), neighbours overlapping when `cells`
/// does not divide `len`.
fn adaptive_bounds(len: usize, cells: usize) -> Vec<(usize, usize)> {
    (0..cells)
        .map(|i| (i * len / cells, ((i + 1) * len).div_ceil(cells)))
        .collect()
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

    /// Per image, channel-major, the mean of each channel over the four cells of a 2 x 2 grid
    /// on the map (B, C, h, w), by loops, with the cell bounds computed in floating point
    /// (floor(i n / 2), ceil((i + 1) n / 2)).
    fn grid_by_loops(map: &Tensor) -> Vec<Vec<f32>> {
        let (b, c, h, w) = map.dims4().unwrap();
        let values = map.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let bounds = |n: usize, i: usize| {
            let n = n as f64;
            let i = i as f64;
            (
                (i * n / 2.0).floor() as usize,
                ((i + 1.0) * n / 2.0).ceil() as usize,
            )
        };
        let mut out = vec![Vec::new(); b];
        for (image, features) in out.iter_mut().enumerate() {
            for k in 0..c {
                for cell in 0..4 {
                    let (r0, r1) = bounds(h, cell / 2);
                    let (c0, c1) = bounds(w, cell % 2);
                    let mut sum = 0f64;
                    for r in r0..r1 {
                        for col in c0..c1 {
                            sum += f64::from(values[((image * c + k) * h + r) * w + col]);
                        }
                    }
                    features.push((sum / ((r1 - r0) * (c1 - c0)) as f64) as f32);
                }
            }
        }
        out
    }

    /// The 2 x 2 grid pool: a hand-computed 2 x 3 map; loops over random 7 x 7 (MobileNetV2's
    /// at 224 px, overlapping cells) and 3 x 5 maps; MobileNetV2's own `forward_pooled`.
    #[test]
    fn grid_pool_averages_each_cell_of_a_two_by_two_grid() {
        let device = Device::Cpu;
        // Rows 0..1 and 1..2; columns 0..2 and 1..3 (the middle column in both cells).
        let map = Tensor::new(&[[[[1f32, 2., 3.], [4., 5., 6.]]]], &device).unwrap();
        let pooled = Pool::Grid2x2.apply(&map).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(pooled, vec![vec![1.5, 2.5, 4.5, 5.5]]);
        for (h, w) in [(7, 7), (3, 5)] {
            let map = Tensor::randn(0f32, 1.0, (2, 3, h, w), &device).unwrap();
            let got = Pool::Grid2x2.apply(&map).unwrap().to_vec2::<f32>().unwrap();
            for (image, (got, want)) in got.iter().zip(grid_by_loops(&map)).enumerate() {
                assert_eq!(got.len(), 12);
                for (k, (&g, &w)) in got.iter().zip(&want).enumerate() {
                    assert!(
                        (g - w).abs() <= 1e-5,
                        "{h}x{w} image {image} feature {k}: {g} vs {w}"
                    );
                }
            }
        }
        let backbone = Backbone::MobileNetV2(MobileNetV2::new(4, &device).unwrap());
        let images = Tensor::randn(0f32, 1.0, (1, 3, 224, 224), &device).unwrap();
        let Backbone::MobileNetV2(m) = &backbone else {
            unreachable!()
        };
        let map = m.feature_map(&images).unwrap();
        assert_eq!(map.dims()[2..], [7, 7]);
        let got = backbone
            .forward_pooled(&images, Pool::Grid2x2)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let want = grid_by_loops(&map);
        assert_eq!(got[0].len(), 4 * backbone.dim());
        for (k, (&g, &w)) in got[0].iter().zip(&want[0]).enumerate() {
            assert!(
                (g - w).abs() <= 1e-5 * w.abs().max(1.0),
                "feature {k}: {g} vs {w}"
            );
        }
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
