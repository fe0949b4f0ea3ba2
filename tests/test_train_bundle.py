"""Training a tiny policy into a bundle, reloading it, and refusing broken bundles."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from ragdp.bundle import BundleError, load_bundle
from ragdp.dataset import load_training_data
from ragdp.digest import DigestError, seal
from ragdp.policy import ObservationError
from ragdp.train import TrainConfig, ema_decay, lr_at, train

ROOT = Path(__file__).resolve().parents[1]


def _cfg(data, out, model, **kw):
    return TrainConfig(data=str(data), model=model, preset="tiny", out=str(out), steps=30,
                       batch_size=32, lr=1e-3, warmup=5, val_every=10, ckpt_every=15,
                       log_every=5, threads=1, **kw)


@pytest.fixture(scope="module")
def trained(square_demos, tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    return {m: train(_cfg(square_demos, root / m, m), progress=False) for m in ("ddpm", "edm")}


@pytest.mark.parametrize("model,sampler,kw", [
    ("ddpm", "ddpm", {}), ("ddpm", "ddim", {"num_steps": 10}),
    ("ddpm", "ragdp-vp", {"leap_ratio": 0.8}), ("edm", "dpmpp", {}),
    ("edm", "ragdp-ve", {"leap_ratio": 0.75}), ("edm", "heun", {"num_steps": 5})])
def test_saved_bundle_reloads_and_acts_the_same(trained, square_demos, model, sampler, kw):
    data = load_training_data(square_demos)
    obs = np.stack([d[:2] for d in data.train.obs[:3]])           # window [o0, o1] of 3 demos
    a = load_bundle(trained[model]).policies[model]
    b = load_bundle(trained[model]).policies[model]
    plan = a.plan(sampler=sampler, **kw)
    ra, rb = a.act(obs, plan, seeds=[1, 2, 3]), b.act(obs, plan, seeds=[1, 2, 3])
    np.testing.assert_array_equal(ra.actions, rb.actions)
    assert ra.actions.shape == (3, 8, 7) and ra.chunks.shape == (3, 16, 7)
    assert ra.nfe == plan.expected_nfe
    if sampler.startswith("ragdp"):
        # a training window retrieves itself
        assert [r["distance"] for r in ra.retrieval] == pytest.approx([0, 0, 0], abs=1e-3)
        assert [r["step"] for r in ra.retrieval] == [1, 1, 1]   # [o0, o1]: last observed step
        assert [r["demo"] for r in ra.retrieval] == data.train.names[:3]
        assert ra.starts == ["retrieved"] * 3


def test_run_directory_has_log_checkpoint_and_provenance(trained):
    run = trained["edm"].parent
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [5, 10, 15, 20, 25, 30]
    assert all(r["val_loss"] is None or r["val_loss"] > 0 for r in log)
    assert json.loads((run / "checkpoint" / "state.json").read_text())["step"] == 30
    manifest = json.loads((trained["edm"] / "bundle.json").read_text())
    prov = manifest["policies"][0]["provenance"]
    assert prov["training_steps"] == 30 and prov["seed"] == 0
    assert len(prov["dataset_fingerprint"]) == 64
    assert manifest["observation"]["keys"] == ["object", "robot0_eef_pos", "robot0_eef_quat",
                                               "robot0_gripper_qpos"]
    assert manifest["observation"]["dims"]["object"] == 14


def test_resume_continues_exactly(square_demos, tmp_path):
    straight = train(_cfg(square_demos, tmp_path / "a", "ddpm"), progress=False)
    cfg = _cfg(square_demos, tmp_path / "b", "ddpm")
    train(cfg, progress=False, stop_at_step=15)     # "interrupted" after its checkpoint
    resumed = train(cfg, resume=True, progress=False)
    wa = (straight / "ddpm.safetensors").read_bytes()
    wb = (resumed / "ddpm.safetensors").read_bytes()
    assert wa == wb


def test_corrupted_weights_and_future_versions_are_refused(trained, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(trained["ddpm"], bad)
    w = bytearray((bad / "ddpm.safetensors").read_bytes())
    w[-10] ^= 0x55
    (bad / "ddpm.safetensors").write_bytes(bytes(w))
    with pytest.raises(DigestError, match="ddpm.safetensors does not match its sha256"):
        load_bundle(bad)
    # a knowledge base file off its digest fails the same check, with the same error type
    kb_bad = tmp_path / "kb_bad"
    shutil.copytree(trained["ddpm"], kb_bad)
    (kb_bad / "kb" / "kb.safetensors").write_bytes(b"not the arrays")
    with pytest.raises(DigestError, match="kb.safetensors does not match its sha256"):
        load_bundle(kb_bad)
    future = tmp_path / "future"
    shutil.copytree(trained["ddpm"], future)
    m = json.loads((future / "bundle.json").read_text())
    m["version"] = 2
    (future / "bundle.json").write_text(json.dumps(m))
    seal(future)
    with pytest.raises(BundleError, match="format version 2 is newer"):
        load_bundle(future)
    with pytest.raises(BundleError, match="bundle.json is missing"):
        load_bundle(tmp_path)


def test_an_edited_manifest_is_refused_until_sealed(trained, tmp_path):
    """A value changed inside bundle.json (still valid JSON) is not served silently."""
    b = tmp_path / "edited"
    shutil.copytree(trained["ddpm"], b)
    before = load_bundle(b).policies["ddpm"].fingerprint
    m = json.loads((b / "bundle.json").read_text())
    m["policies"][0]["noise"]["clip_sample"] = not m["policies"][0]["noise"]["clip_sample"]
    (b / "bundle.json").write_text(json.dumps(m, indent=1))
    with pytest.raises(DigestError, match="bundle.json does not match its digest"):
        load_bundle(b)
    r = subprocess.run([sys.executable, "-m", "service", "--bundle", str(b)], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "does not match its digest" in r.stderr
    (b / "bundle.json.sha256").unlink()
    with pytest.raises(DigestError, match="bundle.json.sha256 is missing"):
        load_bundle(b)
    r = subprocess.run([sys.executable, "-m", "ragdp.bundle", "seal", str(b)], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert load_bundle(b).policies["ddpm"].fingerprint != before   # accepted, and it shows
    r = subprocess.run(["sha256sum", "-c", "bundle.json.sha256"], cwd=b, capture_output=True,
                       text=True)
    assert r.returncode == 0 and "OK" in r.stdout


@pytest.mark.slow
def test_resume_refuses_changed_flags(square_demos, tmp_path):
    out = tmp_path / "run"

    def train_cli(*flags):
        return subprocess.run([sys.executable, "-m", "ragdp.train", "--data", str(square_demos),
                               "--model", "ddpm", "--preset", "tiny", "--out", str(out),
                               "--ckpt-every", "2", "--warmup", "1", "--no-progress", *flags],
                              cwd=ROOT, capture_output=True, text=True, timeout=300)

    assert train_cli("--steps", "4", "--batch-size", "8", "--stop-at-step", "2").returncode == 0
    r = train_cli("--resume", "--lr", "0.5")
    assert r.returncode == 2 and "--lr 0.5 (the run has 0.0001)" in r.stderr
    r = train_cli("--resume", "--batch-size", "16")
    assert r.returncode == 2 and "--batch-size 16 (the run has 8)" in r.stderr
    r = train_cli("--resume", "--steps", "6", "--batch-size", "8")
    assert r.returncode == 0, r.stderr                          # --steps is an override
    assert json.loads((out / "config.json").read_text())["steps"] == 6


def test_policy_refuses_bad_observations(trained):
    p = load_bundle(trained["ddpm"]).policies["ddpm"]
    plan = p.plan()
    with pytest.raises(ObservationError, match="2 steps x 23 values"):
        p.act(np.zeros((1, 2, 22)), plan, [0])
    obs = np.zeros((1, 2, 23))
    obs[0, 1, 18] = np.nan   # object 0-13, eef_pos 14-16, eef_quat 17-20
    with pytest.raises(ObservationError, match="step 1, key 'robot0_eef_quat' element 1 is nan"):
        p.act(obs, plan, [0])


def test_schedules():
    cfg = TrainConfig(data="x", model="ddpm", out="y", steps=1000, warmup=100, lr=1.0)
    assert lr_at(cfg, 0) == pytest.approx(0.01) and lr_at(cfg, 99) == pytest.approx(1.0)
    assert lr_at(cfg, 550) == pytest.approx(0.5) and lr_at(cfg, 1000) == pytest.approx(0.0)
    assert ema_decay(cfg, 0) == 0.0
    assert ema_decay(cfg, 10) == pytest.approx(1 - 11 ** -0.75)
    assert ema_decay(cfg, 10**9) == 0.9999


def test_merged_bundle_serves_both_policies_from_one_knowledge_base(tiny_bundle, trained):
    b = load_bundle(tiny_bundle)
    assert sorted(b.policies) == ["ddpm", "edm"]
    assert b.policies["ddpm"].kb is b.policies["edm"].kb
    assert b.policies["edm"].samplers == ["dpmpp", "euler", "heun", "ragdp-vp", "ragdp-ve",
                                          "ragdp-sde", "ragdp-warm"]
    assert b.policies["ddpm"].samplers == ["ddpm", "ddim", "dpmpp", "ragdp-vp", "ragdp-ve",
                                           "ragdp-sde", "ragdp-warm"]
    from ragdp.bundle import merge_bundles
    with pytest.raises(BundleError, match="policy names must be unique"):
        merge_bundles(tiny_bundle.parent / "dup", [trained["ddpm"], trained["ddpm"]])


def test_bundle_files_are_readable_by_other_users(tiny_bundle):
    for p in [tiny_bundle, *tiny_bundle.rglob("*")]:
        assert p.stat().st_mode & 0o004, p   # world-readable (umask 022 in tests)


def test_float16_weights_halve_the_files_and_barely_move_the_actions(trained, square_demos,
                                                                     tmp_path):
    from ragdp.bundle import merge_bundles
    half = merge_bundles(tmp_path / "half", [trained["edm"]], weights_dtype="float16")
    full_size = (trained["edm"] / "edm.safetensors").stat().st_size
    assert (half / "edm.safetensors").stat().st_size < 0.6 * full_size
    obs = np.stack([d[:2] for d in load_training_data(square_demos).train.obs[:2]])
    a, b = load_bundle(trained["edm"]).policies["edm"], load_bundle(half).policies["edm"]
    ra = a.act(obs, a.plan(sampler="dpmpp", num_steps=10), [3, 4]).actions
    rb = b.act(obs, b.plan(sampler="dpmpp", num_steps=10), [3, 4]).actions
    np.testing.assert_allclose(ra, rb, atol=2e-2)
    assert not np.array_equal(ra, rb)
    # other weights, other fingerprint; the same files loaded again, the same one
    assert len(a.fingerprint) == 64 and a.fingerprint != b.fingerprint
    assert load_bundle(trained["edm"]).policies["edm"].fingerprint == a.fingerprint


def test_fingerprint_covers_the_normalisers_and_knowledge_base_not_the_name(trained):
    from ragdp.bundle import policy_fingerprint, read_manifest
    m = read_manifest(trained["edm"])
    spec = m.policies[0]
    fp = policy_fingerprint(m, spec)
    renamed = spec.model_copy(update={"name": "other", "provenance": {"note": "x"}})
    assert policy_fingerprint(m, renamed) == fp
    obs = {**m.normalizers["obs"], "scale": [2 * v for v in m.normalizers["obs"]["scale"]]}
    moved = m.model_copy(update={"normalizers": {**m.normalizers, "obs": obs}})
    assert policy_fingerprint(moved, spec) != fp
    kb_file = next(k for k in m.files if k.startswith("kb/"))
    other_kb = m.model_copy(update={"files": {**m.files, kb_file: "0" * 64}})
    assert policy_fingerprint(other_kb, spec) != fp


def _copy_with(src, dst, fn):
    """A copy of a robomimic file with fn(name, array) applied to every obs and action array."""
    import h5py
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        for demo in f["data"].values():
            for name, ds in [("actions", demo["actions"]), *demo["obs"].items()]:
                ds[...] = fn(name, ds[...])
    return dst


def test_like_a_bundle_merges_into_it(trained, square_demos, tmp_path):
    """A policy trained on regenerated demos (the same up to float noise) with --like carries
    the bundle's normalisers and knowledge base, so it merges into it; a plain refit does not."""
    from ragdp.bundle import merge_bundles
    rng = np.random.default_rng(0)
    noisy = _copy_with(square_demos, tmp_path / "square_ph.hdf5",
                       lambda _, x: x + 1e-5 * rng.standard_normal(x.shape).astype(x.dtype))
    base = trained["ddpm"]
    like = train(_cfg(noisy, tmp_path / "like", "edm", like=str(base)), progress=False)
    a, b = (json.loads((p / "bundle.json").read_text()) for p in (base, like))
    assert b["normalizers"] == a["normalizers"]
    assert {k: v for k, v in b["files"].items() if k.startswith("kb/")} == \
        {k: v for k, v in a["files"].items() if k.startswith("kb/")}
    assert b["policies"][0]["provenance"]["dataset_fingerprint"] != \
        a["policies"][0]["provenance"]["dataset_fingerprint"]
    merged = load_bundle(merge_bundles(tmp_path / "merged", [base, like]))
    assert sorted(merged.policies) == ["ddpm", "edm"]
    # a retrained policy replaces its namesake in place, the other policy stays as it was
    with pytest.raises(BundleError, match="unique"):
        merge_bundles(tmp_path / "merged", [tmp_path / "merged", base])
    retrained = train(_cfg(noisy, tmp_path / "ddpm2", "ddpm", like=str(base)), progress=False)
    again = load_bundle(merge_bundles(tmp_path / "merged", [tmp_path / "merged", retrained],
                                      replace=True))
    weights = lambda src, name: load_bundle(src).policies[name].net.state_dict()  # noqa: E731
    for name, src in (("ddpm", retrained), ("edm", like)):
        want, got = weights(src, name), again.policies[name].net.state_dict()
        assert all(torch.equal(got[k], want[k]) for k in want)
    old = weights(base, "ddpm")
    assert not all(torch.equal(again.policies["ddpm"].net.state_dict()[k], old[k]) for k in old)
    refit = train(_cfg(noisy, tmp_path / "refit", "edm"), progress=False)
    with pytest.raises(BundleError, match="differs"):
        merge_bundles(tmp_path / "refused", [base, refit])


def test_like_refuses_data_of_another_layout_or_range(trained, square_demos, tmp_path):
    pusht = Path(__file__).resolve().parents[1] / "models" / "pusht"
    with pytest.raises(ValueError, match="has observation .* not data for that bundle"):
        train(_cfg(square_demos, tmp_path / "a", "edm", like=str(pusht)), progress=False)
    far = _copy_with(square_demos, tmp_path / "far.hdf5",
                     lambda name, x: x * 3 if name == "object" else x)
    with pytest.raises(ValueError, match="observations reach .* not data of that bundle's task"):
        train(_cfg(far, tmp_path / "b", "edm", like=str(trained["ddpm"])), progress=False)
