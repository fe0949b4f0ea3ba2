"""The HTTP connection guard (service/connections.py) against a real server on loopback with
real sockets: slow headers, slow bodies, huge headers, a thousand idle connections and a pool
of busy ones. A well-behaved client (127.0.0.1) keeps its /act answers and /healthz stays 200
while attackers (other loopback addresses: 127.0.0.0/8 is all loopback) hold sockets; every
refusal is the contract's JSON. (How fast the good client stays under attack is measured by
`python -m bench.slowloris`, not asserted here.)"""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time

import httpx
import pytest
from test_service_support import flat, running, running_jobs, until, windows

EDM = "square_ph-edm"
SLOW = {"policy": EDM, "sampler": "euler", "num_steps": 999}


@pytest.fixture(scope="module")
def obs(square_demos):
    return flat(windows(square_demos, 1)[0]).tolist()


@pytest.fixture(scope="module")
def server(tiny_bundle):
    with running(tiny_bundle, header_timeout_s=30.0, body_timeout_s=1.5, keep_alive_s=30.0,
                 max_connections=200, max_connections_per_client=40,
                 max_header_bytes=8192) as srv:
        yield srv


def port_of(srv) -> int:
    return int(srv.http_url.rsplit(":", 1)[1])


def attacker(port: int, source: str, data: bytes = b"") -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=10, source_address=(source, 0))
    if data:
        s.sendall(data)
    return s


def closed(s: socket.socket, wait: float = 0.0) -> bool:
    """Whether the server has closed `s` (EOF or reset), waiting up to `wait` s for it."""
    s.settimeout(max(wait, 0.01))
    try:
        while True:
            if not s.recv(65536):
                return True
    except (TimeoutError, BlockingIOError):
        return False
    except OSError:
        return True


def still_open(socks: list[socket.socket]) -> int:
    """How many of `socks` the server has not closed yet, without waiting on any."""
    n = 0
    for s in socks:
        s.setblocking(False)
        try:
            while s.recv(65536):
                pass
        except BlockingIOError:
            n += 1
        except OSError:
            pass
    return n


def answer(s: socket.socket, timeout: float = 10) -> tuple[int, dict, dict]:
    """The status, headers and JSON body of the one response the server sends on `s`."""
    s.settimeout(timeout)
    data = b""
    with contextlib.suppress(OSError):
        while True:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = dict(line.split(": ", 1) for line in lines[1:])
    return int(lines[0].split()[1]), {k.lower(): v for k, v in headers.items()}, json.loads(body)


class GoodClient:
    """A robot on one keep-alive connection, calling /act in a loop in a thread, and
    /healthz on a fresh connection (as an orchestrator probes) between calls."""

    def __init__(self, url: str, obs):
        self.url, self.obs = url, obs
        self.statuses: list[int] = []
        self.health: list[int] = []
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        with httpx.Client(base_url=self.url, timeout=30) as client:
            while not self._stop.is_set():
                try:
                    r = client.post("/act", json={"policy": EDM, "observation": self.obs,
                                                  "sampler": "ragdp-sde", "num_steps": 1})
                    self.statuses.append(r.status_code)
                    self.health.append(httpx.get(f"{self.url}/healthz", timeout=30).status_code)
                except httpx.HTTPError as e:
                    self.errors.append(f"{type(e).__name__}: {e}")
                time.sleep(0.02)

    def __enter__(self) -> GoodClient:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(60)

    def check(self, at_least: int = 5) -> None:
        assert not self.errors, self.errors[:3]
        assert len(self.statuses) >= at_least and set(self.statuses) == {200}, self.statuses
        assert set(self.health) == {200}, self.health


def test_slow_headers_from_many_sockets_do_not_lock_a_good_client_out(server, obs):
    port = port_of(server)
    with GoodClient(server.http_url, obs) as good:
        # 120 half-sent requests from each of 3 addresses: over the per-client (40) and the
        # total (200) limits, so the server has to make room all the time
        socks = []
        for i in range(360):
            socks.append(attacker(port, f"127.0.0.{2 + i % 3}", b"POST /act HTTP/1.1\r\nHost: x\r\n"
                                                                 b"X-Slow: a"))
            if i % 40 == 0:
                time.sleep(0.05)
        # the server makes room: at most 40 per address stay open once it has seen them all
        until(lambda: still_open(socks) <= 3 * 40,
              what="the server to cut the attackers down to the per-client limit")
        open_now = len(server.server.guard.open)
        served = len(good.statuses)
        for s in socks:                      # keep trickling header bytes
            with contextlib.suppress(OSError):
                s.sendall(b"a")
        until(lambda: len(good.statuses) >= served + 5,
              what="the good client to be served 5 more times during the trickle")
    good.check()
    alive = [s for s in socks if not closed(s)]
    assert open_now <= 200 and len(alive) <= 3 * 40, (open_now, len(alive))
    for s in socks:
        s.close()


def test_a_body_trickle_is_cut_at_the_total_body_deadline(server):
    s = attacker(port_of(server), "127.0.0.6", b"POST /act HTTP/1.1\r\nHost: x\r\n"
                                               b"content-type: application/json\r\n"
                                               b"content-length: 100000\r\n\r\n{")
    t = time.monotonic()
    for _ in range(12):                      # a byte every 0.25 s: no gap ever reaches 1.5 s
        time.sleep(0.25)
        try:
            s.sendall(b" ")
        except OSError:
            break
    status, headers, body = answer(s)
    assert status == 408 and body["code"] == "request_timeout" and body["request_id"]
    assert headers["content-type"] == "application/json" and headers["connection"] == "close"
    assert time.monotonic() - t < 3.5


def test_huge_headers_are_431_in_one_piece_or_streamed(server):
    port = port_of(server)
    s = attacker(port, "127.0.0.7", b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: "
                 + b"a" * 100_000 + b"\r\n\r\n")
    status, headers, body = answer(s)
    assert status == 431 and body["code"] == "headers_too_large" and "8192-byte" in body["detail"]
    assert headers["connection"] == "close"
    # a header that never ends: cut once it passes the cap, not at the deadline
    s = attacker(port, "127.0.0.7", b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: ")
    sent = 0
    with contextlib.suppress(OSError):
        for _ in range(200):
            s.sendall(b"a" * 4096)
            sent += 4096
            time.sleep(0.005)
    assert sent < 200 * 4096
    assert answer(s)[0] == 431
    assert httpx.get(f"{server.http_url}/healthz").status_code == 200


def test_a_thousand_idle_connections(tiny_bundle, obs):
    with running(tiny_bundle, header_timeout_s=60.0, keep_alive_s=60.0, max_connections=256,
                 max_connections_per_client=64) as srv:
        port = port_of(srv)
        with GoodClient(srv.http_url, obs) as good:
            socks = [attacker(port, f"127.0.1.{1 + i % 8}") for i in range(1000)]
            until(lambda: still_open(socks) <= 256,
                  what="the server to cut the idle connections down to its limit")
            until(lambda: len(good.statuses) >= 5,
                  what="the good client to be served 5 times beside them")
            guard = srv.server.guard
            assert len(guard.open) <= 256 and max(guard.per_client.values()) <= 64
        good.check()
        assert sum(not closed(s) for s in socks) <= 256
        for s in socks:
            s.close()


def test_when_every_connection_is_busy_a_new_one_gets_503_json(tiny_bundle, obs):
    with running(tiny_bundle, max_connections=2, max_batch=1) as srv:
        port = port_of(srv)
        body = json.dumps({**SLOW, "observation": obs}).encode()
        head = (f"POST /act HTTP/1.1\r\nHost: x\r\ncontent-type: application/json\r\n"
                f"content-length: {len(body)}\r\n\r\n").encode()
        busy = [attacker(port, "127.0.0.1", head + body) for _ in range(2)]
        until(lambda: running_jobs(srv) == 1 and srv.service.batcher.depth == 1,
              what="both connections' requests to be in (one running, one queued)")
        s = attacker(port, "127.0.0.1", b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        status, headers, out = answer(s)
        assert status == 503 and out["code"] == "resource_exhausted"
        assert headers["retry-after"] == "1" and headers["content-type"] == "application/json"
        for b in busy:
            b.close()


def test_malformed_http_is_400_json(server):
    for raw in (b"POST /act HTTP/1.1\r\nHost: x\r\ncontent-length: 5\r\ncontent-length: 7\r\n\r\n",
                b"POST /act HTTP/1.1\r\nHost: x\r\ncontent-length: abc\r\n\r\n",
                b"GARBAGE\r\n\r\n"):
        status, headers, body = answer(attacker(port_of(server), "127.0.0.8", raw))
        assert status == 400 and body["code"] == "bad_request", raw
        assert headers["content-type"] == "application/json" and body["request_id"]


def test_wrong_methods_head_and_the_admin_schema(server):
    r = httpx.get(f"{server.http_url}/act")
    assert r.status_code == 405 and r.headers["allow"] == "POST"
    assert r.json()["code"] == "method_not_allowed"
    for path in ("/healthz", "/readyz"):
        r = httpx.head(f"{server.http_url}{path}")
        assert r.status_code == 200 and r.content == b""
    schema = httpx.get(f"{server.http_url}/openapi.json").json()
    admin = schema["paths"]["/v1/admin/knowledge-base"]["post"]
    ref = admin["requestBody"]["content"]["application/json"]["schema"]["$ref"]
    assert ref.endswith("/AddDemonstrations") and "AddDemonstrations" in schema["components"][
        "schemas"]
    assert "431" in schema["paths"]["/act"]["post"]["responses"]
