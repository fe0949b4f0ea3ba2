"""From a robomimic-format file to training windows, normalisers and the knowledge base.

Observation keys come from `--obs-keys` or, for the known robomimic environments, from
LOW_DIM_KEYS (the order is part of the policy's contract and stored in its bundle).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .config import DataSpec, Horizons, ObservationSpec
from .kb import KnowledgeBase, sha256_file
from .normalize import Normalizer
from .quat import QuaternionCanonicalizer
from .robomimic import RobomimicFormatError, open_dataset
from .windows import Windows, cut_all

ROBOT_KEYS = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
LOW_DIM_KEYS: dict[str, list[str]] = {
    "NutAssemblySquare": ["object", *ROBOT_KEYS],
    "ToolHang": ["object", *ROBOT_KEYS],
    "gym_pusht/PushT-v0": ["agent_pos", "environment_state"],
}
# Delta end-effector actions are already in [-1, 1]; Push-T's absolute targets are not.
ACTION_NORMALIZATION = {"gym_pusht/PushT-v0": "minmax"}


@dataclass
class DemoSet:
    names: list[str]
    obs: list[np.ndarray]       # per demo (N, obs_dim), keys concatenated in order
    actions: list[np.ndarray]   # per demo (N, A)

    def __len__(self) -> int:
        return len(self.names)

    def windows(self, horizons: Horizons) -> Windows:
        return cut_all(list(zip(self.obs, self.actions)), horizons.window)


@dataclass
class TrainingData:
    observation: ObservationSpec
    action_dim: int
    horizons: Horizons
    data: DataSpec
    obs_norm: Normalizer
    action_norm: Normalizer
    embed: Normalizer
    quat: QuaternionCanonicalizer | None
    train: DemoSet
    valid: DemoSet | None
    info: dict                  # dataset provenance for the bundle manifest
    kb: KnowledgeBase | None = None   # given (training for an existing bundle), else built

    def prepare_obs(self, obs: np.ndarray) -> np.ndarray:
        """Raw observations -> what the normalisers and the knowledge base see."""
        return self.quat.apply(obs) if self.quat is not None else np.asarray(obs, np.float32)

    def normalized_windows(self, which: str = "train") -> tuple[np.ndarray, np.ndarray]:
        """(obs windows (W, T_o, obs_dim), action chunks (W, T_p, A)), both normalised."""
        demos = self.train if which == "train" else self.valid
        w = demos.windows(self.horizons)
        return (self.obs_norm.normalize(self.prepare_obs(w.obs)).astype(np.float32),
                self.action_norm.normalize(w.actions).astype(np.float32))

    def knowledge_base(self, demos: DemoSet | None = None, index_factory: str = "Flat",
                       search_params: str = "") -> KnowledgeBase:
        """The given knowledge base, or one over `demos` (default: the training split)."""
        if demos is None and self.kb is not None:
            return self.kb
        demos = demos or self.train
        w = demos.windows(self.horizons)
        return KnowledgeBase.from_windows(self.prepare_obs(w.obs),
                                          self.action_norm.normalize(w.actions), w.demo,
                                          w.step, self.embed, demo_names=demos.names,
                                          index_factory=index_factory, search_params=search_params)


def default_obs_keys(env_name: str) -> list[str]:
    if env_name not in LOW_DIM_KEYS:
        raise ValueError(f"no default observation keys for environment {env_name!r}; "
                         f"pass them explicitly (known: {sorted(LOW_DIM_KEYS)})")
    return LOW_DIM_KEYS[env_name]


def read_demo_set(path: str | Path, obs_keys: list[str] | None, filter: str | None
                  ) -> tuple[DemoSet, ObservationSpec, dict]:
    """Demos of one mask filter with observations flattened in key order."""
    with open_dataset(path) as ds:
        env_args = ds.env_args
        keys = obs_keys or default_obs_keys(env_args["env_name"])
        names = ds.demo_names(filter)
        if not names:
            raise RobomimicFormatError(f"{path}: filter {filter!r} selects no demos")
        dims = ds.obs_dims(names[0])
        missing = [k for k in keys if k not in dims]
        if missing:
            raise RobomimicFormatError(f"{path}: observation keys {missing} not in the file; "
                                       f"it has {sorted(dims)}")
        spec = ObservationSpec(keys=keys, dims={k: dims[k] for k in keys})
        obs, actions = [], []
        for demo in ds.demos(keys, filter=filter, extras=False):
            obs.append(np.concatenate([demo.obs[k].reshape(len(demo), -1) for k in keys],
                                      axis=1).astype(np.float32))
            actions.append(demo.actions.astype(np.float32))
    return DemoSet(names, obs, actions), spec, env_args


def load_training_data(path: str | Path, horizons: Horizons = Horizons(),
                       obs_keys: list[str] | None = None, data: DataSpec | None = None,
                       train_filter: str | None = "train", valid_filter: str | None = "valid",
                       ) -> TrainingData:
    path = Path(path)
    with open_dataset(path) as ds:
        filters = [f for f in ds.filters if ds.demo_names(f)]   # empty masks count as absent
    if train_filter is not None and train_filter not in filters:
        train_filter = None  # a file without masks: train on every demo
    train, spec, env_args = read_demo_set(path, obs_keys, train_filter)
    valid = None
    if valid_filter is not None and valid_filter in filters:
        valid, _, _ = read_demo_set(path, spec.keys, valid_filter)
    if data is None:
        data = DataSpec(action_normalization=ACTION_NORMALIZATION.get(env_args["env_name"],
                                                                      "identity"))
    all_obs = np.concatenate(train.obs)
    all_actions = np.concatenate(train.actions)
    quat = QuaternionCanonicalizer.for_layout(env_args["env_name"], spec, all_obs) \
        if data.canonical_quaternions else None
    if quat is not None:
        all_obs = quat.apply(all_obs)
    info = {
        "path": str(path), "sha256": sha256_file(path), "env_name": env_args["env_name"],
        "train_filter": train_filter, "valid_filter": valid_filter if valid else None,
        "train_demos": len(train), "valid_demos": len(valid) if valid else 0,
        "train_steps": int(len(all_obs)),
        "fingerprint": _fingerprint(train),
    }
    return TrainingData(
        observation=spec, action_dim=int(all_actions.shape[1]), horizons=horizons, data=data,
        obs_norm=Normalizer.fit(all_obs, data.obs_normalization),
        action_norm=Normalizer.fit(all_actions, data.action_normalization),
        embed=Normalizer.fit(all_obs, "zscore"), quat=quat,
        train=train, valid=valid, info=info)


def _fingerprint(demos: DemoSet) -> str:
    """sha256 over the training arrays themselves (independent of HDF5 byte layout)."""
    h = hashlib.sha256()
    for name, o, a in zip(demos.names, demos.obs, demos.actions):
        h.update(name.encode())
        h.update(np.ascontiguousarray(o).tobytes())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()
