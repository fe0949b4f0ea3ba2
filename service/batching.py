"""The batching queue shared by both transports: a bounded queue and inference threads that
merge concurrent requests sharing (policy, plan) into one batch (`Batcher`). Not to be confused
with ragdp.runtime, the network backends a batch then runs on.

- `submit` never blocks: a full queue raises RESOURCE_EXHAUSTED at once.
- A worker takes the oldest waiting job and the jobs with the same key, up to `max_batch`.
  It waits for more only when the key's recent concurrency says more are coming: the most
  requests of that key in flight at once (queued or running) in the last 5-10 seconds. Then
  it waits up to `max_wait_s` (from when it became free, or from the oldest job's arrival if
  later) for that many. One client alone is never kept waiting for company that cannot come;
  16 closed-loop clients, whose requests return a few ms apart after each batch, fill their
  batches instead of splitting them. Every row keeps its own seed, so a request's result does
  not depend on its batch.
- Jobs whose deadline passed while queued are dropped with DEADLINE_EXCEEDED, and cancelled
  jobs (the client went away) are dropped without being computed. A job that started before
  its deadline runs to the end and is answered.
- A row whose actions are not finite is answered with INTERNAL (and counted), never returned.
- `close(grace)` stops accepting, lets the workers run what is queued for up to `grace`
  seconds, answers whatever is still queued with UNAVAILABLE (not computed), and joins the
  workers after their current batch: every accepted request gets an answer.
- Inference never runs on the event loop: callers await the returned future.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass

import numpy as np

from ragdp.warm import Previous

from .errors import Code, ServiceError
from .requests import Job

log = logging.getLogger("service.batching")


@dataclass
class JobResult:
    actions: np.ndarray          # (T_a, A)
    chunk: np.ndarray            # (T_p, A)
    nfe: int
    retrieval: dict | None       # {distance, demo, step} of this row
    start: str                   # prior, retrieved, retrieved-only, warm
    previous: Previous | None    # what this row's next call can warm-start from
    queue_ms: float              # arrival -> batch start
    retrieve_ms: float           # of the whole batch
    denoise_ms: float            # of the whole batch
    batch_size: int


@dataclass(eq=False)             # identity: a queue entry is unique
class _Queued:
    job: Job
    future: Future


class BatcherHooks:
    """What the batcher reports (the metrics implement it)."""

    def queue_depth(self, depth: int) -> None: ...
    def batch(self, policy: str, size: int, seconds: float) -> None: ...
    def dropped(self, policy: str, reason: str) -> None: ...
    def failed(self, policy: str, reason: str) -> None: ...


class Batcher:
    def __init__(self, max_batch: int = 16, max_wait_s: float = 0.002, queue_size: int = 64,
                 workers: int = 1, hooks: BatcherHooks | None = None,
                 thread_init: Callable[[], None] | None = None):
        self.max_batch, self.max_wait_s, self.queue_size = max_batch, max_wait_s, queue_size
        self.hooks = hooks or BatcherHooks()
        self._pending: deque[_Queued] = deque()
        self._inflight: dict[tuple, int] = {}           # per key: submitted, not yet answered
        self._peaks: dict[tuple, list] = {}             # per key: [window start, peak, last peak]
        self._cond = threading.Condition()
        self._closing = False
        self._thread_init = thread_init
        self._threads = [threading.Thread(target=self._loop, name=f"ragdp-infer-{i}", daemon=True)
                         for i in range(workers)]

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def close(self, grace_s: float = 5.0) -> None:
        """Stop accepting; run what is queued for up to `grace_s`; answer the rest with
        UNAVAILABLE; join the workers once their current batch is done."""
        end = time.monotonic() + grace_s
        with self._cond:
            self._closing = True
            self._cond.notify_all()
            alive = any(t.is_alive() for t in self._threads)
            while self._pending and alive and time.monotonic() < end:
                self._cond.wait(min(0.05, max(0.0, end - time.monotonic())))
            left = list(self._pending)
            self._pending.clear()
            self.hooks.queue_depth(0)
            self._cond.notify_all()
        for q in left:
            if q.future.set_running_or_notify_cancel():
                q.future.set_exception(ServiceError(
                    Code.UNAVAILABLE, "the server is shutting down: not computed; retry "
                                      "against another replica or after the restart"))
                self.hooks.dropped(q.job.entry.name, "shutdown")
        for t in self._threads:
            if t.is_alive():
                t.join()

    @property
    def depth(self) -> int:
        return len(self._pending)

    # -- submission ---------------------------------------------------------------------------
    def submit(self, job: Job) -> Future:
        fut: Future = Future()
        item = _Queued(job, fut)
        with self._cond:
            if self._closing:
                raise ServiceError(Code.UNAVAILABLE, "the server is shutting down")
            if len(self._pending) >= self.queue_size:
                raise ServiceError(Code.RESOURCE_EXHAUSTED,
                                   f"the server is at capacity ({self.queue_size} requests "
                                   f"waiting); retry later")
            self._pending.append(item)
            key = job.key
            self._inflight[key] = n = self._inflight.get(key, 0) + 1
            self._note_peak(key, n)
            self.hooks.queue_depth(len(self._pending))
            self._cond.notify_all()
        fut.add_done_callback(lambda f: self._done(item, f))
        return fut

    # -- how much company to expect -----------------------------------------------------------
    PEAK_WINDOW_S = 5.0

    def _note_peak(self, key: tuple, n: int) -> None:
        now = time.monotonic()
        w = self._peaks.setdefault(key, [now, 0, 0])
        if now - w[0] > self.PEAK_WINDOW_S:
            w[:] = [now, 0, w[1] if now - w[0] <= 2 * self.PEAK_WINDOW_S else 0]
        w[1] = max(w[1], n)

    def expected(self, key: tuple) -> int:
        """Requests of `key` to expect in one batch: the most in flight at once lately."""
        w = self._peaks.get(key)
        if w is None or time.monotonic() - w[0] > 2 * self.PEAK_WINDOW_S:
            return 1
        return max(1, min(self.max_batch, max(w[1], w[2])))

    def _done(self, item: _Queued, fut: Future) -> None:
        with self._cond:
            key = item.job.key
            self._inflight[key] = max(0, self._inflight.get(key, 1) - 1)
        if fut.cancelled():
            self._forget(item)

    def _forget(self, item: _Queued) -> None:
        """A cancelled job leaves the queue at once, freeing its slot."""
        with self._cond:
            try:
                self._pending.remove(item)
            except ValueError:
                return
            self.hooks.queue_depth(len(self._pending))
        expired = item.job.deadline is not None and item.job.deadline <= time.monotonic()
        self.hooks.dropped(item.job.entry.name, "deadline" if expired else "cancelled")

    # -- the worker ---------------------------------------------------------------------------
    def _next_batch(self) -> list[_Queued] | None:
        free = time.monotonic()                  # this worker is free from now
        with self._cond:
            while True:
                if not self._pending:
                    if self._closing:
                        return None
                    self._cond.wait()
                    free = time.monotonic()
                    continue
                head = self._pending[0]
                same = [q for q in self._pending if q.job.key == head.job.key]
                want = self.expected(head.job.key)
                wait = max(head.job.arrived, free) + self.max_wait_s - time.monotonic()
                if len(same) >= want or wait <= 0 or self._closing:
                    batch = same[:self.max_batch]
                    for q in batch:
                        self._pending.remove(q)
                    self.hooks.queue_depth(len(self._pending))
                    self._cond.notify_all()          # close() waits for the queue to drain
                    return batch
                self._cond.wait(wait)

    def _loop(self) -> None:
        if self._thread_init is not None:
            self._thread_init()
        while True:
            batch = self._next_batch()
            if batch is None:
                return
            now = time.monotonic()
            live = []
            for q in batch:
                if not q.future.set_running_or_notify_cancel():
                    continue                                   # cancelled by the client
                if q.job.deadline is not None and q.job.deadline <= now:
                    q.future.set_exception(ServiceError(
                        Code.DEADLINE_EXCEEDED,
                        f"deadline passed after {(now - q.job.arrived) * 1e3:.1f} ms in the "
                        f"queue; not computed"))
                    self.hooks.dropped(q.job.entry.name, "deadline")
                    continue
                live.append(q)
            if live:
                self._run(live, now)

    def _run(self, batch: list[_Queued], start: float) -> None:
        jobs = [q.job for q in batch]
        entry, plan = jobs[0].entry, jobs[0].plan
        t = time.perf_counter()
        try:
            res = entry.policy.act(np.stack([j.obs for j in jobs]), plan, [j.seed for j in jobs],
                                   previous=[j.previous for j in jobs] if plan.warm else None,
                                   images=Job.stack_images(jobs),
                                   executed=Job.rows(jobs, "executed"),
                                   committed=Job.rows(jobs, "committed"))
        except Exception as e:
            ids = ", ".join(j.request_id for j in jobs)
            log.exception("inference failed for %s (batch of %d: %s)", entry.name, len(jobs),
                          ids)
            self.hooks.failed(entry.name, "exception")
            err = ServiceError(Code.INTERNAL, f"inference failed: {type(e).__name__}: {e}")
            for q in batch:
                q.future.set_exception(err)
            return
        self.hooks.batch(entry.name, len(jobs), time.perf_counter() - t)
        finite = np.isfinite(res.chunks).reshape(len(jobs), -1).all(axis=1)
        for i, q in enumerate(batch):
            if i in res.errors:
                q.future.set_exception(ServiceError(Code.INVALID_ARGUMENT, res.errors[i]))
                continue
            if not finite[i]:
                log.error("non-finite actions for request %s (%s, %s): not returned",
                          q.job.request_id, entry.name, plan.sampler)
                self.hooks.failed(entry.name, "non_finite")
                q.future.set_exception(ServiceError(
                    Code.INTERNAL, f"the policy produced non-finite actions for this "
                                   f"observation (request {q.job.request_id}); nothing to "
                                   f"execute"))
                continue
            q.future.set_result(JobResult(
                actions=res.actions[i], chunk=res.chunks[i],
                nfe=res.nfe if res.row_nfe is None else res.row_nfe[i],
                retrieval=None if res.retrieval is None else res.retrieval[i],
                start=res.starts[i], previous=res.previous[i] if res.previous else None,
                queue_ms=(start - q.job.arrived) * 1e3,
                retrieve_ms=res.retrieve_ms, denoise_ms=res.denoise_ms, batch_size=len(jobs)))
