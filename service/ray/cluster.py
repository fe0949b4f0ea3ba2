"""Joining or starting a Ray cluster, and deploying (or removing) the two Serve applications:
"ragdp" (the policy replicas, HTTP route /) and "ragdp-grpc" (the gRPC front)."""

from __future__ import annotations

import logging
import os
import socket
import time

from ragdp.errors import ConfigError

from ..config import BundleRef, Settings
from . import APP, GRPC_APP, PROXY_CALLBACK, PROXY_CALLBACK_ENV
from .deployment import Scaling

log = logging.getLogger("service.ray")


def connect(address: str, num_cpus: int | None = None) -> None:
    """`local`: start a Ray cluster in this process (it ends with it); `auto`: join the one
    started on this machine with `ray start --head` (or RAY_ADDRESS); HOST:PORT: join that.
    The proxy's error middleware is named in the environment the local cluster inherits."""
    import ray
    if ray.is_initialized():
        return
    os.environ.setdefault(PROXY_CALLBACK_ENV, PROXY_CALLBACK)
    try:
        if address == "local":
            ray.init(address="local", num_cpus=num_cpus, include_dashboard=False,
                     logging_level=logging.WARNING)
        else:
            ray.init(address=address, logging_level=logging.WARNING)
    except ConnectionError as e:
        raise ConfigError(f"no Ray cluster at {address!r} ({e}): start one with `ray start "
                          f"--head`, or use --address local") from None


def absolute(settings: Settings) -> Settings:
    """Bundle and cache paths made absolute: replicas run in other processes (and
    directories)."""
    refs = [BundleRef(path=r.path.resolve(), name=r.name) for r in settings.bundle_refs]
    cache = settings.cache_dir.resolve() if settings.cache_dir is not None else None
    return settings.model_copy(update={"bundles": refs, "cache_dir": cache})


def _free_port(host: str) -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def with_ports(settings: Settings) -> Settings:
    """Port 0 picks a free port here (meaningful on a one-node cluster)."""
    ports = {k: _free_port(settings.host) for k in ("http_port", "grpc_port")
             if getattr(settings, k) == 0}
    return settings.model_copy(update=ports) if ports else settings


def deploy(settings: Settings, scaling: Scaling) -> None:
    """Start Serve (HTTP proxy on settings.host:http_port) and deploy both applications;
    returns once every replica is loaded and warmed up and the gRPC front listens. A
    deployment that cannot start raises RuntimeError with Serve's message."""
    from ray import serve

    from .deployment import policy_app
    from .grpc_front import front_app
    serve.start(
        proxy_location="EveryNode",
        http_options={"host": settings.host, "port": settings.http_port,
                      "keep_alive_timeout_s": max(1, round(settings.keep_alive_s))},
        controller_options={"runtime_env": {"env_vars": {PROXY_CALLBACK_ENV: PROXY_CALLBACK}}})
    t = time.perf_counter()
    serve.run(policy_app(settings, scaling), name=APP, route_prefix="/")
    log.info("policy replicas running (%.1f s)", time.perf_counter() - t)
    serve.run(front_app(settings, scaling.min_replicas), name=GRPC_APP, route_prefix=None)


def undeploy(stop_serve: bool, timeout_s: float = 60) -> None:
    """Remove both applications at once (each replica answers what it holds first)."""
    from ray import serve
    try:
        for name in (GRPC_APP, APP):
            serve.delete(name, _blocking=False)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and \
                {APP, GRPC_APP} & set(serve.status().applications):
            time.sleep(0.2)
        if stop_serve:
            serve.shutdown()
    except Exception as e:  # noqa: BLE001 - best effort on the way out
        log.warning("could not remove the deployment: %s", e)
