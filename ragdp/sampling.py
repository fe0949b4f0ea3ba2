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

import torch

from ragdp_wire.contract import SAMPLING_FIELDS, SamplingRequest

from .errors import ConfigError
from .noise import NoiseModel
from .solvers import SOLVERS, Callback, Denoiser, SolverResult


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
MAX_RETRIEVAL_K = 64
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


@dataclass(frozen=True)
class SamplingPlan:
    sampler: str                 # as requested, e.g. "ragdp-ve"
    base: str                    # the plain sampler whose solver runs, e.g. "dpmpp"
    num_steps: int               # T of the schedule
    leap_ratio: float
    sigmas: torch.Tensor         # the sigmas actually run (decreasing, last is 0)
    start: Literal["prior", "retrieved", "retrieved-only"]
    start_sigma: float           # sigma of the start sample's noise
    retrieval_k: int = 1         # neighbours averaged into the start chunk
    warm: bool = False           # start from the session's previous chunk where there is one

    @property
    def needs_retrieval(self) -> bool:
        return self.start != "prior"

    @property
    def request(self) -> SamplingRequest:
        """The request this plan runs, every setting resolved (start_sigma for the partial
        samplers, retrieval_k for the retrieving ones, else unset): equal requests, equal
        plans."""
        return SamplingRequest(
            sampler=self.sampler, num_steps=self.num_steps, leap_ratio=self.leap_ratio,
            base=self.base,
            start_sigma=self.start_sigma if self.sampler in PARTIAL_SAMPLERS else None,
            retrieval_k=self.retrieval_k if self.needs_retrieval else None)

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


def check_request(model: NoiseModel, request: SamplingRequest) -> SamplingRequest:
    """The contract's bounds of `request` (SamplingRequest.check), num_steps against this
    model's range; a SamplingError that says what is wrong."""
    if request.num_steps is not None and not 1 <= request.num_steps <= model.max_steps:
        raise SamplingError(f"num_steps must be in [1, {model.max_steps}] for this model, got "
                            f"{request.num_steps}")     # the model's range, more than >= 1
    try:
        request.check()
    except ValueError as e:
        raise SamplingError(str(e)) from None
    return request


def make_plan(model: NoiseModel, request: SamplingRequest | None = None, *,
              ve_noise_scale: float | None = None, **settings) -> SamplingPlan:
    """Validate a request (`request` and/or its fields as keywords) against `model` and
    resolve it: first the contract's bounds (SamplingRequest.check), then what this model
    allows. Defaults come from the model config: its native step count, and its default base
    sampler for RAGDP. `ve_noise_scale` (an ablation's, not a request's) overrides RAGDP-VE's
    start noise scale (default sigma_max, as in Algorithm 2). `start_sigma` and `retrieval_k`
    belong to ragdp-sde / ragdp-warm (k also to every retrieving sampler)."""
    request = check_request(model, sampling_request(request, **settings))
    sampler, num_steps, leap_ratio, base, start_sigma, retrieval_k = request.key()
    kind = model.kind
    if sampler is None:
        raise SamplingError(f"sampler: required; valid: {', '.join(samplers_for(kind))}")
    if sampler not in SAMPLER_NAMES:
        raise SamplingError(f"unknown sampler {sampler!r}; known: {', '.join(SAMPLER_NAMES)}")
    allowed = samplers_for(kind)
    if sampler not in allowed:
        raise SamplingError(f"sampler {sampler!r} is not valid for a {kind.upper()} model; "
                            f"valid: {', '.join(allowed)}")
    T = model.cfg.default_steps if num_steps is None else int(num_steps)
    if not 1 <= T <= model.max_steps:
        raise SamplingError(f"num_steps must be in [1, {model.max_steps}] for this model, got {T}")

    if sampler in BASE_SAMPLERS:
        if leap_ratio not in (None, 0, 0.0):
            raise SamplingError(f"leap_ratio applies to ragdp samplers only, not {sampler!r}")
        if base is not None and base != sampler:
            raise SamplingError("'base' applies to ragdp samplers only")
        if start_sigma is not None or retrieval_k not in (None, 1):
            raise SamplingError(f"start_sigma and retrieval_k do not apply to {sampler!r}")
        sigmas = model.schedule(T)
        return SamplingPlan(sampler, sampler, T, 0.0, sigmas, "prior", float(sigmas[0]))

    k = 1 if retrieval_k is None else int(retrieval_k)
    if not 1 <= k <= MAX_RETRIEVAL_K:
        raise SamplingError(f"retrieval_k must be in [1, {MAX_RETRIEVAL_K}], got {retrieval_k}")
    if sampler in PARTIAL_SAMPLERS:
        return _partial_plan(model, sampler, num_steps, leap_ratio, base, start_sigma, k)
    if start_sigma is not None:
        raise SamplingError(f"start_sigma applies to {' and '.join(PARTIAL_SAMPLERS)} only")

    r = 0.0 if leap_ratio is None else float(leap_ratio)     # in [0, 1): request.check()
    base = base or model.cfg.default_sampler
    if base not in BASE_SAMPLERS:
        raise SamplingError(f"unknown base sampler {base!r}; known: {', '.join(BASE_SAMPLERS)}")
    if kind not in BASE_SAMPLERS[base].models:
        raise SamplingError(f"base sampler {base!r} is not valid for a {kind.upper()} model")
    full = model.schedule(T)
    n = leap_steps(r, T)

    if sampler == "ragdp-vp":
        start_index = T - n
        sigmas = full[start_index:]
        if n == 0:
            start = "retrieved-only"
        else:
            start = "prior" if start_index == 0 else "retrieved"
        return SamplingPlan(sampler, base, T, r, sigmas, start, float(sigmas[0]), k)

    # ragdp-ve: n coarse steps spread over the full schedule, always from sigma_max
    if n == 0:
        return SamplingPlan(sampler, base, T, r, full[-1:], "retrieved-only", 0.0, k)
    idx = torch.round(torch.linspace(0, T, n + 1, dtype=torch.float64)).long()
    sigmas = full[idx]
    scale = float(sigmas[0]) if ve_noise_scale is None else float(ve_noise_scale)
    return SamplingPlan(sampler, base, T, r, sigmas, "retrieved", scale, k)


def _partial_plan(model: NoiseModel, sampler: str, num_steps: int | None,
                  leap_ratio: float | None, base: str | None, start_sigma: float | None,
                  k: int) -> SamplingPlan:
    """ragdp-sde / ragdp-warm: `num_steps` steps of a Karras ramp from start_sigma down, on
    any noise model (a DDPM model through its sigma view, `VPNoiseModel.schedule_from`)."""
    if leap_ratio not in (None, 0, 0.0):
        raise SamplingError(f"{sampler!r} starts at start_sigma, not at a leap ratio")
    steps, sigma = PARTIAL_DEFAULTS.get(model.kind, PARTIAL_DEFAULTS["ve"])
    lo, hi = model.sigma_min, model.sigma_max
    n = steps if num_steps is None else int(num_steps)
    # a default start beyond a model's range (a short linear-beta DDPM) starts at its top
    s = min(sigma, hi) if start_sigma is None else float(start_sigma)
    if not (lo < s <= hi) or math.isnan(s):
        raise SamplingError(f"start_sigma must be in ({lo:.4g}, {hi:.4g}] for this "
                            f"{model.kind.upper()} model, got {start_sigma}")
    base = base or PARTIAL_BASE
    valid = [b for b, i in BASE_SAMPLERS.items() if model.kind in i.models and b != "ctm"]
    if base not in valid:
        raise SamplingError(f"base sampler {base!r} is not valid for {sampler!r} on a "
                            f"{model.kind.upper()} model; valid: {', '.join(valid)}")
    sigmas = model.schedule_from(n, s)
    return SamplingPlan(sampler, base, n, 0.0, sigmas, "retrieved", s, k,
                        warm=sampler == "ragdp-warm")


def check_default(model: NoiseModel, request: SamplingRequest) -> SamplingPlan:
    """The plan of a policy's stored default request (PolicySpec.defaults), whose leap ratio
    is kept for the leap samplers (ragdp-vp, ragdp-ve) whatever the default sampler is:
    SamplingError when the model cannot run it."""
    leaps = request.sampler in ("ragdp-vp", "ragdp-ve")
    return make_plan(model, request, leap_ratio=request.leap_ratio if leaps else None)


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


def run_plan(plan: SamplingPlan, model: NoiseModel, denoiser: Denoiser, noise: RowNoise,
             retrieved: torch.Tensor | None = None, found: torch.Tensor | None = None,
             callback: Callback | None = None) -> SolverResult:
    """Run `plan` for a batch. `retrieved` (B, T_p, A) is required when the plan starts from
    retrieval; rows where the boolean `found` (B,) is False had no neighbour and start from
    the prior on the same sigmas. Rows of `noise` give the per-row randomness."""
    if plan.needs_retrieval and retrieved is None:
        raise SamplingError(f"sampler {plan.sampler!r} needs a retrieved chunk per row")
    if plan.start == "retrieved-only":
        return SolverResult(retrieved.clone(), 0)
    sigmas = plan.sigmas
    eps = noise()
    if plan.start == "prior":
        x = model.prior(eps, sigmas[0])
    else:
        x = retrieved.to(eps.dtype) + plan.start_sigma * eps
        if found is not None and not bool(found.all()):
            missing = ~found.to(x.device)
            x[missing] = model.prior(eps[missing], sigmas[0])
    solve = SOLVERS[BASE_SAMPLERS[plan.base].solver]
    return solve(denoiser, x, sigmas.to(eps.dtype).to(eps.device), noise, callback)
