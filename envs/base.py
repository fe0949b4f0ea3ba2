"""The contract every task, environment and scripted expert in `envs/` follows.

A task is a frozen `TaskSpec` (what the policy sees and does) plus a factory for a `TaskEnv`
(a headless simulator behind one small interface). Scripted experts read privileged simulator
state through the env and return one action per control step.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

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


@dataclass(frozen=True)
class TaskSpec:
    name: str                              # "square_ph", "square_mh", "toolhang_ph", "pusht"
    env_name: str                          # simulator's own name (robosuite env or gym id)
    env_type: int                          # robomimic EnvType: 1 robosuite, 2 gym, 3 ...
    obs_keys: tuple[str, ...]              # fixed order of the flat observation vector
    obs_dims: dict[str, int]               # per key
    action_dim: int
    max_steps: int                         # control steps an episode may take at most
    control_freq: int                      # Hz
    action_normalization: str = "identity"  # "identity" (delta actions in [-1,1]) or "minmax"
    env_kwargs: dict[str, Any] = field(default_factory=dict, hash=False, compare=False)
    # LeRobot's feature names for this task's observations: feature -> the task's keys
    # concatenated into it, in LeRobot's conditioning order (observation.state first). The one
    # statement of the mapping: envs.to_lerobot names a dataset's columns by it, ragdp.convert
    # checks a converted policy against it, client.rollout and envs.evaluate feed a policy
    # that observes LeRobot's features by it (`observation_index`).
    lerobot_features: Mapping[str, tuple[str, ...]] = field(default_factory=dict, hash=False,
                                                            compare=False)
    # The cameras the task renders for image policies: the camera's observation key (robomimic's
    # names: `agentview_image`, ...; Push-T's is gym-pusht's `pixels`) -> its LeRobot feature
    # (`observation.image`, `observation.images.agentview`, ...): the image half of the same
    # mapping. Frames are (H, W, 3) uint8 in the env's observation dict, at a size an env is
    # built with (`camera_size` by default, (H, W)).
    cameras: Mapping[str, str] = field(default_factory=dict, hash=False, compare=False)
    camera_size: tuple[int, int] = (84, 84)

    @property
    def obs_dim(self) -> int:
        return sum(self.obs_dims[k] for k in self.obs_keys)

    def feature_dims(self) -> dict[str, int]:
        """Every name a policy's observation key may have for this task, with its size: the
        task's own keys and its LeRobot features."""
        return {**{k: self.obs_dims[k] for k in self.obs_keys},
                **{f: sum(self.obs_dims[k] for k in keys)
                   for f, keys in self.lerobot_features.items()}}

    def camera_keys(self, image_keys: Sequence[str]) -> dict[str, str]:
        """The task's camera behind each of a policy's image keys (the camera's own key, e.g.
        `agentview_image`, or its LeRobot feature, e.g. `observation.images.agentview`); a
        ValueError naming what the task renders when it renders no such camera."""
        by_feature = {f: k for k, f in self.cameras.items()}
        out, missing = {}, []
        for key in image_keys:
            camera = key if key in self.cameras else by_feature.get(key)
            if camera is None:
                missing.append(key)
            else:
                out[key] = camera
        if missing:
            renders = (", ".join(f"{k} (LeRobot {f})" for k, f in self.cameras.items())
                       or "no camera")
            raise ValueError(f"needs camera {missing}, which task {self.name!r} does not render "
                             f"(it renders {renders})")
        return out

    def observation_index(self, keys: Sequence[str], dims: Mapping[str, int],
                          partial: bool = False) -> np.ndarray | None:
        """Where a policy observing `keys` (of sizes `dims`, in its flat order) finds its values
        in this task's flat observation: None when they are the task's own keys in its order
        (nothing to rearrange), else the index array `flat[..., index]` that gives the policy's
        flat observation. A ValueError that says what differs when the policy's keys are
        neither the task's keys nor its LeRobot features, or do not cover the task's
        observation exactly once. `partial` (image policies, which see the rest through their
        cameras): the keys may cover a part of the task's observation, each key at most once."""
        keys = list(keys)
        known = self.feature_dims()
        wrong = {k: int(dims[k]) for k in keys if k in known and int(dims[k]) != known[k]}
        unknown = [k for k in keys if k not in known]
        if keys == list(self.obs_keys) and not wrong:
            return None
        parts = [self.lerobot_features.get(k, (k,)) for k in keys]
        covered = [t for p in parts for t in p]
        fits = (len(set(covered)) == len(covered) and set(covered) <= set(self.obs_keys)
                if partial else sorted(covered) == sorted(self.obs_keys))
        if unknown or wrong or not fits:
            lerobot = {f: list(t) for f, t in self.lerobot_features.items()}
            why = (f"unknown to the task: {unknown}" if unknown else
                   f"sizes differ: {wrong}, the task's {dict((k, known[k]) for k in wrong)}"
                   if wrong else f"they cover {covered}, not each of {list(self.obs_keys)} once"
                   if not partial else f"they cover {covered}: a key twice")
            raise ValueError(
                f"observes {keys} {dict(dims)}, but task {self.name!r} provides "
                f"{list(self.obs_keys)} {self.obs_dims}"
                + (f" (as LeRobot features {lerobot})" if lerobot else "") + f": {why}")
        offsets = np.cumsum([0, *(self.obs_dims[k] for k in self.obs_keys)])
        where = {k: np.arange(offsets[i], offsets[i + 1]) for i, k in enumerate(self.obs_keys)}
        index = np.concatenate([where[t] for t in covered]) if covered else np.zeros(0, int)
        return None if np.array_equal(index, np.arange(self.obs_dim)) else index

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
