"""What each task observes and does, in its own names and in LeRobot's: the one statement of the
task -> LeRobot feature mapping, below everything that uses it (numpy only: no torch, no
simulator).

`envs.tasks` builds each task's `TaskSpec` (a `TaskFeatures` with the simulator's settings) from
`TASK_FEATURES`; `envs.to_lerobot` names a dataset's columns by it; `ragdp.convert` checks a
converted LeRobot policy against it; `client.rollout` and `envs.evaluate` feed a policy that
observes LeRobot's features by it (`observation_index`, `camera_keys`). It lives in `ragdp`
so that the converter reads it without importing `envs` (ragdp imports no module above it).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from types import MappingProxyType
from typing import Any

import numpy as np

# LeRobot's names: the robot's own state is observation.state, what it observes of the world
# observation.environment_state (LeRobot's Push-T keypoint datasets: agent position and the
# T's keypoints); LeRobot conditions on state first.
LEROBOT_STATE, LEROBOT_ENV = "observation.state", "observation.environment_state"


@dataclass(frozen=True, kw_only=True)
class TaskFeatures:
    name: str                              # "square_ph", "square_mh", "toolhang_ph", "pusht"
    obs_keys: tuple[str, ...]              # fixed order of the flat observation vector
    obs_dims: dict[str, int]               # per key
    action_dim: int
    # LeRobot's feature names for this task's observations: feature -> the task's keys
    # concatenated into it, in LeRobot's conditioning order (observation.state first).
    lerobot_features: Mapping[str, tuple[str, ...]] = field(default_factory=dict, hash=False,
                                                            compare=False)
    # The cameras the task renders for image policies: the camera's observation key (robomimic's
    # names: `agentview_image`, ...; Push-T's is gym-pusht's `pixels`) -> its LeRobot feature
    # (`observation.image`, `observation.images.agentview`, ...): the image half of the same
    # mapping. Frames are (H, W, 3) uint8 in the env's observation dict, at a size an env is
    # built with (`camera_size` by default, (H, W)).
    cameras: Mapping[str, str] = field(default_factory=dict, hash=False, compare=False)
    camera_size: tuple[int, int] = (84, 84)

    def features_fields(self) -> dict[str, Any]:
        """These fields as keyword arguments (a subclass built from them: envs' TaskSpec)."""
        return {f.name: getattr(self, f.name) for f in fields(TaskFeatures)}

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


_ROBOT_DIMS = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}
# robomimic's image datasets' camera keys (robosuite's observation names, 84 x 84 there) and
# LeRobot's `observation.images.<camera>` names for them.
_ROBOSUITE_CAMERAS = {f"{cam}_image": f"observation.images.{cam}"
                      for cam in ("agentview", "robot0_eye_in_hand")}


def _robosuite(name: str, object_dim: int) -> TaskFeatures:
    return TaskFeatures(
        name=name, obs_keys=("object", *_ROBOT_DIMS),
        obs_dims={"object": object_dim, **_ROBOT_DIMS}, action_dim=7,
        lerobot_features={LEROBOT_STATE: tuple(_ROBOT_DIMS), LEROBOT_ENV: ("object",)},
        cameras=_ROBOSUITE_CAMERAS, camera_size=(84, 84))


TASK_FEATURES: Mapping[str, TaskFeatures] = MappingProxyType({
    "square_ph": _robosuite("square_ph", 14),
    "square_mh": _robosuite("square_mh", 14),
    "toolhang_ph": _robosuite("toolhang_ph", 44),
    "pusht": TaskFeatures(
        name="pusht", obs_keys=("agent_pos", "environment_state"),
        obs_dims={"agent_pos": 2, "environment_state": 16}, action_dim=2,
        lerobot_features={LEROBOT_STATE: ("agent_pos",), LEROBOT_ENV: ("environment_state",)},
        # gym-pusht's `pixels` (its pixels_agent_pos observation), 96 x 96 as LeRobot's Push-T
        # image policy and dataset (lerobot/pusht's observation.image) have it
        cameras={"pixels": "observation.image"}, camera_size=(96, 96)),
})
