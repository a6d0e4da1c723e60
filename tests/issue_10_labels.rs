//! Issue 10: the upstream phase label CSVs, read as published. A dirty fixture of our own
//! (blank and unknown IDs, trailing spaces, CRLF, unsorted timestamps that jump back, a
//! conflicting duplicate) and all six real files in `../shared/data/` (skipped with a reason
//! when absent, as that folder's README asks).

use std::path::{Path, PathBuf};

use alignsim::formats::rh20t::{LabelFile, LabelMatch};
use alignsim::vocab::phase::Phase;

const DIRTY: &str = "Timestamp,ID \r\n\
1629448209593,nothing\r\n\
1629448209737, reaching \r\n\
1629448209899,\r\n\
1629448210056,Grasping\r\n\
1629448210200,grabbing\r\n\
\r\n\
1629448100000,nothing\r\n\
1629448100150,lifting\r\n\
1629448210056,placing\r\n";

#[test]
fn a_dirty_file_reads_with_its_problems_reported() {
    let path = Path::new("fixture/Camera_1_Labelled_Robot_0004.csv");
    let file = LabelFile::parse(DIRTY, path).unwrap();
    let rows: Vec<(u64, Option<Phase>)> = file
        .rows
        .iter()
        .map(|r| (r.timestamp_ms, r.phase))
        .collect();
    assert_eq!(
        rows,
        [
            (1629448209593, Some(Phase::Nothing)),
            (1629448209737, Some(Phase::Reaching)),
            (1629448209899, None),
            (1629448210056, Some(Phase::Grasping)),
            (1629448210200, None),
            (1629448100000, Some(Phase::Nothing)),
            (1629448100150, Some(Phase::Lifting)),
            (1629448210056, Some(Phase::Placing)),
        ]
    );
    assert_eq!(
        file.rows[5].line, 8,
        "lines count from 1, blank lines included"
    );
    let reasons: Vec<String> = file
        .problems
        .iter()
        .map(|p| format!("{}: {}", p.path, p.reason))
        .collect();
    assert_eq!(reasons.len(), 3, "{reasons:?}");
    assert!(
        reasons
            .iter()
            .any(|r| r.contains(":6:") && r.contains("grabbing")),
        "{reasons:?}"
    );
    assert!(
        reasons
            .iter()
            .any(|r| r.contains("1 row(s) with a blank ID")),
        "{reasons:?}"
    );
    assert!(
        reasons
            .iter()
            .any(|r| r.contains(":10:") && r.contains("also on line 5")),
        "{reasons:?}"
    );
    // Three runs: the timestamp goes back at line 8 and jumps forward by > 2 s at line 10.
    let lengths: Vec<usize> = file.sequences().iter().map(|s| s.len()).collect();
    assert_eq!(lengths, [5, 2, 1]);
    // Lookup does not assume sorted rows: exact, nearest within the tolerance, unmatched.
    let lookup = file.lookup();
    assert_eq!(
        lookup.label_at(1629448100150, 50),
        LabelMatch::Exact(Some(Phase::Lifting))
    );
    assert_eq!(
        lookup.label_at(1629448100190, 50),
        LabelMatch::Nearest {
            phase: Some(Phase::Lifting),
            distance_ms: 40
        }
    );
    assert_eq!(
        lookup.label_at(1629448100075, 100).phase(),
        Some(Phase::Nothing),
        "ties go to the earlier row"
    );
    assert_eq!(lookup.label_at(1629448150000, 80), LabelMatch::Unmatched);
    assert_eq!(
        lookup.label_at(1629448210056, 0),
        LabelMatch::Exact(Some(Phase::Grasping)),
        "the first of conflicting duplicates"
    );
    assert_eq!(lookup.label_at(1629448209899, 0), LabelMatch::Exact(None));
}

#[test]
fn bad_headers_and_timestamps_are_errors_naming_file_and_line() {
    let path = Path::new("labels.csv");
    let error = LabelFile::parse("Time,Phase\n1,nothing\n", path)
        .unwrap_err()
        .to_string();
    assert!(
        error.starts_with("labels.csv:1:") && error.contains("Timestamp,ID"),
        "{error}"
    );
    let error = LabelFile::parse(
        "Timestamp,ID\n1629448209593,nothing\n16294x8209737,reaching\n",
        path,
    )
    .unwrap_err()
    .to_string();
    assert!(
        error.starts_with("labels.csv:3:") && error.contains("16294x8209737"),
        "{error}"
    );
    let error = LabelFile::parse("", path).unwrap_err().to_string();
    assert!(error.contains("empty file"), "{error}");
    let error = LabelFile::read(Path::new("/nonexistent/labels.csv"))
        .unwrap_err()
        .to_string();
    assert!(error.contains("/nonexistent/labels.csv"), "{error}");
}

fn label_dir() -> Option<PathBuf> {
    // The shared data sits beside a checkout, not in it: a skip locally, as
    // ../shared/data/README.md asks, and a failure in CI, which has it.
    super::common::shared_label_dir("issue_10_labels")
}

#[test]
fn every_real_label_file_parses() {
    let Some(dir) = label_dir() else { return };
    let mut names: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "csv"))
        .collect();
    names.sort();
    assert_eq!(names.len(), 6);
    for path in names {
        let file = LabelFile::read(&path).unwrap_or_else(|e| panic!("{e}"));
        let text = std::fs::read_to_string(&path).unwrap();
        let data_lines = text
            .lines()
            .skip(1)
            .filter(|l| !l.trim().is_empty())
            .count();
        assert_eq!(file.rows.len(), data_lines, "{}", path.display());
        let labelled = file.rows.iter().filter(|r| r.phase.is_some()).count();
        assert!(
            labelled as f64 > 0.95 * data_lines as f64,
            "{}: {labelled} of {data_lines} labelled",
            path.display()
        );
        // Every row finds itself, whatever the order of the file.
        let lookup = file.lookup();
        for row in &file.rows {
            assert!(
                matches!(lookup.label_at(row.timestamp_ms, 0), LabelMatch::Exact(_)),
                "{}:{}",
                path.display(),
                row.line
            );
        }
        let name = path.file_name().unwrap().to_string_lossy();
        if name.ends_with("_0004.csv") {
            assert_eq!(file.sequences().len(), 50, "{name}: 50 demonstrations");
        }
        // The published files hold only known phase names and no conflicting duplicates:
        // their one kind of problem is blank IDs.
        for p in &file.problems {
            assert!(
                p.reason.contains("with a blank ID"),
                "{}: {}",
                p.path,
                p.reason
            );
        }
    }
}
