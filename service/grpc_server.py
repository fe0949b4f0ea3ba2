"""The gRPC transport: ragdp.v1.PolicyService (Act, StreamAct, ListPolicies), the standard
grpc.health.v1 health service and server reflection, on grpc.aio in the server's event loop."""

from __future__ import annotations

import dataclasses
import hmac
import math
from collections.abc import AsyncIterator, Awaitable, Callable

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from proto.ragdp.v1 import policy_pb2 as pb
from proto.ragdp.v1 import policy_pb2_grpc as pb_grpc

from .errors import ServiceError, invalid
from .requests import ActInput
from .service import ActOutput, PolicyService

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["PolicyService"].full_name
OPEN_SERVICES = (health.SERVICE_NAME,)


# -- wire <-> ActInput / ActOutput ------------------------------------------------------------
def tensor_to_array(t: pb.Tensor, what: str) -> np.ndarray:
    shape = tuple(int(s) for s in t.shape)
    if any(s < 0 for s in shape):
        raise invalid(f"{what}: negative dimension in shape {list(shape)}")
    if math.prod(shape) != len(t.data):
        raise invalid(f"{what}: shape {list(shape)} needs {math.prod(shape)} values, "
                      f"got {len(t.data)}")
    return np.asarray(t.data, dtype=np.float32).reshape(shape)


def array_to_tensor(a: np.ndarray) -> pb.Tensor:
    a = np.ascontiguousarray(a, dtype=np.float32)
    return pb.Tensor(shape=list(a.shape), data=a.ravel().tolist())


def decode(req: pb.ActRequest, timeout_s: float | None) -> ActInput:
    form = req.WhichOneof("observation")
    if form == "flat":
        obs = tensor_to_array(req.flat, "observation.flat")
    elif form == "keyed":
        obs = {k: tensor_to_array(v, f"observation.keyed[{k!r}]")
               for k, v in req.keyed.keys.items()}
    else:
        raise invalid("observation: required (set `flat` or `keyed`)")
    opt = lambda name: getattr(req, name) if req.HasField(name) else None
    return ActInput(observation=obs, policy=req.policy or None, sampler=opt("sampler"),
                    num_steps=opt("num_steps"), leap_ratio=opt("leap_ratio"), base=opt("base"),
                    seed=opt("seed"), return_chunk=req.return_chunk, timeout_s=timeout_s)


def encode(out: ActOutput) -> pb.ActResponse:
    t = out.timing_ms
    msg = pb.ActResponse(
        policy=out.policy, actions=array_to_tensor(out.actions), nfe=out.nfe, seed=out.seed,
        sampler=out.sampler, base=out.base, num_steps=out.num_steps, leap_ratio=out.leap_ratio,
        timing=pb.Timing(queue_ms=t["queue"], retrieve_ms=t["retrieve"],
                         denoise_ms=t["denoise"], total_ms=t["total"]),
        batch_size=out.batch_size)
    if out.chunk is not None:
        msg.chunk.CopyFrom(array_to_tensor(out.chunk))
    if out.retrieval is not None:
        msg.retrieval.CopyFrom(pb.Retrieval(**out.retrieval))
    return msg


def policy_info(d: dict) -> pb.PolicyInfo:
    return pb.PolicyInfo(
        name=d["name"], task=d["task"], model=d["model"], observation_keys=d["observation_keys"],
        observation_dims=d["observation_dims"], obs_dim=d["obs_dim"],
        action_dim=d["action_dim"], n_obs_steps=d["n_obs_steps"], horizon=d["horizon"],
        n_action_steps=d["n_action_steps"], samplers=d["samplers"], max_steps=d["max_steps"],
        defaults=pb.SamplerDefaults(**d["defaults"]),
        knowledge_base_entries=d["knowledge_base_entries"], bundle=d["bundle"],
        fingerprint=d["fingerprint"])


def inherit(first: ActInput, inp: ActInput, index: int) -> ActInput:
    """A StreamAct request's unset fields from the session's first request."""
    fields = {f: getattr(first, f) for f in ("policy", "sampler", "num_steps", "leap_ratio",
                                             "base") if getattr(inp, f) is None}
    if inp.seed is None and first.seed is not None:
        fields["seed"] = (first.seed + index) % (1 << 64)
    return dataclasses.replace(inp, **fields)


# -- the service ------------------------------------------------------------------------------
class PolicyServicer(pb_grpc.PolicyServiceServicer):
    def __init__(self, service: PolicyService):
        self.service = service

    async def _act(self, inp: ActInput, context: grpc.aio.ServicerContext) -> ActOutput:
        try:
            return await self.service.act(inp, "grpc")
        except ServiceError as e:
            await context.abort(grpc.StatusCode[e.code.grpc_name], e.message)
            raise  # unreachable: abort raises

    async def _decode(self, req: pb.ActRequest, context) -> ActInput:
        try:
            return decode(req, context.time_remaining())
        except ServiceError as e:
            self.service.metrics.request("unknown", "invalid", "grpc", e.code.label)
            await context.abort(grpc.StatusCode[e.code.grpc_name], e.message)
            raise

    async def Act(self, request: pb.ActRequest, context) -> pb.ActResponse:
        return encode(await self._act(await self._decode(request, context), context))

    async def StreamAct(self, request_iterator: AsyncIterator[pb.ActRequest],
                        context) -> AsyncIterator[pb.ActResponse]:
        first: ActInput | None = None
        index = 0
        async for req in request_iterator:
            inp = await self._decode(req, context)
            if first is None:
                first = inp
            else:
                inp = inherit(first, inp, index)
            yield encode(await self._act(inp, context))
            index += 1

    async def ListPolicies(self, request, context) -> pb.ListPoliciesResponse:
        return pb.ListPoliciesResponse(policies=[policy_info(d) for d in
                                                 self.service.policies()])


class ApiKeyInterceptor(grpc.aio.ServerInterceptor):
    """Metadata `authorization: Bearer <key>` or `x-api-key: <key>` on every service but
    health."""

    def __init__(self, api_key: str):
        self.api_key = api_key.encode()

    def _ok(self, metadata) -> bool:
        md = {k.lower(): v for k, v in (metadata or ())}
        given = md.get("x-api-key")
        auth = md.get("authorization")
        if isinstance(auth, str) and auth.lower().startswith("bearer "):
            given = auth[7:].strip()
        return isinstance(given, str) and hmac.compare_digest(given.encode(), self.api_key)

    async def intercept_service(self, continuation: Callable[..., Awaitable],
                                details: grpc.HandlerCallDetails):
        handler = await continuation(details)
        if handler is None or details.method.lstrip("/").startswith(OPEN_SERVICES) \
                or self._ok(details.invocation_metadata):
            return handler
        return _deny(handler)


def _deny(handler: grpc.RpcMethodHandler) -> grpc.RpcMethodHandler:
    message = "missing or wrong API key: send metadata 'authorization: Bearer <key>' or 'x-api-key'"

    async def abort(_request, context):
        await context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

    async def abort_stream(_request, context):
        await context.abort(grpc.StatusCode.UNAUTHENTICATED, message)
        yield  # pragma: no cover - makes this an async generator

    kw = dict(request_deserializer=handler.request_deserializer,
              response_serializer=handler.response_serializer)
    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(abort_stream, **kw)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(abort, **kw)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(abort_stream, **kw)
    return grpc.unary_unary_rpc_method_handler(abort, **kw)


async def start_grpc(service: PolicyService, host: str, port: int) -> tuple[grpc.aio.Server, int]:
    """Start the gRPC server; returns it and the bound port. Health says NOT_SERVING until the
    service is ready."""
    s = service.settings
    interceptors = [ApiKeyInterceptor(s.api_key)] if s.api_key else []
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
    bound = server.add_insecure_port(address)
    if bound == 0:
        raise OSError(f"gRPC could not bind {address}")
    await server.start()
    return server, bound
