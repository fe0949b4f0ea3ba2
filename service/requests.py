"""The one request-validation path: a contract `ActRequest` (decoded by either transport)
becomes a validated `Job` (policy, sampling plan, observation window, camera windows, seed),
or a `ServiceError` (INVALID_ARGUMENT) whose message says what is wrong and where."""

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
from ragdp.warm import Previous
from ragdp_wire.contract import SEED_LIMIT, ActRequest, bound_problem, field_of

from .errors import invalid
from .images import ImageLimits, image_windows
from .registry import Entry, Registry
from .sessions import MAX_SESSION_ID

DRAWN_SEED_LIMIT = 1 << 32      # drawn seeds stay exact in JSON clients (doubles)
EXECUTED_STEPS = field_of(ActRequest, "executed_steps")


@dataclass(eq=False)
class Job:
    entry: Entry
    plan: SamplingPlan
    obs: np.ndarray                     # (T_o, obs_dim) float32, finite
    seed: int
    return_chunk: bool
    deadline: float | None              # time.monotonic() after which a queued job is dropped
    request_id: str = ""
    arrived: float = field(default_factory=time.monotonic)
    session: str | None = None          # warm plans: the robot's session id
    reset: bool = False                 # a new episode in that session
    previous: Previous | None = None    # warm plans: the session's last chunk (set by the service)
    images: dict[str, np.ndarray] | None = None   # image policies: camera -> (T_o, C, H, W) uint8
    committed: np.ndarray | None = None  # (k, A) raw actions held fixed in the chunk
    executed: int | None = None         # warm plans: steps executed since the previous call

    @property
    def key(self) -> tuple:
        """Jobs with equal keys (policy, resolved sampling request) may share a batch."""
        return (self.entry.name, *self.plan.key)

    @staticmethod
    def rows(jobs: list[Job], name: str) -> list | None:
        """A batch's per-row `name` (committed, executed) for Policy.act; None when no row
        has one."""
        values = [getattr(j, name) for j in jobs]
        return None if all(v is None for v in values) else values

    @staticmethod
    def stack_images(jobs: list[Job]) -> dict[str, np.ndarray] | None:
        """A batch's camera windows for Policy.act: per camera (B, T_o, C, H, W); None for a
        policy without images (the jobs of a batch share their policy)."""
        if jobs[0].images is None:
            return None
        return {k: np.stack([j.images[k] for j in jobs]) for k in jobs[0].images}


def resolve_entry(registry: Registry, name: str | None) -> Entry:
    entry = registry.lookup(name)
    if entry is not None:
        return entry
    loaded = ", ".join(registry.names()) or "none"
    if name is None:
        raise invalid(f"policy: required (no default policy is declared); loaded: {loaded}")
    raise invalid(f"policy: unknown policy {name!r}; loaded: {loaded}")


def _as_matrix(value: Any, what: str, rows: int | None, cols: int,
               max_rows: int | None = None) -> np.ndarray:
    """`value` as a (rows, cols) float32 array (rows None: 1 to `max_rows` of them), or a
    message naming `what`."""
    shape = f"{rows} steps x {cols} values" if rows is not None else \
        f"1 to {max_rows} steps x {cols} values"
    if isinstance(value, np.ndarray):
        arr = value
    else:
        if isinstance(value, (list, tuple)):
            lengths = [len(r) if isinstance(r, (list, tuple)) else None for r in value]
            for t, n in enumerate(lengths):
                if n is not None and n != cols:
                    raise invalid(f"{what}: step {t} has {n} values, expected {cols} "
                                  f"(must be {shape})")
        try:
            with np.errstate(over="ignore"):     # too large for float32: inf, reported below
                arr = np.asarray(value, dtype=np.float32)
        except (TypeError, ValueError) as e:
            raise invalid(f"{what}: not a {shape} array of numbers ({e})") from None
    ok = arr.shape == (rows, cols) if rows is not None else \
        arr.ndim == 2 and arr.shape[1] == cols and 1 <= len(arr) <= max_rows
    if not ok:
        raise invalid(f"{what}: must be {shape}, got shape {tuple(arr.shape)}")
    with np.errstate(over="ignore"):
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


def _nonempty(name: str, value: str | None) -> None:
    if value is not None and not value:
        raise invalid(f"{name}: must not be empty (leave it out for the default)")


def prepare(registry: Registry, req: ActRequest, timeout_s: float | None = None,
            max_nfe: int | None = None, request_id: str = "",
            now: float | None = None, limits: ImageLimits = ImageLimits()) -> Job:
    """Validate `req`; `timeout_s` is the transport's deadline (relative to arrival), `limits`
    the server's image limits (ImageLimits.of(settings))."""
    for name in ("policy", "session"):
        _nonempty(name, getattr(req, name))
    entry = resolve_entry(registry, req.policy)
    if req.session is not None and len(req.session) > MAX_SESSION_ID:
        raise invalid(f"session: at most {MAX_SESSION_ID} characters")
    try:        # the contract's bounds, then what the policy's model allows (ragdp.sampling)
        plan = entry.policy.plan(req.sampling)
    except SamplingError as e:
        raise invalid(f"policy {entry.name!r}: {e}") from None
    if max_nfe is not None and plan.expected_nfe > max_nfe:
        raise invalid(f"this request costs {plan.expected_nfe} network evaluations, over the "
                      f"server's cap of {max_nfe} (RAGDP_MAX_NFE); use fewer num_steps")
    obs = observation_window(entry.policy, req.observation)
    images = image_windows(entry.policy, req.images, limits)
    committed = None
    if req.committed is not None:
        p = entry.policy
        committed = _as_matrix(req.committed, "committed", None, p.action_dim, p.max_committed)
        if not np.isfinite(committed).all():
            raise invalid("committed: NaN and infinity are not allowed")
    problem = bound_problem(EXECUTED_STEPS, req.executed_steps)
    if problem:
        raise invalid(problem)
    if req.seed is None:
        seed = secrets.randbelow(DRAWN_SEED_LIMIT)
    elif not 0 <= req.seed < SEED_LIMIT:
        raise invalid(f"seed must be in [0, 2^64), got {req.seed}")
    else:
        seed = int(req.seed)
    now = time.monotonic() if now is None else now
    deadline = None
    if timeout_s is not None:
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise invalid(f"timeout must be a positive number, got {timeout_s}")
        deadline = now + timeout_s
    return Job(entry, plan, obs, seed, bool(req.return_chunk), deadline, request_id,
               arrived=now, session=req.session, reset=bool(req.reset), images=images,
               committed=committed, executed=req.executed_steps)
