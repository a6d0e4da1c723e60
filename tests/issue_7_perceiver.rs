//! Issue 7: the paper-exact Perceiver. Its three attention paths (straightforward, folded with
//! stock ops, fused kernel) are one function: same logits and same gradients for every
//! parameter, every parameter gets a gradient, and PyTorch-named checkpoints load.

use crate::common;

use alignsim::model::{AttentionPath, Perceiver, PerceiverConfig};
use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random_tokens(b: usize, n: usize, c: usize, seed: u64) -> Tensor {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let values: Vec<f32> = (0..b * n * c)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    Tensor::from_vec(values, (b, n, c), &Device::Cpu).unwrap()
}

fn small() -> PerceiverConfig {
    PerceiverConfig {
        width: 64,
        latents: 16,
        heads: 4,
        hidden: 32,
        ..PerceiverConfig::default()
    }
}

fn max_abs(t: &Tensor) -> f32 {
    alignsim::model::max_abs(t).unwrap()
}

/// max |a - b| / max |b|.
fn relative(a: &Tensor, b: &Tensor) -> f32 {
    max_abs(&(a - b).unwrap()) / max_abs(b).max(1e-30)
}

/// Logits and every parameter's gradient of a fixed random linear loss.
fn run(
    model: &Perceiver,
    tokens: &Tensor,
    mask: Option<&Tensor>,
    path: AttentionPath,
) -> (Tensor, Vec<(String, Tensor)>) {
    let logits = model.forward(tokens, mask, path).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let (b, k) = logits.dims2().unwrap();
    let w: Vec<f32> = (0..b * k).map(|_| rng.random_range(-1.0..1.0)).collect();
    let w = Tensor::from_vec(w, (b, k), &Device::Cpu).unwrap();
    let loss = (&logits * &w).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    let per_param = model
        .params
        .vars()
        .map(|(name, var)| {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{path:?}: no gradient for {name}"))
                .clone();
            (name.clone(), g)
        })
        .collect();
    (logits, per_param)
}

fn check_paths_agree(config: PerceiverConfig, b: usize, n: usize, masked: bool) {
    let model = Perceiver::new(config.clone(), 7, &Device::Cpu).unwrap();
    let tokens = random_tokens(b, n, config.channels, 3);
    let mask = masked.then(|| {
        // Sample i keeps its first n - 7 i tokens.
        let values: Vec<f32> = (0..b * n)
            .map(|k| if k % n < n - 7 * (k / n) { 1.0 } else { 0.0 })
            .collect();
        Tensor::from_vec(values, (b, n), &Device::Cpu).unwrap()
    });
    let (reference_logits, reference_grads) =
        run(&model, &tokens, mask.as_ref(), AttentionPath::Reference);
    for path in [AttentionPath::Folded, AttentionPath::Fused] {
        let (logits, grads) = run(&model, &tokens, mask.as_ref(), path);
        let r = relative(&logits, &reference_logits);
        assert!(r < 1e-4, "{path:?}: logits differ by {r} (relative)");
        for ((name, g), (_, g_ref)) in grads.iter().zip(&reference_grads) {
            let r = relative(g, g_ref);
            assert!(
                r < 1e-4,
                "{path:?}: gradient of {name} differs by {r} (relative)"
            );
        }
    }
}

#[test]
fn fast_paths_match_the_straightforward_model_in_values_and_gradients() {
    check_paths_agree(small(), 3, 300, false);
}

#[test]
fn fast_paths_match_with_padding_masks() {
    check_paths_agree(small(), 3, 120, true);
}

#[test]
fn paper_sized_model_paths_agree_and_count_1_26_m_parameters() {
    let config = PerceiverConfig::default();
    let model = Perceiver::new(config.clone(), 1, &Device::Cpu).unwrap();
    // PyTorch: sum(p.numel() for p in Perceiver(10, 512, 128, 8, 256, 8).parameters())
    assert_eq!(model.params.count(), 1_255_176);
    check_paths_agree(config, 2, 64, false);
}

#[test]
fn every_parameter_receives_a_non_zero_gradient() {
    let model = Perceiver::new(small(), 5, &Device::Cpu).unwrap();
    let tokens = random_tokens(2, 50, 10, 4);
    for path in [
        AttentionPath::Reference,
        AttentionPath::Folded,
        AttentionPath::Fused,
    ] {
        let (_, grads) = run(&model, &tokens, None, path);
        assert_eq!(grads.len(), 11);
        for (name, g) in grads {
            assert!(
                max_abs(&g) > 0.0,
                "{path:?}: gradient of {name} is all zeros"
            );
        }
    }
}

#[test]
fn key_bias_is_inert_as_the_fold_predicts() {
    // Softmax ignores a per-query constant: the key bias cannot change the output.
    let model = Perceiver::new(small(), 5, &Device::Cpu).unwrap();
    let tokens = random_tokens(2, 40, 10, 8);
    let before = model
        .forward(&tokens, None, AttentionPath::Reference)
        .unwrap();
    let bias = model.params.get("cross_attn.in_proj_bias");
    let d = 64;
    let mut values = bias.to_vec1::<f32>().unwrap();
    for v in &mut values[d..2 * d] {
        *v += 3.0;
    }
    let var = model
        .params
        .vars()
        .find(|(n, _)| *n == "cross_attn.in_proj_bias")
        .unwrap()
        .1;
    var.set(&Tensor::new(values, &Device::Cpu).unwrap())
        .unwrap();
    let after = model
        .forward(&tokens, None, AttentionPath::Reference)
        .unwrap();
    assert!(relative(&after, &before) < 1e-5);
}

#[test]
fn a_sample_with_no_real_tokens_gives_finite_logits_on_the_fused_path() {
    let model = Perceiver::new(small(), 5, &Device::Cpu).unwrap();
    let tokens = random_tokens(1, 10, 10, 8);
    let mask = Tensor::zeros((1, 10), DType::F32, &Device::Cpu).unwrap();
    let logits = model
        .forward(&tokens, Some(&mask), AttentionPath::Fused)
        .unwrap();
    assert!(
        logits.to_vec2::<f32>().unwrap()[0]
            .iter()
            .all(|v| v.is_finite())
    );
}

#[test]
fn adam_matches_pytorch_and_keeps_no_graph_between_steps() {
    use alignsim::model::{Adam, AdamConfig, Init, Params};
    // torch.optim.Adam([p], lr=0.1, weight_decay=0.1) with p = 1 and loss = 0.5 p^2 * 0 + 0.5 p:
    // gradient 0.5, plus weight decay 0.1 * 1 = 0.6; the first step moves by lr: p = 0.9.
    // Second step (gradient 0.5 + 0.09): p = 0.8000000..., as PyTorch prints 0.8000.
    let params = Params::init(&[("p".into(), vec![1], Init::Zeros)], 0, &Device::Cpu).unwrap();
    let var = params.vars().next().unwrap().1.clone();
    var.set(&Tensor::new(&[1.0f32], &Device::Cpu).unwrap())
        .unwrap();
    let config = AdamConfig {
        lr: 0.1,
        weight_decay: 0.1,
        ..AdamConfig::default()
    };
    let mut adam = Adam::new(&params, config).unwrap();
    let mut values = Vec::new();
    for _ in 0..2 {
        let loss = (var.as_tensor() * 0.5).unwrap().sum_all().unwrap();
        adam.step(&loss.backward().unwrap()).unwrap();
        values.push(var.as_tensor().to_vec1::<f32>().unwrap()[0]);
    }
    assert!((values[0] - 0.9).abs() < 1e-6, "{values:?}");
    assert!((values[1] - 0.8).abs() < 1e-4, "{values:?}");
    // Moments carry no autograd history (a history would grow memory every step).
    for (name, tensor) in adam.state() {
        assert!(!tensor.track_op(), "{name} keeps a graph");
    }
}

#[test]
fn pytorch_named_safetensors_load_and_bad_checkpoints_name_the_tensor() {
    let dir = std::env::temp_dir().join(format!("alignsim-ckpt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let model = Perceiver::new(small(), 1, &Device::Cpu).unwrap();
    // A state dict as `safetensors.torch.save_file(model.state_dict(), path)` writes it.
    let path = dir.join("state_dict.safetensors");
    model.params.save(&path).unwrap();
    let other = Perceiver::new(small(), 2, &Device::Cpu).unwrap();
    let tokens = random_tokens(2, 30, 10, 1);
    let a = model.forward(&tokens, None, AttentionPath::Fused).unwrap();
    assert!(
        relative(
            &other.forward(&tokens, None, AttentionPath::Fused).unwrap(),
            &a
        ) > 1e-3
    );
    other.params.load_file(&path).unwrap();
    assert_eq!(
        relative(
            &other.forward(&tokens, None, AttentionPath::Fused).unwrap(),
            &a
        ),
        0.0
    );
    // Missing tensor and wrong shape: errors that name the tensor; nothing is half-loaded.
    let mut tensors = model.params.tensors();
    tensors.remove("head.2.bias");
    let missing = dir.join("missing.safetensors");
    alignsim::model::params::save_tensors(&tensors, &missing).unwrap();
    let error = other.params.load_file(&missing).unwrap_err().to_string();
    assert!(error.contains("missing tensor head.2.bias"), "{error}");
    let mut tensors = model.params.tensors();
    tensors.insert(
        "latents".into(),
        Tensor::zeros((3, 64), DType::F32, &Device::Cpu).unwrap(),
    );
    let wrong = dir.join("wrong.safetensors");
    alignsim::model::params::save_tensors(&tensors, &wrong).unwrap();
    let fresh = Perceiver::new(small(), 3, &Device::Cpu).unwrap();
    let before = fresh.forward(&tokens, None, AttentionPath::Fused).unwrap();
    let error = fresh.params.load_file(&wrong).unwrap_err().to_string();
    assert!(
        error.contains("latents") && error.contains("[3, 64]"),
        "{error}"
    );
    assert_eq!(
        relative(
            &fresh.forward(&tokens, None, AttentionPath::Fused).unwrap(),
            &before
        ),
        0.0
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_pytorch_pth_state_dict_loads_and_bad_ones_name_the_tensor() {
    let dir = common::temp_dir("pth");
    std::fs::create_dir_all(&dir).unwrap();
    let model = Perceiver::new(small(), 11, &Device::Cpu).unwrap();
    let tensors: Vec<(String, Vec<usize>, Vec<f32>)> = model
        .params
        .tensors()
        .into_iter()
        .map(|(name, t)| {
            (
                name,
                t.dims().to_vec(),
                t.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            )
        })
        .collect();
    let path = dir.join("perceiver.pth");
    common::torch::write_pth(&path, &tensors);
    let other = Perceiver::new(small(), 12, &Device::Cpu).unwrap();
    other.params.load_file(&path).unwrap();
    let tokens = random_tokens(2, 30, 10, 1);
    let a = model.forward(&tokens, None, AttentionPath::Fused).unwrap();
    assert_eq!(
        relative(
            &other.forward(&tokens, None, AttentionPath::Fused).unwrap(),
            &a
        ),
        0.0
    );
    let wrong: Vec<_> = tensors
        .iter()
        .map(|(n, s, v)| {
            if n == "head.0.weight" {
                (n.clone(), vec![s[1], s[0]], v.clone())
            } else {
                (n.clone(), s.clone(), v.clone())
            }
        })
        .collect();
    let wrong_path = dir.join("wrong.pth");
    common::torch::write_pth(&wrong_path, &wrong);
    let error = other.params.load_file(&wrong_path).unwrap_err().to_string();
    assert!(
        error.contains("head.0.weight") && error.contains("[64, 32]"),
        "{error}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
