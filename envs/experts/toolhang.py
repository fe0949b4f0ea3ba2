"""Privileged scripted expert for robosuite ToolHang (Panda, OSC_POSE delta, 20 Hz).

The expert is a small state machine of four stages, each a list of waypoints:

    frame_grasp   grasp the hook frame by its grip from above and lift it
    frame_insert  turn it upright (and square to the mount walls), insert the tip, release
    tool_grasp    grasp the tool by its grip from above and lift it high
    tool_hang     ring over the hook, tip the held tool ~45 deg (handle down and out) about the
                  ring kept ~9 mm in from the bar end, release (it then hangs); fallback when the
                  check is not yet met: press the handle down, then push it inward

Every waypoint target is recomputed every step from the live simulator state. Targets for a held
object are expressed as "this object point/orientation must go there" and mapped to a gripper
target through the *current* object-to-gripper transform, so grasp offsets and slip in the hand
correct themselves. Ramped targets (`_ramp`, the tilt) mark the waypoint context as "ramping"
until they reach their goal, so a waypoint never ends on a moving target that the gripper merely
tracks. The OSC controller takes deltas in the robot base frame, scaled by 0.05 m and
0.5 rad per unit action.

Run `python -m envs.experts.toolhang --seeds 1000:1040` to measure the success rate.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from envs.base import parse_seeds
from envs.episode import wilson_interval

POS_SCALE = 0.05  # m per unit action (controller output_max)
ROT_SCALE = 0.5  # rad per unit action
OPEN, CLOSED = -1.0, 1.0
UP = np.array([0.0, 0.0, 1.0])

Pose = tuple[np.ndarray, np.ndarray]  # (position (3,), rotation matrix (3, 3)) in the world frame


Ctx = dict[str, Any]  # per-waypoint scratch: "p", "r" (gripper pose at entry), "t" (steps in)


@dataclass
class Waypoint:
    """One servo target. `target(ctx)` returns the gripper pose to servo to this step. The
    waypoint ends once the gripper is within `tol` / `rot_tol` of it (after `min_steps`), or
    after `max_steps`."""

    name: str
    target: Callable[[Ctx], Pose]
    grip: float
    tol: float = 0.01
    rot_tol: float = 0.05
    min_steps: int = 0
    max_steps: int = 100
    vmax: float = 0.05  # m per step commanded (a full unit action)
    wmax: float = 0.5  # rad per step commanded
    integrate: bool = False  # integral action against load sag, for fine alignment


def _rotvec(r: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(r).as_rotvec()


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(_rotvec(a @ b.T)))


def _clip_norm(v: np.ndarray, vmax: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v if n <= vmax else v * (vmax / n)


def _ramp(ctx: Ctx, start: np.ndarray, goal: np.ndarray, rate: float) -> np.ndarray:
    """Point moving from `start` to `goal` at `rate` m per step, `ctx["t"] + 1` steps into the
    waypoint. While the point is still travelling, `ctx["ramping"]` is set: a waypoint cannot
    end on a ramped target that has not yet reached its goal (the gripper tracks the moving
    point closely, so the tolerance alone would end it on the first step)."""
    t = ctx["t"] + 1
    d = goal - start
    n = float(np.linalg.norm(d))
    if n <= rate * t:
        return goal
    ctx["ramping"] = True
    return start + d * (rate * t / n)


def _frame_from_xz(x: np.ndarray, z: np.ndarray) -> np.ndarray:
    x = x / np.linalg.norm(x)
    z = z - x * float(x @ z)
    z = z / np.linalg.norm(z)
    return np.column_stack([x, np.cross(z, x), z])


def _top_down(finger_dir: np.ndarray) -> np.ndarray:
    """Gripper rotation pointing straight down, fingers closing along `finger_dir` (gripper x)."""
    return _frame_from_xz(np.array([finger_dir[0], finger_dir[1], 0.0]), -UP)


class ToolHangExpert:
    """Scripted ToolHang expert. `env` is the TaskEnv (its `raw` is the robosuite env)."""

    STAGES = ("frame_grasp", "frame_insert", "tool_grasp", "tool_hang")

    # geometry / tuning (metres)
    TRAVEL_Z = 1.20  # gripper height for travel between stages
    FRAME_LIFT_Z = 1.15  # gripper height at which the frame is turned upright
    TIP_ABOVE_MOUNT = 0.015  # tip height above the mount top before the insertion
    INSERT_DEPTH = 0.11  # how far the tip is lowered below that before release
    RING_IN_FROM_END = 0.007  # ring centre in from the bar end when lowered (hook post: 0-7.5 mm)
    RING_ABOVE_HOOK = 0.015  # ring bottom clearance above the hook top before lowering
    PRESS_DEPTH = 0.06  # handle press after release, tips the tool so it hangs
    TILT = 0.8  # tip the held tool by this much (rad) before release
    TILT_RATE = 0.035  # rad per step
    TILT_IN = 0.009  # ring centre in from the bar end during the tilt
    TILT_Z = -0.003  # ring centre height relative to the bar axis at the end of the tilt
    PRESS_IN = 0.0  # inward drag while pressing (0: a straight-down press; a drag tips the stand)
    PUSH_IN = 0.010  # push the hanging ring inward along the bar
    PUSH_DOWN = 0.01  # keep pressing down while pushing
    BAR_HALF = 0.00375  # half thickness of the frame bar
    HOOK_HEIGHT = 0.012
    RING_HALF = 0.0035  # half height of the tool ring

    def __init__(self, env: Any, rng: np.random.Generator | None = None):
        self.env = env
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.done = True  # until reset()

    # ------------------------------------------------------------------ public API
    def reset(self, seed: int) -> None:
        """Call after `env.reset(seed)`: rebinds simulator ids and restarts the state machine."""
        self.seed = seed
        self._bind()
        self._memo: dict[str, Any] = {}  # per-episode choices (grasp signs, goal rotations)
        self._stage = 0
        self._plan = self._build(self._stage)
        self._wp = 0
        self._ctx: Ctx | None = None
        self._integral = np.zeros(3)
        self.last_error = (0.0, 0.0)
        self.steps = 0
        self.done = False

    @property
    def stage(self) -> str:
        return "done" if self.done else self.STAGES[self._stage]

    @property
    def waypoint(self) -> str:
        return "done" if self.done else self._plan[self._wp].name

    def act(self, obs: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """One action from the live simulator state (`obs` is not needed: state is privileged)."""
        self.steps += 1
        if self.done:
            return self._idle()
        wp = self._plan[self._wp]
        if self._ctx is None:
            p, r = self._eef()
            self._ctx = {"p": p, "r": r, "t": 0}
            self._integral[:] = 0.0
        self._ctx["ramping"] = False
        pos, rot = wp.target(self._ctx)
        action, perr, rerr = self._servo(pos, rot, wp)
        self.last_error = (perr, rerr)
        self._ctx["t"] += 1
        reached = (perr < wp.tol and rerr < wp.rot_tol and self._ctx["t"] >= wp.min_steps
                   and not self._ctx["ramping"])
        if reached or self._ctx["t"] >= wp.max_steps:
            self._advance()
        return action

    # ------------------------------------------------------------------ sim access
    def _bind(self) -> None:
        raw = self.env.raw
        self.sim = raw.sim
        m = self.sim.model
        ctrl = raw.robots[0].part_controllers["right"]
        self._eef_site = m.site_name2id(ctrl.ref_name)
        self._base_rot = np.array(ctrl.origin_ori).reshape(3, 3)
        self._site = {n: m.site_name2id(n) for n in (
            "frame_tip_site", "frame_hang_site", "frame_intersection_site",
            "tool_hole1_center", "tool_hole2_center", "stand_mount_site")}
        self._geom = {n: m.geom_name2id(n) for n in (
            "frame_grip_frame", "tool_grip_g0",
            "stand_wall0", "stand_wall1", "stand_wall2", "stand_wall3")}
        self._body = {n: m.body_name2id(n) for n in ("frame_root", "tool_root")}

    def _eef(self) -> Pose:
        d = self.sim.data
        return d.site_xpos[self._eef_site].copy(), d.site_xmat[self._eef_site].reshape(3, 3).copy()

    def _site_pos(self, name: str) -> np.ndarray:
        return self.sim.data.site_xpos[self._site[name]].copy()

    def _geom_pos(self, name: str) -> np.ndarray:
        return self.sim.data.geom_xpos[self._geom[name]].copy()

    def _body_rot(self, name: str) -> np.ndarray:
        return self.sim.data.body_xmat[self._body[name]].reshape(3, 3).copy()

    def _mount_center(self) -> np.ndarray:
        """Centre of the mount opening (between the four walls) at the stand's top."""
        c = np.mean([self._geom_pos(f"stand_wall{i}") for i in range(4)], axis=0)
        c[2] = self._site_pos("stand_mount_site")[2]
        return c

    def _bar(self) -> tuple[np.ndarray, np.ndarray]:
        """(bar end at the hook, unit direction from the rod out along the bar)."""
        end = self._site_pos("frame_hang_site")
        u = end - self._site_pos("frame_intersection_site")
        return end, u / np.linalg.norm(u)

    # ------------------------------------------------------------------ control
    def _servo(self, pos: np.ndarray, rot: np.ndarray, wp: Waypoint):
        p, r = self._eef()
        dp = pos - p
        dr = _rotvec(rot @ r.T)
        cmd = dp
        if wp.integrate:
            self._integral = np.clip(self._integral + 0.2 * dp, -0.01, 0.01)
            cmd = dp + self._integral
        a = np.zeros(7)
        a[:3] = self._base_rot.T @ _clip_norm(cmd, wp.vmax) / POS_SCALE
        a[3:6] = self._base_rot.T @ _clip_norm(dr, wp.wmax) / ROT_SCALE
        a[6] = wp.grip
        return np.clip(a, -1.0, 1.0), float(np.linalg.norm(dp)), float(np.linalg.norm(dr))

    def _idle(self) -> np.ndarray:
        a = np.zeros(7)
        a[6] = OPEN
        return a

    def _advance(self) -> None:
        self._wp += 1
        self._ctx = None
        if self._wp >= len(self._plan):
            self._stage += 1
            self._wp = 0
            if self._stage >= len(self.STAGES):
                self.done = True
                return
            self._plan = self._build(self._stage)

    def _build(self, stage: int) -> list[Waypoint]:
        return getattr(self, f"_stage_{self.STAGES[stage]}")()

    # ------------------------------------------------------------------ target helpers
    def _carry(self, point: np.ndarray, obj_rot: np.ndarray, goal_point: np.ndarray,
               goal_rot: np.ndarray | None = None) -> Pose:
        """Gripper pose bringing the held object's `point` to `goal_point` and the object to
        `goal_rot` (default: as it is), through the current object-in-hand transform."""
        p, r = self._eef()
        r_goal = r if goal_rot is None else goal_rot @ obj_rot.T @ r
        return goal_point + r_goal @ (r.T @ (p - point)), r_goal

    def _turn_in_place(self, obj: str, goal_rot: Callable[[], np.ndarray]) -> Callable[[Ctx], Pose]:
        """Hold the gripper where it is and turn the held object `obj` to `goal_rot()`."""
        def f(ctx: Ctx) -> Pose:
            r = self._eef()[1]
            return ctx["p"], goal_rot() @ self._body_rot(obj).T @ r
        return f

    def _grasp_rot(self, finger_dir: np.ndarray, obj: str, obj_final: np.ndarray,
                   preferred_final: np.ndarray) -> np.ndarray:
        """Top-down grasp with the fingers along +/-`finger_dir`: the sign whose gripper rotation,
        once the object is turned to `obj_final`, is nearest `preferred_final`."""
        obj_now = self._body_rot(obj)
        cands = [_top_down(s * finger_dir) for s in (1.0, -1.0)]
        return min(cands, key=lambda c: _angle(obj_final @ obj_now.T @ c, preferred_final))

    @staticmethod
    def _hold(ctx: Ctx) -> Pose:
        return ctx["p"], ctx["r"]

    def _pick(self, prefix: str, grasp_pose: Callable[[], Pose], lift_z: float,
              above: float = 0.08) -> list[Waypoint]:
        """Top-down pick: over the grasp point, descend, close, lift straight up to `lift_z`."""
        def over(ctx: Ctx) -> Pose:
            c, r = grasp_pose()
            return c + np.array([0.0, 0.0, above]), r

        def descend(ctx: Ctx) -> Pose:
            c, r = grasp_pose()
            return _ramp(ctx, ctx["p"], c, 0.012), r

        def lift(ctx: Ctx) -> Pose:
            p = ctx["p"]
            return np.array([p[0], p[1], lift_z]), ctx["r"]

        return [
            Waypoint(f"{prefix}_over", over, OPEN, tol=0.01, rot_tol=0.05, max_steps=80),
            Waypoint(f"{prefix}_descend", descend, OPEN, tol=0.004, rot_tol=0.03, max_steps=40),
            Waypoint(f"{prefix}_close", self._hold, CLOSED, tol=1.0, rot_tol=1.0,
                     min_steps=12, max_steps=12),
            Waypoint(f"{prefix}_lift", lift, CLOSED, tol=0.03, rot_tol=0.1, max_steps=50),
        ]

    # ------------------------------------------------------------------ stage 1: frame grasp
    FRAME_FINAL = _frame_from_xz(np.array([-1.0, 0.0, 0.0]), UP)
    """Frame upright (tip down) with its bar pointing along world +x (frame x is -x): the rod's
    square section is then square to the mount walls."""

    def _stage_frame_grasp(self) -> list[Waypoint]:
        def grasp_pose() -> Pose:
            if "frame_grasp" not in self._memo:
                # approach ends horizontal (-y) after the turn; prefer fingers along world x
                pref = _frame_from_xz(np.array([self.FRAME_FINGER_X, 0.0, 0.0]),
                                      np.array([0.0, -1.0, 0.0]))
                x = self._body_rot("frame_root")[:, 0]
                self._memo["frame_grasp"] = self._grasp_rot(x, "frame_root", self.FRAME_FINAL,
                                                            pref)
            return self._geom_pos("frame_grip_frame"), self._memo["frame_grasp"]

        return self._pick("frame", grasp_pose, self.FRAME_LIFT_Z)

    FRAME_FINGER_X = -1.0
    HOME_ROT = _top_down(np.array([0.0, 1.0, 0.0]))  # the arm's home wrist rotation, top-down

    # ------------------------------------------------------------------ stage 2: frame insert
    def _stage_frame_insert(self) -> list[Waypoint]:
        def tip_to(goal: Callable[[Ctx, np.ndarray], np.ndarray]) -> Callable[[Ctx], Pose]:
            def f(ctx: Ctx) -> Pose:
                tip = self._site_pos("frame_tip_site")
                ctx.setdefault("tip0", tip)
                return self._carry(tip, self._body_rot("frame_root"), goal(ctx, tip),
                                   self.FRAME_FINAL)
            return f

        def over(ctx, tip):
            return self._mount_center() + np.array([0.0, 0.0, 0.06])

        def align(ctx, tip):
            return self._mount_center() + np.array([0.0, 0.0, self.TIP_ABOVE_MOUNT])

        def lower(ctx, tip):
            goal = self._mount_center() + np.array([0, 0, self.TIP_ABOVE_MOUNT - self.INSERT_DEPTH])
            z = _ramp(ctx, ctx["tip0"][2:], goal[2:], 0.004)
            return np.array([goal[0], goal[1], z[0]])

        def back_off(ctx: Ctx) -> Pose:
            return ctx["p"] - 0.06 * ctx["r"][:, 2], ctx["r"]

        def retreat(ctx: Ctx) -> Pose:
            p = ctx["p"]
            return np.array([p[0], p[1], self.TRAVEL_Z]), ctx["r"]

        def home(ctx: Ctx) -> Pose:  # unwind the wrist before the tool stage
            return ctx["p"], self.HOME_ROT

        return [
            Waypoint("frame_upright", self._turn_in_place("frame_root", lambda: self.FRAME_FINAL),
                     CLOSED, tol=0.02, rot_tol=0.03, max_steps=60),
            Waypoint("frame_over", tip_to(over), CLOSED, tol=0.006, rot_tol=0.03, max_steps=80),
            Waypoint("frame_align", tip_to(align), CLOSED, tol=0.0015, rot_tol=0.02,
                     max_steps=60, integrate=True),
            Waypoint("frame_lower", tip_to(lower), CLOSED, tol=0.004, rot_tol=0.05,
                     max_steps=60, integrate=True),
            Waypoint("frame_release", self._hold, OPEN, tol=1.0, rot_tol=1.0,
                     min_steps=8, max_steps=8),
            Waypoint("frame_back_off", back_off, OPEN, tol=0.01, rot_tol=0.1, max_steps=30,
                     vmax=0.02),
            Waypoint("frame_retreat", retreat, OPEN, tol=0.03, rot_tol=0.2, max_steps=40),
            Waypoint("frame_home", home, OPEN, tol=0.03, rot_tol=0.1, max_steps=40),
        ]

    # ------------------------------------------------------------------ stage 3: tool grasp
    def _tool_final(self) -> np.ndarray:
        """Tool flat with its handle pointing out along the bar (ring end towards the rod)."""
        _, u = self._bar()
        return _frame_from_xz(np.array([u[0], u[1], 0.0]), UP)

    def _stage_tool_grasp(self) -> list[Waypoint]:
        def grasp_pose() -> Pose:
            if "tool_grasp" not in self._memo:
                y = self._body_rot("tool_root")[:, 1]  # fingers across the handle
                self._memo["tool_grasp"] = self._grasp_rot(y, "tool_root", self._tool_final(),
                                                           self.HOME_ROT)
            return self._geom_pos("tool_grip_g0"), self._memo["tool_grasp"]

        def travel(ctx: Ctx) -> Pose:
            c, r = grasp_pose()
            return np.array([c[0], c[1], self.TRAVEL_Z]), r

        return [Waypoint("tool_travel", travel, OPEN, tol=0.03, rot_tol=0.1, max_steps=60),
                *self._pick("tool", grasp_pose, self.TRAVEL_Z)]

    # ------------------------------------------------------------------ stage 4: tool hang
    def _stage_tool_hang(self) -> list[Waypoint]:
        def ring_xy() -> np.ndarray:
            end, u = self._bar()
            return end - self.RING_IN_FROM_END * u

        def bar_top() -> float:
            return float(self._site_pos("frame_hang_site")[2]) + self.BAR_HALF

        def ring_to(goal: Callable[[Ctx], np.ndarray]) -> Callable[[Ctx], Pose]:
            def f(ctx: Ctx) -> Pose:
                ring = self._site_pos("tool_hole1_center")
                ctx.setdefault("ring0", ring)
                return self._carry(ring, self._body_rot("tool_root"), goal(ctx),
                                   self._tool_final())
            return f

        def over(ctx):
            g = ring_xy()
            g[2] = bar_top() + self.HOOK_HEIGHT + 0.05
            return g

        def align(ctx):
            g = ring_xy()
            g[2] = bar_top() + self.HOOK_HEIGHT + self.RING_HALF + self.RING_ABOVE_HOOK
            return g

        def lower(ctx):
            g = ring_xy()
            z = bar_top() + self.RING_HALF + 0.001
            g[2] = _ramp(ctx, ctx["ring0"][2:], np.array([z]), 0.003)[0]
            return g

        def tilt(ctx: Ctx) -> Pose:
            """Tip the held tool, handle down and out, about the ring kept on the bar."""
            frac = min(1.0, (ctx["t"] + 1) * self.TILT_RATE / self.TILT)
            if frac < 1.0:
                ctx["ramping"] = True
            th = frac * self.TILT
            c, s_ = math.cos(th), math.sin(th)
            r_goal = self._tool_final() @ np.array([[c, 0.0, s_], [0.0, 1.0, 0.0], [-s_, 0.0, c]])
            end, u = self._bar()
            g = end - self.TILT_IN * u
            z0 = bar_top() + self.RING_HALF + 0.001
            g[2] = z0 + frac * (float(end[2]) + self.TILT_Z - z0)
            ring = self._site_pos("tool_hole1_center")
            return self._carry(ring, self._body_rot("tool_root"), g, r_goal)

        def up(ctx: Ctx) -> Pose:
            return ctx["p"] + np.array([0.0, 0.0, 0.05]), ctx["r"]

        def over_handle(ctx: Ctx) -> Pose:
            return self._site_pos("tool_hole2_center") + np.array([0.0, 0.0, 0.03]), ctx["r"]

        def inward() -> np.ndarray:
            _, u = self._bar()
            return -np.array([u[0], u[1], 0.0]) / np.linalg.norm(u[:2])

        def press(ctx: Ctx) -> Pose:
            goal = ctx["p"] - np.array([0.0, 0.0, self.PRESS_DEPTH]) + self.PRESS_IN * inward()
            return _ramp(ctx, ctx["p"], goal, 0.006), ctx["r"]

        def push(ctx: Ctx) -> Pose:
            goal = ctx["p"] + self.PUSH_IN * inward() - np.array([0.0, 0.0, self.PUSH_DOWN])
            return _ramp(ctx, ctx["p"], goal, 0.001), ctx["r"]

        return [
            Waypoint("tool_orient", self._turn_in_place("tool_root", self._tool_final), CLOSED,
                     tol=0.02, rot_tol=0.03, max_steps=60),
            Waypoint("tool_over", ring_to(over), CLOSED, tol=0.006, rot_tol=0.03, max_steps=80),
            Waypoint("tool_align", ring_to(align), CLOSED, tol=0.0015, rot_tol=0.02,
                     max_steps=50, integrate=True),
            Waypoint("tool_lower", ring_to(lower), CLOSED, tol=0.003, rot_tol=0.05,
                     max_steps=40, integrate=True),
            *([Waypoint("tool_tilt", tilt, CLOSED, tol=0.006, rot_tol=0.08, max_steps=50)]
              if self.TILT > 0 else []),
            Waypoint("tool_release", self._hold, OPEN, tol=1.0, rot_tol=1.0,
                     min_steps=8, max_steps=8),
            Waypoint("tool_up", up, OPEN, tol=0.01, rot_tol=0.2, max_steps=30),
            Waypoint("tool_over_handle", over_handle, CLOSED, tol=0.01, rot_tol=0.2,
                     max_steps=40),
            Waypoint("tool_press", press, CLOSED, tol=0.005, rot_tol=0.2, max_steps=30),
            Waypoint("tool_push", push, CLOSED, tol=0.003, rot_tol=0.2, max_steps=30),
            Waypoint("tool_clear", up, CLOSED, tol=0.02, rot_tol=0.2, max_steps=30),
        ]


# ---------------------------------------------------------------------- measurement entry point
def run_episode(env: Any, expert: ToolHangExpert, seed: int, max_steps: int,
                verbose: bool = False) -> dict[str, Any]:
    obs = env.reset(seed)
    expert.reset(seed)
    success, t = False, 0
    last = None
    for t in range(1, max_steps + 1):
        action = expert.act(obs)
        res = env.step(action)
        obs, success = res.obs, res.success
        if verbose and (expert.stage, expert.waypoint) != last:
            last = (expert.stage, expert.waypoint)
            print(f"  t={t:3d} {last[0]}/{last[1]}")
        if success:
            break
    raw = env.raw
    return {"seed": seed, "success": bool(success), "length": t, "stage": expert.stage,
            "waypoint": expert.waypoint, "frame_assembled": bool(raw._check_frame_assembled()),
            "tool_on_frame": bool(raw._check_tool_on_frame())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1000:1040", help="e.g. 1000:1040 or 1,2,5")
    ap.add_argument("--max-steps", type=int, default=700)
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args(argv)
    from envs.tasks import make_env

    env = make_env("toolhang_ph")
    seeds = parse_seeds(args.seeds)
    results = []
    by_stage: dict[str, int] = {}
    t0 = time.time()
    for seed in seeds:
        expert = ToolHangExpert(env, np.random.default_rng(seed))
        r = run_episode(env, expert, seed, args.max_steps, args.verbose)
        results.append(r)
        if not r["success"]:
            # a failure is charged to the first task stage whose outcome is missing
            where = r["stage"] if r["stage"] != "done" else (
                "frame_insert" if not r["frame_assembled"] else "tool_hang")
            by_stage[where] = by_stage.get(where, 0) + 1
        print(f"seed {seed:6d} success={int(r['success'])} len={r['length']:3d} "
              f"stage={r['stage']}/{r['waypoint']} frame_assembled={int(r['frame_assembled'])} "
              f"tool_on_frame={int(r['tool_on_frame'])}", flush=True)
    k = sum(r["success"] for r in results)
    n = len(results)
    lo, hi = wilson_interval(k, n)
    lens = [r["length"] for r in results if r["success"]]
    print(f"success {k}/{n} = {k / max(n, 1):.3f}  95% Wilson [{lo:.3f}, {hi:.3f}]  "
          f"mean success length {np.mean(lens) if lens else float('nan'):.1f}  "
          f"wall {time.time() - t0:.0f}s")
    print("failures by stage:", by_stage or "none")
    env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
