"""What both transports call: readiness, the validation path, the batcher and the metrics.
A transport only decodes its wire format into a contract `ActRequest`, awaits
`PolicyService.act` and encodes the contract `ActResponse` (or maps the `ServiceError`).

This is the server's error boundary: anything unexpected below it becomes INTERNAL (logged
with the request id and counted), never an unformatted 500 or gRPC UNKNOWN."""

from __future__ import annotations

import asyncio
import logging
import os
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import Future
from pathlib import Path

from ragdp.sampling import SAMPLER_NAMES
from ragdp.threads import set_threads
from ragdp_wire.contract import ActRequest, ActResponse, PolicyInfo, Retrieval, Timing

from .admin import KnowledgeBaseAdmin
from .batching import Batcher
from .config import Settings
from .engines import EngineBuilder, build
from .errors import Code, ServiceError
from .front import RefusalPacer, new_request_id
from .images import ImageLimits
from .metrics import Metrics
from .registry import Loader, Registry, bundle_loader, warm_up
from .requests import prepare
from .sessions import SessionStore

log = logging.getLogger("service")


def _resolve(fut: asyncio.Future, value: str) -> None:
    if not fut.done():
        fut.set_result(value)


def writable_cache(path: Path) -> Path:
    """`path`, or a fresh temporary directory (with a log line) when it cannot be written."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
        return path
    except OSError as e:
        tmp = Path(tempfile.mkdtemp(prefix="ragdp-cache-"))
        log.warning("cache directory %s is not writable (%s): using %s", path, e, tmp)
        return tmp


class PolicyService:
    def __init__(self, settings: Settings, loader: Loader | None = None,
                 metrics: Metrics | None = None):
        self.settings = settings
        self.loader = loader or bundle_loader(settings.bundle_refs, settings.device)
        self.metrics = metrics or Metrics()
        self.registry = Registry()
        self.admin = KnowledgeBaseAdmin(self.registry, settings.admin_nice)
        # torch's OpenMP thread count is per thread: each inference thread sets its own (left
        # at the default, its torch ops ran on every core against the backend: 3x slower)
        self.batcher = Batcher(settings.max_batch, settings.max_wait_ms / 1e3,
                               settings.queue_size, settings.workers, hooks=self.metrics,
                               thread_init=lambda: set_threads(settings.torch_threads))
        self.sessions = SessionStore(settings.max_sessions, settings.session_ttl_s,
                                     settings.max_sessions_per_caller)
        self.image_limits = ImageLimits.of(settings)
        self.pacer = RefusalPacer(settings.refusal_rate, settings.refusal_burst)
        self.state = "loading"           # loading -> ready | failed; -> stopping
        self.error: str | None = None
        self.failure: BaseException | None = None     # what made loading fail
        self._engines = "eager"
        self._builder: EngineBuilder | None = None
        self.engines_built: asyncio.Future | None = None   # resolved when the engines are in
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
            self.failure = e
            self.error = f"{type(e).__name__}: {e}"
            log.error("loading failed: %s", self.error)
            await self._set_state("failed")
            return
        self.batcher.start()
        await self._set_state("ready")
        log.info("ready: %s%s", ", ".join(self.registry.names()),
                 " (on the eager network while the engines build)"
                 if self.engines == "building" else "")
        if self.engines == "building":
            loop = asyncio.get_running_loop()
            done = loop.create_future()
            self._builder = EngineBuilder(
                self.registry.entries(), self.settings, writable_cache(self.settings.cache_path),
                on_done=lambda st: loop.call_soon_threadsafe(_resolve, done, st))
            self.engines_built = done

    @property
    def engines(self) -> str:
        """"eager" (the reference: no engines to build), "building", "ready" or "failed"."""
        if self._builder is not None:
            return self._builder.state
        return self._engines

    def _load_sync(self) -> None:
        set_threads(self.settings.torch_threads)
        entries = self.loader()
        if not entries:
            raise RuntimeError("no policies to serve")
        s = self.settings
        later = s.backend != "eager" and s.fast_start
        cache = writable_cache(s.cache_path) if s.backend != "eager" and not later else None
        for e in entries:
            if s.backend != "eager" and not later:
                build(e, s, cache)
            else:
                log.info("warm-up %s: %.1f ms", e.name, warm_up(e))
        self._engines = "building" if later else ("eager" if s.backend == "eager" else "ready")
        for e in entries:               # each policy's own state, in the listing
            e.engine = self._engines
        self.registry.add(entries)
        self.admin.remember(entries)
        self.metrics.policies.set(len(self.registry))

    async def close(self, grace_s: float | None = None) -> None:
        """Readiness drops, then every queued request is answered (run, or UNAVAILABLE once
        `grace_s`, by default the settings' grace, is over) before this returns. An engine
        being built is told to stop and not waited for: the process exits without it
        (service.__main__), so a stop during the build keeps to the grace."""
        grace = self.settings.shutdown_grace_s if grace_s is None else grace_s
        if self.state != "failed":
            await self._set_state("stopping")
        if self._builder is not None:
            self._builder.stop(0)
        await asyncio.to_thread(self.batcher.close, grace)

    def join_engines(self, timeout: float | None = None) -> bool:
        """Wait up to `timeout` for an engine build that was told to stop (a process that
        lives on after its server, as tests do, must not end while native engine code runs);
        whether none is running."""
        return self._builder is None or self._builder.stop(timeout)

    @property
    def building(self) -> bool:
        """An engine is still being built (in native code: see service.__main__)."""
        return self._builder is not None and self._builder.alive

    def policies(self) -> list[PolicyInfo]:
        return [e.describe(self.settings.max_nfe) for e in self.registry.entries()]

    # -- requests -----------------------------------------------------------------------------
    def _labels(self, req: ActRequest | None) -> tuple[str, str]:
        if req is None:
            return "unknown", "invalid"
        entry = self.registry.lookup(req.policy) if self.ready else None
        sampler = req.sampler if req.sampler in SAMPLER_NAMES else \
            ("default" if req.sampler is None else "invalid")
        return (entry.name if entry else "unknown"), sampler

    async def pace(self, code: Code, client: str | None) -> None:
        """Before a refusal is answered: wait as long as `client`'s recent refusals say
        (service.front.RefusalPacer; no wait for most clients and for the server's own
        refusals)."""
        delay = self.pacer.delay(code, client)
        if delay > 0:
            await asyncio.sleep(delay)

    def refused(self, transport: str, code: Code, req: ActRequest | None = None) -> None:
        """Count a request refused before it reached `act` (schema, decoding, size, auth)."""
        self.metrics.request(*self._labels(req), transport, code.label)

    async def act(self, req: ActRequest, transport: str, request_id: str | None = None,
                  timeout_s: float | None = None, caller: str | None = None) -> ActResponse:
        """Run one request. `timeout_s`: the transport's deadline, relative to now; `caller`:
        who is asking (the API key, when the server has keys), so sessions stay apart. Raises
        ServiceError only."""
        t0 = time.perf_counter()
        rid = request_id or new_request_id()
        labels: tuple[str, str] | None = None
        fut: Future | None = None
        try:
            if not self.ready:
                raise ServiceError(Code.UNAVAILABLE, f"not ready: {self.state}"
                                   + (f" ({self.error})" if self.error else ""))
            args = (self.registry, req, timeout_s, self.settings.max_nfe, rid)
            # camera frames are decoded off the event loop (Pillow releases the GIL while it
            # decodes a PNG / JPEG: the loop serves other requests meanwhile)
            job = await asyncio.to_thread(prepare, *args, limits=self.image_limits) \
                if req.images else prepare(*args, limits=self.image_limits)
            labels = (job.entry.name, job.plan.sampler)
            session = None if job.session is None else \
                SessionStore.key(job.session, job.entry.name, caller)
            if session is not None and job.plan.warm:
                if job.reset:
                    self.sessions.drop(session)
                job.previous = self.sessions.get(session)
            fut = self.batcher.submit(job)
            res = await self._result(fut, job.deadline)
            if session is not None and res.previous is not None:
                self.sessions.put(session, res.previous)
        except ServiceError as e:
            self.metrics.request(*(labels or self._labels(req)), transport, e.code.label)
            raise
        except asyncio.CancelledError:          # the client went away: drop it if queued
            if fut is not None:
                fut.cancel()
            self.metrics.request(*(labels or self._labels(req)), transport, "cancelled")
            raise
        except Exception as e:
            log.exception("request %s failed", rid)
            self.metrics.request(*(labels or self._labels(req)), transport, Code.INTERNAL.label)
            raise ServiceError(Code.INTERNAL, f"internal error ({type(e).__name__}); request "
                                              f"{rid} is in the server log") from e
        total = time.perf_counter() - t0
        self.metrics.request(*labels, transport, "ok", total, res.queue_ms / 1e3)
        p = job.plan
        return ActResponse(
            policy=job.entry.name, actions=res.actions,
            chunk=res.chunk if job.return_chunk else None, nfe=res.nfe, seed=job.seed,
            sampler=p.sampler, base=p.base, num_steps=p.num_steps, leap_ratio=p.leap_ratio,
            start=res.start,
            timing_ms=Timing(queue=res.queue_ms, retrieve=res.retrieve_ms,
                             denoise=res.denoise_ms, total=total * 1e3),
            retrieval=None if res.retrieval is None else Retrieval(**res.retrieval),
            batch_size=res.batch_size, request_id=rid)

    @staticmethod
    async def _result(fut: Future, deadline: float | None):
        """The job's result. Its deadline applies to the queue: when it passes, a job not yet
        started is dropped (DEADLINE_EXCEEDED, not computed); one already running is awaited
        and answered."""
        wrapped = asyncio.wrap_future(fut)
        if deadline is None:
            return await wrapped
        done, _ = await asyncio.wait({wrapped}, timeout=max(0.0, deadline - time.monotonic()))
        if done:
            return wrapped.result()
        if fut.cancel():
            raise ServiceError(Code.DEADLINE_EXCEEDED,
                               "the request's deadline passed while it was queued: dropped, "
                               "not computed")
        return await wrapped
