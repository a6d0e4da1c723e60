//! The human branch's frozen image backbones behind one type.

use candle_core::{Device, Tensor};

use super::ModelError;
use super::mobilenet::MobileNetV2;
use super::resnet::ResNet18;

/// A frozen backbone: normalised images (B, 3, S, S) -> pooled features (B, dim).
#[derive(Clone, Debug)]
pub enum Backbone {
    ResNet18(ResNet18),
    MobileNetV2(MobileNetV2),
}

impl Backbone {
    /// Features per image.
    pub fn dim(&self) -> usize {
        match self {
            Backbone::ResNet18(_) => 512,
            Backbone::MobileNetV2(_) => super::mobilenet::FEATURES,
        }
    }

    pub fn forward(&self, images: &Tensor) -> Result<Tensor, ModelError> {
        match self {
            Backbone::ResNet18(m) => m.forward(images),
            Backbone::MobileNetV2(m) => m.forward(images),
        }
    }

    pub fn device(&self) -> &Device {
        let params = match self {
            Backbone::ResNet18(m) => &m.params,
            Backbone::MobileNetV2(m) => &m.params,
        };
        params
            .vars()
            .next()
            .map_or(&Device::Cpu, |(_, v)| v.device())
    }
}
