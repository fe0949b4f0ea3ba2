"""A loaded Diffusion Policy: normalisers, network, noise model and knowledge base behind one
call that turns raw observation windows into executable actions.

`Policy.plan(...)` validates a sampling request once; `Policy.act(obs, plan, seeds)` runs a
batch (every row its own seed, and for RAGDP its own retrieved chunk) and returns
un-normalised actions ready to execute, the full chunks, the NFE, the retrieval result and
where the time went.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .config import Horizons, ObservationSpec, PolicySpec
from .errors import ConfigError
from .kb import KnowledgeBase
from .noise import NoiseModel
from .normalize import Normalizer
from .quat import QuaternionCanonicalizer
from .runtime.base import Backend
from .runtime.eager import EagerBackend
from .sampling import RowNoise, SamplingError, SamplingPlan, make_plan, run_plan, samplers_for
from .unet import ConditionalUnet1D


class ObservationError(ConfigError):
    """An observation that does not fit the policy; the message says what and where."""


OBS_CLIP = 1e3
"""Normalised observations are clipped to [-OBS_CLIP, OBS_CLIP] before the network: training
data lies in [-1, 1] (min-max) or a few standard deviations, and a finite but huge input must
not overflow the network into NaN actions."""


@dataclass
class ActResult:
    actions: np.ndarray            # (B, T_a, A) un-normalised, ready to execute
    chunks: np.ndarray             # (B, T_p, A) un-normalised full predicted chunks
    nfe: int
    retrieve_ms: float
    denoise_ms: float
    retrieval: list[dict | None] | None   # per row {distance, demo, step}; None: not retrieving
    starts: list[str]              # per row: "prior", "retrieved" or "retrieved-only"
    errors: dict[int, str]         # rows that have no answer, with the reason


class Policy:
    def __init__(self, spec: PolicySpec, observation: ObservationSpec, horizons: Horizons,
                 action_dim: int, obs_norm: Normalizer, action_norm: Normalizer,
                 net: ConditionalUnet1D, kb: KnowledgeBase | None, task: str,
                 device: torch.device | str = "cpu",
                 quat: QuaternionCanonicalizer | None = None, fingerprint: str = ""):
        self.spec, self.observation, self.horizons = spec, observation, horizons
        # ragdp.bundle.policy_fingerprint, "" when not loaded from a bundle
        self.fingerprint = fingerprint
        self.action_dim, self.task = action_dim, task
        self.obs_norm, self.action_norm, self.quat = obs_norm, action_norm, quat
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        self.noise_model: NoiseModel = spec.noise_model()
        self.kb = kb
        # what runs the network: eager torch until use_backend picks another (ragdp.runtime)
        self.backend: Backend = EagerBackend(self.net)

    def use_backend(self, kind: str = "auto", cache_dir: str | Path | None = None,
                    **options) -> dict:
        """Run the network on `kind` (ragdp.runtime: eager, torch, compile, onnxruntime,
        openvino, auto), built once now (exports cached in `cache_dir`) and checked against
        eager; a backend that cannot be built falls back to eager with one log line. Returns
        the backend's description."""
        from .runtime import make_backend
        self.backend = make_backend(self.net, kind, horizon=self.horizons.horizon,
                                    cache_dir=cache_dir, fingerprint=self.fingerprint or None,
                                    **options)
        return self.backend.describe()

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def samplers(self) -> list[str]:
        names = samplers_for(self.noise_model.kind)
        return names if self.kb is not None else [n for n in names if not n.startswith("ragdp")]

    def describe(self) -> dict:
        """What the policy is and what it offers (the listing's per-policy fields)."""
        return {
            "policy": self.name, "task": self.task, "model": self.noise_model.kind,
            "observation_keys": list(self.observation.keys),
            "observation_dims": dict(self.observation.dims),
            "obs_dim": self.observation.dim, "action_dim": self.action_dim,
            "n_obs_steps": self.horizons.n_obs_steps, "horizon": self.horizons.horizon,
            "n_action_steps": self.horizons.n_action_steps,
            "samplers": self.samplers, "max_steps": self.noise_model.max_steps,
            "defaults": plan_summary(self.plan()),
            "sampler_defaults": {s: plan_summary(self.plan(s)) for s in self.samplers},
            "knowledge_base_entries": len(self.kb) if self.kb is not None else 0,
            "fingerprint": self.fingerprint,
        }

    # -- requests -----------------------------------------------------------------------------
    def plan(self, sampler: str | None = None, num_steps: int | None = None,
             leap_ratio: float | None = None, base: str | None = None) -> SamplingPlan:
        d = self.spec.defaults
        sampler = sampler or d.sampler
        if sampler.startswith("ragdp"):
            if self.kb is None:
                raise SamplingError(f"policy {self.name!r} has no knowledge base; "
                                    f"{sampler!r} needs one")
            if leap_ratio is None:
                leap_ratio = d.leap_ratio
        if num_steps is None:
            num_steps = d.num_steps if sampler in (d.sampler, "ragdp-vp", "ragdp-ve") \
                else self.noise_model.cfg.default_steps
        return make_plan(self.noise_model, sampler, num_steps, leap_ratio, base)

    def check_obs(self, obs: np.ndarray) -> np.ndarray:
        """Validate a batch of raw observation windows (B, T_o, obs_dim)."""
        obs = np.asarray(obs, dtype=np.float32)
        want = (self.horizons.n_obs_steps, self.observation.dim)
        if obs.ndim != 3 or obs.shape[1:] != want:
            raise ObservationError(f"observation must be {want[0]} steps x {want[1]} values "
                                   f"(keys {self.observation.keys}), got shape {obs.shape[1:]}")
        bad = np.argwhere(~np.isfinite(obs))
        if len(bad):
            b, t, i = bad[0]
            key, sl = next((k, s) for k, s in self.observation.slices().items()
                           if s.start <= i < s.stop)
            raise ObservationError(f"observation step {t}, key {key!r} element {i - sl.start} "
                                   f"is {obs[b, t, i]}: NaN and infinity are not allowed")
        return obs

    # -- inference ----------------------------------------------------------------------------
    @torch.inference_mode()
    def act(self, obs: np.ndarray, plan: SamplingPlan, seeds: list[int]) -> ActResult:
        obs = self.check_obs(obs)
        if self.quat is not None:
            obs = self.quat.apply(obs)
        B = len(obs)
        if len(seeds) != B:
            raise ValueError(f"{len(seeds)} seeds for {B} observations")
        t0 = time.perf_counter()
        retrieved, retrieval, found = None, None, None
        starts, errors = [plan.start] * B, {}
        if plan.needs_retrieval:
            r = self.kb.retrieve(obs, k=1)
            found = r.found[:, 0]
            retrieved = torch.as_tensor(r.chunks[:, 0], device=self.device)
            retrieval = [{"distance": float(r.distances[i, 0]),
                          "demo": self.kb.demo_names[r.demo[i, 0]], "step": int(r.step[i, 0])}
                         if found[i] else None for i in range(B)]
            for i in np.flatnonzero(~found):
                # an approximate index that finds no neighbour: a plain start from noise on the
                # same schedule, or no answer when the plan would return the chunk itself
                if plan.start == "retrieved-only":
                    errors[int(i)] = ("the knowledge base found no neighbour for this "
                                      "observation, and this leap ratio returns the retrieved "
                                      "chunk itself; use a smaller leap_ratio")
                starts[i] = "prior"
        t1 = time.perf_counter()
        with np.errstate(over="ignore", invalid="ignore"):
            cond = np.clip(self.obs_norm.normalize(obs), -OBS_CLIP, OBS_CLIP)
        cond = torch.as_tensor(cond.reshape(B, -1), device=self.device)
        shape = (self.horizons.horizon, self.action_dim)
        noise = RowNoise(seeds, shape, device=self.device, draws=plan.noise_draws)
        net = self.backend.bind(cond)
        out = run_plan(plan, self.noise_model, self.noise_model.denoiser(net, cond), noise,
                       retrieved, None if found is None else torch.as_tensor(found))
        chunks = self.action_norm.unnormalize(out.x.float().cpu().numpy())
        t2 = time.perf_counter()
        return ActResult(actions=chunks[:, self.horizons.window.action_slice], chunks=chunks,
                         nfe=out.nfe, retrieve_ms=(t1 - t0) * 1e3, denoise_ms=(t2 - t1) * 1e3,
                         retrieval=retrieval, starts=starts, errors=errors)


def plan_summary(plan: SamplingPlan) -> dict:
    """A resolved request as the listing shows it (contract SamplerDefaults)."""
    return {"sampler": plan.sampler, "num_steps": plan.num_steps, "leap_ratio": plan.leap_ratio,
            "base": plan.base, "nfe": plan.expected_nfe}
