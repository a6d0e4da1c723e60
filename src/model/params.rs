//! Named trainable parameters: seeded initialisation, PyTorch-style names, and checkpoints as
//! plain safetensors (or a PyTorch `.pth` state dict) checked tensor by tensor.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal, Uniform};

use super::ModelError;

/// How a parameter is initialised (PyTorch's defaults for the layer it belongs to).
#[derive(Clone, Copy, Debug)]
pub enum Init {
    /// U(-b, b).
    Uniform(f64),
    /// N(0, std^2).
    Normal(f64),
    Zeros,
    /// Every element the same (BatchNorm's weight and running variance start at 1).
    Constant(f64),
}

/// Parameters by name, in name order (so iteration, checkpoints and optimiser state are
/// deterministic).
#[derive(Clone, Debug, Default)]
pub struct Params {
    vars: BTreeMap<String, Var>,
}

impl Params {
    /// Parameters drawn from `specs` (name, shape, init) with one seeded stream, in the order
    /// given.
    pub fn init(
        specs: &[(String, Vec<usize>, Init)],
        seed: u64,
        device: &Device,
    ) -> Result<Params, ModelError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut vars = BTreeMap::new();
        for (name, shape, init) in specs {
            let count: usize = shape.iter().product();
            let values: Vec<f32> = match *init {
                Init::Uniform(bound) => {
                    let dist = Uniform::new_inclusive(-bound, bound).expect("finite bound");
                    (0..count).map(|_| dist.sample(&mut rng) as f32).collect()
                }
                Init::Normal(std) => (0..count)
                    .map(|_| {
                        let z: f64 = StandardNormal.sample(&mut rng);
                        (z * std) as f32
                    })
                    .collect(),
                Init::Zeros => vec![0.0; count],
                Init::Constant(v) => vec![v as f32; count],
            };
            let tensor = Tensor::from_vec(values, shape.as_slice(), device)?;
            vars.insert(name.clone(), Var::from_tensor(&tensor)?);
        }
        Ok(Params { vars })
    }

    pub fn get(&self, name: &str) -> &Tensor {
        self.vars
            .get(name)
            .unwrap_or_else(|| panic!("model bug: no parameter {name}"))
            .as_tensor()
    }

    /// The parameter itself (to update it in place), if present.
    pub fn var(&self, name: &str) -> Option<&Var> {
        self.vars.get(name)
    }

    /// One set over several models' parameters, each name prefixed by its part's prefix; the
    /// variables are shared (an update through either set is seen by both).
    pub fn merged(parts: &[(&str, &Params)]) -> Result<Params, ModelError> {
        let mut vars = BTreeMap::new();
        for (prefix, params) in parts {
            for (name, var) in &params.vars {
                let full = format!("{prefix}{name}");
                if vars.insert(full.clone(), var.clone()).is_some() {
                    return Err(ModelError::Input(format!("parameter {full} appears twice")));
                }
            }
        }
        Ok(Params { vars })
    }

    pub fn vars(&self) -> impl Iterator<Item = (&String, &Var)> {
        self.vars.iter()
    }

    /// Total number of scalar parameters.
    pub fn count(&self) -> usize {
        self.vars.values().map(|v| v.elem_count()).sum()
    }

    /// name -> tensor (detached copies).
    pub fn tensors(&self) -> BTreeMap<String, Tensor> {
        self.vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
            .collect()
    }

    /// Replaces every parameter from `source`; a missing tensor or a wrong shape is an error
    /// naming the tensor, and nothing is changed unless all of them fit.
    pub fn load_from(
        &self,
        source: &BTreeMap<String, Tensor>,
        origin: &str,
    ) -> Result<(), ModelError> {
        let mut staged = Vec::new();
        for (name, var) in &self.vars {
            let tensor = source.get(name).ok_or_else(|| ModelError::Checkpoint {
                path: origin.to_string(),
                message: format!("missing tensor {name} (shape {:?})", var.dims()),
            })?;
            if tensor.dims() != var.dims() {
                return Err(ModelError::Checkpoint {
                    path: origin.to_string(),
                    message: format!(
                        "tensor {name} has shape {:?}, the model expects {:?}",
                        tensor.dims(),
                        var.dims()
                    ),
                });
            }
            staged.push((var, tensor.to_dtype(DType::F32)?.to_device(var.device())?));
        }
        for (var, tensor) in staged {
            var.set(&tensor)?;
        }
        Ok(())
    }

    /// Loads a checkpoint file: safetensors, or a PyTorch `.pth`/`.pt` state dict (zip).
    pub fn load_file(&self, path: &Path) -> Result<(), ModelError> {
        let source = read_tensors(path, self.device())?;
        self.load_from(&source, &path.display().to_string())
    }

    /// The device the parameters live on (the CPU for a model without any).
    pub fn device(&self) -> &Device {
        self.vars
            .values()
            .next()
            .map_or(&Device::Cpu, |v| v.device())
    }

    /// Writes all parameters as safetensors (atomically).
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        save_tensors(&self.tensors(), path)
    }
}

/// Reads every tensor of a safetensors or PyTorch file.
pub fn read_tensors(path: &Path, device: &Device) -> Result<BTreeMap<String, Tensor>, ModelError> {
    let error = |e: candle_core::Error| ModelError::Checkpoint {
        path: path.display().to_string(),
        message: e.to_string(),
    };
    let is_torch = matches!(
        path.extension().and_then(|e| e.to_str()),
        Some("pth" | "pt" | "bin")
    );
    if !path.exists() {
        return Err(ModelError::Checkpoint {
            path: path.display().to_string(),
            message: "no such file".into(),
        });
    }
    let tensors = if is_torch {
        candle_core::pickle::read_all(path)
            .map_err(error)?
            .into_iter()
            .map(|(k, t)| t.to_device(device).map(|t| (k, t)))
            .collect::<candle_core::Result<BTreeMap<_, _>>>()
            .map_err(error)?
    } else {
        candle_core::safetensors::load(path, device)
            .map_err(error)?
            .into_iter()
            .collect()
    };
    Ok(tensors)
}

/// Writes tensors as safetensors through a temporary file and a rename.
pub fn save_tensors(tensors: &BTreeMap<String, Tensor>, path: &Path) -> Result<(), ModelError> {
    let file_name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let temporary = path.with_file_name(format!(".{file_name}.partial"));
    let map: std::collections::HashMap<String, Tensor> = tensors
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    candle_core::safetensors::save(&map, &temporary).map_err(|e| ModelError::Checkpoint {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    std::fs::rename(&temporary, path).map_err(|e| ModelError::Checkpoint {
        path: path.display().to_string(),
        message: e.to_string(),
    })
}
