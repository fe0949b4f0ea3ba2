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
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[${extras}]"
