"""A privileged waypoint expert for robosuite's NutAssemblySquare, with operator profiles.

Stages: hover above the handle -> descend -> close -> lift -> carry the nut centre over the
square peg with its yaw snapped to a multiple of pi/2 -> lower -> open -> retreat.

Object poses are re-read every step. Once the nut is held, the gripper target is computed from
where the *nut* must go through the current nut-to-gripper transform, so grasp offsets and slip
correct themselves. A grasp that fails (the nut does not rise with the gripper) or a nut that is
lost in transit sends the expert back to the approach.

Profiles `better`, `okay`, `worse` imitate robomimic's multi-human operators: slower and less
steady hands, hesitation pauses, jitter, occasional missed grasps (aimed off the handle) that are
retried, detours on the way to the peg, and sloppier alignment before lowering.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
import robosuite.utils.transform_utils as T

from envs.robosuite_env import RobosuiteTaskEnv

# Controller scale of the default Panda OSC_POSE: action 1.0 = 5 cm / 0.5 rad per step.
POS_SCALE = 0.05
ROT_SCALE = 0.5

HOVER_HEIGHT = 0.06          # above the handle before descending (m)
GRASP_Z_OFFSET = 0.004       # grip site this far above the handle centre when closing
CARRY_Z = 1.00               # nut centre height while carrying (peg top is at 0.95)
PLACE_Z = 0.83               # commanded nut centre height when lowering (table top 0.82)
RELEASE_Z = 0.855            # open once the nut centre is below this (success needs < 0.87)
RETREAT_Z = 1.00
LOST_DISTANCE = 0.035        # handle-to-grip-site distance beyond which the nut is not held
CARRY_PATIENCE = 150         # steps in CARRY before giving up, dropping the nut and regrasping


class Phase(enum.Enum):
    APPROACH = "approach"
    DESCEND = "descend"
    CLOSE = "close"
    LIFT = "lift"
    CARRY = "carry"
    LOWER = "lower"
    RELEASE = "release"
    RETREAT = "retreat"
    REGRASP = "regrasp"      # open and rise after a failed grasp, then approach again


@dataclass(frozen=True)
class OperatorProfile:
    """How an operator moves; the default is the steady, fast proficient expert."""

    speed: float = 1.0                    # max |arm action| (fraction of the controller range)
    jitter: float = 0.0                   # std of gaussian noise on arm actions
    pause_prob: float = 0.0               # per-step chance of starting a hesitation pause
    pause_steps: tuple[int, int] = (0, 0)  # pause length range (inclusive)
    grasp_miss_prob: float = 0.0          # chance a grasp attempt is aimed off the handle
    detour_prob: float = 0.0              # chance of carrying via a random waypoint
    align_tol: float = 0.004              # xy alignment over the peg before lowering (m)
    close_steps: int = 12                 # steps holding the gripper closed before lifting


OPERATOR_PROFILES: dict[str, OperatorProfile] = {
    "expert": OperatorProfile(),
    "better": OperatorProfile(speed=0.8, jitter=0.05, pause_prob=0.01, pause_steps=(2, 6),
                              grasp_miss_prob=0.05, detour_prob=0.1, close_steps=14),
    "okay": OperatorProfile(speed=0.6, jitter=0.12, pause_prob=0.02, pause_steps=(3, 10),
                            grasp_miss_prob=0.15, detour_prob=0.3, align_tol=0.006,
                            close_steps=16),
    "worse": OperatorProfile(speed=0.55, jitter=0.2, pause_prob=0.025, pause_steps=(4, 12),
                             grasp_miss_prob=0.2, detour_prob=0.5, align_tol=0.008,
                             close_steps=18),
}


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _yaw(rot: np.ndarray) -> float:
    """Heading of a frame's x axis in the world xy plane."""
    return float(np.arctan2(rot[1, 0], rot[0, 0]))


def _wrap(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


def _rotvec(rot: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix."""
    return T.quat2axisangle(T.mat2quat(rot))


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v


@dataclass
class _Scene:
    """Privileged poses read from the simulator for one control step."""

    eef_pos: np.ndarray
    eef_rot: np.ndarray
    nut_pos: np.ndarray
    nut_rot: np.ndarray
    handle_pos: np.ndarray
    peg_pos: np.ndarray

    def eef_target_for_nut(self, nut_pos: np.ndarray, nut_rot: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
        """Gripper pose that puts the nut at (nut_pos, nut_rot), keeping the current grasp."""
        rel_rot = self.nut_rot.T @ self.eef_rot
        rel_pos = self.nut_rot.T @ (self.eef_pos - self.nut_pos)
        return nut_pos + nut_rot @ rel_pos, nut_rot @ rel_rot


class SquareExpert:
    """Scripted Square expert; `profile` in OPERATOR_PROFILES (None = proficient)."""

    def __init__(self, env: RobosuiteTaskEnv, rng: np.random.Generator,
                 profile: str | None = None):
        name = profile or "expert"
        if name not in OPERATOR_PROFILES:
            raise ValueError(f"unknown Square operator profile {profile!r}; "
                             f"choose from {sorted(OPERATOR_PROFILES)}")
        self.env = env
        self.rng = rng
        self.profile = OPERATOR_PROFILES[name]
        raw = env.raw
        model = raw.sim.model
        self._eef_site = raw.robots[0].eef_site_id["right"]
        self._nut_body = raw.obj_body_id["SquareNut"]
        self._handle_site = model.site_name2id("SquareNut_handle_site")
        self._peg_body = raw.peg1_body_id
        self.reset(0)

    # -- public -----------------------------------------------------------------------------

    def reset(self, seed: int) -> None:
        self.phase = Phase.APPROACH
        self.grasp_attempts = 0
        self._phase_steps = 0
        self._pause_left = 0
        self._grasp_offset = np.zeros(3)
        self._detour: np.ndarray | None = None
        self._lift_start: tuple[float, float] = (0.0, 0.0)  # (eef z, nut z) when lifting began
        self._hold_pos: np.ndarray | None = None
        self._place_yaw = np.pi
        self._start_attempt()

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        scene = self._read()
        self._update_phase(scene)
        pos, rot, grip = self._target(scene)
        arm = np.concatenate([
            _clip_norm((pos - scene.eef_pos) / POS_SCALE, self.profile.speed),
            _clip_norm(_rotvec(rot @ scene.eef_rot.T) / ROT_SCALE, self.profile.speed),
        ])
        return self._humanise(arm, grip)

    # -- sensing ----------------------------------------------------------------------------

    def _read(self) -> _Scene:
        data = self.env.raw.sim.data
        return _Scene(
            eef_pos=data.site_xpos[self._eef_site].copy(),
            eef_rot=data.site_xmat[self._eef_site].reshape(3, 3).copy(),
            nut_pos=data.body_xpos[self._nut_body].copy(),
            nut_rot=data.body_xmat[self._nut_body].reshape(3, 3).copy(),
            handle_pos=data.site_xpos[self._handle_site].copy(),
            peg_pos=data.body_xpos[self._peg_body].copy(),
        )

    # -- targets ----------------------------------------------------------------------------

    def _grasp_rot(self, scene: _Scene) -> np.ndarray:
        """Gripper pointing down, fingers (grip-site x axis) across the handle (nut y axis)."""
        across = scene.nut_rot[:, 1].copy()
        across[2] = 0.0
        across /= np.linalg.norm(across)
        if across @ scene.eef_rot[:, 0] < 0:   # the flipped grasp is the same grasp
            across = -across
        z = np.array([0.0, 0.0, -1.0])
        return np.column_stack([across, np.cross(z, across), z])

    @staticmethod
    def _choose_place_yaw(scene: _Scene) -> float:
        """Nut yaw for placing: a multiple of pi/2 (the peg's sides), the nearest one to the
        current yaw except 0, which would put the handle (nut +x) beyond the arm's reach."""
        yaw = _yaw(scene.nut_rot)
        candidates = (np.pi / 2, np.pi, -np.pi / 2)
        return min(candidates, key=lambda c: abs(_wrap(c - yaw)))

    def _target(self, scene: _Scene) -> tuple[np.ndarray, np.ndarray, float]:
        p = self.phase
        if p in (Phase.APPROACH, Phase.DESCEND):
            lift = HOVER_HEIGHT if p is Phase.APPROACH else GRASP_Z_OFFSET
            goal = scene.handle_pos + self._grasp_offset + np.array([0.0, 0.0, lift])
            return goal, self._grasp_rot(scene), -1.0
        if p is Phase.CLOSE:
            assert self._hold_pos is not None
            return self._hold_pos, self._grasp_rot(scene), 1.0
        if p is Phase.LIFT:
            nut_goal = np.array([*scene.nut_pos[:2], CARRY_Z + 0.02])
            return nut_goal - scene.nut_pos + scene.eef_pos, scene.eef_rot, 1.0
        if p in (Phase.CARRY, Phase.LOWER):
            if p is Phase.CARRY:
                xy = self._detour if self._detour is not None else scene.peg_pos[:2]
                z = CARRY_Z
            else:
                # lower only while centred over the peg, otherwise hold height and re-centre
                xy = scene.peg_pos[:2]
                centred = np.linalg.norm(xy - scene.nut_pos[:2]) < 2 * self.profile.align_tol
                z = PLACE_Z if centred else scene.nut_pos[2]
            pos, rot = scene.eef_target_for_nut(np.array([*xy, z]), _rot_z(self._place_yaw))
            return pos, rot, 1.0
        if p is Phase.RELEASE:
            assert self._hold_pos is not None
            return self._hold_pos, scene.eef_rot, -1.0
        # RETREAT / REGRASP: rise straight up with the gripper open
        return np.array([*scene.eef_pos[:2], RETREAT_Z]), scene.eef_rot, -1.0

    # -- phase logic ------------------------------------------------------------------------

    def _go(self, phase: Phase, scene: _Scene | None = None) -> None:
        self.phase = phase
        self._phase_steps = 0
        if phase in (Phase.CLOSE, Phase.RELEASE) and scene is not None:
            self._hold_pos = scene.eef_pos.copy()
        if phase is Phase.LIFT and scene is not None:
            self._lift_start = (float(scene.eef_pos[2]), float(scene.nut_pos[2]))

    def _start_attempt(self) -> None:
        """Plan a new grasp attempt; a sloppy operator sometimes aims beside the handle."""
        self.grasp_attempts += 1
        self._grasp_offset = np.zeros(3)
        if self.rng.random() < self.profile.grasp_miss_prob:
            angle = self.rng.uniform(0, 2 * np.pi)
            self._grasp_offset = 0.035 * np.array([np.cos(angle), np.sin(angle), 0.0])
        self._detour = None
        if self.rng.random() < self.profile.detour_prob:
            self._detour = np.array([self.rng.uniform(-0.15, 0.2), self.rng.uniform(-0.2, 0.25)])

    def _holding(self, scene: _Scene) -> bool:
        return float(np.linalg.norm(scene.handle_pos - scene.eef_pos)) < LOST_DISTANCE

    def _update_phase(self, scene: _Scene) -> None:
        self._phase_steps += 1
        n = self._phase_steps
        p = self.phase
        if p is Phase.APPROACH:
            goal = scene.handle_pos + self._grasp_offset + np.array([0, 0, HOVER_HEIGHT])
            rot_err = np.linalg.norm(_rotvec(self._grasp_rot(scene) @ scene.eef_rot.T))
            if (np.linalg.norm(goal - scene.eef_pos) < 0.01 and rot_err < 0.06) or n > 80:
                self._go(Phase.DESCEND)
        elif p is Phase.DESCEND:
            goal = scene.handle_pos + self._grasp_offset + np.array([0, 0, GRASP_Z_OFFSET])
            err = goal - scene.eef_pos
            if (np.linalg.norm(err[:2]) < 0.006 and abs(err[2]) < 0.006) or n > 40:
                self._go(Phase.CLOSE, scene)
        elif p is Phase.CLOSE:
            if n >= self.profile.close_steps:
                self._go(Phase.LIFT, scene)
        elif p is Phase.LIFT:
            eef_rise = scene.eef_pos[2] - self._lift_start[0]
            nut_rise = scene.nut_pos[2] - self._lift_start[1]
            if eef_rise > 0.04 and nut_rise < 0.5 * eef_rise:
                self._go(Phase.REGRASP)
            elif scene.nut_pos[2] > CARRY_Z - 0.01:
                self._place_yaw = self._choose_place_yaw(scene)
                self._go(Phase.CARRY)
        elif p is Phase.CARRY:
            if not self._holding(scene):
                self._go(Phase.REGRASP)
                return
            if n > CARRY_PATIENCE:      # cannot line up (e.g. arm stretched out): start over
                self._go(Phase.REGRASP)
                return
            if self._detour is not None:
                if np.linalg.norm(self._detour - scene.nut_pos[:2]) < 0.03:
                    self._detour = None
                return
            xy_err = np.linalg.norm(scene.peg_pos[:2] - scene.nut_pos[:2])
            yaw_err = abs(_wrap(self._place_yaw - _yaw(scene.nut_rot)))
            if (xy_err < self.profile.align_tol and yaw_err < 0.05
                    and abs(scene.nut_pos[2] - CARRY_Z) < 0.02):
                self._go(Phase.LOWER)
        elif p is Phase.LOWER:
            if not self._holding(scene):
                self._go(Phase.REGRASP)
            elif scene.nut_pos[2] < RELEASE_Z:
                self._go(Phase.RELEASE, scene)
            elif n > 60:       # jammed on the peg top: lift and realign
                self._go(Phase.CARRY)
        elif p is Phase.RELEASE:
            if n >= 6:
                self._go(Phase.RETREAT)
        elif p is Phase.REGRASP:
            if scene.eef_pos[2] > scene.handle_pos[2] + HOVER_HEIGHT or n > 30:
                self._start_attempt()
                self._go(Phase.APPROACH)

    # -- operator style ---------------------------------------------------------------------

    def _humanise(self, arm: np.ndarray, grip: float) -> np.ndarray:
        prof = self.profile
        if self._pause_left > 0:
            self._pause_left -= 1
            arm = np.zeros_like(arm)
        elif prof.pause_prob and self.rng.random() < prof.pause_prob:
            lo, hi = prof.pause_steps
            self._pause_left = int(self.rng.integers(lo, hi + 1))
        if prof.jitter:   # steadier hands for the fine parts: grasping and inserting
            fine = self.phase in (Phase.DESCEND, Phase.LOWER)
            arm = arm + self.rng.normal(0.0, prof.jitter * (0.5 if fine else 1.0), size=arm.shape)
        return np.clip(np.concatenate([arm, [grip]]), -1.0, 1.0)
