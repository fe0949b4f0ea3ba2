"""Quaternion sign canonicalisation of observations.

q and -q are the same rotation, and simulators report either: in the generated Square data the
nut-to-gripper quaternion flips sign about six times per demo, a jump across the whole [-1, 1]
range of four observation dimensions between two consecutive steps. Before normalisation every
quaternion slice is put on the hemisphere of a fixed reference (the principal axis of that
slice's quaternions in the training data), which removes the jumps without changing what the
observation means. All-zero entries (robosuite's relative poses at reset) stay zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import ObservationSpec

# Where the quaternions are (key, offset within the key), per known low-dim layout.
# Square: object = [nut_pos, nut_quat, nut_to_eef_pos, nut_to_eef_quat] (robomimic order).
KNOWN_QUATERNIONS: dict[str, list[tuple[str, int]]] = {
    "NutAssemblySquare": [("object", 3), ("object", 10), ("robot0_eef_quat", 0)],
    "ToolHang": [("robot0_eef_quat", 0)],
}


@dataclass(frozen=True)
class QuaternionCanonicalizer:
    offsets: tuple[int, ...]        # start of each quaternion in the flat observation
    refs: np.ndarray                # (K, 4) unit reference per quaternion

    @classmethod
    def fit(cls, obs: np.ndarray, offsets: list[int]) -> QuaternionCanonicalizer:
        obs = np.asarray(obs, dtype=np.float64).reshape(-1, obs.shape[-1])
        refs = []
        for o in offsets:
            q = obs[:, o:o + 4]
            q = q[np.linalg.norm(q, axis=1) > 0.5]
            if len(q) == 0:
                refs.append(np.array([0.0, 0.0, 0.0, 1.0]))
                continue
            _, vecs = np.linalg.eigh(q.T @ q)          # principal axis of the q q^T scatter
            ref = vecs[:, -1]
            refs.append(ref if ref[np.argmax(np.abs(ref))] > 0 else -ref)
        return cls(tuple(int(o) for o in offsets), np.asarray(refs, dtype=np.float32))

    @classmethod
    def for_layout(cls, env_name: str, spec: ObservationSpec, obs: np.ndarray
                   ) -> QuaternionCanonicalizer | None:
        places = KNOWN_QUATERNIONS.get(env_name)
        if not places:
            return None
        slices = spec.slices()
        offsets = [slices[k].start + off for k, off in places if k in slices]
        return cls.fit(obs, offsets) if offsets else None

    def apply(self, obs: np.ndarray) -> np.ndarray:
        """Flip each quaternion onto its reference's hemisphere; any leading shape."""
        out = np.array(obs, dtype=np.float32, copy=True)
        for o, ref in zip(self.offsets, self.refs):
            q = out[..., o:o + 4]
            sign = np.where((q * ref).sum(-1, keepdims=True) < 0, -1.0, 1.0).astype(np.float32)
            out[..., o:o + 4] = q * sign
        return out

    def to_dict(self) -> dict:
        return {"offsets": list(self.offsets), "refs": self.refs.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> QuaternionCanonicalizer:
        refs = np.asarray(d["refs"], dtype=np.float32).reshape(-1, 4)
        if len(refs) != len(d["offsets"]):
            raise ValueError("malformed quaternion canonicaliser: offsets and refs differ")
        return cls(tuple(int(o) for o in d["offsets"]), refs)
