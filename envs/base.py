"""The contract every task, environment and scripted expert in `envs/` follows.

A task is a frozen `TaskSpec` (what the policy sees and does) plus a factory for a `TaskEnv`
(a headless simulator behind one small interface). Scripted experts read privileged simulator
state through the env and return one action per control step.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ragdp.task_features import TaskFeatures

EVAL_SEED_START = 100_000
"""Evaluation seeds start here; training/demo seeds must stay below it."""


def parse_seeds(text: str) -> list[int]:
    """'0:100' (a range), '1,5,9', or a mix such as '0:10,100000'."""
    seeds: list[int] = []
    for part in text.split(","):
        if ":" in part:
            low, high = part.split(":")
            seeds.extend(range(int(low), int(high)))
        elif part.strip():
            seeds.append(int(part))
    return seeds


@dataclass(frozen=True, kw_only=True)
class TaskSpec(TaskFeatures):
    """A task: what it observes and does, in its own and LeRobot's names (`TaskFeatures`, from
    ragdp.task_features: the one statement of the task -> LeRobot feature mapping, which
    ragdp.convert reads without importing envs), and how its simulator runs."""
    env_name: str                          # simulator's own name (robosuite env or gym id)
    env_type: int                          # robomimic EnvType: 1 robosuite, 2 gym, 3 ...
    max_steps: int                         # control steps an episode may take at most
    control_freq: int                      # Hz
    action_normalization: str = "identity"  # "identity" (delta actions in [-1,1]) or "minmax"
    env_kwargs: dict[str, Any] = field(default_factory=dict, hash=False, compare=False)
    # what holding still means while the robot waits for a chunk (real time: envs.realtime):
    # "zero_delta" (robosuite's OSC takes motion deltas) or "last_target" (Push-T's action is
    # the agent's target position)
    hold: str = "zero_delta"

    def hold_action(self, last: np.ndarray | None, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The action that holds the robot still: zero motion with the last gripper command
        (open before the first) for a delta controller; the last target (the agent's position
        before the first) for a position target."""
        if self.hold == "last_target":
            return np.asarray(last if last is not None else obs["agent_pos"], np.float64).copy()
        a = np.zeros(self.action_dim)
        a[-1] = -1.0 if last is None else last[-1]
        return a

    def flatten_obs(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Concatenate an observation dict into the flat vector in `obs_keys` order."""
        return np.concatenate([np.asarray(obs[k], dtype=np.float32).reshape(-1)
                               for k in self.obs_keys])


@dataclass
class StepResult:
    obs: dict[str, np.ndarray]
    reward: float
    done: bool
    success: bool
    info: dict[str, Any]


@runtime_checkable
class TaskEnv(Protocol):
    spec: TaskSpec

    def reset(self, seed: int) -> dict[str, np.ndarray]:
        """Reset reproducibly from an integer seed; returns the observation dict."""

    def step(self, action: np.ndarray) -> StepResult: ...

    def score(self) -> dict[str, float]:
        """Episode score so far: {'success': 0/1, ...} (Push-T adds 'coverage')."""

    def get_state(self) -> np.ndarray:
        """Flattened simulator state, enough to replay a demo from."""

    def reset_to_state(self, state: np.ndarray) -> dict[str, np.ndarray]: ...

    def close(self) -> None: ...


class Expert(Protocol):
    """A scripted expert using privileged state of `env` (the TaskEnv it was built for)."""

    def reset(self, seed: int) -> None: ...

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...
