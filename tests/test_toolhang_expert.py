"""The ToolHang scripted expert on the real robosuite simulator (no mocks).

Runs two full episodes to success and a short determinism check; about 20-30 s on 2 cores.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "disable")
pytest.importorskip("robosuite")

from envs.tasks import get_task, make_env, make_expert


@pytest.fixture(scope="module")
def env():
    e = make_env("toolhang_ph")
    yield e
    e.close()


def _episode(env, seed: int, max_steps: int | None = None):
    spec = get_task("toolhang_ph")
    expert = make_expert("toolhang_ph", env, np.random.default_rng(seed))
    obs = env.reset(seed)
    expert.reset(seed)
    actions, success = [], False
    for _ in range(max_steps or spec.horizon):
        a = expert.act(obs)
        actions.append(np.array(a, copy=True))
        res = env.step(a)
        obs, success = res.obs, res.success
        if success:
            break
    return success, np.stack(actions), expert, env.score()


@pytest.mark.parametrize("seed", [1000, 100_002])
def test_expert_solves_toolhang(env, seed):
    success, actions, expert, score = _episode(env, seed)
    assert success, f"seed {seed}: failed in stage {expert.stage}/{expert.waypoint}"
    assert score["success"] == 1.0
    assert actions.shape[1] == 7 and len(actions) <= get_task("toolhang_ph").horizon
    assert np.all(np.abs(actions) <= 1.0)
    assert np.all(np.isin(actions[:, 6], (-1.0, 1.0)))  # gripper fully open or closed


def test_expert_is_deterministic_for_a_seed(env):
    _, a1, _, _ = _episode(env, 1001, max_steps=120)
    _, a2, _, _ = _episode(env, 1001, max_steps=120)
    np.testing.assert_array_equal(a1, a2)
