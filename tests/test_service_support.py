"""Helpers for the server tests (no tests here): real observation windows from the demos,
servers on free loopback ports, gRPC stubs."""

from __future__ import annotations

import contextlib
import dataclasses
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import grpc
import h5py
import numpy as np

from ragdp_wire import contract as c
from service.config import BundleRef, Settings
from service.registry import Loader
from service.server import BackgroundServer

KEYS = ["object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
VARIABLE = ("timing_ms", "request_id")          # differ between any two calls


def comparable(r: c.ActResponse) -> dict:
    """A response's fields but those that differ between any two calls, actions and chunk as
    raw bytes (so that equality is bit for bit in float32)."""
    d = {f.name: getattr(r, f.name) for f in dataclasses.fields(r) if f.name not in VARIABLE}
    for k in ("actions", "chunk"):
        d[k] = None if d[k] is None else d[k].tobytes()
    return d


def windows(demos: Path, n: int, T: int = 2) -> list[dict[str, np.ndarray]]:
    """n real observation windows (key -> (T, dim)) from consecutive demo steps."""
    out = []
    with h5py.File(demos, "r") as f:
        g = f["data/demo_0/obs"]
        for i in range(n):
            out.append({k: np.asarray(g[k][i * 3:i * 3 + T], np.float32) for k in KEYS})
    return out


def flat(window: dict[str, np.ndarray]) -> np.ndarray:
    return np.concatenate([window[k] for k in KEYS], axis=1)


def until(condition, timeout: float = 60.0, what: str = "the condition"):
    """Wait for an event: poll `condition()` until it is true (returns its value), an
    AssertionError naming `what` once `timeout` seconds pass. Tests order events by this,
    never by sleeping a fixed time."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"waited {timeout:g} s for {what}")
        time.sleep(0.01)


def running_jobs(srv: BackgroundServer) -> int:
    """Requests an in-process server's batcher is computing now (submitted, not yet answered,
    not waiting in its queue)."""
    b = srv.service.batcher
    with b._cond:
        return sum(b._inflight.values()) - b.depth


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def settings(bundle: Path, bundles_extra: tuple[Path, ...] = (), **kw) -> Settings:
    base = dict(bundles=[BundleRef(path=b) for b in (bundle, *bundles_extra)], host="127.0.0.1",
                http_port=0, grpc_port=0,
                max_wait_ms=0.0, log_level="warning", max_nfe=1000, backend="eager")
    return Settings(**{**base, **kw})


@contextlib.contextmanager
def running(bundle: Path, loader: Loader | None = None, ready: bool = True,
            bundles_extra: tuple[Path, ...] = (), **kw) -> Iterator[BackgroundServer]:
    srv = BackgroundServer(settings(bundle, tuple(bundles_extra), **kw), loader).start()
    try:
        if ready:
            srv.wait_ready()
        yield srv
    finally:
        srv.stop()


def stub(target: str):
    from ragdp_wire.v1 import policy_pb2_grpc
    channel = grpc.insecure_channel(target)
    return channel, policy_pb2_grpc.PolicyServiceStub(channel)
