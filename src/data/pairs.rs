//! Paired demonstrations for joint training: a human episode and its robot twin (same pair
//! key: root, task, user, scene, cfg), with the common timeline of their labelled frames.
//! Splits group twins (every [`super::SplitBy`] keeps them together), so a pair never
//! straddles two splits; [`aligned_pairs`] only pairs episodes of one split.

use std::collections::BTreeMap;

use super::{DataError, Sample, SampleIndex, Split, SplitName};
use crate::align::{self, Timeline};
use crate::scene::Embodiment;
use crate::vocab::phase::Phase;

/// Where a pair's common timeline comes from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AlignmentMethod {
    /// Synthetic pairs: the physical phase segments (the generator's labels) by progress.
    #[default]
    Progress,
    /// Labelled real pairs: the label segments by progress.
    Labels,
    /// Unlabelled pairs: DTW between the two branches' predictions, re-estimated in training.
    Dtw,
}

impl crate::vocab::choice::Choice for AlignmentMethod {
    const CHOICES: &'static [crate::vocab::choice::Named<Self>] = &[
        crate::vocab::choice::Named {
            value: AlignmentMethod::Progress,
            name: "progress",
            aliases: &[],
            help: "Synthetic pairs: physical phase segments by progress (the default)",
        },
        crate::vocab::choice::Named {
            value: AlignmentMethod::Labels,
            name: "labels",
            aliases: &[],
            help: "Labelled pairs: label segments by progress",
        },
        crate::vocab::choice::Named {
            value: AlignmentMethod::Dtw,
            name: "dtw",
            aliases: &[],
            help: "Unlabelled pairs: DTW between the branches' predictions, re-estimated every epoch",
        },
    ];
}

/// A human episode, its robot twin, their labelled frames in frame order and, for the
/// label-based methods, their common timeline (positions into `human` and `robot`).
#[derive(Clone, Debug)]
pub struct AlignedPair {
    pub key: String,
    pub human_episode: u32,
    pub robot_episode: u32,
    pub human: Vec<Sample>,
    pub robot: Vec<Sample>,
    /// Empty for [`AlignmentMethod::Dtw`] until predictions exist.
    pub timeline: Timeline,
}

/// The pairs of one split part whose two episodes both have labelled frames, in pair-key
/// order; an episode without a twin in the part is left out.
pub fn aligned_pairs(
    index: &SampleIndex,
    split: &Split,
    part: SplitName,
    method: AlignmentMethod,
) -> Result<Vec<AlignedPair>, DataError> {
    let episodes = split.episodes_in(index, part)?;
    let mut twins: BTreeMap<String, (Option<u32>, Option<u32>)> = BTreeMap::new();
    for &e in &episodes {
        let r = &index.episodes[e as usize];
        let slot = twins.entry(r.pair_key()).or_default();
        match r.embodiment {
            Embodiment::Human => slot.0 = Some(e),
            Embodiment::Robot => slot.1 = Some(e),
        }
    }
    let mut by_episode: BTreeMap<u32, Vec<Sample>> = BTreeMap::new();
    for s in index.samples_of(&episodes) {
        by_episode.entry(s.episode).or_default().push(s);
    }
    let mut out = Vec::new();
    for (key, slot) in twins {
        let (Some(h), Some(r)) = slot else { continue };
        let (Some(human), Some(robot)) = (by_episode.get(&h), by_episode.get(&r)) else {
            continue;
        };
        let (mut human, mut robot) = (human.clone(), robot.clone());
        human.sort_by_key(|s| s.frame);
        robot.sort_by_key(|s| s.frame);
        let timeline = match method {
            AlignmentMethod::Dtw => Vec::new(),
            AlignmentMethod::Progress | AlignmentMethod::Labels => {
                let labels = |v: &[Sample]| v.iter().map(|s| s.label).collect::<Vec<Phase>>();
                align::progress_timeline(&labels(&human), &labels(&robot)).map_err(|e| {
                    DataError::Invalid(format!(
                        "pair {} / {}: {e}",
                        index.episodes[h as usize].id(),
                        index.episodes[r as usize].id()
                    ))
                })?
            }
        };
        out.push(AlignedPair {
            key,
            human_episode: h,
            robot_episode: r,
            human,
            robot,
            timeline,
        });
    }
    Ok(out)
}
