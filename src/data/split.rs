//! Train/val/test splits by episode pair (default), scene or user. The unit of a split is a
//! group of episodes that must not be separated: by episode, a robot episode and its `_human`
//! twin form one group, so a pair never straddles two splits. Written to `RUN/split.json` and
//! reused by `eval`, so test episodes are never seen in training.

use std::collections::{BTreeMap, BTreeSet};

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::DataError;
use super::index::{RootInfo, SampleIndex};

/// What a split keeps together.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SplitBy {
    /// An episode and its human/robot twin (same root, task, user, scene, cfg).
    #[default]
    Episode,
    /// All episodes of a scene number (within a root).
    Scene,
    /// All episodes of a user id (across roots).
    User,
}

impl crate::vocab::choice::Choice for SplitBy {
    const CHOICES: &'static [crate::vocab::choice::Named<Self>] = &[
        crate::vocab::choice::Named {
            value: SplitBy::Episode,
            name: "episode",
            aliases: &[],
            help: "An episode and its human/robot twin (the default)",
        },
        crate::vocab::choice::Named {
            value: SplitBy::Scene,
            name: "scene",
            aliases: &[],
            help: "All episodes of a scene number (within a root)",
        },
        crate::vocab::choice::Named {
            value: SplitBy::User,
            name: "user",
            aliases: &[],
            help: "All episodes of a user id (across roots)",
        },
    ];
}

/// Which part of a split.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SplitName {
    Train,
    Val,
    Test,
}

/// How to split. Defaults: by episode, seed 0, 70/20/10.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SplitConfig {
    pub split_by: SplitBy,
    pub seed: u64,
    /// Fractions of groups for train, val and test; they must sum to 1.
    pub train_fraction: f64,
    pub val_fraction: f64,
    pub test_fraction: f64,
    /// Data roots (positions in the `--data` list, from 0) whose episodes all go to train:
    /// augmentation data that must never be validated or tested on. The fractions split the
    /// other roots' groups, exactly as they would without these roots. Default none.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub train_only_roots: Vec<usize>,
}

impl Default for SplitConfig {
    fn default() -> SplitConfig {
        SplitConfig {
            split_by: SplitBy::Episode,
            seed: 0,
            train_fraction: 0.7,
            val_fraction: 0.2,
            test_fraction: 0.1,
            train_only_roots: Vec::new(),
        }
    }
}

/// What resolving a split's part does with an episode the index lacks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Absent {
    /// An error naming it.
    Error,
    /// Left out when its root is another dataset (manifest hashes differ); else an error.
    OtherDatasets,
    /// Left out.
    Any,
}

/// A split: episode ids ("ROOT_INDEX/NAME") per part, and the roots they refer to.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Split {
    pub config: SplitConfig,
    pub roots: Vec<RootInfo>,
    pub train: Vec<String>,
    pub val: Vec<String>,
    pub test: Vec<String>,
}

fn group_key(index: &SampleIndex, e: usize, by: SplitBy) -> String {
    let episode = &index.episodes[e];
    match by {
        SplitBy::Episode => episode.pair_key(),
        SplitBy::Scene => format!("{}/scene_{:04}", episode.root, episode.scene),
        SplitBy::User => format!("user_{:04}", episode.user),
    }
}

impl SplitConfig {
    /// How many of `n` groups go to [train, val, test]: every part with a positive fraction
    /// gets at least one group (when `n` allows), test and val their rounded shares, train the
    /// rest.
    pub fn part_sizes(&self, n: usize) -> [usize; 3] {
        let count = |f: f64| {
            if f > 0.0 {
                ((f * n as f64).round() as usize).max(1)
            } else {
                0
            }
        };
        let n_test = count(self.test_fraction).min(n);
        let n_val = count(self.val_fraction)
            .min((n - n_test).saturating_sub(usize::from(self.train_fraction > 0.0)));
        [n - n_test - n_val, n_val, n_test]
    }
}

impl Split {
    /// Splits the index's episodes by groups, seeded.
    pub fn new(index: &SampleIndex, config: &SplitConfig) -> Result<Split, DataError> {
        let fractions = [
            config.train_fraction,
            config.val_fraction,
            config.test_fraction,
        ];
        if fractions.iter().any(|f| !(0.0..=1.0).contains(f))
            || (fractions.iter().sum::<f64>() - 1.0).abs() > 1e-9
        {
            return Err(DataError::Invalid(format!(
                "split fractions {fractions:?}: expected values in [0, 1] summing to 1"
            )));
        }
        if let Some(&r) = config
            .train_only_roots
            .iter()
            .find(|&&r| r >= index.roots.len())
        {
            return Err(DataError::Invalid(format!(
                "split.train_only_roots: root {r} does not exist ({} data folder(s), counted from 0)",
                index.roots.len()
            )));
        }
        let train_only = |e: usize| config.train_only_roots.contains(&index.episodes[e].root);
        let mut groups: BTreeMap<String, Vec<usize>> = BTreeMap::new();
        let mut forced: BTreeMap<String, Vec<usize>> = BTreeMap::new();
        for e in 0..index.episodes.len() {
            let key = group_key(index, e, config.split_by);
            if train_only(e) {
                forced.entry(key).or_default().push(e);
            } else {
                groups.entry(key).or_default().push(e);
            }
        }
        if let Some(key) = forced.keys().find(|k| groups.contains_key(*k)) {
            return Err(DataError::Invalid(format!(
                "split by {:?}: group {key} has episodes in train-only and in other roots; split \
                 by episode, or keep that group in one kind of root",
                config.split_by
            )));
        }
        let mut keys: Vec<String> = groups.keys().cloned().collect();
        let n = keys.len();
        let needed = fractions.iter().filter(|&&f| f > 0.0).count();
        if n < needed {
            return Err(DataError::Invalid(format!(
                "split by {:?}: {n} group(s) found, at least {needed} needed (one per non-empty part)",
                config.split_by
            )));
        }
        keys.shuffle(&mut ChaCha8Rng::seed_from_u64(config.seed));
        let [_, n_val, n_test] = config.part_sizes(n);
        let ids = |range: &[String]| -> Vec<String> {
            let mut out: Vec<String> = range
                .iter()
                .flat_map(|k| groups[k].iter().map(|&e| index.episodes[e].id()))
                .collect();
            out.sort();
            out
        };
        let mut train = ids(&keys[n_test + n_val..]);
        train.extend(
            forced
                .values()
                .flat_map(|g| g.iter().map(|&e| index.episodes[e].id())),
        );
        train.sort();
        Ok(Split {
            config: config.clone(),
            roots: index.roots.clone(),
            test: ids(&keys[..n_test]),
            val: ids(&keys[n_test..n_test + n_val]),
            train,
        })
    }

    pub fn part(&self, name: SplitName) -> &[String] {
        match name {
            SplitName::Train => &self.train,
            SplitName::Val => &self.val,
            SplitName::Test => &self.test,
        }
    }

    /// Episode indices of `index` in a part. `index` may be built over other root paths than
    /// the split's (data moved, or listed in another order): roots are matched by manifest hash
    /// where both have one, else by path. An episode of the split that the index lacks is an
    /// error, so an evaluation never silently shrinks.
    pub fn episodes_in(&self, index: &SampleIndex, name: SplitName) -> Result<Vec<u32>, DataError> {
        self.resolve(index, name, Absent::Error)
    }

    /// [`Split::episodes_in`], leaving out the episodes of the split's roots that are provably
    /// not in `index`: their manifest hash differs from every root of the index (another
    /// dataset, so none of its episodes can be one of the index's). A root without a manifest
    /// (real RH20T) cannot be told apart from moved data and is still an error when absent.
    pub fn episodes_in_shared_roots(
        &self,
        index: &SampleIndex,
        name: SplitName,
    ) -> Result<Vec<u32>, DataError> {
        self.resolve(index, name, Absent::OtherDatasets)
    }

    /// The episodes of a part that `index` holds, leaving out every one it lacks (what an
    /// evaluation on other data checks: which of the episodes it scores the run trained on).
    pub fn episodes_present(&self, index: &SampleIndex, name: SplitName) -> Vec<u32> {
        self.resolve(index, name, Absent::Any)
            .expect("resolving without errors for absent episodes")
    }

    fn resolve(
        &self,
        index: &SampleIndex,
        name: SplitName,
        absent: Absent,
    ) -> Result<Vec<u32>, DataError> {
        let mut root_map = BTreeMap::new();
        let mut other_datasets = BTreeSet::new();
        for (r, root) in self.roots.iter().enumerate() {
            let found = index.roots.iter().position(|other| {
                match (&root.manifest_sha256, &other.manifest_sha256) {
                    (Some(a), Some(b)) => a == b,
                    _ => {
                        other.path == root.path
                            || root.path.canonicalize().is_ok_and(|p| p == other.path)
                    }
                }
            });
            match found {
                Some(found) => {
                    root_map.insert(r, found);
                }
                None if root.manifest_sha256.is_some() => {
                    other_datasets.insert(r);
                }
                None => {}
            }
        }
        let by_id: BTreeMap<String, u32> = index
            .episodes
            .iter()
            .enumerate()
            .map(|(i, e)| (e.id(), i as u32))
            .collect();
        let mut out = Vec::new();
        for id in self.part(name) {
            let (root, episode_name) = id.split_once('/').unwrap_or(("", id));
            if absent == Absent::OtherDatasets
                && root
                    .parse::<usize>()
                    .is_ok_and(|r| other_datasets.contains(&r))
            {
                continue;
            }
            let mapped = root
                .parse::<usize>()
                .ok()
                .and_then(|r| root_map.get(&r))
                .map(|r| format!("{r}/{episode_name}"));
            match mapped.as_ref().and_then(|m| by_id.get(m)) {
                Some(&e) => out.push(e),
                None if absent == Absent::Any => {}
                None => {
                    let root_path = root
                        .parse::<usize>()
                        .ok()
                        .and_then(|r| self.roots.get(r))
                        .map_or_else(|| "?".to_string(), |r| r.path.display().to_string());
                    return Err(DataError::Invalid(format!(
                        "the run's {name:?} split lists {episode_name} of {root_path}, which the \
                         given --data folders do not hold"
                    )));
                }
            }
        }
        out.sort_unstable();
        Ok(out)
    }

    /// Episode ids that occur in more than one part (empty for a valid split).
    pub fn overlaps(&self) -> BTreeSet<String> {
        let train: BTreeSet<&String> = self.train.iter().collect();
        let val: BTreeSet<&String> = self.val.iter().collect();
        self.test
            .iter()
            .filter(|e| train.contains(e) || val.contains(e))
            .chain(self.val.iter().filter(|e| train.contains(e)))
            .cloned()
            .collect()
    }
}
