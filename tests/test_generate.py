"""Demo generation through the CLI on the real simulators, read back, replay, interrupt/resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "disable")
pytest.importorskip("robosuite", reason="robosuite (the 'sim' extra) is not installed")

from procs import interruptible

from envs.tasks import get_task
from ragdp.robomimic import open_dataset, read_demos

ROOT = Path(__file__).resolve().parents[1]
SQUARE_DEMOS = 5


def _cli(task: str, out: Path, demos: int, *extra: str) -> list[str]:
    return [sys.executable, "-m", "envs.generate", "--task", task, "--demos", str(demos),
            "--out", str(out), "--workers", "1", "--seed", "0", "--no-progress", *extra]


def _generate(task: str, out: Path, demos: int, *extra: str, timeout: int = 300
              ) -> subprocess.CompletedProcess[str]:
    return subprocess.run(_cli(task, out, demos, *extra), cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def square_run(tmp_path_factory):
    """Start a Square generation, interrupt it after its first finished attempt, resume it."""
    out = tmp_path_factory.mktemp("gen") / "square_ph.hdf5"
    journal = out.with_name(out.name + ".parts") / "attempts.jsonl"
    proc = subprocess.Popen(_cli("square_ph", out, SQUARE_DEMOS), cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            preexec_fn=interruptible)
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None:
        if journal.exists() and journal.read_text().count("\n") >= 1:
            break
        time.sleep(0.05)
    assert proc.poll() is None, f"generation ended before the interrupt: {proc.communicate()}"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    interrupted = {"returncode": proc.returncode, "stderr": err, "file_after": out.exists(),
                   "journal_after": journal.exists()}
    resumed = _generate("square_ph", out, SQUARE_DEMOS)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    return out, interrupted, resumed


def test_interrupt_leaves_no_file_then_resumes(square_run):
    out, interrupted, resumed = square_run
    assert interrupted["returncode"] == 130, interrupted["stderr"][-2000:]
    assert "rerun the same command to resume" in interrupted["stderr"]
    assert not interrupted["file_after"] and interrupted["journal_after"]
    stats = json.loads(out.with_name(out.name + ".stats.json").read_text())
    assert stats["attempts_resumed"] >= 1 and stats["demos"] == SQUARE_DEMOS
    assert not out.with_name(out.name + ".parts").exists()      # journal removed when done
    assert not list(out.parent.glob(".*partial*"))              # no temp file left behind
    assert f"kept {SQUARE_DEMOS} demos" in resumed.stdout


def test_file_uses_robomimic_layout(square_run):
    out, _, _ = square_run
    spec = get_task("square_ph")
    with h5py.File(out, "r") as f:
        data = f["data"]
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_name"] == "NutAssemblySquare" and env_args["type"] == 1
        assert env_args["env_kwargs"]["control_freq"] == 20
        names = sorted(data.keys(), key=lambda n: int(n.split("_")[1]))
        assert names == [f"demo_{i}" for i in range(SQUARE_DEMOS)]
        total = 0
        for name in names:
            g = data[name]
            n = int(g.attrs["num_samples"])
            total += n
            assert g["actions"].shape == (n, 7) and g["rewards"].shape == (n,)
            assert g["dones"].shape == (n,) and g["dones"][-1] == 1
            assert g["rewards"][-1] == 1.0 and g["states"].shape[0] == n
            for key in spec.obs_keys:
                assert g[f"obs/{key}"].shape == (n, spec.obs_dims[key])
                assert g[f"next_obs/{key}"].shape == (n, spec.obs_dims[key])
            assert g.attrs["seed"] < 100_000
        assert data.attrs["total"] == total
        train, valid = f["mask/train"][()], f["mask/valid"][()]
        assert train.dtype.kind == "S" and valid.dtype.kind == "S" and len(valid) == 1
        assert sorted(list(train) + list(valid)) == sorted(n.encode() for n in names)
        assert json.loads(data.attrs["generation"])["task"] == "square_ph"


def test_read_back(square_run):
    out, _, _ = square_run
    spec = get_task("square_ph")
    with open_dataset(out) as ds:
        ds.validate(spec.obs_keys)
        assert ds.obs_dims() == dict(spec.obs_dims)
    demos = read_demos(out, spec.obs_keys, filter="train")
    assert demos and all(d["actions"].shape[1] == 7 for d in demos)
    assert np.all(np.abs(np.concatenate([d["actions"] for d in demos])) <= 1.0)


def test_replay_reproduces_a_demo(square_run):
    from envs.replay import replay_dataset

    out, _, _ = square_run
    (result,) = replay_dataset(out, demos=1, verbose=False)
    assert result.success, result


def test_existing_output_is_refused(square_run):
    out, _, _ = square_run
    r = _generate("square_ph", out, SQUARE_DEMOS)
    assert r.returncode == 2 and "exists" in r.stderr


@pytest.mark.slow
def test_square_mh_profiles_get_masks(tmp_path):
    out = tmp_path / "square_mh.hdf5"
    r = _generate("square_mh", out, 3)
    assert r.returncode == 0, r.stderr[-3000:]
    with open_dataset(out) as ds:
        assert {f: len(ds.demo_names(f)) for f in ("better", "okay", "worse")} == {
            "better": 1, "okay": 1, "worse": 1}
        profiles = [ds.load(n, []).attrs["profile"] for n in ds.demo_names()]
    assert profiles == ["better", "okay", "worse"]


def _skip_without(module: str) -> None:
    try:
        __import__(module)
    except ImportError as e:
        pytest.skip(f"{module} is not available ({e})")


@pytest.mark.slow
@pytest.mark.parametrize("task, expert_module", [("pusht", "envs.experts.pusht"),
                                                 ("toolhang_ph", "envs.experts.toolhang")])
def test_other_tasks_generate(tmp_path, task, expert_module):
    _skip_without(expert_module)
    out = tmp_path / f"{task}.hdf5"
    r = _generate(task, out, 1, timeout=400)
    assert r.returncode == 0, r.stderr[-3000:]
    spec = get_task(task)
    (demo,) = read_demos(out, spec.obs_keys)
    assert demo["actions"].shape[1] == spec.action_dim
    assert {k: v.shape[1] for k, v in demo["obs"].items()} == dict(spec.obs_dims)
    # replay from the recorded first state (not bit-exact in either simulator, see
    # docs/data.md, but this seed's first demo replays to success in both)
    from envs.replay import replay_dataset
    (result,) = replay_dataset(out, demos=1, verbose=False)
    assert result.steps == len(demo["actions"]) and result.success
