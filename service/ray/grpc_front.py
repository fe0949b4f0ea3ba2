"""The gRPC ingress of a Ray deployment: our own grpc.aio server, built by the same
`service.grpc_server.start_grpc` as `python -m service` (the same `ragdp.v1.PolicyService`
with Act, StreamAct and ListPolicies, grpc.health.v1, reflection, API key, message limit,
status codes and trailing metadata), over a `RemoteService` that sends each request to a
policy replica through a Serve handle (Serve's router picks the least-loaded replica).

Why not Serve's own gRPC proxy: a replica that dies mid-request comes out of it as INTERNAL
with no `ragdp-code`, which a client must not retry; the contract's errors would need their
trailing metadata rebuilt per call, and health and reflection would be Serve's. Here a
replica's death is UNAVAILABLE (retryable, not answered) and everything else is the plain
server's code path.

The front is a Serve deployment of its own (application "ragdp-grpc", one replica, no CPU,
on the head node), so Serve restarts it if its process dies."""

from __future__ import annotations

import asyncio
import contextlib
import logging

from ray import serve
from ray.exceptions import ActorUnavailableError, RayActorError, RayTaskError
from ray.serve.exceptions import BackPressureError, DeploymentUnavailableError

from ragdp_wire.contract import ActRequest, ActResponse, Code, PolicyInfo

from ..config import Settings
from ..errors import ServiceError
from ..grpc_server import start_grpc
from . import APP, DEPLOYMENT, FRONT
from .readiness import Readiness

log = logging.getLogger("service.ray.grpc")

_GONE = (RayActorError, ActorUnavailableError, DeploymentUnavailableError)


class RemoteService:
    """What `start_grpc` and `PolicyServicer` use of a `PolicyService` (settings, ready,
    on_ready_change, policies, refused, act), answered by the policy replicas."""

    def __init__(self, settings: Settings, handle, readiness: Readiness):
        self.settings, self.handle, self.readiness = settings, handle, readiness
        self._policies: list[PolicyInfo] = []
        readiness.on_change(self._on_ready)

    @property
    def ready(self) -> bool:
        return self.readiness.ready

    def on_ready_change(self, fn) -> None:
        self.readiness.on_change(fn)

    async def _on_ready(self, ready: bool) -> None:
        if ready and not self._policies:     # the same on every replica: ask once
            try:
                self._policies = await self.handle.policies.remote()
            except Exception as e:  # noqa: BLE001 - ListPolicies stays empty; asked again
                log.warning("could not list the policies: %s", e)
                self.readiness.ready = False          # so the next poll asks again

    def policies(self) -> list[PolicyInfo]:
        return self._policies

    def refused(self, transport: str, code: Code, req: ActRequest | None = None) -> None:
        self.handle.refused.remote(transport, code.label)     # counted by some replica

    async def act(self, req: ActRequest, transport: str, request_id: str | None = None,
                  timeout_s: float | None = None, **kw) -> ActResponse:
        """`kw`: what else PolicyService.act takes (the caller), passed on."""
        if self.readiness.running == 0:
            raise ServiceError(Code.UNAVAILABLE, f"not ready: {self.readiness.detail}")
        call = self.handle.act.remote(req, transport, request_id, timeout_s, kw)
        try:
            kind, *rest = await call
        except asyncio.CancelledError:       # the client went away: drop it if still queued
            call.cancel()
            raise
        except BackPressureError as e:
            raise ServiceError(Code.RESOURCE_EXHAUSTED, f"the deployment is at capacity "
                                                        f"({e}); retry later") from None
        except _GONE as e:
            raise _replica_gone(e) from None
        except RayTaskError as e:
            if isinstance(e.cause, _GONE):
                raise _replica_gone(e.cause) from None
            log.error("request %s: %s", request_id, e)
            raise ServiceError(Code.INTERNAL, f"internal error; request {request_id} is in "
                                              f"the server log") from None
        if kind == "ok":
            return rest[0]
        label, message = rest
        raise ServiceError(Code.from_label(label) or Code.INTERNAL, message)


def _replica_gone(e: BaseException) -> ServiceError:
    return ServiceError(Code.UNAVAILABLE, f"the replica holding this request stopped before "
                                          f"answering ({type(e).__name__}): not answered; retry")


class GrpcFront:
    async def __init__(self, settings: Settings, min_replicas: int):
        logging.getLogger("service").setLevel(settings.log_level.upper())
        self.settings = settings
        self.readiness = Readiness(min_replicas)
        handle = serve.get_deployment_handle(DEPLOYMENT, app_name=APP)
        self.service = RemoteService(settings, handle, self.readiness)
        self.server, self.port = await start_grpc(self.service, settings.host,
                                                  settings.grpc_port)
        await self.readiness.poll_once()
        self._poll = asyncio.create_task(self.readiness.run())
        log.info("gRPC front on %s:%d", settings.host, self.port)

    def grpc_port(self) -> int:
        return self.port

    async def __del__(self):
        if hasattr(self, "_poll"):
            self._poll.cancel()
        if hasattr(self, "server"):
            with contextlib.suppress(Exception):
                await self.server.stop(self.settings.shutdown_grace_s)


HEAD_NODE = "node:__internal_head__"     # Ray's resource that only the head node has


def front_app(settings: Settings, min_replicas: int):
    return serve.deployment(GrpcFront, name=FRONT, num_replicas=1, max_ongoing_requests=8,
                            ray_actor_options={"num_cpus": 0, "resources": {HEAD_NODE: 0.001}},
                            health_check_period_s=2, graceful_shutdown_wait_loop_s=0.5,
                            graceful_shutdown_timeout_s=settings.shutdown_grace_s + 5) \
        .bind(settings, min_replicas)
