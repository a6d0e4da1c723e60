#!/usr/bin/env bash
# The whole test suite, as CI runs it: every test with the default features (rendering on
# lavapipe included) plus `rerun` (the `alignsim view` recordings, checked with rerun-sdk),
# then the reader and the learning side built without the `render` feature, as a researcher on
# a cluster node without Vulkan builds them. The second build does not rerun the tests: none of
# them takes another path without `render` (the ones that need it are compiled out), and the
# rerun crate alone costs about ten minutes of the suite's budget.
set -euo pipefail
cd "$(dirname "$0")/.."
# As the CLI does for itself (src/main.rs): without a display, Mesa's device-select layer only
# prints "XDG_RUNTIME_DIR is invalid" for every renderer the test binaries open in-process.
if [ -z "${WAYLAND_DISPLAY:-}${DISPLAY:-}${MESA_VK_DEVICE_SELECT:-}" ]; then
  export NODEVICE_SELECT=1
fi
cargo test --features rerun
cargo build --no-default-features --features rerun --lib --bins
cargo test --no-default-features --features rerun --test layers
