#!/usr/bin/env bash
# The whole test suite, as CI runs it: every test with the default features (rendering on
# lavapipe included), then the reader and the learning side without the `render` feature, as a
# researcher on a cluster node without Vulkan builds them.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test
cargo test --no-default-features
