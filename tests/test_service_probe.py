"""The second adversarial probe's findings (issue 34), each fixed and held here against a real
server on loopback: a body of a million invalid values, TLS sockets that never handshake,
plain HTTP to the TLS port, a missing client certificate, malformed and oversized protobuf
messages, a kept-alive connection after an early refusal, and SIGTERM while the engines build.
(How well a robot keeps its answers under each attack is measured by `python -m bench.attack`,
not asserted here.)"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
from test_service_hardening import metric
from test_service_support import flat, free_port, running, windows
from test_service_tls import make_ca, make_leaf

from ragdp_client import RequestRejected, RetryPolicy, Tls, connect
from ragdp_wire import contract as c
from service.schemas import MAX_ERRORS, ActRequestModel

ROOT = Path(__file__).resolve().parents[1]
EDM = "square_ph-edm"
ACT = "/ragdp.v1.PolicyService/Act"
GARBAGE = b"\x12\xff\xff\xff\xff\x07\x00"          # a length-delimited field past the end


@pytest.fixture(scope="module")
def window(square_demos) -> np.ndarray:
    return flat(windows(square_demos, 1)[0])


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("pki")
    ca = make_ca(d / "ca", "ragdp test CA")
    make_leaf(d / "server", ca, "127.0.0.1", server=True)
    make_leaf(d / "robot", ca, "robot-7", server=False)
    return d


def _poll(condition, timeout: float = 30.0, every: float = 0.05):
    """`condition()`'s first truthy value within `timeout` s, else AssertionError."""
    end = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > end:
            raise AssertionError(f"not within {timeout} s")
        time.sleep(every)


def _metrics(url: str, **kw) -> str:
    return httpx.get(f"{url}/metrics", timeout=10, **kw).text


def _bad_values_body(n: int) -> bytes:
    return json.dumps({"observation": [["a"] * n] * 2}, separators=(",", ":")).encode()


# -- 1. a body of many invalid values -----------------------------------------------------------
def test_validation_stops_at_the_first_bad_value_of_each_list():
    """240 000 bad values give a handful of errors (one per branch of the observation's
    union), not 240 000: the cost of a refusal no longer grows with the number of bad values."""
    from pydantic import ValidationError
    for body in (_bad_values_body(120_000),
                 json.dumps({"observation": {f"k{i}": [["a"]] for i in range(5000)}}).encode()):
        with pytest.raises(ValidationError) as e:
            ActRequestModel.model_validate_json(body)
        assert e.value.error_count() <= MAX_ERRORS


def test_a_body_with_more_values_than_any_policy_takes_is_refused_before_parsing(tiny_bundle,
                                                                                 window):
    with running(tiny_bundle) as srv, httpx.Client(base_url=srv.http_url, timeout=30) as client:
        r = client.post("/act", content=_bad_values_body(120_000),
                        headers={"content-type": "application/json"})
        assert r.status_code == 422 and r.json()["code"] == "invalid_argument"
        assert "more than a request to any served policy holds" in r.json()["detail"]
        # within the budget, every value bad: refused naming the first, the rest not listed
        r = client.post("/act", json={"policy": EDM, "observation": [["a"] * 23] * 2})
        assert r.status_code == 422
        assert r.json()["detail"].count("Input should be") <= MAX_ERRORS
        # and a real request still runs, in either observation form
        ok = client.post("/act", json={"policy": EDM, "observation": window.tolist()})
        assert ok.status_code == 200, ok.text


def test_the_schema_names_the_samplers(tiny_bundle):
    with running(tiny_bundle) as srv:
        schema = httpx.get(f"{srv.http_url}/openapi.json", timeout=30).json()
    props = schema["components"]["schemas"]["ActRequest"]["properties"]
    assert "ragdp-warm" in props["sampler"]["enum"] and "dpmpp" in props["base"]["enum"]


# -- 2. TLS ----------------------------------------------------------------------------------
def _tls(pki: Path, mutual: bool = False, **kw) -> dict:
    s = {"tls_cert_file": pki / "server.crt", "tls_key_file": pki / "server.key", **kw}
    if mutual:
        s["tls_client_ca_file"] = pki / "ca.crt"
    return s


def _closed(s: socket.socket) -> bool:
    s.settimeout(0.01)
    try:
        return s.recv(1) == b""
    except TimeoutError:
        return False
    except OSError:
        return True


def test_tls_sockets_that_never_handshake_are_counted_and_cut_at_the_deadline(tiny_bundle,
                                                                              pki):
    ca = {"verify": Tls(ca_file=str(pki / "ca.crt")).context()}
    with running(tiny_bundle, **_tls(pki, header_timeout_s=1.5,
                                     max_connections_per_client=4)) as srv:
        port = int(srv.http_url.rsplit(":", 1)[1])
        # from another loopback address than the good client's (127.0.0.0/8 is all loopback)
        silent = [socket.create_connection(("127.0.0.1", port), timeout=10,
                                           source_address=("127.0.0.2", 0)) for _ in range(6)]
        try:
            # counted from the accept on: 6 sockets from one client over its limit of 4, the
            # two that waited longest give way; the other four are cut at the deadline
            _poll(lambda: all(_closed(s) for s in silent), timeout=20)
            text = _metrics(srv.http_url, **ca)
            events = "ragdp_http_connection_events_total"
            assert metric(text, events, event="evicted") == 2
            assert metric(text, events, event="tls_timeout") == 4
            # a real client meanwhile and after: answered
            assert httpx.get(f"{srv.http_url}/healthz", timeout=10, **ca).status_code == 200
        finally:
            for s in silent:
                s.close()


def test_plain_http_to_the_tls_port_and_a_missing_client_certificate_are_refused_at_once(
        tiny_bundle, pki, window):
    with running(tiny_bundle, **_tls(pki, mutual=True)) as srv:
        plain = srv.http_url.replace("https://", "http://")
        r = httpx.get(f"{plain}/healthz", timeout=10)
        assert r.status_code == 400 and r.json()["code"] == "bad_request"
        assert "https://" in r.json()["detail"]
        anonymous = Tls(ca_file=str(pki / "ca.crt"))
        r = httpx.get(f"{srv.http_url}/v1/policies", timeout=10, verify=anonymous.context())
        assert r.status_code == 401 and "client certificate" in r.json()["detail"]
        for url, tls in ((plain, Tls()), (srv.http_url, anonymous)):
            t = time.monotonic()
            with pytest.raises(RequestRejected):
                connect(url, tls=tls, retry=RetryPolicy(budget_s=30)).act(
                    c.ActRequest(observation=window, policy=EDM))
            assert time.monotonic() - t < 10, url          # not retried for the budget
        robot = Tls(ca_file=str(pki / "ca.crt"), client_cert=str(pki / "robot.crt"),
                    client_key=str(pki / "robot.key"))
        assert connect(srv.http_url, tls=robot).act(
            c.ActRequest(observation=window, policy=EDM)).nfe >= 1


# -- 3. gRPC: malformed and oversized messages -------------------------------------------------
def _raw(channel: grpc.Channel, method: str, streaming: bool = False):
    kw = {"request_serializer": lambda b: b, "response_deserializer": lambda b: b}
    return channel.stream_stream(method, **kw) if streaming else channel.unary_unary(method, **kw)


def _status(call) -> tuple[grpc.StatusCode, dict]:
    with pytest.raises(grpc.RpcError) as e:
        call()
    return e.value.code(), dict(e.value.trailing_metadata() or ())


def test_malformed_messages_are_invalid_argument_with_one_log_line(tiny_bundle, caplog):
    with running(tiny_bundle, max_body_bytes=4096) as srv, \
            grpc.insecure_channel(srv.grpc_target, options=[
                ("grpc.max_send_message_length", 64 << 20)]) as ch:
        caplog.set_level(logging.WARNING, logger="service.grpc")
        calls = {m: (lambda m=m: _raw(ch, m)(GARBAGE, timeout=10)) for m in (
            ACT, "/ragdp.v1.PolicyService/ListPolicies", "/grpc.health.v1.Health/Check")}
        calls["StreamAct"] = lambda: list(_raw(ch, "/ragdp.v1.PolicyService/StreamAct", True)(
            iter([GARBAGE]), timeout=10))
        for name, call in calls.items():
            code, md = _status(call)
            assert code == grpc.StatusCode.INVALID_ARGUMENT, name
            assert md.get(c.ERROR_CODE_KEY) == "invalid_argument" and md.get(c.REQUEST_ID_KEY)
        for _ in range(50):
            _status(calls[ACT])
        lines = [r for r in caplog.records if r.name == "service.grpc"]
        assert len(lines) == 1, [r.getMessage() for r in lines]       # one per 10 s at most
        # over the message limit (and under gRPC's own, twice it): refused with our code
        code, md = _status(lambda: _raw(ch, ACT)(b"\x00" * 6000, timeout=10))
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert md.get(c.ERROR_CODE_KEY) == "payload_too_large"


def test_a_keyed_server_refuses_without_parsing(tiny_bundle, caplog):
    with running(tiny_bundle, api_key="K") as srv, grpc.insecure_channel(srv.grpc_target) as ch:
        caplog.set_level(logging.WARNING, logger="service.grpc")
        code, md = _status(lambda: _raw(ch, ACT)(GARBAGE, timeout=10))
        assert code == grpc.StatusCode.UNAUTHENTICATED
        assert md.get(c.ERROR_CODE_KEY) == "unauthenticated"
        assert not [r for r in caplog.records if r.name == "service.grpc"]   # never parsed
        code, md = _status(lambda: _raw(ch, ACT)(GARBAGE, timeout=10,
                                                 metadata=(("x-api-key", "K"),)))
        assert code == grpc.StatusCode.INVALID_ARGUMENT


# -- 4. the LOW items ------------------------------------------------------------------------
def _read_response(s: socket.socket) -> tuple[int, bytes]:
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = s.recv(65536)
        assert chunk, data
        data += chunk
    head, _, rest = data.partition(b"\r\n\r\n")
    length = int(next(line.split(b":")[1] for line in head.split(b"\r\n")
                      if line.lower().startswith(b"content-length")))
    while len(rest) < length:
        rest += s.recv(65536)
    return int(head.split()[1]), rest[:length]


def test_a_kept_alive_connection_is_answered_after_an_early_refusal(tiny_bundle):
    with running(tiny_bundle, api_key="K") as srv:
        port = int(srv.http_url.rsplit(":", 1)[1])
        body = b"x" * 960_000
        with socket.create_connection(("127.0.0.1", port), timeout=30) as s:
            s.sendall(b"POST /act HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n"
                      b"Content-Length: %d\r\n\r\n" % len(body))
            s.sendall(body)
            status, _ = _read_response(s)
            assert status == 401
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: t\r\n\r\n")
            status, reply = _read_response(s)
            assert status == 200 and json.loads(reply)["status"] == "alive"


@pytest.mark.slow
def test_sigterm_while_the_engines_build_exits_within_the_grace(tiny_bundle, tmp_path):
    http_port, grpc_port = free_port(), free_port()
    grace = 2.0
    env = {**os.environ, "RAGDP_SHUTDOWN_GRACE_S": str(grace), "RAGDP_CACHE_DIR": str(tmp_path),
           "RAGDP_BACKEND": "auto", "RAGDP_MAX_BATCH": "256"}      # many engines: a long build
    proc = subprocess.Popen([sys.executable, "-m", "service", "--bundle", str(tiny_bundle),
                             "--http-port", str(http_port), "--grpc-port", str(grpc_port)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    url = f"http://127.0.0.1:{http_port}"

    def building() -> bool:
        try:
            r = httpx.get(f"{url}/readyz", timeout=1)
        except httpx.TransportError:
            return False
        return r.status_code == 200 and r.json()["engines"] == "building"
    try:
        _poll(building, timeout=120, every=0.1)
        t = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
        took = time.monotonic() - t
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-2000:]
    assert "exiting with an engine still being built" in err
    assert took < grace + 3.0, took            # the grace, and the interpreter's exit


def test_a_client_that_keeps_being_refused_is_paced(tiny_bundle, window):
    """Past its burst, a client's refusals come at the refusal rate; another client (here
    127.0.0.2) and the first client's good requests are answered at once."""
    from service.front import RefusalPacer
    pacer = RefusalPacer(rate=10, burst=3)
    waits = [pacer.delay(c.Code.INVALID_ARGUMENT, "a", now=0.0) for _ in range(6)]
    assert waits[:3] == [0.0] * 3 and waits[3:] == pytest.approx([0.1, 0.2, 0.3])
    assert pacer.delay(c.Code.UNAVAILABLE, "a", now=0.0) == 0.0       # the server's state
    assert pacer.delay(c.Code.INVALID_ARGUMENT, "b", now=0.0) == 0.0  # another client
    assert pacer.delay(c.Code.INVALID_ARGUMENT, "a", now=10.0) == 0.0  # refilled

    with running(tiny_bundle, refusal_rate=5.0, refusal_burst=5) as srv:
        bad = {"policy": EDM, "observation": [[0.0]]}
        with httpx.Client(base_url=srv.http_url, timeout=30) as client:
            t = time.monotonic()
            for _ in range(10):
                assert client.post("/act", json=bad).status_code == 422
            assert time.monotonic() - t >= 0.8          # 5 at once, then 5 at 5 per second
            ok = client.post("/act", json={"policy": EDM, "observation": window.tolist()})
            assert ok.status_code == 200
        port = int(srv.http_url.rsplit(":", 1)[1])
        transport = httpx.HTTPTransport(local_address="127.0.0.2")
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", transport=transport,
                          timeout=30) as other:
            t = time.monotonic()
            assert other.post("/act", json=bad).status_code == 422
            assert time.monotonic() - t < 0.5
        with grpc.insecure_channel(srv.grpc_target) as ch:       # gRPC's refusals alike
            t = time.monotonic()
            for _ in range(10):
                code, _ = _status(lambda: _raw(ch, ACT)(GARBAGE, timeout=10))
                assert code == grpc.StatusCode.INVALID_ARGUMENT
            assert time.monotonic() - t >= 0.8
