//! The layering rules of ARCHITECTURE.md, checked on the sources:
//! - every library module imports only the layers below it in [`LAYERS`] (the pipeline order
//!   of `src/lib.rs`), so nothing imports upward and the top-level graph has no circles;
//! - inside a folder, sibling files import each other without circles (a folder's `mod.rs` is
//!   its facade: its children may use its shared items);
//! - the named "nevers" of issue 37 (eval never imports train, model never imports data or
//!   train, formats never import data) hold;
//! - rendering and generation (feature `render`) are reached only by the generator and the CLI,
//!   so `--no-default-features` builds the reader and the learning side;
//! - CLI-only crates are used by the binary alone.
//!
//! Imports are read with a small lexer (strings, chars, comments and inline `mod` blocks
//! understood), from `use` trees and from paths in expressions alike.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The library's top-level modules, lowest layer first (as `src/lib.rs` lists them).
const LAYERS: &[&str] = &[
    "vocab", "scene", "synth", "label", "demo", "render", "formats", "generate", "geometry",
    "model", "align", "data", "run", "infer", "eval", "train", "viz", "pipeline",
];

/// Top-level modules only the listed ones may import (besides themselves and the CLI).
const FEATURE_GATED: &[(&str, &[&str])] = &[("render", &["generate"]), ("generate", &["pipeline"])];

/// (module, a module it never imports), as issue 37 names them.
const NEVERS: &[(&str, &str)] = &[
    ("eval", "train"),
    ("infer", "train"),
    ("run", "train"),
    ("run", "eval"),
    ("model", "data"),
    ("model", "train"),
    ("model", "run"),
    ("formats", "data"),
    ("formats", "model"),
    ("formats", "train"),
    ("align", "data"),
    ("data", "train"),
    ("data", "eval"),
];

fn src() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src")
}

fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    entries.sort();
    for path in entries {
        if path.is_dir() {
            sources(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// A source file's module path (`src/train/joint.rs` -> `["train", "joint"]`,
/// `src/train/mod.rs` -> `["train"]`); `None` for the binary's files.
fn module_of(file: &Path) -> Option<Vec<String>> {
    let rel = file.strip_prefix(src()).unwrap();
    let mut parts: Vec<String> = rel
        .iter()
        .map(|p| p.to_string_lossy().into_owned())
        .collect();
    let last = parts.pop().unwrap();
    let stem = last.trim_end_matches(".rs");
    if parts.first().is_some_and(|p| p == "cli") || (parts.is_empty() && stem == "main") {
        return None;
    }
    if stem != "mod" && stem != "lib" {
        parts.push(stem.to_string());
    }
    Some(parts)
}

/// Whether `path` (from the crate root) names a module file or folder.
fn is_module(path: &[String]) -> bool {
    let mut p = src();
    for s in path {
        p.push(s);
    }
    p.is_dir() || p.with_extension("rs").is_file()
}

/// The longest prefix of `path` that is a module.
fn resolve(path: &[String]) -> Vec<String> {
    let mut longest = 0;
    for n in 1..=path.len() {
        if is_module(&path[..n]) {
            longest = n;
        } else {
            break;
        }
    }
    path[..longest].to_vec()
}

#[derive(Clone, Debug, PartialEq)]
enum Tok {
    Ident(String),
    Punct(char),
    PathSep,
}

/// The tokens of Rust source that matter for paths: identifiers, `::` and punctuation, with
/// comments, string, byte-string, raw-string and char literals removed.
fn lex(text: &str) -> Vec<Tok> {
    let c: Vec<char> = text.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < c.len() {
        let ch = c[i];
        if ch == '/' && c.get(i + 1) == Some(&'/') {
            while i < c.len() && c[i] != '\n' {
                i += 1;
            }
        } else if ch == '/' && c.get(i + 1) == Some(&'*') {
            let mut depth = 0;
            while i < c.len() {
                if c[i] == '/' && c.get(i + 1) == Some(&'*') {
                    depth += 1;
                    i += 2;
                } else if c[i] == '*' && c.get(i + 1) == Some(&'/') {
                    depth -= 1;
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    i += 1;
                }
            }
        } else if ch == '"' {
            i += 1;
            while i < c.len() && c[i] != '"' {
                i += if c[i] == '\\' { 2 } else { 1 };
            }
            i += 1;
        } else if ch == '\'' {
            // A char literal ('x', '\n', '\u{..}') or a lifetime ('a).
            if c.get(i + 1) == Some(&'\\') {
                i += 2;
                while i < c.len() && c[i] != '\'' {
                    i += 1;
                }
                i += 1;
            } else if c.get(i + 2) == Some(&'\'') {
                i += 3;
            } else {
                i += 1;
            }
        } else if ch.is_alphabetic() || ch == '_' {
            let start = i;
            while i < c.len() && (c[i].is_alphanumeric() || c[i] == '_') {
                i += 1;
            }
            let word: String = c[start..i].iter().collect();
            // Raw and byte strings: r"..", r#".."#, b"..", br#".."#.
            let hashes = c[i..].iter().take_while(|&&h| h == '#').count();
            if matches!(word.as_str(), "r" | "br" | "b") && c.get(i + hashes) == Some(&'"') {
                if word == "b" && hashes == 0 {
                    continue; // b"..": the next loop turn skips it as a string
                }
                i += hashes + 1;
                let close: String = std::iter::once('"')
                    .chain(std::iter::repeat_n('#', hashes))
                    .collect();
                let rest: String = c[i..].iter().collect();
                i += rest.find(&close).unwrap() + close.len();
                continue;
            }
            if word == "b" && c.get(i) == Some(&'\'') {
                continue; // b'x': the next loop turn skips the char literal
            }
            out.push(Tok::Ident(word));
        } else if ch == ':' && c.get(i + 1) == Some(&':') {
            out.push(Tok::PathSep);
            i += 2;
        } else {
            if !ch.is_whitespace() {
                out.push(Tok::Punct(ch));
            }
            i += 1;
        }
    }
    out
}

/// Expands the path (tree) starting at `toks[i]` (an identifier) into full paths.
fn paths_at(toks: &[Tok], mut i: usize, prefix: &[String], out: &mut Vec<Vec<String>>) -> usize {
    let mut path = prefix.to_vec();
    loop {
        match toks.get(i) {
            Some(Tok::Ident(s)) => {
                path.push(s.clone());
                i += 1;
            }
            Some(Tok::Punct('{')) => {
                i += 1;
                loop {
                    match toks.get(i) {
                        Some(Tok::Punct('}')) => return i + 1,
                        Some(Tok::Punct(',')) => i += 1,
                        Some(Tok::Ident(s)) if s == "self" => {
                            out.push(path.clone());
                            i += 1;
                        }
                        Some(Tok::Ident(_)) => i = paths_at(toks, i, &path, out),
                        Some(_) => i += 1,
                        None => return i,
                    }
                }
            }
            _ => break,
        }
        if toks.get(i) == Some(&Tok::PathSep) {
            i += 1;
        } else {
            break;
        }
    }
    out.push(path);
    i
}

/// Every module a source file uses through `crate::`, `super::` or `self::` paths, resolved
/// to module paths from the crate root (`crate::Phase`-style root re-exports resolve to the
/// root, which is no layer).
fn imports(file: &Path, text: &str) -> BTreeSet<Vec<String>> {
    let module = module_of(file).unwrap_or_default();
    let toks = lex(text);
    // Inline `mod name {` blocks open at these brace depths.
    let mut inline: Vec<(usize, String)> = Vec::new();
    let mut depth = 0usize;
    let mut found = BTreeSet::new();
    let mut i = 0;
    while i < toks.len() {
        match &toks[i] {
            Tok::Punct('{') => depth += 1,
            Tok::Punct('}') => {
                depth -= 1;
                if inline.last().is_some_and(|(d, _)| *d == depth) {
                    inline.pop();
                }
            }
            Tok::Ident(m)
                if m == "mod"
                    && matches!(toks.get(i + 2), Some(Tok::Punct('{')))
                    && let Some(Tok::Ident(name)) = toks.get(i + 1) =>
            {
                inline.push((depth, name.clone()));
            }
            Tok::Ident(head)
                if matches!(head.as_str(), "crate" | "super" | "self")
                    && toks.get(i + 1) == Some(&Tok::PathSep)
                    && (i == 0 || toks[i - 1] != Tok::PathSep) =>
            {
                let mut here: Vec<String> = module.clone();
                here.extend(inline.iter().map(|(_, n)| n.clone()));
                let mut j = i;
                let mut base: Vec<String> = match head.as_str() {
                    "crate" => Vec::new(),
                    _ => here.clone(),
                };
                while let Some(Tok::Ident(s)) = toks.get(j) {
                    if !matches!(s.as_str(), "crate" | "super" | "self") {
                        break;
                    }
                    if s == "super" {
                        base.pop();
                    }
                    j += 1;
                    if toks.get(j) == Some(&Tok::PathSep) {
                        j += 1;
                    }
                }
                let mut paths = Vec::new();
                let end = paths_at(&toks, j, &base, &mut paths);
                // An inline module's items resolve to its file (no file of their own).
                found.extend(paths.iter().map(|p| resolve(p)));
                i = end.max(i + 1);
                continue;
            }
            _ => {}
        }
        i += 1;
    }
    found
}

/// Module path -> the modules it imports, for every library source file.
fn graph() -> BTreeMap<Vec<String>, BTreeSet<Vec<String>>> {
    let mut files = Vec::new();
    sources(&src(), &mut files);
    let mut graph = BTreeMap::new();
    for file in files {
        let Some(module) = module_of(&file) else {
            continue;
        };
        let text = std::fs::read_to_string(&file).unwrap();
        let mut used = imports(&file, &text);
        used.retain(|m| !m.is_empty() && *m != module);
        graph.insert(module, used);
    }
    graph
}

fn layer(top: &str) -> usize {
    LAYERS
        .iter()
        .position(|l| *l == top)
        .unwrap_or_else(|| panic!("src/{top} is not in LAYERS: place it in the pipeline order"))
}

/// Upward imports in `graph`: (module, what it imports, why that is wrong).
fn violations(graph: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>) -> Vec<String> {
    let mut bad = Vec::new();
    for (module, used) in graph {
        let Some(top) = module.first() else {
            continue; // lib.rs lists every layer
        };
        for target in used {
            let to = &target[0];
            if to == top {
                continue;
            }
            let name = |m: &[String]| m.join("::");
            if layer(to) > layer(top) {
                bad.push(format!(
                    "{} imports {}: {to} is a higher layer than {top}",
                    name(module),
                    name(target)
                ));
            }
            if let Some((_, allowed)) = FEATURE_GATED.iter().find(|(g, _)| g == to)
                && !allowed.contains(&top.as_str())
            {
                bad.push(format!(
                    "{} imports {}: {to} is feature `render`, reached only from {allowed:?}",
                    name(module),
                    name(target)
                ));
            }
            if NEVERS.contains(&(top.as_str(), to.as_str())) {
                bad.push(format!(
                    "{} imports {}: {top} never imports {to}",
                    name(module),
                    name(target)
                ));
            }
        }
    }
    bad
}

/// Circles among sibling files: strongly connected components of more than one module, over
/// edges that do not point at an ancestor (a folder's `mod.rs` is its facade).
fn circles(graph: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>) -> Vec<Vec<String>> {
    let nodes: Vec<&Vec<String>> = graph.keys().collect();
    let id: BTreeMap<&Vec<String>, usize> =
        nodes.iter().enumerate().map(|(i, n)| (*n, i)).collect();
    let edges: Vec<Vec<usize>> = nodes
        .iter()
        .map(|n| {
            graph[*n]
                .iter()
                .filter(|t| !n.starts_with(t))
                .filter_map(|t| id.get(t).copied())
                .collect()
        })
        .collect();
    // Tarjan's strongly connected components.
    struct State {
        index: Vec<Option<usize>>,
        low: Vec<usize>,
        on_stack: Vec<bool>,
        stack: Vec<usize>,
        next: usize,
        out: Vec<Vec<usize>>,
    }
    fn visit(v: usize, edges: &[Vec<usize>], s: &mut State) {
        s.index[v] = Some(s.next);
        s.low[v] = s.next;
        s.next += 1;
        s.stack.push(v);
        s.on_stack[v] = true;
        for &w in &edges[v] {
            match s.index[w] {
                None => {
                    visit(w, edges, s);
                    s.low[v] = s.low[v].min(s.low[w]);
                }
                Some(iw) if s.on_stack[w] => s.low[v] = s.low[v].min(iw),
                Some(_) => {}
            }
        }
        if Some(s.low[v]) == s.index[v] {
            let mut component = Vec::new();
            loop {
                let w = s.stack.pop().unwrap();
                s.on_stack[w] = false;
                component.push(w);
                if w == v {
                    break;
                }
            }
            s.out.push(component);
        }
    }
    let n = nodes.len();
    let mut s = State {
        index: vec![None; n],
        low: vec![0; n],
        on_stack: vec![false; n],
        stack: Vec::new(),
        next: 0,
        out: Vec::new(),
    };
    for v in 0..n {
        if s.index[v].is_none() {
            visit(v, &edges, &mut s);
        }
    }
    s.out
        .into_iter()
        .filter(|c| c.len() > 1)
        .map(|c| {
            let mut names: Vec<String> = c.iter().map(|&i| nodes[i].join("::")).collect();
            names.sort();
            names
        })
        .collect()
}

#[test]
fn every_module_imports_only_the_layers_below_it() {
    let graph = graph();
    assert!(graph.len() > 100, "{} modules", graph.len());
    let tops: BTreeSet<&str> = graph
        .keys()
        .filter_map(|m| m.first().map(String::as_str))
        .collect();
    for top in &tops {
        layer(top);
    }
    assert_eq!(tops.len(), LAYERS.len(), "{tops:?}");
    let bad = violations(&graph);
    assert!(bad.is_empty(), "upward imports:\n{}", bad.join("\n"));
}

#[test]
fn no_folder_has_import_circles() {
    let found = circles(&graph());
    assert!(found.is_empty(), "import circles: {found:?}");
}

#[test]
fn the_checker_sees_upward_imports_and_circles_in_every_form() {
    // An expression path, a nested use tree and `super::` from a sibling, in a file posing as
    // src/eval/report.rs; strings, chars and comments that mention paths are not imports.
    let file = src().join("eval/report.rs");
    let text = r##"
        use crate::{data::{index::IndexOptions, Sample}, vocab::phase::{self, Phase}};
        // use crate::train::joint;
        const S: &str = "crate::train::sequence";
        const R: &str = r#"crate::generate"#;
        const C: char = '{';
        fn f<'a>(x: &'a str) { let y = crate::train::human::train_human; }
        #[cfg(test)]
        mod tests { use super::*; use super::plots::x; }
    "##;
    let used = imports(&file, text);
    let names: BTreeSet<String> = used.iter().map(|m| m.join("::")).collect();
    for expected in [
        "data::index",
        "vocab::phase",
        "train::human",
        "eval::report",
    ] {
        assert!(names.contains(expected), "{expected} not in {names:?}");
    }
    for absent in [
        "train::joint",
        "train::sequence",
        "generate",
        "data::Sample",
    ] {
        assert!(!names.contains(absent), "{absent} in {names:?}");
    }
    let mut graph = BTreeMap::new();
    graph.insert(vec!["eval".to_string(), "report".to_string()], used);
    let bad = violations(&graph);
    assert!(
        bad.iter().any(|b| b.contains("eval never imports train")),
        "{bad:?}"
    );
    // A circle between two siblings, and none through a folder's facade.
    let m = |s: &str| s.split("::").map(str::to_string).collect::<Vec<String>>();
    let mut graph = BTreeMap::new();
    graph.insert(
        m("train::robot"),
        BTreeSet::from([m("train::sequence"), m("train")]),
    );
    graph.insert(m("train::sequence"), BTreeSet::from([m("train::robot")]));
    graph.insert(m("train"), BTreeSet::from([m("train::robot")]));
    assert_eq!(
        circles(&graph),
        vec![vec![
            "train::robot".to_string(),
            "train::sequence".to_string()
        ]]
    );
    graph.insert(m("train::sequence"), BTreeSet::from([m("train")]));
    assert!(circles(&graph).is_empty());
}

/// Lines of code (not comments) of a file that mention `needle`.
fn uses(path: &Path, needle: &str) -> Vec<String> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .filter(|l| !l.trim_start().starts_with("//") && l.contains(needle))
        .map(str::to_string)
        .collect()
}

#[test]
fn wgpu_stays_in_the_renderer() {
    let mut files = Vec::new();
    sources(&src(), &mut files);
    let render = src().join("render");
    for file in files.iter().filter(|f| !f.starts_with(&render)) {
        let found = uses(file, "wgpu");
        assert!(found.is_empty(), "{} uses wgpu: {found:?}", file.display());
    }
}

#[test]
fn cli_only_crates_stay_in_the_binary() {
    let mut files = Vec::new();
    sources(&src(), &mut files);
    let cli = src().join("cli");
    let library: Vec<&PathBuf> = files
        .iter()
        .filter(|f| !f.starts_with(&cli) && !f.ends_with("main.rs"))
        .collect();
    assert!(library.len() > 30);
    for file in library {
        for needle in [
            "anyhow",
            "clap",
            "indicatif",
            "jiff",
            "tracing_subscriber",
            "crate::cli",
        ] {
            let found = uses(file, needle);
            assert!(
                found.is_empty(),
                "{} uses {needle}: {found:?}",
                file.display()
            );
        }
    }
}
