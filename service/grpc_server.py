"""The gRPC transport: ragdp.v1.PolicyService (Act, StreamAct, ListPolicies), the standard
grpc.health.v1 health service and server reflection, on grpc.aio in the server's event loop."""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import AsyncIterator, Awaitable, Callable

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from ragdp_wire.contract import (
    ERROR_CODE_KEY,
    REQUEST_ID_KEY,
    SAMPLING_FIELDS,
    SEED_LIMIT,
    ActRequest,
    PolicyList,
)
from ragdp_wire.v1 import policy_pb2 as pb
from ragdp_wire.v1 import policy_pb2_grpc as pb_grpc
from ragdp_wire.wire import WireError, from_message, to_message

from .errors import Code, ServiceError, bounded
from .front import caller, key_matches, lower_keys, missing_key, new_request_id, request_id_from
from .service import PolicyService

log = logging.getLogger("service.grpc")

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["PolicyService"].full_name
OPEN_SERVICES = (health.SERVICE_NAME,)


INHERITED = ("policy", *SAMPLING_FIELDS, "session")
"""What a StreamAct request leaves unset takes from the stream's first request."""


def inherit(first: ActRequest, req: ActRequest, index: int) -> ActRequest:
    """A StreamAct request's unset fields from the session's first request."""
    fields = {f: getattr(first, f) for f in INHERITED if getattr(req, f) is None}
    if req.seed is None and first.seed is not None:
        fields["seed"] = (first.seed + index) % SEED_LIMIT
    return dataclasses.replace(req, **fields)


def stream_session(req: ActRequest) -> ActRequest:
    """The first request of a StreamAct: the stream is a warm-start session of its own (a new
    episode), unless the request names one."""
    if req.session is not None:
        return req
    return dataclasses.replace(req, session=f"stream-{new_request_id()}", reset=True)


def peer_host(peer: str | None) -> str:
    """The address part of a gRPC peer ("ipv4:127.0.0.1:5123", "ipv6:[::1]:5123")."""
    if not peer:
        return ""
    kind, _, rest = peer.partition(":")
    if kind in ("ipv4", "ipv6"):
        return rest.rsplit(":", 1)[0].strip("[]")
    return peer


def _caller(context, authenticated: bool) -> str:
    """Who is asking, for the session store (service.front.caller): the authenticated key,
    not the metadata's text, at the peer's address."""
    return caller(authenticated, peer_host(context.peer()))


def _metadata_id(context) -> str:
    return request_id_from(lower_keys(context.invocation_metadata()).get(REQUEST_ID_KEY))


async def abort(context, code: Code, message: str, rid: str) -> None:
    """End the call with the code's gRPC status, the message (bounded) in its details and the
    trailing metadata ragdp-code and x-request-id."""
    context.set_trailing_metadata(((ERROR_CODE_KEY, code.label), (REQUEST_ID_KEY, rid)))
    await context.abort(grpc.StatusCode[code.grpc_name], bounded(message))


# -- the service ------------------------------------------------------------------------------
class PolicyServicer(pb_grpc.PolicyServiceServicer):
    """Every failure leaves as a gRPC status from the contract's Code table, with trailing
    metadata ragdp-code and x-request-id; nothing leaves as UNKNOWN."""

    def __init__(self, service: PolicyService):
        self.service = service
        self.authenticated = service.settings.api_key is not None

    async def _act(self, msg: pb.ActRequest, context, first: ActRequest | None = None,
                   index: int = 0, stream: bool = False) -> tuple[ActRequest, pb.ActResponse]:
        rid = _metadata_id(context)
        req = None
        try:
            try:
                req = from_message(msg, ActRequest)
            except (WireError, ValueError, OverflowError, MemoryError) as e:
                # an impossible tensor (e.g. shape [2**62, 2**62, 0] passes the size check
                # and numpy cannot make it): the client's fault, not a bug to log
                self.service.refused("grpc", Code.INVALID_ARGUMENT)
                raise ServiceError(Code.INVALID_ARGUMENT, str(e) if isinstance(e, WireError)
                                   else f"impossible tensor: {e}") from None
            if first is not None:
                req = inherit(first, req, index)
            elif stream:
                req = stream_session(req)
            out = await self.service.act(req, "grpc", rid, context.time_remaining(),
                                         caller=_caller(context, self.authenticated))
            return req, to_message(out)
        except ServiceError as e:
            await abort(context, e.code, e.message, rid)
        except grpc.aio.AbortError:
            raise
        except Exception as e:  # noqa: BLE001 - a bug: INTERNAL, logged, never UNKNOWN
            log.exception("request %s: unhandled %s", rid, type(e).__name__)
            self.service.refused("grpc", Code.INTERNAL, req)
            await abort(context, Code.INTERNAL, f"internal error ({type(e).__name__}); "
                        f"request {rid} is in the server log", rid)
        raise AssertionError("unreachable: abort raises")

    async def Act(self, request: pb.ActRequest, context) -> pb.ActResponse:
        return (await self._act(request, context))[1]

    async def StreamAct(self, request_iterator: AsyncIterator[pb.ActRequest],
                        context) -> AsyncIterator[pb.ActResponse]:
        first: ActRequest | None = None
        index = 0
        async for msg in request_iterator:
            req, reply = await self._act(msg, context, first, index, stream=True)
            first = first or dataclasses.replace(req, reset=False)
            yield reply
            index += 1

    async def ListPolicies(self, request, context) -> pb.ListPoliciesResponse:
        return to_message(PolicyList(self.service.policies()))


class ApiKeyInterceptor(grpc.aio.ServerInterceptor):
    """Metadata `authorization: Bearer <key>` or `x-api-key: <key>` on every service but
    health. A refused call ends like every other refusal (UNAUTHENTICATED with the trailing
    metadata ragdp-code and x-request-id) and is counted in the metrics as HTTP's is
    (`service.refused`)."""

    def __init__(self, api_key: str, service: PolicyService):
        self.api_key, self.service = api_key, service

    def _ok(self, metadata) -> bool:
        md = lower_keys(metadata)
        return key_matches(self.api_key, md.get("authorization"), md.get("x-api-key"))

    async def intercept_service(self, continuation: Callable[..., Awaitable],
                                details: grpc.HandlerCallDetails):
        handler = await continuation(details)
        if handler is None or details.method.lstrip("/").startswith(OPEN_SERVICES) \
                or self._ok(details.invocation_metadata):
            return handler
        return _deny(handler, self.service)


def _deny(handler: grpc.RpcMethodHandler, service: PolicyService) -> grpc.RpcMethodHandler:
    async def refuse(context) -> None:
        service.refused("grpc", Code.UNAUTHENTICATED)
        await abort(context, Code.UNAUTHENTICATED, missing_key(metadata=True),
                    _metadata_id(context))

    async def unary(_request, context):
        await refuse(context)

    async def stream(_request, context):
        await refuse(context)
        yield  # pragma: no cover - makes this an async generator

    kw = dict(request_deserializer=handler.request_deserializer,
              response_serializer=handler.response_serializer)
    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(stream, **kw)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(unary, **kw)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(stream, **kw)
    return grpc.unary_unary_rpc_method_handler(unary, **kw)


def server_credentials(s) -> grpc.ServerCredentials | None:
    """TLS credentials from the settings' certificate files (None without TLS); with a client
    CA, clients must present a certificate it signed."""
    if not s.tls:
        return None
    ca = s.tls_client_ca_file.read_bytes() if s.tls_client_ca_file else None
    return grpc.ssl_server_credentials(
        [(s.tls_key_file.read_bytes(), s.tls_cert_file.read_bytes())],
        root_certificates=ca, require_client_auth=ca is not None)


async def start_grpc(service: PolicyService, host: str, port: int) -> tuple[grpc.aio.Server, int]:
    """Start the gRPC server; returns it and the bound port. Health says NOT_SERVING until the
    service is ready."""
    s = service.settings
    interceptors = [ApiKeyInterceptor(s.api_key, service)] if s.api_key else []
    limit = s.max_body_bytes
    server = grpc.aio.server(interceptors=interceptors, options=[
        ("grpc.max_receive_message_length", limit), ("grpc.so_reuseport", 0)])
    pb_grpc.add_PolicyServiceServicer_to_server(PolicyServicer(service), server)
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server)

    async def set_health(ready: bool) -> None:
        status = health_pb2.HealthCheckResponse.SERVING if ready else \
            health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ("", SERVICE_NAME):
            await health_servicer.set(name, status)

    await set_health(service.ready)
    service.on_ready_change(set_health)
    address = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    credentials = server_credentials(s)
    bound = server.add_secure_port(address, credentials) if credentials else \
        server.add_insecure_port(address)
    if bound == 0:
        raise OSError(f"gRPC could not bind {address}")
    await server.start()
    return server, bound
