#!/usr/bin/env bash
# Prints the python of a cached virtual environment holding NumPy of the given major version
# (1 or 2), creating it on first use with pip (PyPI). The RH20T fixture tests write their .npy
# files with both majors: NumPy 1.x pickles name numpy.core.multiarray, 2.x numpy._core.
# Usage: tools/numpy_venv.sh MAJOR
set -euo pipefail
major="${1:?usage: numpy_venv.sh 1|2}"
case "$major" in
  1) spec="numpy<2" ;;
  2) spec="numpy>=2,<3" ;;
  *) echo "numpy_venv.sh: major must be 1 or 2" >&2; exit 2 ;;
esac
exec "$(dirname "$0")/cached_venv.sh" "numpy${major}-venv" \
  "import numpy, sys; sys.exit(0 if numpy.__version__.startswith('$major.') else 1)" "$spec"
