//! Issue 37: a README a newcomer reads in minutes, the rest in `docs/`, every link alive and
//! every results page with its provenance.

use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn markdown_files() -> Vec<PathBuf> {
    let mut files = vec![root().join("README.md"), root().join("ARCHITECTURE.md")];
    for entry in walk(&root().join("docs")) {
        if entry.extension().is_some_and(|e| e == "md") {
            files.push(entry);
        }
    }
    files
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let path = entry.unwrap().path();
        if path.is_dir() {
            out.extend(walk(&path));
        } else {
            out.push(path);
        }
    }
    out.sort();
    out
}

/// The targets of a markdown text's inline links and images, `[text](target)`.
fn links(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = text;
    while let Some(i) = rest.find("](") {
        rest = &rest[i + 2..];
        if let Some(end) = rest.find(')') {
            out.push(rest[..end].to_string());
        }
    }
    out
}

#[test]
fn the_readme_fits_on_a_few_screens() {
    let text = std::fs::read_to_string(root().join("README.md")).unwrap();
    let lines = text.lines().count();
    assert!(lines <= 250, "README.md has {lines} lines (at most 250)");
    for needle in [
        "tools/setup.sh && cargo run --release -- quickstart",
        "tools/setup.sh && tools/test.sh",
    ] {
        assert!(text.contains(needle), "README.md lacks `{needle}`");
    }
}

#[test]
fn every_relative_link_in_the_docs_resolves() {
    let files = markdown_files();
    assert!(files.len() > 20, "{} markdown files", files.len());
    let mut broken = Vec::new();
    for file in &files {
        let text = std::fs::read_to_string(file).unwrap();
        for target in links(&text) {
            if target.contains("://") || target.starts_with('#') || target.contains(' ') {
                continue;
            }
            let path = target.split('#').next().unwrap();
            let resolved = file.parent().unwrap().join(path);
            if !resolved.exists() {
                broken.push(format!("{}: {target}", file.display()));
            }
        }
    }
    assert!(broken.is_empty(), "broken links:\n{}", broken.join("\n"));
}

#[test]
fn every_results_page_states_its_provenance_and_is_linked() {
    let pages = walk(&root().join("docs/results"));
    assert!(pages.len() >= 10, "{} results pages", pages.len());
    let date = regex::Regex::new(r"Recorded 20\d\d-\d\d-\d\d").unwrap();
    let commit = regex::Regex::new(r"commit `[0-9a-f]{7,40}").unwrap();
    let all: String = markdown_files()
        .iter()
        .map(|f| std::fs::read_to_string(f).unwrap())
        .collect();
    for page in pages {
        let text = std::fs::read_to_string(&page).unwrap();
        let name = page.display().to_string();
        let provenance = text
            .lines()
            .find(|l| l.starts_with("> **Provenance.**"))
            .unwrap_or_else(|| panic!("{name}: no provenance line"));
        assert!(date.is_match(provenance), "{name}: no date: {provenance}");
        assert!(
            commit.is_match(provenance),
            "{name}: no commit: {provenance}"
        );
        for field in ["Machine:", "Scene:", "Command:"] {
            assert!(
                provenance.contains(field),
                "{name}: no {field} {provenance}"
            );
        }
        assert!(
            text.contains("> **Status:**"),
            "{name}: no status (current or historical)"
        );
        let file = page.file_name().unwrap().to_string_lossy().into_owned();
        assert!(
            all.contains(&format!("results/{file}")),
            "{name} is linked from nowhere"
        );
    }
}
