"""Cutting (observation window, action chunk) pairs out of demonstrations.

Diffusion Policy's sequence sampler: a sequence of `horizon` (T_p) steps starts at every index
from -(T_o - 1) to N - T_p + (T_a - 1); indices outside the demo repeat its first or last step
(edge padding). The observation window is the sequence's first T_o steps, the action chunk all
T_p steps, so the chunk starts at the first observed step and the executed actions are chunk
steps T_o - 1 .. T_o - 2 + T_a. A window's "step" is its last observed step, the control step
at which a policy would be asked for this chunk. Training windows and the knowledge base are
cut by the same function.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class WindowSpec:
    n_obs_steps: int = 2      # T_o
    horizon: int = 16         # T_p
    n_action_steps: int = 8   # T_a

    def __post_init__(self):
        if not (1 <= self.n_obs_steps and 1 <= self.n_action_steps
                and self.n_obs_steps - 1 + self.n_action_steps <= self.horizon):
            raise ValueError(f"need T_o - 1 + T_a <= T_p, got {self}")

    @property
    def action_slice(self) -> slice:
        """The chunk steps a policy executes."""
        start = self.n_obs_steps - 1
        return slice(start, start + self.n_action_steps)

    @property
    def min_length(self) -> int:
        """The shortest demo that gives a window (one whose last T_a actions are its own)."""
        return self.horizon - self.n_action_steps - self.n_obs_steps + 2

    def starts(self, length: int) -> np.ndarray:
        """Every sequence start index for a demo of `length` steps."""
        first = -(self.n_obs_steps - 1)
        last = length - self.horizon + (self.n_action_steps - 1)
        return np.arange(first, last + 1)


@dataclass
class Windows:
    obs: np.ndarray        # (W, T_o, obs_dim)
    actions: np.ndarray    # (W, T_p, action_dim)
    demo: np.ndarray       # (W,) index of the demo each came from
    step: np.ndarray       # (W,) the window's last observed step within its demo

    def __len__(self) -> int:
        return len(self.step)


def _padded(arr: np.ndarray, starts: np.ndarray, size: int) -> np.ndarray:
    idx = np.clip(starts[:, None] + np.arange(size)[None, :], 0, len(arr) - 1)
    return arr[idx]


def cut_windows(obs: np.ndarray, actions: np.ndarray, spec: WindowSpec, demo: int = 0) -> Windows:
    """All windows of one demo; obs (N, obs_dim) and actions (N, action_dim) step-aligned."""
    if len(obs) != len(actions):
        raise ValueError(f"obs and actions differ in length: {len(obs)} vs {len(actions)}")
    starts = spec.starts(len(obs))
    return Windows(
        obs=_padded(np.asarray(obs), starts, spec.n_obs_steps),
        actions=_padded(np.asarray(actions), starts, spec.horizon),
        demo=np.full(len(starts), demo, dtype=np.int64),
        step=starts + spec.n_obs_steps - 1,
    )


def cut_all(demos: list[tuple[np.ndarray, np.ndarray]], spec: WindowSpec) -> Windows:
    """Windows of many demos, concatenated; `demo` indexes into `demos`."""
    parts = [cut_windows(o, a, spec, i) for i, (o, a) in enumerate(demos)]
    parts = [p for p in parts if len(p)]
    if not parts:
        raise ValueError("no windows: every demo is shorter than the window")
    return Windows(*(np.concatenate([getattr(p, f) for p in parts])
                     for f in ("obs", "actions", "demo", "step")))
