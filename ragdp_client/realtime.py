"""Running a chunked policy in real time: the robot keeps moving while the next chunk is
computed, and never executes an action for a moment already past.

    from ragdp_client import RemotePolicy
    from ragdp_client.realtime import RealtimeClient
    policy = RemotePolicy("http://127.0.0.1:8000", task="square_ph")
    robot = RealtimeClient(policy, hz=20)                      # the committed-prefix mode
    stats = robot.run(observe=read_state, act=send_command, hold=hold_still)

- `ActionQueue`: the actions planned for the coming control steps, each tagged with the chunk
  that planned it and the step it is for. A new chunk (planned from the observation of step
  s) arrives d steps later: its actions for steps s .. s + d - 1 are gone and dropped, the next
  `keep` replace the queue or are merged with it (`aggregate`: latest, average, weighted; as
  LeRobot's async robot client's latest_only, average, weighted_average). An action is only
  ever executed at the step it was planned for, never past the end of its chunk.
- `DelayEstimate`: how many control steps d a call takes (its latency times the rate), the
  most of the last few: a new chunk is asked for when the queue holds at most d + max(d, 1)
  actions (`threshold`), so that a call shorter than the chunk never leaves it empty and no
  action runs later after its observation than it would if the robot waited.
- `RealtimeClient`: the robot's side. A background thread keeps the queue filled from the
  server over one kept connection; `run(observe, act, hold)` is the control loop at `hz`.
  With `mode="prefix"` (the default) each request carries the actions the robot will execute
  while it is in flight (`ActRequest.committed`): the server samples the new chunk with them
  held fixed, so it continues from them instead of from a moment already past. When the
  server fails or restarts the queue runs out and the robot holds (`hold()`), then resumes
  when the server answers. `cancel()` from any thread ends `run`.

envs/realtime.py runs the same queue on a simulated clock, for success-against-delay numbers
that do not depend on this machine's speed.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

AGGREGATES: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "latest": lambda old, new: new,
    "average": lambda old, new: 0.5 * old + 0.5 * new,
    "weighted": lambda old, new: 0.3 * old + 0.7 * new,
}
"""How a new chunk's action for a step combines with the queued one for the same step."""
MODES = ("sync", "async", "prefix")
ADAPTIVE_THRESHOLD = "d + max(d, 1)"
"""The adaptive threshold's rule (`DelayEstimate.threshold`), as run summaries record it: a
summary made under the former rule (d + 1, which differs from d = 2 on) does not resume."""


@dataclass
class Queued:
    step: int                    # the control step it is for
    action: np.ndarray           # (A,)
    chunk: int                   # which chunk planned it (0, 1, ... in arrival order)


class ActionQueue:
    """Actions for the coming control steps, in step order (no gaps)."""

    def __init__(self, aggregate: str = "latest"):
        if aggregate not in AGGREGATES:
            raise ValueError(f"aggregate must be one of {', '.join(AGGREGATES)}, got "
                             f"{aggregate!r}")
        self.combine = AGGREGATES[aggregate]
        self._q: deque[Queued] = deque()

    def ahead(self, now: int) -> int:
        """Actions queued for step `now` and later."""
        self._drop_before(now)
        return len(self._q)

    def merge(self, actions: np.ndarray, first_step: int, chunk: int, now: int,
              keep: int) -> int:
        """A new chunk: `actions[i]` is for step `first_step + i`. Its actions for steps before
        `now` are gone; the next `keep` (those for steps now .. now + keep - 1, as far as the
        chunk reaches) replace the queue, each combined with the queued action for its step
        where there is one. Returns how many of its actions were for steps already gone."""
        gone = max(0, now - first_step)
        new = np.asarray(actions, dtype=np.float64)[gone:gone + keep]
        old = {q.step: q.action for q in self._q if q.step >= now}
        self._q = deque(
            Queued(now + i, self.combine(old[now + i], a) if now + i in old else a, chunk)
            for i, a in enumerate(new))
        return min(gone, len(actions))

    def pop(self, step: int) -> Queued | None:
        """The action for `step` (those for earlier steps are discarded), or None."""
        self._drop_before(step)
        if self._q and self._q[0].step == step:
            return self._q.popleft()
        return None

    def peek(self, now: int, n: int) -> np.ndarray | None:
        """The next `n` actions from step `now` on (fewer if fewer are queued), or None."""
        self._drop_before(now)
        if n <= 0 or not self._q:
            return None
        return np.stack([q.action for q in list(self._q)[:n]]).astype(np.float32)

    def _drop_before(self, step: int) -> None:
        while self._q and self._q[0].step < step:
            self._q.popleft()


class DelayEstimate:
    """Control steps a call takes, the most of the last `window` calls (0 before the first)."""

    def __init__(self, window: int = 5):
        self._d: deque[int] = deque(maxlen=window)

    def add(self, steps: int) -> None:
        self._d.append(max(0, int(steps)))

    @property
    def steps(self) -> int:
        return max(self._d, default=0)

    def threshold(self, fixed: int | None = None) -> int:
        """Ask for a new chunk when the queue holds at most this many actions: `fixed`
        (LeRobot's chunk_size_threshold, in actions), else d + max(d, 1) for the estimate d.
        At least d + 1, so that the answer arrives before the queue runs out; and at least
        2 d, so that no action is executed more than T_a - 1 steps after the observation it
        was planned from, as when the robot waits: the queue holds T_a actions when a chunk
        arrives, the next call goes out after T_a - threshold of them and lands d steps
        later, so a chunk's actions run from offset d to T_a - threshold + 2 d - 1 of its
        window. With d + 1 alone that reached T_a + d - 2 (offsets 4 .. 10 of a T_a = 8 chunk
        at d = 4), and at d = 4 in prefix mode Square's policies kept 36 / 20 % where they
        keep 62 / 52 % now (docs/results.md, "Real time": Push-T's EDM policy is the one that
        does not gain). The price: at d >= 2 a robot asks more often (every T_a - d steps
        instead of every T_a - 1 when d <= T_a / 2)."""
        if fixed is not None:
            return fixed
        return self.steps + max(self.steps, 1)


def delay_steps(latency_s: float, hz: float) -> int:
    """The control steps a call of `latency_s` seconds spans: ceil(latency x rate)."""
    return max(0, math.ceil(latency_s * hz - 1e-9))


def jerks(executed: list[tuple[np.ndarray | None, int | None]]) -> tuple[float | None,
                                                                         float | None]:
    """(boundary, within): the mean |a_{t+1} - a_t| over consecutive executed chunk actions
    from two different chunks, and from the same chunk; holds (chunk None) are left out."""
    boundary, within = [], []
    for (a, ca), (b, cb) in zip(executed, executed[1:]):
        if ca is None or cb is None:
            continue
        (within if ca == cb else boundary).append(float(np.linalg.norm(b - a)))
    return (float(np.mean(boundary)) if boundary else None,
            float(np.mean(within)) if within else None)


@dataclass
class RunStats:
    """What `RealtimeClient.run` did."""
    steps: int = 0
    stalls: int = 0              # steps the queue was empty after the first chunk (held)
    start_wait: int = 0          # steps held before the first chunk arrived
    overruns: int = 0            # steps that started late (the control loop fell behind)
    calls: int = 0
    failures: int = 0            # calls that failed (the robot held meanwhile)
    delay_steps: list[int] = field(default_factory=list)
    planned: list[int | None] = field(default_factory=list)   # per step: the step its action
    #                                                           was planned for (None: held)
    chunks: list[int | None] = field(default_factory=list)    # per step: its action's chunk


class RealtimeClient:
    """A `RemotePolicy` run in real time on a robot (see the module's docstring). `keep`:
    actions taken from each chunk (default: the policy's n_action_steps); `threshold`: ask
    for a new chunk when the queue holds at most this many (default: the adaptive estimate);
    `seed`: per-call seeds seed * 10000 + call (reproducible), else the server draws them."""

    def __init__(self, policy: Any, hz: float, *, mode: str = "prefix",
                 aggregate: str = "latest", threshold: int | None = None,
                 keep: int | None = None, seed: int | None = None,
                 retry_pause_s: float = 0.05):
        if mode not in ("async", "prefix"):
            raise ValueError(f"mode must be 'async' or 'prefix' (sync: RemotePolicy.act), got "
                             f"{mode!r}")
        self.policy, self.hz, self.mode = policy, float(hz), mode
        info = policy.info
        self.n_obs_steps, self.keep = info.n_obs_steps, keep or info.n_action_steps
        self.max_committed = getattr(info, "max_committed", 0) or 0
        self.fixed_threshold, self.seed, self.retry_pause_s = threshold, seed, retry_pause_s
        self.queue = ActionQueue(aggregate)
        self.delay = DelayEstimate()
        self.stats = RunStats()
        self._history: deque[np.ndarray] = deque(maxlen=self.n_obs_steps)
        self._next = 0                   # the control step being executed
        self._chunks = 0
        self._asked: tuple | None = None   # (window, its step, committed): a request to send
        self._in_flight = False
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None      # what ended the background thread

    # -- the control loop -----------------------------------------------------------------------
    def run(self, observe: Callable[[], Any], act: Callable[[np.ndarray], Any],
            hold: Callable[[], Any], max_steps: int | None = None,
            until: Callable[[], bool] | None = None) -> RunStats:
        """The control loop: every 1/hz s, `observe()` the robot (its flat observation), then
        `act(action)` with the action planned for this step, or `hold()` when there is none.
        Ends after `max_steps`, when `until()` is true, or on `cancel()`. A new chunk is asked
        for (by the background thread) from the observation of the step whose queue falls to
        the threshold, before that step's action is taken: its committed prefix starts with
        that action."""
        self._stop.clear()
        self.policy.reset()
        self._thread = threading.Thread(target=self._fill, name="ragdp-realtime", daemon=True)
        self._thread.start()
        period, t0, step = 1.0 / self.hz, time.monotonic(), 0
        try:
            while not self._stop.is_set():
                obs = np.asarray(observe(), dtype=np.float32)
                with self._cond:
                    if not self._history:
                        self._history.extend([obs] * self.n_obs_steps)
                    else:
                        self._history.append(obs)
                    self._next = step
                    if self._asked is None and not self._in_flight and self.queue.ahead(step) \
                            <= self.delay.threshold(self.fixed_threshold):
                        k = min(self.delay.steps, self.max_committed) \
                            if self.mode == "prefix" else 0
                        self._asked = (np.stack(self._history), step, self.queue.peek(step, k))
                        self._cond.notify_all()
                    item = self.queue.pop(step)
                if item is not None:
                    act(item.action)
                    self.stats.planned.append(item.step)
                    self.stats.chunks.append(item.chunk)
                else:
                    hold()
                    self.stats.planned.append(None)
                    self.stats.chunks.append(None)
                    if self._chunks:
                        self.stats.stalls += 1
                    else:
                        self.stats.start_wait += 1
                step += 1
                self.stats.steps = step
                if (max_steps is not None and step >= max_steps) or (until and until()):
                    break
                late = t0 + step * period - time.monotonic()
                if late < 0:
                    self.stats.overruns += 1
                elif self._stop.wait(late):
                    break
        finally:
            self.cancel()
            self._thread.join(30)
        return self.stats

    def cancel(self) -> None:
        """End `run` (from any thread): the control loop stops at its next step."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()

    # -- the background thread ------------------------------------------------------------------
    def _fill(self) -> None:
        """Send each request the control loop asks for, merge each answer on arrival; a call
        that fails is dropped (the robot holds when the queue runs out) and asked again."""
        last_sent: int | None = None
        calls = 0
        while True:
            with self._cond:
                while not self._stop.is_set() and self._asked is None:
                    self._cond.wait()
                if self._stop.is_set():
                    return
                (window, sent, committed), self._asked = self._asked, None
                self._in_flight = True
            try:
                r = self.policy.request(
                    window, seed=None if self.seed is None else self.seed * 10_000 + calls,
                    return_chunk=True, committed=committed,
                    executed_steps=None if last_sent is None else sent - last_sent)
            except Exception as e:  # noqa: BLE001 - the robot holds; asked again
                self.stats.failures += 1
                self.error = e
                with self._cond:
                    self._in_flight = False
                if self._stop.wait(self.retry_pause_s):
                    return
                continue
            calls += 1
            last_sent = sent
            ahead = np.asarray(r.chunk)[self.n_obs_steps - 1:]
            with self._cond:
                now = self._next + 1            # the current step's action has been taken
                self.delay.add(now - sent)
                self.stats.delay_steps.append(now - sent)
                self.stats.calls += 1
                self.queue.merge(ahead, sent, self._chunks, now, self.keep)
                self._chunks += 1
                self._in_flight = False
