"""A loaded Diffusion Policy: normalisers, network, noise model and knowledge base behind one
call that turns raw observation windows into executable actions.

`Policy.plan(...)` validates a sampling request once; `Policy.act(obs, plan, seeds)` runs a
batch (every row its own seed, and for RAGDP its own retrieved chunk) and returns
un-normalised actions ready to execute, the full chunks, the NFE, the retrieval result and
where the time went. An image policy (a LeRobot one, ragdp.vision) also takes the camera
windows, `act(..., images={key: (B, T_o, C, H, W)})`, and conditions on their encoded features;
its knowledge base is keyed by the state observations alone.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ragdp_wire.contract import SamplingRequest

from .config import Horizons, ImageSpec, ObservationSpec, PolicySpec
from .errors import ConfigError
from .kb import KnowledgeBase
from .kb.store import embed_windows
from .noise import NoiseModel
from .normalize import Normalizer
from .quat import QuaternionCanonicalizer
from .runtime.base import Backend
from .runtime.eager import EagerBackend
from .sampling import (
    PARTIAL_SAMPLERS,
    RowNoise,
    SamplingError,
    SamplingPlan,
    check_request,
    make_plan,
    run_plan,
    samplers_for,
    sampling_request,
)
from .unet import ConditionalUnet1D
from .vision import FrameFeatures, ImagePrevious
from .warm import Previous, guess, jump_limit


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
    starts: list[str]              # per row: "prior", "retrieved", "retrieved-only" or "warm"
    errors: dict[int, str]         # rows that have no answer, with the reason
    previous: list[Previous] | None = None   # per row, what a warm start of its next call uses


class Policy:
    def __init__(self, spec: PolicySpec, observation: ObservationSpec, horizons: Horizons,
                 action_dim: int, obs_norm: Normalizer, action_norm: Normalizer,
                 net: ConditionalUnet1D, kb: KnowledgeBase | None, task: str,
                 device: torch.device | str = "cpu",
                 quat: QuaternionCanonicalizer | None = None, fingerprint: str = "",
                 images: Mapping[str, ImageSpec] | None = None,
                 encoder: torch.nn.Module | None = None):
        self.spec, self.observation, self.horizons = spec, observation, horizons
        # ragdp.bundle.policy_fingerprint, "" when not loaded from a bundle
        self.fingerprint = fingerprint
        self.action_dim, self.task = action_dim, task
        self.obs_norm, self.action_norm, self.quat = obs_norm, action_norm, quat
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        self.noise_model: NoiseModel = spec.noise_model()
        self.kb = kb
        # image policies: camera key -> frame shape and normaliser, and the encoder
        # (ragdp.vision.ImageConditioning) that turns them and the state into the condition
        self.images = dict(images or {})
        if bool(self.images) != (encoder is not None) or (spec.encoder is None) != (
                encoder is None):
            raise ConfigError(f"policy {spec.name!r}: images {list(self.images)}, an encoder "
                              "spec and an encoder module go together")
        self.encoder = None if encoder is None else encoder.to(self.device).eval()
        self._before = sum(observation.dims[k] for k in spec.encoder.before) \
            if spec.encoder is not None else 0
        self._image_affine = {k: tuple(torch.as_tensor(v, device=self.device).view(-1, 1, 1)
                                       for v in (n.offset, n.scale))
                              for k, s in self.images.items()
                              for n in [Normalizer.from_dict(s.normalizer)]}
        # what runs the network: eager torch until use_backend picks another (ragdp.runtime)
        self.backend: Backend = EagerBackend(self.net)
        self._plans: dict[tuple, SamplingPlan] = {}
        # statistics of the knowledge base, each kept with the knowledge base it came from (a
        # swap_knowledge_base while a batch runs must not mix the old and the new)
        self._jump: tuple[KnowledgeBase, float] | None = None

    def use_backend(self, kind: str = "auto", cache_dir: str | Path | None = None,
                    **options) -> dict:
        """Run the network on `kind` (ragdp.runtime: eager, torch, compile, onnxruntime,
        openvino, openvino_matmul, auto), built once now (exports cached in `cache_dir`) and
        checked against eager; a backend that cannot be built falls back to eager with one
        log line. Returns the backend's description."""
        from .runtime import make_backend
        self.backend = make_backend(self.net, kind, horizon=self.horizons.horizon,
                                    cache_dir=cache_dir, fingerprint=self.fingerprint or None,
                                    **options)
        described = self.backend.describe()
        if self.encoder is not None:        # the camera encoders' engines (ragdp.vision)
            # the encoder has no matmul form: its convolutions are 2-D, so OpenVINO's own
            engine = {"openvino_matmul": "openvino"}.get(kind, kind)
            engine = engine if engine in ("auto", "openvino", "onnxruntime") \
                and self.device.type == "cpu" else "torch"
            T = self.horizons.n_obs_steps
            frames = sorted({1, T, *(b * T for b in options.get("buckets", (1, 4, 16)))})
            described = {**described, "encoder": self.encoder.use_engines(
                engine, cache_dir=cache_dir, fingerprint=self.fingerprint or None,
                threads=options.get("threads"), buckets=tuple(frames))}
        return described

    def swap_knowledge_base(self, kb: KnowledgeBase, fingerprint: str) -> None:
        """Serve from `kb` from the next call on (a call running now finishes on the old one:
        `act` reads `self.kb` once). `fingerprint`: the policy's, with the new knowledge base."""
        if self.kb is None or kb.keys.shape[1] != self.kb.keys.shape[1] \
                or kb.chunk_shape != self.kb.chunk_shape:
            raise ValueError(f"policy {self.name!r}: the new knowledge base does not fit the "
                             "old one's key and chunk shapes")
        self.kb, self.fingerprint = kb, fingerprint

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
            "image_shapes": {k: list(s.shape) for k, s in self.images.items()},
            "obs_dim": self.observation.dim, "action_dim": self.action_dim,
            "n_obs_steps": self.horizons.n_obs_steps, "horizon": self.horizons.horizon,
            "n_action_steps": self.horizons.n_action_steps,
            "samplers": self.samplers, "max_steps": self.noise_model.max_steps,
            "defaults": plan_summary(self.plan()),
            "sampler_defaults": {s: plan_summary(self.plan(sampler=s)) for s in self.samplers},
            "knowledge_base_entries": len(self.kb) if self.kb is not None else 0,
            "fingerprint": self.fingerprint,
        }

    # -- requests -----------------------------------------------------------------------------
    def plan(self, request: SamplingRequest | None = None, **settings) -> SamplingPlan:
        """The plan of a sampling request (`request` and/or its fields as keywords; unset
        fields: this policy's defaults), validated once and cached per request."""
        # checked as asked, before the defaults fill it (an empty name is no default)
        request = check_request(self.noise_model, sampling_request(request, **settings))
        d = self.spec.defaults
        sampler = request.sampler or d.sampler
        partial = sampler in PARTIAL_SAMPLERS
        leap_ratio, start_sigma, retrieval_k = (request.leap_ratio, request.start_sigma,
                                                request.retrieval_k)
        if sampler.startswith("ragdp"):
            if self.kb is None:
                raise SamplingError(f"policy {self.name!r} has no knowledge base; "
                                    f"{sampler!r} needs one")
            if leap_ratio is None and not partial:
                leap_ratio = d.leap_ratio
        if sampler == d.sampler:
            start_sigma = d.start_sigma if start_sigma is None else start_sigma
            retrieval_k = d.retrieval_k if retrieval_k is None else retrieval_k
        num_steps = request.num_steps
        if num_steps is None and not (partial and sampler != d.sampler):
            # the default's T serves the leap samplers too when the default is one of them
            # (a leap ratio is a share of T); otherwise the model's own step count
            leaps = ("ragdp-vp", "ragdp-ve")
            num_steps = d.num_steps if sampler == d.sampler or (
                sampler in leaps and d.sampler in leaps) else self.noise_model.cfg.default_steps
        # the defaults this policy fills; every other setting passes through as asked
        filled = dataclasses.replace(request, sampler=sampler, num_steps=num_steps,
                                     leap_ratio=leap_ratio, start_sigma=start_sigma,
                                     retrieval_k=retrieval_k)
        key = filled.key()
        plan = self._plans.get(key)
        if plan is None:                        # plans are immutable: one per request kind
            plan = make_plan(self.noise_model, filled)
            if len(self._plans) < 512:
                self._plans[key] = plan
        return plan

    @property
    def jump_limit(self) -> float:
        """How far (embedded) an observation window may move between two calls and still be
        the same episode, for warm starts (ragdp.warm)."""
        return self._jump_limit(self.kb)

    def _jump_limit(self, kb: KnowledgeBase | None) -> float:
        if kb is None:
            return 0.0
        if self._jump is None or self._jump[0] is not kb:
            self._jump = (kb, jump_limit(kb.keys, kb.origins, self.horizons.n_action_steps))
        return self._jump[1]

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

    def check_images(self, images: Mapping[str, np.ndarray] | None,
                     batch: int) -> torch.Tensor | None:
        """Validate a batch of camera windows {key: (B, T_o, C, H, W)}, uint8 (scaled by
        1 / 255) or float in [0, 1]; returns them normalised, (B, T_o, cameras, C, H, W), or None
        for a policy without images."""
        if not self.images:
            if images:
                raise ObservationError(f"images: policy {self.name!r} observes no images, got "
                                       f"{sorted(images)}")
            return None
        T = self.horizons.n_obs_steps
        if images is None:
            raise ObservationError(f"images: required: policy {self.name!r} observes the "
                                   f"cameras {list(self.images)}, {T} frames each")
        unknown = sorted(set(images) - set(self.images))
        missing = [k for k in self.images if k not in images]
        if unknown or missing:
            raise ObservationError(f"images: unknown {unknown}, missing {missing}; policy "
                                   f"{self.name!r} observes the cameras {list(self.images)}")
        frames = []
        for key, spec in self.images.items():
            a = np.asarray(images[key])
            want = (batch, T, *spec.shape)
            if a.shape != want:
                raise ObservationError(f"images[{key!r}] must be {T} frames of C x H x W = "
                                       f"{' x '.join(map(str, spec.shape))} (batch shape "
                                       f"{want}), got shape {a.shape}")
            if a.dtype == np.uint8:         # (copies: a decoded gRPC frame is read-only)
                x = torch.from_numpy(a.astype(np.float32)).to(self.device) / 255
            elif a.dtype.kind == "f":
                if not (np.isfinite(a).all() and a.min() >= 0 and a.max() <= 1):
                    raise ObservationError(f"images[{key!r}]: float frames must be in [0, 1]")
                x = torch.from_numpy(np.array(a, dtype=np.float32)).to(self.device)
            else:
                raise ObservationError(f"images[{key!r}]: dtype {a.dtype} is neither uint8 nor "
                                       "float in [0, 1]")
            offset, scale = self._image_affine[key]
            frames.append((x - offset) * scale)
        return torch.stack(frames, dim=2)

    @torch.inference_mode()
    def condition(self, obs: np.ndarray,
                  images: Mapping[str, np.ndarray] | None = None) -> torch.Tensor:
        """The U-Net's global condition (B, cond_dim) of raw observation windows (and camera
        windows), as `act` computes it."""
        obs = self.check_obs(obs)
        pixels = self.check_images(images, len(obs))
        return self._condition(self.quat.apply(obs) if self.quat is not None else obs, pixels)

    def _condition(self, obs: np.ndarray, pixels: torch.Tensor | None,
                   frames: FrameFeatures | None = None) -> torch.Tensor:
        B = len(obs)
        with np.errstate(over="ignore", invalid="ignore"):
            normed = np.clip(self.obs_norm.normalize(obs), -OBS_CLIP, OBS_CLIP)
        if self.encoder is None:
            return torch.as_tensor(normed.reshape(B, -1), device=self.device)
        # LeRobot's order per step: the `before` keys (its state), the cameras, the rest
        normed = torch.as_tensor(normed, device=self.device)
        k = self._before
        rest = normed[..., k:] if k < normed.shape[-1] else None
        return self.encoder(normed[..., :k], pixels, rest, frames)

    # -- inference ----------------------------------------------------------------------------
    @torch.inference_mode()
    def act(self, obs: np.ndarray, plan: SamplingPlan, seeds: list[int],
            previous: list[Previous | None] | None = None,
            images: Mapping[str, np.ndarray] | None = None) -> ActResult:
        """Actions for a batch of raw observation windows (B, T_o, obs_dim), every row with its
        own seed. `previous` (warm plans): per row the session's previous call, or None.
        `images` (image policies only): {camera key: (B, T_o, C, H, W)}, uint8 or float in
        [0, 1]."""
        obs = self.check_obs(obs)
        pixels = self.check_images(images, len(obs))
        if self.quat is not None:
            obs = self.quat.apply(obs)
        B = len(obs)
        if len(seeds) != B:
            raise ValueError(f"{len(seeds)} seeds for {B} observations")
        t0 = time.perf_counter()
        retrieved, retrieval, found, keys = None, None, None, None
        starts, errors = [plan.start] * B, {}
        kb = self.kb                    # one knowledge base for the whole call
        if plan.needs_retrieval:
            r = kb.retrieve(obs, k=plan.retrieval_k)
            keys = r.keys
            found = r.found[:, 0]
            start = blend(r.chunks, r.distances, r.found) if plan.retrieval_k > 1 \
                else r.chunks[:, 0]
            retrieval = [{"distance": float(r.distances[i, 0]),
                          "demo": kb.demo_names[r.demo[i, 0]], "step": int(r.step[i, 0])}
                         if found[i] else None for i in range(B)]
            for i in np.flatnonzero(~found):
                # an approximate index that finds no neighbour: a plain start from noise on the
                # same schedule, or no answer when the plan would return the chunk itself
                if plan.start == "retrieved-only":
                    errors[int(i)] = ("the knowledge base found no neighbour for this "
                                      "observation, and this leap ratio returns the retrieved "
                                      "chunk itself; use a smaller leap_ratio")
                starts[i] = "prior"
            if plan.warm and previous is not None:
                T_a = self.horizons.n_action_steps
                for i, prev in enumerate(previous):
                    if prev is not None and self._continues(prev, keys[i], kb):
                        start[i] = guess(prev.chunk, start[i], T_a)
                        found[i], starts[i] = True, "warm"
            retrieved = torch.as_tensor(start, device=self.device)
        t1 = time.perf_counter()
        # image policies: each frame encoded once (those of the session's previous call reused)
        frames = FrameFeatures.of(images, list(self.images), previous) \
            if pixels is not None else None
        cond = self._condition(obs, pixels, frames)
        found_t = None if found is None else torch.as_tensor(found)
        x, nfe = self._denoise(plan, cond, seeds, retrieved, found_t)
        chunks = self.action_norm.unnormalize(x)
        t2 = time.perf_counter()
        if keys is None:
            keys = embed_windows(kb.embed, obs) if kb is not None else None
        if frames is not None:          # (without a knowledge base: the frames alone)
            nexts = [ImagePrevious(x[i], keys[i] if keys is not None else np.zeros(0, np.float32),
                                   frames.row(i)) for i in range(B)]
        else:
            nexts = None if keys is None else [Previous(x[i], keys[i]) for i in range(B)]
        return ActResult(actions=chunks[:, self.horizons.window.action_slice], chunks=chunks,
                         nfe=nfe, retrieve_ms=(t1 - t0) * 1e3, denoise_ms=(t2 - t1) * 1e3,
                         retrieval=retrieval, starts=starts, errors=errors, previous=nexts)

    def _denoise(self, plan: SamplingPlan, cond: torch.Tensor, seeds: list[int],
                 retrieved: torch.Tensor | None, found: torch.Tensor | None
                 ) -> tuple[np.ndarray, int]:
        shape = (self.horizons.horizon, self.action_dim)
        noise = RowNoise(seeds, shape, device=self.device, draws=plan.noise_draws)
        net = self.backend.bind(cond)
        out = run_plan(plan, self.noise_model, self.noise_model.denoiser(net, cond), noise,
                       retrieved, found)
        return out.x.float().cpu().numpy(), out.nfe

    def _continues(self, previous: Previous, key: np.ndarray, kb: KnowledgeBase | None) -> bool:
        return bool(np.linalg.norm(key - previous.key) <= self._jump_limit(kb))


def blend(chunks: np.ndarray, distances: np.ndarray, found: np.ndarray) -> np.ndarray:
    """The k retrieved chunks of each row (B, k, T, A) as one start chunk: their mean weighted
    by exp(-(d - d_min)), so that a much closer neighbour dominates and equally close ones
    average; neighbours the index did not find get no weight."""
    d = np.where(found, distances, np.inf)
    w = np.exp(-(d - d.min(axis=1, keepdims=True)))
    w = np.where(found, w, 0.0)
    w = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-12)
    return np.einsum("bk,bkta->bta", w, chunks).astype(np.float32)


def plan_summary(plan: SamplingPlan) -> dict:
    """A resolved request as the listing shows it (contract SamplerDefaults)."""
    return {**plan.request.as_dict(), "nfe": plan.expected_nfe}
