#!/usr/bin/env bash
# Prints the python of a cached virtual environment holding the real `lerobot` package (PyPI),
# creating it on first use: about 3 GB of wheels (torch and its CUDA libraries among them), so
# the default test run does not use it. lerobot 0.6.x needs Python >= 3.12; on an older python
# (Debian 12 ships 3.11) this installs 0.4.4, the last release for it, which reads the same
# dataset format (codebase_version v3.0).
# Usage: tools/lerobot_venv.sh        then: "$(tools/lerobot_venv.sh)" tools/lerobot_load.py LRDIR
set -euo pipefail
if python3 -c "import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)"; then
  spec="lerobot>=0.6,<0.7"
else
  spec="lerobot==0.4.4"
fi
exec "$(dirname "$0")/cached_venv.sh" lerobot-venv "import lerobot.datasets.lerobot_dataset" "$spec"
