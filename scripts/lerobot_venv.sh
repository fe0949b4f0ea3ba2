#!/usr/bin/env bash
# A separate venv with LeRobot 0.4.4, used only to write the parity fixtures under
# tests/fixtures/lerobot/ (scripts/lerobot_fixtures.py) and for the LeRobot walk-through
# (scripts/lerobot_pusht.py: train, roll out with LeRobot's own loop). CI and the project's
# .venv never install LeRobot: the committed fixtures are all the tests need.
#
# LeRobot 0.4.4 pins torch < 2.11 and needs torchvision; the registry's torchvision wheels do
# not load beside the project's CPU torch 2.13.0, so this venv takes torch 2.14.1 with its
# matching torchvision 0.29.1 (a CUDA build, ~5.5 GB; it runs on the CPU) and installs LeRobot
# itself without its dependency pins.
#
# LeRobot 0.3.3, the last release that writes the v2.1 dataset layout, goes into its own
# directory inside the venv (pip --target), used only through PYTHONPATH.
#
#   bash scripts/lerobot_venv.sh            # creates .venv-lerobot (ignored by git)
#   then see scripts/lerobot_fixtures.py for the fixture commands
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv-lerobot}
python3.11 -m venv "$VENV"
PIP="$VENV/bin/pip"
"$PIP" install -q --upgrade pip wheel
"$PIP" install torch==2.14.1 torchvision==0.29.1
"$PIP" install --no-deps lerobot==0.4.4
"$PIP" install 'diffusers<0.36' einops draccus==0.10.0 datasets accelerate imageio pyserial \
    deepdiff av pynput termcolor jsonlines gymnasium opencv-python-headless \
    safetensors numpy pyarrow h5py
# The Push-T simulator, so LeRobot's own select_action loop runs on ragdp's env wrapper
# (envs/pusht_env.py, on PYTHONPATH) with the same seeds as client.rollout
# (scripts/lerobot_pusht.py). gym-pusht asks for opencv-python; the headless build above does.
"$PIP" install --no-deps gym-pusht==0.1.8
"$PIP" install 'pymunk>=6.6,<7' 'shapely>=2' 'pygame>=2.5.2,<2.7'
"$PIP" install -q --no-deps --target "$VENV/lerobot-0.3.3" lerobot==0.3.3
"$VENV/bin/python" -c "import torch, torchvision, lerobot, gym_pusht; print('torch', \
torch.__version__, 'torchvision', torchvision.__version__, 'lerobot and gym-pusht ok')"
