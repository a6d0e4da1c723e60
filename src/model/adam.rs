//! Adam exactly as PyTorch's `torch.optim.Adam` (weight decay added to the gradient, not
//! decoupled as in AdamW, which is what candle-nn ships), with its state exposed so a stopped
//! run resumes bit for bit.

use std::collections::BTreeMap;

use candle_core::{Tensor, Var, backprop::GradStore};

use super::ModelError;
use super::params::Params;

/// Hyperparameters. Defaults: the robot branch's (lr 1e-4, weight decay 1e-5), PyTorch's betas
/// (0.9, 0.999) and eps 1e-8.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    fn default() -> AdamConfig {
        AdamConfig {
            lr: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-5,
        }
    }
}

/// The optimiser and its moments, one pair per parameter, by parameter name.
pub struct Adam {
    pub config: AdamConfig,
    /// Learning rate in use (reduce-on-plateau lowers it).
    pub lr: f64,
    pub step: u64,
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
}

impl Adam {
    pub fn new(params: &Params, config: AdamConfig) -> Result<Adam, ModelError> {
        let vars: Vec<(String, Var)> = params.vars().map(|(k, v)| (k.clone(), v.clone())).collect();
        let zeros = |v: &Var| v.as_tensor().zeros_like();
        Ok(Adam {
            lr: config.lr,
            config,
            step: 0,
            m: vars
                .iter()
                .map(|(_, v)| zeros(v))
                .collect::<Result<_, _>>()?,
            v: vars
                .iter()
                .map(|(_, v)| zeros(v))
                .collect::<Result<_, _>>()?,
            vars,
        })
    }

    /// One update from the gradients of a backward pass; parameters without a gradient are
    /// left alone (their moments too), as in PyTorch.
    pub fn step(&mut self, grads: &GradStore) -> Result<(), ModelError> {
        self.step += 1;
        let c = &self.config;
        let t = self.step as i32;
        let bias1 = 1.0 - c.beta1.powi(t);
        let bias2 = 1.0 - c.beta2.powi(t);
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(grad) = grads.get(var.as_tensor()) else {
                continue;
            };
            let theta = var.as_tensor();
            if theta.device().is_cpu() && theta.dtype() == candle_core::DType::F32 {
                // One pass on host buffers: candle's element-wise ops would each allocate and,
                // above 64k elements, hand their work to a spinning thread pool (most of a
                // small model's step on two cores).
                let shape = theta.shape().clone();
                let host = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
                let (g, mut th) = (super::host_f32(grad)?, host(theta)?);
                let (mut m, mut v) = (host(&self.m[i])?, host(&self.v[i])?);
                let f = |x: f64| x as f32;
                let (wd, b1, b2) = (f(c.weight_decay), f(c.beta1), f(c.beta2));
                let (ob1, ob2) = (f(1.0 - c.beta1), f(1.0 - c.beta2));
                let (bias1, bias2, eps, lr) = (f(bias1), f(bias2), f(c.eps), f(self.lr));
                for k in 0..th.len() {
                    let grad = if wd != 0.0 { g[k] + th[k] * wd } else { g[k] };
                    m[k] = m[k] * b1 + grad * ob1;
                    v[k] = v[k] * b2 + grad * grad * ob2;
                    th[k] -= (m[k] / bias1) / ((v[k] / bias2).sqrt() + eps) * lr;
                }
                let device = theta.device();
                var.set(&Tensor::from_vec(th, shape.clone(), device)?)?;
                self.m[i] = Tensor::from_vec(m, shape.clone(), device)?;
                self.v[i] = Tensor::from_vec(v, shape, device)?;
                continue;
            }
            let grad = grad.detach();
            let grad = if c.weight_decay != 0.0 {
                (grad + theta.affine(c.weight_decay, 0.0)?)?
            } else {
                grad.clone()
            };
            let m = ((&self.m[i] * c.beta1)? + (&grad * (1.0 - c.beta1))?)?;
            let v = ((&self.v[i] * c.beta2)? + (grad.sqr()? * (1.0 - c.beta2))?)?;
            let denominator = ((&v / bias2)?.sqrt()? + c.eps)?;
            let update = ((&m / bias1)? / denominator)?;
            var.set(&(theta - (update * self.lr)?)?.detach())?;
            // Detached: otherwise each step's moments keep the previous step's graph alive and
            // memory grows without bound.
            self.m[i] = m.detach();
            self.v[i] = v.detach();
        }
        Ok(())
    }

    /// Moments by name (`m.NAME`, `v.NAME`), for checkpoints.
    pub fn state(&self) -> BTreeMap<String, Tensor> {
        let mut out = BTreeMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            out.insert(format!("m.{name}"), self.m[i].clone());
            out.insert(format!("v.{name}"), self.v[i].clone());
        }
        out
    }

    /// Restores moments written by [`Adam::state`], and the step count and learning rate.
    pub fn load_state(
        &mut self,
        state: &BTreeMap<String, Tensor>,
        step: u64,
        lr: f64,
        origin: &str,
    ) -> Result<(), ModelError> {
        for (i, (name, var)) in self.vars.iter().enumerate() {
            for (prefix, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let key = format!("{prefix}.{name}");
                let tensor = state.get(&key).ok_or_else(|| ModelError::Checkpoint {
                    path: origin.to_string(),
                    message: format!("missing optimiser tensor {key}"),
                })?;
                if tensor.dims() != var.dims() {
                    return Err(ModelError::Checkpoint {
                        path: origin.to_string(),
                        message: format!("optimiser tensor {key} has shape {:?}", tensor.dims()),
                    });
                }
                *slot = tensor.to_device(var.device())?;
            }
        }
        self.step = step;
        self.lr = lr;
        Ok(())
    }
}
