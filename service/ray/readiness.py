"""Readiness of the deployment as a whole: ready when at least its minimum number of replicas
(N for `--replicas N`, MIN for `--autoscale MIN:MAX`) is RUNNING. Serve marks a replica
RUNNING, and routes requests to it, only once its constructor returned, and the constructor
loads and warms up every policy: so "ready" means every replica that can get a request is
loaded and warmed, and there are enough of them. A crashed replica being replaced makes the
deployment not ready (503 on /readyz, NOT_SERVING on gRPC health) until its replacement is
warm, while the others keep answering."""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable

from . import APP, DEPLOYMENT

log = logging.getLogger("service.ray.readiness")


def replicas_running(app: str = APP, deployment: str = DEPLOYMENT) -> int | None:
    """RUNNING replicas of the policy deployment; None when it is not deployed. Asks Serve's
    controller (blocking)."""
    from ray import serve
    a = serve.status().applications.get(app)
    d = a.deployments.get(deployment) if a is not None else None
    if d is None:
        return None
    return sum(n for state, n in d.replica_states.items() if str(getattr(state, "value", state))
               == "RUNNING")


class Readiness:
    """The controller's answer: `ready`, `running` and `detail` are the last one; listeners
    are called (and awaited when they return a coroutine) on each change. `run` asks every
    `period_s` (the gRPC front, whose health service pushes changes); `refresh` asks when a
    probe comes and the answer is stale (a replica's /readyz)."""

    def __init__(self, min_replicas: int, period_s: float = 1.0):
        self.min_replicas, self.period_s = min_replicas, period_s
        self.ready, self.running = False, 0
        self.detail = "not checked yet"
        self.checked = -math.inf                 # time.monotonic() of the last answer
        self._listeners: list[Callable[[bool], object]] = []
        self._lock = asyncio.Lock()

    def on_change(self, fn: Callable[[bool], object]) -> None:
        self._listeners.append(fn)

    async def poll_once(self) -> None:
        try:
            running = await asyncio.to_thread(replicas_running)
        except Exception as e:  # noqa: BLE001 - the controller being restarted: keep polling
            log.warning("readiness: Serve's controller did not answer (%s)", e)
            return
        self.running, self.checked = running or 0, time.monotonic()
        ready = running is not None and running >= self.min_replicas
        self.detail = ("the policy deployment is not deployed" if running is None else
                       f"{running} of at least {self.min_replicas} replicas running")
        if ready != self.ready:
            log.info("deployment %s: %s", "ready" if ready else "not ready", self.detail)
            self.ready = ready
            for fn in self._listeners:
                r = fn(ready)
                if asyncio.iscoroutine(r):
                    await r

    async def refresh(self, max_age_s: float) -> None:
        """Ask again when the last answer is older than `max_age_s` (one question at a time:
        probes arriving together share it)."""
        async with self._lock:
            if time.monotonic() - self.checked > max_age_s:
                await self.poll_once()

    async def run(self) -> None:
        while True:
            await self.poll_once()
            await asyncio.sleep(self.period_s)
