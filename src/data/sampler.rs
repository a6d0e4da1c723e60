//! Which training samples an epoch visits, and in what order. Seeded by (seed, epoch) only, so a
//! resumed run visits exactly what an uninterrupted one would.

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::index::Sample;
use crate::vocab::phase::Phase;

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SamplerKind {
    /// Every sample equally likely: shuffled passes over the training set.
    #[default]
    Uniform,
    /// Each draw picks a class uniformly among those present, then a sample of that class.
    Balanced,
}

impl crate::vocab::choice::Choice for SamplerKind {
    const CHOICES: &'static [crate::vocab::choice::Named<Self>] = &[
        crate::vocab::choice::Named {
            value: SamplerKind::Uniform,
            name: "uniform",
            aliases: &[],
            help: "Shuffled passes over the training set (the default)",
        },
        crate::vocab::choice::Named {
            value: SamplerKind::Balanced,
            name: "balanced",
            aliases: &[],
            help: "Each draw picks a class uniformly first, then a sample of it",
        },
    ];
}

fn epoch_rng(seed: u64, epoch: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(crate::vocab::seed::derive(seed, 0x5A4D_0000 + epoch))
}

/// Positions into `samples` for one epoch of `size` draws (default: `samples.len()`).
pub fn epoch_order(
    samples: &[Sample],
    kind: SamplerKind,
    size: Option<usize>,
    seed: u64,
    epoch: u64,
) -> Vec<usize> {
    let size = size.unwrap_or(samples.len());
    if samples.is_empty() {
        return Vec::new();
    }
    let mut rng = epoch_rng(seed, epoch);
    match kind {
        SamplerKind::Uniform => {
            let mut out = Vec::with_capacity(size);
            while out.len() < size {
                let mut pass: Vec<usize> = (0..samples.len()).collect();
                pass.shuffle(&mut rng);
                out.extend(pass.into_iter().take(size - out.len()));
            }
            out
        }
        SamplerKind::Balanced => {
            let mut by_class: Vec<Vec<usize>> = vec![Vec::new(); Phase::COUNT];
            for (i, s) in samples.iter().enumerate() {
                by_class[s.label.index()].push(i);
            }
            let present: Vec<&Vec<usize>> = by_class.iter().filter(|c| !c.is_empty()).collect();
            (0..size)
                .map(|_| {
                    let class = present[rng.random_range(0..present.len())];
                    class[rng.random_range(0..class.len())]
                })
                .collect()
        }
    }
}

/// `draws` positions into `kinds` (one source kind per item): each draw picks a kind with
/// probability proportional to `weights[kind]` among the kinds present with a positive weight,
/// then an item of that kind uniformly (`--mix`). Empty when no kind can be drawn.
pub fn mixed_order(
    kinds: &[usize],
    weights: &[f64],
    draws: usize,
    rng: &mut impl Rng,
) -> Vec<usize> {
    let mut by_kind: Vec<Vec<usize>> = vec![Vec::new(); weights.len()];
    for (i, &k) in kinds.iter().enumerate() {
        if let Some(items) = by_kind.get_mut(k) {
            items.push(i);
        }
    }
    let present: Vec<(usize, f64)> = by_kind
        .iter()
        .enumerate()
        .filter(|(k, items)| !items.is_empty() && weights[*k] > 0.0)
        .map(|(k, _)| (k, weights[k]))
        .collect();
    let total: f64 = present.iter().map(|(_, w)| w).sum();
    if present.is_empty() {
        return Vec::new();
    }
    (0..draws)
        .map(|_| {
            let mut x = rng.random::<f64>() * total;
            let mut kind = present[present.len() - 1].0;
            for &(k, w) in &present {
                if x < w {
                    kind = k;
                    break;
                }
                x -= w;
            }
            let items = &by_kind[kind];
            items[rng.random_range(0..items.len())]
        })
        .collect()
}

/// [`epoch_order`] with per-sample source kinds and `--mix` weights: the kind is drawn first,
/// then a sample within it, uniformly or class-balanced within the kind.
pub fn epoch_order_mixed(
    samples: &[Sample],
    kinds: &[usize],
    weights: &[f64],
    kind: SamplerKind,
    size: Option<usize>,
    seed: u64,
    epoch: u64,
) -> Vec<usize> {
    let size = size.unwrap_or(samples.len());
    let mut rng = epoch_rng(seed, epoch);
    match kind {
        SamplerKind::Uniform => mixed_order(kinds, weights, size, &mut rng),
        SamplerKind::Balanced => {
            // Kind-and-class groups; a draw picks the kind, then a class present in it.
            let classes = Phase::COUNT;
            let grouped: Vec<usize> = samples
                .iter()
                .zip(kinds)
                .map(|(s, &k)| k * classes + s.label.index())
                .collect();
            let mut present = vec![false; weights.len() * classes];
            for &g in &grouped {
                if let Some(slot) = present.get_mut(g) {
                    *slot = true;
                }
            }
            let mut group_weights = vec![0.0; weights.len() * classes];
            for (k, &w) in weights.iter().enumerate() {
                let groups = &present[k * classes..(k + 1) * classes];
                let count = groups.iter().filter(|&&p| p).count();
                for (c, &p) in groups.iter().enumerate() {
                    if p {
                        group_weights[k * classes + c] = w / count as f64;
                    }
                }
            }
            mixed_order(&grouped, &group_weights, size, &mut rng)
        }
    }
}
