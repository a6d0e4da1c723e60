//! Seed derivation: every random stream in alignsim comes from a `(seed, stream)` pair through
//! this module, so an episode's draws depend only on its own seed and never on how many
//! episodes, workers or shards ran before it.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Named random streams of one episode. Separate streams keep, for example, the scene layout
/// identical between the robot and the human demonstration of the same episode seed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stream {
    /// Object shapes, masses, poses; place target. Shared by both embodiments.
    Layout,
    /// Phase durations and motion jitter of the robot demonstration.
    RobotScript,
    /// Phase durations and motion jitter of the human demonstration.
    HumanScript,
    /// Appearance randomisation (colours, lights, camera jitter) for rendering.
    Appearance,
    /// A scene family's layout and object draw (`[family]`): which object, layout, mirror and
    /// shift, and which distractors. Shared by both embodiments.
    FamilyLayout,
    /// A scene family's camera rig draw (`[family.cameras]`). Shared by both embodiments.
    FamilyRig,
}

impl Stream {
    fn tag(self) -> u64 {
        match self {
            Stream::Layout => 1,
            Stream::RobotScript => 2,
            Stream::HumanScript => 3,
            Stream::Appearance => 4,
            Stream::FamilyLayout => 5,
            Stream::FamilyRig => 6,
        }
    }
}

/// SplitMix64 finaliser: a bijective mix with full avalanche, so nearby inputs give unrelated
/// outputs.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Seed of episode `index` of a run started with `run_seed`.
pub fn episode_seed(run_seed: u64, index: u64) -> u64 {
    mix(mix(run_seed) ^ index.wrapping_mul(0xD6E8_FEB8_6659_FD93))
}

/// Seed of a retry (`attempt` >= 1) of episode `index`; attempt 0 is [`episode_seed`].
pub fn retry_seed(run_seed: u64, index: u64, attempt: u32) -> u64 {
    if attempt == 0 {
        episode_seed(run_seed, index)
    } else {
        episode_seed(mix(run_seed ^ mix(0xA77E_3197 ^ u64::from(attempt))), index)
    }
}

/// A seed for a named purpose (`tag`) of a run seeded with `seed`: training epochs, splits,
/// model initialisation.
pub fn derive(seed: u64, tag: u64) -> u64 {
    mix(mix(seed) ^ mix(tag))
}

/// A fresh generator for one stream of one episode.
pub fn rng(episode_seed: u64, stream: Stream) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(mix(episode_seed ^ mix(stream.tag())))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn seeds_are_distinct_and_stable() {
        let seeds: std::collections::BTreeSet<u64> =
            (0..1000).map(|i| episode_seed(7, i)).collect();
        assert_eq!(seeds.len(), 1000);
        assert_eq!(episode_seed(7, 3), episode_seed(7, 3));
        assert_ne!(episode_seed(7, 3), episode_seed(8, 3));
        let a: u64 = rng(5, Stream::Layout).random();
        let b: u64 = rng(5, Stream::RobotScript).random();
        assert_ne!(a, b);
        assert_eq!(a, rng(5, Stream::Layout).random::<u64>());
    }
}
