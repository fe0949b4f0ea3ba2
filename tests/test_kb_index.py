"""The knowledge base's automatic approximate index: exact search until the keys pass
APPROX_MIN_FLOATS, then an inverted-file index whose nearest entry is the exact one for nearly
every query (recall measured here on the shipped bundle's keys; speed in bench.kb_index), saved
behind its sha256 and loaded back the same."""

from __future__ import annotations

from pathlib import Path

import faiss
import numpy as np
import pytest

from ragdp.kb.store import APPROX_MIN_FLOATS, FLAT, KnowledgeBase, auto_index, read_arrays

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "models" / "square_ph" / "kb"


def test_auto_index_thresholds():
    d = 46
    below, above = APPROX_MIN_FLOATS // d - 1, APPROX_MIN_FLOATS // d + 1
    assert auto_index(below, d) == (FLAT, "")
    assert auto_index(above, d) == ("IVF1024,Flat", "nprobe=16")
    assert auto_index(10**6, d) == ("IVF2048,Flat", "nprobe=16")
    # an approximate index somebody chose is kept, whatever the size
    assert auto_index(above, d, "HNSW32", "efSearch=64") == ("HNSW32", "efSearch=64")


@pytest.mark.skipif(not SHIPPED.exists(), reason="the shipped bundle is not in this checkout")
def test_the_approximate_index_finds_the_exact_neighbour_and_persists(tmp_path):
    kb = KnowledgeBase.load(SHIPPED)
    rng = np.random.default_rng(0)
    ivf = KnowledgeBase(kb.keys, kb.values, kb.origins, kb.embed, kb.n_obs_steps,
                        kb.demo_names, index_factory="IVF256,Flat", search_params="nprobe=16")
    faiss.omp_set_num_threads(1)
    q = (kb.keys[rng.choice(len(kb), 1000)]
         + rng.normal(0, 0.1, (1000, kb.keys.shape[1]))).astype(np.float32)
    _, exact = kb.search(q)
    _, approx = ivf.search(q)
    assert (exact[:, 0] == approx[:, 0]).mean() >= 0.99
    ivf.save(tmp_path / "kb")
    assert (tmp_path / "kb" / "kb.faiss").exists()
    back = KnowledgeBase.load(tmp_path / "kb")
    assert back.index_factory == "IVF256,Flat" and back.search_params == "nprobe=16"
    assert np.array_equal(back.search(q)[1], approx)
    arrays = read_arrays(tmp_path / "kb" / "kb.safetensors")
    assert np.array_equal(arrays["keys"], kb.keys) and np.array_equal(arrays["values"], kb.values)


def test_read_arrays_refuses_a_file_that_does_not_fit(tmp_path):
    from safetensors.numpy import save_file
    path = tmp_path / "a.safetensors"
    save_file({"x": np.arange(10, dtype=np.float32)}, str(path))
    path.write_bytes(path.read_bytes()[:-8])                 # cut short
    with pytest.raises(ValueError, match="do not fit"):
        read_arrays(path)
    path.write_bytes(b"\xff" * 16)
    with pytest.raises(ValueError, match="not a safetensors file"):
        read_arrays(path)
