"""Push-T as a `TaskEnv`: gym-pusht's `PushT-v0`, headless, keypoint observations.

The policy sees `agent_pos` (2) and `environment_state` (the T's 8 keypoints, 16) and commands the
agent's absolute target position in [0, 512]^2, tracked by gym-pusht's PD controller at 10 Hz.
The task spec is the registry's (`envs.tasks.get_task("pusht")`).

Simulator state (`get_state`, `reset_to_state`), float64, 10 values:

    [agent_x, agent_y, block_x, block_y, block_angle,
     agent_vx, agent_vy, block_vx, block_vy, block_angular_velocity]

Cameras (`cameras={"pixels": (H, W)}`, image policies): each observation also holds `pixels`,
(H, W, 3) uint8, the frame gym-pusht's `pixels_agent_pos` observation gives (its `_render()` at
observation_width x observation_height: the 512 x 512 pygame drawing resized by OpenCV), beside
the keypoints. `video_size` ((H, W)): `render_video()` gives gym-pusht's visualisation (the
same drawing with the commanded target marked) at that size. Neither is drawn unless asked.

The first five are gym-pusht's own "state" layout (block position = the body origin, angle in
radians, not wrapped). A 5-value legacy state is accepted too and restored with zero velocities.
Unlike gym-pusht's `reset(options={"reset_to_state": ...})`, the restore sets the block's angle
BEFORE its position (the angle rotates the body about its centre of gravity, which is not its
origin) and does not step the physics, so `reset_to_state(get_state())` reproduces the body poses
exactly.
"""

from __future__ import annotations

import os

import numpy as np

from envs.base import StepResult, TaskSpec

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # gym-pusht imports pygame

import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)
import gymnasium as gym

OBS_TYPE = "environment_state_agent_pos"
PIXELS = "pixels"
ACTION_LOW, ACTION_HIGH = 0.0, 512.0
STATE_DIM = 10
LEGACY_STATE_DIM = 5


class PushTTaskEnv:
    """gym-pusht behind the `TaskEnv` protocol; `raw` is the unwrapped gym-pusht env."""

    def __init__(self, spec: TaskSpec, cameras: dict[str, tuple[int, int]] | None = None,
                 video_size: tuple[int, int] | None = None) -> None:
        self.spec = spec
        cameras = dict(cameras or {})
        if set(cameras) - {PIXELS}:
            raise ValueError(f"Push-T renders only {PIXELS!r}, not "
                             f"{sorted(set(cameras) - {PIXELS})}")
        self.cameras: tuple[str, ...] = tuple(cameras)
        self.video_size = video_size
        kwargs = dict(spec.env_kwargs)
        if PIXELS in cameras:
            kwargs["observation_height"], kwargs["observation_width"] = map(int, cameras[PIXELS])
        if video_size is not None:       # gym-pusht's target marker needs >= 96 pixels a side
            scale = max(1.0, 96 / min(video_size))
            kwargs["visualization_height"], kwargs["visualization_width"] = (
                int(round(x * scale)) for x in video_size)
        obs_type = kwargs.setdefault("obs_type", OBS_TYPE)
        if obs_type != OBS_TYPE:
            raise ValueError(f"PushTTaskEnv needs obs_type={OBS_TYPE!r}, got {obs_type!r}")
        self._gym_env = gym.make(spec.env_name, disable_env_checker=True, **kwargs)
        self.raw = self._gym_env.unwrapped
        self._check_control_freq()
        self.raw.reset(seed=0)  # gym-pusht builds its space on reset; `raw` is usable at once
        self._start_episode()

    # ---- TaskEnv -------------------------------------------------------------------------

    def reset(self, seed: int) -> dict[str, np.ndarray]:
        obs, _ = self.raw.reset(seed=int(seed))
        self._start_episode()
        return self._format_obs(obs)

    def step(self, action: np.ndarray) -> StepResult:
        target = np.asarray(action, dtype=np.float64).reshape(-1)
        if target.shape != (self.spec.action_dim,):
            raise ValueError(f"action must have shape ({self.spec.action_dim},), "
                             f"got {target.shape}")
        target = np.clip(target, ACTION_LOW, ACTION_HIGH)
        obs, reward, _, _, raw_info = self.raw.step(target)
        self._steps += 1
        coverage = float(raw_info["coverage"])
        success = bool(raw_info["is_success"])
        self._max_coverage = max(self._max_coverage, coverage)
        self._max_reward = max(self._max_reward, float(reward))
        self._succeeded = self._succeeded or success
        info = {
            "coverage": coverage,
            "is_success": success,
            "block_pose": np.asarray(raw_info["block_pose"], dtype=np.float64),
            "step": self._steps,
        }
        done = success or self._steps >= self.spec.max_steps
        return StepResult(self._format_obs(obs), float(reward), done, success, info)

    def score(self) -> dict[str, float]:
        return {
            "success": float(self._succeeded),
            "coverage": self._max_coverage,
            "reward": self._max_reward,
        }

    def get_state(self) -> np.ndarray:
        agent, block = self.raw.agent, self.raw.block
        return np.array(
            [*agent.position, *block.position, block.angle,
             *agent.velocity, *block.velocity, block.angular_velocity],
            dtype=np.float64,
        )

    def reset_to_state(self, state: np.ndarray) -> dict[str, np.ndarray]:
        """Restore a `get_state` vector (or a legacy 5-value one); starts a new episode count."""
        state = _full_state(state)
        # gym-pusht's own restore rebuilds the space (fresh contacts); its pose is then overwritten.
        self.raw.reset(options={"reset_to_state": state[:LEGACY_STATE_DIM]})
        agent, block = self.raw.agent, self.raw.block
        agent.position = (state[0], state[1])
        agent.velocity = (state[5], state[6])
        block.angle = state[4]  # before the position: the angle rotates about the centre of mass
        block.position = (state[2], state[3])
        block.velocity = (state[7], state[8])
        block.angular_velocity = state[9]
        self._start_episode()
        return self._format_obs(self.raw.get_obs())

    def close(self) -> None:
        self._gym_env.close()

    def render_video(self) -> np.ndarray:
        """The current scene as a video frame, (H, W, 3) uint8 at `video_size`."""
        if self.video_size is None:
            raise RuntimeError("this Push-T env was built without a video_size")
        frame = self.raw._render(visualize=True)
        h, w = map(int, self.video_size)
        if frame.shape[:2] != (h, w):
            import cv2  # gym-pusht's own resizer
            frame = cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(frame)

    # ---- helpers -------------------------------------------------------------------------

    @property
    def steps(self) -> int:
        """Control steps taken since the last reset."""
        return self._steps

    @property
    def success_threshold(self) -> float:
        return float(self.raw.success_threshold)

    def _start_episode(self) -> None:
        self._steps = 0
        self._max_coverage = 0.0
        self._max_reward = 0.0
        self._succeeded = False

    def _format_obs(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = {key: np.array(obs[key], dtype=np.float64).reshape(-1) for key in self.spec.obs_keys}
        if self.cameras:                       # gym-pusht's pixels_agent_pos frame
            out[PIXELS] = np.ascontiguousarray(self.raw._render(visualize=False), dtype=np.uint8)
        return out

    def _check_control_freq(self) -> None:
        raw_hz = int(self.raw.control_hz)
        if raw_hz != self.spec.control_freq:
            raise ValueError(f"gym-pusht runs at {raw_hz} Hz, spec says {self.spec.control_freq}")


def _full_state(state: np.ndarray) -> np.ndarray:
    state = np.asarray(state, dtype=np.float64).reshape(-1)
    if state.shape == (LEGACY_STATE_DIM,):
        return np.concatenate([state, np.zeros(STATE_DIM - LEGACY_STATE_DIM)])
    if state.shape != (STATE_DIM,):
        raise ValueError(f"Push-T state must have {STATE_DIM} (or {LEGACY_STATE_DIM}) values, "
                         f"got shape {state.shape}")
    return state
