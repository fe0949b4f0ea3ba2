"""An ASGI middleware inside Ray Serve's HTTP proxy, so that what the proxy answers by itself
follows the contract too (`{"detail", "code", "request_id"}` JSON, api.md's statuses):

- a replica that died (or was stopped) while it held the request: the proxy would answer a
  bare `500 Internal Server Error`, which a client must not retry; here it is
  `503 unavailable` (not answered: retry, another replica takes it);
- no ragdp application deployed (yet, or any more): the proxy's 404 becomes
  `503 unavailable`; its back-pressure 503 becomes `503 resource_exhausted`;
- the request id: the client's `X-Request-Id` when valid, else a new one in the plain
  server's format, set before Serve's own request-id middleware so that Serve's logs, the
  app and the response agree; the response carries it once.

Serve loads it from `RAY_SERVE_HTTP_PROXY_CALLBACK_IMPORT_PATH=service.ray.proxy:middlewares`
in the proxy's environment (`python -m service.ray` sets it). Imports no torch and no
FastAPI app: it runs in the proxy process.
"""

from __future__ import annotations

import logging

from starlette.middleware import Middleware
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from ragdp_wire.contract import REQUEST_ID_KEY, Code

from ..front import error_body, error_headers, request_id_from

log = logging.getLogger("service.ray.proxy")

_RID = REQUEST_ID_KEY.encode()


def error_messages(code: Code, detail: str, request_id: str,
                   status: int | None = None) -> list[Message]:
    """The ASGI messages of a contract error response (service.front's body and headers)."""
    body = error_body(code, detail, request_id)
    headers = [(b"content-type", b"application/json"),
               (b"content-length", str(len(body)).encode()),
               *((k.lower().encode(), v.encode())
                 for k, v in error_headers(code, request_id).items())]
    return [{"type": "http.response.start", "status": status or code.http_status,
             "headers": headers},
            {"type": "http.response.body", "body": body, "more_body": False}]


def proxy_error(status: int, body: bytes) -> tuple[Code, str]:
    """The contract error for a response the proxy made itself (not JSON)."""
    text = body.decode("utf-8", "replace").strip()[:500]
    if status == 404:
        return Code.UNAVAILABLE, f"not ready: no policy deployment is running here ({text})"
    if status == 429 or (status == 503 and "backpressure" in text.lower()):
        return Code.RESOURCE_EXHAUSTED, f"the deployment is at capacity ({text}); retry later"
    if status == 408:
        return Code.REQUEST_TIMEOUT, text or "request timed out in the proxy"
    if status >= 500:
        return Code.UNAVAILABLE, f"no replica could answer ({text}): not answered; retry"
    return Code.INVALID_ARGUMENT, text or f"HTTP {status} from the proxy"


def _with_request_id(scope: Scope) -> str:
    headers = [(k, v) for k, v in scope.get("headers", []) if k.lower() != _RID]
    given = next((v.decode("latin-1") for k, v in scope.get("headers", [])
                  if k.lower() == _RID), "")
    rid = request_id_from(given)
    scope["headers"] = [*headers, (_RID, rid.encode())]
    return rid


class ContractErrors:
    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        rid = _with_request_id(scope)
        started = False
        held: Message | None = None          # the start of a response the proxy made itself
        held_body = bytearray()

        async def guarded(msg: Message) -> None:
            nonlocal started, held
            if msg["type"] == "http.response.start" and not started and held is None:
                headers = list(msg.get("headers", []))
                ctype = next((v for k, v in headers if k.lower() == b"content-type"), b"")
                if msg["status"] >= 400 and not ctype.startswith(b"application/json"):
                    held = msg
                    return
                ids = [h for h in headers if h[0].lower() == _RID]
                if len(ids) > 1:            # the app's and Serve's, the same value
                    headers = [h for h in headers if h[0].lower() != _RID] + ids[:1]
                    msg = {**msg, "headers": headers}
                started = True
            elif held is not None and msg["type"] == "http.response.body":
                held_body.extend(msg.get("body", b""))
                if not msg.get("more_body", False):
                    await _send_all(send, error_messages(
                        *proxy_error(held["status"], bytes(held_body)), rid))
                    started = True
                return
            await send(msg)

        try:
            await self.app(scope, receive, guarded)
        except Exception:  # noqa: BLE001 - answered below when nothing was sent yet
            log.exception("request %s: the proxy failed", rid)
        if not started:
            await _send_all(send, error_messages(
                Code.UNAVAILABLE, "the replica holding this request stopped before answering "
                "(it died or is being replaced): not answered; retry", rid))


async def _send_all(send: Send, messages: list[Message]) -> None:
    for m in messages:
        await send(m)


def middlewares() -> list[Middleware]:
    """What RAY_SERVE_HTTP_PROXY_CALLBACK_IMPORT_PATH names."""
    return [Middleware(ContractErrors)]
