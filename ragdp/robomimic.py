"""Reading and writing robomimic's HDF5 demonstration layout (h5py + numpy + json only).

Layout (https://robomimic.github.io/docs/datasets/overview.html)::

    data/                       attrs: total (sum of num_samples), env_args (JSON string:
                                       {"env_name", "type", "env_kwargs"})
    data/demo_<i>/              attrs: num_samples
        actions   (N, A)
        rewards   (N,)
        dones     (N,)
        states    (N, S)        flattened simulator states (for replay)
        obs/<key>      (N, ...)
        next_obs/<key> (N, ...)
    mask/<filter>               1-D array of demo names as byte strings (train, valid, ...)

The reader is lazy (nothing but metadata is read until a demo is asked for) and raises
`RobomimicFormatError` naming the file, the HDF5 path and what is wrong. The writer produces a
file only on `commit()`: it writes to a temporary name in the destination directory and then
renames it, so an interrupted write never leaves a file that looks complete.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from .errors import ConfigError

_DEMO_RE = re.compile(r"^demo_(\d+)$")


class RobomimicFormatError(ConfigError):
    """A file does not follow robomimic's layout, or a request does not fit the file."""


@dataclass
class Demo:
    """One demonstration; obs/next_obs hold only the keys that were asked for."""

    name: str
    actions: np.ndarray
    obs: dict[str, np.ndarray]
    rewards: np.ndarray | None = None
    dones: np.ndarray | None = None
    states: np.ndarray | None = None
    next_obs: dict[str, np.ndarray] | None = None
    attrs: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.actions.shape[0])


def _demo_index(name: str) -> int:
    m = _DEMO_RE.match(name)
    return int(m.group(1)) if m else -1


def _decode(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.generic):
        return value.item()
    return value


class RobomimicDataset:
    """A robomimic HDF5 file opened for reading. Use as a context manager or call `close()`."""

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"no robomimic dataset at {self.path}")
        try:
            self._f = h5py.File(self.path, "r")
        except OSError as e:
            raise RobomimicFormatError(f"{self.path}: not a readable HDF5 file ({e})") from e
        if "data" not in self._f or not isinstance(self._f["data"], h5py.Group):
            top = sorted(self._f.keys())
            self._f.close()
            raise RobomimicFormatError(f"{self.path}: missing group 'data/' (top level has {top})")
        self._data = self._f["data"]
        names = list(self._data.keys())
        bad = [n for n in names if _demo_index(n) < 0]
        if bad:
            self._f.close()
            raise RobomimicFormatError(f"{self.path}: data/ holds entries that are not "
                                       f"'demo_<i>': {bad[:5]}")
        self._demo_names = sorted(names, key=_demo_index)

    # -- metadata ---------------------------------------------------------------------------

    def _err(self, where: str, what: str) -> RobomimicFormatError:
        return RobomimicFormatError(f"{self.path}: {where}: {what}")

    @property
    def env_args(self) -> dict[str, Any]:
        """The simulator description: {"env_name", "type", "env_kwargs"}."""
        raw = self._data.attrs.get("env_args")
        if raw is None:
            raise self._err("data/", "missing attribute 'env_args'")
        try:
            args = json.loads(_decode(raw))
        except (TypeError, json.JSONDecodeError) as e:
            raise self._err("data/.attrs['env_args']", f"not valid JSON ({e})") from e
        missing = [k for k in ("env_name", "type", "env_kwargs") if k not in args]
        if missing:
            raise self._err("data/.attrs['env_args']", f"lacks {missing}")
        return args

    @property
    def attrs(self) -> dict[str, Any]:
        """All attributes of data/ (JSON strings left as strings)."""
        return {k: _decode(v) for k, v in self._data.attrs.items()}

    @property
    def total(self) -> int:
        if "total" not in self._data.attrs:
            raise self._err("data/", "missing attribute 'total'")
        return int(self._data.attrs["total"])

    def demo_names(self, filter: str | None = None) -> list[str]:
        """Demo names in index order, optionally restricted to a mask filter."""
        if filter is None:
            return list(self._demo_names)
        filters = self.filters
        if filter not in filters:
            raise self._err("mask/", f"no filter {filter!r}; filters in this file: "
                                     f"{filters or 'none'}")
        names = [_decode(n) for n in self._f["mask"][filter][()]]
        unknown = sorted(set(names) - set(self._demo_names), key=_demo_index)
        if unknown:
            raise self._err(f"mask/{filter}", f"names demos that are not in data/: {unknown[:5]}")
        return sorted(names, key=_demo_index)

    @property
    def filters(self) -> list[str]:
        return sorted(self._f["mask"].keys()) if "mask" in self._f else []

    def _group(self, name: str) -> h5py.Group:
        if name not in self._data:
            raise self._err("data/", f"no demo {name!r} (it has {len(self._demo_names)} demos)")
        return self._data[name]

    def obs_keys(self, demo: str | None = None) -> list[str]:
        """Observation keys of a demo (the first one by default)."""
        if not self._demo_names:
            raise self._err("data/", "holds no demos")
        g = self._group(demo or self._demo_names[0])
        if "obs" not in g:
            raise self._err(f"data/{g.name.split('/')[-1]}", "missing group 'obs'")
        return sorted(g["obs"].keys())

    def obs_dims(self, demo: str | None = None) -> dict[str, int]:
        """Per-key flat dimension of the low-dim observations of a demo."""
        name = demo or self._demo_names[0]
        obs = self._group(name)["obs"]
        return {k: int(np.prod(obs[k].shape[1:], dtype=int)) for k in self.obs_keys(name)}

    def num_samples(self, name: str) -> int:
        g = self._group(name)
        if "num_samples" not in g.attrs:
            raise self._err(f"data/{name}", "missing attribute 'num_samples'")
        return int(g.attrs["num_samples"])

    # -- demos ------------------------------------------------------------------------------

    def _array(self, g: h5py.Group, key: str, n: int, where: str) -> np.ndarray:
        if key not in g:
            raise self._err(where, f"missing dataset {key!r} (has {sorted(g.keys())})")
        ds = g[key]
        if not isinstance(ds, h5py.Dataset):
            raise self._err(f"{where}/{key}", "is a group, expected a dataset")
        if ds.ndim == 0 or ds.shape[0] != n:
            raise self._err(f"{where}/{key}",
                            f"has shape {ds.shape}, expected {n} rows (num_samples={n})")
        return ds[()]

    def _obs_group(self, name: str, group: str, keys: Sequence[str], n: int,
                   low_dim: bool) -> dict[str, np.ndarray]:
        g = self._group(name)
        where = f"data/{name}/{group}"
        if group not in g:
            raise self._err(f"data/{name}", f"missing group {group!r}")
        available = sorted(g[group].keys())
        unknown = [k for k in keys if k not in g[group]]
        if unknown:
            raise self._err(where, f"unknown obs key(s) {unknown}; available: {available}")
        out = {}
        for k in keys:
            a = self._array(g[group], k, n, where)
            if low_dim:
                if a.ndim == 1:
                    a = a[:, None]
                elif a.ndim != 2:
                    raise self._err(f"{where}/{k}", f"has shape {a.shape}; low-dim obs must be "
                                                    "(N, d)")
            out[k] = a
        return out

    def load(self, name: str, obs_keys: Sequence[str] | None = None, *,
             next_obs: bool = False, extras: bool = True, low_dim: bool = True) -> Demo:
        """Read one demo. `obs_keys=None` reads every key; `extras` adds rewards/dones/states."""
        g = self._group(name)
        where = f"data/{name}"
        n = self.num_samples(name)
        keys = list(obs_keys) if obs_keys is not None else self.obs_keys(name)
        actions = self._array(g, "actions", n, where)
        if actions.ndim != 2:
            raise self._err(f"{where}/actions", f"has shape {actions.shape}, expected (N, A)")
        demo = Demo(name=name, actions=actions, obs=self._obs_group(name, "obs", keys, n, low_dim),
                    attrs={k: _decode(v) for k, v in g.attrs.items()})
        if next_obs:
            demo.next_obs = self._obs_group(name, "next_obs", keys, n, low_dim)
        if extras:
            demo.rewards = self._array(g, "rewards", n, where)
            demo.dones = self._array(g, "dones", n, where)
            demo.states = self._array(g, "states", n, where)
        return demo

    def demos(self, obs_keys: Sequence[str] | None = None, filter: str | None = None,
              **kwargs: Any) -> Iterator[Demo]:
        """Lazily yield demos (of a mask filter) in index order."""
        for name in self.demo_names(filter):
            yield self.load(name, obs_keys, **kwargs)

    def validate(self, obs_keys: Sequence[str] | None = None) -> None:
        """Check every demo's shapes and counts against num_samples and data/.attrs['total'],
        without reading the arrays."""
        total = 0
        for name in self._demo_names:
            g = self._group(name)
            n = self.num_samples(name)
            total += n
            keys = list(obs_keys) if obs_keys is not None else self.obs_keys(name)
            for group in ("obs", "next_obs"):
                if group not in g:
                    raise self._err(f"data/{name}", f"missing group {group!r}")
                missing = [k for k in keys if k not in g[group]]
                if missing:
                    raise self._err(f"data/{name}/{group}",
                                    f"unknown obs key(s) {missing}; available: "
                                    f"{sorted(g[group].keys())}")
            for path in ("actions", "rewards", "dones", "states",
                         *(f"obs/{k}" for k in keys), *(f"next_obs/{k}" for k in keys)):
                if path not in g:
                    raise self._err(f"data/{name}", f"missing dataset {path!r}")
                shape = g[path].shape
                if len(shape) == 0 or shape[0] != n:
                    raise self._err(f"data/{name}/{path}", f"has shape {shape}, expected {n} "
                                                           f"rows (num_samples={n})")
        if "total" in self._data.attrs and self.total != total:
            raise self._err("data/", f"attribute total={self.total} but the demos' num_samples "
                                     f"sum to {total}")
        for f in self.filters:
            self.demo_names(f)

    def __len__(self) -> int:
        return len(self._demo_names)

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> RobomimicDataset:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_dataset(path: str | os.PathLike[str]) -> RobomimicDataset:
    return RobomimicDataset(path)


def read_demos(path: str | os.PathLike[str], obs_keys: Sequence[str],
               filter: str | None = None) -> list[dict[str, Any]]:
    """Low-dim training view: [{"name", "obs": {key: (N, d) float32}, "actions": (N, A)}]."""
    with open_dataset(path) as ds:
        out = []
        for demo in ds.demos(obs_keys, filter=filter, extras=False):
            out.append({"name": demo.name,
                        "obs": {k: v.astype(np.float32) for k, v in demo.obs.items()},
                        "actions": demo.actions.astype(np.float32)})
        return out


def read_env_args(path: str | os.PathLike[str]) -> dict[str, Any]:
    with open_dataset(path) as ds:
        return ds.env_args


class RobomimicWriter:
    """Write demos into a new robomimic file; nothing appears at `path` until `commit()`.

    Used as a context manager, an exception inside the block discards the partial file.
    """

    def __init__(self, path: str | os.PathLike[str], env_args: Mapping[str, Any]):
        missing = [k for k in ("env_name", "type", "env_kwargs") if k not in env_args]
        if missing:
            raise ValueError(f"env_args lacks {missing}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.partial-{os.getpid()}")
        self._f = h5py.File(self._tmp, "w")
        self._data = self._f.create_group("data")
        self._data.attrs["env_args"] = json.dumps(dict(env_args))
        self._total = 0
        self._count = 0
        self._masks: dict[str, list[str]] = {}

    @property
    def demo_names(self) -> list[str]:
        return [f"demo_{i}" for i in range(self._count)]

    def add_demo(self, *, obs: Mapping[str, np.ndarray], actions: np.ndarray,
                 rewards: np.ndarray, dones: np.ndarray, states: np.ndarray,
                 next_obs: Mapping[str, np.ndarray] | None = None,
                 final_obs: Mapping[str, np.ndarray] | None = None,
                 attrs: Mapping[str, Any] | None = None) -> str:
        """Append demo_<i>. next_obs defaults to obs shifted by one, ending with `final_obs`
        (the observation after the last action). Returns the demo's name."""
        actions = np.asarray(actions)
        n = actions.shape[0]
        if actions.ndim != 2 or n == 0:
            raise ValueError(f"actions must be (N, A) with N > 0, got {actions.shape}")
        if next_obs is None:
            if final_obs is None:
                raise ValueError("give next_obs or final_obs")
            next_obs = {k: np.concatenate([np.asarray(v)[1:], np.asarray(final_obs[k])[None]])
                        for k, v in obs.items()}
        arrays: dict[str, np.ndarray] = {
            "actions": actions, "rewards": np.asarray(rewards), "dones": np.asarray(dones),
            "states": np.asarray(states),
            **{f"obs/{k}": np.asarray(v) for k, v in obs.items()},
            **{f"next_obs/{k}": np.asarray(v) for k, v in next_obs.items()},
        }
        if set(obs) != set(next_obs):
            raise ValueError(f"obs keys {sorted(obs)} differ from next_obs keys {sorted(next_obs)}")
        wrong = {k: a.shape for k, a in arrays.items() if a.ndim == 0 or a.shape[0] != n}
        if wrong:
            raise ValueError(f"arrays must have {n} rows (len(actions)); got {wrong}")
        name = f"demo_{self._count}"
        g = self._data.create_group(name)
        g.attrs["num_samples"] = n
        for k, v in (attrs or {}).items():
            g.attrs[k] = json.dumps(v) if isinstance(v, (dict, list, tuple)) else v
        for k, a in arrays.items():
            if a.dtype == np.uint8 and a.ndim >= 3:     # camera frames: gzip, a frame a chunk
                g.create_dataset(k, data=a, compression="gzip", compression_opts=4,
                                 chunks=(1, *a.shape[1:]))
            else:
                g.create_dataset(k, data=a)
        self._count += 1
        self._total += n
        return name

    def set_mask(self, filter: str, demo_names: Sequence[str]) -> None:
        unknown = sorted(set(demo_names) - set(self.demo_names))
        if unknown:
            raise ValueError(f"mask {filter!r} names demos that were not added: {unknown[:5]}")
        self._masks[filter] = list(demo_names)

    def set_attr(self, key: str, value: Any) -> None:
        """An extra attribute of data/ (dicts and lists are stored as JSON strings)."""
        self._data.attrs[key] = json.dumps(value) if isinstance(value, (dict, list)) else value

    def commit(self) -> Path:
        """Finish the file and move it to `path` atomically."""
        self._data.attrs["total"] = self._total
        if self._masks:
            mask = self._f.create_group("mask")
            for k, names in self._masks.items():
                mask.create_dataset(k, data=np.array(names, dtype="S"))
        self._f.close()
        with open(self._tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Discard the partial file."""
        if self._f.id.valid:
            self._f.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> RobomimicWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *rest: object) -> None:
        if exc_type is None:
            if self._f.id.valid:
                self.commit()
        else:
            self.abort()
