"""The policy replicas: a Ray Serve deployment whose every replica is one `PolicyService` (its
own runtime, batching, queue and metrics), loaded and warmed up in the replica's constructor,
serving the same FastAPI app as `python -m service` behind Serve's HTTP proxy, and `act` /
`policies` for the gRPC front (service.ray.grpc_front) through a Serve handle."""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass

from ray import serve
from starlette.types import Receive, Scope, Send

from ragdp_wire.contract import REQUEST_ID_KEY, ActRequest, ActResponse, Code, PolicyInfo

from ..config import Settings
from ..errors import ServiceError
from ..front import request_id_from
from ..http import create_app
from ..service import PolicyService
from . import APP, DEPLOYMENT, GRPC_APP
from .proxy import error_messages
from .readiness import Readiness

log = logging.getLogger("service.ray")


@dataclass(frozen=True)
class Scaling:
    """A fixed number of replicas, or autoscaling between min and max."""
    replicas: int = 1
    autoscale: tuple[int, int] | None = None
    replica_cpus: float = 1.0

    @property
    def min_replicas(self) -> int:
        return self.autoscale[0] if self.autoscale else self.replicas

    def options(self, settings: Settings) -> dict:
        """Serve deployment options. A replica takes as many requests as its own queue and
        batches hold, so its runtime (not Serve's router) refuses the excess with the
        contract's RESOURCE_EXHAUSTED."""
        opts: dict = {
            "max_ongoing_requests": settings.queue_size + settings.max_batch * settings.workers,
            "ray_actor_options": {"num_cpus": self.replica_cpus},
            "graceful_shutdown_timeout_s": settings.shutdown_grace_s + 5,
            "graceful_shutdown_wait_loop_s": 0.5,
            "health_check_period_s": 2, "health_check_timeout_s": 30}
        if self.autoscale:
            lo, hi = self.autoscale
            opts["autoscaling_config"] = {
                "min_replicas": lo, "initial_replicas": lo, "max_replicas": hi,
                # a replica is busy enough to add another when half a batch waits on average
                "target_ongoing_requests": max(2, settings.max_batch // 2)}
        else:
            opts["num_replicas"] = self.replicas
        return opts


class ReplicaApp:
    """The FastAPI app of `python -m service`, with /readyz answering for the deployment:
    503 until the minimum number of replicas is running (service.ray.readiness)."""

    def __init__(self, app, service: PolicyService, readiness: Readiness):
        self.app, self.service, self.readiness = app, service, readiness

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["path"] == "/readyz" and self.service.ready:
            await self.readiness.refresh(max_age_s=1.0)
        if scope["type"] == "http" and scope["path"] == "/readyz" and self.service.ready \
                and not self.readiness.ready:
            rid = request_id_from(next((v.decode("latin-1") for k, v in scope.get("headers", [])
                                   if k.lower() == REQUEST_ID_KEY.encode()), None))
            for m in error_messages(Code.UNAVAILABLE, f"not ready: {self.readiness.detail}",
                                    rid):
                await send(m)
            return
        await self.app(scope, receive, send)


@serve.ingress()
class PolicyReplica:
    async def __init__(self, settings: Settings, min_replicas: int):
        logging.getLogger("service").setLevel(settings.log_level.upper())
        self.service = PolicyService(settings)
        await self.service.load()
        if not self.service.ready:
            # Serve retries the constructor, then reports the deployment as failed
            raise RuntimeError(f"loading the policies failed: {self.service.error}")
        self.readiness = Readiness(min_replicas)      # asked by /readyz (ReplicaApp)
        # an admin call would reach one replica and grow only its index
        self.service.admin.refuse = (
            "admin calls are off in a Ray Serve deployment (each replica holds its own index, "
            "and a call reaches one): grow the bundle with `python -m ragdp.kb build --extend` "
            "and redeploy")

    def __serve_build_asgi_app__(self):
        return ReplicaApp(create_app(self.service), self.service, self.readiness)

    async def act(self, req: ActRequest, transport: str, request_id: str | None,
                  timeout_s: float | None, kw: dict | None = None) -> tuple:
        """For the gRPC front: ("ok", ActResponse) or ("error", code label, message)."""
        try:
            out: ActResponse = await self.service.act(req, transport, request_id, timeout_s,
                                                      **(kw or {}))
        except ServiceError as e:
            return "error", e.code.label, e.message
        return "ok", out

    def refused(self, transport: str, label: str) -> None:
        """Count a request the front refused before it reached a replica."""
        code = Code.from_label(label)
        if code is not None:
            self.service.refused(transport, code)

    def policies(self) -> list[PolicyInfo]:
        return self.service.policies()

    def check_health(self) -> None:
        if self.service.state == "failed":
            raise RuntimeError(f"the policy service failed: {self.service.error}")

    async def __del__(self):
        """Serve's graceful stop: every queued request is answered before the replica exits."""
        with contextlib.suppress(Exception):
            await self.service.close()


def policy_app(settings: Settings, scaling: Scaling):
    return serve.deployment(PolicyReplica, name=DEPLOYMENT, **scaling.options(settings)) \
        .bind(settings, scaling.min_replicas)


__all__ = ["APP", "GRPC_APP", "PolicyReplica", "ReplicaApp", "Scaling", "policy_app"]
