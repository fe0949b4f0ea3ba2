#!/usr/bin/env bash
# Create .venv (Python 3.11) and install the project with the given extras (default: dev).
# torch==2.13.0 is pinned in pyproject.toml: on the project's machines pip takes the CPU build
# from local disk; elsewhere it comes from the usual index (see DEVELOPERS.md).
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-dev}"
py="${PYTHON:-python3.11}"
command -v "$py" >/dev/null || py=python3
if [ ! -x .venv/bin/python ]; then
  "$py" -m venv .venv
fi
# pip's own output (on this workplace ~100 lines of index warnings for a fresh install) goes to
# a log, shown only when pip fails
log=.venv/setup.log
echo "setup.sh: installing .[${extras}] into .venv (pip's log: $log)" >&2
if ! { .venv/bin/python -m pip install -q --upgrade pip \
       && .venv/bin/python -m pip install -q -e ".[${extras}]"; } >"$log" 2>&1; then
  tail -n 40 "$log" >&2
  echo "setup.sh: pip failed (the whole log: $log)" >&2
  exit 1
fi
