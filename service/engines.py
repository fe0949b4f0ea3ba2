"""The network engines (ragdp.runtime: OpenVINO, ONNX Runtime, torch, picked per batch bucket by
`auto`) of the served policies, built at start-up.

Building them takes a restarted server ~10 s even with their exports and measured table cached
(compiling one engine per bucket and policy, first-call allocations), and a robot's server is
gone while it does. With fast start (`RAGDP_FAST_START`, the default) the server becomes ready
on the eager reference network, which needs no build, and the engines are built in a thread of
their own while it serves: each on a shadow copy of its policy, warmed up there, then swapped in
between two batches (`Policy.act` reads its backend once; both answer the same to 1e-4, which
`auto` checks). `/readyz` says `"engines": "building"` until then, `"ready"` after."""

from __future__ import annotations

import copy
import logging
import threading
import time
from collections.abc import Callable

from ragdp.threads import set_threads

from .config import Settings
from .registry import Entry, warm_up

log = logging.getLogger("service.engines")


def buckets(max_batch: int) -> tuple[int, ...]:
    """Static-shape engines (OpenVINO) compile one model per bucket, ~50-70 MB each here: every
    4x, so that two bundles' four policies stay within 1 GiB."""
    return tuple(b for b in (1, 4, 16, 64, 256) if b < max_batch) + (max_batch,)


def build(entry: Entry, s: Settings, cache) -> None:
    """Build `entry`'s engine and warm it up on a shadow of its policy, then swap it in."""
    shadow = copy.copy(entry.policy)
    d = shadow.use_backend(s.backend, cache_dir=cache, precision=s.precision,
                           threads=s.torch_threads, buckets=buckets(s.max_batch))
    log.info("backend %s: %s", entry.name, d.get("table") or d["kind"])
    ms = warm_up(Entry(entry.name, shadow, entry.bundle))
    entry.policy.backend = shadow.backend
    entry.engine = "ready"
    log.info("warm-up %s on it: %.1f ms", entry.name, ms)


def _left(entries: list[Entry], state: str) -> None:
    """The entries still waiting for their engine will not get one: `state` in the listing."""
    for e in entries:
        if e.engine == "building":
            e.engine = state


class EngineBuilder:
    """Builds the engines of `entries` in a daemon thread (a stop does not wait for it);
    `state` is "building", then "ready" (or "failed": the policies keep the eager network; or
"stopped" by a stop)."""

    def __init__(self, entries: list[Entry], s: Settings, cache,
                 on_done: Callable[[str], object] | None = None):
        self.state = "building"
        self.stopping = threading.Event()       # set by a stop: no further engine is built
        self._args = (entries, s, cache)
        self._on_done = on_done
        self._thread = threading.Thread(target=self._run, name="ragdp-engines", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        entries, s, cache = self._args
        t = time.perf_counter()
        set_threads(s.torch_threads)
        try:
            for e in entries:
                if self.stopping.is_set():
                    self.state = "stopped"
                    _left(entries, "stopped")
                    return
                build(e, s, cache)
            self.state = "ready"
            log.info("engines built in %.1f s: serving on them", time.perf_counter() - t)
        except Exception:  # noqa: BLE001 - the eager network keeps serving
            self.state = "failed"
            _left(entries, "failed")
            log.exception("building the engines failed: serving on the eager network")
        if self._on_done is not None:
            self._on_done(self.state)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def stop(self, timeout: float | None = None) -> bool:
        """Build no further engine and wait up to `timeout` for the one being built; whether
        the thread has ended (native engine code still running at exit would abort it)."""
        self.stopping.set()
        self._thread.join(timeout)
        return not self._thread.is_alive()
