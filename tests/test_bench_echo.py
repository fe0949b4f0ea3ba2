"""bench.echo, the transports' floors bench.serving measures the server against: a real echo
process on loopback ports answers its canned /act body over HTTP (through the server's own
guarded protocol) and the same message over gRPC, and bench.clients' kept-alive HTTP/1.1
connection reads it back."""

from __future__ import annotations

import asyncio
import json

import grpc
import httpx
import numpy as np

from bench.clients import Connection
from bench.serving import Process
from ragdp_wire import contract as c
from ragdp_wire.v1 import policy_pb2 as pb
from ragdp_wire.v1 import policy_pb2_grpc as pb_grpc
from ragdp_wire.wire import to_json


def test_echo_answers_both_transports_and_the_raw_connection(tmp_path):
    resp = c.ActResponse(policy="p", actions=np.arange(6, dtype=np.float32).reshape(3, 2),
                         nfe=2, seed=7, sampler="ddim", base="ddim", num_steps=2, leap_ratio=0.0,
                         start="prior", timing_ms=c.Timing(0.1, 0.2, 0.3, 0.4), batch_size=3,
                         request_id="r1")
    canned = tmp_path / "response.json"
    canned.write_text(json.dumps(to_json(resp)))
    echo = Process(["bench.echo", "--http-port", "{http}", "--grpc-port", "{grpc}",
                    "--response", str(canned)])        # on free ports, until /readyz answers
    http, grpc_port = echo.http, echo.grpc
    try:
        r = httpx.post(f"http://127.0.0.1:{http}/act", content=b"{}")
        assert r.status_code == 200 and r.json()["actions"] == [[0, 1], [2, 3], [4, 5]]

        async def twice():
            conn = Connection("127.0.0.1", http)
            try:                      # the same kept-alive connection answers twice
                return [await conn.act(b"{}") for _ in range(2)]
            finally:
                conn.close()
        assert [a["batch_size"] for a in asyncio.run(twice())] == [3, 3]
        with grpc.insecure_channel(f"127.0.0.1:{grpc_port}") as ch:
            g = pb_grpc.PolicyServiceStub(ch).Act(pb.ActRequest(), timeout=10)
        assert g.seed == 7 and g.batch_size == 3
    finally:
        echo.close()
