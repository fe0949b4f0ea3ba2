"""`python -m service` as a process (flags and RAGDP_* variables, named bundles, graceful
SIGTERM, clear start-up errors) and the reproducibility of the generated gRPC code."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from test_service_support import free_port

from service.config import DEFAULT_BUNDLE, DEFAULT_BUNDLES, SECRETS, Settings, flag, load_settings

ROOT = Path(__file__).resolve().parents[1]


def test_settings_from_env_and_flags(tmp_path):
    env = {"RAGDP_BUNDLES": f"a={tmp_path}/x, {tmp_path}/y", "RAGDP_MAX_BATCH": "4",
           "RAGDP_MAX_WAIT_MS": "0.5", "RAGDP_API_KEY": "k", "RAGDP_HTTP_PORT": "9000"}
    s = load_settings([], env)
    assert [(b.name, b.path.name) for b in s.bundles] == [("a", "x"), (None, "y")]
    assert (s.max_batch, s.max_wait_ms, s.api_key, s.http_port, s.host) == \
        (4, 0.5, "k", 9000, "127.0.0.1")
    s = load_settings(["--max-batch", "2", "--http-port", "9001", "--bundle", "z"], env)
    assert (s.max_batch, s.http_port, [b.path.name for b in s.bundles]) == (2, 9001, ["z"])
    assert load_settings([], {}).bundle_refs[0].path == DEFAULT_BUNDLE
    with pytest.raises(SystemExit):
        load_settings([], {"RAGDP_MAX_BATCH": "zero"})


def test_every_setting_is_a_flag_but_the_keys_and_the_docs_list_them(capsys):
    """One definition per setting: `--help` lists a flag for every Settings field (with its
    variable and default), none for the keys; docs/serving.md's table names every variable."""
    with pytest.raises(SystemExit) as e:
        load_settings(["--help"], {})
    assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    table = (ROOT / "docs" / "serving.md").read_text()
    for name in Settings.model_fields:
        var = f"RAGDP_{name.upper()}"
        assert f"`{var}`" in table, f"{var}: give it a row in docs/serving.md's settings table"
        if name in SECRETS:
            assert f"{flag(name)} " not in text and var in text     # named, environment only
        else:
            assert f"{flag(name)}" in text and f"[{var}; default: " in text, name
    assert "default: models/square_ph, models/pusht" in text


def test_flags_win_over_the_environment_which_wins_over_the_defaults(tmp_path):
    cert = tmp_path / "c.pem"
    cert.write_text("x")
    env = {"RAGDP_SESSION_TTL_S": "7.5", "RAGDP_FAST_START": "0", "RAGDP_KEEP_ALIVE_S": "3"}
    s = load_settings(["--keep-alive-s", "2", "--no-supervise", "--max-image-pixels", "64",
                       "--tls-cert-file", str(cert), "--tls-key-file", str(cert)], env)
    assert (s.session_ttl_s, s.fast_start, s.keep_alive_s, s.supervise, s.max_image_pixels,
            s.tls_key_file) == (7.5, False, 2.0, False, 64, cert)
    assert load_settings(["--fast-start"], env).fast_start is True
    d = load_settings([], {})
    assert (d.session_ttl_s, d.fast_start, d.supervise) == (60.0, True, True)
    assert [r.path for r in d.bundle_refs] == list(DEFAULT_BUNDLES)


def test_a_key_given_as_a_flag_is_refused_without_echoing_it():
    p = subprocess.run([sys.executable, "-m", "service", "--api-key", "hunter2"], cwd=ROOT,
                       env=_env(), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "RAGDP_API_KEY" in p.stderr and "hunter2" not in p.stderr
    assert "Traceback" not in p.stderr
    p = subprocess.run([sys.executable, "-m", "service", "--max-batch", "0"], cwd=ROOT,
                       env=_env(), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "RAGDP_MAX_BATCH / --max-batch" in p.stderr, p.stderr


def _env(**kw) -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT), **kw}


def test_missing_bundle_is_a_clear_error(tmp_path):
    p = subprocess.run([sys.executable, "-m", "service", "--bundle", str(tmp_path / "none")],
                       cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "no policy bundle at" in p.stderr and "bundle.json" in p.stderr
    if not (DEFAULT_BUNDLE / "bundle.json").exists():
        p = subprocess.run([sys.executable, "-m", "service"], cwd=ROOT, env=_env(),
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and "shipped default bundle" in p.stderr


def test_a_corrupted_bundle_and_equal_keys_exit_2(tiny_bundle, tmp_path):
    import shutil
    bundle = tmp_path / "square_ph"
    shutil.copytree(tiny_bundle, bundle)
    with open(bundle / "edm.safetensors", "ab") as f:
        f.write(b"\0")
    p = subprocess.run([sys.executable, "-m", "service", "--bundle", str(bundle),
                        "--http-port", "0", "--grpc-port", "0"], cwd=ROOT, env=_env(),
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "does not match its sha256" in p.stderr, p.stderr[-2000:]
    p = subprocess.run([sys.executable, "-m", "service", "--bundle", str(tiny_bundle)],
                       cwd=ROOT, env=_env(RAGDP_API_KEY="same", RAGDP_ADMIN_KEY="same"),
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "RAGDP_ADMIN_KEY must differ" in p.stderr, p.stderr[-2000:]


def test_process_serves_named_bundle_and_stops_on_sigterm(tiny_bundle):
    http, grpc_port = free_port(), free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "service", "--bundle", f"sq={tiny_bundle}"], cwd=ROOT,
        env=_env(RAGDP_HTTP_PORT=str(http), RAGDP_GRPC_PORT=str(grpc_port),
                 RAGDP_LOG_LEVEL="warning", RAGDP_MAX_BATCH="4"),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        url = f"http://127.0.0.1:{http}"
        deadline = time.monotonic() + 60
        seen = []
        while time.monotonic() < deadline:
            try:
                r = httpx.get(f"{url}/readyz", timeout=2)
                seen.append(r.status_code)
                if r.status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.05)
        assert seen and seen[-1] == 200, seen
        assert set(seen) <= {200, 503}
        names = {p["name"] for p in httpx.get(f"{url}/v1/policies").json()["policies"]}
        assert names == {"sq-ddpm", "sq-edm"}
        r = httpx.post(f"{url}/act", json={"policy": "sq-edm", "observation": [[0.0] * 23] * 2})
        assert r.status_code == 200 and len(r.json()["actions"]) == 8
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_generated_grpc_code_is_reproducible(tmp_path):
    pytest.importorskip("grpc_tools")
    from importlib.metadata import version

    import grpc_tools

    from ragdp_wire.generate import generate
    from ragdp_wire.v1 import policy_pb2_grpc
    if version("grpcio-tools") != policy_pb2_grpc.GRPC_GENERATED_VERSION:
        pytest.skip(f"checked-in code is from grpcio-tools {policy_pb2_grpc.GRPC_GENERATED_VERSION}"
                    f", installed {version('grpcio-tools')}")
    assert grpc_tools
    for rel in generate(tmp_path):
        assert (tmp_path / rel).read_bytes() == (ROOT / rel).read_bytes(), \
            f"{rel} is stale: run python -m ragdp_wire.generate"
