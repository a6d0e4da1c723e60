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

/// The fenced blocks of a markdown text in `lang`, with the line each starts on.
fn fenced_blocks<'a>(text: &'a str, lang: &str) -> Vec<(usize, &'a str)> {
    let open = format!("```{lang}\n");
    let mut out = Vec::new();
    let mut offset = 0;
    while let Some(i) = text[offset..].find(&open) {
        let start = offset + i + open.len();
        let end = start
            + text[start..]
                .find("```")
                .unwrap_or_else(|| panic!("unclosed ```{lang} block"));
        out.push((text[..start].lines().count() + 1, &text[start..end]));
        offset = end + 3;
    }
    out
}

#[test]
fn fenced_blocks_are_found_with_their_lines() {
    let text = "a\n```toml\nx = 1\n```\nb\n```toml\n[t]\n```\n";
    assert_eq!(
        fenced_blocks(text, "toml"),
        vec![(3, "x = 1\n"), (7, "[t]\n")]
    );
}

/// A config shown in the docs is one a user copies: each must be TOML the tools accept (a table
/// given twice, say, is refused).
#[test]
fn every_toml_block_in_the_docs_parses() {
    let mut blocks = 0;
    let mut broken = Vec::new();
    for file in markdown_files() {
        let text = std::fs::read_to_string(&file).unwrap();
        for (line, block) in fenced_blocks(&text, "toml") {
            blocks += 1;
            if let Err(e) = block.parse::<toml::Table>() {
                broken.push(format!("{}:{line}: {e}", file.display()));
            }
        }
    }
    assert!(blocks > 0, "no toml blocks found in the docs");
    assert!(
        broken.is_empty(),
        "TOML blocks that do not parse:\n{}",
        broken.join("\n")
    );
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

/// Issue 39: the README's headline table is the results pages' own headline rows
/// (`tools/headlines.py` rebuilds it), so no figure there is typed by hand; and the tool fails
/// on a page whose headline is not in the README.
#[test]
fn the_readme_headlines_are_the_results_pages_own() {
    let output = std::process::Command::new("python3")
        .arg(root().join("tools/headlines.py"))
        .arg("--check")
        .output()
        .expect("python3 runs (tools/setup.sh installs it)");
    assert!(
        output.status.success(),
        "{}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    let readme = std::fs::read_to_string(root().join("README.md")).unwrap();
    let block = readme
        .split("<!-- headlines:begin -->")
        .nth(1)
        .and_then(|rest| rest.split("<!-- headlines:end -->").next())
        .expect("the README's headline block");
    // Every row comes from a page that says so, and every results page row is there.
    let rows = block
        .lines()
        .filter(|l| l.starts_with("| ") && !l.starts_with("| what"))
        .count();
    let marked: usize = walk(&root().join("docs/results"))
        .iter()
        .chain(std::iter::once(&root().join("docs/benchmarks.md")))
        .map(|p| {
            std::fs::read_to_string(p)
                .unwrap()
                .matches("<!-- headline ")
                .count()
        })
        .sum();
    assert!(rows >= 10, "{rows} headline rows");
    assert_eq!(rows, marked, "{block}");
}

/// Every name and alias of a [`Choice`] table is what serde writes and reads for its value, so
/// a flag takes exactly what a config file takes.
fn check_choice<T>()
where
    T: alignsim::vocab::choice::Choice
        + std::fmt::Debug
        + serde::Serialize
        + serde::de::DeserializeOwned,
{
    let type_name = std::any::type_name::<T>();
    assert!(!T::CHOICES.is_empty(), "{type_name}: an empty table");
    for c in T::CHOICES {
        let written = serde_json::to_value(c.value).unwrap();
        assert_eq!(
            written,
            serde_json::json!(c.name),
            "{type_name}::{:?}",
            c.value
        );
        for spelling in std::iter::once(&c.name).chain(c.aliases) {
            let read: T = serde_json::from_value(serde_json::json!(spelling))
                .unwrap_or_else(|e| panic!("{type_name}: serde refuses {spelling:?}: {e}"));
            assert_eq!(read, c.value, "{type_name}: {spelling:?}");
            assert_eq!(T::from_name(spelling), Some(c.value));
        }
        assert!(!c.help.is_empty(), "{type_name}::{:?} has no help", c.value);
    }
    let names: std::collections::BTreeSet<&str> = T::CHOICES
        .iter()
        .flat_map(|c| std::iter::once(c.name).chain(c.aliases.iter().copied()))
        .collect();
    let count: usize = T::CHOICES.iter().map(|c| 1 + c.aliases.len()).sum();
    assert_eq!(
        names.len(),
        count,
        "{type_name}: a spelling names two values"
    );
}

#[test]
fn every_choice_table_matches_its_serde_names() {
    check_choice::<alignsim::data::SplitBy>();
    check_choice::<alignsim::data::SamplerKind>();
    check_choice::<alignsim::data::pairs::AlignmentMethod>();
    check_choice::<alignsim::run::config::BackboneKind>();
    check_choice::<alignsim::model::Pool>();
    check_choice::<alignsim::model::DeviceChoice>();
    check_choice::<alignsim::Embodiment>();
    check_choice::<alignsim::pipeline::evaluate::EvalSplit>();
    check_choice::<alignsim::train::experiment::JointStart>();
}

/// The flags built from the tables take every spelling the old clap enums took (kebab-case
/// and snake_case), list them in `--help`, and refuse others naming the choices.
#[test]
fn choice_flags_take_both_spellings_and_name_the_choices() {
    let help = super::common::alignsim()
        .args(["train", "human", "--help"])
        .output()
        .unwrap();
    assert!(help.status.success());
    let help = String::from_utf8_lossy(&help.stdout);
    for name in [
        "mobilenet_v2",
        "resnet18_scratch",
        "small_cnn",
        "average_max",
        "grid_2x2",
    ] {
        assert!(
            help.contains(name),
            "`train human --help` lacks {name}:\n{help}"
        );
    }
    // A bad value is refused by clap before any work, with the possible values named.
    for (flag, value) in [
        ("--backbone", "resnet18-scratch"),
        ("--backbone", "resnet18_scratch"),
        ("--pool", "grid-2x2"),
        ("--pool", "average_max"),
        ("--split-by", "user"),
        ("--device", "cpu"),
    ] {
        let out = super::common::alignsim()
            .args([
                "train",
                "human",
                "--data",
                "/nonexistent",
                "--out",
                "/nonexistent/run",
            ])
            .args([flag, value])
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !stderr.contains("invalid value"),
            "{flag} {value} was refused: {stderr}"
        );
    }
    let out = super::common::alignsim()
        .args([
            "train", "human", "--data", "d", "--out", "o", "--pool", "median",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("invalid value 'median'") && stderr.contains("grid_2x2"),
        "{stderr}"
    );
}
