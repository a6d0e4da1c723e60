#!/usr/bin/env bash
# Prints the python of a cached virtual environment holding the real `lerobot` package (PyPI),
# creating it on first use: about 3 GB of wheels (torch and its CUDA libraries among them), so
# the default test run does not use it.
# - Python >= 3.12: lerobot 0.6.x, the release line the export targets.
# - Older python (Debian 12 ships 3.11): lerobot 0.4.4, the last release for it, which reads
#   the same dataset format (codebase_version v3.0) but not the `language` columns.
# - Older python with --backport: lerobot 0.6.1 installed past its `Requires-Python >= 3.12`,
#   its five uses of 3.12's type-parameter syntax rewritten by tools/pep695_backport.py (the
#   only 3.12 feature it needs to import); a separate venv, lerobot06-backport-venv.
# Usage: tools/lerobot_venv.sh [--backport]   then: "$(tools/lerobot_venv.sh)" tools/lerobot_load.py LRDIR
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
check="import lerobot.datasets.lerobot_dataset"
if python3 -c "import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)"; then
  exec "$here/cached_venv.sh" lerobot-venv "$check" "lerobot>=0.6,<0.7"
elif [ "${1:-}" = "--backport" ]; then
  export ALIGNSIM_VENV_POST="python3 $here/pep695_backport.py --package lerobot"
  exec "$here/cached_venv.sh" lerobot06-backport-venv \
    "import lerobot, sys; from lerobot.datasets.language_render import active_at; sys.exit(lerobot.__version__ != '0.6.1')" \
    --ignore-requires-python "lerobot[dataset]==0.6.1"
else
  exec "$here/cached_venv.sh" lerobot-venv "$check" "lerobot==0.4.4"
fi
