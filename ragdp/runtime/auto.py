"""`auto`: the fastest built backend per batch-size bucket, from a short measurement.

At build time every candidate runs each bucket's batch in interleaved rounds (so that a slow
spell of a shared machine falls on all of them alike) and the median decides. The table is
stored in the cache directory, keyed by the network, the machine, the thread count and the
library versions, and reused by later builds instead of measuring again.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import platform
import time
from pathlib import Path

import torch

from .base import Backend, BackendError, bucket_for

log = logging.getLogger("ragdp.runtime")


class AutoBackend(Backend):
    kind = "auto"

    def __init__(self, engines: dict[str, Backend], table: dict[int, str],
                 timings: dict[int, dict[str, float]] | None = None, from_cache: bool = False):
        first = next(iter(engines.values()))
        super().__init__(first.net)
        # only the engines the table uses stay (each holds its own compiled weights)
        engines = {k: e for k, e in engines.items() if k in set(table.values())}
        for k, e in engines.items():         # static-shape engines: only the buckets they serve
            if hasattr(e, "keep_buckets"):
                e.keep_buckets(tuple(b for b, kk in table.items() if kk == k))
        self.engines, self.table, self.timings = engines, table, timings or {}
        self.buckets = tuple(sorted(table))
        self.from_cache = from_cache
        self.skipped: dict[str, str] = {}
        # FiLM-split engines share the split's values: one context serves every engine
        self._preparer = next((e for e in engines.values() if e.kind != "eager"),
                              next(iter(engines.values())))

    def engine_for(self, batch: int) -> Backend:
        return self.engines[self.table[bucket_for(batch, self.buckets)]]

    def prepare(self, cond):
        return self._preparer.prepare(cond)

    def forward(self, sample, step, ctx, target=None):
        return self.engine_for(sample.shape[0]).forward(sample, step, ctx, target)

    def describe(self) -> dict:
        return {"kind": self.kind, "precision": self.precision,
                "table": {str(b): k for b, k in self.table.items()},
                "engines": {k: e.describe() for k, e in self.engines.items()},
                "best_ms": {str(b): t for b, t in self.timings.items()},
                "from_cache": self.from_cache, "skipped": self.skipped}


def measure(engines: dict[str, Backend], buckets: tuple[int, ...], horizon: int,
            rounds: int = 12, warmup: int = 2, seed: int = 0, calls: int = 3,
            budget_s: float = 4.0) -> dict[int, dict[str, float]]:
    """ms of one forward per bucket and engine: the fastest of interleaved rounds of `calls`
    forwards each. A shared machine only ever adds time, so the best round is what the engine
    can do; a median let a busy spell at start-up pick (and cache) the slower engine.

    Bounded for large networks (LeRobot's default-size U-Net: ~0.1 s per batch-1 forward on
    OpenVINO, ~0.5 s on eager torch, seconds at batch 16): an engine more than PRUNE_FACTOR
    slower than the fastest after a round cannot win and is timed no further (its best so far
    is kept); rounds stop once a bucket has taken `budget_s` (after at least two); a round's
    forward that took over 50 ms is run once per round and warmed up once, not `calls` times."""
    net = next(iter(engines.values())).net
    device = next(net.parameters()).device
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    g = torch.Generator().manual_seed(seed)
    out: dict[int, dict[str, float]] = {}
    for rows in buckets:
        sample = torch.randn(rows, horizon, net.cfg.input_dim, generator=g).to(device)
        cond = torch.randn(rows, net.cfg.cond_dim, generator=g).to(device)
        step = torch.tensor(0.5, device=device).expand(rows)
        ctxs = {k: e.prepare(cond) for k, e in engines.items()}
        times: dict[str, list[float]] = {k: [] for k in engines}
        active = dict(engines)
        slow: set[str] = set()
        start = time.perf_counter()
        for i in range(warmup + rounds):
            if i < warmup and slow >= set(active):
                continue                  # slow engines: one warm-up call is enough
            for k, e in active.items():
                if i < warmup and k in slow:
                    continue
                n = 1 if k in slow else calls
                sync()
                t = time.perf_counter()
                for _ in range(n):
                    e.forward(sample, step, ctxs[k])
                sync()
                ms = (time.perf_counter() - t) * 1e3 / n
                if ms > 50:
                    slow.add(k)
                if i >= warmup:
                    times[k].append(ms)
            if i >= warmup:
                best = min(min(v) for v in times.values() if v)
                active = {k: e for k, e in active.items() if min(times[k]) <= PRUNE_FACTOR * best}
                if i - warmup >= 1 and time.perf_counter() - start > budget_s:
                    break
        out[rows] = {k: min(v) for k, v in times.items() if v}
    return out


PRUNE_FACTOR = 2.0
PREFER_MARGIN = 1.10


def choose(timings: dict[str, float], order: list[str]) -> str:
    """The first engine in `order` (the candidates' preference) within PREFER_MARGIN of the
    fastest: a measured difference smaller than that is noise, not a reason to switch."""
    best = min(timings.values())
    return next(k for k in order if k in timings and timings[k] <= PREFER_MARGIN * best)


def machine_key() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "torch_threads": torch.get_num_threads()}


def table_path(cache_dir: str | Path | None, key: dict, prefix: str = "auto") -> Path | None:
    """Where the measured table for `key` is kept (None: no cache)."""
    if cache_dir is None:
        return None
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]
    return Path(cache_dir) / f"{prefix}-{digest}.json"


def load_table(path: Path | None, key: dict, engines, buckets=None
               ) -> tuple[dict[int, str], dict[int, dict]] | None:
    """(table, timings) stored at `path` for `key`, when every engine it names is at hand
    (and, given `buckets`, it covers exactly those); else None."""
    if path is None or not path.is_file():
        return None
    try:
        stored = json.loads(path.read_text())
        table = {int(b): k for b, k in stored["table"].items()}
        if stored.get("key") != key or not set(table.values()) <= set(engines) or (
                buckets is not None and sorted(table) != sorted(buckets)):
            return None
        return table, {int(b): t for b, t in stored.get("best_ms", {}).items()}
    except (OSError, ValueError, KeyError, TypeError):
        return None


def store_table(path: Path | None, key: dict, table: dict, timings: dict, what: str) -> None:
    """Keep a measured table for the next start (a failure to write is logged, not raised)."""
    if path is None:
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}")
        tmp.write_text(json.dumps({"key": key, "table": {str(b): k for b, k in table.items()},
                                   "best_ms": {str(b): t for b, t in timings.items()}},
                                  indent=1))
        os.replace(tmp, path)
    except OSError as e:
        log.info("auto: could not store the %s table in %s (%s)", what, path.parent, e)


def build_auto(engines: dict[str, Backend], buckets: tuple[int, ...], horizon: int,
               cache_dir: str | Path | None, key: dict, remeasure: bool = False,
               rounds: int = 12) -> AutoBackend:
    """An AutoBackend over `engines`: its table from the cache when stored for `key` (plus
    the machine and the engines' versions), else measured now (and stored)."""
    if not engines:
        raise BackendError("auto: no backend could be built")
    key = {**key, "method": "best-of-rounds/2", "machine": machine_key(),
           "buckets": list(buckets), "horizon": horizon,
           "engines": {k: {kk: vv for kk, vv in e.describe().items()
                           if kk not in ("onnx", "from_cache")} for k, e in engines.items()}}
    path = table_path(cache_dir, key)
    stored = None if remeasure else load_table(path, key, engines, buckets)
    if stored is not None:
        return AutoBackend(engines, *stored, from_cache=True)
    timings = measure(engines, buckets, horizon, rounds=rounds)
    table = {b: choose(t, list(engines)) for b, t in timings.items()}
    store_table(path, key, table, timings, "backend")
    return AutoBackend(engines, table, timings)
