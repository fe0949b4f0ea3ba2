"""HTTP connection limits uvicorn lacks: a connection must start a request (send its complete
headers) within `header_timeout_s` of opening or of its last response, or it is closed. This
ends idle sockets and half-sent headers (slowloris); a body sent too slowly is cut by
`service.http.GuardMiddleware`, an idle kept-alive connection by uvicorn's keep-alive
timeout."""

from __future__ import annotations

import asyncio
import functools

from uvicorn.protocols.http.h11_impl import H11Protocol

try:
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol
except ImportError:  # pragma: no cover - httptools is a `serve` dependency
    HttpToolsProtocol = None


class HeaderDeadline:
    """Mixin for uvicorn's HTTP/1.1 protocols. Both create a new `cycle` when a request's
    headers are complete, so "no new cycle since the timer was armed" means "no request
    started"."""

    header_timeout_s: float = 10.0

    def _arm_header_deadline(self) -> None:
        timer = getattr(self, "_header_timer", None)
        if timer is not None:
            timer.cancel()
        armed_for = self.cycle
        self._header_timer = self.loop.call_later(
            self.header_timeout_s, self._header_deadline_passed, armed_for)

    def _header_deadline_passed(self, armed_for) -> None:
        if self.cycle is armed_for and not self.transport.is_closing():
            self.transport.close()

    def connection_made(self, transport: asyncio.Transport) -> None:
        super().connection_made(transport)
        self._arm_header_deadline()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            self._arm_header_deadline()

    def connection_lost(self, exc: Exception | None) -> None:
        timer = getattr(self, "_header_timer", None)
        if timer is not None:
            timer.cancel()
        super().connection_lost(exc)


@functools.cache
def protocol_class(header_timeout_s: float) -> type[asyncio.Protocol]:
    """uvicorn's fastest HTTP/1.1 protocol with the header deadline."""
    base = HttpToolsProtocol or H11Protocol
    return type(f"Guarded{base.__name__}", (HeaderDeadline, base),
                {"header_timeout_s": header_timeout_s})
