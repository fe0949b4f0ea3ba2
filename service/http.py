"""The HTTP transport (FastAPI): /act, /v1/policies, /healthz, /readyz, /metrics.

Bodies follow the contract (ragdp_wire/contract.py) through strict models built from it
(service/schemas.py). /act parses its body with pydantic-core's JSON parser and answers with
orjson, skipping FastAPI's generic body handling; every error, including the ones raised
before routing (size, key, timeouts, unknown paths) or by a bug, is `{"detail", "code",
"request_id"}` JSON with the contract's status, and is counted in the metrics.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Mapping

import orjson
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from ragdp import __version__
from ragdp_wire import contract as c

from .admin import busy
from .connections import jittered
from .errors import Code, ServiceError
from .front import caller, error_body, error_headers, key_matches, missing_key, request_id_from
from .schemas import (
    ActRequestModel,
    ActResponseModel,
    AddDemonstrationsModel,
    ErrorModel,
    KnowledgeBaseUpdateModel,
    PolicyListModel,
    validation_error,
)
from .service import PolicyService

log = logging.getLogger("service.http")

OPEN_PATHS = frozenset({"/healthz", "/readyz"})
ADMIN_PREFIX = "/v1/admin/"          # authenticated by the admin key, not the API key
ERROR_STATUSES = sorted({code.http_status for code in Code})
REQUEST_ID = "ragdp.request_id"          # where the middleware puts the id in the ASGI scope
CALLER = "ragdp.caller"                  # and who is asking (caller_of)

_STATUS_CODE = {413: Code.PAYLOAD_TOO_LARGE, 404: Code.NOT_FOUND, 405: Code.METHOD_NOT_ALLOWED}


def _error(code: Code, detail: str, request_id: str | None = None,
           status: int | None = None, headers: Mapping[str, str] | None = None) -> Response:
    return Response(error_body(code, detail, request_id), status or code.http_status,
                    headers=error_headers(code, request_id, headers),
                    media_type="application/json")


def _request_id(scope: Scope) -> str:
    return scope.get(REQUEST_ID) or ""


def _host(scope: Scope) -> str | None:
    client = scope.get("client")
    return client[0] if client else None


def caller_of(scope: Scope, authenticated: bool) -> str:
    """Who is asking, for the session store (service.front.caller): the authenticated key at
    the client's address."""
    client = scope.get("client")
    return caller(authenticated, client[0] if client else None)


class GuardMiddleware:
    """Before routing: the request id, the API key (everything but the health endpoints), the
    body-size limit and the body-read timeout. The whole body is read here and handed to the
    app in one piece."""

    def __init__(self, app: ASGIApp, service: PolicyService):
        s = service.settings
        self.app, self.service = app, service
        self.api_key, self.limit, self.body_timeout = s.api_key, s.max_body_bytes, s.body_timeout_s
        self.admin_key, self.admin_limit = s.admin_key, s.max_admin_body_bytes
        self.admin_body_timeout = s.admin_body_timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1")
                   for k, v in scope.get("headers", [])}
        rid = scope[REQUEST_ID] = request_id_from(headers.get("x-request-id"))
        host = _host(scope)
        admin = scope["path"].startswith(ADMIN_PREFIX)
        if admin and not (self.admin_key and key_matches(
                self.admin_key, headers.get("authorization"), headers.get("x-admin-key"))):
            self.service.refused("http", Code.PERMISSION_DENIED)
            await self.service.pace(Code.PERMISSION_DENIED, host)
            return await _error(Code.PERMISSION_DENIED, (
                "missing or wrong admin key: send 'Authorization: Bearer <admin key>' or "
                "'x-admin-key: <admin key>'") if self.admin_key else (
                "admin calls are off: the server has no admin key (set RAGDP_ADMIN_KEY)"),
                rid)(scope, receive, send)
        if admin and self.service.admin.full:        # before its body is read and held
            self.service.refused("http", Code.RESOURCE_EXHAUSTED)
            return await _error(Code.RESOURCE_EXHAUSTED, busy().message, rid,
                                headers={"Connection": "close"})(scope, receive, send)
        limit = self.admin_limit if admin else self.limit
        if self.api_key and not admin and scope["path"] not in OPEN_PATHS and not key_matches(
                self.api_key, headers.get("authorization"), headers.get("x-api-key")):
            self.service.refused("http", Code.UNAUTHENTICATED)
            await self.service.pace(Code.UNAUTHENTICATED, host)
            return await _error(Code.UNAUTHENTICATED, missing_key(), rid,
                                headers={"WWW-Authenticate": "Bearer"})(scope, receive, send)
        length = headers.get("content-length")
        if length is not None and length.isdigit() and int(length) > limit:
            return await self._too_large(scope, receive, send, limit)
        # the whole body within the deadline (a trickle of one byte every few seconds is cut)
        timeout = self.admin_body_timeout if admin else self.body_timeout
        loop = asyncio.get_running_loop()
        end = loop.time() + jittered(timeout)
        chunks: list[bytes] = []
        size, more = 0, True
        while more:
            try:
                msg = await asyncio.wait_for(receive(), max(0.0, end - loop.time()))
            except TimeoutError:
                self.service.refused("http", Code.REQUEST_TIMEOUT)
                r = _error(Code.REQUEST_TIMEOUT, f"request body not received within "
                           f"{timeout:g} s", rid, headers={"Connection": "close"})
                return await r(scope, receive, send)
            if msg["type"] != "http.request":       # the client went away
                return
            chunk = msg.get("body", b"")
            if chunk:
                chunks.append(chunk)
                size += len(chunk)
            if size > limit:
                return await self._too_large(scope, receive, send, limit)
            more = msg.get("more_body", False)
        body = chunks[0] if len(chunks) == 1 else b"".join(chunks)
        del chunks
        if scope["path"] == "/act" and scope["method"] == "POST":
            # the hot path, straight to the handler: FastAPI's routing and request objects
            # cost a lone request ~0.3 ms (docs/serving.md)
            caller = caller_of(scope, self.api_key is not None)
            r = await act_response(self.service, headers, body, receive, rid, caller, host)
            return await r(scope, receive, send)
        scope[CALLER] = caller_of(scope, self.api_key is not None)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if replayed:
                return await receive()
            replayed = True
            return {"type": "http.request", "body": body, "more_body": False}

        await self.app(scope, replay, send)

    async def _too_large(self, scope: Scope, receive: Receive, send: Send, limit: int) -> None:
        self.service.refused("http", Code.PAYLOAD_TOO_LARGE)
        await self.service.pace(Code.PAYLOAD_TOO_LARGE, _host(scope))
        r = _error(Code.PAYLOAD_TOO_LARGE, f"request body over the {limit}-byte limit",
                   _request_id(scope))
        r.headers["Connection"] = "close"
        await r(scope, receive, send)


BUDGET_SLACK = 256
"""Commas of an /act body that are not between the observation's or the frames' values: the
other fields, a data URL's, a session id's."""


def body_budget(service: PolicyService) -> int | None:
    """Twice the most commas a valid /act body to any served policy holds (one between every
    two numbers of its observation, in either form, of its committed actions, and for an
    image policy of its camera frames sent as nested lists), and `BUDGET_SLACK`; None while
    nothing is loaded. Every JSON value but the first of a list or object follows a comma,
    and lists nested without commas stop at the parser's depth limit, so this bounds what a
    body costs to parse; the factor leaves a request that is wrong in a small way (a camera
    too many) to the checks that name what is wrong."""
    most = None
    for e in service.registry.entries():
        p = e.policy
        T = p.horizons.n_obs_steps
        n = T * (p.observation.dim + len(p.observation.keys) + 1) \
            + p.max_committed * (p.action_dim + 1)
        for spec in p.images.values():
            C, H, W = spec.shape
            n += T * (C * H * W + C * H + C + 1)
        most = n if most is None else max(most, n)
    return None if most is None else 2 * most + BUDGET_SLACK


def check_budget(body: bytes, budget: int | None) -> None:
    """Refuse, before it is parsed, a body with more values than any served policy takes:
    counting costs ~0.1 ms per MB, parsing a body of a million values ~30 ms of the event
    loop (validating it without the fail-fast schema, 2-3 s)."""
    if budget is None:
        return
    n = body.count(b",")
    if n > budget:
        raise ServiceError(Code.INVALID_ARGUMENT, (
            f"body: {n + 1} or more values, far more than a request to any served policy holds "
            f"(the observation's T_o x obs_dim numbers, each camera's T_o frames of C x H x W: "
            f"see /v1/policies; at most {budget} are read)"))


def decode_act(body: bytes) -> c.ActRequest:
    """An /act body as the contract request; ServiceError when it is not one."""
    try:
        m = ActRequestModel.model_validate_json(body)
    except ValidationError as e:
        code, detail = validation_error(e)
        raise ServiceError(code, detail) from None
    return c.ActRequest(**{k: getattr(m, k) for k in type(m).model_fields})


def header_timeout(value: str | None) -> float | None:
    if value is None:
        return None
    try:
        ms = float(value)
    except ValueError:
        ms = math.nan
    if not (math.isfinite(ms) and ms > 0):
        raise ServiceError(Code.INVALID_ARGUMENT,
                           "X-Request-Timeout-Ms must be a positive number of ms")
    return ms


def encode_response(resp: c.ActResponse) -> bytes:
    return orjson.dumps(resp, option=orjson.OPT_SERIALIZE_NUMPY)


async def _client_gone(receive: Receive) -> None:
    """Returns when the client disconnects (the body has been read already)."""
    while (await receive())["type"] != "http.disconnect":
        pass


async def act_response(service: PolicyService, headers: Mapping[str, str], body: bytes,
                       receive: Receive, rid: str, caller: str | None = None,
                       host: str | None = None) -> Response:
    """POST /act: the whole exchange, every outcome a response (an error is counted and
    answered in the contract's form, paced for a client `host` whose requests keep being
    refused; a client that went away gets 499, its queued job dropped). `headers`
    lower-cased."""
    try:
        try:
            timeout_ms = header_timeout(headers.get("x-request-timeout-ms"))
            check_budget(body, body_budget(service))
            req = decode_act(body)
        except ServiceError as e:
            service.refused("http", e.code)
            raise
        if req.timeout_ms is not None:
            timeout_ms = req.timeout_ms
        work = asyncio.ensure_future(service.act(
            req, "http", rid, None if timeout_ms is None else timeout_ms / 1e3, caller))
        gone = asyncio.ensure_future(_client_gone(receive))
        try:
            await asyncio.wait({work, gone}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            gone.cancel()
        if not work.done():                  # dropped from the queue if it had not started
            work.cancel()
            return Response(status_code=499)
        out = work.result()
    except ServiceError as e:
        await service.pace(e.code, host)
        return _error(e.code, e.message, rid)
    except Exception as e:  # noqa: BLE001 - a bug: 500 internal, logged, counted
        log.error("request %s: unhandled %s", rid, type(e).__name__, exc_info=e)
        service.refused("http", Code.INTERNAL)
        return _error(Code.INTERNAL, f"internal error ({type(e).__name__}); request {rid} is "
                                     f"in the server log", rid)
    return Response(encode_response(out), media_type="application/json",
                    headers={"X-Request-Id": rid})


def _openapi_extras(app: FastAPI) -> None:
    """The /act request body and the error body in the schema (the route reads raw bytes)."""
    base = app.openapi

    def openapi() -> dict:
        if app.openapi_schema:
            return app.openapi_schema
        schema = base()
        comps = schema.setdefault("components", {}).setdefault("schemas", {})
        for model in (ActRequestModel, AddDemonstrationsModel, ErrorModel):
            js = model.model_json_schema(ref_template="#/components/schemas/{model}")
            comps.update(js.pop("$defs", {}))
            comps[model.__name__] = js
        return schema

    app.openapi = openapi


def create_app(service: PolicyService) -> FastAPI:
    app = FastAPI(title="ragdp policy server", version=__version__,
                  description="Diffusion Policies made fast with retrieval (RAGDP). Every "
                              "endpoint but /healthz and /readyz needs the API key when the "
                              "server has one. Fields and errors: docs/api.md.")
    app.add_middleware(GuardMiddleware, service=service)
    errors = {s: {"model": ErrorModel, "description": ", ".join(
        code.label for code in Code if code.http_status == s)} for s in ERROR_STATUSES}

    @app.exception_handler(ServiceError)
    async def _on_service_error(request: Request, e: ServiceError) -> Response:
        return _error(e.code, e.message, _request_id(request.scope))

    @app.exception_handler(StarletteHTTPException)
    async def _on_http_error(request: Request, e: StarletteHTTPException) -> Response:
        code = _STATUS_CODE.get(e.status_code, Code.INVALID_ARGUMENT)
        service.refused("http", code)
        await service.pace(code, _host(request.scope))
        return _error(code, str(e.detail), _request_id(request.scope), status=e.status_code,
                      headers=e.headers)       # 405 keeps its Allow

    @app.exception_handler(Exception)
    async def _on_bug(request: Request, e: Exception) -> Response:
        rid = _request_id(request.scope)
        log.error("request %s: unhandled %s", rid, type(e).__name__, exc_info=e)
        service.refused("http", Code.INTERNAL)
        return _error(Code.INTERNAL, f"internal error ({type(e).__name__}); request {rid} is "
                                     f"in the server log", rid)

    @app.post("/act", response_model=ActResponseModel, responses=errors,
              summary="One control step: observation window in, action sequence out",
              openapi_extra={"requestBody": {"required": True, "content": {
                  "application/json": {"schema": {
                      "$ref": "#/components/schemas/ActRequest"}}}}})
    async def act(request: Request) -> Response:
        # served by GuardMiddleware before routing; declared here for the schema and reached
        # only by an app stack without the guard
        return await act_response(service, request.headers, await request.body(),
                                  request.receive, _request_id(request.scope),
                                  request.scope.get(CALLER), _host(request.scope))

    @app.get("/v1/policies", response_model=PolicyListModel,
             summary="The policies being served")
    async def policies() -> Response:
        return Response(orjson.dumps(c.PolicyList(service.policies())),
                        media_type="application/json")

    @app.post("/v1/admin/knowledge-base", response_model=KnowledgeBaseUpdateModel,
              responses=errors, summary="Add demonstrations to a served bundle's knowledge "
                                        "base (admin key)",
              openapi_extra={"requestBody": {"required": True, "content": {
                  "application/json": {"schema": {
                      "$ref": "#/components/schemas/AddDemonstrations"}}}}})
    async def add_demonstrations(request: Request) -> Response:
        try:
            if not service.ready:
                raise ServiceError(Code.UNAVAILABLE, f"not ready: {service.state}")
            # decoded, checked and built in a child process (service/admin.py)
            out = await service.admin.add(await request.body())
        except ServiceError as e:
            service.refused("http", e.code)
            raise
        return Response(orjson.dumps(out), media_type="application/json")

    @app.get("/healthz", summary="Liveness: the process answers (HEAD too)")
    async def healthz() -> dict:
        return {"status": "alive", "state": service.state}

    @app.get("/readyz", summary="Readiness: 503 until every policy is loaded and warmed up "
                                "(HEAD too)", responses={503: {"model": ErrorModel}})
    async def readyz(request: Request) -> Response:
        if service.ready:
            return JSONResponse({"status": "ready", "policies": service.registry.names(),
                                 "engines": service.engines})
        detail = f"not ready: {service.state}" + (f" ({service.error})" if service.error else "")
        return _error(Code.UNAVAILABLE, detail, _request_id(request.scope))

    @app.get("/metrics", summary="Prometheus metrics (text exposition format)",
             response_class=PlainTextResponse)
    async def metrics() -> Response:
        return Response(service.metrics.render(), media_type=service.metrics.content_type)

    for path, fn in (("/healthz", healthz), ("/readyz", readyz)):   # probes that send HEAD
        app.add_api_route(path, fn, methods=["HEAD"], include_in_schema=False)
    _openapi_extras(app)
    return app
