"""Reading a LeRobotDataset directory (codebase v2.0, v2.1 and v3.0) into demonstrations.

    meta/info.json        codebase_version, fps, features {key: {dtype, shape}}, splits
    data/**/*.parquet     the frames: one row per frame with every non-video feature, plus
                          episode_index and frame_index (v2.x: one file per episode,
                          v3.0: several episodes per file)
    meta/episodes.jsonl   (v2.x) or meta/episodes/**/*.parquet (v3.0): episode_index, length
    meta/stats.json       (v2.0, v3.0) or meta/episodes_stats.jsonl (v2.1): statistics

Frames are read with pyarrow, only the requested columns; video and image features are never
decoded (asking for one is refused: a knowledge base is keyed on state features). Episodes are
checked against the episode index (count and lengths) and their frame indices must run 0..N-1.
Every problem raises `LeRobotDatasetError` naming the directory and what is wrong.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import ConfigError

VERSIONS = ("v2.0", "v2.1", "v3.0")
INFO = Path("meta") / "info.json"
SOURCE = Path("meta") / "ragdp_source.json"     # python -m envs.to_lerobot: the ragdp task
ACTION = "action"
_NON_STATE_DTYPES = ("video", "image", "string")


class LeRobotDatasetError(ConfigError):
    """A directory that is not a readable LeRobotDataset, or a request it cannot serve."""


def is_lerobot_dataset(path: str | Path) -> bool:
    return (Path(path) / INFO).is_file()


@dataclass
class Episodes:
    """Demonstrations read from a dataset: per episode (N, obs_dim) and (N, action_dim)."""

    indices: list[int]            # episode_index of each
    obs: list[np.ndarray]         # observation keys concatenated in the requested order
    actions: list[np.ndarray]
    dims: dict[str, int]          # flattened size of each requested observation key

    @property
    def names(self) -> list[str]:
        return [f"episode_{i}" for i in self.indices]

    def __len__(self) -> int:
        return len(self.indices)


class LeRobotDataset:
    """A LeRobotDataset on local disk (nothing is downloaded)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        info_path = self.root / INFO
        if not info_path.is_file():
            raise LeRobotDatasetError(f"{self.root} is not a LeRobotDataset: {INFO} is missing")
        try:
            self.info = json.loads(info_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise LeRobotDatasetError(f"{info_path}: not valid JSON ({e})") from None
        self.version = self.info.get("codebase_version")
        if self.version not in VERSIONS:
            raise LeRobotDatasetError(f"{info_path}: codebase_version {self.version!r} is not "
                                      f"supported (this reader knows {', '.join(VERSIONS)})")
        features = self.info.get("features")
        if not isinstance(features, dict) or not features:
            raise LeRobotDatasetError(f"{info_path}: no 'features'")
        self.features: dict[str, dict] = features
        self.fps = self.info.get("fps")

    # -- metadata -------------------------------------------------------------------------------
    def source_task(self) -> str | None:
        """The ragdp task whose demonstrations the dataset holds: meta/ragdp_source.json's
        "task", written by `python -m envs.to_lerobot`; None for other datasets."""
        path = self.root / SOURCE
        if not path.is_file():
            return None
        try:
            task = json.loads(path.read_text()).get("task")
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
            raise LeRobotDatasetError(f"{path}: not a JSON object") from None
        return task if isinstance(task, str) and task else None

    def dim(self, key: str) -> int:
        ft = self._feature(key)
        return int(np.prod(ft.get("shape") or [1]))

    def _feature(self, key: str) -> dict:
        if key not in self.features:
            state = [k for k, f in self.features.items()
                     if f.get("dtype") not in _NON_STATE_DTYPES and k.startswith("observation.")]
            raise LeRobotDatasetError(f"{self.root}: feature {key!r} is not in the dataset; its "
                                      f"state features are {state}")
        ft = self.features[key]
        if ft.get("dtype") in _NON_STATE_DTYPES:
            raise LeRobotDatasetError(
                f"{self.root}: feature {key!r} is a {ft.get('dtype')} feature; only numeric "
                "(state) features are read: knowledge-base keys come from the state features and "
                "video frames are not decoded")
        return ft

    def episode_lengths(self) -> dict[int, int]:
        """episode_index -> length, from the episode index (meta/episodes*)."""
        meta = self.root / "meta"
        if self.version == "v3.0":
            import pyarrow.parquet as pq
            files = sorted((meta / "episodes").glob("**/*.parquet"))
            if not files:
                raise LeRobotDatasetError(f"{self.root}: meta/episodes/ holds no parquet files")
            out: dict[int, int] = {}
            for f in files:
                t = pq.read_table(f, columns=["episode_index", "length"])
                out.update(zip(t.column("episode_index").to_pylist(),
                               t.column("length").to_pylist()))
            return out
        path = meta / "episodes.jsonl"
        if not path.is_file():
            raise LeRobotDatasetError(f"{self.root}: meta/episodes.jsonl is missing")
        out = {}
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if line.strip():
                try:
                    row = json.loads(line)
                    out[int(row["episode_index"])] = int(row["length"])
                except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                    raise LeRobotDatasetError(f"{path}:{n}: not an episode record") from None
        return out

    def split(self, name: str) -> list[int]:
        """Episode indices of a split of meta/info.json ("train": "0:12")."""
        splits = self.info.get("splits") or {}
        if name not in splits:
            raise LeRobotDatasetError(f"{self.root}: no split {name!r}; it has {sorted(splits)}")
        try:
            lo, hi = (int(v) for v in str(splits[name]).split(":"))
        except ValueError:
            raise LeRobotDatasetError(f"{self.root}: split {name!r} is {splits[name]!r}, "
                                      "not 'start:stop'") from None
        return list(range(lo, hi))

    def stats(self) -> dict[str, dict[str, np.ndarray]]:
        """Per-feature statistics (min, max, mean, std, ...) as float64 arrays: meta/stats.json,
        or for v2.1 the per-episode statistics aggregated (count-weighted moments)."""
        meta = self.root / "meta"
        if (meta / "stats.json").is_file():
            raw = json.loads((meta / "stats.json").read_text())
            return {k: {s: np.asarray(v, dtype=np.float64).reshape(-1) for s, v in st.items()}
                    for k, st in raw.items() if isinstance(st, dict)}
        path = meta / "episodes_stats.jsonl"
        if not path.is_file():
            raise LeRobotDatasetError(f"{self.root}: neither meta/stats.json nor "
                                      "meta/episodes_stats.jsonl")
        per_key: dict[str, list[dict]] = {}
        for line in path.read_text().splitlines():
            if line.strip():
                for k, st in json.loads(line)["stats"].items():
                    per_key.setdefault(k, []).append(st)
        return {k: _aggregate(v) for k, v in per_key.items()}

    def digest(self) -> str:
        """sha256 over meta/info.json and every data parquet file (paths and contents)."""
        h = hashlib.sha256()
        for f in [self.root / INFO, *self._data_files()]:
            h.update(str(f.relative_to(self.root)).encode())
            h.update(hashlib.sha256(f.read_bytes()).digest())
        return h.hexdigest()

    def _data_files(self) -> list[Path]:
        files = sorted((self.root / "data").glob("**/*.parquet"))
        if not files:
            raise LeRobotDatasetError(f"{self.root}: data/ holds no parquet files")
        return files

    # -- frames ---------------------------------------------------------------------------------
    def read(self, obs_keys: list[str], episodes: list[int] | None = None,
             action_key: str = ACTION) -> Episodes:
        """The episodes (all, or those listed) with `obs_keys` concatenated per frame."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        dims = {k: self.dim(k) for k in obs_keys}
        action_dim = self.dim(action_key)
        columns = ["episode_index", "frame_index", *obs_keys, action_key]
        parts = []
        for f in self._data_files():
            names = pq.read_schema(f).names
            missing = [c for c in columns if c not in names]
            if missing:
                raise LeRobotDatasetError(f"{f}: columns {missing} are missing")
            parts.append(pq.read_table(f, columns=columns))
        table = pa.concat_tables(parts)
        ep = table.column("episode_index").to_numpy().astype(np.int64)
        frame = table.column("frame_index").to_numpy().astype(np.int64)
        arrays = {k: _column(table, k, d, f"{self.root}") for k, d in
                  [*dims.items(), (action_key, action_dim)]}
        order = np.lexsort((frame, ep))
        ep, frame = ep[order], frame[order]
        arrays = {k: v[order] for k, v in arrays.items()}
        lengths = self.episode_lengths()
        present = np.unique(ep)
        if set(present.tolist()) != set(lengths):
            raise LeRobotDatasetError(
                f"{self.root}: the frames hold episodes {_span(present)} but the episode index "
                f"lists {_span(sorted(lengths))}")
        wanted = present if episodes is None else np.asarray(sorted(set(episodes)))
        unknown = sorted(set(wanted.tolist()) - set(present.tolist()))
        if unknown:
            raise LeRobotDatasetError(f"{self.root}: no episodes {unknown[:5]}")
        bounds = np.searchsorted(ep, wanted), np.searchsorted(ep, wanted, side="right")
        out = Episodes([], [], [], dims)
        for e, lo, hi in zip(wanted.tolist(), *bounds):
            if hi - lo != lengths[e] or not np.array_equal(frame[lo:hi], np.arange(hi - lo)):
                raise LeRobotDatasetError(
                    f"{self.root}: episode {e} has {hi - lo} frames (frame_index "
                    f"{frame[lo]}..{frame[hi - 1]}) but the episode index says {lengths[e]}")
            out.indices.append(int(e))
            out.obs.append(np.concatenate([arrays[k][lo:hi] for k in obs_keys], axis=1))
            out.actions.append(arrays[action_key][lo:hi])
        return out


def _column(table, key: str, dim: int, where: str) -> np.ndarray:
    """A numeric column (scalars, fixed-size or variable lists) as a (rows, dim) float32 array."""
    import pyarrow as pa

    col = table.column(key).combine_chunks()
    n = len(col)
    while pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) \
            or pa.types.is_large_list(col.type):
        col = col.flatten()
    values = col.to_numpy(zero_copy_only=False)
    if values.size != n * dim:
        raise LeRobotDatasetError(f"{where}: column {key!r} holds {values.size} values for {n} "
                                  f"frames, not {dim} per frame")
    values = values.astype(np.float32).reshape(n, dim)
    if not np.isfinite(values).all():
        raise LeRobotDatasetError(f"{where}: column {key!r} holds NaN or infinity")
    return values


def _span(indices) -> str:
    indices = list(indices)
    return f"{indices[0]}..{indices[-1]} ({len(indices)})" if indices else "none"


def _aggregate(stats: list[dict]) -> dict[str, np.ndarray]:
    """Per-episode statistics of one feature combined over the episodes."""
    arr = [{s: np.asarray(v, dtype=np.float64).reshape(-1) for s, v in st.items()} for st in stats]
    out: dict[str, np.ndarray] = {}
    if all("min" in a for a in arr):
        out["min"] = np.min([a["min"] for a in arr], axis=0)
    if all("max" in a for a in arr):
        out["max"] = np.max([a["max"] for a in arr], axis=0)
    if all(k in a for a in arr for k in ("mean", "std", "count")):
        count = np.array([a["count"].sum() for a in arr])[:, None]
        means = np.stack([a["mean"] for a in arr])
        mean = (count * means).sum(0) / count.sum()
        var = (count * (np.stack([a["std"] for a in arr]) ** 2 + (means - mean) ** 2)).sum(0) \
            / count.sum()
        out.update(mean=mean, std=np.sqrt(var), count=count.sum(keepdims=True)[0])
    return out
