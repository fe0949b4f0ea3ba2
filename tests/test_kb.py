"""Knowledge base: exact search against brute force, HNSW recall, persistence."""

import json

import numpy as np
import pytest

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
    np.testing.assert_allclose(kb.keys[7], ((obs[7] - mean) / std).reshape(-1), rtol=1e-4, atol=1e-5)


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
    with pytest.raises(ValueError, match="kb.faiss does not match its sha256"):
        KnowledgeBase.load(tmp_path)
    meta = json.loads((tmp_path / "kb.json").read_text())
    meta["format"] = "ragdp.kb/99"
    (tmp_path / "kb.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="unsupported knowledge base format 'ragdp.kb/99'"):
        KnowledgeBase.load(tmp_path)
    with pytest.raises(FileNotFoundError, match="kb.json is missing"):
        KnowledgeBase.load(tmp_path / "nowhere")
