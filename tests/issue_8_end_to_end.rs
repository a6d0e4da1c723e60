//! Issue 8: the end-to-end image path — the im2col convolution and train-mode BatchNorm
//! against candle's own ops, the trainable backbones (small CNN, ResNet-18 from scratch) and an
//! end-to-end human run.

use alignsim::model::im2col::{BatchStats, batch_norm_train, conv2d};
use candle_core::{Device, Tensor, Var};

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    alignsim::model::max_abs(&(a - b).unwrap()).unwrap()
}

fn randn(shape: &[usize], seed: u64) -> Tensor {
    // Deterministic values without a global RNG: a simple hash of the position.
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|i| {
            let mut z = (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ seed;
            z ^= z >> 31;
            z = z.wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z ^= z >> 27;
            ((z % 20_000) as f32 / 10_000.0) - 1.0
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

#[test]
fn im2col_convolution_matches_candle_in_values_and_gradients() {
    // (batch, in, out, size, kernel, stride, padding): ResNet's 7x7/2 stem, 3x3/1, 3x3/2,
    // the 1x1/2 shortcut, a 5x5/2 stem on an odd size.
    for (case, &(b, ci, co, s, k, stride, pad)) in [
        (2, 3, 8, 20, 7, 2, 3),
        (3, 4, 6, 9, 3, 1, 1),
        (2, 5, 7, 11, 3, 2, 1),
        (2, 6, 4, 8, 1, 2, 0),
        (1, 3, 5, 13, 5, 2, 2),
    ]
    .iter()
    .enumerate()
    {
        let x = Var::from_tensor(&randn(&[b, ci, s, s], case as u64)).unwrap();
        let w = Var::from_tensor(&randn(&[co, ci, k, k], 100 + case as u64)).unwrap();
        let probe = randn(
            &[
                b,
                co,
                (s + 2 * pad - k) / stride + 1,
                (s + 2 * pad - k) / stride + 1,
            ],
            7,
        );
        let ours = conv2d(x.as_tensor(), w.as_tensor(), stride, pad).unwrap();
        let stock = x
            .as_tensor()
            .conv2d(w.as_tensor(), pad, stride, 1, 1)
            .unwrap();
        assert_eq!(ours.dims(), stock.dims(), "case {case}");
        assert!(max_diff(&ours, &stock) < 1e-4, "case {case} forward");
        let g_ours = (ours * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let g_stock = (stock * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for (name, v) in [("input", &x), ("kernel", &w)] {
            let a = g_ours.get(v.as_tensor()).unwrap();
            let e = g_stock.get(v.as_tensor()).unwrap();
            let scale = e
                .abs()
                .unwrap()
                .flatten_all()
                .unwrap()
                .max(0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(
                scale > 0.1,
                "case {case} {name}: gradient is not trivially zero"
            );
            assert!(
                max_diff(a, e) < 1e-4 * scale.max(1.0),
                "case {case} {name} gradient"
            );
        }
    }
}

/// PyTorch's training-mode BatchNorm written with candle's differentiable ops.
fn batch_norm_reference(x: &Tensor, gamma: &Tensor, beta: &Tensor) -> Tensor {
    let c = x.dim(1).unwrap();
    let mean = x
        .mean_keepdim(0)
        .unwrap()
        .mean_keepdim(2)
        .unwrap()
        .mean_keepdim(3)
        .unwrap();
    let centred = x.broadcast_sub(&mean).unwrap();
    let var = centred
        .sqr()
        .unwrap()
        .mean_keepdim(0)
        .unwrap()
        .mean_keepdim(2)
        .unwrap()
        .mean_keepdim(3)
        .unwrap();
    centred
        .broadcast_div(&(var + 1e-5).unwrap().sqrt().unwrap())
        .unwrap()
        .broadcast_mul(&gamma.reshape((1, c, 1, 1)).unwrap())
        .unwrap()
        .broadcast_add(&beta.reshape((1, c, 1, 1)).unwrap())
        .unwrap()
}

#[test]
fn train_mode_batch_norm_matches_the_composed_reference() {
    let x = Var::from_tensor(
        &(randn(&[3, 4, 5, 6], 1) * 3.0)
            .unwrap()
            .affine(1.0, 0.5)
            .unwrap(),
    )
    .unwrap();
    let gamma = Var::from_tensor(&randn(&[4], 2).affine(1.0, 1.5).unwrap()).unwrap();
    let beta = Var::from_tensor(&randn(&[4], 3)).unwrap();
    let probe = randn(&[3, 4, 5, 6], 4);
    let stats = BatchStats::default();
    let ours = batch_norm_train(
        x.as_tensor(),
        gamma.as_tensor(),
        beta.as_tensor(),
        1e-5,
        &stats,
    )
    .unwrap();
    let reference = batch_norm_reference(x.as_tensor(), gamma.as_tensor(), beta.as_tensor());
    assert!(max_diff(&ours, &reference) < 1e-4);
    // The recorded statistics are the batch's per-channel mean and biased variance.
    let (mean, var) = stats.lock().unwrap().clone().unwrap();
    let channel0: Vec<f32> = x
        .as_tensor()
        .narrow(1, 0, 1)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let m0 = channel0.iter().sum::<f32>() / channel0.len() as f32;
    let v0 = channel0.iter().map(|v| (v - m0) * (v - m0)).sum::<f32>() / channel0.len() as f32;
    assert!((mean[0] - m0).abs() < 1e-5 && (var[0] - v0).abs() < 1e-4);
    let g_ours = (ours * &probe)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let g_ref = (reference * &probe)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    for (name, v) in [("x", &x), ("gamma", &gamma), ("beta", &beta)] {
        let d = max_diff(
            g_ours.get(v.as_tensor()).unwrap(),
            g_ref.get(v.as_tensor()).unwrap(),
        );
        assert!(d < 1e-4, "{name} gradient differs by {d}");
    }
}

fn set_params(params: &alignsim::model::params::Params, seed: u64) {
    // Non-trivial BatchNorm statistics and affines, so eval-mode paths are really exercised.
    let mut source = std::collections::BTreeMap::new();
    for (i, (name, var)) in params.vars().enumerate() {
        let r = randn(var.dims(), seed + i as u64);
        let t = if name.ends_with("running_var") {
            r.abs().unwrap().affine(1.0, 0.5).unwrap()
        } else if name.ends_with("bn1.weight") || name.contains(".bn") && name.ends_with("weight") {
            r.affine(0.3, 1.0).unwrap()
        } else if name.ends_with(".weight") && var.dims().len() == 4 {
            let fan_in: usize = var.dims()[1..].iter().product();
            r.affine((2.0 / fan_in as f64).sqrt(), 0.0).unwrap()
        } else {
            r.affine(0.1, 0.0).unwrap()
        };
        source.insert(name.clone(), t);
    }
    params.load_from(&source, "test").unwrap();
}

#[test]
fn resnet18_live_eval_forward_matches_the_folded_forward_and_train_mode_reaches_every_weight() {
    use alignsim::model::conv::BnMode;
    use alignsim::model::resnet::ResNet18;
    let model = ResNet18::new(1, &Device::Cpu).unwrap();
    set_params(&model.params, 10);
    let images = randn(&[2, 3, 40, 40], 5);
    let folded = model.clone().frozen().unwrap().forward(&images).unwrap();
    let live = model.forward_t(&images, BnMode::Eval).unwrap();
    assert_eq!(live.dims(), &[2, 512]);
    let scale = folded
        .abs()
        .unwrap()
        .max(1)
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(scale > 1e-3);
    assert!(
        max_diff(&folded, &live) < 1e-4 * scale.max(1.0),
        "eval mode = folded BatchNorm"
    );

    let before = model
        .params
        .get("layer3.1.bn2.running_mean")
        .to_vec1::<f32>()
        .unwrap();
    let features = model.forward_t(&images, BnMode::Train).unwrap();
    let grads = (features * randn(&[2, 512], 6))
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let mut trained = 0;
    for (name, var) in model.params.vars() {
        let grad = grads.get(var.as_tensor());
        if name.contains("running") {
            assert!(grad.is_none(), "{name} is a statistic, not trained");
        } else {
            let g = grad.unwrap_or_else(|| panic!("no gradient reaches {name}"));
            let norm = g
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(norm > 0.0, "{name}: zero gradient");
            trained += 1;
        }
    }
    assert_eq!(
        trained, 60,
        "20 convolutions (3 of them shortcuts) and their BatchNorm affines"
    );
    let after = model
        .params
        .get("layer3.1.bn2.running_mean")
        .to_vec1::<f32>()
        .unwrap();
    assert_ne!(before, after, "train mode moves the running statistics");
}

#[test]
fn small_cnn_running_statistics_follow_pytorch() {
    use alignsim::model::conv::{BN_MOMENTUM, BnMode};
    use alignsim::model::small_cnn::SmallCnn;
    let model = SmallCnn::new(3, &Device::Cpu).unwrap();
    let images = randn(&[3, 3, 32, 32], 8);
    // PyTorch: running_mean = 0.9 * 0 + 0.1 * mean, running_var = 0.9 * 1 + 0.1 * unbiased var
    // of the first convolution's output, per channel.
    let y = conv2d(&images, model.params.get("conv1.weight"), 2, 2).unwrap();
    let out = model.forward_t(&images, BnMode::Train).unwrap();
    assert_eq!(out.dims(), &[3, 256]);
    let mean = model
        .params
        .get("bn1.running_mean")
        .to_vec1::<f32>()
        .unwrap();
    let var = model
        .params
        .get("bn1.running_var")
        .to_vec1::<f32>()
        .unwrap();
    for c in [0, 7, 31] {
        let (m, unbiased) = channel_mean_var(&y, c);
        assert!(
            (f64::from(mean[c]) - BN_MOMENTUM * m).abs() < 1e-5,
            "channel {c} mean"
        );
        let expected = (1.0 - BN_MOMENTUM) + BN_MOMENTUM * unbiased;
        assert!(
            (f64::from(var[c]) - expected).abs() < 1e-4 * expected,
            "channel {c} var"
        );
    }
    // Eval mode reads the running statistics: they start at 0 / 1, so eval differs from the
    // train-mode forward; after many train-mode passes over the same batch they converge to its
    // statistics (up to the unbiased-variance factor) and eval nearly reproduces it.
    let model = SmallCnn::new(3, &Device::Cpu).unwrap();
    let train = model.forward_t(&images, BnMode::Train).unwrap();
    let eval_before = model.forward_t(&images, BnMode::Eval).unwrap();
    let before = max_diff(&train, &eval_before);
    assert!(before > 1e-3, "eval differs until the statistics match");
    for _ in 0..120 {
        model.forward_t(&images, BnMode::Train).unwrap();
    }
    let after = max_diff(&train, &model.forward_t(&images, BnMode::Eval).unwrap());
    assert!(
        after < 0.1 * before,
        "eval after convergence: {after} vs {before} before"
    );
}

/// Channel `c`'s mean and unbiased variance over batch and positions of (B, C, H, W), in f64.
fn channel_mean_var(y: &Tensor, c: usize) -> (f64, f64) {
    let v: Vec<f64> = y
        .narrow(1, c, 1)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .into_iter()
        .map(f64::from)
        .collect();
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    (
        m,
        v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0),
    )
}

#[test]
fn cumulative_batch_norm_statistics_are_the_plain_average_over_batches() {
    use alignsim::model::conv::BnMode;
    use alignsim::model::small_cnn::SmallCnn;
    let model = SmallCnn::new(5, &Device::Cpu).unwrap();
    let batches = [
        randn(&[3, 3, 32, 32], 21),
        randn(&[2, 3, 32, 32], 22).affine(2.0, 0.5).unwrap(),
        randn(&[4, 3, 32, 32], 23).affine(0.5, -0.3).unwrap(),
    ];
    // A train-mode pass first, so that batch 0 must replace, not blend with, what is there.
    model.forward_t(&batches[2], BnMode::Train).unwrap();
    for (k, b) in batches.iter().enumerate() {
        let cumulative = model.forward_t(b, BnMode::Cumulative(k)).unwrap();
        // The forward itself normalises with the batch's statistics, as in train mode.
        let other = SmallCnn::new(5, &Device::Cpu).unwrap();
        let train = other.forward_t(b, BnMode::Train).unwrap();
        assert!(max_diff(&cumulative, &train) < 1e-5, "batch {k}");
    }
    // bn1's input is the first convolution's output: per channel, the mean over batches of
    // each batch's mean and unbiased variance (candle's convolution, f64 sums).
    let weight = model.params.get("conv1.weight");
    let stats: Vec<Vec<(f64, f64)>> = batches
        .iter()
        .map(|b| {
            let y = b.conv2d(weight, 2, 2, 1, 1).unwrap();
            (0..32).map(|c| channel_mean_var(&y, c)).collect()
        })
        .collect();
    let read = |name: &str| model.params.get(name).to_vec1::<f32>().unwrap();
    let (mean, var) = (read("bn1.running_mean"), read("bn1.running_var"));
    for c in 0..32 {
        let want_mean = stats.iter().map(|s| s[c].0).sum::<f64>() / 3.0;
        let want_var = stats.iter().map(|s| s[c].1).sum::<f64>() / 3.0;
        assert!(
            (f64::from(mean[c]) - want_mean).abs() < 1e-4 * (1.0 + want_mean.abs()),
            "channel {c} mean {} vs {want_mean}",
            mean[c]
        );
        assert!(
            (f64::from(var[c]) - want_var).abs() < 1e-4 * want_var,
            "channel {c} var {} vs {want_var}",
            var[c]
        );
    }
}

use crate::common;

use common::dataset::{self, Spec};

const END_TO_END: &str = r#"
[backbone]
kind = "small_cnn"
image_size = 32

[head]
hidden = 16
dropout = 0.0

[train]
batch_size = 4
early_stopping_patience = 100
optimizer = { lr = 0.01, weight_decay = 0.0 }
"#;

/// Eight fabricated human episodes of 16 frames (one user) in `dir/data`.
fn eight_episodes(dir: &std::path::Path) -> std::path::PathBuf {
    dataset::fabricate(
        &dir.join("data"),
        &Spec {
            episodes: 8,
            frames: 16,
            human: true,
            users: vec![1],
        },
    )
}

/// The saved CNN's second convolution moved away from the run's seeded start.
fn assert_cnn_trained(model: &std::collections::BTreeMap<String, Tensor>, rc: &serde_json::Value) {
    let initial = alignsim::model::small_cnn::SmallCnn::new(
        alignsim::vocab::seed::derive(rc["human"]["train"]["seed"].as_u64().unwrap(), 4),
        &Device::Cpu,
    )
    .unwrap();
    let moved = max_diff(
        &model["backbone.conv2.weight"],
        initial.params.get("conv2.weight"),
    );
    assert!(moved > 1e-3, "the CNN's weights were trained ({moved})");
}

/// `alignsim eval --run RUN --split SPLIT --json`, parsed.
fn eval_json(run: &std::path::Path, split: &str) -> serde_json::Value {
    let output = common::alignsim()
        .args(["eval", "--run"])
        .arg(run)
        .args(["--split", split, "--json"])
        .output()
        .unwrap();
    common::assert_success(&output);
    serde_json::from_slice(&output.stdout).unwrap()
}

fn train_small_cnn(
    data: &std::path::Path,
    out: &std::path::Path,
    config: &std::path::Path,
    epochs: usize,
    extra: &[&str],
) -> std::process::Output {
    common::alignsim()
        .args(["train", "human", "--data"])
        .arg(data)
        .arg("--out")
        .arg(out)
        .arg("--config")
        .arg(config)
        .args(["--epochs", &epochs.to_string()])
        .args(extra)
        .output()
        .unwrap()
}

#[test]
fn a_small_cnn_trained_end_to_end_fits_its_sequences_resumes_and_evaluates() {
    let dir = common::temp_dir("end-to-end");
    let data = eight_episodes(&dir);
    let config = dir.join("cnn.toml");
    std::fs::write(&config, END_TO_END).unwrap();
    let straight = dir.join("straight");
    common::assert_success(&train_small_cnn(&data, &straight, &config, 12, &[]));
    let curve = common::curve(&straight);
    let loss = |e: &serde_json::Value| e["train_loss"].as_f64().unwrap();
    let (first, last) = (loss(&curve[0]), loss(curve.last().unwrap()));
    // The fabricated frames show the class as a box position: learnable from pixels alone,
    // so the whole model (CNN + LSTM) fits its training sequences.
    assert!(first > 1.5, "starts near chance (ln 8 = 2.08): {first}");
    assert!(last < 0.5 * first, "train loss falls: {first} -> {last}");
    let acc = curve.last().unwrap()["train_accuracy"].as_f64().unwrap();
    assert!(acc > 0.6, "train accuracy {acc}");
    let rc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(straight.join("config.json")).unwrap())
            .unwrap();
    assert_eq!(rc["human"]["backbone"]["kind"], "small_cnn");
    assert_eq!(rc["sequence"]["head"]["input"], 256);
    let model =
        alignsim::model::params::read_tensors(&straight.join("model.safetensors"), &Device::Cpu)
            .unwrap();
    let cnn = alignsim::model::small_cnn::SmallCnn::new(0, &Device::Cpu).unwrap();
    for (name, _) in cnn.params.vars() {
        let saved = &model[&format!("backbone.{name}")];
        if name.ends_with("running_var") {
            // Trained BatchNorm statistics moved away from their initial 1.
            let v = saved.to_vec1::<f32>().unwrap();
            assert!(
                v.iter().any(|&x| (x - 1.0).abs() > 1e-3),
                "{name} never updated"
            );
        }
    }
    assert!(model.contains_key("lstm.weight_ih_l0") && model.contains_key("head.4.weight"));
    assert_cnn_trained(&model, &rc);

    // Resumed from epoch 5: the same curve and model, bit for bit.
    let resumed = dir.join("resumed");
    common::assert_success(&train_small_cnn(&data, &resumed, &config, 5, &[]));
    common::assert_success(&train_small_cnn(
        &data,
        &resumed,
        &config,
        12,
        &["--resume"],
    ));
    assert_eq!(common::curve(&resumed), common::curve(&straight));
    assert_eq!(
        std::fs::read(resumed.join("model.safetensors")).unwrap(),
        std::fs::read(straight.join("model.safetensors")).unwrap()
    );

    let report = eval_json(&straight, "test");
    assert_eq!(report["frames"].as_u64(), Some(16));
    assert!(report["frame_accuracy"].as_f64().unwrap() > 0.3, "{report}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn resnet18_scratch_trains_end_to_end_without_weights() {
    let dir = common::temp_dir("resnet-scratch");
    let data = dataset::fabricate(&dir.join("data"), &Spec::default());
    let config = dir.join("cnn.toml");
    std::fs::write(&config, END_TO_END.replace("small_cnn", "resnet18_scratch")).unwrap();
    let run = dir.join("run");
    common::assert_success(&train_small_cnn(
        &data,
        &run,
        &config,
        2,
        &["--backbone", "resnet18-scratch"],
    ));
    let rc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(rc["human"]["backbone"]["kind"], "resnet18_scratch");
    assert_eq!(rc["sequence"]["head"]["input"], 512);
    // 11,176,512 backbone parameters + their BatchNorm statistics + the head.
    assert!(rc["parameters"].as_u64().unwrap() > 11_176_512);
    let model = alignsim::model::params::read_tensors(&run.join("model.safetensors"), &Device::Cpu)
        .unwrap();
    for name in [
        "backbone.conv1.weight",
        "backbone.layer4.1.bn2.running_var",
        "head.4.bias",
    ] {
        assert!(model.contains_key(name), "{name}");
    }
    // Every trainable backbone tensor moved from the run's seeded start (the optimiser holds
    // the whole ResNet, not only the head): Adam at lr 0.01 moves each weight that gets a
    // gradient by about 0.01 a step. The BatchNorm statistics move by other means.
    let initial = alignsim::model::resnet::ResNet18::new(
        alignsim::vocab::seed::derive(rc["human"]["train"]["seed"].as_u64().unwrap(), 4),
        &Device::Cpu,
    )
    .unwrap();
    let mut trainable = 0;
    for (name, start) in initial.params.vars() {
        if name.ends_with("running_mean") || name.ends_with("running_var") {
            continue;
        }
        let saved = &model[&format!("backbone.{name}")];
        let moved = max_diff(saved, start.as_tensor());
        assert!(moved > 1e-3, "{name} did not train ({moved})");
        trainable += 1;
    }
    // 20 convolutions and their 20 BatchNorms' weight and bias.
    assert_eq!(trainable, 60);
    let output = common::alignsim()
        .args(["eval", "--run"])
        .arg(&run)
        .args(["--split", "val", "--json"])
        .output()
        .unwrap();
    common::assert_success(&output);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn precise_bn_saves_the_batch_statistics_of_the_saved_weights_and_leaves_training_alone() {
    use alignsim::data::features::sequences;
    use alignsim::data::images::ImageStore;

    let dir = common::temp_dir("precise-bn");
    let data = dataset::fabricate(&dir.join("data"), &Spec::default());
    let plain_cfg = dir.join("cnn.toml");
    std::fs::write(&plain_cfg, END_TO_END).unwrap();
    let (plain, precise) = (dir.join("plain"), dir.join("precise"));
    common::assert_success(&train_small_cnn(&data, &plain, &plain_cfg, 3, &[]));
    common::assert_success(&train_small_cnn(
        &data,
        &precise,
        &plain_cfg,
        3,
        &["--precise-bn"],
    ));
    let rc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(precise.join("config.json")).unwrap())
            .unwrap();
    assert_eq!(rc["human"]["backbone"]["precise_bn"], true);

    // Training never reads the running statistics: the same steps, losses and weights.
    let train_side = |run: &std::path::Path| -> Vec<(f64, f64)> {
        common::curve(run)
            .iter()
            .map(|e| {
                (
                    e["train_loss"].as_f64().unwrap(),
                    e["train_accuracy"].as_f64().unwrap(),
                )
            })
            .collect()
    };
    assert_eq!(train_side(&plain), train_side(&precise));
    // Resumed after epoch 2 (with the same backbone settings, as a resume requires): the same
    // curve and model.
    let resumed = dir.join("resumed");
    common::assert_success(&train_small_cnn(
        &data,
        &resumed,
        &plain_cfg,
        2,
        &["--precise-bn"],
    ));
    // Without --precise-bn the resume is refused, naming the field and both values.
    let output = train_small_cnn(&data, &resumed, &plain_cfg, 3, &["--resume"]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("backbone.precise_bn = false (the run has true)")
            && !stderr.contains("backbone.kind"),
        "{stderr}"
    );
    common::assert_success(&train_small_cnn(
        &data,
        &resumed,
        &plain_cfg,
        3,
        &["--resume", "--precise-bn"],
    ));
    assert_eq!(common::curve(&resumed), common::curve(&precise));
    assert_eq!(
        std::fs::read(resumed.join("model.safetensors")).unwrap(),
        std::fs::read(precise.join("model.safetensors")).unwrap()
    );
    let checkpoint = |run: &std::path::Path| {
        let entries = std::fs::read_dir(run.join("checkpoint")).unwrap();
        let path = entries
            .map(|e| e.unwrap().path())
            .find(|p| p.extension().is_some_and(|e| e == "safetensors"))
            .unwrap();
        candle_core::safetensors::load(path, &Device::Cpu).unwrap()
    };
    let (a, b) = (checkpoint(&plain), checkpoint(&precise));
    for (name, t) in &a {
        if name.starts_with("param.") && !name.contains(".running_") {
            assert_eq!(max_diff(t, &b[name]), 0.0, "{name}");
        }
    }

    // bn1 of the last checkpoint, recomputed: the train split's episodes in index order,
    // `batch_size` (4) sequences a batch, each batch's per-channel mean and unbiased variance
    // of the saved conv1 weights' output (candle's convolution), averaged over batches.
    let (index, train) = common::human_train_samples(&data, &precise);
    let images = ImageStore::decode(&index, &train, 32, |_, _| {}).unwrap();
    let weight = &b["param.backbone.conv1.weight"];
    let chunks: Vec<Vec<usize>> = sequences(&train, None)
        .chunks(4)
        .map(|c| c.concat())
        .collect();
    assert!(chunks.len() >= 2, "{} train batches", chunks.len());
    let mut want = vec![(0f64, 0f64); 32];
    let batches = chunks.len() as f64;
    for rows in &chunks {
        let x = Tensor::from_vec(
            images.normalized(rows),
            (rows.len(), 3, 32, 32),
            &Device::Cpu,
        )
        .unwrap();
        let y = x.conv2d(weight, 2, 2, 1, 1).unwrap();
        for (c, w) in want.iter_mut().enumerate() {
            let (m, v) = channel_mean_var(&y, c);
            w.0 += m / batches;
            w.1 += v / batches;
        }
    }
    let (want_mean, want_var): (Vec<f64>, Vec<f64>) = want.into_iter().unzip();
    let close = |t: &Tensor, want: &[f64]| {
        t.to_vec1::<f32>()
            .unwrap()
            .iter()
            .zip(want)
            .all(|(&g, &w)| (f64::from(g) - w).abs() < 1e-4 * (1.0 + w.abs()))
    };
    assert!(close(&b["param.backbone.bn1.running_mean"], &want_mean));
    assert!(close(&b["param.backbone.bn1.running_var"], &want_var));
    // The running average of the plain run lags behind its weights.
    assert!(!close(&a["param.backbone.bn1.running_var"], &want_var));

    // A frozen backbone's BatchNorm is not trained: the option is refused, naming the field.
    let frozen = dir.join("frozen.toml");
    std::fs::write(
        &frozen,
        "[backbone]\nkind = \"mobilenet_v2\"\nprecise_bn = true\n",
    )
    .unwrap();
    let output = train_small_cnn(&data, &dir.join("refused"), &frozen, 1, &[]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("backbone.precise_bn"), "{stderr}");
    assert!(
        !dir.join("refused").exists(),
        "nothing written for a refused config"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `[backbone] motion_grid` with an end-to-end kind: the motion features, computed once, join
/// the small CNN's output before the head; `[head] standardize` standardises them alone (the
/// CNN's features pass with mean 0 and scale 1); the CNN still trains; and `eval` on the val
/// split, which recomputes everything through the backbone's features path, gives the loss
/// the best epoch validated with.
#[test]
fn a_small_cnn_with_motion_features_joins_them_after_its_output_and_evaluates_as_it_validated() {
    use alignsim::model::sequence::{NORM_MEAN, NORM_STD};

    let dir = common::RemovedAfter(common::temp_dir("end-to-end-motion"));
    let data = eight_episodes(&dir);
    let config = dir.join("cnn.toml");
    let text = END_TO_END
        .replace("image_size = 32", "image_size = 32\nmotion_grid = [4, 3]")
        .replace("dropout = 0.0", "dropout = 0.0\nstandardize = true");
    std::fs::write(&config, text).unwrap();
    let run = dir.join("run");
    common::assert_success(&train_small_cnn(&data, &run, &config, 6, &[]));
    let rc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    let (cnn_dim, motion_dim) = (256, alignsim::data::motion::dim(4, 3));
    assert_eq!(rc["sequence"]["head"]["input"], cnn_dim + motion_dim);
    assert_eq!(
        rc["human"]["backbone"]["motion_grid"],
        serde_json::json!([4, 3])
    );

    // The statistics: identity over the CNN's features, the train split's motion features'
    // own after them.
    let model = alignsim::model::params::read_tensors(&run.join("model.safetensors"), &Device::Cpu)
        .unwrap();
    let (index, train) = common::human_train_samples(&data, &run);
    let motion =
        alignsim::infer::motion_features(&index, &train, (4, 3), 64, None, |_, _| {}).unwrap();
    assert!(
        motion.iter().any(|&x| x != 0.0),
        "the fabricated frames move"
    );
    let episodes: Vec<u32> = train.iter().map(|s| s.episode).collect();
    let fitted = alignsim::model::InputNorm::fit(&motion, motion_dim, &episodes).unwrap();
    let mean = model[NORM_MEAN].to_vec1::<f32>().unwrap();
    let std = model[NORM_STD].to_vec1::<f32>().unwrap();
    assert!(mean[..cnn_dim].iter().all(|&m| m == 0.0));
    assert!(std[..cnn_dim].iter().all(|&s| s == 1.0));
    assert_eq!(mean[cnn_dim..], fitted.mean[..]);
    assert_eq!(std[cnn_dim..], fitted.std[..]);

    // The CNN trained with the head.
    assert_cnn_trained(&model, &rc);

    let curve = common::curve(&run);
    let best = curve
        .iter()
        .rev()
        .find(|e| e["best"] == true)
        .expect("a best epoch");
    let report = eval_json(&run, "val");
    let (evaluated, validated) = (
        report["loss"].as_f64().unwrap(),
        best["val_loss"].as_f64().unwrap(),
    );
    assert!(
        (evaluated - validated).abs() < 1e-4 * validated.max(1.0),
        "eval's val loss {evaluated} against the best epoch's {validated}"
    );
    assert_eq!(
        report["frame_accuracy"].as_f64().unwrap(),
        best["val_accuracy"].as_f64().unwrap()
    );

    // Without motion features an end-to-end head has nothing to standardise.
    let plain = dir.join("plain.toml");
    std::fs::write(
        &plain,
        END_TO_END.replace("dropout = 0.0", "dropout = 0.0\nstandardize = true"),
    )
    .unwrap();
    let refused = train_small_cnn(&data, &dir.join("refused"), &plain, 1, &[]);
    assert!(!refused.status.success());
    let error = String::from_utf8_lossy(&refused.stderr);
    assert!(
        error.contains("head.standardize") && error.contains("no motion_grid"),
        "{error}"
    );
}
