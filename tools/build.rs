//! Build script (Cargo.toml `build`): records the commit the binary is built from, so a results
//! page names the code that made it rather than whatever the checkout holds when it runs.
//! `ALIGNSIM_BUILD_COMMIT` is the short hash of HEAD, with ` +changes` when the files that make
//! the binary (src, Cargo.toml, Cargo.lock, this script) differ from it, or `unknown` outside a
//! git checkout.

use std::process::Command;

/// What the binary is made of: the paths whose changes rerun this script.
const SOURCES: [&str; 4] = ["src", "Cargo.toml", "Cargo.lock", "tools/build.rs"];

fn git(args: &[&str]) -> Option<String> {
    Command::new("git")
        .args(args)
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
}

fn main() {
    for path in SOURCES {
        println!("cargo:rerun-if-changed={path}");
    }
    // A commit or checkout appends to HEAD's log.
    if let Some(log) = git(&["rev-parse", "--git-path", "logs/HEAD"]) {
        println!("cargo:rerun-if-changed={log}");
    }
    let commit = match git(&["rev-parse", "--short=12", "HEAD"]) {
        Some(commit) => {
            let mut status = vec!["status", "--porcelain", "--untracked-files=no", "--"];
            status.extend(SOURCES);
            let dirty = git(&status).is_some_and(|s| !s.is_empty());
            format!("{commit}{}", if dirty { " +changes" } else { "" })
        }
        None => "unknown".to_string(),
    };
    println!("cargo:rustc-env=ALIGNSIM_BUILD_COMMIT={commit}");
}
