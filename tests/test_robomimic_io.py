"""Round trip and error reporting of ragdp.robomimic on real HDF5 files (no simulator)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from ragdp.robomimic import (
    RobomimicFormatError,
    RobomimicWriter,
    open_dataset,
    read_demos,
    read_env_args,
)

ENV_ARGS = {"env_name": "NutAssemblySquare", "type": 1, "env_kwargs": {"control_freq": 20}}
DIMS = {"object": 14, "robot0_eef_pos": 3}


def _episode(rng: np.random.Generator, n: int) -> dict:
    obs = {k: rng.normal(size=(n, d)) for k, d in DIMS.items()}
    return dict(obs=obs, final_obs={k: rng.normal(size=d) for k, d in DIMS.items()},
                actions=rng.uniform(-1, 1, (n, 7)), rewards=np.zeros(n),
                dones=np.r_[np.zeros(n - 1), 1], states=rng.normal(size=(n, 45)))


@pytest.fixture
def dataset(tmp_path):
    rng = np.random.default_rng(0)
    episodes = [_episode(rng, n) for n in (5, 8, 3)]
    path = tmp_path / "d.hdf5"
    with RobomimicWriter(path, ENV_ARGS) as w:
        names = [w.add_demo(**ep, attrs={"seed": i}) for i, ep in enumerate(episodes)]
        w.set_mask("train", names[:2])
        w.set_mask("valid", names[2:])
        w.set_attr("generation", {"expert": "test"})
    return path, episodes


def test_layout_uses_robomimic_names(dataset):
    path, episodes = dataset
    with h5py.File(path, "r") as f:
        assert f["data"].attrs["total"] == 16
        assert json.loads(f["data"].attrs["env_args"]) == ENV_ARGS
        g = f["data/demo_1"]
        assert g.attrs["num_samples"] == 8
        assert set(g.keys()) == {"actions", "rewards", "dones", "states", "obs", "next_obs"}
        assert set(g["obs"].keys()) == set(DIMS)
        assert f["mask/train"][()].tolist() == [b"demo_0", b"demo_1"]
        np.testing.assert_array_equal(g["next_obs/object"][:-1], g["obs/object"][1:])
        np.testing.assert_array_equal(g["next_obs/object"][-1], episodes[1]["final_obs"]["object"])


def test_round_trip(dataset):
    path, episodes = dataset
    with open_dataset(path) as ds:
        assert len(ds) == 3 and ds.filters == ["train", "valid"]
        assert ds.env_args == ENV_ARGS
        assert ds.obs_dims() == DIMS
        assert ds.demo_names("valid") == ["demo_2"]
        ds.validate()
        d = ds.load("demo_0", next_obs=True)
        np.testing.assert_array_equal(d.actions, episodes[0]["actions"])
        np.testing.assert_array_equal(d.states, episodes[0]["states"])
        np.testing.assert_array_equal(d.obs["object"], episodes[0]["obs"]["object"])
        assert d.attrs["seed"] == 0 and len(d) == 5
        assert json.loads(ds.attrs["generation"]) == {"expert": "test"}
    demos = read_demos(path, ["robot0_eef_pos", "object"], filter="train")
    assert [d["name"] for d in demos] == ["demo_0", "demo_1"]
    assert demos[1]["obs"]["object"].shape == (8, 14)
    assert demos[1]["obs"]["object"].dtype == np.float32
    assert read_env_args(path)["env_name"] == "NutAssemblySquare"


def test_demo_order_is_numeric(tmp_path):
    rng = np.random.default_rng(1)
    path = tmp_path / "many.hdf5"
    with RobomimicWriter(path, ENV_ARGS) as w:
        for _ in range(12):
            w.add_demo(**_episode(rng, 2))
    with open_dataset(path) as ds:
        assert ds.demo_names()[:3] == ["demo_0", "demo_1", "demo_2"]
        assert ds.demo_names()[-1] == "demo_11"


def test_writer_is_atomic(tmp_path):
    path = tmp_path / "out.hdf5"
    with pytest.raises(RuntimeError), RobomimicWriter(path, ENV_ARGS) as w:
        w.add_demo(**_episode(np.random.default_rng(0), 4))
        raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []


def test_writer_rejects_inconsistent_arrays(tmp_path):
    ep = _episode(np.random.default_rng(0), 4)
    ep["states"] = ep["states"][:3]
    with RobomimicWriter(tmp_path / "x.hdf5", ENV_ARGS) as w:
        with pytest.raises(ValueError, match="4 rows"):
            w.add_demo(**ep)
        with pytest.raises(ValueError, match="not added"):
            w.set_mask("train", ["demo_7"])


# -- malformed files: each error must say what is wrong and where --------------------------

def _corrupt(path, edit) -> None:
    with h5py.File(path, "a") as f:
        edit(f)


@pytest.mark.parametrize("edit, message", [
    (lambda f: f["data/demo_1"].attrs.__delitem__("num_samples"),
     r"data/demo_1: missing attribute 'num_samples'"),
    (lambda f: f["data/demo_1"].attrs.__setitem__("num_samples", 9),
     r"data/demo_1/actions: has shape \(8, 7\), expected 9 rows"),
    (lambda f: f["data/demo_0"].__delitem__("actions"), r"data/demo_0: missing dataset 'actions'"),
    (lambda f: (f["data/demo_0/obs"].__delitem__("object"),
                f["data/demo_0/obs"].create_dataset("object", data=np.zeros((4, 14)))),
     r"data/demo_0/obs/object: has shape \(4, 14\), expected 5 rows"),
    (lambda f: f["data/demo_2"].__delitem__("next_obs"), r"data/demo_2: missing group 'next_obs'"),
    (lambda f: f["data"].attrs.__setitem__("total", 99), r"total=99 but .* sum to 16"),
    (lambda f: (f["mask"].__delitem__("valid"),
                f["mask"].create_dataset("valid", data=np.array([b"demo_9"]))),
     r"mask/valid: names demos that are not in data/: \['demo_9'\]"),
])
def test_validate_reports_what_is_wrong(dataset, edit, message):
    path, _ = dataset
    _corrupt(path, edit)
    with open_dataset(path) as ds, pytest.raises(RobomimicFormatError, match=message):
        ds.validate()


def test_missing_data_group(tmp_path):
    path = tmp_path / "empty.hdf5"
    with h5py.File(path, "w") as f:
        f.create_group("masks")
    with pytest.raises(RobomimicFormatError, match=r"missing group 'data/' .*\['masks'\]"):
        open_dataset(path)


def test_not_hdf5_and_missing_file(tmp_path):
    bad = tmp_path / "bad.hdf5"
    bad.write_text("hello")
    with pytest.raises(RobomimicFormatError, match="not a readable HDF5 file"):
        open_dataset(bad)
    with pytest.raises(FileNotFoundError):
        open_dataset(tmp_path / "nope.hdf5")


def test_request_errors(dataset):
    path, _ = dataset
    with pytest.raises(RobomimicFormatError,
                       match=r"unknown obs key\(s\) \['robot0_eef_quat'\]; available: "
                             r"\['object', 'robot0_eef_pos'\]"):
        read_demos(path, ["object", "robot0_eef_quat"])
    with pytest.raises(RobomimicFormatError, match=r"no filter 'better'.*\['train', 'valid'\]"):
        read_demos(path, ["object"], filter="better")
    with open_dataset(path) as ds:
        with pytest.raises(RobomimicFormatError, match="no demo 'demo_5'"):
            ds.load("demo_5")


def test_bad_env_args(dataset):
    path, _ = dataset
    _corrupt(path, lambda f: f["data"].attrs.__setitem__("env_args", "{not json"))
    with open_dataset(path) as ds, pytest.raises(RobomimicFormatError, match="not valid JSON"):
        _ = ds.env_args
    _corrupt(path, lambda f: f["data"].attrs.__setitem__("env_args", json.dumps({"type": 1})))
    with open_dataset(path) as ds, pytest.raises(RobomimicFormatError,
                                                 match=r"lacks \['env_name', 'env_kwargs'\]"):
        _ = ds.env_args


def test_image_obs_are_not_low_dim(tmp_path):
    path = tmp_path / "img.hdf5"
    ep = _episode(np.random.default_rng(0), 3)
    ep["obs"]["agentview_image"] = np.zeros((3, 8, 8, 3), np.uint8)
    ep["final_obs"]["agentview_image"] = np.zeros((8, 8, 3), np.uint8)
    with RobomimicWriter(path, ENV_ARGS) as w:
        w.add_demo(**ep)
    with pytest.raises(RobomimicFormatError, match=r"low-dim obs must be \(N, d\)"):
        read_demos(path, ["agentview_image"])
    with open_dataset(path) as ds:
        assert ds.load("demo_0", ["agentview_image"], low_dim=False).obs[
            "agentview_image"].shape == (3, 8, 8, 3)
