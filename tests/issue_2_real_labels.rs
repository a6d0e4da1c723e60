//! Issue 2: the phase parser on real, dirty RH20T labels (`../shared/data/`), and the phase
//! grammar against what human labellers actually wrote. Skipped, with a printed reason, when the
//! shared data is absent.

use std::path::PathBuf;

use alignsim::vocab::phase::{self, Phase};

fn label_dir() -> Option<PathBuf> {
    super::common::shared_label_dir("issue_2_real_labels")
}

/// (timestamp, raw ID) rows of one CSV, header checked.
fn rows(path: &std::path::Path) -> Vec<(u64, String)> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().map(str::trim),
        Some("Timestamp,ID"),
        "{}",
        path.display()
    );
    lines
        .filter(|l| !l.trim().is_empty())
        .map(|line| {
            let (ts, id) = line.split_once(',').unwrap_or((line, ""));
            (
                ts.trim()
                    .parse()
                    .unwrap_or_else(|_| panic!("{}: bad timestamp {ts:?}", path.display())),
                id.to_string(),
            )
        })
        .collect()
}

/// Splits rows into demonstrations where the timestamp jumps by more than 2 s or goes back.
fn sequences(rows: &[(u64, Option<Phase>)]) -> Vec<Vec<Phase>> {
    let mut out: Vec<Vec<Phase>> = vec![Vec::new()];
    for (i, &(ts, label)) in rows.iter().enumerate() {
        if i > 0 {
            let previous = rows[i - 1].0;
            if ts < previous || ts - previous > 2000 {
                out.push(Vec::new());
            }
        }
        if let Some(label) = label {
            out.last_mut().unwrap().push(label);
        }
    }
    out
}

#[test]
fn every_real_label_parses() {
    let Some(dir) = label_dir() else { return };
    let mut files = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "csv") {
            continue;
        }
        files += 1;
        let rows = rows(&path);
        let parsed: Vec<(u64, Option<Phase>)> = rows
            .iter()
            .map(|(ts, id)| {
                (
                    *ts,
                    Phase::parse_label(id).unwrap_or_else(|e| panic!("{}: {e}", path.display())),
                )
            })
            .collect();
        let blanks = rows.iter().filter(|(_, id)| id.trim().is_empty()).count();
        assert_eq!(parsed.iter().filter(|(_, p)| p.is_none()).count(), blanks);
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        if name == "Camera_1_Labelled_Robot_0004.csv" {
            // Counted with Python from the published file: 10,419 rows, 18 with trailing spaces,
            // 50 demonstrations.
            assert_eq!(rows.len(), 10419);
            assert_eq!(rows.iter().filter(|(_, id)| id.ends_with(' ')).count(), 18);
            assert_eq!(sequences(&parsed).len(), 50);
        }
        if name == "Camera_1_Labelled_Human_0004.csv" {
            assert_eq!(blanks, 3);
            assert_eq!(sequences(&parsed).len(), 50);
        }
    }
    assert_eq!(files, 6);
}

#[test]
fn real_sequences_mostly_follow_the_grammar() {
    let Some(dir) = label_dir() else { return };
    for name in [
        "Camera_1_Labelled_Robot_0004.csv",
        "Camera_1_Labelled_Human_0004.csv",
    ] {
        let parsed: Vec<(u64, Option<Phase>)> = rows(&dir.join(name))
            .into_iter()
            .map(|(ts, id)| (ts, Phase::parse_label(&id).unwrap()))
            .collect();
        let sequences = sequences(&parsed);
        let broken: Vec<String> = sequences
            .iter()
            .filter_map(|s| phase::check_grammar(s).err().map(|e| e.to_string()))
            .collect();
        println!(
            "{name}: {} of {} sequences break the grammar: {broken:?}",
            broken.len(),
            sequences.len()
        );
        // Hand labels are noisy (a stray frame, a skipped phase); the grammar must still describe
        // the overwhelming majority of real demonstrations.
        assert!(broken.len() * 10 <= sequences.len(), "{name}: {broken:?}");
    }
}
