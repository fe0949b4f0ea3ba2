"""The rollout client against a real server process on loopback, on the real simulator:
both transports, output files, a server killed mid-run, resume, Ctrl-C, and no torch."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from procs import interruptible
from test_service_support import free_port

from envs.runner import read_lines, records_path

ROOT = Path(__file__).resolve().parents[1]


class ServerProcess:
    def __init__(self, bundle: Path, http_port: int | None = None, grpc_port: int | None = None,
                 *flags: str):
        self.http_port = http_port or free_port()
        self.grpc_port = grpc_port or free_port()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service", "--bundle", str(bundle), "--http-port",
             str(self.http_port), "--grpc-port", str(self.grpc_port), *flags], cwd=ROOT,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.time() + 120
        while time.time() < deadline:
            try:
                if httpx.get(f"{self.http}/readyz", timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            assert self.proc.poll() is None, "server exited during start-up"
            time.sleep(0.3)
        raise TimeoutError("server not ready")

    @property
    def http(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def grpc(self) -> str:
        return f"grpc://127.0.0.1:{self.grpc_port}"

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait(10)


@pytest.fixture(scope="module")
def server(tiny_bundle):
    s = ServerProcess(tiny_bundle)
    yield s
    s.kill()


def rollout(*args, check=True, **kw):
    return subprocess.run([sys.executable, "-m", "client.rollout", "--no-progress",
                           *map(str, args)],
                          cwd=ROOT, capture_output=True, text=True, timeout=600, check=check, **kw)


@pytest.mark.parametrize("transport", ["http", "grpc"])
def test_rollout_over_each_transport_writes_summary_and_episodes(server, tmp_path, transport):
    out = tmp_path / "r.json"
    url = server.http if transport == "http" else server.grpc
    rollout("--task", "square_ph", "--server", url, "--policy", "square_ph-edm", "--sampler",
            "ragdp-ve", "--leap-ratio", 0.75, "--episodes", 3, "--num-envs", 2, "--max-steps", 24,
            "--out", out)
    s = json.loads(out.read_text())
    assert (s["episodes"], s["errors"], s["complete"]) == (3, 0, True)
    assert s["sampler"] == "ragdp-ve" and s["num_steps"] == 40 and s["nfe_per_call"] == 10
    assert s["success_rate"] == s["successes"] / 3
    lo, hi = s["ci95"]
    assert 0 <= lo <= s["success_rate"] <= hi <= 1
    records = [json.loads(x) for x in read_lines(records_path(out))]
    calls = [ms for r in records for ms in r["call_ms"]]
    server_ms = [i["timing_ms"]["total"] for r in records for i in r["call_info"]]
    assert s["call_latency_ms"]["p50"] == pytest.approx(float(np.percentile(calls, 50)))
    assert s["server_compute_ms"]["p99"] == pytest.approx(float(np.percentile(server_ms, 99)))
    assert all(c >= t for c, t in zip(calls, server_ms))   # a round trip contains the server
    assert set(s["milestones"]) == {"nut_grasped"} and 0 <= s["milestones"]["nut_grasped"] <= 1
    lines = [json.loads(x) for x in read_lines(records_path(out))]
    assert sorted(r["seed"] for r in lines) == [100000, 100001, 100002]
    for r in lines:
        assert r["length"] == 24 and r["calls"] == 3 and len(r["call_ms"]) == 3
        assert r["score"]["nut_grasped"] in (0.0, 1.0)
        assert r["call_info"][0]["retrieval"]["demo"].startswith("demo_")


def test_rollout_is_reproducible_for_the_same_seeds(server, tmp_path):
    def run(name, envs):
        out = tmp_path / f"{name}.json"
        rollout("--task", "square_ph", "--server", server.http, "--policy", "square_ph-ddpm",
                "--sampler", "ddpm", "--num-steps", 10, "--episodes", 2, "--num-envs", envs,
                "--max-steps", 16, "--out", out)
        return {r["seed"]: r["score"]
                for r in map(json.loads, read_lines(records_path(out)))}
    assert run("a", 1) == run("b", 2)


@pytest.mark.slow
def test_resume_refuses_episodes_of_another_policy(server, tmp_path):
    out = tmp_path / "f.json"
    args = ["--task", "square_ph", "--server", server.http, "--policy", "square_ph-edm",
            "--sampler", "dpmpp", "--num-steps", 2, "--episodes", 2, "--num-envs", 1,
            "--max-steps", 8, "--out", out]
    rollout(*args)
    s = json.loads(out.read_text())
    assert len(s["policy_fingerprint"]) == 64
    episodes = records_path(out).read_bytes()
    # as if another bundle (other weights) had made these episodes
    out.write_text(json.dumps({**s, "policy_fingerprint": "f" * 64}))
    r = rollout(*args, "--resume", check=False)
    assert r.returncode == 2 and "fingerprint ffffffffffff" in r.stderr
    assert records_path(out).read_bytes() == episodes      # nothing lost
    out.write_text(json.dumps(s))                                  # the same policy: resumes
    rollout(*args, "--episodes", 3, "--resume")
    assert json.loads(out.read_text())["episodes"] == 3
    assert (s["sampler"], s["num_steps"], s["leap_ratio"], s["base"], s["max_steps"]) == \
        ("dpmpp", 2, 0.0, "dpmpp", 8)
    # another configuration is never merged into these episodes
    for change, words in ((["--num-steps", 4], "num_steps 2 -> 4"),
                          (["--max-steps", 9], "max_steps 8 -> 9"),
                          (["--seed", 5], "first seed 100000 -> 5"),
                          (["--sampler", "euler"], "sampler 'dpmpp' -> 'euler'")):
        r = rollout(*args, *change, "--resume", check=False)
        assert r.returncode == 2 and "another configuration" in r.stderr and words in r.stderr
    assert json.loads(out.read_text())["episodes"] == 3


def test_bad_request_fails_fast_with_a_message(server, tmp_path):
    r = rollout("--task", "square_ph", "--server", server.http, "--policy", "square_ph-ddpm",
                "--sampler", "heun", "--episodes", 1, "--out", tmp_path / "x.json", check=False)
    assert r.returncode == 2 and "sampler 'heun' is not offered by square_ph-ddpm" in r.stderr
    assert not records_path(tmp_path / "x.json").exists()
    r = rollout("--task", "square_ph", "--server", server.http, "--policy", "nope", check=False)
    assert r.returncode == 2 and "no policy 'nope'" in r.stderr
    r = rollout("--task", "pusht", "--server", server.http, "--policy", "square_ph-ddpm",
                check=False)
    assert r.returncode == 2 and "task 'pusht' provides" in r.stderr
    # no served policy can run the task: no command that cannot work is suggested
    r = rollout("--task", "pusht", "--server", server.http, check=False)
    assert r.returncode == 2 and "none of the served policies can run task 'pusht'" in r.stderr
    assert "--policy square_ph" not in r.stderr and "Traceback" not in r.stderr
    r = rollout("--task", "square_ph", "--server", "http://127.0.0.1:1", "--retry-budget", 0,
                check=False)
    assert r.returncode == 2 and "Connect" in r.stderr
    # the tiny bundle declares no default policy: only --task is a real ambiguity
    r = rollout("--task", "square_ph", "--server", server.http, check=False)
    assert r.returncode == 2 and "none is the declared default" in r.stderr
    assert "python -m client.rollout --task square_ph --policy square_ph-edm" in r.stderr
    # --sampler alone picks the one policy that offers it
    r = rollout("--task", "square_ph", "--server", server.http, "--sampler", "heun",
                "--num-steps", 2, "--episodes", 1, "--max-steps", 8, "--num-envs", 1,
                "--out", tmp_path / "h.json", check=False)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "h.json").read_text())["policy"] == "square_ph-edm"


@pytest.mark.slow
def test_default_names_hold_the_request_and_a_complete_result_is_kept(server, tmp_path):
    """Without --out: two runs that differ only in start_sigma write two results; the same
    run again without --resume or --overwrite is refused and leaves the result as it was;
    --overwrite replaces it. The summary goes to stdout, so `> file` keeps it."""
    env = {**os.environ, "RAGDP_RESULTS": str(tmp_path)}
    base = ["--task", "square_ph", "--server", server.http, "--policy", "square_ph-edm",
            "--sampler", "ragdp-warm", "--num-steps", 1, "--episodes", 1, "--num-envs", 1,
            "--max-steps", 8]
    for sigma in (1.0, 2.0):
        r = rollout(*base, "--start-sigma", sigma, env=env)
        assert "round trip ms" in r.stdout and "results: " in r.stdout, r.stdout
        assert "round trip ms" not in r.stderr
    files = sorted((tmp_path / "rollouts").glob("*.json"))
    assert [json.loads(f.read_text())["start_sigma"] for f in files] == [1.0, 2.0], files
    assert all("ragdp-warm" in f.name and "max8" in f.name for f in files)
    first, kept = files[0], files[0].read_bytes()
    episodes = records_path(first).read_bytes()
    r = rollout(*base, "--start-sigma", 1.0, env=env, check=False)
    assert r.returncode == 2 and "holds a complete result" in r.stderr, r.stderr
    assert "--overwrite" in r.stderr and "Traceback" not in r.stderr
    assert first.read_bytes() == kept and records_path(first).read_bytes() == episodes
    rollout(*base, "--start-sigma", 1.0, "--resume", env=env)          # --resume: as before
    assert json.loads(first.read_text())["episodes"] == 1
    rollout(*base, "--start-sigma", 1.0, "--overwrite", "--seed", 100001, "--out", first,
            env=env)
    assert json.loads(first.read_text())["seeds"] == [100001, 100001]


@pytest.mark.slow
def test_a_rollout_waits_for_its_policys_fast_engine(tiny_bundle, tmp_path):
    """A server that has just become ready serves on the eager network while its engines
    build (fast start): the rollout's episodes run once its policy's engine is in."""
    srv = ServerProcess(tiny_bundle, None, None, "--backend", "auto", "--cache-dir",
                        str(tmp_path / "cache"))      # the suite's servers run eager
    try:
        listed = httpx.get(f"{srv.http}/v1/policies", timeout=10).json()["policies"]
        assert {p["engine"] for p in listed} <= {"building", "ready"}
        out = tmp_path / "w.json"
        r = rollout("--task", "square_ph", "--server", srv.http, "--policy", "square_ph-ddpm",
                    "--sampler", "ddim", "--num-steps", 2, "--episodes", 1, "--num-envs", 1,
                    "--max-steps", 8, "--out", out)
        assert json.loads(out.read_text())["engine"] == "ready"
        if "waiting up to" in r.stderr:             # it found the engine still building
            assert "square_ph-ddpm: engine ready after" in r.stderr, r.stderr
        r = rollout("--task", "square_ph", "--server", srv.http, "--policy", "square_ph-ddpm",
                    "--sampler", "ddim", "--num-steps", 2, "--episodes", 1, "--num-envs", 1,
                    "--max-steps", 8, "--out", tmp_path / "now.json", "--engine-wait", 0)
        assert "waiting" not in r.stderr
    finally:
        srv.kill()


@pytest.mark.slow
def test_server_killed_mid_run_records_errors_then_resume_completes(tiny_bundle, tmp_path):
    srv = ServerProcess(tiny_bundle)
    out = tmp_path / "k.json"
    args = ["--task", "square_ph", "--server", srv.http, "--policy", "square_ph-edm",
            "--sampler", "dpmpp", "--num-steps", 2, "--episodes", 4, "--num-envs", 1,
            "--max-steps", 120, "--timeout", 2, "--retry-budget", 1, "--out", out]
    proc = subprocess.Popen([sys.executable, "-m", "client.rollout", "--no-progress",
                             *map(str, args)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=interruptible)
    jsonl = records_path(out)
    deadline = time.time() + 300
    while time.time() < deadline and not read_lines(jsonl):
        time.sleep(0.2)
    srv.kill()
    proc.communicate(timeout=300)
    s = json.loads(out.read_text())
    assert s["episodes"] >= 1 and s["errors"] >= 1 and s["episodes"] + s["errors"] == 4
    assert s["complete"] is False
    errored = [r for r in map(json.loads, read_lines(jsonl)) if r["error"]]
    assert all(("Connect" in r["error"] or "UNAVAILABLE" in r["error"] or "Timeout" in r["error"])
               and not r["success"] for r in errored)
    finished_before = {r["seed"] for r in map(json.loads, read_lines(jsonl))
                       if not r["error"]}
    srv = ServerProcess(tiny_bundle, srv.http_port, srv.grpc_port)
    try:
        rollout(*args, "--resume")
    finally:
        srv.kill()
    s = json.loads(out.read_text())
    assert (s["episodes"], s["errors"], s["complete"]) == (4, 0, True)
    lines = [json.loads(x) for x in read_lines(jsonl)]
    rerun = [r["seed"] for r in lines if r["seed"] in finished_before]
    assert len(rerun) == len(finished_before)        # finished seeds were not repeated


def _start_rollout(server, out: Path, episodes: int, num_envs: int, max_steps: int):
    """A background `client.rollout` (tiny DDIM-3 policy) that takes SIGINT."""
    return subprocess.Popen([sys.executable, "-m", "client.rollout", "--no-progress", "--task",
                             "square_ph", "--server", server.http, "--policy", "square_ph-ddpm",
                             "--sampler", "ddim", "--num-steps", "3", "--episodes", str(episodes),
                             "--num-envs", str(num_envs), "--max-steps", str(max_steps),
                             "--out", str(out)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=interruptible)


@pytest.mark.slow
def test_ctrl_c_leaves_a_valid_partial_result(server, tmp_path):
    out = tmp_path / "c.json"
    proc = _start_rollout(server, out, episodes=500, num_envs=1, max_steps=64)
    jsonl = records_path(out)
    deadline = time.time() + 300
    while time.time() < deadline and not read_lines(jsonl):
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    s = json.loads(out.read_text())
    assert s["complete"] is False and 1 <= s["episodes"] < 500
    assert s["episodes"] == len(read_lines(jsonl))


def _act_requests(http: str) -> float:
    text = httpx.get(f"{http}/metrics", timeout=10).text
    return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
               if line.startswith("ragdp_requests_total{"))


@pytest.mark.slow
def test_interrupt_of_the_client_alone_stops_running_episodes(server, tmp_path):
    """SIGINT to the rollout process only (as `kill -INT` or a supervisor sends it; the workers
    ignore SIGINT anyway) must not wait for the workers' episodes: here one would run for
    minutes."""
    out = tmp_path / "i.json"
    before = _act_requests(server.http)
    proc = _start_rollout(server, out, episodes=2, num_envs=2, max_steps=50000)
    deadline = time.time() + 300
    while time.time() < deadline and _act_requests(server.http) < before + 20:
        time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    s = json.loads(out.read_text())
    assert s["complete"] is False and s["episodes"] == 0


def test_client_package_never_imports_torch():
    code = ("import sys, client.rollout, client.demo, client.sweep, ragdp_client, envs.runner,"
            " envs.tasks;"
            "envs.tasks.make_env('square_ph');"
            "bad = [m for m in sys.modules if m == 'torch' or m.startswith('torch.')];"
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True,
                   env={**os.environ, "MUJOCO_GL": "disable"})


@pytest.mark.slow
def test_sweep_runs_a_custom_grid_resumes_and_writes_table_and_plots(server, tmp_path):
    grid = tmp_path / "grid.yaml"
    grid.write_text(
        "- {name: base, policy: edm, sampler: dpmpp, num_steps: 4}\n"
        "- {name: fast, policy: edm, sampler: dpmpp, num_steps: 2, reference: base}\n"
        "- {name: rag, policy: square_ph-edm, sampler: ragdp-ve, leap_ratio: 0.95, "
        "reference: base}\n")
    out = tmp_path / "sweep"
    args = [sys.executable, "-m", "client.sweep", "--no-progress", "--task", "square_ph",
            "--grid", grid, "--server", server.http, "--episodes", 2, "--num-envs", 2,
            "--max-steps", 16, "--out", out]
    subprocess.run(list(map(str, args)), cwd=ROOT, check=True, capture_output=True, timeout=600)
    rows = {r["config"]: r for r in __import__("csv").DictReader(open(out / "table.csv"))}
    assert set(rows) == {"base", "fast", "rag"}
    assert float(rows["fast"]["nfe"]) == 2 and float(rows["rag"]["nfe"]) == 2
    assert "| rag | ragdp-ve | 2.0 |" in (out / "table.md").read_text()
    assert (out / "success_vs_steps.png").stat().st_size > 1000
    assert (out / "success_vs_latency.png").stat().st_size > 1000
    again = subprocess.run(list(map(str, args)), cwd=ROOT, check=True, capture_output=True,
                           text=True, timeout=600)
    assert again.stderr.count("done earlier") == 3
    # a finished row recorded with another policy fingerprint is neither reused nor redone
    fast = out / "fast.json"
    recorded = json.loads(fast.read_text())
    fast.write_text(json.dumps({**recorded, "policy_fingerprint": "e" * 64}))
    other = subprocess.run(list(map(str, args)), cwd=ROOT, capture_output=True, text=True,
                           timeout=600)
    assert other.returncode == 2 and "fingerprint eeeeeeeeeeee" in other.stderr
    assert json.loads(fast.read_text())["episodes"] == 2
    # nor one of another configuration (seeds, max_steps, steps): refused with a message
    fast.write_text(json.dumps(recorded))
    for flag, value, words in (("--seed", 7, "first seed 100000 -> 7"),
                               ("--max-steps", 17, "max_steps 16 -> 17")):
        changed = list(map(str, args))
        if flag in changed:
            changed[changed.index(flag) + 1] = str(value)
        else:
            changed += [flag, str(value)]
        r = subprocess.run(changed, cwd=ROOT, capture_output=True, text=True, timeout=600)
        assert r.returncode == 2 and "another configuration" in r.stderr and words in r.stderr
    assert json.loads(fast.read_text()) == recorded


@pytest.mark.slow
def test_only_task_runs_the_bundles_declared_default(tiny_bundle, tmp_path):
    """`python -m client.rollout --task square_ph` needs no --policy when the bundle declares
    its default (the shipped ones do: EDM with RAGDP-VE)."""
    import shutil
    bundle = tmp_path / "with-default"
    shutil.copytree(tiny_bundle, bundle)
    subprocess.run([sys.executable, "-m", "ragdp.bundle", "defaults", str(bundle), "--policy",
                    "edm", "--sampler", "ragdp-ve", "--leap-ratio", "0.875", "--make-default"],
                   cwd=ROOT, check=True, capture_output=True, timeout=120)
    srv = ServerProcess(bundle)
    try:
        out = tmp_path / "d.json"
        r = rollout("--task", "square_ph", "--server", srv.http, "--episodes", 1,
                    "--num-envs", 1, "--max-steps", 8, "--out", out, check=False)
        assert r.returncode == 0, r.stderr
        s = json.loads(out.read_text())
        assert (s["policy"], s["sampler"], s["leap_ratio"], s["nfe_per_call"]) == \
            ("square_ph-edm", "ragdp-ve", 0.875, 5.0)
    finally:
        srv.kill()
