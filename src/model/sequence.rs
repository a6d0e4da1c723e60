//! A per-frame sequence classifier over frozen frame features: a (multi-layer, optionally
//! bidirectional) LSTM, then the human branch's head from reference.md section 1:
//!
//! ```python
//! class SequenceHead(nn.Module):        # f = feature size, h = hidden (128), classes = 8
//!     def __init__(self, f, h, layers, bidirectional, classes, p=0.7):
//!         super().__init__()
//!         self.lstm = nn.LSTM(f, h, layers, batch_first=True, bidirectional=bidirectional)
//!         self.head = nn.Sequential(nn.Dropout(p), nn.Linear(h * dirs, 64), nn.ReLU(),
//!                                   nn.Dropout(p), nn.Linear(64, classes))
//!     def forward(self, x):                               # x: (B, T, f)
//!         return self.head(self.lstm(x)[0])               # (B, T, classes) logits
//! ```
//!
//! Parameter names, shapes and gate order (input, forget, cell, output) are PyTorch's
//! (`lstm.weight_ih_l0`, `lstm.weight_hh_l0_reverse`, ..., `head.1.weight`, `head.4.bias`), so
//! its state dict loads. Padding is handled with a mask: a padded step leaves the state as it
//! was, so the reverse direction of a short sequence starts at its own last frame. Dropout
//! masks come from a seeded stream the caller passes, so training is reproducible.

use candle_core::{D, DType, Device, Tensor};
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::ModelError;
use super::lstm_scan::lstm_scan;
use super::params::{Init, Params};

/// Sizes of the sequence head. Defaults are the paper's human branch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SequenceHeadConfig {
    /// Features per frame (set from the frame model).
    pub input: usize,
    /// LSTM hidden size. Default 128 (the paper also tries 64 and 256).
    pub hidden: usize,
    /// Stacked LSTM layers. Default 1 (the paper tries 1-3).
    pub layers: usize,
    /// Run a second LSTM backwards in time and concatenate (offline labelling: each frame sees
    /// the whole episode). Default false, the paper's causal model.
    pub bidirectional: bool,
    /// Hidden units between the two head layers. Default 64.
    pub head_hidden: usize,
    /// Dropout probability of both head dropouts. Default 0.7.
    pub dropout: f64,
    /// Output classes. Default 8.
    pub classes: usize,
    /// Feed the LSTM each frame's features and their change from the previous frame,
    /// [x_t, x_t - x_(t-1)] (zero change at the first frame), so motion is an input rather
    /// than something the recurrence must learn to subtract. Default false (the paper's head).
    pub deltas: bool,
    /// Standardise the LSTM's input per feature with statistics of the training frames,
    /// kept with the weights as `input_norm.mean` and `input_norm.std` (and, with `deltas`,
    /// the changes by their own root mean square, `input_norm.delta_rms`), never trained: the
    /// frozen backbone's features (and their far smaller frame-to-frame changes) reach the
    /// LSTM at unit scale. Set by [`SequenceHead::set_input_norm`]; until then the identity.
    /// Default false (the paper's head takes raw features).
    pub standardize: bool,
}

impl Default for SequenceHeadConfig {
    fn default() -> SequenceHeadConfig {
        SequenceHeadConfig {
            input: 512,
            hidden: 128,
            layers: 1,
            bidirectional: false,
            head_hidden: 64,
            dropout: 0.7,
            classes: 8,
            deltas: false,
            standardize: false,
        }
    }
}

impl SequenceHeadConfig {
    pub fn validate(&self) -> Result<(), ModelError> {
        for (field, value) in [
            ("input", self.input),
            ("hidden", self.hidden),
            ("layers", self.layers),
            ("head_hidden", self.head_hidden),
            ("classes", self.classes),
        ] {
            if value == 0 {
                return Err(ModelError::Config {
                    field: format!("sequence.{field}"),
                    value: "0".into(),
                    expected: "a positive count".into(),
                });
            }
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(ModelError::Config {
                field: "sequence.dropout".into(),
                value: self.dropout.to_string(),
                expected: "a probability in [0, 1)".into(),
            });
        }
        Ok(())
    }

    fn directions(&self) -> usize {
        if self.bidirectional { 2 } else { 1 }
    }

    fn suffixes(&self) -> &'static [&'static str] {
        if self.bidirectional {
            &["", "_reverse"]
        } else {
            &[""]
        }
    }

    /// (name, shape, PyTorch's default initialisation) of every parameter.
    pub fn parameter_specs(&self) -> Vec<(String, Vec<usize>, Init)> {
        let h = self.hidden;
        let recurrent = Init::Uniform(1.0 / (h as f64).sqrt());
        let mut specs = Vec::new();
        for layer in 0..self.layers {
            let input = if layer == 0 {
                self.input * if self.deltas { 2 } else { 1 }
            } else {
                h * self.directions()
            };
            for suffix in self.suffixes() {
                let name = |what: &str| format!("lstm.{what}_l{layer}{suffix}");
                specs.push((name("weight_ih"), vec![4 * h, input], recurrent));
                specs.push((name("weight_hh"), vec![4 * h, h], recurrent));
                specs.push((name("bias_ih"), vec![4 * h], recurrent));
                specs.push((name("bias_hh"), vec![4 * h], recurrent));
            }
        }
        let linear = |fan_in: usize| Init::Uniform(1.0 / (fan_in as f64).sqrt());
        let (lstm_out, mid) = (h * self.directions(), self.head_hidden);
        specs.push((
            "head.1.weight".into(),
            vec![mid, lstm_out],
            linear(lstm_out),
        ));
        specs.push(("head.1.bias".into(), vec![mid], linear(lstm_out)));
        specs.push(("head.4.weight".into(), vec![self.classes, mid], linear(mid)));
        specs.push(("head.4.bias".into(), vec![self.classes], linear(mid)));
        if self.standardize {
            let f = self.input;
            specs.push((NORM_MEAN.into(), vec![f], Init::Zeros));
            specs.push((NORM_STD.into(), vec![f], Init::Constant(1.0)));
            if self.deltas {
                specs.push((NORM_DELTA_RMS.into(), vec![f], Init::Constant(1.0)));
            }
        }
        specs
    }
}

/// Names of the input standardisation's statistics (see `SequenceHeadConfig::standardize`).
pub const NORM_MEAN: &str = "input_norm.mean";
pub const NORM_STD: &str = "input_norm.std";
pub const NORM_DELTA_RMS: &str = "input_norm.delta_rms";

/// Per-feature statistics of training features for `SequenceHeadConfig::standardize`.
#[derive(Clone, Debug, PartialEq)]
pub struct InputNorm {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    /// Root mean square of the frame-to-frame changes (used with `deltas`).
    pub delta_rms: Vec<f32>,
}

impl InputNorm {
    /// A scale is never below this fraction of the features' mean scale: a feature (nearly)
    /// constant on the training frames is not blown up where it does vary.
    pub const FLOOR: f64 = 0.05;

    /// Statistics of `features` (row-major, frames x `dim`), where `sequence[k]` names the
    /// sequence frame k belongs to and consecutive frames of one sequence are consecutive
    /// rows: mean and (population) standard deviation per feature, and the root mean square
    /// of the change between consecutive frames of a sequence. Scales are floored at
    /// [`InputNorm::FLOOR`] times their mean over features. Sums are in f64.
    pub fn fit(features: &[f32], dim: usize, sequence: &[u32]) -> Result<InputNorm, ModelError> {
        let frames = sequence.len();
        if dim == 0 || frames == 0 || features.len() != frames * dim {
            return Err(ModelError::Input(format!(
                "input statistics: {} values for {frames} frames of {dim} features",
                features.len()
            )));
        }
        let row = |k: usize| &features[k * dim..(k + 1) * dim];
        let mut sum = vec![0f64; dim];
        let mut sum_sq = vec![0f64; dim];
        let mut delta_sq = vec![0f64; dim];
        let mut changes = 0usize;
        for k in 0..frames {
            for (j, &x) in row(k).iter().enumerate() {
                sum[j] += x as f64;
                sum_sq[j] += x as f64 * x as f64;
            }
            if k > 0 && sequence[k] == sequence[k - 1] {
                changes += 1;
                for (j, (&x, &p)) in row(k).iter().zip(row(k - 1)).enumerate() {
                    let d = x as f64 - p as f64;
                    delta_sq[j] += d * d;
                }
            }
        }
        let n = frames as f64;
        let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
        let std: Vec<f64> = (0..dim)
            .map(|j| (sum_sq[j] / n - mean[j] * mean[j]).max(0.0).sqrt())
            .collect();
        let rms: Vec<f64> = delta_sq
            .iter()
            .map(|s| (s / changes.max(1) as f64).sqrt())
            .collect();
        let floored = |v: Vec<f64>| -> Vec<f32> {
            let floor = Self::FLOOR * v.iter().sum::<f64>() / dim as f64;
            // All-constant features: unit scale (nothing to standardise).
            let floor = if floor > 0.0 { floor } else { 1.0 };
            v.into_iter().map(|s| s.max(floor) as f32).collect()
        };
        Ok(InputNorm {
            mean: mean.into_iter().map(|m| m as f32).collect(),
            std: floored(std),
            delta_rms: floored(rms),
        })
    }

    /// Statistics that pass the first `passed` features as they are (mean 0, scale 1) and
    /// standardise those after them with `rest`: an end-to-end backbone's output, which trains
    /// and so has no fixed statistics, followed by inputs that do not train.
    pub fn pass_then(passed: usize, rest: InputNorm) -> InputNorm {
        let join = |fill: f32, tail: Vec<f32>| {
            std::iter::repeat_n(fill, passed)
                .chain(tail)
                .collect::<Vec<f32>>()
        };
        InputNorm {
            mean: join(0.0, rest.mean),
            std: join(1.0, rest.std),
            delta_rms: join(1.0, rest.delta_rms),
        }
    }
}

/// `x W^T + b` over the last axis of (B, T, F), as one (B T, F) matrix product: one GEMM and a
/// plain weight gradient instead of B broadcast products whose gradients are then summed.
fn linear(x: &Tensor, w: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    let (batch, steps, f) = x.dims3()?;
    let out = w.dim(0)?;
    x.reshape((batch * steps, f))?
        .matmul(&w.t()?)?
        .broadcast_add(b)?
        .reshape((batch, steps, out))
}

/// [x_t, x_t - x_(t-1)] along the last axis of (B, T, F), the first step's change zero.
fn with_deltas(x: &Tensor) -> candle_core::Result<Tensor> {
    let t = x.dim(1)?;
    let previous = if t > 1 {
        Tensor::cat(&[&x.narrow(1, 0, 1)?, &x.narrow(1, 0, t - 1)?], 1)?
    } else {
        x.clone()
    };
    Tensor::cat(&[x, &(x - previous)?], D::Minus1)
}

/// How the recurrence runs; both are the same function.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RecurrencePath {
    /// ~20 stock candle ops per time step (any device).
    Stock,
    /// The fused CPU scan with its own backward ([`super::lstm_scan`]).
    Fused,
}

/// The model: configuration plus parameters.
#[derive(Clone, Debug)]
pub struct SequenceHead {
    pub config: SequenceHeadConfig,
    pub params: Params,
}

impl SequenceHead {
    /// A freshly initialised head (seeded, PyTorch's default initialisers).
    pub fn new(
        config: SequenceHeadConfig,
        seed: u64,
        device: &Device,
    ) -> Result<SequenceHead, ModelError> {
        config.validate()?;
        let params = Params::init(&config.parameter_specs(), seed, device)?;
        Ok(SequenceHead { config, params })
    }

    /// Stores the input standardisation's statistics (a head with `standardize`).
    pub fn set_input_norm(&self, norm: &InputNorm) -> Result<(), ModelError> {
        if !self.config.standardize {
            return Err(ModelError::Input(
                "the head does not standardise its input (standardize = false)".into(),
            ));
        }
        let mut parts = vec![(NORM_MEAN, &norm.mean), (NORM_STD, &norm.std)];
        if self.config.deltas {
            parts.push((NORM_DELTA_RMS, &norm.delta_rms));
        }
        for (name, values) in parts {
            if values.len() != self.config.input {
                return Err(ModelError::Input(format!(
                    "{name}: {} values, the head takes {}",
                    values.len(),
                    self.config.input
                )));
            }
            let var = self
                .params
                .var(name)
                .expect("standardize has its statistics");
            var.set(&Tensor::from_slice(values, values.len(), var.device())?)?;
        }
        Ok(())
    }

    /// Logits (B, T, classes) for features (B, T, input) with `mask` (B, T), 1 for real frames
    /// and 0 for padding. `dropout`: the training stream for the head's dropout masks (`None`:
    /// evaluation, no dropout).
    pub fn forward(
        &self,
        features: &Tensor,
        mask: &Tensor,
        dropout: Option<&mut dyn rand::RngCore>,
    ) -> Result<Tensor, ModelError> {
        let path = if features.device().is_cpu() {
            RecurrencePath::Fused
        } else {
            RecurrencePath::Stock
        };
        self.forward_with(features, mask, dropout, path)
    }

    /// [`SequenceHead::forward`] with the recurrence path chosen.
    pub fn forward_with(
        &self,
        features: &Tensor,
        mask: &Tensor,
        dropout: Option<&mut dyn rand::RngCore>,
        path: RecurrencePath,
    ) -> Result<Tensor, ModelError> {
        let (_, _, f) = features.dims3()?;
        if f != self.config.input {
            return Err(ModelError::Input(format!(
                "features have {f} values per frame, the head takes {}",
                self.config.input
            )));
        }
        let mut x = if self.config.deltas {
            with_deltas(features)?
        } else {
            features.clone()
        };
        if self.config.standardize {
            // Statistics, not parameters: detached, so no gradient reaches them and the
            // optimiser leaves them alone.
            let stat = |name: &str| self.params.get(name).detach();
            let (mut shift, mut scale) = (stat(NORM_MEAN), stat(NORM_STD));
            if self.config.deltas {
                // The change part is already centred (the difference of two frames).
                shift = Tensor::cat(&[&shift, &shift.zeros_like()?], 0)?;
                scale = Tensor::cat(&[&scale, &stat(NORM_DELTA_RMS)], 0)?;
            }
            x = x.broadcast_sub(&shift)?.broadcast_div(&scale)?;
        }
        for layer in 0..self.config.layers {
            let outputs = self
                .config
                .suffixes()
                .iter()
                .map(|suffix| self.direction(&x, mask, layer, suffix, path))
                .collect::<Result<Vec<_>, _>>()?;
            x = Tensor::cat(&outputs, D::Minus1)?;
        }
        let mut rng = dropout;
        let p = self.config.dropout;
        let mut drop = |t: Tensor| -> Result<Tensor, ModelError> {
            match rng.as_deref_mut() {
                Some(rng) if p > 0.0 => {
                    let keep = 1.0 - p;
                    let scale = (1.0 / keep) as f32;
                    let values: Vec<f32> = (0..t.elem_count())
                        .map(|_| {
                            if rng.random::<f64>() < keep {
                                scale
                            } else {
                                0.0
                            }
                        })
                        .collect();
                    let m = Tensor::from_vec(values, t.dims(), t.device())?;
                    Ok((t * m)?)
                }
                _ => Ok(t),
            }
        };
        let hidden = linear(
            &drop(x)?,
            self.params.get("head.1.weight"),
            self.params.get("head.1.bias"),
        )?
        .relu()?;
        Ok(linear(
            &drop(hidden)?,
            self.params.get("head.4.weight"),
            self.params.get("head.4.bias"),
        )?)
    }

    /// One direction of one layer: hidden states (B, T, hidden).
    fn direction(
        &self,
        x: &Tensor,
        mask: &Tensor,
        layer: usize,
        suffix: &str,
        path: RecurrencePath,
    ) -> Result<Tensor, ModelError> {
        let (b, t, _) = x.dims3()?;
        let h = self.config.hidden;
        let name = |what: &str| format!("lstm.{what}_l{layer}{suffix}");
        let w_ih = self.params.get(&name("weight_ih"));
        let w_hh_t = self.params.get(&name("weight_hh")).t()?;
        let bias = (self.params.get(&name("bias_ih")) + self.params.get(&name("bias_hh")))?;
        // The input part of every gate for all steps at once: (B, T, 4h). Frozen features (no
        // graph behind them) skip the input-gradient GEMM candle's matmul would compute.
        let xw = if x.track_op() || path == RecurrencePath::Stock {
            linear(x, w_ih, &bias)?
        } else {
            super::lstm_scan::frozen_input_linear(x, w_ih, &bias)?
        };
        let mask = mask.to_dtype(DType::F32)?;
        if path == RecurrencePath::Fused {
            let w_hh = self.params.get(&name("weight_hh"));
            return Ok(lstm_scan(&xw, w_hh, &mask, !suffix.is_empty())?);
        }
        let mut state_h = Tensor::zeros((b, h), DType::F32, x.device())?;
        let mut state_c = state_h.clone();
        let mut outputs: Vec<Option<Tensor>> = vec![None; t];
        let steps: Vec<usize> = if suffix.is_empty() {
            (0..t).collect()
        } else {
            (0..t).rev().collect()
        };
        for s in steps {
            let gates = (xw.narrow(1, s, 1)?.squeeze(1)? + state_h.matmul(&w_hh_t)?)?;
            let sig = candle_nn::ops::sigmoid(&gates)?;
            let i = sig.narrow(1, 0, h)?;
            let f = sig.narrow(1, h, h)?;
            let o = sig.narrow(1, 3 * h, h)?;
            let g = gates.narrow(1, 2 * h, h)?.tanh()?;
            let c_new = ((f * &state_c)? + (i * g)?)?;
            let h_new = (o * c_new.tanh()?)?;
            // Padded steps keep the state: s' = s + m (s_new - s).
            let m = mask.narrow(1, s, 1)?;
            state_c = (&state_c + (c_new - &state_c)?.broadcast_mul(&m)?)?;
            state_h = (&state_h + (h_new - &state_h)?.broadcast_mul(&m)?)?;
            outputs[s] = Some(state_h.clone());
        }
        let outputs: Vec<Tensor> = outputs
            .into_iter()
            .map(|o| o.expect("every step"))
            .collect();
        Ok(Tensor::stack(&outputs, 1)?)
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor};

    use super::{InputNorm, NORM_DELTA_RMS, NORM_MEAN, NORM_STD, SequenceHead, SequenceHeadConfig};

    /// The statistics of a hand-checked example: two sequences (frames 0-2 and 3-4) of two
    /// features, the second constant, so its scales are the floor.
    #[test]
    fn input_statistics_are_the_frames_mean_std_and_in_sequence_change() {
        let features = [1.0, 5.0, 2.0, 5.0, 4.0, 5.0, 0.0, 5.0, 3.0, 5.0];
        let norm = InputNorm::fit(&features, 2, &[7, 7, 7, 9, 9]).unwrap();
        // Feature 0: mean 2, variance (1 + 0 + 4 + 4 + 1) / 5 = 2.
        assert!((norm.mean[0] - 2.0).abs() < 1e-6 && (norm.mean[1] - 5.0).abs() < 1e-6);
        assert!((norm.std[0] - 2f32.sqrt()).abs() < 1e-6);
        // Changes within a sequence only: 1, 2 and 3 (not 4 -> 0 across sequences).
        let rms = ((1.0 + 4.0 + 9.0) / 3.0f32).sqrt();
        assert!((norm.delta_rms[0] - rms).abs() < 1e-6);
        // The constant feature: FLOOR x the mean scale over the two features.
        let floor = |s: f32| (InputNorm::FLOOR as f32) * s / 2.0;
        assert!((norm.std[1] - floor(2f32.sqrt())).abs() < 1e-6);
        assert!((norm.delta_rms[1] - floor(rms)).abs() < 1e-6);
        assert!(
            InputNorm::fit(&features, 2, &[7, 7]).is_err(),
            "frames x dim checked"
        );
    }

    /// A standardising head with `deltas` equals the same parameters fed
    /// [(x_t - mean) / std, (x_t - x_(t-1)) / delta_rms] by hand; its statistics get no
    /// gradient, and before they are set it is the plain head.
    #[test]
    fn a_standardising_head_sees_unit_scale_inputs_and_never_trains_its_statistics() {
        let device = Device::Cpu;
        let config = |input, deltas, standardize| SequenceHeadConfig {
            input,
            hidden: 5,
            deltas,
            standardize,
            ..SequenceHeadConfig::default()
        };
        let with = SequenceHead::new(config(3, true, true), 7, &device).unwrap();
        let plain = SequenceHead::new(config(3, true, false), 7, &device).unwrap();
        let by_hand = SequenceHead::new(config(6, false, false), 7, &device).unwrap();
        let (b, t) = (2, 4);
        let values: Vec<f32> = (0..b * t * 3)
            .map(|i| (i * i % 11) as f32 / 5.0 - 1.0 + (i % 3) as f32 * 4.0)
            .collect();
        let x = Tensor::from_vec(values.clone(), (b, t, 3), &device).unwrap();
        let mask = Tensor::ones((b, t), candle_core::DType::F32, &device).unwrap();
        let unset = with.forward(&x, &mask, None).unwrap();
        assert!(
            crate::model::max_abs_diff(&unset, &plain.forward(&x, &mask, None).unwrap()) < 1e-6
        );

        let norm = InputNorm {
            mean: vec![0.5, 4.0, 9.0],
            std: vec![2.0, 0.5, 4.0],
            delta_rms: vec![0.25, 1.0, 8.0],
        };
        with.set_input_norm(&norm).unwrap();
        assert!(
            plain.set_input_norm(&norm).is_err(),
            "only a standardising head"
        );
        let mut stacked = Vec::new();
        for s in 0..b {
            for k in 0..t {
                let at = |k: usize| &values[(s * t + k) * 3..(s * t + k + 1) * 3];
                stacked.extend((0..3).map(|j| (at(k)[j] - norm.mean[j]) / norm.std[j]));
                let previous = at(k.saturating_sub(1));
                stacked.extend((0..3).map(|j| (at(k)[j] - previous[j]) / norm.delta_rms[j]));
            }
        }
        let x2 = Tensor::from_vec(stacked, (b, t, 6), &device).unwrap();
        let a = with.forward(&x, &mask, None).unwrap();
        let c = by_hand.forward(&x2, &mask, None).unwrap();
        assert!(crate::model::max_abs_diff(&a, &c) < 1e-5);
        assert!(
            crate::model::max_abs_diff(&a, &unset) > 1e-3,
            "the statistics act"
        );

        let grads = a.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        for name in [NORM_MEAN, NORM_STD, NORM_DELTA_RMS] {
            assert!(
                grads.get(with.params.get(name)).is_none(),
                "{name} got a gradient"
            );
        }
        assert!(grads.get(with.params.get("lstm.weight_ih_l0")).is_some());
    }

    /// A head with `deltas` equals the same parameters fed [x_t, x_t - x_(t-1)] by hand.
    #[test]
    fn deltas_feed_each_frame_and_its_change() {
        let device = Device::Cpu;
        let config = |input, deltas| SequenceHeadConfig {
            input,
            hidden: 5,
            deltas,
            ..SequenceHeadConfig::default()
        };
        let with = SequenceHead::new(config(3, true), 7, &device).unwrap();
        let by_hand = SequenceHead::new(config(6, false), 7, &device).unwrap();
        let (b, t) = (2, 4);
        let values: Vec<f32> = (0..b * t * 3)
            .map(|i| (i * i % 11) as f32 / 5.0 - 1.0)
            .collect();
        let mut stacked = Vec::new();
        for s in 0..b {
            for k in 0..t {
                let at = |k: usize| &values[(s * t + k) * 3..(s * t + k + 1) * 3];
                stacked.extend_from_slice(at(k));
                let previous = at(k.saturating_sub(1));
                stacked.extend(at(k).iter().zip(previous).map(|(x, p)| x - p));
            }
        }
        let x = Tensor::from_vec(values, (b, t, 3), &device).unwrap();
        let x2 = Tensor::from_vec(stacked, (b, t, 6), &device).unwrap();
        let mask = Tensor::ones((b, t), candle_core::DType::F32, &device).unwrap();
        let a = with.forward(&x, &mask, None).unwrap();
        let c = by_hand.forward(&x2, &mask, None).unwrap();
        assert!(crate::model::max_abs_diff(&a, &c) < 1e-6);
        assert!(crate::model::max_abs(&a).unwrap() > 1e-3);
    }

    /// Passed features keep their values through the head's standardisation; the rest are
    /// standardised with the fitted statistics.
    #[test]
    fn pass_then_leaves_the_passed_features_alone_and_standardises_the_rest() {
        let fitted = InputNorm::fit(&[1.0, 3.0, 5.0], 1, &[0, 0, 0]).unwrap();
        let norm = InputNorm::pass_then(2, fitted.clone());
        assert_eq!(norm.mean, vec![0.0, 0.0, fitted.mean[0]]);
        assert_eq!(norm.std, vec![1.0, 1.0, fitted.std[0]]);
        assert_eq!(norm.delta_rms, vec![1.0, 1.0, fitted.delta_rms[0]]);
        let config = |standardize| SequenceHeadConfig {
            input: 3,
            hidden: 4,
            standardize,
            ..SequenceHeadConfig::default()
        };
        let plain = SequenceHead::new(config(false), 5, &Device::Cpu).unwrap();
        let with = SequenceHead::new(config(true), 5, &Device::Cpu).unwrap();
        with.set_input_norm(&norm).unwrap();
        let x = Tensor::new(&[[[0.5f32, -2.0, 3.0], [1.5, 0.25, 5.0]]], &Device::Cpu).unwrap();
        let mask = Tensor::ones((1, 2), candle_core::DType::F32, &Device::Cpu).unwrap();
        // By hand: the third feature standardised, the first two as they are.
        let (m, s) = (fitted.mean[0], fitted.std[0]);
        let by_hand = Tensor::new(
            &[[[0.5f32, -2.0, (3.0 - m) / s], [1.5, 0.25, (5.0 - m) / s]]],
            &Device::Cpu,
        )
        .unwrap();
        let a = with.forward(&x, &mask, None).unwrap();
        let b = plain.forward(&by_hand, &mask, None).unwrap();
        assert!(crate::model::max_abs_diff(&a, &b) < 1e-6);
    }
}
