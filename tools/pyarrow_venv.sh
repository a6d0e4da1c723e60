#!/usr/bin/env bash
# Prints the python of a cached virtual environment holding pyarrow and pandas, creating it on
# first use with pip (PyPI): the independent reader the LeRobot export tests check our parquet
# files with (tools/check_lerobot.py).
# Usage: tools/pyarrow_venv.sh
set -euo pipefail
exec "$(dirname "$0")/cached_venv.sh" pyarrow-venv "import pyarrow.parquet, pandas" \
  "pyarrow>=15" "pandas>=2"
