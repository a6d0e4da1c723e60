//! Which training samples an epoch visits, and in what order. Seeded by (seed, epoch) only, so a
//! resumed run visits exactly what an uninterrupted one would.

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::index::Sample;
use crate::phase::Phase;

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SamplerKind {
    /// Every sample equally likely: shuffled passes over the training set.
    #[default]
    Uniform,
    /// Each draw picks a class uniformly among those present, then a sample of that class.
    Balanced,
}

fn epoch_rng(seed: u64, epoch: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(crate::seed::derive(seed, 0x5A4D_0000 + epoch))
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
