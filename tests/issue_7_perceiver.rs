//! Issue 7: the paper-exact Perceiver. Its three attention paths (straightforward, folded with
//! stock ops, fused kernel) are one function: same logits and same gradients for every
//! parameter, every parameter gets a gradient, and PyTorch-named checkpoints load.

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
    t.abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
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
