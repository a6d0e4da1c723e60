//! The human branch's image backbones behind one type: frozen (pretrained MobileNetV2 or
//! ResNet-18, BatchNorm folded) or trained end to end with the head (ResNet-18 from scratch,
//! the small CNN).

use candle_core::{Device, Tensor};

use super::ModelError;
use super::conv::BnMode;
use super::mobilenet::MobileNetV2;
use super::params::Params;
use super::resnet::ResNet18;
use super::small_cnn::SmallCnn;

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
