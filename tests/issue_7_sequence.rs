//! Issue 7 (temporal variant) and the head issue 8 shares: the LSTM sequence head against a
//! scalar reference, padding that changes nothing, gradients everywhere, PyTorch names, a head
//! that learns what no single frame shows (causal: the past; bidirectional: the future), and
//! `train robot` with a [sequence] table end to end (split reused, resume, eval).

use crate::common;

use std::path::Path;

use alignsim::model::params::read_tensors;
use alignsim::model::{Adam, AdamConfig, RecurrencePath, SequenceHead, SequenceHeadConfig};
use alignsim::train::weighted_cross_entropy;
use candle_core::{Device, Tensor};
use common::dataset::{self, Spec};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn config(input: usize, hidden: usize, layers: usize, bidirectional: bool) -> SequenceHeadConfig {
    SequenceHeadConfig {
        input,
        hidden,
        layers,
        bidirectional,
        head_hidden: 5,
        dropout: 0.7,
        classes: 3,
        deltas: false,
        standardize: false,
    }
}

fn param(head: &SequenceHead, name: &str) -> (Vec<f64>, Vec<usize>) {
    let t = head.params.get(name);
    let dims = t.dims().to_vec();
    let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    (v.into_iter().map(f64::from).collect(), dims)
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// `y = W x + b` for a row-major (rows, cols) matrix.
fn affine(w: &[f64], b: &[f64], x: &[f64]) -> Vec<f64> {
    let cols = x.len();
    (0..b.len())
        .map(|r| b[r] + (0..cols).map(|c| w[r * cols + c] * x[c]).sum::<f64>())
        .collect()
}

/// The head on one unpadded sequence, in f64 from the textbook equations (PyTorch's gate
/// order i, f, g, o).
fn reference(head: &SequenceHead, xs: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let c = &head.config;
    let h = c.hidden;
    let mut layer_in: Vec<Vec<f64>> = xs.to_vec();
    for layer in 0..c.layers {
        let suffixes: &[&str] = if c.bidirectional {
            &["", "_reverse"]
        } else {
            &[""]
        };
        let mut outs = vec![Vec::new(); xs.len()];
        for suffix in suffixes {
            let name = |w: &str| format!("lstm.{w}_l{layer}{suffix}");
            let (w_ih, _) = param(head, &name("weight_ih"));
            let (w_hh, _) = param(head, &name("weight_hh"));
            let (b_ih, _) = param(head, &name("bias_ih"));
            let (b_hh, _) = param(head, &name("bias_hh"));
            let (mut hs, mut cs) = (vec![0.0; h], vec![0.0; h]);
            let steps: Vec<usize> = if suffix.is_empty() {
                (0..xs.len()).collect()
            } else {
                (0..xs.len()).rev().collect()
            };
            for t in steps {
                let a = affine(&w_ih, &b_ih, &layer_in[t]);
                let r = affine(&w_hh, &b_hh, &hs);
                let g: Vec<f64> = a.iter().zip(&r).map(|(x, y)| x + y).collect();
                for k in 0..h {
                    let (i, f) = (sigmoid(g[k]), sigmoid(g[h + k]));
                    let (cell, o) = (g[2 * h + k].tanh(), sigmoid(g[3 * h + k]));
                    cs[k] = f * cs[k] + i * cell;
                    hs[k] = o * cs[k].tanh();
                }
                outs[t].extend_from_slice(&hs);
            }
        }
        layer_in = outs;
    }
    let (w1, _) = param(head, "head.1.weight");
    let (b1, _) = param(head, "head.1.bias");
    let (w4, _) = param(head, "head.4.weight");
    let (b4, _) = param(head, "head.4.bias");
    layer_in
        .iter()
        .map(|x| {
            let hidden: Vec<f64> = affine(&w1, &b1, x).iter().map(|v| v.max(0.0)).collect();
            affine(&w4, &b4, &hidden)
        })
        .collect()
}

fn random_sequence(len: usize, dim: usize, rng: &mut ChaCha8Rng) -> Vec<Vec<f64>> {
    (0..len)
        .map(|_| (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect())
        .collect()
}

/// Pads sequences into (B, T, dim) features and a (B, T) mask.
fn padded(seqs: &[Vec<Vec<f64>>], dim: usize) -> (Tensor, Tensor) {
    let steps = seqs.iter().map(Vec::len).max().unwrap();
    let mut x = vec![0.0f32; seqs.len() * steps * dim];
    let mut m = vec![0.0f32; seqs.len() * steps];
    for (b, s) in seqs.iter().enumerate() {
        for (t, v) in s.iter().enumerate() {
            for (d, value) in v.iter().enumerate() {
                x[(b * steps + t) * dim + d] = *value as f32;
            }
            m[b * steps + t] = 1.0;
        }
        // Garbage in the padding must not matter.
        for t in s.len()..steps {
            for d in 0..dim {
                x[(b * steps + t) * dim + d] = 7.0;
            }
        }
    }
    (
        Tensor::from_vec(x, (seqs.len(), steps, dim), &Device::Cpu).unwrap(),
        Tensor::from_vec(m, (seqs.len(), steps), &Device::Cpu).unwrap(),
    )
}

#[test]
fn lstm_head_matches_a_scalar_reference_and_padding_changes_nothing() {
    for (layers, bidirectional) in [(1, false), (2, false), (1, true), (2, true)] {
        let head = SequenceHead::new(config(3, 4, layers, bidirectional), 9, &Device::Cpu).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(layers as u64 * 10 + bidirectional as u64);
        let seqs = vec![
            random_sequence(6, 3, &mut rng),
            random_sequence(3, 3, &mut rng),
        ];
        let (x, m) = padded(&seqs, 3);
        for path in [RecurrencePath::Stock, RecurrencePath::Fused] {
            let logits = head
                .forward_with(&x, &m, None, path)
                .unwrap()
                .to_vec3::<f32>()
                .unwrap();
            for (b, seq) in seqs.iter().enumerate() {
                let expected = reference(&head, seq);
                for (t, row) in expected.iter().enumerate() {
                    for (k, v) in row.iter().enumerate() {
                        let got = f64::from(logits[b][t][k]);
                        assert!(
                            (got - v).abs() < 1e-5,
                            "{path:?}, layers {layers} bidirectional {bidirectional}: sequence \
                         {b} step {t} class {k}: {got} vs {v}"
                        );
                    }
                }
            }
        }
    }
}

/// Hidden 16 with three sequences (the scan's plain edge loops), and hidden 64 with nine
/// (full 4 x 64 register tiles, a ragged block, several tasks).
#[test]
fn fused_recurrence_matches_stock_ops_in_values_and_gradients() {
    for (hidden, layers, lengths) in [
        (16, 2, vec![40, 17, 1]),
        (64, 1, vec![23, 5, 23, 9, 1, 23, 14, 2, 20]),
    ] {
        fused_matches_stock(hidden, layers, &lengths);
    }
}

fn fused_matches_stock(hidden: usize, layers: usize, lengths: &[usize]) {
    let head = SequenceHead::new(config(6, hidden, layers, true), 4, &Device::Cpu).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let seqs: Vec<_> = lengths
        .iter()
        .map(|&len| random_sequence(len, 6, &mut rng))
        .collect();
    let (x, m) = padded(&seqs, 6);
    let longest = *lengths.iter().max().unwrap();
    let target = Tensor::randn(0f32, 1.0, (seqs.len(), longest, 3), &Device::Cpu).unwrap();
    let run = |path| {
        let logits = head.forward_with(&x, &m, None, path).unwrap();
        // Loss on real frames only, as training does.
        let loss = (logits.clone() * &target)
            .unwrap()
            .sum(2)
            .unwrap()
            .mul(&m)
            .unwrap()
            .sum_all()
            .unwrap();
        (logits, loss.backward().unwrap())
    };
    let (stock, stock_grads) = run(RecurrencePath::Stock);
    let (fused, fused_grads) = run(RecurrencePath::Fused);
    let rel = |a: &Tensor, b: &Tensor| -> f32 {
        let diff = (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap();
        let scale = b.abs().unwrap().flatten_all().unwrap().max(0).unwrap();
        diff.to_scalar::<f32>().unwrap() / scale.to_scalar::<f32>().unwrap().max(1e-12)
    };
    let masked = |t: &Tensor| t.broadcast_mul(&m.unsqueeze(2).unwrap()).unwrap();
    assert!(
        rel(&masked(&fused), &masked(&stock)) < 1e-4,
        "hidden {hidden}: logits differ"
    );
    for (name, var) in head.params.vars() {
        let a = fused_grads.get(var.as_tensor()).unwrap();
        let b = stock_grads.get(var.as_tensor()).unwrap();
        let r = rel(a, b);
        assert!(
            r < 1e-4,
            "hidden {hidden}: gradient of {name}: relative difference {r}"
        );
    }
}

#[test]
fn every_sequence_head_parameter_gets_a_gradient_and_names_are_pytorchs() {
    let head = SequenceHead::new(config(3, 4, 2, true), 1, &Device::Cpu).unwrap();
    let mut names: Vec<&str> = head.params.vars().map(|(n, _)| n.as_str()).collect();
    names.sort();
    // sorted(n for n, _ in SequenceHead(3, 4, 2, True, 3).named_parameters())
    let mut expected = vec![
        "head.1.bias",
        "head.1.weight",
        "head.4.bias",
        "head.4.weight",
    ];
    for layer in 0..2 {
        for suffix in ["", "_reverse"] {
            for w in ["weight_ih", "weight_hh", "bias_ih", "bias_hh"] {
                expected.push(Box::leak(
                    format!("lstm.{w}_l{layer}{suffix}").into_boxed_str(),
                ));
            }
        }
    }
    expected.sort();
    assert_eq!(names, expected);
    let (_, dims) = param(&head, "lstm.weight_ih_l1_reverse");
    assert_eq!(dims, vec![16, 8], "layer 2 reads both directions");
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let seqs = vec![
        random_sequence(5, 3, &mut rng),
        random_sequence(2, 3, &mut rng),
    ];
    let (x, m) = padded(&seqs, 3);
    let mut drop_rng = ChaCha8Rng::seed_from_u64(4);
    let logits = head.forward(&x, &m, Some(&mut drop_rng)).unwrap();
    let grads = logits.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    for (name, var) in head.params.vars() {
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("{name}: no gradient"));
        let max = alignsim::model::max_abs(g).unwrap();
        assert!(max > 0.0, "gradient of {name} is all zeros");
    }
    // Dropout is seeded: the same stream gives the same logits; evaluation has none.
    let again = head
        .forward(&x, &m, Some(&mut ChaCha8Rng::seed_from_u64(4)))
        .unwrap();
    let diff = (logits - again).unwrap().abs().unwrap().sum_all().unwrap();
    assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0);
}

#[test]
fn a_pytorch_state_dict_of_the_head_loads_and_a_wrong_shape_is_named() {
    let dir = common::temp_dir("sequence-pth");
    let head = SequenceHead::new(config(3, 4, 1, false), 2, &Device::Cpu).unwrap();
    let tensors: Vec<(String, Vec<usize>, Vec<f32>)> = head
        .params
        .vars()
        .map(|(n, v)| {
            let values = v
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            (
                n.clone(),
                v.dims().to_vec(),
                values.iter().map(|x| x * 2.0).collect(),
            )
        })
        .collect();
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("head.pth");
    common::torch::write_pth(&path, &tensors);
    let other = SequenceHead::new(config(3, 4, 1, false), 3, &Device::Cpu).unwrap();
    other.params.load_file(&path).unwrap();
    let loaded = read_tensors(&path, &Device::Cpu).unwrap();
    for (name, var) in other.params.vars() {
        let a = var
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let b = loaded[name]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(a, b, "{name}");
    }
    let wider = SequenceHead::new(config(3, 8, 1, false), 3, &Device::Cpu).unwrap();
    let error = wider.params.load_file(&path).unwrap_err().to_string();
    // Checked in name order: the first misfit is named with both shapes.
    assert!(
        error.contains("head.1.weight has shape [5, 4], the model expects [5, 8]"),
        "{error}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Sequences of noise with one pulse of random sign. Past task: frames after the pulse are
/// labelled with its sign, frames before it 2. Future task: frames up to the pulse carry the
/// sign of the pulse to come, frames after it 2. No single frame shows either.
fn pulse_task(count: usize, seed: u64, future: bool) -> (Vec<Vec<Vec<f64>>>, Vec<Vec<u32>>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut seqs = Vec::new();
    let mut labels = Vec::new();
    for _ in 0..count {
        let len = rng.random_range(8..14);
        let pulse = rng.random_range(1..len - 1);
        let negative = rng.random_bool(0.5);
        let sign = if negative { -1.0 } else { 1.0 };
        let seq: Vec<Vec<f64>> = (0..len)
            .map(|t| {
                vec![
                    if t == pulse { sign } else { 0.0 },
                    rng.random_range(-0.3..0.3),
                ]
            })
            .collect();
        let class = u32::from(negative);
        let label = (0..len)
            .map(|t| match future {
                false if t >= pulse => class,
                true if t <= pulse => class,
                _ => 2,
            })
            .collect();
        seqs.push(seq);
        labels.push(label);
    }
    (seqs, labels)
}

fn train_and_score(bidirectional: bool, after: bool) -> f64 {
    let device = Device::Cpu;
    let mut cfg = config(2, 12, 1, bidirectional);
    cfg.dropout = 0.0;
    cfg.head_hidden = 16;
    let head = SequenceHead::new(cfg, 5, &device).unwrap();
    let mut adam = Adam::new(
        &head.params,
        AdamConfig {
            lr: 2e-2,
            ..AdamConfig::default()
        },
    )
    .unwrap();
    let (train, train_labels) = pulse_task(48, 1, after);
    let flat = |labels: &[Vec<u32>], steps: usize| -> (Vec<u32>, Vec<u32>) {
        let mut rows = Vec::new();
        let mut y = Vec::new();
        for (b, l) in labels.iter().enumerate() {
            for (t, v) in l.iter().enumerate() {
                rows.push((b * steps + t) as u32);
                y.push(*v);
            }
        }
        (rows, y)
    };
    let (x, m) = padded(&train, 2);
    let steps = x.dims()[1];
    let (rows, y) = flat(&train_labels, steps);
    let rows_t = Tensor::new(rows.as_slice(), &device).unwrap();
    let y_t = Tensor::new(y.as_slice(), &device).unwrap();
    let weights = Tensor::new(&[1.0f32, 1.0, 1.0], &device).unwrap();
    for _ in 0..250 {
        let logits = head
            .forward(&x, &m, None)
            .unwrap()
            .reshape((train.len() * steps, 3))
            .unwrap()
            .index_select(&rows_t, 0)
            .unwrap();
        let loss = weighted_cross_entropy(&logits, &y_t, &weights).unwrap();
        adam.step(&loss.backward().unwrap()).unwrap();
    }
    let (test, test_labels) = pulse_task(48, 2, after);
    let (x, m) = padded(&test, 2);
    let steps = x.dims()[1];
    let logits = head
        .forward(&x, &m, None)
        .unwrap()
        .to_vec3::<f32>()
        .unwrap();
    let (mut right, mut total) = (0usize, 0usize);
    for (b, l) in test_labels.iter().enumerate() {
        for (t, &v) in l.iter().enumerate() {
            let row = &logits[b][t];
            let predicted = (0..3).max_by(|&i, &j| row[i].total_cmp(&row[j])).unwrap() as u32;
            right += usize::from(predicted == v);
            total += 1;
        }
        assert!(steps >= l.len());
    }
    right as f64 / total as f64
}

#[test]
fn the_head_learns_what_no_single_frame_shows() {
    let causal_past = train_and_score(false, false);
    assert!(
        causal_past >= 0.97,
        "causal head, pulse in the past: {causal_past}"
    );
    let bidirectional_future = train_and_score(true, true);
    assert!(
        bidirectional_future >= 0.97,
        "bidirectional head, pulse in the future: {bidirectional_future}"
    );
    // A causal head cannot know the future: it stays near chance on frames before the pulse.
    let causal_future = train_and_score(false, true);
    assert!(
        causal_future < 0.85,
        "causal head should not see the future: {causal_future}"
    );
}

const FRAME_CONFIG: &str = r#"
[model]
width = 32
latents = 8
heads = 2
hidden = 32

[inputs]
input = { kind = "motion", frames_back = 2 }
tokens = "sparse"

[inputs.voxels]
bounds_min_m = [-0.8, -0.5, 0.6]
bounds_max_m = [0.8, 0.5, 1.6]
cells = 8

[train]
batch_size = 8
samples_per_epoch = 48
optimizer = { lr = 0.003 }
"#;

fn sequence_config(frames_run: &Path, bidirectional: bool) -> String {
    format!(
        "[sequence]\nframes_run = {:?}\nhidden = 16\nbidirectional = {bidirectional}\n\n\
         [train]\nbatch_size = 4\noptimizer = {{ lr = 0.003 }}\n",
        frames_run.display().to_string()
    )
}

fn run_train(data: &Path, out: &Path, config: &Path, epochs: usize, extra: &[&str]) {
    let output = common::alignsim()
        .args(["train", "robot", "--data"])
        .arg(data)
        .arg("--out")
        .arg(out)
        .arg("--config")
        .arg(config)
        .args(["--epochs", &epochs.to_string()])
        .args(extra)
        .output()
        .unwrap();
    common::assert_success(&output);
}

#[test]
fn train_robot_with_a_sequence_table_reuses_the_split_resumes_and_evaluates() {
    let dir = common::temp_dir("sequence-run");
    let data = dataset::fabricate(
        &dir.join("data"),
        &Spec {
            episodes: 10,
            frames: 16,
            human: false,
            users: vec![1],
        },
    );
    let frame_config = dir.join("frames.toml");
    std::fs::write(&frame_config, FRAME_CONFIG).unwrap();
    let frames = dir.join("frames");
    run_train(&data, &frames, &frame_config, 2, &[]);

    let seq_config = dir.join("sequence.toml");
    std::fs::write(&seq_config, sequence_config(&frames, true)).unwrap();
    let cache = dir.join("cache");
    let straight = dir.join("straight");
    run_train(
        &data,
        &straight,
        &seq_config,
        4,
        &["--cache", cache.to_str().unwrap()],
    );
    assert_eq!(
        std::fs::read_to_string(straight.join("split.json")).unwrap(),
        std::fs::read_to_string(frames.join("split.json")).unwrap(),
        "the head must keep the frame model's held-out episodes held out"
    );
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(straight.join("config.json")).unwrap())
            .unwrap();
    assert_eq!(config["sequence"]["head"]["bidirectional"], true);
    assert_eq!(config["sequence"]["head"]["input"], 32);
    assert!(config["sequence"]["frozen_sha256"].is_string());
    assert!(
        std::fs::read_dir(cache.join("features")).unwrap().count() > 0,
        "features were cached"
    );

    // Stopped after 2 epochs and resumed to 4 (features from the cache): the same curve.
    let resumed = dir.join("resumed");
    run_train(
        &data,
        &resumed,
        &seq_config,
        2,
        &["--cache", cache.to_str().unwrap()],
    );
    run_train(&data, &resumed, &seq_config, 4, &["--resume"]);
    assert_eq!(common::curve(&resumed), common::curve(&straight));
    assert_eq!(
        std::fs::read(resumed.join("model.safetensors")).unwrap(),
        std::fs::read(straight.join("model.safetensors")).unwrap()
    );

    let output = common::alignsim()
        .args(["eval", "--run"])
        .arg(&straight)
        .args(["--split", "test", "--json", "--predictions"])
        .arg(dir.join("predictions.csv"))
        .output()
        .unwrap();
    common::assert_success(&output);
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(report["frames"].as_u64(), Some(16));
    let csv = std::fs::read_to_string(dir.join("predictions.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 17, "header and one row per test frame");
    assert!(lines[0].starts_with("root,episode,frame,label,predicted,p_reaching"));
    let correct = lines[1..]
        .iter()
        .filter(|l| {
            let f: Vec<&str> = l.split(',').collect();
            f[3] == f[4]
        })
        .count() as f64;
    assert!((report["frame_accuracy"].as_f64().unwrap() - correct / 16.0).abs() < 1e-12);
    // The one-frame-tolerant accuracy, recomputed from the rows: a prediction counts when it
    // is the label of its frame or of the episode's frame before or after.
    let mut episodes: std::collections::BTreeMap<&str, Vec<(u32, &str, &str)>> =
        std::collections::BTreeMap::new();
    for line in &lines[1..] {
        let f: Vec<&str> = line.split(',').collect();
        episodes
            .entry(f[1])
            .or_default()
            .push((f[2].parse().unwrap(), f[3], f[4]));
    }
    let mut near = 0;
    for rows in episodes.values_mut() {
        rows.sort();
        for (i, &(_, _, predicted)) in rows.iter().enumerate() {
            let window = &rows[i.saturating_sub(1)..(i + 2).min(rows.len())];
            near += usize::from(window.iter().any(|&(_, label, _)| label == predicted));
        }
    }
    let segments = &report["segments"];
    assert_eq!(segments["episodes"].as_u64(), Some(episodes.len() as u64));
    assert_eq!(segments["tolerance_frames"], 1);
    assert!(
        (segments["tolerant_accuracy"].as_f64().unwrap() - near as f64 / 16.0).abs() < 1e-12,
        "{segments}"
    );
    for threshold in ["0.10", "0.25", "0.50"] {
        let f1 = segments["f1_at"][threshold].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&f1), "{segments}");
    }
    assert!((0.0..=1.0).contains(&segments["edit_score"].as_f64().unwrap()));

    // Retraining the frames run invalidates the head.
    std::fs::write(frames.join("model.safetensors"), b"changed").unwrap();
    let output = common::alignsim()
        .args(["eval", "--run"])
        .arg(&straight)
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("model"), "{stderr}");

    // A [sequence] table without frames_run is a config error naming the field.
    std::fs::write(&seq_config, "[sequence]\nhidden = 8\n").unwrap();
    let output = common::alignsim()
        .args(["train", "robot", "--data"])
        .arg(&data)
        .arg("--out")
        .arg(dir.join("bad"))
        .arg("--config")
        .arg(&seq_config)
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("sequence.frames_run"), "{stderr}");
    std::fs::remove_dir_all(&dir).ok();
}
