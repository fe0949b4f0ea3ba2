#!/usr/bin/env bash
# The project's test command: installs what the tests need, then runs the suite without the
# tests marked slow (what CI runs: .ci/run). Arguments go to pytest and come last, so
#   bash scripts/test.sh -m ""      runs every test, the slow ones too (~30 min here)
#   bash scripts/test.sh -m slow    only the slow ones
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh dev
export MUJOCO_GL=disable
.venv/bin/ruff check .
exec .venv/bin/python -m pytest -q -m "not slow" --durations=25 "$@"
