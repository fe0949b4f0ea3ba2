"""Knowledge base: exact search against brute force, HNSW recall, persistence."""

import json

import numpy as np
import pytest

from ragdp.digest import DigestError
from ragdp.kb import KnowledgeBase, embed_windows
from ragdp.normalize import Normalizer

RNG = np.random.default_rng(0)


def random_kb(n=2000, obs_dim=5, t_o=2, chunk=(4, 3), **kw):
    obs = RNG.normal(3.0, 2.0, size=(n, t_o, obs_dim)).astype(np.float32)
    embed = Normalizer.fit(obs.reshape(-1, obs_dim), "zscore")
    chunks = RNG.uniform(-1, 1, size=(n, *chunk)).astype(np.float32)
    demo = np.arange(n) // 100
    step = np.arange(n) % 100
    return KnowledgeBase.from_windows(obs, chunks, demo, step, embed, **kw), obs, chunks


def test_exact_search_equals_numpy_brute_force():
    kb, obs, _ = random_kb()
    queries = RNG.normal(3.0, 2.0, size=(64, 2, 5)).astype(np.float32)
    q = embed_windows(kb.embed, queries)
    dist, ids = kb.search(q, k=5)
    d2 = ((q[:, None, :].astype(np.float64) - kb.keys[None].astype(np.float64)) ** 2).sum(-1)
    ref_ids = np.argsort(d2, axis=1)[:, :5]
    np.testing.assert_array_equal(ids, ref_ids)
    np.testing.assert_allclose(dist, np.sqrt(np.take_along_axis(d2, ref_ids, 1)), rtol=1e-4)


def test_keys_are_zscored_flattened_windows():
    kb, obs, _ = random_kb()
    mean = obs.reshape(-1, 5).mean(0)
    std = obs.reshape(-1, 5).std(0)
    np.testing.assert_allclose(kb.keys[7], ((obs[7] - mean) / std).reshape(-1),
                               rtol=1e-4, atol=1e-5)


def test_retrieve_returns_the_chunk_and_origin_of_the_nearest_window():
    kb, obs, chunks = random_kb()
    r = kb.retrieve(obs[[123, 1999]] + 1e-4, k=1)
    np.testing.assert_array_equal(r.ids[:, 0], [123, 1999])
    np.testing.assert_array_equal(r.chunks[:, 0], chunks[[123, 1999]])
    np.testing.assert_array_equal(r.demo[:, 0], [1, 19])
    np.testing.assert_array_equal(r.step[:, 0], [23, 99])
    assert (r.distances < 1e-3).all()


def test_bad_queries_are_refused():
    kb, _, _ = random_kb(n=100)
    with pytest.raises(ValueError, match=r"\(B, T_o, 5\)"):
        kb.retrieve(np.zeros((1, 2, 4)))
    with pytest.raises(ValueError, match=r"k must be in \[1, 100\]"):
        kb.search(np.zeros((1, 10), np.float32), k=101)


@pytest.mark.slow
def test_hnsw_recall_at_1_on_100k_random_keys():
    n, d = 100_000, 46   # Square's key size: 23 obs dims x T_o = 2
    keys = RNG.standard_normal((n, d)).astype(np.float32)
    queries = RNG.standard_normal((500, d)).astype(np.float32)
    embed = Normalizer.fit(np.zeros((2, 23)), "identity")
    common = (np.zeros((n, 1, 1), np.float32), np.zeros((n, 2), np.int64), embed, 2)
    exact = KnowledgeBase(keys, *common)
    hnsw = KnowledgeBase(keys, *common, index_factory="HNSW32", search_params="efSearch=256")
    _, ref = exact.search(queries)
    _, got = hnsw.search(queries)
    recall = float((ref[:, 0] == got[:, 0]).mean())
    assert recall >= 0.95, recall


@pytest.mark.parametrize("factory,params", [("Flat", ""), ("HNSW16", "efSearch=64"),
                                            ("IVF16,Flat", "nprobe=16")])
def test_save_load_round_trip(tmp_path, factory, params):
    kb, obs, _ = random_kb(index_factory=factory, search_params=params)
    kb.save(tmp_path)
    back = KnowledgeBase.load(tmp_path)
    assert (back.index_factory, back.search_params) == (factory, params)
    for name in ("keys", "values", "origins"):
        np.testing.assert_array_equal(getattr(back, name), getattr(kb, name))
    a, b = kb.retrieve(obs[:50], k=3), back.retrieve(obs[:50], k=3)
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_allclose(a.distances, b.distances)
    assert back.demo_names == kb.demo_names


def test_corrupted_or_foreign_files_are_refused(tmp_path):
    kb, _, _ = random_kb(index_factory="HNSW16")
    kb.save(tmp_path)
    blob = bytearray((tmp_path / "kb.faiss").read_bytes())
    blob[100] ^= 0xFF
    (tmp_path / "kb.faiss").write_bytes(bytes(blob))
    with pytest.raises(DigestError, match="kb.faiss does not match its sha256"):
        KnowledgeBase.load(tmp_path)
    saved = (tmp_path / "kb.faiss").read_bytes()
    (tmp_path / "kb.faiss").unlink()
    with pytest.raises(DigestError, match="kb.faiss is missing"):
        KnowledgeBase.load(tmp_path)
    (tmp_path / "kb.faiss").write_bytes(saved)
    meta = json.loads((tmp_path / "kb.json").read_text())
    meta["format"] = "ragdp.kb/99"
    (tmp_path / "kb.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="unsupported knowledge base format 'ragdp.kb/99'"):
        KnowledgeBase.load(tmp_path)
    with pytest.raises(FileNotFoundError, match="kb.json is missing"):
        KnowledgeBase.load(tmp_path / "nowhere")


def _ivf_with_an_empty_list(kb: KnowledgeBase) -> np.ndarray:
    """Give `kb` an IVF index (nprobe 1) whose second list is empty; returns a raw-unit
    offset that moves a window into that list's cell."""
    import faiss
    d = kb.keys.shape[1]
    ivf = faiss.IndexIVFFlat(faiss.IndexFlatL2(d), d, 2)
    ivf.train(np.concatenate([kb.keys, kb.keys + 100]).astype(np.float32))
    ivf.add(kb.keys)
    ivf.nprobe = 1
    kb.index = ivf
    return (100 / kb.embed.scale).astype(np.float32)


def test_an_index_that_finds_nothing_is_reported_never_entry_0():
    kb, obs, chunks = random_kb(n=400)
    shift = _ivf_with_an_empty_list(kb)
    r = kb.retrieve(np.stack([obs[5], obs[7] + shift]), k=1)
    assert r.found[:, 0].tolist() == [True, False]
    assert r.ids[1, 0] == -1 and r.demo[1, 0] == -1 and r.step[1, 0] == -1
    assert np.isinf(r.distances[1, 0]) and not r.chunks[1, 0].any()
    np.testing.assert_array_equal(r.chunks[0, 0], chunks[5])


def test_a_policy_starts_a_row_without_neighbour_from_the_prior(tiny_bundle):
    import torch

    from ragdp.bundle import load_bundle
    from ragdp.sampling import RowNoise, run_plan
    policy = load_bundle(tiny_bundle).policies["edm"]
    obs = np.repeat(policy.obs_norm.unnormalize(np.zeros((1, 2, 23), np.float32)), 2, axis=0)
    obs[1] += _ivf_with_an_empty_list(policy.kb)
    plan = policy.plan(sampler="ragdp-ve", leap_ratio=0.75)
    res = policy.act(obs, plan, [3, 4])
    assert res.starts == ["retrieved", "prior"] and res.errors == {}
    assert res.retrieval[0] is not None and res.retrieval[1] is None
    # the row without a neighbour is exactly the same coarse schedule from pure noise
    cond = torch.as_tensor(policy.obs_norm.normalize(obs[1:]).reshape(1, -1))
    shape = (policy.horizons.horizon, policy.action_dim)
    with torch.inference_mode():
        alone = run_plan(plan, policy.noise_model, policy.noise_model.denoiser(policy.net, cond),
                         RowNoise([4], shape), torch.zeros(1, *shape))
    np.testing.assert_allclose(res.chunks[1], policy.action_norm.unnormalize(alone.x.numpy()[0]),
                               atol=1e-5)
    # a plan that would return the retrieved chunk itself has no answer for that row
    only = policy.plan(sampler="ragdp-ve", leap_ratio=0.99)
    assert only.start == "retrieved-only"
    res = policy.act(obs, only, [3, 4])
    assert list(res.errors) == [1] and "no neighbour" in res.errors[1]
