"""The HTTP API against a real server on a loopback port with the real tiny bundle."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
from test_service_support import KEYS, flat, running, windows

EDM, DDPM = "square_ph-edm", "square_ph-ddpm"


@pytest.fixture(scope="module")
def server(tiny_bundle):
    with running(tiny_bundle, max_body_bytes=64 * 1024) as srv:
        yield srv


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.http_url, timeout=30) as c:
        yield c


@pytest.fixture(scope="module")
def window(square_demos):
    return windows(square_demos, 1)[0]


def test_policies_listing(client):
    body = client.get("/v1/policies").json()
    by_name = {p["name"]: p for p in body["policies"]}
    assert set(by_name) == {DDPM, EDM}
    edm = by_name[EDM]
    assert edm["model"] == "ve" and edm["policy"] == "edm" and edm["task"] == "square_ph"
    assert edm["observation_keys"] == KEYS and edm["obs_dim"] == 23 and edm["action_dim"] == 7
    assert set(edm["samplers"]) == {"euler", "heun", "dpmpp", "ragdp-vp", "ragdp-ve", "ragdp-sde",
                                   "ragdp-warm"}
    assert set(by_name[DDPM]["samplers"]) == {"ddpm", "ddim", "dpmpp", "ragdp-vp", "ragdp-ve",
                                              "ragdp-sde", "ragdp-warm"}
    assert len(edm["fingerprint"]) == 64 and edm["fingerprint"] != by_name[DDPM]["fingerprint"]


@pytest.mark.parametrize("policy,sampler", [
    (DDPM, "ddpm"), (DDPM, "ddim"), (DDPM, "dpmpp"), (DDPM, "ragdp-vp"),
    (EDM, "euler"), (EDM, "heun"), (EDM, "dpmpp"), (EDM, "ragdp-vp"), (EDM, "ragdp-ve"),
    (EDM, "ragdp-sde"), (EDM, "ragdp-warm")])
def test_act_every_sampler_both_forms(client, window, policy, sampler):
    partial = sampler in ("ragdp-sde", "ragdp-warm")
    steps = 2 if partial else 10
    common = {"policy": policy, "sampler": sampler, "num_steps": steps, "seed": 7}
    if partial:
        common["start_sigma"] = 0.5
    elif sampler.startswith("ragdp"):
        common["leap_ratio"] = 0.5
    keyed = client.post("/act", json={**common, "return_chunk": True,
                                      "observation": {k: v.tolist() for k, v in window.items()}})
    assert keyed.status_code == 200, keyed.text
    r = keyed.json()
    actions, chunk = np.array(r["actions"]), np.array(r["chunk"])
    assert actions.shape == (8, 7) and chunk.shape == (16, 7) and np.isfinite(chunk).all()
    np.testing.assert_allclose(actions, chunk[1:9], atol=1e-6)    # T_a steps from T_o - 1
    assert (r["sampler"], r["num_steps"], r["seed"]) == (sampler, steps, 7)
    assert r["leap_ratio"] == common.get("leap_ratio", 0.0)
    assert r["batch_size"] == 1 and r["nfe"] > 0
    assert set(r["timing_ms"]) == {"queue", "retrieve", "denoise", "total"}
    assert r["timing_ms"]["total"] >= r["timing_ms"]["denoise"] > 0
    if sampler.startswith("ragdp"):
        assert r["retrieval"]["demo"].startswith("demo_") and r["retrieval"]["distance"] >= 0
        assert r["nfe"] == steps if partial else r["nfe"] < steps
    else:
        assert r["retrieval"] is None
    flat_form = client.post("/act", json={**common, "observation": flat(window).tolist()})
    assert flat_form.status_code == 200, flat_form.text
    assert "chunk" not in flat_form.json() or flat_form.json()["chunk"] is None
    np.testing.assert_allclose(flat_form.json()["actions"], actions, atol=1e-6)


def test_defaults_and_drawn_seed(client, window):
    obs = flat(window).tolist()
    r = client.post("/act", json={"policy": EDM, "observation": obs}).json()
    listed = {p["name"]: p for p in client.get("/v1/policies").json()["policies"]}[EDM]
    assert r["sampler"] == listed["defaults"]["sampler"]
    assert r["num_steps"] == listed["defaults"]["num_steps"]
    assert isinstance(r["seed"], int)
    again = client.post("/act", json={"policy": EDM, "observation": obs, "seed": r["seed"]})
    np.testing.assert_allclose(again.json()["actions"], r["actions"], atol=1e-6)


def _err(resp, status: int, *words: str) -> None:
    assert resp.status_code == status, resp.text
    detail = resp.json()["detail"]
    for w in words:
        assert w in detail, f"{w!r} not in {detail!r}"


def test_bad_inputs(client, window):
    obs = flat(window).tolist()
    keyed = {k: v.tolist() for k, v in window.items()}

    def post(body):
        return client.post("/act", json=body)

    _err(post({"observation": obs}), 422, "policy", "required", "no default policy", EDM)
    _err(post({"policy": "nope", "observation": obs}), 422, "unknown policy 'nope'", DDPM)
    _err(post({"policy": EDM, "observation": obs, "sampler": "magic"}), 422,
         "unknown sampler 'magic'")
    _err(post({"policy": EDM, "observation": obs, "sampler": "ddim"}), 422,
         "'ddim' is not valid for a VE model")
    _err(post({"policy": DDPM, "observation": obs, "sampler": "heun"}), 422,
         "'heun' is not valid for a VP model")
    for r in (1.0, -0.1, 1.5):
        _err(post({"policy": EDM, "observation": obs, "sampler": "ragdp-ve", "leap_ratio": r}),
             422, "leap_ratio must be in [0, 1)")
    _err(post({"policy": EDM, "observation": obs, "sampler": "euler", "leap_ratio": 0.5}), 422,
         "leap_ratio applies to ragdp samplers only")
    for n in (0, 100000):
        _err(post({"policy": EDM, "observation": obs, "num_steps": n}), 422,
             "num_steps must be in [1, ")
    _err(post({"policy": EDM, "observation": obs[:1]}), 422, "must be 2 steps x 23 values",
         "(1, 23)")
    _err(post({"policy": EDM, "observation": [obs[0], obs[1][:-1]]}), 422,
         "step 1 has 22 values, expected 23")
    _err(post({"policy": EDM, "observation": {**keyed, "camera": [[0.0], [0.0]]}}), 422,
         "unknown key(s) ['camera']")
    _err(post({"policy": EDM, "observation": {k: v for k, v in keyed.items()
                                              if k != "object"}}), 422,
         "missing key(s) ['object']")
    _err(post({"policy": EDM, "observation": {**keyed, "robot0_eef_pos": [[0.0, 0.0]] * 2}}),
         422, "observation['robot0_eef_pos']", "2 steps x 3 values")
    _err(post({"policy": EDM, "observation": obs, "sampeler": "euler"}), 422,
         "sampeler", "Extra inputs")
    _err(post({"policy": EDM, "observation": "zeros"}), 422, "observation")
    _err(post({"policy": EDM, "observation": obs, "seed": -1}), 422, "seed must be in [0, 2^64)")
    # strict types: a boolean or a string is not a number, an empty name is not a default
    for field, value, words in (("num_steps", True, "valid integer"),
                                ("num_steps", "7", "valid integer"),
                                ("num_steps", 7.0, "valid integer"),
                                ("leap_ratio", "0.5", "valid number"),
                                ("leap_ratio", True, "valid number"),
                                ("seed", "3", "valid integer"),
                                ("return_chunk", 1, "valid boolean")):
        _err(post({"policy": EDM, "observation": obs, field: value}), 422, field, words)
    for field in ("sampler", "policy", "base"):
        _err(post({"policy": EDM, "observation": obs, field: ""}), 422, field,
             "must not be empty")
    # NaN and infinity (Python's JSON accepts the tokens; 1e999 overflows to inf)
    for token, shown in (("NaN", "nan"), ("Infinity", "inf"), ("-1e999", "-inf")):
        row = ",".join([token] + ["0"] * 22)
        raw = f'{{"policy": "{EDM}", "observation": [[0{",0" * 22}], [{row}]]}}'
        _err(client.post("/act", content=raw, headers={"content-type": "application/json"}),
             422, "step 1, key 'object' element 0", shown)
    bad = np.array(window["robot0_eef_quat"]).tolist()
    bad[0][2] = 1e39        # finite in JSON, overflows float32
    _err(post({"policy": EDM, "observation": {**keyed, "robot0_eef_quat": bad}}), 422,
         "key 'robot0_eef_quat' element 2", "inf")
    # malformed JSON, bad UTF-8, nesting too deep, wrong content: 4xx with the code
    for raw in (b'{"policy": ', b"\xff\xfe", b"[" * 10_000 + b"]" * 10_000):
        r = client.post("/act", content=raw, headers={"content-type": "application/json"})
        _err(r, 400, "malformed JSON")
        assert r.json()["code"] == "malformed_json" and r.json()["request_id"]
    r = client.post("/act", content=b"[]", headers={"content-type": "application/json"})
    _err(r, 422, "body")
    assert r.json()["code"] == "invalid_argument"
    # too large: refused from the header, and when streamed without one
    _err(client.post("/act", content=b" " * 70_000, headers={
        "content-type": "application/json"}), 413, "limit")

    def chunks():
        for _ in range(20):
            yield b" " * 8192
    _err(client.post("/act", content=chunks(), headers={"content-type": "application/json"}),
         413, "limit")
    # still healthy after all that
    assert post({"policy": EDM, "observation": obs}).status_code == 200


def test_health_metrics_openapi(client, window):
    assert client.get("/healthz").json()["status"] == "alive"
    ready = client.get("/readyz")
    assert ready.status_code == 200 and set(ready.json()["policies"]) == {DDPM, EDM}
    client.post("/act", json={"policy": DDPM, "observation": flat(window).tolist(),
                              "sampler": "ddim", "num_steps": 5})
    client.post("/act", json={"policy": "nope", "observation": flat(window).tolist()})
    m = client.get("/metrics")
    assert m.status_code == 200 and m.headers["content-type"].startswith("text/plain")
    text = m.text
    assert ('ragdp_requests_total{policy="square_ph-ddpm",sampler="ddim",status="ok",'
            'transport="http"}') in text
    assert ('ragdp_requests_total{policy="unknown",sampler="default",'
            'status="invalid_argument",transport="http"}') in text
    for name in ("ragdp_request_latency_seconds_bucket", "ragdp_batch_size_bucket",
                 "ragdp_queue_wait_seconds_bucket", "ragdp_batch_inference_seconds_bucket",
                 "ragdp_queue_depth 0.0", "ragdp_ready 1.0", "ragdp_policies_loaded 2.0"):
        assert name in text, name
    # requests the schema refused, unknown paths and bad methods are counted too
    before = _count(text, "invalid_argument", "unknown", "invalid")
    client.post("/act", json={"observation": [[0.0]], "num_steps": True})
    assert client.get("/nope").json()["code"] == "not_found"
    assert client.get("/act").json()["code"] == "method_not_allowed"
    text = client.get("/metrics").text
    assert _count(text, "invalid_argument", "unknown", "invalid") == before + 1
    assert _count(text, "not_found", "unknown", "invalid") >= 1
    schema = client.get("/openapi.json").json()
    assert {"/act", "/v1/policies", "/healthz", "/readyz", "/metrics"} <= set(schema["paths"])
    act = schema["paths"]["/act"]["post"]
    assert act["requestBody"]["content"]["application/json"]["schema"]["$ref"] == \
        "#/components/schemas/ActRequest"
    props = schema["components"]["schemas"]["ActRequest"]["properties"]
    assert set(props) == {"observation", "policy", "sampler", "leap_ratio", "num_steps",
                          "base", "seed", "return_chunk", "timeout_ms", "start_sigma",
                          "retrieval_k", "session", "reset", "images",
                          "committed", "executed_steps"}
    assert props["num_steps"]["minimum"] == 1 and props["leap_ratio"]["exclusiveMaximum"] == 1
    assert {"200", "400", "422", "500", "503", "504"} <= set(act["responses"])
    assert set(schema["paths"]["/metrics"]["get"]["responses"]["200"]["content"]) == \
        {"text/plain"}


def _count(text: str, status: str, policy: str, sampler: str) -> float:
    import re
    m = re.search(rf'^ragdp_requests_total{{policy="{policy}",sampler="{sampler}",'
                  rf'status="{status}",transport="http"}} (\S+)$', text, re.MULTILINE)
    return float(m.group(1)) if m else 0.0
