"""The HTTP transport (FastAPI): /act, /v1/policies, /healthz, /readyz, /metrics."""

from __future__ import annotations

import hmac
import json
import math

from fastapi import FastAPI, Header, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from ragdp import __version__

from .errors import Code, ServiceError
from .schemas import ActRequestBody, ActResponseBody, ErrorBody, PolicyList
from .service import ActOutput, PolicyService

OPEN_PATHS = frozenset({"/healthz", "/readyz"})
ERRORS = {s: {"model": ErrorBody} for s in (401, 413, 422, 503, 504)}


def _error(status: int, code: str, detail: str, headers: dict | None = None) -> JSONResponse:
    return JSONResponse({"detail": detail, "code": code}, status, headers=headers)


def service_error(e: ServiceError) -> JSONResponse:
    headers = {"Retry-After": "1"} if e.code in (Code.RESOURCE_EXHAUSTED,
                                                 Code.UNAVAILABLE) else None
    return _error(e.code.http_status, e.code.label, e.message, headers)


def check_key(expected: str, authorization: str | None, x_api_key: str | None) -> bool:
    """`Authorization: Bearer <key>` or `x-api-key: <key>`, compared in constant time."""
    given = x_api_key
    if authorization and authorization.lower().startswith("bearer "):
        given = authorization[7:].strip()
    return given is not None and hmac.compare_digest(given.encode(), expected.encode())


class GuardMiddleware:
    """API key (everything but the health endpoints) and body-size limit, before routing."""

    def __init__(self, app: ASGIApp, api_key: str | None, max_body_bytes: int):
        self.app, self.api_key, self.limit = app, api_key, max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1")
                   for k, v in scope.get("headers", [])}
        if self.api_key and scope["path"] not in OPEN_PATHS and not check_key(
                self.api_key, headers.get("authorization"), headers.get("x-api-key")):
            return await _error(401, Code.UNAUTHENTICATED.label,
                                "missing or wrong API key: send 'Authorization: Bearer <key>' "
                                "or 'x-api-key: <key>'",
                                {"WWW-Authenticate": "Bearer"})(scope, receive, send)
        length = headers.get("content-length")
        if length is not None and length.isdigit() and int(length) > self.limit:
            return await self._too_large(scope, receive, send)
        # Bodies are small (observation windows): read the whole body here, up to the limit,
        # then hand it to the app in one piece.
        body = bytearray()
        more = True
        while more:
            msg = await receive()
            if msg["type"] != "http.request":       # the client went away
                return
            body += msg.get("body", b"")
            if len(body) > self.limit:
                return await self._too_large(scope, receive, send)
            more = msg.get("more_body", False)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if replayed:
                return await receive()
            replayed = True
            return {"type": "http.request", "body": bytes(body), "more_body": False}

        await self.app(scope, replay, send)

    async def _too_large(self, scope: Scope, receive: Receive, send: Send) -> None:
        await _error(413, "payload_too_large",
                     f"request body over the {self.limit}-byte limit")(scope, receive, send)


def _validation_message(errors: list[dict]) -> tuple[int, str]:
    if any(e.get("type") == "json_invalid" for e in errors):
        e = next(e for e in errors if e.get("type") == "json_invalid")
        return 400, f"malformed JSON body: {e.get('ctx', {}).get('error', e.get('msg'))}"
    parts = []
    for e in errors[:6]:
        loc = ".".join(str(p) for p in e.get("loc", ()) if p != "body")
        parts.append(f"{loc or 'body'}: {e.get('msg')}")
    more = f" (+{len(errors) - 6} more)" if len(errors) > 6 else ""
    return 422, "; ".join(parts) + more


def encode(out: ActOutput) -> dict:
    return {
        "policy": out.policy, "actions": out.actions.tolist(),
        "chunk": None if out.chunk is None else out.chunk.tolist(), "nfe": out.nfe,
        "seed": out.seed, "sampler": out.sampler, "base": out.base, "num_steps": out.num_steps,
        "leap_ratio": out.leap_ratio, "timing_ms": out.timing_ms, "retrieval": out.retrieval,
        "batch_size": out.batch_size}


def create_app(service: PolicyService) -> FastAPI:
    settings = service.settings
    app = FastAPI(title="ragdp policy server", version=__version__,
                  description="Diffusion Policies made fast with retrieval (RAGDP). Every "
                              "endpoint but /healthz and /readyz needs the API key when the "
                              "server has one.")
    app.add_middleware(GuardMiddleware, api_key=settings.api_key,
                       max_body_bytes=settings.max_body_bytes)

    @app.exception_handler(ServiceError)
    async def _on_service_error(_: Request, e: ServiceError) -> JSONResponse:
        return service_error(e)

    @app.exception_handler(RequestValidationError)
    async def _on_invalid(_: Request, e: RequestValidationError) -> JSONResponse:
        status, message = _validation_message(list(e.errors()))
        return _error(status, "malformed_json" if status == 400 else
                      Code.INVALID_ARGUMENT.label, message)

    @app.post("/act", response_model=ActResponseBody, responses=ERRORS,
              summary="One control step: observation window in, action sequence out")
    async def act(body: ActRequestBody,
                  x_request_timeout_ms: float | None = Header(None)) -> Response:
        if x_request_timeout_ms is not None and not (math.isfinite(x_request_timeout_ms)
                                                     and x_request_timeout_ms > 0):
            raise ServiceError(Code.INVALID_ARGUMENT,
                               "X-Request-Timeout-Ms must be a positive number of ms")
        out = await service.act(body.to_input(x_request_timeout_ms), "http")
        return Response(json.dumps(encode(out)), media_type="application/json")

    @app.get("/v1/policies", response_model=PolicyList, summary="The policies being served")
    async def policies() -> dict:
        return {"policies": service.policies()}

    @app.get("/healthz", summary="Liveness: the process answers")
    async def healthz() -> dict:
        return {"status": "alive", "state": service.state}

    @app.get("/readyz", summary="Readiness: 503 until every policy is loaded and warmed up",
             responses={503: {"model": ErrorBody}})
    async def readyz() -> JSONResponse:
        if service.ready:
            return JSONResponse({"status": "ready", "policies": service.registry.names()})
        detail = f"not ready: {service.state}" + (f" ({service.error})" if service.error else "")
        return _error(503, Code.UNAVAILABLE.label, detail)

    @app.get("/metrics", summary="Prometheus metrics")
    async def metrics() -> Response:
        return Response(service.metrics.render(), media_type=service.metrics.content_type)

    return app
