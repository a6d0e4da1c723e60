#!/usr/bin/env bash
# Prints the python of a cached virtual environment, creating it on first use with pip (PyPI):
# what the *_venv.sh scripts share. Nothing half-made is kept: the venv is built beside its
# place and moved in when pip succeeds.
# Usage: tools/cached_venv.sh NAME PYTHON_CHECK PIP_SPEC...
set -euo pipefail
name="${1:?usage: cached_venv.sh NAME PYTHON_CHECK PIP_SPEC...}"
check="${2:?usage: cached_venv.sh NAME PYTHON_CHECK PIP_SPEC...}"
shift 2
venv="${ALIGNSIM_CACHE:-$HOME/.cache/alignsim}/$name"
if ! "$venv/bin/python" -c "$check" 2>/dev/null; then
  rm -rf "$venv.partial"
  python3 -m venv "$venv.partial" >&2
  "$venv.partial/bin/pip" install -q --disable-pip-version-check "$@" >&2
  rm -rf "$venv"
  mv "$venv.partial" "$venv"
  # A venv's scripts name its own path; recreate the interpreter links after the move.
  python3 -m venv --upgrade "$venv" >&2
fi
echo "$venv/bin/python"
