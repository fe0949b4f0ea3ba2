#!/usr/bin/env bash
# The project's test command: installs what the tests need, then runs the whole suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh dev
export MUJOCO_GL=disable
.venv/bin/ruff check .
exec .venv/bin/python -m pytest -q "$@"
