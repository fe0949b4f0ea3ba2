"""Talking to a ragdp server: one `PolicyClient` interface over HTTP (httpx) and gRPC.

`connect("http://127.0.0.1:8000")` or `connect("grpc://127.0.0.1:50051")`. Every call has a
timeout; connection errors, 5xx / UNAVAILABLE / RESOURCE_EXHAUSTED and timeouts are retried
with exponential backoff; a request the server rejects (4xx / INVALID_ARGUMENT, ...) raises
`RequestRejected` at once, since sending it again cannot help.
"""

from __future__ import annotations

import random
import time
from dataclasses import dataclass, field
from typing import Any, Callable, TypeVar
from urllib.parse import urlparse

import numpy as np

T = TypeVar("T")


class RequestRejected(Exception):
    """The server answered that this request is wrong (not worth retrying)."""


class ServerUnavailable(Exception):
    """The server could not be reached or kept failing after every retry."""


@dataclass
class ActParams:
    policy: str | None = None
    sampler: str | None = None
    num_steps: int | None = None
    leap_ratio: float | None = None
    base: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if v is not None}


@dataclass
class ActReply:
    actions: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)


@dataclass
class RetryPolicy:
    attempts: int = 4              # first try + 3 retries
    backoff_s: float = 0.25        # doubled after every failure, with jitter
    max_backoff_s: float = 4.0

    def run(self, fn: Callable[[], T], retryable: Callable[[Exception], bool]) -> T:
        delay = self.backoff_s
        for attempt in range(self.attempts):
            try:
                return fn()
            except Exception as e:  # noqa: BLE001
                if not retryable(e):
                    raise
                if attempt == self.attempts - 1:
                    raise ServerUnavailable(f"{type(e).__name__}: {e} "
                                            f"(after {self.attempts} attempts)") from e
                time.sleep(min(self.max_backoff_s, delay) * (0.5 + random.random()))
                delay *= 2
        raise AssertionError("unreachable")


class HttpClient:
    def __init__(self, url: str, api_key: str | None = None, timeout_s: float = 30.0,
                 retry: RetryPolicy = RetryPolicy()):
        import httpx
        self._httpx = httpx
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.client = httpx.Client(base_url=url.rstrip("/"), timeout=timeout_s, headers=headers)
        self.retry = retry

    def _retryable(self, e: Exception) -> bool:
        httpx = self._httpx
        if isinstance(e, httpx.HTTPStatusError):
            return e.response.status_code >= 500
        return isinstance(e, (httpx.TransportError,))

    def _request(self, method: str, path: str, **kw) -> dict:
        def once():
            r = self.client.request(method, path, **kw)
            if r.status_code >= 400:
                try:
                    detail = r.json().get("detail", r.text)
                except ValueError:
                    detail = r.text
                if r.status_code < 500:
                    raise RequestRejected(f"HTTP {r.status_code}: {detail}")
                raise self._httpx.HTTPStatusError(f"HTTP {r.status_code}: {detail}",
                                                  request=r.request, response=r)
            return r.json()
        return self.retry.run(once, self._retryable)

    def policies(self) -> list[dict]:
        return self._request("GET", "/v1/policies")["policies"]

    def act(self, observation: np.ndarray, params: ActParams, seed: int | None) -> ActReply:
        body = {"observation": np.asarray(observation, dtype=np.float32).tolist(),
                **params.as_dict()}
        if seed is not None:
            body["seed"] = int(seed)
        r = self._request("POST", "/act", json=body)
        info = {k: r[k] for k in ("nfe", "seed", "timing_ms", "retrieval", "batch_size",
                                  "sampler", "num_steps", "leap_ratio") if k in r}
        return ActReply(np.asarray(r["actions"], dtype=np.float64), info)

    def close(self) -> None:
        self.client.close()


class GrpcClient:
    def __init__(self, target: str, api_key: str | None = None, timeout_s: float = 30.0,
                 retry: RetryPolicy = RetryPolicy()):
        import grpc

        from proto.ragdp.v1 import policy_pb2, policy_pb2_grpc
        self._grpc, self._pb = grpc, policy_pb2
        self.channel = grpc.insecure_channel(target)
        self.stub = policy_pb2_grpc.PolicyServiceStub(self.channel)
        self.metadata = (("authorization", f"Bearer {api_key}"),) if api_key else ()
        self.timeout_s, self.retry = timeout_s, retry

    def _retryable(self, e: Exception) -> bool:
        code = e.code() if isinstance(e, self._grpc.RpcError) else None
        C = self._grpc.StatusCode
        return code in (C.UNAVAILABLE, C.RESOURCE_EXHAUSTED, C.DEADLINE_EXCEEDED, C.INTERNAL,
                        C.UNKNOWN, C.ABORTED)

    def _call(self, method, request):
        def once():
            try:
                return method(request, timeout=self.timeout_s, metadata=self.metadata)
            except self._grpc.RpcError as e:
                if not self._retryable(e):
                    raise RequestRejected(f"gRPC {e.code().name}: {e.details()}") from None
                raise
        return self.retry.run(once, self._retryable)

    def policies(self) -> list[dict]:
        from google.protobuf.json_format import MessageToDict
        r = self._call(self.stub.ListPolicies, self._pb.ListPoliciesRequest())
        return [MessageToDict(p, preserving_proto_field_name=True,
                              always_print_fields_with_no_presence=True) for p in r.policies]

    def act(self, observation: np.ndarray, params: ActParams, seed: int | None) -> ActReply:
        obs = np.asarray(observation, dtype=np.float32)
        req = self._pb.ActRequest(flat=self._pb.Tensor(shape=list(obs.shape),
                                                       data=obs.reshape(-1).tolist()),
                                  **params.as_dict())
        if seed is not None:
            req.seed = int(seed)
        r = self._call(self.stub.Act, req)
        actions = np.asarray(r.actions.data, dtype=np.float64).reshape(tuple(r.actions.shape))
        info = {"nfe": r.nfe, "seed": r.seed, "batch_size": r.batch_size,
                "sampler": r.sampler, "num_steps": r.num_steps, "leap_ratio": r.leap_ratio,
                "timing_ms": {"queue": r.timing.queue_ms, "retrieve": r.timing.retrieve_ms,
                              "denoise": r.timing.denoise_ms, "total": r.timing.total_ms},
                "retrieval": ({"distance": r.retrieval.distance, "demo": r.retrieval.demo,
                               "step": r.retrieval.step} if r.HasField("retrieval") else None)}
        return ActReply(actions, info)

    def close(self) -> None:
        self.channel.close()


PolicyClient = HttpClient | GrpcClient


def connect(server: str, api_key: str | None = None, timeout_s: float = 30.0,
            retry: RetryPolicy = RetryPolicy()) -> PolicyClient:
    u = urlparse(server)
    if u.scheme in ("http", "https"):
        return HttpClient(server, api_key, timeout_s, retry)
    if u.scheme == "grpc":
        return GrpcClient(u.netloc, api_key, timeout_s, retry)
    raise ValueError(f"server must be http://HOST:PORT or grpc://HOST:PORT, got {server!r}")
