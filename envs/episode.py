"""The one episode loop behind every success-rate number: the in-process evaluator
(`envs.evaluate`) and the network rollout client (`client.rollout`) both run it, with
different observation-to-actions callables, so their numbers are made the same way.

Each control step the loop keeps the last T_o flat observations (the first one repeated at the
start, as Diffusion Policy's runner does), asks the policy for a chunk, executes its first T_a
actions, and ends on success or after the task's max_steps.

An env built with cameras (`make_env(cameras=...)`, for image policies) also keeps the last T_o
frames of each camera and calls `act(window, images={camera key: (T_o, C, H, W) uint8})`; with
a `video` (envs.video.EpisodeVideo) the loop adds the scene after the reset and after every
step, with the step's record for the overlay.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from .base import TaskEnv


@dataclass
class Chunk:
    actions: np.ndarray                       # (n, action_dim), n >= 1, executed in order
    info: dict[str, Any] = field(default_factory=dict)   # nfe, server timing, retrieval, ...
    # real time (envs.realtime): every action of the chunk from the window's last step on
    ahead: np.ndarray | None = None


ActFn = Callable[[np.ndarray], Chunk]
"""(observation window (T_o, obs_dim) float32) -> the next actions to execute; on an env with
cameras also `images=` {the task's camera key: (T_o, C, H, W) uint8}. An act-function
may also define `begin_episode(seed)`, called before each episode (e.g. to derive per-call
sampling seeds from the episode seed, so results do not depend on which worker ran it), and
`end_episode(seed, success, observations, actions)`, called after it with the episode's flat
observations (n, obs_dim) and the actions executed from each (n, action_dim) (e.g. to add a
successful episode to the server's knowledge base)."""


@dataclass
class EpisodeRecord:
    seed: int
    success: bool
    length: int                               # control steps executed
    score: dict[str, float]                   # the env's score (Push-T adds coverage)
    calls: int
    call_ms: list[float]                      # wall time of each policy call, as seen here
    call_info: list[dict[str, Any]]           # what each call reported (nfe, timing_ms, ...)
    wall_s: float
    error: str | None = None                  # set when the episode could not be finished
    # real time (envs.realtime): mode, stalls, idle_steps, delay_steps (per call), jerks,
    # time_to_success_s
    realtime: dict[str, Any] | None = None

    def to_json(self) -> dict[str, Any]:
        """As recorded: times rounded to 0.01 ms (call_ms, every `*_ms` of call_info) and
        1 ms (wall_s), other floats to 6 significant digits; far below the timing noise, and
        a record a third of the size of full float reprs."""
        return _rounded(asdict(self))


def _rounded(v: Any, ms: bool = False, key: str = "") -> Any:
    if isinstance(v, float):
        return round(v, 3) if key == "wall_s" else round(v, 2) if ms else float(f"{v:.6g}")
    if isinstance(v, dict):
        return {k: _rounded(x, ms or k.endswith("_ms"), k) for k, x in v.items()}
    if isinstance(v, list):
        return [_rounded(x, ms, key) for x in v]
    return v


def run_episode(env: TaskEnv, seed: int, act: ActFn, n_obs_steps: int, n_action_steps: int,
                max_steps: int | None = None, video: Any = None) -> EpisodeRecord:
    """Run one episode from `seed`. Exceptions raised by `act` propagate to the caller, which
    decides whether to retry or to record an error. `video` (an envs.video.EpisodeVideo, or
    anything with `add(frame, fields)`) gets `env.render_video()` after the reset and after
    each step."""
    spec = env.spec
    max_steps = max_steps or spec.max_steps
    t0 = time.perf_counter()
    if hasattr(act, "begin_episode"):
        act.begin_episode(seed)
    obs = env.reset(seed)
    first = spec.flatten_obs(obs)
    history: deque[np.ndarray] = deque([first] * n_obs_steps, maxlen=n_obs_steps)
    cameras = tuple(getattr(env, "cameras", ()))
    frames = {k: deque([obs[k]] * n_obs_steps, maxlen=n_obs_steps) for k in cameras}
    if video is not None:
        video.add(env.render_video(), {"step": 0})
    steps, success, call_ms, call_info = 0, False, [], []
    keep = hasattr(act, "end_episode")
    seen: list[np.ndarray] = []
    done: list[np.ndarray] = []
    while steps < max_steps and not success:
        window = np.stack(history).astype(np.float32)
        t = time.perf_counter()
        if cameras:
            chunk = act(window, images={k: np.stack(f).transpose(0, 3, 1, 2)
                                        for k, f in frames.items()})
        else:
            chunk = act(window)
        call_ms.append((time.perf_counter() - t) * 1e3)
        call_info.append(chunk.info)
        actions = np.asarray(chunk.actions, dtype=np.float64)
        if actions.ndim != 2 or actions.shape[1] != spec.action_dim or len(actions) == 0:
            raise ValueError(f"policy returned actions of shape {actions.shape}, expected "
                             f"(n, {spec.action_dim})")
        for a in actions[:n_action_steps]:
            if keep:
                seen.append(history[-1])
                done.append(a)
            result = env.step(a)
            steps += 1
            history.append(spec.flatten_obs(result.obs))
            for k in cameras:
                frames[k].append(result.obs[k])
            if video is not None:       # the step's record: its number, its call's info
                video.add(env.render_video(), {"step": steps, **chunk.info,
                                               "call_ms": call_ms[-1]})
            if result.success:
                success = True
            if success or steps >= max_steps:
                break
    if keep and done:
        act.end_episode(seed, success, np.stack(seen).astype(np.float32),
                        np.stack(done).astype(np.float32))
    return EpisodeRecord(seed=seed, success=success, length=steps, score=env.score(),
                         calls=len(call_ms), call_ms=call_ms, call_info=call_info,
                         wall_s=time.perf_counter() - t0)


def call_seed(episode_seed: int, call: int) -> int:
    """The sampling seed of a policy call: unique per (episode, call), reproducible."""
    return episode_seed * 10_000 + call


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a success rate."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # The bounds are exactly 0 at 0 successes and exactly 1 at n (rounding would otherwise put
    # the upper bound a hair below p = 1, which plots as a negative error bar).
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return (lo, hi)


def _percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p95": None, "p99": None, "mean": None}
    v = np.asarray(values, dtype=np.float64)
    return {"p50": float(np.percentile(v, 50)), "p95": float(np.percentile(v, 95)),
            "p99": float(np.percentile(v, 99)), "mean": float(v.mean())}


def summarize(records: list[EpisodeRecord]) -> dict[str, Any]:
    """Success rate with its Wilson interval, lengths, latencies; errored episodes are counted
    apart and never as successes."""
    done = [r for r in records if r.error is None]
    errors = [r for r in records if r.error is not None]
    k = sum(r.success for r in done)
    lo, hi = wilson_interval(k, len(done))
    calls = [ms for r in done for ms in r.call_ms]
    infos = [i for r in done for i in r.call_info]
    server_total = [i["timing_ms"]["total"] for i in infos if "timing_ms" in i]
    server_queue = [i["timing_ms"]["queue"] for i in infos if "timing_ms" in i]
    overhead = [c - i["timing_ms"]["total"] for c, i in
                zip(calls, infos) if "timing_ms" in i]
    nfe = [i["nfe"] for i in infos if "nfe" in i]
    total_actions = sum(r.length for r in done)
    policy_time_s = sum(calls) / 1e3
    out: dict[str, Any] = {
        "episodes": len(done), "errors": len(errors), "successes": k,
        "success_rate": k / len(done) if done else None, "ci95": [lo, hi],
        "length": {"mean": float(np.mean([r.length for r in done])) if done else None,
                   "min": min((r.length for r in done), default=None),
                   "max": max((r.length for r in done), default=None)},
        "calls": len(calls),
        "call_latency_ms": _percentiles(calls),
        "server_compute_ms": _percentiles(server_total),
        "server_queue_ms": _percentiles(server_queue),
        "overhead_ms": _percentiles(overhead),
        "nfe_per_call": float(np.mean(nfe)) if nfe else None,
        "actions_per_s": total_actions / policy_time_s if policy_time_s else None,
        "latency_per_action_ms": policy_time_s * 1e3 / total_actions if total_actions else None,
    }
    milestones = [k for k in (done[0].score if done else {})
                  if k not in ("success", "coverage", "reward")]
    if milestones:  # share of episodes that passed each sub-task milestone
        out["milestones"] = {k: float(np.mean([r.score.get(k, 0.0) for r in done]))
                             for k in milestones}
    if any(r.realtime for r in done):
        out["realtime"] = summarize_realtime([r.realtime for r in done if r.realtime])
    if done and "coverage" in done[0].score:
        out["mean_max_coverage"] = float(np.mean([r.score["coverage"] for r in done]))
        out["mean_score"] = float(np.mean([r.score.get("reward", r.score["coverage"])
                                           for r in done]))
    return out


def summarize_realtime(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The real-time numbers of a run's episodes (envs.realtime): means per episode, the
    delay per call, and the boundary jerk against the within-chunk jerk."""
    def mean(key: str) -> float | None:
        v = [r[key] for r in runs if r.get(key) is not None]
        return float(np.mean(v)) if v else None
    delays = [d for r in runs for d in r["delay_steps"]]
    boundary, within = mean("boundary_jerk"), mean("within_jerk")
    return {"mode": runs[0]["mode"], "stalls": mean("stalls"),
            "stall_episodes": sum(1 for r in runs if r["stalls"]),
            "idle_steps": mean("idle_steps"), "start_wait_steps": mean("start_wait_steps"),
            "delay_steps": _percentiles(delays), "boundary_jerk": boundary,
            "within_jerk": within,
            "jerk_ratio": boundary / within if boundary is not None and within else None,
            "time_to_success_s": mean("time_to_success_s")}
