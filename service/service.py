"""What both transports call: readiness, the validation path, the runtime and the metrics.
A transport only decodes its wire format into an `ActInput`, awaits `PolicyService.act` and
encodes the `ActOutput` (or maps the `ServiceError`)."""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from ragdp.sampling import SAMPLER_NAMES

from .config import Settings
from .errors import Code, ServiceError
from .metrics import Metrics
from .registry import Loader, Registry, bundle_loader, warm_up
from .requests import ActInput, prepare
from .runtime import Runtime

log = logging.getLogger("service")


@dataclass
class ActOutput:
    policy: str
    actions: np.ndarray                  # (T_a, A)
    chunk: np.ndarray | None             # (T_p, A) when asked for
    nfe: int
    seed: int
    sampler: str
    base: str
    num_steps: int
    leap_ratio: float
    timing_ms: dict[str, float]          # queue, retrieve, denoise, total
    retrieval: dict | None               # distance, demo, step
    batch_size: int


class PolicyService:
    def __init__(self, settings: Settings, loader: Loader | None = None,
                 metrics: Metrics | None = None):
        self.settings = settings
        self.loader = loader or bundle_loader(settings.bundle_refs, settings.device)
        self.metrics = metrics or Metrics()
        self.registry = Registry()
        self.runtime = Runtime(settings.max_batch, settings.max_wait_ms / 1e3,
                               settings.queue_size, settings.workers, hooks=self.metrics)
        self.state = "loading"           # loading -> ready | failed; -> stopping
        self.error: str | None = None
        self._ready_listeners: list[Callable[[bool], object]] = []

    # -- life cycle ---------------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        return self.state == "ready"

    def on_ready_change(self, fn: Callable[[bool], object]) -> None:
        self._ready_listeners.append(fn)

    async def _set_state(self, state: str) -> None:
        self.state = state
        self.metrics.ready.set(1 if self.ready else 0)
        for fn in self._ready_listeners:
            r = fn(self.ready)
            if asyncio.iscoroutine(r):
                await r

    async def load(self) -> None:
        """Load every policy and warm each one up (off the event loop), then become ready."""
        try:
            await asyncio.to_thread(self._load_sync)
        except Exception as e:  # noqa: BLE001 - reported on /readyz and by the process exit
            self.error = f"{type(e).__name__}: {e}"
            log.error("loading failed: %s", self.error)
            await self._set_state("failed")
            return
        self.runtime.start()
        await self._set_state("ready")
        log.info("ready: %s", ", ".join(self.registry.names()))

    def _load_sync(self) -> None:
        torch.set_num_threads(self.settings.torch_threads)
        entries = self.loader()
        if not entries:
            raise RuntimeError("no policies to serve")
        for e in entries:
            log.info("warm-up %s: %.1f ms", e.name, warm_up(e))
        self.registry.add(entries)
        self.metrics.policies.set(len(self.registry))

    async def close(self) -> None:
        if self.state != "failed":
            await self._set_state("stopping")
        await asyncio.to_thread(self.runtime.close, self.settings.shutdown_grace_s)

    def policies(self) -> list[dict]:
        return [e.describe() for e in self.registry.entries()]

    # -- requests -----------------------------------------------------------------------------
    def _labels(self, inp: ActInput) -> tuple[str, str]:
        entry = self.registry.lookup(inp.policy)
        sampler = inp.sampler if inp.sampler in SAMPLER_NAMES else \
            ("default" if inp.sampler is None else "invalid")
        return (entry.name if entry else "unknown"), sampler

    async def act(self, inp: ActInput, transport: str) -> ActOutput:
        t0 = time.perf_counter()
        labels: tuple[str, str] | None = None
        try:
            if not self.ready:
                raise ServiceError(Code.UNAVAILABLE, f"not ready: {self.state}"
                                   + (f" ({self.error})" if self.error else ""))
            job = prepare(self.registry, inp)
            labels = (job.entry.name, job.plan.sampler)
            fut = self.runtime.submit(job)
            timeout = None if job.deadline is None else max(0.0, job.deadline - time.monotonic())
            try:
                res = await asyncio.wait_for(asyncio.wrap_future(fut), timeout)
            except TimeoutError:
                raise ServiceError(Code.DEADLINE_EXCEEDED,
                                   f"deadline of {inp.timeout_s * 1e3:.0f} ms exceeded") from None
        except ServiceError as e:
            self.metrics.request(*(labels or self._labels(inp)), transport, e.code.label)
            raise
        except asyncio.CancelledError:
            self.metrics.request(*(labels or self._labels(inp)), transport, "cancelled")
            raise
        total = time.perf_counter() - t0
        self.metrics.request(*labels, transport, "ok", total, res.queue_ms / 1e3)
        p = job.plan
        return ActOutput(
            policy=job.entry.name, actions=res.actions,
            chunk=res.chunk if job.return_chunk else None, nfe=res.nfe, seed=job.seed,
            sampler=p.sampler, base=p.base, num_steps=p.num_steps, leap_ratio=p.leap_ratio,
            timing_ms={"queue": res.queue_ms, "retrieve": res.retrieve_ms,
                       "denoise": res.denoise_ms, "total": total * 1e3},
            retrieval=res.retrieval, batch_size=res.batch_size)
