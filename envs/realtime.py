"""Real-time rollouts on a simulated clock: the robot does not stop while a call is in flight.

A call sent at control step t is answered at step t + d, d = ceil(latency x control rate),
the latency being the call's measured wall time plus twice an injected one-way network delay
(`delay_ms`), or a fixed `delay_steps` (then a seed's episode is the same on any machine).
The simulator is paused while the call runs and then stepped through the d steps it spanned,
so what the robot does meanwhile is what a robot on a real clock would do:

- `sync`: it holds still (the task's hold action: zero motion for robosuite's OSC, the last
  target for Push-T) until the chunk arrives, then executes its first T_a actions; the held
  steps count against the episode's max_steps, as a time limit would.
- `async` (LeRobot's async robot client): a new chunk is asked for when the queue holds at most
  `threshold` actions (default: d + max(d, 1) for the delay estimate d, ragdp_client.realtime:
  the answer comes before the queue runs out, and no action runs more than T_a - 1 steps after
  the observation it was planned from); the robot keeps executing the queue meanwhile, and
  holds if it runs out (a stall). The answer's actions for the d steps already gone are
  dropped, its next T_a replace the queue or are merged with it (`aggregate`: latest, average,
  weighted).
- `prefix`: async, and each request carries the actions the robot will execute while it is in
  flight (the queue's head, `ActRequest.committed`), held fixed in the new chunk.

Recorded per episode (EpisodeRecord.realtime): stalls (queue empty after the first chunk),
idle_steps (every held step), start_wait_steps, delay_steps per call, boundary_jerk and
within_jerk (mean |a_{t+1} - a_t| across chunk switches and inside chunks), and
time_to_success_s (steps at the control rate).
"""

from __future__ import annotations

import argparse
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from ragdp_client.realtime import (
    ADAPTIVE_THRESHOLD,
    AGGREGATES,
    MODES,
    ActionQueue,
    DelayEstimate,
    delay_steps,
)
from ragdp_client.realtime import jerks as chunk_jerks

from .base import TaskEnv
from .episode import ActFn, EpisodeRecord


@dataclass(frozen=True)
class Realtime:
    """How a rollout runs on the simulated clock (see the module's docstring)."""
    mode: str = "prefix"
    delay_ms: float = 0.0             # one-way network delay, added twice to every call
    delay_steps: int | None = None    # a fixed d (steps) instead of the measured latency
    threshold: int | None = None      # ask when the queue holds at most this (None: adaptive)
    aggregate: str = "latest"

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"--realtime must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.aggregate not in AGGREGATES:
            raise ValueError(f"--aggregate must be one of {', '.join(AGGREGATES)}")
        if self.delay_steps is not None and self.delay_steps < 0:
            raise ValueError("--delay-steps must be >= 0")
        if self.delay_ms < 0:
            raise ValueError("--delay-ms must be >= 0")
        if self.threshold is not None and self.threshold < 0:
            raise ValueError("--threshold must be >= 0")

    def steps(self, call_s: float, hz: float) -> int:
        """The control steps a call of `call_s` seconds spans."""
        if self.delay_steps is not None:
            return self.delay_steps
        return delay_steps(call_s + 2 * self.delay_ms / 1e3, hz)

    def as_dict(self) -> dict[str, Any]:
        out = {"mode": self.mode, "delay_ms": self.delay_ms, "delay_steps": self.delay_steps,
               "threshold": self.threshold, "aggregate": self.aggregate}
        if self.threshold is None and self.mode != "sync":
            out["threshold_rule"] = ADAPTIVE_THRESHOLD      # the rule the run asked by
        return out


def run_realtime_episode(env: TaskEnv, seed: int, act: ActFn, n_obs_steps: int,
                         n_action_steps: int, rt: Realtime, max_steps: int | None = None,
                         video: Any = None) -> EpisodeRecord:
    """One episode from `seed` on the simulated clock. `act` is called as
    `act(window, images=..., committed=..., executed_steps=..., ahead=True)` and returns a
    Chunk whose `ahead` holds every action from the window's last step on (`max_committed`
    of the act-function caps the committed prefix)."""
    spec = env.spec
    hz = float(spec.control_freq)
    max_steps = max_steps or spec.max_steps
    max_committed = int(getattr(act, "max_committed", 0) or 0)
    t0 = time.perf_counter()
    if hasattr(act, "begin_episode"):
        act.begin_episode(seed)
    obs = env.reset(seed)
    history: deque[np.ndarray] = deque([spec.flatten_obs(obs)] * n_obs_steps,
                                       maxlen=n_obs_steps)
    cameras = tuple(getattr(env, "cameras", ()))
    frames = {k: deque([obs[k]] * n_obs_steps, maxlen=n_obs_steps) for k in cameras}
    if video is not None:
        video.add(env.render_video(), {"step": 0})
    queue = ActionQueue(rt.aggregate)
    estimate = DelayEstimate()
    call_ms: list[float] = []
    call_info: list[dict[str, Any]] = []
    delays: list[int] = []
    executed: list[tuple[np.ndarray | None, int | None]] = []
    step, success, chunks = 0, False, 0
    stalls = idle = start_wait = 0
    last_action: np.ndarray | None = None
    last_sent: int | None = None
    pending: tuple[int, np.ndarray, int] | None = None     # (arrival step, ahead, sent step)
    keep = hasattr(act, "end_episode")
    seen: list[np.ndarray] = []
    done: list[np.ndarray] = []

    def call(sent: int) -> tuple[int, np.ndarray, int]:
        nonlocal last_sent
        window = np.stack(history).astype(np.float32)
        kw: dict[str, Any] = {"ahead": True}
        if cameras:
            kw["images"] = {k: np.stack(f).transpose(0, 3, 1, 2) for k, f in frames.items()}
        if rt.mode == "prefix":
            kw["committed"] = queue.peek(sent, min(estimate.steps, max_committed))
        if rt.mode != "sync" and last_sent is not None:
            kw["executed_steps"] = sent - last_sent
        t = time.perf_counter()
        chunk = act(window, **kw)
        ms = (time.perf_counter() - t) * 1e3
        d = rt.steps(ms / 1e3, hz)
        call_ms.append(ms)
        call_info.append({**chunk.info, "delay_steps": d})
        delays.append(d)
        last_sent = sent
        ahead = chunk.ahead if chunk.ahead is not None else chunk.actions
        ahead = np.asarray(ahead, dtype=np.float64)
        if ahead.ndim != 2 or ahead.shape[1] != spec.action_dim or len(ahead) == 0:
            raise ValueError(f"policy returned actions of shape {ahead.shape}, expected "
                             f"(n, {spec.action_dim})")
        return sent + d, ahead, sent

    def advance(action: np.ndarray, chunk: int | None) -> None:
        nonlocal step, success, obs, last_action
        if keep:
            seen.append(history[-1])
            done.append(action)
        result = env.step(action)
        executed.append((action, chunk))
        if chunk is not None:
            last_action = action
        obs = result.obs
        step += 1
        history.append(spec.flatten_obs(obs))
        for k in cameras:
            frames[k].append(obs[k])
        if video is not None:
            info = call_info[-1] if call_info else {}
            video.add(env.render_video(), {"step": step, **info, "stalls": stalls,
                                           "call_ms": call_ms[-1] if call_ms else None})
        success = success or result.success

    while step < max_steps and not success:
        if rt.mode == "sync":
            if queue.ahead(step) == 0:
                arrival, ahead, _ = call(step)
                while step < arrival and step < max_steps and not success:   # it waits
                    idle += 1
                    advance(spec.hold_action(last_action, obs), None)
                if step >= max_steps or success:
                    break
                # then executes the chunk from its start, as planned before the wait
                queue.merge(ahead, step, chunks, step, n_action_steps)
                chunks += 1
        else:
            # an answer due now is merged first, so that the next call can go at once; a call
            # answered within its own step (d = 0) is merged right after it is sent
            for ask in (False, True):
                if ask and pending is None and \
                        queue.ahead(step) <= estimate.threshold(rt.threshold):
                    pending = call(step)
                if pending is not None and pending[0] <= step:
                    arrival, ahead, sent = pending
                    queue.merge(ahead, sent, chunks, step, n_action_steps)
                    estimate.add(arrival - sent)
                    chunks += 1
                    pending = None
        item = queue.pop(step)
        if item is not None:
            advance(item.action, item.chunk)
            continue
        idle += 1
        if chunks:
            stalls += 1
        else:
            start_wait += 1
        advance(spec.hold_action(last_action, obs), None)
    if keep and done:
        act.end_episode(seed, success, np.stack(seen).astype(np.float32),
                        np.stack(done).astype(np.float32))
    boundary, within = chunk_jerks(executed)
    realtime = {"mode": rt.mode, "stalls": stalls, "idle_steps": idle,
                "start_wait_steps": start_wait, "delay_steps": delays,
                "boundary_jerk": boundary, "within_jerk": within,
                "time_to_success_s": step / hz if success else None}
    return EpisodeRecord(seed=seed, success=success, length=step, score=env.score(),
                         calls=len(call_ms), call_ms=call_ms, call_info=call_info,
                         wall_s=time.perf_counter() - t0, realtime=realtime)


def realtime_tag(rt: Realtime) -> str:
    """`rt-prefix-d4`, `rt-async-ms50-k3-weighted`: a run's real-time settings in a file name."""
    parts = ["rt", rt.mode, f"d{rt.delay_steps}" if rt.delay_steps is not None else
             f"ms{rt.delay_ms:g}"]
    if rt.threshold is not None:
        parts.append(f"k{rt.threshold}")
    if rt.aggregate != "latest":
        parts.append(rt.aggregate)
    return "-".join(parts)


def add_realtime_arguments(ap: argparse.ArgumentParser) -> None:
    """--realtime [sync|async|prefix] and its settings, for every episode tool."""
    g = ap.add_argument_group("real time (envs/realtime.py: the robot does not stop while a "
                              "call is in flight)")
    g.add_argument("--realtime", nargs="?", const="prefix", choices=MODES, default=None,
                   help="run on a simulated clock: sync (hold while waiting), async (LeRobot's "
                        "action queue), prefix (async with the committed actions held fixed "
                        "by the server); a bare --realtime means prefix")
    g.add_argument("--delay-ms", type=float, default=0.0,
                   help="an injected one-way network delay, added twice to every call's "
                        "measured time (default %(default)g)")
    g.add_argument("--delay-steps", type=int, default=None, metavar="D",
                   help="every call answered D control steps after it was sent, whatever it "
                        "took: per-seed outcomes that do not depend on the machine")
    g.add_argument("--threshold", type=int, default=None, metavar="K",
                   help="async / prefix: ask for a chunk when the queue holds at most K "
                        "actions (default: d + max(d, 1), d the running delay estimate: the "
                        "answer comes before the queue runs out, and no action runs more "
                        "than T_a - 1 steps after its observation)")
    g.add_argument("--aggregate", choices=tuple(AGGREGATES), default="latest",
                   help="async: how a new chunk's actions combine with the queued ones for "
                        "the same steps (latest replaces; average 0.5 / 0.5; weighted 0.3 old "
                        "+ 0.7 new, LeRobot's weighted_average)")


def realtime_from_args(args: argparse.Namespace) -> Realtime | None:
    """The Realtime of parsed `add_realtime_arguments` flags (None without --realtime); a
    ValueError for flags given without it or out of range."""
    if args.realtime is None:
        given = [f for f, v in (("--delay-ms", args.delay_ms), ("--delay-steps",
                                                                  args.delay_steps),
                                ("--threshold", args.threshold)) if v not in (None, 0.0)]
        if given or args.aggregate != "latest":
            raise ValueError(f"{', '.join(given) or '--aggregate'} apply with --realtime only")
        return None
    return Realtime(args.realtime, args.delay_ms, args.delay_steps, args.threshold,
                    args.aggregate)
