"""What a new user types, as the README and docs/api.md write it: `python -m service` with no
flag serves every shipped bundle, so `python -m client.rollout --task pusht` needs no other
flag; docs/api.md's curl body is answered by the shipped Push-T policy."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
from test_service_support import free_port, running, until

from ragdp_wire.docs import CURL_ACT

ROOT = Path(__file__).resolve().parents[1]
PUSHT = ROOT / "models" / "pusht"


def test_the_api_docs_curl_body_is_answered(tmp_path):
    text = (ROOT / "docs" / "api.md").read_text()
    body = json.dumps(CURL_ACT)
    assert f"-d '{body}'" in text                                  # the doc shows this body
    with running(PUSHT) as srv:
        listed = httpx.get(f"{srv.http_url}/v1/policies", timeout=30).json()["policies"]
        assert "pusht-edm" in {p["name"] for p in listed}
        r = httpx.post(f"{srv.http_url}/act", content=body,
                       headers={"content-type": "application/json"}, timeout=60)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["policy"] == "pusht-edm" and np.asarray(out["actions"]).shape == (8, 2)
    assert out["seed"] == 0 and out["nfe"] >= 1 and out["request_id"]


@pytest.mark.slow
def test_the_plain_server_serves_a_pusht_rollout_with_no_other_flag(tmp_path):
    http, grpc = free_port(), free_port()
    env = {**os.environ, "MUJOCO_GL": "disable", "RAGDP_RESULTS": str(tmp_path)}
    log = tmp_path / "server.log"
    with open(log, "w") as f:
        server = subprocess.Popen([sys.executable, "-m", "service", "--http-port", str(http),
                                   "--grpc-port", str(grpc)], cwd=ROOT, env=env,
                                  stdout=f, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{http}"

    def ready() -> bool:
        assert server.poll() is None, f"the server exited: {log.read_text()[-3000:]}"
        try:
            return httpx.get(f"{url}/readyz", timeout=2).status_code == 200
        except httpx.TransportError:
            return False
    try:
        until(ready, timeout=180, what="the server to be ready")
        names = {p["name"] for p in httpx.get(f"{url}/v1/policies").json()["policies"]}
        assert {"square_ph-edm", "pusht-edm"} <= names
        # (--server only because this server is on a free port, not 8000)
        r = subprocess.run([sys.executable, "-m", "client.rollout", "--task", "pusht",
                            "--episodes", "2", "--server", url, "--no-progress"], cwd=ROOT,
                           env=env, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
        assert "success" in r.stdout, r.stdout
        (summary,) = (tmp_path / "rollouts").glob("pusht-*.json")
        s = json.loads(summary.read_text())
        assert (s["policy"], s["episodes"], s["errors"], s["complete"]) == \
            ("pusht-edm", 2, 0, True)
    finally:
        server.terminate()
        server.wait(60)
