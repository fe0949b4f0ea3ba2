"""Shared fixtures. Tests import helper modules (gmm.py) from this directory."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "disable")
# Servers started by the tests (in process and as subprocesses) run the eager reference; the
# other backends have their own tests (test_backends.py, test_service_backends.py).
os.environ.setdefault("RAGDP_BACKEND", "eager")
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def square_demos(tmp_path_factory) -> Path:
    """A few real Square-PH demos from the scripted expert, in robomimic's layout."""
    out = tmp_path_factory.mktemp("data") / "square_ph.hdf5"
    subprocess.run([sys.executable, "-m", "envs.generate", "--task", "square_ph", "--demos", "4",
                    "--out", str(out), "--workers", "2", "--seed", "0", "--no-progress"],
                   check=True, cwd=ROOT, timeout=600)
    return out


@pytest.fixture(scope="session")
def tiny_bundle(square_demos, tmp_path_factory) -> Path:
    """A two-policy bundle (DDPM 'ddpm' and EDM 'edm', tiny preset, a few dozen training steps)
    on real Square demos, sharing one knowledge base: fast to load and serve in tests."""
    from ragdp.bundle import merge_bundles
    from ragdp.train import TrainConfig, train

    root = tmp_path_factory.mktemp("tiny_bundle")
    parts = [train(TrainConfig(data=str(square_demos), model=m, preset="tiny",
                               out=str(root / m), steps=20, batch_size=32, lr=1e-3, warmup=5,
                               ckpt_every=20, threads=1), progress=False)
             for m in ("ddpm", "edm")]
    return merge_bundles(root / "square_ph", parts)
