"""The LeRobot user's path through ragdp's own parts: a task's demonstrations as a
LeRobotDataset (`python -m envs.to_lerobot`), the one task -> LeRobot feature mapping
(`TaskSpec.lerobot_features`) as the converter, the rollout client and the evaluator use it, and
a converted LeRobot policy rolled out on Push-T by `python -m client.rollout --task pusht` (a
real server on loopback ports) and by `python -m envs.evaluate`.

The layout is checked against the dataset LeRobot 0.4.4 itself wrote (tests/fixtures/lerobot/
pusht_v3, scripts/lerobot_fixtures.py); that LeRobot's own LeRobotDataset reads an export was
checked in LeRobot's venv (docs/byo-policy.md), which CI does not have."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from test_client import ServerProcess

from envs.tasks import get_task
from ragdp.bundle import load_bundle
from ragdp.lerobot_dataset import LeRobotDataset
from ragdp.robomimic import RobomimicWriter
from ragdp.sampling import PARTIAL_DEFAULTS

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = Path(__file__).parent / "fixtures" / "lerobot"
LEROBOT_WRITTEN = FIXTURES / "pusht_v3"
CHECKPOINT = FIXTURES / "pusht_ddpm" / "checkpoint"
KEYS = ["observation.state", "observation.environment_state"]


def write_pusht(path: Path, lengths=(12, 9, 15, 11, 10), valid=("demo_1",)) -> dict:
    """A robomimic file of Push-T's layout with smooth random values; `valid` demos masked
    apart (not the last ones, so the export must reorder)."""
    rng = np.random.default_rng(0)
    demos = {}
    with RobomimicWriter(path, {"env_name": "gym_pusht/PushT-v0", "type": 2,
                                "env_kwargs": {}, "task": "pusht"}) as w:
        for n in lengths:
            obs = {"agent_pos": rng.uniform(20, 500, (n, 2)).astype(np.float32),
                   "environment_state": rng.uniform(20, 500, (n, 16)).astype(np.float32)}
            act = rng.uniform(20, 500, (n, 2)).astype(np.float32)
            name = w.add_demo(obs=obs, actions=act, rewards=np.zeros(n), dones=np.zeros(n),
                              states=np.zeros((n, 5)), final_obs={k: v[-1] for k, v in obs.items()})
            demos[name] = (obs, act)
        w.set_mask("train", [d for d in demos if d not in valid])
        w.set_mask("valid", list(valid))
        w.commit()
    return demos


def export(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "envs.to_lerobot", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120, check=False)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("to_lerobot")
    demos = write_pusht(root / "pusht.hdf5")
    proc = export("--task", "pusht", "--data", str(root / "pusht.hdf5"), "--out",
                  str(root / "pusht-lerobot"))
    assert proc.returncode == 0, proc.stderr
    assert "observation.environment_state spans" in proc.stderr     # the normalisation trap
    return root / "pusht-lerobot", demos


def test_export_holds_the_demonstrations_under_lerobots_names(dataset):
    root, demos = dataset
    ds = LeRobotDataset(root)
    order = ["demo_0", "demo_2", "demo_3", "demo_4", "demo_1"]     # train split, then valid
    assert ds.split("train") == [0, 1, 2, 3] and ds.split("valid") == [4]
    episodes = ds.read(KEYS)
    for i, name in enumerate(order):
        obs, act = demos[name]
        want = np.concatenate([obs["agent_pos"], obs["environment_state"]], axis=1)
        np.testing.assert_array_equal(episodes.obs[i], want)
        np.testing.assert_array_equal(episodes.actions[i], act)
    stats = ds.stats()
    frames = np.concatenate(episodes.obs)
    for key, values in [("observation.state", frames[:, :2]),
                        ("observation.environment_state", frames[:, 2:]),
                        ("action", np.concatenate(episodes.actions))]:
        np.testing.assert_allclose(stats[key]["min"], values.min(0))
        np.testing.assert_allclose(stats[key]["max"], values.max(0))
        np.testing.assert_allclose(stats[key]["mean"], values.mean(0), rtol=1e-6)
        np.testing.assert_allclose(stats[key]["std"], values.std(0), rtol=1e-5)
        np.testing.assert_allclose(stats[key]["q50"], np.quantile(values, 0.5, axis=0),
                                   rtol=1e-6)
        assert stats[key]["count"] == [len(values)]
    assert ds.source_task() == "pusht" and ds.fps == 10
    assert ds.info["total_frames"] == len(frames) == 57


def test_export_has_the_layout_lerobot_writes(dataset):
    """Column for column what LeRobot 0.4.4's own writer produced for the fixture."""
    root, _ = dataset
    ours, theirs = (json.loads((r / "meta" / "info.json").read_text())
                    for r in (root, LEROBOT_WRITTEN))
    assert set(ours) == set(theirs)
    for key in ("codebase_version", "data_path", "video_path", "chunks_size", "fps",
                "total_tasks", "features"):
        assert ours[key] == theirs[key], key
    for rel in ("data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet",
                "meta/tasks.parquet"):
        a, b = pq.read_schema(root / rel), pq.read_schema(LEROBOT_WRITTEN / rel)
        assert [(f.name, str(f.type)) for f in a] == [(f.name, str(f.type)) for f in b], rel
    pandas = json.loads(pq.read_schema(root / "meta/tasks.parquet").metadata[b"pandas"])
    assert pandas["index_columns"] == ["__index_level_0__"]
    ours_stats, their_stats = (json.loads((r / "meta" / "stats.json").read_text())
                               for r in (root, LEROBOT_WRITTEN))
    assert {k: sorted(v) for k, v in ours_stats.items()} == \
        {k: sorted(v) for k, v in their_stats.items()}
    ep = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["length"] for e in ep] == [12, 15, 11, 10, 9]
    assert [e["dataset_from_index"] for e in ep] == [0, 12, 27, 38, 48]


def test_export_refuses_bad_input_with_exit_2(dataset, tmp_path):
    root, _ = dataset
    src = tmp_path / "p.hdf5"
    write_pusht(src, lengths=(5, 6), valid=())
    again = export("--task", "pusht", "--data", str(src), "--out", str(root))
    assert again.returncode == 2 and "exists: pass --overwrite" in again.stderr
    other = export("--task", "square_ph", "--data", str(src), "--out", str(tmp_path / "x"))
    assert other.returncode == 2 and "task 'pusht', not 'square_ph'" in other.stderr
    missing = export("--task", "pusht", "--data", str(tmp_path / "none.hdf5"), "--out",
                     str(tmp_path / "y"))
    assert missing.returncode == 2 and not (tmp_path / "y").exists()
    replaced = export("--task", "pusht", "--data", str(src), "--out", str(tmp_path / "z"))
    assert replaced.returncode == 0
    replaced = export("--task", "pusht", "--data", str(src), "--out", str(tmp_path / "z"),
                      "--overwrite")
    assert replaced.returncode == 0 and LeRobotDataset(tmp_path / "z").split("train") == [0, 1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.hdf5", "z"]   # nothing staged


def test_observation_index_puts_a_task_into_lerobots_order():
    pusht = get_task("pusht")
    assert pusht.observation_index(KEYS, {KEYS[0]: 2, KEYS[1]: 16}) is None
    assert pusht.observation_index(["agent_pos", "environment_state"],
                                   {"agent_pos": 2, "environment_state": 16}) is None
    square = get_task("square_ph")      # flat: object 14, eef_pos 3, eef_quat 4, gripper 2
    index = square.observation_index(KEYS, {KEYS[0]: 9, KEYS[1]: 14})
    flat = np.arange(23.0)
    np.testing.assert_array_equal(flat[index], np.r_[np.arange(14, 23), np.arange(14)])
    with pytest.raises(ValueError, match="sizes differ"):
        pusht.observation_index(KEYS, {KEYS[0]: 3, KEYS[1]: 16})
    with pytest.raises(ValueError, match="not each of"):
        pusht.observation_index(KEYS[:1], {KEYS[0]: 2})
    with pytest.raises(ValueError, match="unknown to the task"):
        pusht.observation_index(["observation.velocity"], {"observation.velocity": 18})


def run(module: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=600, check=False,
                          env={**__import__("os").environ, "MUJOCO_GL": "disable"})


def test_a_converted_policy_rolls_out_on_pusht_as_written(dataset, tmp_path):
    """Converted with --data from an envs.to_lerobot export (the task comes from it), the
    LeRobot-named policy runs under `client.rollout --task pusht` over HTTP at its default
    request (ragdp-warm) and under `envs.evaluate --task pusht`; another task is refused."""
    root, _ = dataset
    bundle = tmp_path / "bundle"
    conv = run("ragdp.convert", "lerobot", "--checkpoint", str(CHECKPOINT), "--out", str(bundle),
               "--data", str(root), "--filter", "train")
    assert conv.returncode == 0, conv.stderr
    p = load_bundle(bundle).policies["diffusion"]
    assert p.task == "pusht" and p.observation.keys == KEYS and p.spec.defaults.sampler == \
        "ragdp-warm" and len(p.kb) > 0
    ev = run("envs.evaluate", "--bundle", str(bundle), "--task", "pusht", "--episodes", "1",
             "--max-steps", "16", "--workers", "1", "--no-progress", "--backend", "eager")
    assert ev.returncode == 0, ev.stderr
    assert json.loads(ev.stdout)["episodes"] == 1
    wrong = run("envs.evaluate", "--bundle", str(bundle), "--task", "square_ph", "--episodes",
                "1", "--no-progress")
    assert wrong.returncode == 2 and "task 'square_ph' provides" in wrong.stderr
    server = ServerProcess(bundle)
    try:
        out = tmp_path / "rollout.json"
        ro = run("client.rollout", "--task", "pusht", "--server", server.http, "--episodes",
                 "1", "--max-steps", "16", "--num-envs", "1", "--no-progress", "--out", str(out))
        assert ro.returncode == 0, ro.stderr
        s = json.loads(out.read_text())
        assert s["episodes"] == 1 and s["errors"] == 0 and s["sampler"] == "ragdp-warm"
        assert s["nfe_per_call"] == PARTIAL_DEFAULTS["vp"][0]
    finally:
        server.kill()


def test_a_sampler_no_policy_serves_is_refused_with_what_they_serve(tmp_path):
    """Without a knowledge base a converted policy serves no retrieval sampler (ragdp-vp;
    ragdp-warm it serves, from its previous chunk): the refusal says why and suggests commands
    that would run, never the refused one again."""
    bundle = tmp_path / "plain"
    conv = run("ragdp.convert", "lerobot", "--checkpoint", str(CHECKPOINT), "--out", str(bundle),
               "--task", "pusht")
    assert conv.returncode == 0, conv.stderr
    server = ServerProcess(bundle)
    try:
        ro = run("client.rollout", "--task", "pusht", "--server", server.http, "--sampler",
                 "ragdp-vp", "--episodes", "1", "--out", str(tmp_path / "r.json"))
    finally:
        server.kill()
    assert ro.returncode == 2
    assert "offers sampler 'ragdp-vp'" in ro.stderr and "needs a knowledge base" in ro.stderr
    assert "--sampler {ddpm,ddim,dpmpp,ragdp-warm}" in ro.stderr
    assert "--sampler ragdp-vp\n" not in ro.stderr + "\n"
