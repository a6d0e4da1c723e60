//! The upstream phase label CSVs: header `Timestamp,ID`, one row per labelled frame, 13-digit
//! millisecond timestamps naming the frame images, ID a phase name (any case, surrounding
//! spaces), sometimes blank. One file holds many demonstrations of one task and camera; a new
//! one starts where the timestamp jumps by more than [`SEQUENCE_GAP_MS`] or goes backwards.
//! Lookup never assumes sorted input.

use std::path::{Path, PathBuf};

pub use crate::formats::episode::Problem;
use crate::vocab::phase::Phase;

/// A timestamp jump (ms) above which, or any step backwards, a new demonstration starts.
pub const SEQUENCE_GAP_MS: u64 = 2000;

/// A label file that cannot be read at all.
#[derive(Debug, thiserror::Error)]
pub enum Rh20tError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}:{line}: {message}")]
    Parse {
        path: String,
        line: usize,
        message: String,
    },
}

/// One row: its timestamp, its phase (`None`: blank or unknown ID) and its line (from 1).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LabelRow {
    pub timestamp_ms: u64,
    pub phase: Option<Phase>,
    pub line: usize,
}

/// A parsed label file, rows in file order.
#[derive(Clone, Debug)]
pub struct LabelFile {
    pub path: PathBuf,
    pub rows: Vec<LabelRow>,
    pub problems: Vec<Problem>,
}

impl LabelFile {
    pub fn read(path: &Path) -> Result<LabelFile, Rh20tError> {
        let text = std::fs::read_to_string(path).map_err(|source| Rh20tError::Io {
            path: path.display().to_string(),
            source,
        })?;
        LabelFile::parse(&text, path)
    }

    /// Parses CSV text (`path` names it in errors and problems). A missing or wrong header and
    /// an unparsable timestamp are errors naming the line; blank and unknown IDs and
    /// conflicting duplicate timestamps are problems.
    pub fn parse(text: &str, path: &Path) -> Result<LabelFile, Rh20tError> {
        let name = path.display().to_string();
        let error = |line: usize, message: String| Rh20tError::Parse {
            path: name.clone(),
            line,
            message,
        };
        let mut lines = text.lines().enumerate();
        let header = lines
            .by_ref()
            .find(|(_, l)| !l.trim().is_empty())
            .map(|(i, l)| (i + 1, l.trim().trim_start_matches('\u{feff}')));
        match header {
            Some((_, h)) if h.replace(' ', "").eq_ignore_ascii_case("Timestamp,ID") => {}
            Some((line, h)) => {
                return Err(error(
                    line,
                    format!("header {h:?}: expected \"Timestamp,ID\""),
                ));
            }
            None => {
                return Err(error(
                    1,
                    "empty file: expected a \"Timestamp,ID\" header".into(),
                ));
            }
        }
        let mut rows = Vec::new();
        let mut problems = Vec::new();
        let mut blank = 0usize;
        for (i, raw) in lines {
            let line = i + 1;
            if raw.trim().is_empty() {
                continue;
            }
            let (ts, id) = raw.split_once(',').unwrap_or((raw, ""));
            let timestamp_ms: u64 = ts.trim().parse().map_err(|_| {
                error(
                    line,
                    format!(
                        "timestamp {:?} is not a whole number of milliseconds",
                        ts.trim()
                    ),
                )
            })?;
            let phase = match Phase::parse_label(id) {
                Ok(Some(p)) => Some(p),
                Ok(None) => {
                    blank += 1;
                    None
                }
                Err(e) => {
                    problems.push(Problem {
                        path: format!("{name}:{line}"),
                        reason: format!("{e}; the row is left unlabelled"),
                    });
                    None
                }
            };
            rows.push(LabelRow {
                timestamp_ms,
                phase,
                line,
            });
        }
        if blank > 0 {
            problems.push(Problem {
                path: name.clone(),
                reason: format!("{blank} row(s) with a blank ID (unlabelled)"),
            });
        }
        let mut sorted: Vec<&LabelRow> = rows.iter().collect();
        sorted.sort_by_key(|r| (r.timestamp_ms, r.line));
        for w in sorted.windows(2) {
            if w[0].timestamp_ms == w[1].timestamp_ms && w[0].phase != w[1].phase {
                problems.push(Problem {
                    path: format!("{name}:{}", w[1].line),
                    reason: format!(
                        "timestamp {} also on line {} with another label; the first is used",
                        w[1].timestamp_ms, w[0].line
                    ),
                });
            }
        }
        Ok(LabelFile {
            path: path.to_path_buf(),
            rows,
            problems,
        })
    }

    /// The demonstrations in file order: runs of rows split where the timestamp jumps by more
    /// than [`SEQUENCE_GAP_MS`] or goes backwards.
    pub fn sequences(&self) -> Vec<&[LabelRow]> {
        let mut out = Vec::new();
        let mut start = 0;
        for i in 1..self.rows.len() {
            let (a, b) = (self.rows[i - 1].timestamp_ms, self.rows[i].timestamp_ms);
            if b < a || b - a > SEQUENCE_GAP_MS {
                out.push(&self.rows[start..i]);
                start = i;
            }
        }
        if start < self.rows.len() {
            out.push(&self.rows[start..]);
        }
        out
    }

    /// A timestamp lookup over every row (sorted internally; the file's order is kept).
    pub fn lookup(&self) -> LabelLookup {
        LabelLookup::from_files(std::slice::from_ref(self))
    }
}

/// How a frame's timestamp found its label.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LabelMatch {
    /// A row with exactly this timestamp (its phase, `None` if blank).
    Exact(Option<Phase>),
    /// No exact row; the nearest within the tolerance, and how far it was.
    Nearest {
        phase: Option<Phase>,
        distance_ms: u64,
    },
    /// No row within the tolerance.
    Unmatched,
}

impl LabelMatch {
    /// The phase, if matched and labelled.
    pub fn phase(self) -> Option<Phase> {
        match self {
            LabelMatch::Exact(p) | LabelMatch::Nearest { phase: p, .. } => p,
            LabelMatch::Unmatched => None,
        }
    }
}

/// Labels by timestamp.
#[derive(Clone, Debug)]
pub struct LabelLookup {
    sorted: Vec<(u64, Option<Phase>)>,
}

impl LabelLookup {
    /// One lookup over several files (the cameras or parts of one task); of equal timestamps
    /// the earlier file's, then the earlier line's, row wins.
    pub fn from_files(files: &[LabelFile]) -> LabelLookup {
        let mut sorted: Vec<(u64, usize, usize, Option<Phase>)> = files
            .iter()
            .enumerate()
            .flat_map(|(f, file)| {
                file.rows
                    .iter()
                    .map(move |r| (r.timestamp_ms, f, r.line, r.phase))
            })
            .collect();
        sorted.sort_by_key(|&(ts, f, line, _)| (ts, f, line));
        sorted.dedup_by_key(|&mut (ts, _, _, _)| ts);
        LabelLookup {
            sorted: sorted.into_iter().map(|(ts, _, _, p)| (ts, p)).collect(),
        }
    }

    /// Rows in the lookup (distinct timestamps).
    pub fn len(&self) -> usize {
        self.sorted.len()
    }

    pub fn is_empty(&self) -> bool {
        self.sorted.is_empty()
    }

    /// The label of a frame at `timestamp_ms`: the exact row, else the nearest row within
    /// `tolerance_ms` (use half the frame gap); ties go to the earlier row.
    pub fn label_at(&self, timestamp_ms: u64, tolerance_ms: u64) -> LabelMatch {
        let nearest = crate::formats::episode::read::nearest_in_sorted(
            &self.sorted,
            timestamp_ms,
            tolerance_ms,
            |r| r.0,
        );
        match nearest.map(|k| (self.sorted[k].1, self.sorted[k].0.abs_diff(timestamp_ms))) {
            Some((phase, 0)) => LabelMatch::Exact(phase),
            Some((phase, distance_ms)) => LabelMatch::Nearest { phase, distance_ms },
            _ => LabelMatch::Unmatched,
        }
    }
}
