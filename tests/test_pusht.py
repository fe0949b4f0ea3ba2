"""Push-T task env and scripted expert, on the real gym-pusht simulator (no mocks)."""

from __future__ import annotations

import numpy as np
import pytest

from envs.base import EVAL_SEED_START, TaskEnv
from envs.experts.pusht import PhysicsCopy, PushTExpert, SimState, run_episode
from envs.pusht_env import PushTTaskEnv
from envs.tasks import get_task, make_env

REPLAY_TOLERANCE = 1e-6  # px / rad: stepping from a restored state reproduces the trajectory


@pytest.fixture()
def env():
    task_env = make_env("pusht")
    yield task_env
    task_env.close()


def random_targets(seed: int, n: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(50.0, 460.0, size=(n, 2))


def rollout_obs(env: PushTTaskEnv, actions: np.ndarray) -> np.ndarray:
    return np.stack([env.spec.flatten_obs(env.step(a).obs) for a in actions]).astype(np.float64)


def test_implements_task_env_protocol(env):
    assert isinstance(env, TaskEnv)
    assert type(env.raw).__name__ == "PushTEnv"  # the unwrapped gym-pusht env
    assert env.spec == get_task("pusht")
    assert env.spec.env_type == 2 and env.spec.action_normalization == "minmax"


def test_observation_keys_order_and_shapes(env):
    obs = env.reset(3)
    assert list(obs) == ["agent_pos", "environment_state"]
    assert obs["agent_pos"].shape == (2,) and obs["environment_state"].shape == (16,)
    assert env.spec.flatten_obs(obs).shape == (env.spec.obs_dim,) == (18,)
    np.testing.assert_array_equal(obs["agent_pos"], np.array(env.raw.agent.position))
    keypoints = env.raw.get_keypoints(env.raw._block_shapes).reshape(-1)
    np.testing.assert_array_equal(obs["environment_state"], keypoints)


def test_reset_is_reproducible(env):
    other = make_env("pusht")
    first = env.spec.flatten_obs(env.reset(11))
    env.reset(12)
    again = env.spec.flatten_obs(env.reset(11))
    fresh = env.spec.flatten_obs(other.reset(11))
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(first, fresh)
    assert not np.array_equal(first, env.spec.flatten_obs(env.reset(EVAL_SEED_START)))
    actions = random_targets(0, 20)
    env.reset(11)
    other.reset(11)
    np.testing.assert_array_equal(rollout_obs(env, actions), rollout_obs(other, actions))
    other.close()


def test_step_reward_success_and_score(env):
    env.reset(5)
    result = env.step(np.array([600.0, -10.0]))  # clipped into [0, 512]^2
    coverage = result.info["coverage"]
    assert result.reward == pytest.approx(np.clip(coverage / 0.95, 0.0, 1.0))
    assert result.success == (coverage > env.success_threshold) and not result.done
    score = env.score()
    assert set(score) == {"success", "coverage", "reward"}
    assert score["coverage"] == pytest.approx(coverage)
    with pytest.raises(ValueError):
        env.step(np.zeros(3))


def test_episode_ends_at_horizon(env):
    env.reset(7)
    hold = np.array(env.raw.agent.position)
    results = [env.step(hold) for _ in range(env.spec.max_steps)]
    assert [r.done for r in results].index(True) == env.spec.max_steps - 1
    assert env.score()["success"] == 0.0


def test_state_round_trip_reproduces_trajectory(env):
    env.reset(21)
    rollout_obs(env, random_targets(1, 30))  # get the block moving and touched
    state = env.get_state()
    actions = random_targets(2, 40)
    expected = rollout_obs(env, actions)
    expected_end = env.get_state()

    restored = make_env("pusht")
    restored.reset(999)
    restored.reset_to_state(state)
    np.testing.assert_array_equal(restored.get_state(), state)  # poses and velocities exact
    replayed = rollout_obs(restored, actions)
    assert np.abs(replayed - expected).max() < REPLAY_TOLERANCE
    assert np.abs(restored.get_state() - expected_end).max() < REPLAY_TOLERANCE
    restored.close()


def test_legacy_five_value_state_is_accepted(env):
    env.reset(0)
    obs = env.reset_to_state(np.array([100.0, 120.0, 300.0, 280.0, 1.0]))
    np.testing.assert_array_equal(obs["agent_pos"], [100.0, 120.0])
    np.testing.assert_array_equal(env.get_state()[:5], [100.0, 120.0, 300.0, 280.0, 1.0])
    with pytest.raises(ValueError):
        env.reset_to_state(np.zeros(4))


def test_physics_copy_predicts_the_env_exactly(env):
    env.reset(4)
    start = SimState.read(env.raw)
    block = start.block_pose[:2]
    targets = np.linspace(start.agent_pos, block + (block - start.agent_pos) * 0.3, 25)
    predicted = PhysicsCopy(env.raw).rollout(start, targets)
    actual = np.array([env.step(t).info["block_pose"] for t in targets])
    assert np.abs(actual - start.block_pose).max() > 1.0  # the push did move the block
    np.testing.assert_array_equal(predicted, actual)


@pytest.mark.parametrize("seed", [0, 1, EVAL_SEED_START])
def test_expert_succeeds(env, seed):
    expert = PushTExpert(env, np.random.default_rng(0))
    result = run_episode(env, expert, seed)
    assert result.success, result
    assert result.steps < env.spec.max_steps


def test_expert_is_deterministic(env):
    def actions(seed: int) -> np.ndarray:
        expert = PushTExpert(env, np.random.default_rng(0))
        obs = env.reset(seed)
        expert.reset(seed)
        taken = []
        for _ in range(40):
            taken.append(expert.act(obs))
            obs = env.step(taken[-1]).obs
        return np.array(taken)

    np.testing.assert_array_equal(actions(2), actions(2))
