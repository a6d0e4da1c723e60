//! Sampled quantities in scene files: a fixed value (`0.5`) or a closed interval (`[0.4, 0.6]`),
//! and log-normal duration distributions for timing profiles.

use rand::Rng;
use rand_distr::{Distribution, LogNormal};
use serde::{Deserialize, Serialize};

/// A scalar drawn uniformly from `[min, max]`, or a fixed value.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Range {
    Fixed(f64),
    Between([f64; 2]),
}

impl Range {
    /// `[-half_width, half_width]`: a jitter around zero (no draw when `half_width` is 0).
    pub fn symmetric(half_width: f64) -> Range {
        Range::Between([-half_width, half_width])
    }

    pub fn min(&self) -> f64 {
        match *self {
            Range::Fixed(value) => value,
            Range::Between([low, _]) => low,
        }
    }

    pub fn max(&self) -> f64 {
        match *self {
            Range::Fixed(value) => value,
            Range::Between([_, high]) => high,
        }
    }

    /// Draws a value. A fixed value or an empty interval consumes no randomness, so adding a
    /// fixed field to a scene does not shift the draws that follow it.
    pub fn sample(&self, rng: &mut impl Rng) -> f64 {
        match *self {
            Range::Fixed(value) => value,
            Range::Between([low, high]) if high > low => rng.random_range(low..=high),
            Range::Between([low, _]) => low,
        }
    }
}

/// A duration distribution: log-normal around `median_s` with log-space standard deviation
/// `log_sigma`, clamped to `[min_s, max_s]`. Real phase durations are right-skewed (reference.md
/// section 3), which a log-normal captures with two numbers.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DurationDist {
    pub median_s: f64,
    /// Standard deviation of ln(duration); 0 gives the median every time.
    #[serde(default)]
    pub log_sigma: f64,
    pub min_s: f64,
    pub max_s: f64,
}

impl DurationDist {
    pub fn sample(&self, rng: &mut impl Rng) -> f64 {
        let value = if self.log_sigma > 0.0 {
            LogNormal::new(self.median_s.ln(), self.log_sigma)
                .map(|dist| dist.sample(rng))
                .unwrap_or(self.median_s)
        } else {
            self.median_s
        };
        value.clamp(self.min_s, self.max_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn range_samples_stay_inside() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let range = Range::Between([0.2, 0.3]);
        for _ in 0..1000 {
            let value = range.sample(&mut rng);
            assert!((0.2..=0.3).contains(&value));
        }
        assert_eq!(Range::Fixed(0.7).sample(&mut rng), 0.7);
    }

    #[test]
    fn duration_median_matches() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let dist = DurationDist {
            median_s: 1.4,
            log_sigma: 0.5,
            min_s: 0.1,
            max_s: 100.0,
        };
        let mut draws: Vec<f64> = (0..4001).map(|_| dist.sample(&mut rng)).collect();
        draws.sort_by(f64::total_cmp);
        let median = draws[2000];
        // Sample median of 4001 log-normal draws: standard error ~ 1.25 * sigma / sqrt(n) in log
        // space = 1 %, so 5 % is a 5-sigma bound.
        assert!((median / 1.4 - 1.0).abs() < 0.05, "median {median}");
        assert!(draws[0] >= 0.1 && draws[4000] <= 100.0);
    }
}
