"""The ToolHang scripted expert on the real robosuite simulator (no mocks).

Runs three full episodes (at least two must succeed) and a short determinism check; about
30-45 s on 2 cores.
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
    for _ in range(max_steps or spec.max_steps):
        a = expert.act(obs)
        actions.append(np.array(a, copy=True))
        res = env.step(a)
        obs, success = res.obs, res.success
        if success:
            break
    return success, np.stack(actions), expert, env.score()


@pytest.mark.slow
def test_expert_solves_toolhang_on_most_seeds(env):
    # The expert succeeds on about 95 % of seeds (docs/data.md), and a single seed can flip
    # between machines (seed 100002 succeeded on the earlier sessions' CPUs and fails on an
    # AVX-512 one with the same pinned robosuite / mujoco / numpy): ask for 2 of 3, which a
    # 95 % expert misses with probability under 1 %, and check every successful episode fully.
    seeds = [1000, 100_001, 100_002]
    wins = []
    for seed in seeds:
        success, actions, expert, score = _episode(env, seed)
        assert actions.shape[1] == 7 and len(actions) <= get_task("toolhang_ph").max_steps
        assert np.all(np.abs(actions) <= 1.0)
        assert np.all(np.isin(actions[:, 6], (-1.0, 1.0)))  # gripper fully open or closed
        if success:  # every milestone was passed on the way
            assert score == {"success": 1.0, "frame_grasped": 1.0, "frame_assembled": 1.0,
                             "tool_grasped": 1.0, "tool_on_frame": 1.0}
            wins.append(seed)
        else:
            print(f"seed {seed}: failed in stage {expert.stage}/{expert.waypoint}")
    assert len(wins) >= 2, f"the expert solved only {wins} of {seeds}"


def test_expert_is_deterministic_for_a_seed(env):
    _, a1, _, _ = _episode(env, 1001, max_steps=120)
    _, a2, _, _ = _episode(env, 1001, max_steps=120)
    np.testing.assert_array_equal(a1, a2)
