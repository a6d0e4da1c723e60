//! candle models of the two branches: the robot branch's Perceiver over voxel tokens
//! ([`perceiver`], with its fused attention kernel in [`affine_attention`]), the LSTM sequence
//! head over frozen per-frame features ([`sequence`]), named parameters and
//! checkpoints ([`params`]), the optimiser ([`adam`]), and device selection. Models take tensors
//! and return logits; batches come from `data`, losses and loops live in `train`.
//!
//! Only differentiable ops are used in anything trained: candle's fused `softmax_last_dim`,
//! `layer_norm` and `rms_norm` have no backward (gradients would be silently missing), so the
//! models call `candle_nn::ops::softmax` and the tests check that every parameter gets a
//! gradient.

#[macro_use]
mod simd;

pub mod adam;
pub mod affine_attention;
pub mod backbone;
pub mod conv;
pub mod im2col;
pub mod lstm_scan;
pub mod mobilenet;
pub mod params;
pub mod perceiver;
pub mod resnet;
pub mod sequence;
pub mod small_cnn;
pub mod winograd;

pub use adam::{Adam, AdamConfig};
pub use backbone::{Backbone, Pool};
pub use params::{Init, Params};
pub use perceiver::{AttentionPath, Perceiver, PerceiverConfig};
pub use sequence::{InputNorm, RecurrencePath, SequenceHead, SequenceHeadConfig};

use candle_core::Device;

/// A tensor's f32 values on the host for a custom op's backward: borrowed from its CPU storage
/// when that is contiguous f32, copied otherwise (`to_vec1` would copy every time).
pub(crate) enum HostF32<'a> {
    Borrowed(candle_core::StorageRef<'a>, std::ops::Range<usize>),
    Owned(Vec<f32>),
}

impl std::ops::Deref for HostF32<'_> {
    type Target = [f32];

    fn deref(&self) -> &[f32] {
        match self {
            HostF32::Borrowed(storage, range) => match &**storage {
                candle_core::Storage::Cpu(cpu) => {
                    &cpu.as_slice::<f32>().expect("checked in host_f32")[range.clone()]
                }
                _ => unreachable!("host_f32 borrows CPU storage only"),
            },
            HostF32::Owned(values) => values,
        }
    }
}

/// See [`HostF32`].
pub(crate) fn host_f32(t: &candle_core::Tensor) -> candle_core::Result<HostF32<'_>> {
    let (storage, layout) = t.storage_and_layout();
    if let candle_core::Storage::Cpu(cpu) = &*storage
        && cpu.as_slice::<f32>().is_ok()
        && let Some((start, end)) = layout.contiguous_offsets()
    {
        return Ok(HostF32::Borrowed(storage, start..end));
    }
    drop(storage);
    Ok(HostF32::Owned(t.flatten_all()?.to_vec1::<f32>()?))
}

/// Largest absolute element of an f32 tensor (0 for an empty one): how far a result is from
/// zero, or, of a difference, from another.
pub fn max_abs(t: &candle_core::Tensor) -> candle_core::Result<f32> {
    if t.elem_count() == 0 {
        return Ok(0.0);
    }
    t.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()
}

/// Largest absolute element difference of two tensors of one shape (for unit tests).
#[cfg(test)]
pub(crate) fn max_abs_diff(a: &candle_core::Tensor, b: &candle_core::Tensor) -> f32 {
    max_abs(&(a - b).unwrap()).unwrap()
}

/// The f32 data of a custom op's contiguous input, or an error naming the op and the input.
pub(crate) fn contiguous_f32<'a>(
    storage: &'a candle_core::CpuStorage,
    layout: &candle_core::Layout,
    op: &str,
    what: &str,
) -> candle_core::Result<&'a [f32]> {
    let data = storage.as_slice::<f32>()?;
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("{op}: {what} must be contiguous"),
    }
}

/// Why a model could not be built, loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("{field} = {value}: expected {expected}")]
    Config {
        field: String,
        value: String,
        expected: String,
    },
    #[error("checkpoint {path}: {message}")]
    Checkpoint { path: String, message: String },
    #[error("model input: {0}")]
    Input(String),
    #[error("{0}")]
    Device(String),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// Where tensors live.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    #[default]
    Cpu,
    /// The first NVIDIA GPU (needs the `cuda` cargo feature).
    Cuda,
}

impl crate::vocab::choice::Choice for DeviceChoice {
    const CHOICES: &'static [crate::vocab::choice::Named<Self>] = &[
        crate::vocab::choice::Named {
            value: DeviceChoice::Cpu,
            name: "cpu",
            aliases: &[],
            help: "The CPU (the default)",
        },
        crate::vocab::choice::Named {
            value: DeviceChoice::Cuda,
            name: "cuda",
            aliases: &[],
            help: "The first NVIDIA GPU (needs a build with --features cuda)",
        },
    ];
}

impl DeviceChoice {
    pub fn device(self) -> Result<Device, ModelError> {
        match self {
            DeviceChoice::Cpu => Ok(Device::Cpu),
            DeviceChoice::Cuda if cfg!(feature = "cuda") => Device::new_cuda(0)
                .map_err(|e| ModelError::Device(format!("cannot open CUDA device 0: {e}"))),
            DeviceChoice::Cuda => Err(ModelError::Device(
                "this alignsim was built without CUDA; rebuild with `--features cuda`".into(),
            )),
        }
    }

    /// The attention path that is fastest on this device (the fused kernel is CPU-only).
    pub fn training_path(self) -> AttentionPath {
        match self {
            DeviceChoice::Cpu => AttentionPath::Fused,
            DeviceChoice::Cuda => AttentionPath::Folded,
        }
    }
}
