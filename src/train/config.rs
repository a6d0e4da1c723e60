//! Training configuration: a TOML file (`--config FILE`) with every default stated, overridden
//! by command-line flags, validated with errors that name the field.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::TrainError;
use crate::data::index::IndexOptions;
use crate::data::{RobotInputs, SamplerKind, SplitConfig};
use crate::model::{AdamConfig, DeviceChoice, PerceiverConfig};

/// The optimisation loop. Defaults are the paper's robot branch where it states them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainSettings {
    /// Maximum epochs. Default 150.
    pub epochs: usize,
    /// Samples per optimiser step. Default 60.
    pub batch_size: usize,
    /// Default uniform.
    pub sampler: SamplerKind,
    /// Draws per epoch; `None` (default): one pass over the training samples.
    pub samples_per_epoch: Option<usize>,
    /// Validation samples per epoch, evenly spaced over the val split; `None` (default): all.
    pub val_samples: Option<usize>,
    pub optimizer: AdamConfig,
    /// Reduce-on-plateau: factor and patience (epochs without a better val loss). Default 0.5, 10.
    pub plateau_factor: f64,
    pub plateau_patience: usize,
    /// Early stopping patience (epochs); the best checkpoint is restored. Default 30.
    pub early_stopping_patience: usize,
    /// Seed of initialisation and sampling. Default 0.
    pub seed: u64,
    /// Default cpu.
    pub device: DeviceChoice,
}

impl Default for TrainSettings {
    fn default() -> TrainSettings {
        TrainSettings {
            epochs: 150,
            batch_size: 60,
            sampler: SamplerKind::Uniform,
            samples_per_epoch: None,
            val_samples: None,
            optimizer: AdamConfig::default(),
            plateau_factor: 0.5,
            plateau_patience: 10,
            early_stopping_patience: 30,
            seed: 0,
            device: DeviceChoice::Cpu,
        }
    }
}

/// Everything a robot-branch run needs besides the data roots.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    pub data: IndexOptions,
    pub split: SplitConfig,
    pub model: PerceiverConfig,
    pub inputs: RobotInputs,
    pub train: TrainSettings,
}

impl RobotConfig {
    pub fn load(path: &Path) -> Result<RobotConfig, TrainError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| TrainError::Config(format!("cannot read {}: {e}", path.display())))?;
        let config: RobotConfig = toml::from_str(&text)
            .map_err(|e| TrainError::Config(format!("{}: {e}", path.display())))?;
        Ok(config)
    }

    /// Checks every field; the model's channel count follows the input kind.
    pub fn validate(&mut self) -> Result<(), TrainError> {
        self.model.channels = self.inputs.input.channels();
        self.model
            .validate()
            .map_err(|e| TrainError::Config(e.to_string()))?;
        self.inputs
            .voxels
            .validate()
            .map_err(|e| TrainError::Config(format!("inputs.voxels: {e}")))?;
        let t = &self.train;
        let bad = |field: &str, value: String, expected: &str| {
            Err(TrainError::Config(format!(
                "train.{field} = {value}: expected {expected}"
            )))
        };
        if t.epochs == 0 {
            return bad("epochs", "0".into(), "at least 1");
        }
        if t.batch_size == 0 {
            return bad("batch_size", "0".into(), "at least 1");
        }
        if t.samples_per_epoch == Some(0) {
            return bad("samples_per_epoch", "0".into(), "at least 1 (or absent)");
        }
        if !(t.optimizer.lr > 0.0 && t.optimizer.lr.is_finite()) {
            return bad(
                "optimizer.lr",
                t.optimizer.lr.to_string(),
                "a positive learning rate",
            );
        }
        if !(t.plateau_factor > 0.0 && t.plateau_factor <= 1.0) {
            return bad(
                "plateau_factor",
                t.plateau_factor.to_string(),
                "a factor in (0, 1]",
            );
        }
        if let crate::data::RobotInput::Motion { frames_back: 0 } = self.inputs.input {
            return Err(TrainError::Config(
                "inputs.input.frames_back = 0: expected at least 1 frame".into(),
            ));
        }
        Ok(())
    }
}
