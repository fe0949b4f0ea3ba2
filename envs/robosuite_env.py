"""Headless robosuite tasks (NutAssemblySquare, ToolHang) behind the `TaskEnv` interface.

One robosuite env is built per `RobosuiteTaskEnv` and reused across episodes: `reset(seed)`
reseeds robosuite's own generator *in place* (the placement samplers and the robot's
initialisation noise hold a reference to `env.rng`) and does a soft reset, so the same seed
gives the same scene without the ~0.3 s model rebuild of a hard reset.

The low-dim "object" vector is assembled from named observables in robomimic's order
(pos, quat, to_eef_pos, to_eef_quat per object), not from robosuite 1.5.2's "object-state",
which orders the per-object pieces differently.

Cameras (`cameras={"agentview_image": (H, W), ...}`, image policies; robomimic's image datasets'
keys, `<camera>_image`): robosuite renders them offscreen at that size into each observation,
(H, W, 3) uint8 as robosuite returns them (its default OpenGL convention, bottom row first, as
in robomimic's image datasets). `video_size` ((H, W)): `render_video()` renders the `agentview`
camera upright at that size. Either needs an OpenGL context: MuJoCo's EGL
(`MUJOCO_GL=egl`, Mesa's software EGL on a machine without a GPU), set here when MUJOCO_GL is
unset or `disable` and robosuite is not imported yet. Without either nothing is rendered.
"""

from __future__ import annotations

import logging
import os
import sys
from typing import Any

import numpy as np

from envs.base import StepResult, TaskSpec

os.environ.setdefault("MUJOCO_GL", "disable")

# What robosuite 1.5.2 logs at every import and env build, none of it ours to act on: no
# private macro file (its defaults are the ones we want), robosuite_models and mink not
# installed (robots and an IK controller these tasks do not use), where the Panda's
# controller config was read from. Dropped before they print; its other messages still show.
_ROBOSUITE_NOTES = ("No private macro file found", "It is recommended to use a private macro",
                    "To setup, run:", "Could not import robosuite_models",
                    "Could not load the mink-based", "Loading controller configuration from")


def _not_a_robosuite_note(record: logging.LogRecord) -> bool:
    return not str(record.msg).startswith(_ROBOSUITE_NOTES)


logging.getLogger("robosuite_logs").addFilter(_not_a_robosuite_note)   # robosuite's logger

ROBOT_OBS_KEYS: tuple[str, ...] = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
VIDEO_CAMERA = "agentview"
_GL_OFF = ("disable", "disabled", "off", "false", "0")


def _gl_for_rendering() -> None:
    """Make robosuite render offscreen: MUJOCO_GL=egl where it is unset or `disable` (this
    module's headless default), which robosuite reads once, at its import."""
    if os.environ.get("MUJOCO_GL", "").lower().strip() not in ("", *_GL_OFF):
        return
    if "robosuite" in sys.modules:
        from robosuite.utils import binding_utils
        if getattr(binding_utils, "_MUJOCO_GL", "") in _GL_OFF:
            from ragdp.errors import ConfigError
            raise ConfigError("rendering robosuite needs an OpenGL backend, but robosuite was "
                              "imported with MUJOCO_GL=disable: set MUJOCO_GL=egl (no GPU: "
                              "Mesa's software EGL) before starting")
        return
    os.environ["MUJOCO_GL"] = "egl"


def _object_pose_keys(obj: str) -> tuple[str, ...]:
    """robomimic's per-object order: world pose first, then pose relative to the eef."""
    return (f"{obj}_pos", f"{obj}_quat", f"{obj}_to_robot0_eef_pos", f"{obj}_to_robot0_eef_quat")


OBJECT_OBS_KEYS: dict[str, tuple[str, ...]] = {
    # 3 + 4 + 3 + 4 = 14
    "NutAssemblySquare": _object_pose_keys("SquareNut"),
    # 3 objects x 14 + 2 flags = 44 (robosuite's offline_study order used by robomimic)
    "ToolHang": (*_object_pose_keys("base"), *_object_pose_keys("frame"),
                 *_object_pose_keys("tool"), "frame_is_assembled", "tool_on_frame"),
}


def _grasped(objects: str, index: str | None = None):
    """Milestone: the gripper holds the env's object `objects` (or `objects[index]`)."""
    def check(raw) -> bool:
        obj = getattr(raw, objects)
        if index is not None:
            obj = obj[getattr(raw, index)]
        return bool(raw._check_grasp(gripper=raw.robots[0].gripper, object_geoms=obj))
    return check


# Sub-task milestones per env, recorded as "seen during the episode" in `score()`: they say
# where failed episodes stop (a long task's success rate alone does not).
MILESTONES: dict[str, dict[str, Any]] = {
    "NutAssemblySquare": {"nut_grasped": _grasped("nuts", "nut_id")},
    "ToolHang": {"frame_grasped": _grasped("frame"),
                 "frame_assembled": lambda raw: bool(raw._check_frame_assembled()),
                 "tool_grasped": _grasped("tool"),
                 "tool_on_frame": lambda raw: bool(raw._check_tool_on_frame())},
}

DEFAULT_ENV_KWARGS: dict[str, Any] = dict(
    robots="Panda",                 # default composite controller: arm OSC_POSE (delta) + gripper
    control_freq=20,
    reward_shaping=False,
    ignore_done=True,
    has_renderer=False,
    has_offscreen_renderer=False,
    use_camera_obs=False,
    use_object_obs=True,
    hard_reset=False,               # soft reset: reuse the compiled model across episodes
)


class RobosuiteTaskEnv:
    """A robosuite task with a fixed low-dim observation layout.

    Attributes:
        spec: the task spec (obs keys/dims, max_steps, action dim).
        raw: the underlying robosuite env, for experts that read privileged state.
    """

    def __init__(self, spec: TaskSpec, cameras: dict[str, tuple[int, int]] | None = None,
                 video_size: tuple[int, int] | None = None):
        cameras = dict(cameras or {})
        if cameras or video_size:
            _gl_for_rendering()
        import robosuite  # lazy: importing envs must not pull in the simulator

        if spec.env_name not in OBJECT_OBS_KEYS:
            raise ValueError(f"RobosuiteTaskEnv has no observation layout for {spec.env_name!r}; "
                             f"known: {sorted(OBJECT_OBS_KEYS)}")
        bad = [k for k in cameras if not k.endswith("_image")]
        if bad:
            raise ValueError(f"camera keys are <camera>_image (robomimic's names), got {bad}")
        self.spec = spec
        self.cameras: tuple[str, ...] = tuple(cameras)
        self.video_size = video_size
        kwargs = {**DEFAULT_ENV_KWARGS, **spec.env_kwargs}
        if cameras or video_size:
            kwargs["has_offscreen_renderer"] = True
        if cameras:
            kwargs.update(use_camera_obs=True,
                          camera_names=[k[:-len("_image")] for k in cameras],
                          camera_heights=[int(h) for h, _ in cameras.values()],
                          camera_widths=[int(w) for _, w in cameras.values()])
        self.raw = robosuite.make(spec.env_name, **kwargs)
        self._object_keys = OBJECT_OBS_KEYS[spec.env_name]
        self._milestones = MILESTONES.get(spec.env_name, {})
        self._new_episode()
        self._check_layout(self.raw.reset())

    def _new_episode(self) -> None:
        self._t = 0
        self._success_seen = False
        self._seen = dict.fromkeys(self._milestones, False)

    # -- observations -----------------------------------------------------------------------

    def _check_layout(self, raw_obs: dict[str, np.ndarray]) -> None:
        missing = [k for k in (*self._object_keys, *ROBOT_OBS_KEYS) if k not in raw_obs]
        if missing:
            raise KeyError(f"{self.spec.env_name} observation lacks {missing}; "
                           f"available: {sorted(raw_obs)}")
        obs = self._convert(raw_obs)
        wrong = {k: (obs[k].shape[0], self.spec.obs_dims[k])
                 for k in self.spec.obs_keys if obs[k].shape[0] != self.spec.obs_dims[k]}
        if wrong:
            raise ValueError(f"{self.spec.name}: observation dims (got, spec) differ: {wrong}")

    def _convert(self, raw_obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        obj = np.concatenate([np.asarray(raw_obs[k], dtype=np.float64).reshape(-1)
                              for k in self._object_keys])
        obs = {"object": obj}
        for k in ROBOT_OBS_KEYS:
            obs[k] = np.asarray(raw_obs[k], dtype=np.float64).reshape(-1).copy()
        for k in self.cameras:
            obs[k] = np.ascontiguousarray(raw_obs[k], dtype=np.uint8)
        return obs

    def _observe(self) -> dict[str, np.ndarray]:
        return self._convert(self.raw._get_observations(force_update=True))

    # -- TaskEnv ----------------------------------------------------------------------------

    def reset(self, seed: int) -> dict[str, np.ndarray]:
        seed = int(seed)
        # Reseed in place: samplers and robots keep references to this Generator object.
        self.raw.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        np.random.seed(seed % 2**32)
        raw_obs = self.raw.reset()
        self._new_episode()
        return self._convert(raw_obs)

    def step(self, action: np.ndarray) -> StepResult:
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape[0] != self.spec.action_dim:
            raise ValueError(f"{self.spec.name}: action has {action.shape[0]} dims, "
                             f"expected {self.spec.action_dim}")
        raw_obs, reward, _, info = self.raw.step(np.clip(action, -1.0, 1.0))
        self._t += 1
        success = bool(self.raw._check_success())
        self._success_seen |= success
        for name, check in self._milestones.items():
            self._seen[name] = self._seen[name] or check(self.raw)
        done = success or self._t >= self.spec.max_steps
        return StepResult(obs=self._convert(raw_obs), reward=float(reward), done=done,
                          success=success, info=dict(info, t=self._t))

    def score(self) -> dict[str, float]:
        return {"success": float(self._success_seen),
                **{name: float(seen) for name, seen in self._seen.items()}}

    def get_state(self) -> np.ndarray:
        return np.asarray(self.raw.sim.get_state().flatten(), dtype=np.float64)

    def reset_to_state(self, state: np.ndarray) -> dict[str, np.ndarray]:
        """Restore a flattened MuJoCo state (from `get_state`) and return its observation."""
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        expected = self.get_state().shape[0]
        if state.shape[0] != expected:
            raise ValueError(f"{self.spec.name}: state has {state.shape[0]} entries, "
                             f"this simulator expects {expected}")
        self.raw.reset()  # cheap soft reset: fresh controllers, timestep 0, observables cleared
        self.raw.sim.set_state_from_flattened(state)
        self.raw.sim.forward()
        self._refresh_controllers()
        self._new_episode()
        # robosuite's relative-pose observables read object poses cached by the previous
        # observation pass; one extra pass makes them describe the restored state.
        self.raw._get_observations(force_update=True)
        return self._observe()

    def _refresh_controllers(self) -> None:
        """Make the controllers read the restored state instead of the one they cached.

        The restored posture also becomes the OSC nullspace target (`initial_joint`), which
        a fresh reset sets from the robot's noisy initial joints: this makes restoring a demo's
        first state match the original episode (for a mid-episode state it is an approximation).
        """
        for robot in self.raw.robots:
            for controller in robot.part_controllers.values():
                controller.update(force=True)
                for initial, current in (("initial_joint", "joint_pos"),
                                         ("initial_ref_pos", "ref_pos"),
                                         ("initial_ref_ori_mat", "ref_ori_mat")):
                    if hasattr(controller, initial) and hasattr(controller, current):
                        setattr(controller, initial, np.array(getattr(controller, current)))
                controller.reset_goal()

    def render_video(self) -> np.ndarray:
        """The current scene from the `agentview` camera, upright, (H, W, 3) uint8 at
        `video_size`."""
        if self.video_size is None:
            raise RuntimeError("this robosuite env was built without a video_size")
        h, w = self.video_size
        frame = self.raw.sim.render(camera_name=VIDEO_CAMERA, width=int(w), height=int(h))
        return np.ascontiguousarray(frame[::-1])

    def close(self) -> None:
        self.raw.close()
