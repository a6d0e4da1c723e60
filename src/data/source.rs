//! What a `--data` value names: an alignsim folder (`DIR`), real RH20T data
//! (`rh20t:ROOT[:labels=DIR][:camera=SERIAL][:depth_root=DIR][:include_failed]`), or a LeRobot
//! v3 dataset (`lerobot:LRDIR`, read through a cached import: [`crate::formats::lerobot::cache`]). The value
//! travels through runs as the path it was given (split.json records the normalised spec), so
//! every train/eval/experiment command takes either.

use std::path::{Path, PathBuf};

use super::DataError;
use crate::formats::rh20t::ReadOptions;

/// The prefix of an RH20T `--data` value.
pub const RH20T_PREFIX: &str = "rh20t:";
/// The prefix of a LeRobot `--data` value.
pub const LEROBOT_PREFIX: &str = "lerobot:";

/// One `--data` value, parsed.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum DataSource {
    /// alignsim's output (or anything in its layout).
    Synthetic(PathBuf),
    /// The RH20T release (see [`crate::formats::rh20t::Dataset`]).
    Rh20t { root: PathBuf, options: ReadOptions },
    /// A LeRobot v3 dataset folder (holding `meta/info.json`).
    Lerobot(PathBuf),
}

impl DataSource {
    /// Parses a `--data` value; an error names the value and what was expected.
    pub fn parse(value: &Path) -> Result<DataSource, DataError> {
        let text = value.to_string_lossy();
        if let Some(root) = text.strip_prefix(LEROBOT_PREFIX) {
            if root.is_empty() {
                return Err(DataError::Invalid(format!(
                    "--data {text}: expected lerobot:LRDIR (a LeRobot v3 dataset folder)"
                )));
            }
            return Ok(DataSource::Lerobot(root.into()));
        }
        let Some(rest) = text.strip_prefix(RH20T_PREFIX) else {
            return Ok(DataSource::Synthetic(value.to_path_buf()));
        };
        let mut parts = rest.split(':');
        let root = parts.next().filter(|r| !r.is_empty()).ok_or_else(|| {
            DataError::Invalid(format!(
                "--data {text}: expected rh20t:ROOT[:labels=DIR][:camera=SERIAL][:depth_root=DIR][:include_failed]"
            ))
        })?;
        let mut options = ReadOptions::default();
        for part in parts {
            let (key, val) = part.split_once('=').unwrap_or((part, ""));
            match (key, val) {
                ("labels", dir) if !dir.is_empty() => options.labels = Some(dir.into()),
                ("camera", serial) if !serial.is_empty() => options.camera = Some(serial.into()),
                ("depth_root", dir) if !dir.is_empty() => options.depth_root = Some(dir.into()),
                ("include_failed", "") => options.include_failed = true,
                _ => {
                    return Err(DataError::Invalid(format!(
                        "--data {text}: unknown or empty option `{part}` (expected labels=DIR, \
                         camera=SERIAL, depth_root=DIR or include_failed)"
                    )));
                }
            }
        }
        Ok(DataSource::Rh20t {
            root: root.into(),
            options,
        })
    }

    /// The source kind's name, as `--mix` spells it.
    pub fn kind(&self) -> &'static str {
        match self {
            DataSource::Synthetic(_) => "synthetic",
            DataSource::Rh20t { .. } => "rh20t",
            DataSource::Lerobot(_) => "lerobot",
        }
    }

    /// The folder the data lives in.
    pub fn root(&self) -> &Path {
        match self {
            DataSource::Synthetic(root)
            | DataSource::Rh20t { root, .. }
            | DataSource::Lerobot(root) => root,
        }
    }

    /// The same source with absolute paths, as a `--data` value (what split.json records, so
    /// `--data data` and `--data /abs/data` name the same source).
    pub fn normalised(&self) -> PathBuf {
        let abs = |p: &Path| p.canonicalize().unwrap_or_else(|_| p.to_path_buf());
        match self {
            DataSource::Synthetic(root) => abs(root),
            DataSource::Lerobot(root) => {
                PathBuf::from(format!("{LEROBOT_PREFIX}{}", abs(root).display()))
            }
            DataSource::Rh20t { root, options } => {
                let mut spec = format!("{RH20T_PREFIX}{}", abs(root).display());
                if let Some(labels) = &options.labels {
                    spec.push_str(&format!(":labels={}", abs(labels).display()));
                }
                if let Some(camera) = &options.camera {
                    spec.push_str(&format!(":camera={camera}"));
                }
                if let Some(depth) = &options.depth_root {
                    spec.push_str(&format!(":depth_root={}", abs(depth).display()));
                }
                if options.include_failed {
                    spec.push_str(":include_failed");
                }
                PathBuf::from(spec)
            }
        }
    }
}

/// Per-source sampling weights (`--mix rh20t=1,synthetic=0.5`): each training draw picks a
/// source kind with probability proportional to its weight (among the kinds present), then a
/// sample within it as the sampler would. Empty: every sample equally likely.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(transparent)]
pub struct Mix(pub std::collections::BTreeMap<String, f64>);

impl Mix {
    /// Parses `kind=weight[,kind=weight...]`; kinds are those of [`SOURCE_KINDS`], weights
    /// finite and non-negative, not all zero.
    pub fn parse(text: &str) -> Result<Mix, DataError> {
        let mut weights = std::collections::BTreeMap::new();
        for part in text.split(',').filter(|p| !p.trim().is_empty()) {
            let bad = || {
                DataError::Invalid(format!(
                    "--mix {text}: `{part}` is not KIND=WEIGHT (KIND synthetic, rh20t or lerobot, WEIGHT >= 0)"
                ))
            };
            let (kind, weight) = part.split_once('=').ok_or_else(bad)?;
            let kind = kind.trim();
            let weight: f64 = weight.trim().parse().map_err(|_| bad())?;
            if !SOURCE_KINDS.contains(&kind) || !weight.is_finite() || weight < 0.0 {
                return Err(bad());
            }
            weights.insert(kind.to_string(), weight);
        }
        if !weights.is_empty() && weights.values().all(|w| *w == 0.0) {
            return Err(DataError::Invalid(format!(
                "--mix {text}: every weight is 0"
            )));
        }
        Ok(Mix(weights))
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// The weight of a kind (1 when not named).
    pub fn weight(&self, kind: &str) -> f64 {
        self.0.get(kind).copied().unwrap_or(1.0)
    }

    /// Weights in [`SOURCE_KINDS`] order.
    pub fn kind_weights(&self) -> Vec<f64> {
        SOURCE_KINDS.iter().map(|k| self.weight(k)).collect()
    }
}

/// Source kinds, in the order [`Mix::kind_weights`] and [`kind_index`] use.
pub const SOURCE_KINDS: [&str; 3] = ["synthetic", "rh20t", "lerobot"];

/// Position of a kind in [`SOURCE_KINDS`].
pub fn kind_index(kind: &str) -> usize {
    SOURCE_KINDS.iter().position(|k| *k == kind).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_and_errors_name_the_value() {
        assert_eq!(
            DataSource::parse(Path::new("data/x")).unwrap(),
            DataSource::Synthetic("data/x".into())
        );
        let DataSource::Rh20t { root, options } =
            DataSource::parse(Path::new("rh20t:/r/RH20T:labels=/l:camera=104122061850")).unwrap()
        else {
            panic!("rh20t")
        };
        assert_eq!(root, Path::new("/r/RH20T"));
        assert_eq!(options.labels.as_deref(), Some(Path::new("/l")));
        assert_eq!(options.camera.as_deref(), Some("104122061850"));
        assert!(!options.include_failed);
        for bad in ["rh20t:", "rh20t:/r:colour=x", "rh20t:/r:labels="] {
            let e = DataSource::parse(Path::new(bad)).unwrap_err().to_string();
            assert!(e.contains(bad), "{e}");
        }
        let spec = DataSource::parse(Path::new("rh20t:/nonexistent:include_failed:camera=c"))
            .unwrap()
            .normalised();
        assert_eq!(
            spec,
            Path::new("rh20t:/nonexistent:camera=c:include_failed")
        );
    }

    #[test]
    fn mixes_parse_and_refuse_nonsense() {
        let mix = Mix::parse("rh20t=1,synthetic=0.5").unwrap();
        assert_eq!((mix.weight("rh20t"), mix.weight("synthetic")), (1.0, 0.5));
        assert!(Mix::parse("").unwrap().is_empty());
        for bad in [
            "real=1",
            "rh20t=-1",
            "rh20t",
            "rh20t=x",
            "rh20t=0,synthetic=0",
        ] {
            assert!(Mix::parse(bad).is_err(), "{bad}");
        }
    }
}
