#!/usr/bin/env bash
# The whole test suite, as CI runs it: every test with the default features (rendering on
# lavapipe included), then the reader and the learning side without the `render` feature, as a
# researcher on a cluster node without Vulkan builds them.
set -euo pipefail
cd "$(dirname "$0")/.."
# As the CLI does for itself (src/main.rs): without a display, Mesa's device-select layer only
# prints "XDG_RUNTIME_DIR is invalid" for every renderer the test binaries open in-process.
if [ -z "${WAYLAND_DISPLAY:-}${DISPLAY:-}${MESA_VK_DEVICE_SELECT:-}" ]; then
  export NODEVICE_SELECT=1
fi
cargo test
cargo test --no-default-features
