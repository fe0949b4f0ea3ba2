"""LeRobotDatasets (v2.1 and v3.0, written by LeRobot's own writer from scripted-expert Push-T
demonstrations: scripts/lerobot_fixtures.py) as demonstrations and knowledge bases."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ragdp.bundle import load_bundle
from ragdp.convert import convert
from ragdp.kb.__main__ import build
from ragdp.lerobot_dataset import LeRobotDataset, LeRobotDatasetError, is_lerobot_dataset

FIXTURES = Path(__file__).parent / "fixtures" / "lerobot"
V3, V21 = FIXTURES / "pusht_v3", FIXTURES / "pusht_v21"
KEYS = ["observation.state", "observation.environment_state"]


@pytest.mark.parametrize("root", [V3, V21], ids=["v3.0", "v2.1"])
def test_reads_every_episode_as_lerobot_indexed_it(root):
    ds = LeRobotDataset(root)
    episodes = ds.read(KEYS)
    lengths = ds.episode_lengths()
    assert episodes.indices == sorted(lengths) == list(range(ds.info["total_episodes"]))
    assert [len(o) for o in episodes.obs] == [lengths[i] for i in episodes.indices]
    assert sum(len(a) for a in episodes.actions) == ds.info["total_frames"]
    assert episodes.dims == {"observation.state": 2, "observation.environment_state": 16}
    # the statistics LeRobot computed from the frames when it wrote the dataset
    stats = ds.stats()
    obs, actions = np.concatenate(episodes.obs), np.concatenate(episodes.actions)
    for key, values in [("observation.state", obs[:, :2]),
                        ("observation.environment_state", obs[:, 2:]), ("action", actions)]:
        np.testing.assert_allclose(values.min(0), stats[key]["min"], rtol=1e-6)
        np.testing.assert_allclose(values.max(0), stats[key]["max"], rtol=1e-6)
        np.testing.assert_allclose(values.mean(0), stats[key]["mean"], rtol=1e-4)


def test_v21_and_v3_layouts_hold_the_same_demonstrations():
    a, b = LeRobotDataset(V3).read(KEYS), LeRobotDataset(V21).read(KEYS)
    assert a.indices == b.indices
    for x, y in zip(a.obs + a.actions, b.obs + b.actions):
        np.testing.assert_array_equal(x, y)
    assert LeRobotDataset(V3).version == "v3.0" and LeRobotDataset(V21).version == "v2.1"


def test_splits_and_episode_subsets():
    ds = LeRobotDataset(V3)
    assert ds.split("train") == list(range(12))
    sub = ds.read(KEYS, [3, 1])
    assert sub.indices == [1, 3] and sub.names == ["episode_1", "episode_3"]
    with pytest.raises(LeRobotDatasetError, match="no split 'valid'"):
        ds.split("valid")


def _copy(tmp_path: Path, root: Path) -> Path:
    dst = tmp_path / root.name
    shutil.copytree(root, dst)
    return dst


def test_refuses_unknown_and_video_features(tmp_path):
    root = _copy(tmp_path, V3)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"]["observation.images.top"] = {"dtype": "video", "shape": [96, 96, 3]}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    ds = LeRobotDataset(root)
    with pytest.raises(LeRobotDatasetError, match="'observation.velocity' is not in the dataset"):
        ds.read(["observation.velocity"])
    with pytest.raises(LeRobotDatasetError, match="'observation.images.top' is a video feature"):
        ds.read(["observation.images.top"])


def test_refuses_frames_that_disagree_with_the_episode_index(tmp_path):
    root = _copy(tmp_path, V21)
    (root / "data" / "chunk-000" / "episode_000004.parquet").unlink()
    with pytest.raises(LeRobotDatasetError, match="episode index"):
        LeRobotDataset(root).read(KEYS)


def test_refuses_an_unknown_codebase_version(tmp_path):
    root = _copy(tmp_path, V3)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["codebase_version"] = "v1.6"
    (root / "meta" / "info.json").write_text(json.dumps(info))
    assert is_lerobot_dataset(root)
    with pytest.raises(LeRobotDatasetError, match="codebase_version 'v1.6'"):
        LeRobotDataset(root)


@pytest.fixture
def bundle_without_kb(tmp_path) -> Path:
    """The Push-T policy converted without --data: no knowledge base yet."""
    out = convert(FIXTURES / "pusht_ddpm" / "checkpoint", tmp_path / "bundle")
    assert load_bundle(out).kb is None
    return out


@pytest.mark.parametrize("root", [V3, V21], ids=["v3.0", "v2.1"])
def test_kb_build_from_a_lerobot_dataset_retrieves_each_windows_own_frame(bundle_without_kb,
                                                                           root):
    proc = subprocess.run([sys.executable, "-m", "ragdp.kb", "build", "--bundle",
                           str(bundle_without_kb), "--data", str(root)],
                          check=False, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    b = load_bundle(bundle_without_kb)
    kb, To = b.kb, b.manifest.horizons.n_obs_steps
    assert b.manifest.kb_sources[-1]["path"] == str(root)
    episodes = LeRobotDataset(root).read(KEYS)
    window_spec = b.manifest.horizons.window
    checked = 0
    for e in (0, 5, 11):
        obs = episodes.obs[e]
        last = int(window_spec.starts(len(obs))[-1]) + To - 1    # the last window's frame
        for f in (To, len(obs) // 2, last):
            window = obs[f - To + 1:f + 1][None]
            r = kb.retrieve(window, k=1)
            assert r.distances[0, 0] < 1e-4
            assert (kb.demo_names[r.demo[0, 0]], int(r.step[0, 0])) == (f"episode_{e}", f)
            checked += 1
    assert checked == 9
    # and the policy serves RAGDP-VP from it
    p = b.policies["diffusion"]
    plan = p.plan(sampler="ragdp-vp", num_steps=100, leap_ratio=0.9)
    res = p.act(episodes.obs[5][:To][None], plan, [0])
    assert res.nfe == 10 and np.isfinite(res.actions).all()


def test_kb_build_takes_a_split_and_refuses_other_features(bundle_without_kb, tmp_path):
    kb = build(str(bundle_without_kb), str(V3), filter="train")
    assert len(kb.demo_names) == 12
    root = _copy(tmp_path, V3)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"]["observation.state"]["shape"] = [3]
    (root / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(LeRobotDatasetError, match="holds 2766 values for 1383 frames"):
        build(str(bundle_without_kb), str(root))
