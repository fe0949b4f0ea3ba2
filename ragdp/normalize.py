"""Per-dimension affine normalisers, kept apart from the network and saved as JSON.

normalised = (x - offset) * scale. Modes:
- "identity": scale 1, offset 0 (robomimic's delta actions are already in [-1, 1]);
- "minmax": the data's [min, max] to [-1, 1] (Diffusion Policy's "limits" normaliser);
- "zscore": (x - mean) / std (RAGDP's retrieval embedding f).
Dimensions whose range or std is below `eps` are only centred, never blown up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

MODES = ("identity", "minmax", "zscore")


@dataclass(frozen=True)
class Normalizer:
    mode: str
    offset: np.ndarray  # (d,)
    scale: np.ndarray   # (d,)

    @classmethod
    def fit(cls, data: np.ndarray, mode: str, eps: float = 1e-4) -> Normalizer:
        if mode not in MODES:
            raise ValueError(f"unknown normaliser mode {mode!r}; choose one of {MODES}")
        data = np.asarray(data, dtype=np.float64).reshape(-1, np.shape(data)[-1])
        if not np.isfinite(data).all():
            raise ValueError("cannot fit a normaliser on data with NaN or infinity")
        d = data.shape[1]
        if mode == "identity":
            offset, scale = np.zeros(d), np.ones(d)
        elif mode == "minmax":
            lo, hi = data.min(0), data.max(0)
            offset = (lo + hi) / 2
            half = (hi - lo) / 2
            scale = np.where(half > eps / 2, 1.0 / np.maximum(half, eps / 2), 1.0)
        else:
            offset = data.mean(0)
            std = data.std(0)
            scale = np.where(std > eps, 1.0 / np.maximum(std, eps), 1.0)
        return cls(mode, offset.astype(np.float32), scale.astype(np.float32))

    @property
    def dim(self) -> int:
        return int(self.offset.shape[0])

    def normalize(self, x):
        return (x - self._like(self.offset, x)) * self._like(self.scale, x)

    def unnormalize(self, x):
        return x / self._like(self.scale, x) + self._like(self.offset, x)

    @staticmethod
    def _like(v: np.ndarray, x):
        if isinstance(x, torch.Tensor):
            return torch.as_tensor(v, dtype=x.dtype, device=x.device)
        return v.astype(np.asarray(x).dtype if np.asarray(x).dtype.kind == "f" else np.float32)

    def to_dict(self) -> dict:
        return {"mode": self.mode, "offset": self.offset.tolist(), "scale": self.scale.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> Normalizer:
        offset = np.asarray(d["offset"], dtype=np.float32)
        scale = np.asarray(d["scale"], dtype=np.float32)
        if d.get("mode") not in MODES or offset.shape != scale.shape or offset.ndim != 1:
            raise ValueError(f"malformed normaliser: mode {d.get('mode')!r}, "
                             f"offset {offset.shape}, scale {scale.shape}")
        if not (np.isfinite(offset).all() and np.isfinite(scale).all()) or (scale == 0).any():
            raise ValueError("malformed normaliser: non-finite or zero entries")
        return cls(d["mode"], offset, scale)
