//! LeRobot's per-feature statistics (`meta/stats.json`): min, max, mean, standard deviation
//! (population, as NumPy's default), count and the 1/10/50/90/99 % quantiles (NumPy's default
//! linear interpolation between order statistics), computed exactly.

use serde_json::{Value, json};

/// The quantiles LeRobot records, as (key, fraction).
pub const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// Quantile `q` of sorted values, as `numpy.quantile(..., method="linear")`.
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    let position = q * (sorted.len() - 1) as f64;
    let (low, high) = (position.floor() as usize, position.ceil() as usize);
    sorted[low] + (sorted[high] - sorted[low]) * (position - low as f64)
}

/// Statistics of a vector feature: every frame's values kept (frames x dim), summarised per
/// dimension at the end.
#[derive(Clone, Debug, Default)]
pub struct VectorStats {
    dim: usize,
    values: Vec<Vec<f64>>,
}

impl VectorStats {
    pub fn new(dim: usize) -> VectorStats {
        VectorStats {
            dim,
            values: vec![Vec::new(); dim],
        }
    }

    pub fn push(&mut self, row: &[f64]) {
        debug_assert_eq!(row.len(), self.dim);
        for (column, &v) in self.values.iter_mut().zip(row) {
            column.push(v);
        }
    }

    /// Adds another set's frames (exact: the values are kept).
    pub fn merge(&mut self, other: &VectorStats) {
        debug_assert_eq!(other.dim, self.dim);
        for (column, more) in self.values.iter_mut().zip(&other.values) {
            column.extend_from_slice(more);
        }
    }

    /// The stats.json entry: each statistic a list of `dim` numbers, `count` a list of one.
    pub fn to_json(&self) -> Value {
        let mut out = serde_json::Map::new();
        let per_dim = |f: &dyn Fn(&[f64]) -> f64| -> Value {
            Value::from(
                self.values
                    .iter()
                    .map(|c| {
                        let mut sorted = c.clone();
                        sorted.sort_by(f64::total_cmp);
                        f(&sorted)
                    })
                    .collect::<Vec<f64>>(),
            )
        };
        out.insert("min".into(), per_dim(&|s| s[0]));
        out.insert("max".into(), per_dim(&|s| s[s.len() - 1]));
        out.insert("mean".into(), per_dim(&|s| mean(s)));
        out.insert("std".into(), per_dim(&|s| std(s)));
        for (key, q) in QUANTILES {
            out.insert(key.into(), per_dim(&|s| quantile_sorted(s, q)));
        }
        let count = self.values.first().map_or(0, Vec::len);
        out.insert("count".into(), json!([count]));
        Value::Object(out)
    }
}

fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len() as f64
}

fn std(values: &[f64]) -> f64 {
    let m = mean(values);
    (values.iter().map(|v| (v - m).powi(2)).sum::<f64>() / values.len() as f64).sqrt()
}

/// Statistics of an image feature per channel from exact value histograms (8-bit colour or
/// 16-bit depth), so quantiles over every pixel cost no memory.
#[derive(Clone, Debug)]
pub struct ImageStats {
    /// Per channel, counts per value.
    histograms: Vec<Vec<u64>>,
    frames: u64,
    /// Multiplies a stored value into the recorded unit (1/255: colour in [0, 1]).
    scale: f64,
}

impl ImageStats {
    pub fn new(channels: usize, levels: usize, scale: f64) -> ImageStats {
        ImageStats {
            histograms: vec![vec![0; levels]; channels],
            frames: 0,
            scale,
        }
    }

    /// One frame, interleaved channels.
    pub fn push_u8(&mut self, pixels: &[u8]) {
        let c = self.histograms.len();
        for (i, &v) in pixels.iter().enumerate() {
            self.histograms[i % c][usize::from(v)] += 1;
        }
        self.frames += 1;
    }

    /// Adds another set's frames (exact: histograms add).
    pub fn merge(&mut self, other: &ImageStats) {
        for (h, more) in self.histograms.iter_mut().zip(&other.histograms) {
            for (n, m) in h.iter_mut().zip(more) {
                *n += m;
            }
        }
        self.frames += other.frames;
    }

    pub fn push_u16(&mut self, pixels: &[u16]) {
        let c = self.histograms.len();
        for (i, &v) in pixels.iter().enumerate() {
            self.histograms[i % c][usize::from(v)] += 1;
        }
        self.frames += 1;
    }

    /// The stats.json entry: each statistic shaped (channels, 1, 1), `count` the frames.
    pub fn to_json(&self) -> Value {
        let shaped = |f: &dyn Fn(&[u64]) -> f64| -> Value {
            Value::from(
                self.histograms
                    .iter()
                    .map(|h| json!([[f(h) * self.scale]]))
                    .collect::<Vec<Value>>(),
            )
        };
        let mut out = serde_json::Map::new();
        out.insert(
            "min".into(),
            shaped(&|h| h.iter().position(|&n| n > 0).unwrap_or(0) as f64),
        );
        out.insert(
            "max".into(),
            shaped(&|h| h.iter().rposition(|&n| n > 0).unwrap_or(0) as f64),
        );
        out.insert("mean".into(), shaped(&|h| histogram_mean(h)));
        out.insert(
            "std".into(),
            shaped(&|h| {
                let m = histogram_mean(h);
                let n: u64 = h.iter().sum();
                (h.iter()
                    .enumerate()
                    .map(|(v, &c)| c as f64 * (v as f64 - m).powi(2))
                    .sum::<f64>()
                    / n.max(1) as f64)
                    .sqrt()
            }),
        );
        for (key, q) in QUANTILES {
            out.insert(key.into(), shaped(&|h| histogram_quantile(h, q)));
        }
        out.insert("count".into(), json!([self.frames]));
        Value::Object(out)
    }
}

fn histogram_mean(h: &[u64]) -> f64 {
    let n: u64 = h.iter().sum();
    h.iter()
        .enumerate()
        .map(|(v, &c)| v as f64 * c as f64)
        .sum::<f64>()
        / n.max(1) as f64
}

/// The value at order statistic `k` (0-based) of a histogram.
fn histogram_order(h: &[u64], k: u64) -> f64 {
    let mut seen = 0;
    for (v, &c) in h.iter().enumerate() {
        seen += c;
        if seen > k {
            return v as f64;
        }
    }
    (h.len() - 1) as f64
}

fn histogram_quantile(h: &[u64], q: f64) -> f64 {
    let n: u64 = h.iter().sum();
    if n == 0 {
        return 0.0;
    }
    let position = q * (n - 1) as f64;
    let (low, high) = (position.floor() as u64, position.ceil() as u64);
    let (a, b) = (histogram_order(h, low), histogram_order(h, high));
    a + (b - a) * (position - low as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_match_numpy_linear_interpolation() {
        // numpy.quantile([1, 2, 4, 8, 16], [0.01, 0.1, 0.5, 0.9, 0.99]) =
        // [1.04, 1.4, 4.0, 12.8, 15.68]
        let sorted = [1.0, 2.0, 4.0, 8.0, 16.0];
        let want = [1.04, 1.4, 4.0, 12.8, 15.68];
        for ((_, q), w) in QUANTILES.iter().zip(want) {
            assert!((quantile_sorted(&sorted, *q) - w).abs() < 1e-12);
        }
    }

    #[test]
    fn merged_statistics_equal_those_of_all_frames_at_once() {
        let rows: Vec<[f64; 2]> = (0..40)
            .map(|i| [f64::from(i * 7 % 13), f64::from(i)])
            .collect();
        let (mut all, mut first, mut second) = (
            VectorStats::new(2),
            VectorStats::new(2),
            VectorStats::new(2),
        );
        for (k, row) in rows.iter().enumerate() {
            all.push(row);
            if k < 15 {
                first.push(row)
            } else {
                second.push(row)
            }
        }
        first.merge(&second);
        assert_eq!(first.to_json(), all.to_json());
        let pixels: Vec<u8> = (0..300u32).map(|i| ((i * 37) % 251) as u8).collect();
        let (mut all, mut first, mut second) = (
            ImageStats::new(3, 256, 1.0 / 255.0),
            ImageStats::new(3, 256, 1.0 / 255.0),
            ImageStats::new(3, 256, 1.0 / 255.0),
        );
        all.push_u8(&pixels[..150]);
        all.push_u8(&pixels[150..]);
        first.push_u8(&pixels[..150]);
        second.push_u8(&pixels[150..]);
        first.merge(&second);
        assert_eq!(first.to_json(), all.to_json());
        assert_eq!(first.to_json()["count"], serde_json::json!([2]));
    }

    #[test]
    fn histogram_statistics_equal_the_direct_ones() {
        let pixels: Vec<u8> = (0..999u32).map(|i| ((i * 37) % 251) as u8).collect();
        let mut image = ImageStats::new(1, 256, 1.0);
        image.push_u8(&pixels);
        let mut direct = VectorStats::new(1);
        for &p in &pixels {
            direct.push(&[f64::from(p)]);
        }
        let (a, b) = (image.to_json(), direct.to_json());
        for key in [
            "min", "max", "mean", "std", "q01", "q10", "q50", "q90", "q99",
        ] {
            let x = a[key][0][0][0].as_f64().unwrap();
            let y = b[key][0].as_f64().unwrap();
            assert!((x - y).abs() < 1e-9, "{key}: {x} vs {y}");
        }
    }
}
