"""The gRPC transport: ragdp.v1.PolicyService (Act, StreamAct, ListPolicies), the standard
grpc.health.v1 health service and server reflection, on grpc.aio in the server's event loop."""

from __future__ import annotations

import dataclasses
import inspect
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

from .errors import Code, RateLimitedLog, ServiceError, bounded
from .front import caller, key_matches, lower_keys, missing_key, new_request_id, request_id_from
from .service import PolicyService

log = logging.getLogger("service.grpc")

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["PolicyService"].full_name
OPEN_SERVICES = (health.SERVICE_NAME,)


CORE_LIMIT_FACTOR = 2
"""gRPC's own receive limit, in multiples of the server's message limit (FrontInterceptor)."""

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


async def abort(context, code: Code, message: str, rid: str, service=None) -> None:
    """End the call with the code's gRPC status, the message (bounded) in its details and the
    trailing metadata ragdp-code and x-request-id; with a `service` that paces refusals
    (PolicyService.pace), after the wait the peer's recent refusals call for."""
    pace = getattr(service, "pace", None)
    if pace is not None:
        await pace(code, peer_host(context.peer()))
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
            await abort(context, e.code, e.message, rid, self.service)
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


class _Refused:
    """What a request's bytes deserialise to when they are refused before parsing (over the
    size limit) or do not parse."""

    def __init__(self, code: Code, detail: str, log: bool = False):
        self.code, self.detail, self.log = code, detail, log


def _safe(deserializer: Callable[[bytes], object] | None,
          limit: int) -> Callable[[bytes], object] | None:
    """`deserializer` that returns `_Refused` instead of raising (gRPC would log a traceback
    per message and answer UNKNOWN), and for a message over `limit` bytes without parsing it."""
    if deserializer is None:
        return None

    def parse(raw: bytes) -> object:
        if len(raw) > limit:
            return _Refused(Code.PAYLOAD_TOO_LARGE, f"message of {len(raw)} bytes, over the "
                            f"{limit}-byte limit")
        try:
            return deserializer(raw)
        except Exception as e:  # noqa: BLE001 - DecodeError, or whatever a parser raises
            return _Refused(Code.INVALID_ARGUMENT, f"the request is not a valid protobuf "
                            f"message for this method ({type(e).__name__})", log=True)
    return parse


class FrontInterceptor(grpc.aio.ServerInterceptor):
    """In front of every method, ours and the health and reflection services':

    - the API key (when the server has one: metadata `authorization: Bearer <key>` or
      `x-api-key: <key>`), on every service but health, checked before the message is
      deserialised: a refused call's bytes are never parsed;
    - a message that does not parse is INVALID_ARGUMENT (`invalid_argument`) with one log line
      per 10 s at most, not gRPC's UNKNOWN and a traceback per message; one over the message
      limit is RESOURCE_EXHAUSTED (`payload_too_large`). gRPC's own receive limit is set to
      twice ours (`CORE_LIMIT_FACTOR`) so that such a message reaches this check and gets the
      trailing metadata; past that, gRPC refuses it itself, without them.

    A refusal ends like every other (the status with trailing metadata ragdp-code and
    x-request-id) and is counted in the metrics as HTTP's are (`service.refused`)."""

    def __init__(self, service: PolicyService, api_key: str | None, limit: int):
        self.api_key, self.service, self.limit = api_key, service, limit
        self.malformed_log = RateLimitedLog(log, every_s=10.0)

    def _ok(self, metadata) -> bool:
        md = lower_keys(metadata)
        return key_matches(self.api_key, md.get("authorization"), md.get("x-api-key"))

    async def intercept_service(self, continuation: Callable[..., Awaitable],
                                details: grpc.HandlerCallDetails):
        handler = await continuation(details)
        if handler is None:
            return None
        if self.api_key is not None and not details.method.lstrip("/").startswith(
                OPEN_SERVICES) and not self._ok(details.invocation_metadata):
            return _replace(handler, _deny(self.service), None)
        return _replace(handler, _checked(self, details.method),
                        _safe(handler.request_deserializer, self.limit))

    async def refuse(self, context, method: str, refused: _Refused) -> None:
        self.service.refused("grpc", refused.code)
        if refused.log:
            self.malformed_log.warning("%s from %s: %s", method, context.peer(), refused.detail)
        await abort(context, refused.code, f"{method}: {refused.detail}", _metadata_id(context),
                    self.service)


def _deny(service: PolicyService) -> Callable:
    async def refuse(context) -> None:
        service.refused("grpc", Code.UNAUTHENTICATED)
        await abort(context, Code.UNAUTHENTICATED, missing_key(metadata=True),
                    _metadata_id(context), service)
    return lambda handler: _refusing(refuse, handler.response_streaming)


def _refusing(refuse: Callable, streaming: bool) -> Callable:
    if not streaming:
        async def unary(_request, context):
            await refuse(context)
        return unary

    async def stream(_request, context):
        await refuse(context)
        yield  # pragma: no cover - makes this an async generator
    return stream


def _checked(front: FrontInterceptor, method: str) -> Callable:
    """The behaviour wrapped so that a `_Refused` request (or streamed message) is refused."""
    def wrap(handler: grpc.RpcMethodHandler) -> Callable:
        behavior = getattr(handler, _KINDS[_kind(handler)][0])

        async def requests(iterator, context):
            async for m in iterator:
                if isinstance(m, _Refused):
                    await front.refuse(context, method, m)
                yield m

        if handler.request_streaming:
            if handler.response_streaming:
                return _streaming(behavior, lambda it, context: requests(it, context))

            async def stream_unary(iterator, context):
                return await behavior(requests(iterator, context), context)
            return stream_unary
        if handler.response_streaming:
            async def checked(request, context):
                if isinstance(request, _Refused):
                    await front.refuse(context, method, request)
                return request
            return _streaming(behavior, checked)

        async def unary_unary(request, context):
            if isinstance(request, _Refused):
                await front.refuse(context, method, request)
            return await behavior(request, context)
        return unary_unary
    return wrap


def _streaming(behavior: Callable, first: Callable) -> Callable:
    """A response-streaming behaviour (an async generator, or a coroutine that writes with
    context.write) run on `first(request, context)` (awaited, or a wrapped request iterator)."""
    wrap_iterator = not inspect.iscoroutinefunction(first)

    async def prepare(request, context):
        return first(request, context) if wrap_iterator else await first(request, context)

    if inspect.isasyncgenfunction(behavior):
        async def generator(request, context):
            async for r in behavior(await prepare(request, context), context):
                yield r
        return generator

    async def writer(request, context):
        return await behavior(await prepare(request, context), context)
    return writer


_KINDS = {(False, False): ("unary_unary", grpc.unary_unary_rpc_method_handler),
          (False, True): ("unary_stream", grpc.unary_stream_rpc_method_handler),
          (True, False): ("stream_unary", grpc.stream_unary_rpc_method_handler),
          (True, True): ("stream_stream", grpc.stream_stream_rpc_method_handler)}


def _kind(handler: grpc.RpcMethodHandler) -> tuple[bool, bool]:
    return bool(handler.request_streaming), bool(handler.response_streaming)


def _replace(handler: grpc.RpcMethodHandler, behavior: Callable,
             deserializer: Callable | None) -> grpc.RpcMethodHandler:
    """`handler` with `behavior(handler)` as its behaviour and the given request deserialiser."""
    make = _KINDS[_kind(handler)][1]
    return make(behavior(handler), request_deserializer=deserializer,
                response_serializer=handler.response_serializer)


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
    limit = s.max_body_bytes
    interceptors = [FrontInterceptor(service, s.api_key, limit)]
    server = grpc.aio.server(interceptors=interceptors, options=[
        ("grpc.max_receive_message_length", CORE_LIMIT_FACTOR * limit),
        ("grpc.so_reuseport", 0)])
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
