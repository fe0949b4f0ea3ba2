"""`--ray`: rollout and sweep episodes as Ray tasks on a local Ray cluster give the same
episodes, files and summaries as local worker processes, seed for seed. Skipped when Ray is
not installed."""

from __future__ import annotations

import csv
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
from test_client import ServerProcess

from envs.runner import read_lines, records_path

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                                reason="Ray is not installed (pip install './[ray]')")
VARIABLE = ("call_ms", "wall_s")                 # timings differ between any two runs


@pytest.fixture(scope="module")
def server():
    s = ServerProcess(ROOT / "models" / "square_ph")
    yield s
    s.kill()


def run(module: str, *args) -> subprocess.CompletedProcess:
    r = subprocess.run([sys.executable, "-m", module, "--no-progress", *map(str, args)],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


def episodes(out: Path) -> dict[int, dict]:
    recs = [json.loads(x) for x in read_lines(records_path(out))]
    out = {}
    for r in recs:
        info = [{k: v for k, v in i.items() if k not in ("timing_ms", "request_id",
                                                           "batch_size")}
                for i in r.pop("call_info")]
        for k in VARIABLE:
            r.pop(k)
        for i in info:      # float tolerance of batched rows (service/batching.py)
            if i.get("retrieval"):
                i["retrieval"]["distance"] = round(i["retrieval"]["distance"], 2)
        out[r["seed"]] = {**r, "call_info": info}
    return out


@pytest.mark.slow
def test_rollout_on_ray_gives_the_same_episodes_as_local_workers(server, tmp_path):
    base = ["--task", "square_ph", "--server", server.http, "--num-envs", 2, "--max-steps", 40]
    args = [*base, "--episodes", 4]
    run("client.rollout", *args, "--out", tmp_path / "local.json")
    r = run("client.rollout", *args, "--out", tmp_path / "ray.json", "--ray", "local")
    local, on_ray = episodes(tmp_path / "local.json"), episodes(tmp_path / "ray.json")
    assert sorted(on_ray) == [100000, 100001, 100002, 100003]
    assert on_ray == local          # outcome, length, score, every call's seed and retrieval
    assert all(len(e["call_info"]) == 5 for e in on_ray.values())
    a, b = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("local", "ray"))
    assert set(a) == set(b)
    for k in ("complete", "episodes", "errors", "successes", "success_rate", "ci95",
              "policy", "policy_fingerprint", "sampler", "num_steps", "leap_ratio", "seeds"):
        assert a[k] == b[k], k
    assert "success" in r.stdout          # the summary goes to stdout
    # --resume on Ray continues the same file without repeating finished seeds
    run("client.rollout", *base, "--episodes", 5, "--out", tmp_path / "ray.json", "--ray",
        "local", "--resume")
    resumed = episodes(tmp_path / "ray.json")
    assert sorted(resumed) == [100000, 100001, 100002, 100003, 100004]
    assert {s: resumed[s] for s in local} == local


@pytest.mark.slow
def test_sweep_on_ray_writes_the_same_table(server, tmp_path):
    grid = tmp_path / "grid.json"
    grid.write_text(json.dumps([{"name": "edm-dpmpp-2", "policy": "edm", "sampler": "dpmpp",
                                 "num_steps": 2}]))
    args = ["--task", "square_ph", "--server", server.http, "--grid", grid, "--episodes", 2,
            "--num-envs", 2, "--max-steps", 16]
    run("client.sweep", *args, "--out", tmp_path / "local")
    run("client.sweep", *args, "--out", tmp_path / "ray", "--ray", "local")
    def table(d: str) -> list[dict]:
        with open(tmp_path / d / "table.csv") as f:
            return [{k: v for k, v in row.items() if "latency" not in k}
                    for row in csv.DictReader(f)]
    assert table("ray") == table("local")
    assert episodes(tmp_path / "ray" / "edm-dpmpp-2.json") == \
        episodes(tmp_path / "local" / "edm-dpmpp-2.json")
