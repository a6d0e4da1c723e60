#!/usr/bin/env bash
# Prints the python of a cached virtual environment holding rerun-sdk 0.36.3 (the version of the
# `rerun` crate alignsim builds with `--features rerun`), creating it on first use with pip
# (PyPI): the independent reader the `alignsim view` test checks its .rrd files with (the `rerun
# rrd verify` command, and the recording read back through `rerun.recording`).
# Usage: tools/rerun_venv.sh
set -euo pipefail
exec "$(dirname "$0")/cached_venv.sh" rerun-venv \
  "import rerun; assert rerun.__version__ == '0.36.3', rerun.__version__" "rerun-sdk==0.36.3"
