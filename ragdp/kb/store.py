"""RAGDP's knowledge base: expert (observation window -> action chunk) pairs behind FAISS.

Keys are the paper's embedding f(O): every step of the observation window z-scored with the
dataset's statistics, then flattened over the T_o steps. Values are the normalised action
chunks, with the (demo, step) each pair came from. Exact L2 search (IndexFlatL2) by default;
any FAISS factory string ("HNSW32", "IVF1024,PQ16", ...) for large bases, with optional search
parameters ("efSearch=128", "nprobe=16").

On disk (no pickle): `kb.safetensors` (keys, values, origins), `kb.json` (metadata, embedding
normaliser, demo names, the index file's sha256) and, for non-flat indexes, `kb.faiss` written
by FAISS itself and checked against its hash before it is read. A flat index is rebuilt from
the keys on load.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import faiss
import numpy as np
from safetensors.numpy import save_file

from ..atomic import write_atomic
from ..digest import check_digests, sha256_file
from ..normalize import Normalizer

FORMAT = "ragdp.kb/1"
FLAT = "Flat"
# An exact search reads every key: at 2**22 key floats (91k entries of a 46-dim key) one query
# costs 0.85-1.7 ms on a 2-core VM and a batch of 16 15 ms (`python -m bench.kb_index`), as
# much as the HTTP or gRPC round trip around it, and half of what the network costs for that
# batch. From there a knowledge base that grows gets an inverted-file index (`auto_index`):
# recall@1 1.0 on the shipped keys grown 7x, 0.04-0.08 ms per query, built in 2.5-3.6 s.
APPROX_MIN_FLOATS = 1 << 22
APPROX_NPROBE = 16
_CHUNK = 4 << 20                 # bytes per read when loading arrays (the GIL is free meanwhile)
_DTYPES = {"F32": np.float32, "F64": np.float64, "I64": np.int64, "I32": np.int32}


def auto_index(entries: int, key_dim: int, factory: str = FLAT, search_params: str = ""
               ) -> tuple[str, str]:
    """The index a knowledge base of `entries` keys should have: an explicit approximate
    `factory` is kept; an exact one is replaced by "IVF<nlist>,Flat" (nlist the power of two
    nearest below 4 sqrt(entries), nprobe 16) from APPROX_MIN_FLOATS key floats on."""
    if factory != FLAT or entries * key_dim < APPROX_MIN_FLOATS:
        return factory, search_params
    nlist = 1 << max(4, int(np.log2(4 * np.sqrt(entries))))
    return f"IVF{nlist},Flat", f"nprobe={APPROX_NPROBE}"


def read_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """A safetensors file's arrays, read in 4 MiB pieces straight into the arrays: unlike
    safetensors' own loader (which held the GIL for 81 ms on a 100 MB file), this leaves the
    interpreter to other threads between reads, so a server reloading its knowledge base keeps
    answering."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb", buffering=0) as f:
        n = int.from_bytes(f.read(8), "little")
        if not 2 <= n <= min(size - 8, 100 << 20):
            raise ValueError(f"{path}: not a safetensors file (header length {n})")
        header = json.loads(f.read(n))
        base = 8 + n
        out = {}
        for name, spec in header.items():
            if name == "__metadata__":
                continue
            dtype = _DTYPES.get(spec.get("dtype"))
            if dtype is None:
                raise ValueError(f"{path}: {name}: unsupported dtype {spec.get('dtype')!r}")
            begin, end = (int(x) for x in spec["data_offsets"])
            shape = tuple(int(x) for x in spec["shape"])
            a = np.empty(shape, dtype)
            if end - begin != a.nbytes or base + end > size or begin < 0:
                raise ValueError(f"{path}: {name}: offsets {begin}..{end} do not fit shape "
                                 f"{list(shape)} in a {size}-byte file")
            f.seek(base + begin)
            view = memoryview(a.reshape(-1).view(np.uint8)) if a.nbytes else memoryview(b"")
            done = 0
            while done < a.nbytes:
                got = f.readinto(view[done:done + _CHUNK])
                if not got:
                    raise ValueError(f"{path}: {name}: file ends early")
                done += got
            out[name] = a
        return out


@dataclass
class Retrieval:
    chunks: np.ndarray     # (B, k, T_p, A) normalised action chunks
    distances: np.ndarray  # (B, k) L2 distance in embedding space
    ids: np.ndarray        # (B, k) entry index
    demo: np.ndarray       # (B, k) demo index (see KnowledgeBase.demo_names)
    step: np.ndarray       # (B, k) step within that demo
    keys: np.ndarray | None = None   # (B, key_dim) the queries, embedded

    @property
    def found(self) -> np.ndarray:
        """(B, k) False where the index found no entry (id -1)."""
        return self.ids >= 0


class KnowledgeBase:
    def __init__(self, keys: np.ndarray, values: np.ndarray, origins: np.ndarray,
                 embed: Normalizer, n_obs_steps: int, demo_names: list[str] | None = None,
                 index_factory: str = FLAT, search_params: str = ""):
        keys = np.ascontiguousarray(keys, dtype=np.float32)
        values = np.ascontiguousarray(values, dtype=np.float32)
        origins = np.ascontiguousarray(origins, dtype=np.int64)
        if keys.ndim != 2 or values.ndim != 3 or origins.shape != (len(keys), 2) \
                or len(values) != len(keys):
            raise ValueError(f"inconsistent knowledge base arrays: keys {keys.shape}, "
                             f"values {values.shape}, origins {origins.shape}")
        if keys.shape[1] != embed.dim * n_obs_steps:
            raise ValueError(f"key dimension {keys.shape[1]} != obs dim {embed.dim} x "
                             f"T_o {n_obs_steps}")
        self.keys, self.values, self.origins = keys, values, origins
        self.embed, self.n_obs_steps = embed, n_obs_steps
        self.demo_names = list(demo_names) if demo_names is not None else \
            [f"demo_{i}" for i in range(int(origins[:, 0].max()) + 1 if len(origins) else 0)]
        self.index_factory, self.search_params = index_factory, search_params
        self.index = self._build_index()

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_windows(cls, obs_windows: np.ndarray, chunks: np.ndarray, demo: np.ndarray,
                     step: np.ndarray, embed: Normalizer, **kw) -> KnowledgeBase:
        """obs_windows (W, T_o, obs_dim) in raw units; chunks (W, T_p, A) normalised."""
        n_obs_steps = obs_windows.shape[1]
        keys = embed_windows(embed, obs_windows)
        return cls(keys, chunks, np.stack([demo, step], axis=1), embed, n_obs_steps, **kw)

    def _build_index(self) -> faiss.Index:
        d = self.keys.shape[1]
        index = faiss.IndexFlatL2(d) if self.index_factory == FLAT else \
            faiss.index_factory(d, self.index_factory, faiss.METRIC_L2)
        if not index.is_trained:
            index.train(self.keys)
        index.add(self.keys)
        self._apply_search_params(index)
        return index

    def _apply_search_params(self, index: faiss.Index) -> None:
        if self.search_params:
            faiss.ParameterSpace().set_index_parameters(index, self.search_params)

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def chunk_shape(self) -> tuple[int, int]:
        return tuple(self.values.shape[1:])

    # -- queries ------------------------------------------------------------------------------
    def search(self, keys: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """k nearest entries of each query key: (L2 distances, ids), each (B, k)."""
        keys = np.ascontiguousarray(keys, dtype=np.float32)
        if keys.ndim != 2 or keys.shape[1] != self.keys.shape[1]:
            raise ValueError(f"query keys must be (B, {self.keys.shape[1]}), got {keys.shape}")
        if not 1 <= k <= len(self):
            raise ValueError(f"k must be in [1, {len(self)}], got {k}")
        sq, ids = self.index.search(keys, k)
        return np.sqrt(np.maximum(sq, 0)), ids

    def retrieve(self, obs_windows: np.ndarray, k: int = 1) -> Retrieval:
        """Nearest expert chunks for raw observation windows (B, T_o, obs_dim). An approximate
        index may find fewer than k: those places have id -1, a zero chunk, demo and step -1
        and an infinite distance (`Retrieval.found` is False there), never another entry."""
        keys = embed_windows(self.embed, obs_windows)
        dist, ids = self.search(keys, k)
        found = ids >= 0
        safe = np.where(found, ids, 0)
        chunks = np.where(found[..., None, None], self.values[safe], 0.0).astype(np.float32)
        origins = np.where(found[..., None], self.origins[safe], -1)
        return Retrieval(chunks, np.where(found, dist, np.inf), ids, origins[..., 0],
                         origins[..., 1], keys)

    # -- persistence --------------------------------------------------------------------------
    def save(self, directory: str | Path) -> dict[str, str]:
        """Write the knowledge base into `directory`; returns {file name: sha256}."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        arrays = directory / "kb.safetensors"
        tmp = arrays.with_name(arrays.name + ".tmp")
        save_file({"keys": self.keys, "values": self.values, "origins": self.origins}, str(tmp))
        os.replace(tmp, arrays)
        hashes = {arrays.name: sha256_file(arrays)}
        if self.index_factory != FLAT:
            blob = faiss.serialize_index(self.index).tobytes()
            write_atomic(directory / "kb.faiss", blob)
            hashes["kb.faiss"] = hashlib.sha256(blob).hexdigest()
        meta = {
            "format": FORMAT,
            "entries": len(self),
            "key_dim": int(self.keys.shape[1]),
            "chunk_shape": list(self.chunk_shape),
            "n_obs_steps": self.n_obs_steps,
            "index_factory": self.index_factory,
            "search_params": self.search_params,
            "embed": self.embed.to_dict(),
            "demo_names": self.demo_names,
            "files": hashes,
        }
        write_atomic(directory / "kb.json", json.dumps(meta, indent=1).encode())
        return {**hashes, "kb.json": sha256_file(directory / "kb.json")}

    @classmethod
    def load(cls, directory: str | Path) -> KnowledgeBase:
        directory = Path(directory)
        meta_path = directory / "kb.json"
        if not meta_path.exists():
            raise FileNotFoundError(f"no knowledge base in {directory}: kb.json is missing")
        meta = json.loads(meta_path.read_text())
        if meta.get("format") != FORMAT:
            raise ValueError(f"{meta_path}: unsupported knowledge base format "
                             f"{meta.get('format')!r} (this code reads {FORMAT!r})")
        check_digests(directory, meta["files"], "kb.json", "knowledge base")
        arrays = read_arrays(directory / "kb.safetensors")
        kb = cls.__new__(cls)
        kb.keys, kb.values, kb.origins = arrays["keys"], arrays["values"], arrays["origins"]
        kb.embed = Normalizer.from_dict(meta["embed"])
        kb.n_obs_steps = int(meta["n_obs_steps"])
        kb.demo_names = list(meta["demo_names"])
        kb.index_factory, kb.search_params = meta["index_factory"], meta["search_params"]
        if list(kb.values.shape[1:]) != meta["chunk_shape"] or len(kb.keys) != meta["entries"]:
            raise ValueError(f"{directory}: arrays do not match kb.json")
        if kb.index_factory == FLAT:
            kb.index = kb._build_index()
        else:
            blob = np.frombuffer((directory / "kb.faiss").read_bytes(), dtype=np.uint8)
            kb.index = faiss.deserialize_index(blob)
            kb._apply_search_params(kb.index)
        return kb


KEY_CLIP = 1e3
"""Embedded keys are clipped to [-KEY_CLIP, KEY_CLIP]: training data lies within a few units,
and a finite but huge observation must not overflow the L2 distances."""


def embed_windows(embed: Normalizer, obs_windows: np.ndarray) -> np.ndarray:
    """The paper's f: z-score every step of the window, flatten over the T_o steps."""
    obs_windows = np.asarray(obs_windows, dtype=np.float32)
    if obs_windows.ndim != 3 or obs_windows.shape[2] != embed.dim:
        raise ValueError(f"observation windows must be (B, T_o, {embed.dim}), "
                         f"got {obs_windows.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        keys = embed.normalize(obs_windows)
    return np.clip(keys, -KEY_CLIP, KEY_CLIP).reshape(len(obs_windows), -1).astype(np.float32)
