"""`python -m ragdp.kb build`: rebuild or extend a bundle's knowledge base, weights untouched."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from ragdp.bundle import load_bundle
from ragdp.dataset import load_training_data
from ragdp.kb.__main__ import build
from ragdp.robomimic import RobomimicFormatError, RobomimicWriter


@pytest.fixture
def bundle(tiny_bundle, tmp_path):
    dst = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, dst)
    return dst


def test_rebuild_with_hnsw_and_extend(bundle, square_demos):
    before = json.loads((bundle / "bundle.json").read_text())
    n0 = len(load_bundle(bundle).kb)
    subprocess.run([sys.executable, "-m", "ragdp.kb", "build", "--bundle", str(bundle),
                    "--data", str(square_demos), "--index", "HNSW16",
                    "--search-params", "efSearch=64"], check=True)
    b = load_bundle(bundle)
    assert b.kb.index_factory == "HNSW16"
    assert len(b.kb) > n0          # all demos of the file, not only the train split
    after = json.loads((bundle / "bundle.json").read_text())
    for name in ("ddpm.safetensors", "edm.safetensors"):
        assert after["files"][name] == before["files"][name]
    assert after["kb_sources"][-1]["mode"] == "rebuild"
    n1 = len(b.kb)
    kb = build(str(bundle), str(square_demos), extend=True)
    assert len(kb) == 2 * n1
    assert kb.demo_names[-1].startswith(str(square_demos) + ":")
    b = load_bundle(bundle)
    assert [s["mode"] for s in b.manifest.kb_sources] == ["rebuild", "extend"]
    # the extended knowledge base still serves retrieval through the policy
    obs = np.stack([d[:2] for d in load_training_data(square_demos).train.obs[:2]])
    p = b.policies["edm"]
    r = p.act(obs, p.plan(sampler="ragdp-ve", leap_ratio=0.75), [0, 1])
    assert [x["distance"] for x in r.retrieval] == pytest.approx([0, 0], abs=1e-3)


def test_a_file_with_other_observations_is_refused(bundle, tmp_path):
    path = tmp_path / "other.hdf5"
    with RobomimicWriter(path, {"env_name": "NutAssemblySquare", "type": 1, "env_kwargs": {}}) as w:
        n = 20
        obs = {"object": np.zeros((n, 10)), "robot0_eef_pos": np.zeros((n, 3)),
               "robot0_eef_quat": np.zeros((n, 4)), "robot0_gripper_qpos": np.zeros((n, 2))}
        w.add_demo(obs=obs, actions=np.zeros((n, 7)), rewards=np.zeros(n), dones=np.zeros(n),
                   states=np.zeros((n, 3)), final_obs={k: v[0] for k, v in obs.items()})
    with pytest.raises(RobomimicFormatError, match="observation dims"):
        build(str(bundle), str(path))
