//! The eight phase classes shared by human intentions and robot actions, their names, the
//! mapping to the two upstream index orders, and the phase grammar a pick-and-place follows.
//!
//! Canonical order (index 0..7) is reference.md's: Reaching, Grasping, Lifting, Holding,
//! Transporting, Placing, Releasing, Nothing. Upstream orders are mapped at I/O only.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// One phase of a pick-and-place demonstration.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    Reaching,
    Grasping,
    Lifting,
    Holding,
    Transporting,
    Placing,
    Releasing,
    Nothing,
}

/// Upstream robot branch order: nothing 0, reaching 1, grasping 2, lifting 3, transporting 4,
/// holding 5, placing 6, releasing 7.
const UPSTREAM_ROBOT_ORDER: [Phase; Phase::COUNT] = [
    Phase::Nothing,
    Phase::Reaching,
    Phase::Grasping,
    Phase::Lifting,
    Phase::Transporting,
    Phase::Holding,
    Phase::Placing,
    Phase::Releasing,
];

impl Phase {
    /// Number of phase classes.
    pub const COUNT: usize = 8;

    /// All phases in canonical order.
    pub const ALL: [Phase; Phase::COUNT] = [
        Phase::Reaching,
        Phase::Grasping,
        Phase::Lifting,
        Phase::Holding,
        Phase::Transporting,
        Phase::Placing,
        Phase::Releasing,
        Phase::Nothing,
    ];

    /// Canonical index (0..7).
    pub fn index(self) -> usize {
        self as usize
    }

    /// Phase at a canonical index, `None` when out of range.
    pub fn from_index(index: usize) -> Option<Phase> {
        Phase::ALL.get(index).copied()
    }

    /// Lower-case name, as used in RH20T label CSVs and alignsim's JSON.
    pub fn name(self) -> &'static str {
        match self {
            Phase::Reaching => "reaching",
            Phase::Grasping => "grasping",
            Phase::Lifting => "lifting",
            Phase::Holding => "holding",
            Phase::Transporting => "transporting",
            Phase::Placing => "placing",
            Phase::Releasing => "releasing",
            Phase::Nothing => "nothing",
        }
    }

    /// Capitalised display name ("Reaching").
    pub fn display_name(self) -> &'static str {
        match self {
            Phase::Reaching => "Reaching",
            Phase::Grasping => "Grasping",
            Phase::Lifting => "Lifting",
            Phase::Holding => "Holding",
            Phase::Transporting => "Transporting",
            Phase::Placing => "Placing",
            Phase::Releasing => "Releasing",
            Phase::Nothing => "Nothing",
        }
    }

    /// Parses a label as found in real CSVs: surrounding whitespace is trimmed and case ignored.
    /// A blank value is "no label" (`Ok(None)`); anything else that is not a phase is an error.
    pub fn parse_label(value: &str) -> Result<Option<Phase>, PhaseParseError> {
        let trimmed = value.trim();
        if trimmed.is_empty() {
            return Ok(None);
        }
        Phase::ALL
            .into_iter()
            .find(|phase| phase.name().eq_ignore_ascii_case(trimmed))
            .map(Some)
            .ok_or_else(|| PhaseParseError {
                value: value.to_string(),
            })
    }

    /// Index in the upstream human branch's order (identical to canonical).
    pub fn upstream_human_index(self) -> usize {
        self.index()
    }

    /// Phase at an upstream human branch index.
    pub fn from_upstream_human_index(index: usize) -> Option<Phase> {
        Phase::from_index(index)
    }

    /// Index in the upstream robot branch's order.
    pub fn upstream_robot_index(self) -> usize {
        UPSTREAM_ROBOT_ORDER
            .iter()
            .position(|&phase| phase == self)
            .expect("every phase is in the upstream robot order")
    }

    /// Phase at an upstream robot branch index.
    pub fn from_upstream_robot_index(index: usize) -> Option<Phase> {
        UPSTREAM_ROBOT_ORDER.get(index).copied()
    }

    /// Whether a segment of `next` may directly follow a segment of `self` in a pick-and-place.
    ///
    /// The grammar admits what real RH20T labels show (pauses while reaching or before closing,
    /// holding before or after transporting, a lift too short to label, placing skipped) and
    /// forbids what is physically impossible (lifting without grasping, placing without having
    /// carried the object, releasing what was never held).
    pub fn may_precede(self, next: Phase) -> bool {
        use Phase::*;
        matches!(
            (self, next),
            (Nothing, Reaching | Grasping)
                | (Reaching, Nothing | Grasping)
                | (
                    Grasping,
                    Lifting | Holding | Transporting | Reaching | Nothing
                )
                | (Lifting, Holding | Transporting | Placing)
                | (Holding, Transporting | Placing | Releasing)
                | (Transporting, Holding | Placing | Releasing)
                | (Placing, Releasing)
                | (Releasing, Nothing | Reaching)
        )
    }
}

impl fmt::Display for Phase {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.display_name())
    }
}

impl FromStr for Phase {
    type Err = PhaseParseError;

    /// Like [`Phase::parse_label`], but a blank value is an error too.
    fn from_str(value: &str) -> Result<Self, Self::Err> {
        Phase::parse_label(value)?.ok_or_else(|| PhaseParseError {
            value: value.to_string(),
        })
    }
}

/// A label string that names no phase.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "{value:?} is not a phase (expected one of reaching, grasping, lifting, holding, transporting, placing, releasing, nothing)"
)]
pub struct PhaseParseError {
    pub value: String,
}

/// A label sequence that breaks the phase grammar.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum GrammarError {
    #[error("frame {frame}: {next} cannot follow {previous}")]
    Transition {
        frame: usize,
        previous: Phase,
        next: Phase,
    },
    #[error("frame 0: a demonstration cannot start with {first}")]
    Start { first: Phase },
}

/// Checks a per-frame label sequence against [`Phase::may_precede`]. A demonstration starts with
/// Nothing or Reaching.
pub fn check_grammar(labels: &[Phase]) -> Result<(), GrammarError> {
    let Some(&first) = labels.first() else {
        return Ok(());
    };
    if !matches!(first, Phase::Nothing | Phase::Reaching) {
        return Err(GrammarError::Start { first });
    }
    for (frame, pair) in labels.windows(2).enumerate() {
        let (previous, next) = (pair[0], pair[1]);
        if previous != next && !previous.may_precede(next) {
            return Err(GrammarError::Transition {
                frame: frame + 1,
                previous,
                next,
            });
        }
    }
    Ok(())
}

/// Collapses a per-frame sequence into (phase, run length) segments.
pub fn segments(labels: &[Phase]) -> Vec<(Phase, usize)> {
    let mut out: Vec<(Phase, usize)> = Vec::new();
    for &phase in labels {
        match out.last_mut() {
            Some((last, count)) if *last == phase => *count += 1,
            _ => out.push((phase, 1)),
        }
    }
    out
}

/// Maximal runs of one label: (phase, first frame, length).
pub fn runs(labels: &[Phase]) -> Vec<(Phase, usize, usize)> {
    let mut start = 0;
    segments(labels)
        .into_iter()
        .map(|(p, len)| {
            let run = (p, start, len);
            start += len;
            run
        })
        .collect()
}

/// Frames per phase, indexed canonically.
pub fn histogram(labels: &[Phase]) -> [usize; Phase::COUNT] {
    let mut counts = [0; Phase::COUNT];
    for phase in labels {
        counts[phase.index()] += 1;
    }
    counts
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parsing_trims_and_ignores_case() {
        assert_eq!(Phase::parse_label("reaching "), Ok(Some(Phase::Reaching)));
        assert_eq!(Phase::parse_label(" GRASPING"), Ok(Some(Phase::Grasping)));
        assert_eq!(Phase::parse_label(""), Ok(None));
        assert_eq!(Phase::parse_label("  \t"), Ok(None));
        assert!(Phase::parse_label("grab").is_err());
        assert!("".parse::<Phase>().is_err());
        assert_eq!("Nothing".parse::<Phase>(), Ok(Phase::Nothing));
        for phase in Phase::ALL {
            assert_eq!(phase.name().parse::<Phase>(), Ok(phase));
            assert_eq!(phase.to_string().parse::<Phase>(), Ok(phase));
        }
    }

    #[test]
    fn upstream_orders_round_trip() {
        // Upstream robot branch: nothing 0, reaching 1, grasping 2, lifting 3, transporting 4,
        // holding 5, placing 6, releasing 7.
        let robot: Vec<&str> = (0..8)
            .map(|i| Phase::from_upstream_robot_index(i).unwrap().name())
            .collect();
        assert_eq!(
            robot,
            [
                "nothing",
                "reaching",
                "grasping",
                "lifting",
                "transporting",
                "holding",
                "placing",
                "releasing"
            ]
        );
        for phase in Phase::ALL {
            assert_eq!(
                Phase::from_upstream_robot_index(phase.upstream_robot_index()),
                Some(phase)
            );
            assert_eq!(
                Phase::from_upstream_human_index(phase.upstream_human_index()),
                Some(phase)
            );
        }
        assert_eq!(Phase::Holding.upstream_robot_index(), 5);
        assert_eq!(Phase::Holding.index(), 3);
        assert_eq!(Phase::from_upstream_robot_index(8), None);
    }

    #[test]
    fn grammar_accepts_full_demo_and_rejects_impossible_orders() {
        use Phase::*;
        let good = [
            Nothing,
            Reaching,
            Reaching,
            Grasping,
            Lifting,
            Holding,
            Transporting,
            Placing,
            Releasing,
            Nothing,
        ];
        assert_eq!(check_grammar(&good), Ok(()));
        assert_eq!(
            check_grammar(&[Nothing, Reaching, Lifting]),
            Err(GrammarError::Transition {
                frame: 2,
                previous: Reaching,
                next: Lifting
            })
        );
        assert!(check_grammar(&[Reaching, Grasping, Placing]).is_err());
        assert!(check_grammar(&[Nothing, Reaching, Releasing]).is_err());
        assert_eq!(
            check_grammar(&[Grasping]),
            Err(GrammarError::Start { first: Grasping })
        );
        assert_eq!(
            segments(&good)[1],
            (Reaching, 2),
            "runs collapse into one segment"
        );
        assert_eq!(histogram(&good)[Nothing.index()], 2);
    }
}
