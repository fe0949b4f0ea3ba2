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
from ragdp.task_features import TASK_FEATURES

_ROBOSUITE_KWARGS: dict[str, Any] = dict(
    robots="Panda", control_freq=20, reward_shaping=False, ignore_done=True,
    has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
    use_object_obs=True, hard_reset=False)


def _robosuite_spec(name: str, env_name: str, max_steps: int) -> TaskSpec:
    return TaskSpec(
        **TASK_FEATURES[name].features_fields(), env_name=env_name, env_type=1,
        max_steps=max_steps, control_freq=20, action_normalization="identity",
        env_kwargs=dict(_ROBOSUITE_KWARGS))


# What each task observes, acts and renders, in its own and LeRobot's names, is
# ragdp.task_features.TASK_FEATURES (the one statement of the mapping); here, how it runs.
TASKS: Mapping[str, TaskSpec] = MappingProxyType({
    "square_ph": _robosuite_spec("square_ph", "NutAssemblySquare", 400),
    "square_mh": _robosuite_spec("square_mh", "NutAssemblySquare", 500),
    "toolhang_ph": _robosuite_spec("toolhang_ph", "ToolHang", 700),
    "pusht": TaskSpec(
        **TASK_FEATURES["pusht"].features_fields(), env_name="gym_pusht/PushT-v0", env_type=2,
        max_steps=300, control_freq=10, action_normalization="minmax",
        env_kwargs={"obs_type": "environment_state_agent_pos"}, hold="last_target"),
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
