"""The Square task on the real robosuite simulator: seeding, observation layout, expert."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "disable")
pytest.importorskip("robosuite", reason="robosuite (the 'sim' extra) is not installed")

import robosuite.utils.transform_utils as T

from envs.base import TaskEnv
from envs.tasks import get_task, make_env, make_expert, task_names


@pytest.fixture(scope="module")
def env():
    e = make_env("square_ph")
    yield e
    e.close()


def test_registry():
    assert task_names() == ["pusht", "square_mh", "square_ph", "toolhang_ph"]
    assert get_task("square_mh").max_steps == 500 and get_task("toolhang_ph").obs_dim == 53
    assert get_task("pusht").action_normalization == "minmax"
    with pytest.raises(KeyError, match="valid tasks: pusht, square_mh, square_ph, toolhang_ph"):
        get_task("square")


def test_obs_layout(env):
    spec = env.spec
    assert isinstance(env, TaskEnv)
    obs = env.reset(3)
    assert list(obs) == list(spec.obs_keys)
    assert {k: v.shape for k, v in obs.items()} == {
        "object": (14,), "robot0_eef_pos": (3,), "robot0_eef_quat": (4,),
        "robot0_gripper_qpos": (2,)}
    assert spec.flatten_obs(obs).shape == (23,)
    for _ in range(5):
        raw, *_ = env.raw.step(np.zeros(7))
    obs = env._convert(raw)
    # robomimic order: nut_pos, nut_quat (xyzw), nut_to_eef_pos, nut_to_eef_quat
    data, nut = env.raw.sim.data, env.raw.obj_body_id["SquareNut"]
    np.testing.assert_allclose(obs["object"][:3], data.body_xpos[nut])
    np.testing.assert_allclose(obs["object"][3:7], T.convert_quat(data.body_xquat[nut], to="xyzw"))
    np.testing.assert_allclose(obs["object"][7:10], raw["SquareNut_to_robot0_eef_pos"])
    np.testing.assert_allclose(obs["object"][10:], raw["SquareNut_to_robot0_eef_quat"])


def test_reset_is_reproducible(env):
    actions = np.random.default_rng(0).uniform(-1, 1, (15, 7))

    def run(seed: int) -> tuple[np.ndarray, np.ndarray]:
        env.reset(seed)
        s0 = env.get_state()
        for a in actions:
            env.step(a)
        return s0, env.get_state()

    a0, a1 = run(11)
    b0, _ = run(12)
    c0, c1 = run(11)
    np.testing.assert_array_equal(a0, c0)
    np.testing.assert_array_equal(a1, c1)
    assert np.abs(a0 - b0).max() > 1e-3      # another seed places the nut elsewhere


def test_reset_to_state_restores_observation(env):
    env.reset(5)
    for _ in range(10):
        env.step(np.r_[0.3, 0, 0, 0, 0, 0, -1])
    state, obs = env.get_state(), env._observe()
    env.reset(6)
    restored = env.reset_to_state(state)
    np.testing.assert_allclose(env.get_state(), state)
    for k in obs:
        np.testing.assert_allclose(restored[k], obs[k], atol=1e-3)  # kinematics lag a substep
    with pytest.raises(ValueError, match="state has 3 entries"):
        env.reset_to_state(np.zeros(3))


@pytest.mark.parametrize("seed, profile", [(0, None), (1, None), (2, "better")])
def test_expert_succeeds(env, seed, profile):
    expert = make_expert("square_ph" if profile is None else "square_mh", env,
                         np.random.default_rng(seed), profile=profile)
    obs = env.reset(seed)
    expert.reset(seed)
    for _ in range(400):
        r = env.step(expert.act(obs))
        obs = r.obs
        if r.success:
            break
    # the nut was held on the way (a milestone recorded in the score), and reset clears both
    assert r.success and env.score() == {"success": 1.0, "nut_grasped": 1.0}
    env.reset(seed)
    assert env.score() == {"success": 0.0, "nut_grasped": 0.0}


def test_expert_profile_errors(env):
    with pytest.raises(ValueError, match="no operator profile 'better'"):
        make_expert("square_ph", env, np.random.default_rng(0), profile="better")
    with pytest.raises(ValueError, match="no operator profile 'best'"):
        make_expert("square_mh", env, np.random.default_rng(0), profile="best")
