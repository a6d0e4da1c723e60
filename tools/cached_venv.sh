#!/usr/bin/env bash
# Prints the python of a cached virtual environment, creating it on first use with pip (PyPI):
# what the *_venv.sh scripts share. Nothing half-made is kept: the venv is built beside its
# place and moved in when pip succeeds, under a lock (parallel callers wait for one build).
# ALIGNSIM_VENV_POST, when set, is a command run after pip with the venv's site-packages folder
# as its last argument (lerobot_venv.sh --backport).
# Usage: tools/cached_venv.sh NAME PYTHON_CHECK PIP_SPEC...
set -euo pipefail
name="${1:?usage: cached_venv.sh NAME PYTHON_CHECK PIP_SPEC...}"
check="${2:?usage: cached_venv.sh NAME PYTHON_CHECK PIP_SPEC...}"
shift 2
venv="${ALIGNSIM_CACHE:-$HOME/.cache/alignsim}/$name"
ready() { "$venv/bin/python" -c "$check" 2>/dev/null; }
if ! ready; then
  # Test binaries ask for the same venv from parallel tests: one builds it, the others wait
  # on the lock and then find it made.
  mkdir -p "$(dirname "$venv")"
  exec 9>"$venv.lock"
  flock 9
fi
if ! ready; then
  rm -rf "$venv.partial"
  python3 -m venv "$venv.partial" >&2
  "$venv.partial/bin/pip" install -q --disable-pip-version-check "$@" >&2
  if [ -n "${ALIGNSIM_VENV_POST:-}" ]; then
    # A step after pip (see lerobot_venv.sh --backport), given the venv's site-packages.
    site="$("$venv.partial/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
    $ALIGNSIM_VENV_POST "$site" >&2
  fi
  rm -rf "$venv"
  mv "$venv.partial" "$venv"
  # A venv's scripts name its own path: recreate the interpreter links after the move, and
  # point the console scripts' shebangs and the activate scripts at the moved venv.
  python3 -m venv --upgrade "$venv" >&2
  grep -rlI --null -F "$venv.partial" "$venv/bin" 2>/dev/null \
    | xargs -0 -r sed -i "s|$venv.partial|$venv|g"
fi
echo "$venv/bin/python"
