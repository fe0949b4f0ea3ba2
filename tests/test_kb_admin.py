"""Growing a served bundle's knowledge base while serving: the admin call and `python -m
ragdp.kb add` against a real server on loopback, the bundle on disk, the fingerprints, and
requests that run while the index is swapped."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import h5py
import httpx
import numpy as np
import pytest
from test_service_support import KEYS, running

from envs.runner import read_lines, records_path
from ragdp.bundle import load_bundle
from ragdp.digest import MANIFEST
from ragdp.kb.__main__ import build
from ragdp.windows import WindowSpec

ROOT = Path(__file__).resolve().parents[1]
ADMIN = "admin-secret"
EDM, DDPM = "square_ph-edm", "square_ph-ddpm"
SHIFT = 0.05        # a new demonstration: a real one moved (in object position) off the file's


@pytest.fixture
def bundle(tiny_bundle, tmp_path):
    dst = tmp_path / "square_ph"
    shutil.copytree(tiny_bundle, dst)
    return dst


@pytest.fixture(scope="module")
def new_demo(square_demos) -> dict:
    with h5py.File(square_demos, "r") as f:
        g = f["data/demo_1"]
        obs = {k: np.asarray(g["obs"][k], np.float32) for k in KEYS}
        actions = np.asarray(g["actions"], np.float32)
    obs["object"] = obs["object"].copy()
    obs["object"][:, :3] += SHIFT
    return {"name": "robot-7:episode-31", "observation": {k: v.tolist() for k, v in obs.items()},
            "actions": actions.tolist()}


def window_of(demo: dict, step: int = 10) -> list[list[float]]:
    return np.concatenate([np.asarray(demo["observation"][k])[step:step + 2] for k in KEYS],
                          axis=1).tolist()


def act(client: httpx.Client, obs, policy: str = EDM) -> dict:
    r = client.post("/act", json={"policy": policy, "observation": obs, "sampler": "ragdp-sde",
                                  "num_steps": 1, "seed": 3})
    assert r.status_code == 200, r.text
    return r.json()


def listing(client: httpx.Client) -> dict[str, dict]:
    return {p["name"]: p for p in client.get("/v1/policies").json()["policies"]}


def test_admin_calls_are_off_without_an_admin_key(bundle, new_demo):
    with running(bundle) as srv, httpx.Client(base_url=srv.http_url, timeout=60) as client:
        r = client.post("/v1/admin/knowledge-base", json={"demonstrations": [new_demo]},
                        headers={"x-admin-key": "anything"})
        assert r.status_code == 403 and r.json()["code"] == "permission_denied"
        assert "RAGDP_ADMIN_KEY" in r.json()["detail"]


@pytest.mark.slow
def test_demonstrations_join_the_served_index_and_the_bundle(bundle, new_demo):
    before_disk = json.loads((bundle / MANIFEST).read_text())
    with running(bundle, admin_key=ADMIN, max_body_bytes=4096) as srv, \
            httpx.Client(base_url=srv.http_url, timeout=60) as client:
        old = listing(client)
        first = act(client, window_of(new_demo))
        assert first["retrieval"]["distance"] > 0.1 * SHIFT
        assert client.post("/v1/admin/knowledge-base", json={"demonstrations": [new_demo]},
                           headers={"x-admin-key": "wrong"}).status_code == 403
        # the admin body limit, not the /act one (4 KiB here), applies to admin calls
        r = client.post("/v1/admin/knowledge-base", json={"demonstrations": [new_demo],
                                                          "source": "robot 7, shift 3"},
                        headers={"Authorization": f"Bearer {ADMIN}"})
        assert r.status_code == 200, r.text
        out = r.json()
        windows = len(WindowSpec(2, 16, 8).starts(len(new_demo["actions"])))
        assert out["demonstrations_added"] == 1
        assert out["entries"] - out["entries_before"] == windows     # one entry per window
        assert out["entries_before"] == old[EDM]["knowledge_base_entries"]
        assert set(out["fingerprints"]) == {EDM, DDPM}
        now = listing(client)
        for name in (EDM, DDPM):
            assert now[name]["fingerprint"] == out["fingerprints"][name] != old[name]["fingerprint"]
            assert now[name]["knowledge_base_entries"] == out["entries"]
        # the same window now retrieves the new demonstration itself
        second = act(client, window_of(new_demo))
        assert second["retrieval"]["demo"] == new_demo["name"]
        assert second["retrieval"]["distance"] == pytest.approx(0, abs=1e-4)
        assert second["retrieval"]["step"] == 11           # the window's last observed step
        # a retried call cannot add it twice
        again = client.post("/v1/admin/knowledge-base", json={"demonstrations": [new_demo]},
                            headers={"x-admin-key": ADMIN})
        assert again.status_code == 409 and again.json()["code"] == "conflict"
        assert listing(client)[EDM]["knowledge_base_entries"] == out["entries"]
    # persisted: the bundle on disk verifies, holds the new entries, gives the same fingerprints
    b = load_bundle(bundle)
    assert len(b.kb) == out["entries"] and b.kb.demo_names[-1] == new_demo["name"]
    assert {f"square_ph-{n}": p.fingerprint for n, p in b.policies.items()} == out["fingerprints"]
    after_disk = json.loads((bundle / MANIFEST).read_text())
    for name in ("ddpm.safetensors", "edm.safetensors"):
        assert after_disk["files"][name] == before_disk["files"][name]
    src = after_disk["kb_sources"][-1]
    assert src["mode"] == "extend" and src["via"] == "admin" and src["source"] == "robot 7, shift 3"


@pytest.mark.slow
def test_bad_demonstrations_are_refused_with_where(bundle, new_demo):
    with running(bundle, admin_key=ADMIN) as srv, \
            httpx.Client(base_url=srv.http_url, timeout=60, headers={"x-admin-key": ADMIN}) as cl:
        n = listing(cl)[EDM]["knowledge_base_entries"]
        bad_key = {**new_demo, "observation": {k: v for k, v in new_demo["observation"].items()
                                               if k != "object"}}
        short = {**new_demo, "actions": new_demo["actions"][:-1]}
        wide = {**new_demo, "actions": [row + [0.0] for row in new_demo["actions"]]}
        tiny = {**new_demo, "actions": new_demo["actions"][:5],
                "observation": {k: v[:5] for k, v in new_demo["observation"].items()}}
        nan = {**new_demo, "actions": [[float("nan")] * 7] + new_demo["actions"][1:]}
        for demo, words in ((bad_key, "observes"), (short, "must be equal"),
                            (wide, "(steps, 7)"), (tiny, "a window's worth"),
                            (nan, "NaN"), ({**new_demo, "name": ""}, "printable"),
                            ({**new_demo, "name": "  "}, "not only spaces"),
                            ({**new_demo, "name": "a\nb"}, "printable")):
            r = cl.post("/v1/admin/knowledge-base", content=json.dumps({"demonstrations": [demo]}))
            assert r.status_code == 422, r.text
            assert words in r.json()["detail"] and "demonstrations[0]" in r.json()["detail"]
        r = cl.post("/v1/admin/knowledge-base", content=json.dumps(
            {"demonstrations": [new_demo, new_demo]}))
        assert r.status_code == 422 and "must be unique" in r.json()["detail"]
        assert new_demo["name"] in r.json()["detail"]
        r = cl.post("/v1/admin/knowledge-base", content=json.dumps(
            {"demonstrations": [new_demo], "policy": "nope"}))
        assert r.status_code == 422 and "unknown 'nope'" in r.json()["detail"]
        assert cl.post("/v1/admin/knowledge-base", json={"demonstrations": []}).status_code == 422
        assert cl.post("/v1/admin/knowledge-base", content=b"{").json()["code"] == \
            "malformed_json"
        assert listing(cl)[EDM]["knowledge_base_entries"] == n      # nothing changed


@pytest.mark.slow
def test_requests_during_the_swap_all_succeed(bundle, new_demo):
    obs = window_of(new_demo)
    errors, answers = [], []
    with running(bundle, admin_key=ADMIN) as srv:
        stop = threading.Event()

        def robot():
            with httpx.Client(base_url=srv.http_url, timeout=60) as c:
                while not stop.is_set():
                    r = c.post("/act", json={"policy": EDM, "observation": obs,
                                             "sampler": "ragdp-warm", "num_steps": 1,
                                             "session": "s", "seed": 1})
                    (answers if r.status_code == 200 else errors).append(r)

        threads = [threading.Thread(target=robot) for _ in range(3)]
        for t in threads:
            t.start()
        demos = [{**new_demo, "name": f"ep-{i}"} for i in range(3)]
        with httpx.Client(base_url=srv.http_url, timeout=120) as c:
            for d in demos:
                assert c.post("/v1/admin/knowledge-base", json={"demonstrations": [d]},
                              headers={"x-admin-key": ADMIN}).status_code == 200
        stop.set()
        for t in threads:
            t.join()
    assert not errors and len(answers) > 3
    assert {a.json()["retrieval"]["demo"] for a in answers[-3:]} <= {"ep-0", "ep-1", "ep-2"}


def test_a_bundle_rebuilt_on_disk_meanwhile_is_not_overwritten(bundle, new_demo, square_demos):
    with running(bundle, admin_key=ADMIN) as srv, \
            httpx.Client(base_url=srv.http_url, timeout=60, headers={"x-admin-key": ADMIN}) as cl:
        served = listing(cl)[EDM]
        build(str(bundle), str(square_demos))           # offline, under the running server
        on_disk = len(load_bundle(bundle).kb)
        r = cl.post("/v1/admin/knowledge-base", json={"demonstrations": [new_demo]})
        assert r.status_code == 409 and "rebuilt since" in r.json()["detail"]
        assert listing(cl)[EDM] == served
    assert len(load_bundle(bundle).kb) == on_disk


@pytest.mark.slow
def test_the_kb_cli_adds_a_file_to_a_running_server(bundle, square_demos):
    with running(bundle, admin_key=ADMIN) as srv, \
            httpx.Client(base_url=srv.http_url, timeout=60) as cl:
        n = listing(cl)[DDPM]["knowledge_base_entries"]
        env = {**os.environ, "RAGDP_ADMIN_KEY": ADMIN}
        out = subprocess.run([sys.executable, "-m", "ragdp.kb", "add", "--server", srv.http_url,
                              "--data", str(square_demos), "--policy", DDPM,
                              "--demos", "demo_0,demo_2"],
                             capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
        assert out.returncode == 0, out.stderr
        added = json.loads(out.stdout)
        assert added["demonstrations_added"] == 2 and added["entries_before"] == n
        assert listing(cl)[DDPM]["knowledge_base_entries"] == added["entries"] > n
        # the admin key is required; the CLI says what the server said (exit 2)
        out = subprocess.run([sys.executable, "-m", "ragdp.kb", "add", "--server", srv.http_url,
                              "--data", str(square_demos), "--policy", DDPM],
                             capture_output=True, text=True, cwd=ROOT, timeout=300,
                             env={k: v for k, v in os.environ.items() if k != "RAGDP_ADMIN_KEY"})
        assert out.returncode == 2 and "403" in out.stderr and "admin key" in out.stderr


@pytest.mark.slow
def test_a_rollout_grows_the_knowledge_base_with_its_successful_episodes(tmp_path, monkeypatch):
    from client.rollout import rollout
    from ragdp.errors import ConfigError
    from ragdp_wire.contract import SamplingRequest as Request
    shipped = tmp_path / "square_ph"
    shutil.copytree(ROOT / "models" / "square_ph", shipped)
    with running(shipped, admin_key=ADMIN) as srv, \
            httpx.Client(base_url=srv.http_url, timeout=60) as cl:
        before = listing(cl)[EDM]
        with pytest.raises(ConfigError, match="RAGDP_ADMIN_KEY"):
            rollout("square_ph", srv.http_url, Request(), 1, 100000, 1, None, grow_kb=True)
        monkeypatch.setenv("RAGDP_ADMIN_KEY", ADMIN)
        with pytest.raises(ConfigError, match="http://"):
            rollout("square_ph", f"grpc://{srv.grpc_target}", Request(), 1, 100000, 1, None,
                    grow_kb=True)
        s = rollout("square_ph", srv.http_url, Request(), 2, 100002, 1, tmp_path / "r.json",
                    progress=False, grow_kb=True)             # the default: ragdp-warm, 2 NFE
        recs = [json.loads(line) for line in read_lines(records_path(tmp_path / "r.json"))]
        won = [r for r in recs if r["success"]]
        assert won, "no episode succeeded: nothing to add"
        after = listing(cl)[EDM]
        windows = sum(len(WindowSpec(2, 16, 8).starts(r["length"])) for r in won)
        assert after["knowledge_base_entries"] - before["knowledge_base_entries"] == windows
        assert s["knowledge_base_entries"] == [before["knowledge_base_entries"],
                                               after["knowledge_base_entries"]]
        assert s["policy_fingerprint"] == before["fingerprint"] != s["policy_fingerprint_after"]
        assert s["policy_fingerprint_after"] == after["fingerprint"] and s["grow_kb"] is True
    names = load_bundle(shipped).kb.demo_names
    assert sum(n.startswith("client.rollout:square_ph:seed-") for n in names) == len(won)
