"""Named samplers and RAGDP's retrieval-augmented start points, over any noise model.

A request (sampler name, num_steps, leap_ratio, base solver) is validated once into a
`SamplingPlan`: the sigmas to run, the solver to run them with, and where the run starts (the
model's prior or a noised retrieved chunk). `run_plan` then executes it for a batch in which
every row carries its own seed and, for RAGDP, its own retrieved chunk.

- Plain samplers: `ddpm` (ancestral), `ddim` (= Euler on VP timesteps), `dpmpp`
  (DPM-Solver++(2M)) for VP models; `euler`, `heun`, `dpmpp` for VE (EDM) models.
- `ctm`: 1 to a few jumps of a distilled consistency-trajectory student (ragdp/distill.py),
  the Consistency Policy baseline.
- `ragdp-vp` (the paper's Algorithm 1, SDEdit-like): with a base sampler's T-step schedule,
  noise the retrieved chunk to step tau* = floor((1 - r) T) and run the remaining tau* steps.
  r = 0 is the plain sampler, tau* = 0 returns the retrieved chunk. Valid for VP and VE models.
- `ragdp-ve` (Algorithm 2): start at sigma_max from the retrieved chunk plus sigma_max noise and
  take n = floor((1 - r) T) coarse steps across the full T-step sigma schedule. Written for VE
  models; on a DDPM model sigma_max is the last trained timestep's (~2000 for 100 cosine
  steps), where the chunk is lost in the noise: it is the base sampler on coarse steps.

Beyond the paper: starts that carry information, for 1-2 network evaluations, on EDM and
DDPM models alike (a DDPM model through its sigma view: sigma_t = sqrt((1 - abar_t) / abar_t),
fractional timesteps between the trained ones, as k-diffusion wraps a discrete model).

- `ragdp-sde`: SDEdit at the right noise level: the retrieved chunk (or the distance-weighted
  mean of the k nearest, `retrieval_k`) plus `start_sigma` noise, then `num_steps` steps of a
  fresh Karras ramp from start_sigma down (num_steps = NFE for first-order solvers). At
  sigma_max this is RAGDP-VE's schedule; at a few tenths the chunk survives the noise.
- `ragdp-warm`: temporal warm start: the same schedule, starting from the previous call's
  chunk shifted by the T_a executed steps, its missing last T_a steps taken from the retrieved
  chunk (`ragdp.warm`). A row without a usable previous chunk (first call, reset, a jump in the
  observation) starts like `ragdp-sde`.

(`ragdp-auto`, adaptive compute over ragdp-warm, was measured and removed: it did not pay,
docs/results.md.)
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from ragdp_wire.contract import SAMPLING_FIELDS, SamplingRequest, bound_problem

from .errors import ConfigError
from .noise import NoiseModel
from .solvers import SOLVERS, Callback, Denoiser, SolverResult
from .warm import guess


@dataclass(frozen=True)
class SamplerInfo:
    solver: str                 # key of solvers.SOLVERS
    models: frozenset[str]      # noise-model kinds it is valid for


BASE_SAMPLERS: dict[str, SamplerInfo] = {
    "ddpm": SamplerInfo("ancestral", frozenset({"vp"})),
    "ddim": SamplerInfo("euler", frozenset({"vp"})),
    "dpmpp": SamplerInfo("dpmpp_2m", frozenset({"vp", "ve"})),
    "euler": SamplerInfo("euler", frozenset({"ve"})),
    "heun": SamplerInfo("heun", frozenset({"ve"})),
    "ctm": SamplerInfo("ctm", frozenset({"ctm"})),
}
RAGDP_SAMPLERS: dict[str, frozenset[str]] = {
    "ragdp-vp": frozenset({"vp", "ve"}),
    "ragdp-ve": frozenset({"vp", "ve"}),
    "ragdp-sde": frozenset({"vp", "ve"}),
    "ragdp-warm": frozenset({"vp", "ve"}),
}
# samplers that start part-way down the noise range: their defaults and their bounds
PARTIAL_SAMPLERS = ("ragdp-sde", "ragdp-warm")
# (num_steps, start_sigma) of ragdp-sde / ragdp-warm per noise-model kind, measured on
# development seeds, never on the evaluation seeds (docs/results.md): on EDM models 2 steps
# from sigma 2 hold the base's success on square_ph and pusht; on DDPM models 2 steps from
# sigma 0.5 (ragdp-warm: 23/30 and 50/60 where sigma 2 gives 21/30 and 44/60, the DDPM-100
# base 21/30 and 52/60)
PARTIAL_DEFAULTS: dict[str, tuple[int, float]] = {"ve": (2, 2.0), "vp": (2, 0.5)}
DEFAULT_PARTIAL_STEPS, DEFAULT_START_SIGMA = PARTIAL_DEFAULTS["ve"]
PARTIAL_BASE = "dpmpp"   # the default solver of a partial run (at <= 2 steps it is DDIM)
SAMPLER_NAMES = (*BASE_SAMPLERS, *RAGDP_SAMPLERS)
_EPS = 1e-9  # so that (1 - 0.9) * 100 counts as 10 steps, not 9


class SamplingError(ConfigError):
    """A sampling request that is not valid for this model; the message says why."""


def samplers_for(kind: str) -> list[str]:
    base = [n for n, s in BASE_SAMPLERS.items() if kind in s.models]
    return base + [n for n, models in RAGDP_SAMPLERS.items() if kind in models]


def leap_steps(leap_ratio: float, num_steps: int) -> int:
    """floor((1 - r) T), robust to floating-point error in (1 - r)."""
    return math.floor((1.0 - leap_ratio) * num_steps + _EPS)


LEAP_SAMPLERS = ("ragdp-vp", "ragdp-ve")     # the samplers a leap ratio applies to


@dataclass(frozen=True)
class SamplingPlan:
    """A resolved request (`resolve`): every setting it runs, and what that makes of the
    model's schedule. Immutable; equal requests give equal plans (`key`)."""
    request: SamplingRequest     # resolved: start_sigma set for the partial samplers,
    #                              retrieval_k for the ones that retrieve, else unset
    sigmas: torch.Tensor         # the sigmas actually run (decreasing, last is 0)
    start: Literal["prior", "retrieved", "retrieved-only"]
    start_sigma: float           # the std of the noise added to the start sample

    @property
    def sampler(self) -> str:
        return self.request.sampler

    @property
    def base(self) -> str:
        """The plain sampler whose solver runs (the sampler itself for a plain one)."""
        return self.request.base

    @property
    def num_steps(self) -> int:
        return self.request.num_steps

    @property
    def leap_ratio(self) -> float:
        return self.request.leap_ratio

    @property
    def retrieval_k(self) -> int:
        return self.request.retrieval_k or 1

    @property
    def warm(self) -> bool:
        """Starts from the session's previous chunk where there is one (`choose_start`)."""
        return self.sampler == "ragdp-warm"

    @property
    def key(self) -> tuple:
        """Hashable: plans with equal keys sample alike (the server's batching key)."""
        return self.request.key()

    @property
    def needs_retrieval(self) -> bool:
        return self.start != "prior"

    @property
    def noise_draws(self) -> int:
        """Standard-normal samples `run_plan` draws: the start, and an ancestral solver's fresh
        noise before every step but the last."""
        if self.start == "retrieved-only":
            return 0
        n = len(self.sigmas) - 1
        return 1 + (max(0, n - 1) if BASE_SAMPLERS[self.base].solver == "ancestral" else 0)

    @property
    def expected_nfe(self) -> int:
        """Network evaluations of a row."""
        n = len(self.sigmas) - 1
        if self.start == "retrieved-only":
            return 0
        if BASE_SAMPLERS[self.base].solver == "heun":
            return 2 * n - 1
        return n


def sampling_request(request: SamplingRequest | None = None, **settings) -> SamplingRequest:
    """`request` (or an empty one) with `settings` (SamplingRequest's fields) set on it."""
    unknown = sorted(set(settings) - set(SAMPLING_FIELDS))
    if unknown:
        raise TypeError(f"unknown sampling settings {unknown}; known: {', '.join(SAMPLING_FIELDS)}")
    request = SamplingRequest() if request is None else request.sampling
    return dataclasses.replace(request, **settings) if settings else request


# -- the pipeline: resolve (check_bounds, fill_defaults, the schedule), then choose_start ------
def check_bounds(model: NoiseModel, request: SamplingRequest) -> None:
    """Every sampling field of `request` within its bounds: the contract's
    (ragdp_wire.contract.bound_problem), narrowed by this model's (num_steps up to its
    max_steps, start_sigma inside its sigma range). The one bounds check of the sampling
    fields; the noise schedules trust a resolved plan."""
    kind = f" for this {model.kind.upper()} model"
    narrower = {"num_steps": {"le": model.max_steps},
                "start_sigma": {"gt": model.sigma_min, "le": model.sigma_max}}
    for f in dataclasses.fields(SamplingRequest):
        problem = bound_problem(f, getattr(request, f.name), narrower.get(f.name),
                                kind if f.name in narrower else "")
        if problem:
            raise SamplingError(problem)


def fill_defaults(model: NoiseModel, request: SamplingRequest,
                  defaults: SamplingRequest | None = None) -> SamplingRequest:
    """`request` with every setting its sampler uses and it leaves unset filled in: the one
    place defaults are decided. In order: the policy's `defaults` (a bundle's stored default
    request) for its own sampler (its leap ratio for either leap sampler, its T for the other
    one when it is a leap sampler itself), then
    the model's (its native step count and default base sampler), then PARTIAL_DEFAULTS for
    ragdp-sde / ragdp-warm. Settings the sampler does not use stay as asked, for `resolve` to
    refuse."""
    d = defaults or SamplingRequest()
    sampler = request.sampler or d.sampler
    if sampler is None or sampler not in SAMPLER_NAMES:
        return request              # resolve says what is wrong
    own = sampler == d.sampler
    leaps = sampler in LEAP_SAMPLERS and d.sampler in LEAP_SAMPLERS
    partial = sampler in PARTIAL_SAMPLERS
    steps, sigma = PARTIAL_DEFAULTS.get(model.kind, PARTIAL_DEFAULTS["ve"])

    def first(name: str, *fallbacks):
        value = getattr(request, name)
        for v in ((getattr(d, name) if own else None), *fallbacks):
            if value is not None:
                break
            value = v
        return value

    if sampler in BASE_SAMPLERS:
        return dataclasses.replace(request, sampler=sampler, base=request.base or sampler,
                                   num_steps=first("num_steps", model.cfg.default_steps),
                                   leap_ratio=request.leap_ratio or 0.0)
    if partial:
        # a default start beyond a model's range (a short linear-beta DDPM) starts at its top
        return dataclasses.replace(
            request, sampler=sampler, num_steps=first("num_steps", steps),
            base=first("base", PARTIAL_BASE), leap_ratio=request.leap_ratio or 0.0,
            start_sigma=first("start_sigma", min(sigma, model.sigma_max)),
            retrieval_k=first("retrieval_k", 1))
    return dataclasses.replace(
        request, sampler=sampler,
        num_steps=first("num_steps", d.num_steps if leaps else None, model.cfg.default_steps),
        leap_ratio=first("leap_ratio", d.leap_ratio, 0.0),
        base=first("base", model.cfg.default_sampler), retrieval_k=first("retrieval_k", 1))


def resolve(model: NoiseModel, request: SamplingRequest | None = None,
            defaults: SamplingRequest | None = None, *, offered: list[str] | None = None,
            ve_noise_scale: float | None = None) -> SamplingPlan:
    """A sampling request, validated once and resolved against `model` and the policy's
    `defaults` into the plan that runs it: its bounds (`check_bounds`, as asked: an empty name
    is no default), its defaults (`fill_defaults`), what its sampler takes, and the schedule.
    `offered`: the samplers the policy serves (default: every one valid for the model; a
    policy without a knowledge base offers no ragdp sampler), named in a refusal.
    `ve_noise_scale` (an ablation's, not a request's) overrides RAGDP-VE's start noise
    (default sigma_max, as in Algorithm 2). A SamplingError says what is wrong."""
    request = SamplingRequest() if request is None else request.sampling
    check_bounds(model, request)
    kind = model.kind
    offered = samplers_for(kind) if offered is None else offered
    r = fill_defaults(model, request, defaults)
    sampler = r.sampler
    if sampler is None:
        raise SamplingError(f"sampler: required; offered: {', '.join(offered)}")
    if sampler not in SAMPLER_NAMES:
        raise SamplingError(f"unknown sampler {sampler!r}; this policy offers: "
                            f"{', '.join(offered)}")
    if sampler not in samplers_for(kind):
        raise SamplingError(f"sampler {sampler!r} is not valid for a {kind.upper()} model; "
                            f"valid: {', '.join(offered)}")
    if sampler not in offered:
        raise SamplingError(f"this policy has no knowledge base; {sampler!r} needs one "
                            f"(offered: {', '.join(offered)})")
    if r.leap_ratio and sampler not in LEAP_SAMPLERS:
        raise SamplingError(f"{sampler!r} starts at start_sigma, not at a leap ratio"
                            if sampler in PARTIAL_SAMPLERS else
                            f"leap_ratio applies to ragdp samplers only, not {sampler!r}")
    if r.start_sigma is not None and sampler not in PARTIAL_SAMPLERS:
        raise SamplingError(f"start_sigma and retrieval_k do not apply to {sampler!r}"
                            if sampler in BASE_SAMPLERS else
                            f"start_sigma applies to {' and '.join(PARTIAL_SAMPLERS)} only")
    if sampler in BASE_SAMPLERS:
        if r.base != sampler:
            raise SamplingError("'base' applies to ragdp samplers only")
        if r.retrieval_k not in (None, 1):
            raise SamplingError(f"start_sigma and retrieval_k do not apply to {sampler!r}")
        sigmas = model.schedule(r.num_steps)
        return SamplingPlan(_resolved(r, "prior"), sigmas, "prior", float(sigmas[0]))
    valid = [b for b, i in BASE_SAMPLERS.items() if kind in i.models and b != "ctm"]
    if r.base not in valid:
        what = f"for {sampler!r} " if sampler in PARTIAL_SAMPLERS else ""
        raise SamplingError(f"base sampler {r.base!r} is not valid {what}on a {kind.upper()} "
                            f"model; valid: {', '.join(valid)}")
    if sampler in PARTIAL_SAMPLERS:
        sigmas = model.schedule_from(r.num_steps, r.start_sigma)
        return SamplingPlan(_resolved(r, "retrieved"), sigmas, "retrieved", r.start_sigma)
    T, n = r.num_steps, leap_steps(r.leap_ratio, r.num_steps)
    full = model.schedule(T)
    if sampler == "ragdp-vp":
        sigmas = full[T - n:]
        start = "retrieved-only" if n == 0 else "prior" if n == T else "retrieved"
        return SamplingPlan(_resolved(r, start), sigmas, start, float(sigmas[0]))
    # ragdp-ve: n coarse steps spread over the full schedule, always from sigma_max
    if n == 0:
        return SamplingPlan(_resolved(r, "retrieved-only"), full[-1:], "retrieved-only", 0.0)
    sigmas = full[torch.round(torch.linspace(0, T, n + 1, dtype=torch.float64)).long()]
    scale = float(sigmas[0]) if ve_noise_scale is None else float(ve_noise_scale)
    return SamplingPlan(_resolved(r, "retrieved"), sigmas, "retrieved", scale)


def _resolved(r: SamplingRequest, start: str) -> SamplingRequest:
    """The request a plan runs, as the listing shows it and the batching key compares it:
    start_sigma only for the partial samplers, retrieval_k only where a chunk is retrieved."""
    return dataclasses.replace(
        r, start_sigma=r.start_sigma if r.sampler in PARTIAL_SAMPLERS else None,
        retrieval_k=(r.retrieval_k or 1) if start != "prior" else None)


def make_plan(model: NoiseModel, request: SamplingRequest | None = None, *,
              ve_noise_scale: float | None = None, **settings) -> SamplingPlan:
    """`resolve` on the model's own defaults, the request's settings also as keywords."""
    return resolve(model, sampling_request(request, **settings), ve_noise_scale=ve_noise_scale)


def check_default(model: NoiseModel, defaults: SamplingRequest) -> SamplingPlan:
    """The plan of a policy's stored default request (PolicySpec.defaults): a SamplingError
    when the model cannot run it. Its leap ratio, kept for the leap samplers whatever the
    default sampler is, is checked against its bounds."""
    check_bounds(model, defaults)
    return resolve(model, SamplingRequest(), defaults)


@dataclass
class Start:
    """Where each row of a batch starts (`choose_start`), for `run_plan`."""
    chunks: np.ndarray | None        # (B, T_p, A) network units; None: every row from the prior
    found: np.ndarray | None         # (B,) rows that start from `chunks` (else: the prior)
    kinds: list[str]                 # per row: prior, retrieved, retrieved-only or warm
    retrieval: list[dict | None] | None = None   # per row {distance, demo, step}
    keys: np.ndarray | None = None   # (B, key) the windows embedded, when retrieved
    errors: dict[int, str] = dataclasses.field(default_factory=dict)   # rows without answer
    shifts: list[int | None] | None = None   # warm rows: the steps their previous was shifted


def choose_start(plan: SamplingPlan, kb, obs: np.ndarray, previous: Sequence | None = None,
                 executed: Sequence[int | None] | None = None,
                 jump_limit: float = float("inf"), default_executed: int = 0) -> Start:
    """Where each row of a batch of (canonicalised) observation windows starts: the one place
    the start is chosen. A plan that starts from the prior needs nothing; one that retrieves
    takes each row's nearest chunk from `kb` (or with retrieval_k > 1 the distance-weighted
    blend of the k nearest). A row without a neighbour (an approximate index can miss) starts
    from the prior on the same schedule, or has no answer when the plan would return the
    chunk itself. A warm plan (ragdp-warm) starts a row from its session's `previous` call
    where the episode continues (its window within `jump_limit` of the previous one's),
    shifted by the steps the robot executed since (`executed`, per row; unset:
    `default_executed`, the policy's T_a), its missing tail from the retrieved chunk."""
    B = len(obs)
    if not plan.needs_retrieval:
        return Start(None, None, [plan.start] * B)
    if kb is None:
        return _start_without_knowledge_base(plan, previous, executed, default_executed, B)
    r = kb.retrieve(obs, k=plan.retrieval_k)
    found = r.found[:, 0].copy()
    start = blend(r.chunks, r.distances, r.found) if plan.retrieval_k > 1 else r.chunks[:, 0]
    retrieval = [{"distance": float(r.distances[i, 0]), "demo": kb.demo_names[r.demo[i, 0]],
                  "step": int(r.step[i, 0])} if found[i] else None for i in range(B)]
    kinds, errors = [plan.start] * B, {}
    for i in np.flatnonzero(~found):
        if plan.start == "retrieved-only":
            errors[int(i)] = ("the knowledge base found no neighbour for this observation, "
                              "and this leap ratio returns the retrieved chunk itself; use a "
                              "smaller leap_ratio")
        kinds[i] = "prior"
    shifts: list[int | None] = [None] * B
    if plan.warm and previous is not None:
        for i, prev in enumerate(previous):
            if prev is not None and np.linalg.norm(r.keys[i] - prev.key) <= jump_limit:
                shift = default_executed if executed is None or executed[i] is None \
                    else int(executed[i])
                start[i] = guess(prev.chunk, start[i], shift)
                found[i], kinds[i], shifts[i] = True, "warm", shift
    return Start(start, found, kinds, retrieval, r.keys, errors, shifts)


def _start_without_knowledge_base(plan: SamplingPlan, previous: Sequence | None,
                                  executed: Sequence[int | None] | None, default_executed: int,
                                  B: int) -> Start:
    """ragdp-warm on a policy without a knowledge base: a row whose session has a previous
    chunk continues from it, shifted, its missing tail holding the previous chunk's last
    action; a row without one is `cold` (kinds "cold"): it is sampled with the policy's own
    scheduler (`Policy.act`). The session alone says whether the episode continues (no
    demonstrations to tell a jump from a step): a robot sends `reset` at an episode's start."""
    if not plan.warm:
        raise SamplingError(f"{plan.sampler!r} needs a knowledge base")
    rows = [p for p in (previous or [None] * B)]
    shape = next((p.chunk.shape for p in rows if p is not None), None)
    if shape is None:
        return Start(None, None, ["cold"] * B, shifts=[None] * B)
    chunks = np.zeros((B, *shape), np.float32)
    found = np.zeros(B, bool)
    kinds, shifts = ["cold"] * B, [None] * B
    for i, prev in enumerate(rows):
        if prev is None:
            continue
        shift = default_executed if executed is None or executed[i] is None else int(executed[i])
        held = np.repeat(prev.chunk[-1:], len(prev.chunk), axis=0)
        chunks[i] = guess(prev.chunk, held, shift)
        found[i], kinds[i], shifts[i] = True, "warm", shift
    return Start(chunks, found, kinds, shifts=shifts)


SOFT_STEPS = 3
"""How many steps after a committed prefix are drawn towards the previous plan (`commitment`).
Chosen on development seeds (Push-T, 30 episodes from seed 300000 at d = 4, the EDM and DDPM
policies' default request; docs/results.md "Real time"): over the whole overlap the chunk
switched smoothly but held on to the old plan (EDM 16 / 30 successes, boundary / within jerk
1.2) where a hard prefix alone succeeded in 23 / 30 and jumped (2.8); over 3 steps, 19 / 30 and
1.4 (DDPM: 15 / 30 and 1.4 against 12 / 30 and 14 / 30). Checked again once the robot asked
by the threshold d + max(d, 1) (ragdp_client.realtime; at d = 4 a call every 4 steps, so the
soft steps cover most of a chunk's new actions), on the same seeds at d = 4 on both tasks:
successes of 30 (Push-T EDM, Push-T DDPM, Square EDM, Square DDPM) 26 / 25 / 19 / 12 with 3
soft steps, 22 / 22 / 19 / 14 with 1 and 28 / 19 / 22 / 16 with none (82, 77 and 85 in all,
within the noise of 30 episodes), the boundary / within jerk 1.2-1.3, 1.4-1.9 and 1.5-2.3: 3
kept, the only one that keeps the jerk under 1.5x."""


def commitment(committed: Sequence[np.ndarray | None] | None, start: Start, first: int,
               horizon: int, dtype=torch.float32, device="cpu",
               soft_steps: int = SOFT_STEPS) -> Committed | None:
    """What each row holds while it is denoised (`Inpainted`), from its committed actions
    (normalised, (k, A), for the chunk's steps first .. first + k - 1: first = T_o - 1, the
    window's last step): those entries exactly; and for a warm row (its previous chunk
    shifted, `start.shifts`) the next `soft_steps` steps that the previous chunk still covers,
    softly, towards the previous plan, with Real-Time Chunking's soft-mask weights (Black,
    Galliker, Levine 2025): c (e^c - 1) / (e - 1), c falling from 1 to 0 over them. The new
    chunk then takes over from the old plan over a few steps instead of jumping to its own at
    the prefix's end (RTC draws it over the whole overlap: here that held on to a plan made
    from an observation d steps older for too long; SOFT_STEPS). None when no row commits
    anything."""
    if committed is None or all(c is None for c in committed):
        return None
    B = len(committed)
    A = next(c for c in committed if c is not None).shape[1]
    values = np.zeros((B, horizon, A), np.float32)
    mask = np.zeros((B, horizon, 1), np.float32)
    for i, c in enumerate(committed):
        if c is None:
            continue
        k = len(c)
        values[i, first:first + k], mask[i, first:first + k] = c, 1.0
        shift = start.shifts[i] if start.shifts is not None else None
        if shift is None:
            continue
        end = min(horizon - shift, first + k + soft_steps)   # the previous chunk covers
        for j in range(first + k, end):                        # steps < horizon - shift
            x = (end - j) / (end - (first + k) + 1)
            values[i, j] = start.chunks[i, j]
            mask[i, j] = x * math.expm1(x) / math.expm1(1.0)
    return Committed(torch.as_tensor(values, dtype=dtype, device=device),
                     torch.as_tensor(mask, dtype=dtype, device=device))


def blend(chunks: np.ndarray, distances: np.ndarray, found: np.ndarray) -> np.ndarray:
    """The k retrieved chunks of each row (B, k, T, A) as one start chunk: their mean weighted
    by exp(-(d - d_min)), so that a much closer neighbour dominates and equally close ones
    average; neighbours the index did not find get no weight."""
    d = np.where(found, distances, np.inf)
    w = np.exp(-(d - d.min(axis=1, keepdims=True)))
    w = np.where(found, w, 0.0)
    w = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-12)
    return np.einsum("bk,bkta->bta", w, chunks).astype(np.float32)


class RowNoise:
    """Standard-normal noise where every batch row draws from its own seeded generator, so a
    request gives the same result whether it runs alone or inside a batch.

    With `draws` (how many samples a plan will ask for, `SamplingPlan.noise_draws`), every
    row's draws are made in one call up front, so that an ancestral (DDPM) step costs what a
    deterministic one does. torch's CPU normal generator fills blocks of 16 values, so one draw
    of k samples equals k successive draws exactly when a sample has a multiple of 16 values
    (every T_p = 16 chunk); other shapes draw one sample at a time, as before."""

    def __init__(self, seeds: Sequence[int], shape: Sequence[int], dtype=torch.float32,
                 device: torch.device | str = "cpu", draws: int = 0):
        self.generators = [torch.Generator(device="cpu").manual_seed(int(s)) for s in seeds]
        self.shape = tuple(shape)
        self.dtype = dtype
        self.device = device
        self._ahead: torch.Tensor | None = None     # (draws, B, *shape)
        self._next = 0
        if draws > 1 and math.prod(self.shape) % 16 == 0:
            rows = [torch.randn((draws, *self.shape), generator=g, dtype=self.dtype)
                    for g in self.generators]
            self._ahead = torch.stack(rows, dim=1).to(self.device)

    def __call__(self) -> torch.Tensor:
        if self._ahead is not None and self._next < len(self._ahead):
            self._next += 1
            return self._ahead[self._next - 1]
        rows = [torch.randn(self.shape, generator=g, dtype=self.dtype) for g in self.generators]
        return torch.stack(rows).to(self.device)


@dataclass(frozen=True)
class Committed:
    """What a batch's rows hold, in the network's units: `values` (B, T_p, A) with `mask`
    (B, T_p, 1) weights in [0, 1]: 1 where an action is committed (replaced), between 0 and 1
    where the chunk is drawn towards a target (RTC's soft mask), 0 where it is free."""
    values: torch.Tensor
    mask: torch.Tensor

    def hold(self, x: torch.Tensor, noise: torch.Tensor | None = None,
             sigma: torch.Tensor | float = 0.0) -> torch.Tensor:
        """`x` with the held entries replaced by their values (plus `sigma` x `noise`), the
        softly held ones moved that far towards them; the free ones untouched."""
        held = self.values.to(x.dtype) if noise is None else \
            self.values.to(x.dtype) + sigma * noise
        w = self.mask.to(x.dtype)
        return torch.where(w >= 1, held, torch.where(w > 0, x + w * (held - x), x))


class Inpainted:
    """A denoiser whose estimate of the clean chunk is the committed actions where they are
    committed (inpainting by replacement: every solver's step then keeps those entries at
    value + sigma x their start noise, and returns exactly the values at sigma 0, while the
    network sees them and denoises the rest to agree), and moved towards a soft target by its
    weight where there is one (`commitment`); a CTM student's jump likewise."""

    def __init__(self, denoiser: Denoiser, committed: Committed):
        self.denoiser, self.committed = denoiser, committed
        if hasattr(denoiser, "jump"):
            self.jump = self._jump

    def __call__(self, x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        return self.committed.hold(self.denoiser(x, sigma))

    def _jump(self, x: torch.Tensor, t: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        values = self.committed.values.to(x.dtype)
        kept = values + (s / t).to(x.dtype) * (x - values)     # the same noise, scaled to s
        return Committed(kept, self.committed.mask).hold(self.denoiser.jump(x, t, s))


def run_plan(plan: SamplingPlan, model: NoiseModel, denoiser: Denoiser, noise: RowNoise,
             retrieved: torch.Tensor | None = None, found: torch.Tensor | None = None,
             callback: Callback | None = None,
             committed: Committed | None = None) -> SolverResult:
    """Run `plan` for a batch. `retrieved` (B, T_p, A) is required when the plan starts from
    retrieval; rows where the boolean `found` (B,) is False had no neighbour and start from
    the prior on the same sigmas. Rows of `noise` give the per-row randomness. `committed`:
    entries held fixed (`Inpainted`); rows without any run exactly as without it."""
    if plan.needs_retrieval and retrieved is None:
        raise SamplingError(f"sampler {plan.sampler!r} needs a retrieved chunk per row")
    if plan.start == "retrieved-only":
        x = retrieved.clone()
        return SolverResult(x if committed is None else committed.hold(x), 0)
    sigmas = plan.sigmas
    eps = noise()
    if plan.start == "prior":
        x = model.prior(eps, sigmas[0])
    else:
        x = retrieved.to(eps.dtype) + plan.start_sigma * eps
        if found is not None and not bool(found.all()):
            missing = ~found.to(x.device)
            x[missing] = model.prior(eps[missing], sigmas[0])
    if committed is not None:
        x = committed.hold(x, eps, sigmas[0].to(eps.dtype))
        denoiser = Inpainted(denoiser, committed)
    solve = SOLVERS[BASE_SAMPLERS[plan.base].solver]
    return solve(denoiser, x, sigmas.to(eps.dtype).to(eps.device), noise, callback)
