"""Temporal warm starts (the `ragdp-warm` sampler): the previous call already predicted most of
what the next call must produce.

A chunk covers T_p steps from the last observed one; the robot executes its first T_a, and the
next call's chunk starts T_a steps later. So the previous chunk's unexecuted tail, shifted by
T_a, is a guess for the first T_p - T_a steps of the next chunk; the retrieved chunk supplies
the last T_a. The guess is noised to `start_sigma` and denoised in a step or two.

A session holds one `Previous` per robot. It is used only while the episode continues: a new
episode (`reset`), or a jump of the observation window larger than any the demonstrations make
in T_a steps (`jump_limit`), starts from the retrieved chunk instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Previous:
    chunk: np.ndarray            # (T_p, A) the previous call's chunk, in the network's units
    key: np.ndarray              # (T_o * obs_dim,) its observation window, embedded


def guess(previous: np.ndarray, retrieved: np.ndarray, executed: int) -> np.ndarray:
    """The start chunk: previous[executed:] then the retrieved chunk's last `executed` steps."""
    horizon = len(previous)
    if not 0 < executed < horizon:
        return retrieved
    return np.concatenate([previous[executed:], retrieved[horizon - executed:]]).astype(
        np.float32, copy=False)


JUMP_FACTOR, JUMP_PERCENTILE = 1.5, 95
"""A window farther than 1.5 times the demonstrations' 95th-percentile T_a-step move from the
previous call's is a new situation, not a continuation. On Square an 8-step move is 3.1
(median, embedded units) and two random windows are 8.9 apart, so no limit separates them
cleanly; a false reset only costs a retrieved start instead of a warm one (same NFE), a false
continuation starts from an unrelated chunk, so the limit is tight. Clients should also send
`reset` at an episode's first call (the rollout client does)."""


def transition_distances(keys: np.ndarray, origins: np.ndarray, offset: int) -> np.ndarray:
    """Distances between each knowledge-base key and the key `offset` steps later in the same
    demonstration: how far an observation window moves while a chunk is executed."""
    index = {(int(d), int(s)): i for i, (d, s) in enumerate(origins)}
    pairs = [(i, index[(int(d), int(s) + offset)]) for i, (d, s) in enumerate(origins)
             if (int(d), int(s) + offset) in index]
    if not pairs:
        return np.zeros(0, np.float32)
    a, b = np.asarray(pairs).T
    return np.linalg.norm(keys[a] - keys[b], axis=1)


def jump_limit(keys: np.ndarray, origins: np.ndarray, offset: int) -> float:
    d = transition_distances(keys, origins, offset)
    return float(JUMP_FACTOR * np.percentile(d, JUMP_PERCENTILE)) if len(d) else float("inf")
