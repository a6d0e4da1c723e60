#!/usr/bin/env bash
# RUSTC_WORKSPACE_WRAPPER for tools/test.sh: alignsim's own crates (the library, the binary and
# the test crates, with and without `render`) compile through clippy with every warning denied,
# so the test build is also `cargo clippy --all-targets -- -D warnings` (clippy.toml's
# too_many_lines threshold included) at no extra build. Dependencies compile as usual.
set -euo pipefail
exec clippy-driver "$@" -D warnings
