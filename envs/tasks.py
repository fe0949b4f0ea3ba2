"""The task registry: one frozen `TaskSpec` per task, plus factories for envs and experts.

Simulators and experts are imported lazily, so a missing or broken one only breaks its own
task (and importing `envs` never needs torch or a simulator).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any

import numpy as np

from envs.base import Expert, TaskEnv, TaskSpec

_ROBOT_DIMS = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}
# LeRobot's names: the robot's own state is observation.state, what it observes of the world
# observation.environment_state (LeRobot's Push-T keypoint datasets: agent position and the
# T's keypoints); LeRobot conditions on state first.
LEROBOT_STATE, LEROBOT_ENV = "observation.state", "observation.environment_state"
_ROBOSUITE_KWARGS: dict[str, Any] = dict(
    robots="Panda", control_freq=20, reward_shaping=False, ignore_done=True,
    has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
    use_object_obs=True, hard_reset=False)


# robomimic's image datasets' camera keys (robosuite's observation names, 84 x 84 there) and
# LeRobot's `observation.images.<camera>` names for them.
_ROBOSUITE_CAMERAS = {f"{cam}_image": f"observation.images.{cam}"
                      for cam in ("agentview", "robot0_eye_in_hand")}


def _robosuite_spec(name: str, env_name: str, object_dim: int, max_steps: int) -> TaskSpec:
    return TaskSpec(
        name=name, env_name=env_name, env_type=1,
        obs_keys=("object", *_ROBOT_DIMS), obs_dims={"object": object_dim, **_ROBOT_DIMS},
        action_dim=7, max_steps=max_steps, control_freq=20, action_normalization="identity",
        env_kwargs=dict(_ROBOSUITE_KWARGS),
        lerobot_features={LEROBOT_STATE: tuple(_ROBOT_DIMS), LEROBOT_ENV: ("object",)},
        cameras=_ROBOSUITE_CAMERAS, camera_size=(84, 84))



TASKS: Mapping[str, TaskSpec] = MappingProxyType({
    "square_ph": _robosuite_spec("square_ph", "NutAssemblySquare", 14, 400),
    "square_mh": _robosuite_spec("square_mh", "NutAssemblySquare", 14, 500),
    "toolhang_ph": _robosuite_spec("toolhang_ph", "ToolHang", 44, 700),
    "pusht": TaskSpec(
        name="pusht", env_name="gym_pusht/PushT-v0", env_type=2,
        obs_keys=("agent_pos", "environment_state"),
        obs_dims={"agent_pos": 2, "environment_state": 16},
        action_dim=2, max_steps=300, control_freq=10, action_normalization="minmax",
        env_kwargs={"obs_type": "environment_state_agent_pos"},
        lerobot_features={LEROBOT_STATE: ("agent_pos",), LEROBOT_ENV: ("environment_state",)},
        # gym-pusht's `pixels` (its pixels_agent_pos observation), 96 x 96 as LeRobot's Push-T
        # image policy and dataset (lerobot/pusht's observation.image) have it
        cameras={"pixels": "observation.image"}, camera_size=(96, 96)),
})

# task name -> (module, class) of its env and expert; imported only when asked for.
_ENV_CLASSES: dict[str, tuple[str, str]] = {
    "square_ph": ("envs.robosuite_env", "RobosuiteTaskEnv"),
    "square_mh": ("envs.robosuite_env", "RobosuiteTaskEnv"),
    "toolhang_ph": ("envs.robosuite_env", "RobosuiteTaskEnv"),
    "pusht": ("envs.pusht_env", "PushTTaskEnv"),
}
_EXPERT_CLASSES: dict[str, tuple[str, str]] = {
    "square_ph": ("envs.experts.square", "SquareExpert"),
    "square_mh": ("envs.experts.square", "SquareExpert"),
    "toolhang_ph": ("envs.experts.toolhang", "ToolHangExpert"),
    "pusht": ("envs.experts.pusht", "PushTExpert"),
}
# Tasks whose demos come from several operator profiles (robomimic "MH": better/okay/worse).
PROFILES: Mapping[str, tuple[str, ...]] = MappingProxyType({
    "square_mh": ("better", "okay", "worse"),
})


def task_names() -> list[str]:
    return sorted(TASKS)


def get_task(name: str) -> TaskSpec:
    try:
        return TASKS[name]
    except KeyError:
        raise KeyError(f"unknown task {name!r}; valid tasks: {', '.join(task_names())}") from None


def _load(name: str, table: dict[str, tuple[str, str]], what: str) -> Callable[..., Any]:
    get_task(name)
    module_name, class_name = table[name]
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise ImportError(f"the {what} for task {name!r} lives in {module_name}, "
                          f"which cannot be imported: {e}") from e
    try:
        return getattr(module, class_name)
    except AttributeError:
        raise ImportError(f"{module_name} defines no {class_name} ({what} for {name!r})") from None


def make_env(name: str, cameras: Mapping[str, tuple[int, int]] | None = None,
             video_size: tuple[int, int] | None = None) -> TaskEnv:
    """Build the headless simulator for a task. `cameras` ({camera key: (H, W)}, keys of the
    task's `cameras`): its observations also hold those frames, (H, W, 3) uint8; `video_size`
    ((H, W)): it can `render_video()`. Without either nothing is rendered."""
    cls = _load(name, _ENV_CLASSES, "environment")
    if not cameras and not video_size:
        return cls(get_task(name))
    spec = get_task(name)
    unknown = sorted(set(cameras or {}) - set(spec.cameras))
    if unknown:
        raise ValueError(f"task {name!r} renders no camera {unknown}; its cameras: "
                         f"{list(spec.cameras) or 'none'}")
    return cls(spec, cameras=dict(cameras or {}), video_size=video_size)


def make_expert(name: str, env: TaskEnv, rng: np.random.Generator,
                profile: str | None = None) -> Expert:
    """Build the scripted expert of a task; `profile` picks an operator style (MH tasks)."""
    cls = _load(name, _EXPERT_CLASSES, "expert")
    if profile is None:
        return cls(env, rng)
    allowed = PROFILES.get(name, ())
    if profile not in allowed:
        raise ValueError(f"task {name!r} has no operator profile {profile!r}; "
                         f"profiles: {list(allowed) or 'none'}")
    return cls(env, rng, profile=profile)
