"""The one request-validation path: a transport-neutral act request becomes a validated `Job`
(policy, sampling plan, observation window, seed), or a `ServiceError` (INVALID_ARGUMENT)
whose message says what is wrong and where."""

from __future__ import annotations

import math
import secrets
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ragdp.policy import ObservationError, Policy
from ragdp.sampling import SamplingError, SamplingPlan

from .errors import invalid
from .registry import Entry, Registry

SEED_LIMIT = 1 << 64            # seeds are uint64
DRAWN_SEED_LIMIT = 1 << 32      # drawn seeds stay exact in JSON clients (doubles)


@dataclass
class ActInput:
    """An act request as decoded by a transport. `observation` is the last T_o observations:
    a (T_o, obs_dim) array-like in the policy's key order, or a mapping key -> (T_o, dim)."""
    observation: Any
    policy: str | None = None
    sampler: str | None = None
    num_steps: int | None = None
    leap_ratio: float | None = None
    base: str | None = None
    seed: int | None = None
    return_chunk: bool = False
    timeout_s: float | None = None      # the client's deadline, relative to arrival


@dataclass(eq=False)
class Job:
    entry: Entry
    plan: SamplingPlan
    obs: np.ndarray                     # (T_o, obs_dim) float32, finite
    seed: int
    return_chunk: bool
    deadline: float | None              # time.monotonic() after which the job is dropped
    arrived: float = field(default_factory=time.monotonic)

    @property
    def key(self) -> tuple:
        """Jobs with equal keys may share a batch."""
        p = self.plan
        return (self.entry.name, p.sampler, p.base, p.num_steps, p.leap_ratio)


def resolve_entry(registry: Registry, name: str | None) -> Entry:
    entry = registry.lookup(name)
    if entry is not None:
        return entry
    loaded = ", ".join(registry.names()) or "none"
    if not name:
        raise invalid(f"policy: required when more than one policy is loaded; loaded: {loaded}")
    raise invalid(f"policy: unknown policy {name!r}; loaded: {loaded}")


def _as_matrix(value: Any, what: str, rows: int, cols: int) -> np.ndarray:
    """`value` as a (rows, cols) float32 array, or a message naming `what`."""
    if isinstance(value, np.ndarray):
        arr = value
    else:
        if isinstance(value, (list, tuple)):
            lengths = [len(r) if isinstance(r, (list, tuple)) else None for r in value]
            for t, n in enumerate(lengths):
                if n is not None and n != cols:
                    raise invalid(f"{what}: step {t} has {n} values, expected {cols} "
                                  f"(must be {rows} steps x {cols} values)")
        try:
            with np.errstate(over="ignore"):     # too large for float32: inf, reported below
                arr = np.asarray(value, dtype=np.float32)
        except (TypeError, ValueError) as e:
            raise invalid(f"{what}: not a {rows} x {cols} array of numbers ({e})") from None
    if arr.shape != (rows, cols):
        raise invalid(f"{what}: must be {rows} steps x {cols} values, got shape "
                      f"{tuple(arr.shape)}")
    return arr.astype(np.float32, copy=False)


def observation_window(policy: Policy, observation: Any) -> np.ndarray:
    """The (T_o, obs_dim) window for `policy` from either observation form."""
    spec, T = policy.observation, policy.horizons.n_obs_steps
    if isinstance(observation, Mapping):
        unknown = [k for k in observation if k not in spec.dims]
        missing = [k for k in spec.keys if k not in observation]
        if unknown:
            raise invalid(f"observation: unknown key(s) {unknown}; policy {policy.name!r} "
                          f"observes {spec.keys}")
        if missing:
            raise invalid(f"observation: missing key(s) {missing}; policy {policy.name!r} "
                          f"observes {spec.keys}")
        parts = [_as_matrix(observation[k], f"observation[{k!r}]", T, spec.dims[k])
                 for k in spec.keys]
        window = np.concatenate(parts, axis=1)
    else:
        window = _as_matrix(observation, f"observation (keys {spec.keys} in this order)", T,
                            spec.dim)
    try:
        return policy.check_obs(window[None])[0]
    except ObservationError as e:
        raise invalid(str(e)) from None


def prepare(registry: Registry, inp: ActInput, now: float | None = None) -> Job:
    entry = resolve_entry(registry, inp.policy)
    if inp.leap_ratio is not None and not math.isfinite(inp.leap_ratio):
        raise invalid(f"leap_ratio must be in [0, 1), got {inp.leap_ratio}")
    try:
        plan = entry.policy.plan(inp.sampler, inp.num_steps, inp.leap_ratio, inp.base)
    except SamplingError as e:
        raise invalid(f"policy {entry.name!r}: {e}") from None
    obs = observation_window(entry.policy, inp.observation)
    if inp.seed is None:
        seed = secrets.randbelow(DRAWN_SEED_LIMIT)
    elif not 0 <= inp.seed < SEED_LIMIT:
        raise invalid(f"seed must be in [0, 2^64), got {inp.seed}")
    else:
        seed = int(inp.seed)
    now = time.monotonic() if now is None else now
    deadline = None
    if inp.timeout_s is not None:
        if not inp.timeout_s > 0:
            raise invalid(f"timeout must be positive, got {inp.timeout_s}")
        deadline = now + inp.timeout_s
    return Job(entry, plan, obs, seed, bool(inp.return_chunk), deadline, arrived=now)
