#!/usr/bin/env bash
# The whole test suite, as CI runs it, in three cargo runs that share one dependency build:
# 1. every integration test (tests/suite.rs and tests/layers.rs) with the default features
#    (rendering on lavapipe included) plus `rerun` (the `alignsim view` recordings, checked with
#    rerun-sdk), optimised: they train models and run the CLI end to end;
# 2. the library's unit tests with the same features, unoptimised: they take seconds, and a
#    second optimised build of the crate as a test harness cost about 100 CPU-seconds;
# 3. the reader and the learning side without the `render` feature, as a researcher on a cluster
#    node without Vulkan builds them: the library and binary, the binary's unit tests and the
#    layering test. The integration tests are not rerun there: none takes another path without
#    `render` (the ones that need it are compiled out).
# All three are `cargo test`, so dependencies resolve to the same features (dev-dependencies
# included) and are built once; tools/test-profile.toml builds what the tests never need fast
# (rerun's crates, compile-time code, ...) without optimisation.
set -euo pipefail
cd "$(dirname "$0")/.."
# As the CLI does for itself (src/main.rs): without a display, Mesa's device-select layer only
# prints "XDG_RUNTIME_DIR is invalid" for every renderer the test binaries open in-process.
if [ -z "${WAYLAND_DISPLAY:-}${DISPLAY:-}${MESA_VK_DEVICE_SELECT:-}" ]; then
  export NODEVICE_SELECT=1
fi
# The build is also the lint: clippy with warnings denied (tools/clippy-wrapper.sh).
if command -v clippy-driver >/dev/null; then
  export RUSTC_WORKSPACE_WRAPPER="$PWD/tools/clippy-wrapper.sh"
elif [ "${CI:-}" = true ]; then
  echo "test.sh: clippy-driver not found (rustup component add clippy); CI lints every build" >&2
  exit 1
else
  echo "test.sh: clippy-driver not found: building without the lint" >&2
fi
# A clean CI build compiles everything once: incremental compilation's bookkeeping only adds to
# it (locally it keeps rebuilds after an edit short).
if [ "${CI:-}" = true ]; then
  export CARGO_INCREMENTAL=0
fi
# Every test that cannot find a prerequisite goes through tests/common's `skip`, which fails
# under CI=true and otherwise records itself here; the summary below counts both.
skipped_log=target/tmp/skipped-tests.txt
mkdir -p target/tmp
rm -f "$skipped_log"
log=$(mktemp)
trap 'rm -f "$log"' EXIT
cargo --config tools/test-profile.toml test --features rerun --test '*' 2>&1 | tee "$log"
# Runs 2 and 3 are unoptimised (opt-level 0 for the crate; dependencies keep their profile).
unoptimised=(--config tools/test-profile.toml --config profile.dev.opt-level=0)
cargo "${unoptimised[@]}" test --features rerun --lib 2>&1 | tee -a "$log"
cargo "${unoptimised[@]}" test --no-default-features --features rerun --bins --test layers 2>&1 |
  tee -a "$log"
# The count of what ran, from cargo's own result lines (a run that printed none ran nothing).
totals=$(grep -E '^test result: ' "$log" | sed -E 's/.* ([0-9]+) passed; ([0-9]+) failed; ([0-9]+) ignored.*/\1 \2 \3/' |
  awk '{p += $1; f += $2; i += $3} END {print p + 0, f + 0, i + 0}')
read -r passed failed ignored <<<"$totals"
skips=0
if [ -f "$skipped_log" ]; then
  skips=$(wc -l <"$skipped_log")
  echo "tests that skipped for a missing prerequisite:" >&2
  sed 's/^/  /' "$skipped_log" >&2
fi
if [ "$passed" -eq 0 ]; then
  echo "test.sh: no test ran" >&2
  exit 1
fi
echo "test.sh: $ignored ignored by cargo (#[ignore])"
echo "suite: $passed passed, $failed failed, $skips skipped"
