"""A loaded Diffusion Policy: normalisers, network, noise model and knowledge base behind one
call that turns raw observation windows into executable actions.

`Policy.plan(...)` resolves a sampling request once (ragdp.sampling.resolve, cached);
`Policy.act(obs, plan, seeds)` chooses each row's start (ragdp.sampling.choose_start), runs the
batch (every row its own seed, and for RAGDP its own retrieved chunk) and returns
un-normalised actions ready to execute, the full chunks, the NFE, the retrieval result and
where the time went. An image policy (a LeRobot one, ragdp.vision) also takes the camera
windows, `act(..., images={key: (B, T_o, C, H, W)})`, and conditions on their encoded features;
its knowledge base is keyed by the state observations alone.
"""

from __future__ import annotations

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
    Committed,
    RowNoise,
    SamplingPlan,
    Start,
    choose_start,
    commitment,
    resolve,
    run_plan,
    samplers_for,
    sampling_request,
)
from .unet import ConditionalUnet1D
from .vision import FrameFeatures, ImagePrevious
from .warm import Previous, jump_limit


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
    row_nfe: list[int] | None = None   # per row when rows of one batch spent different NFE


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
        # without a knowledge base only ragdp-warm, whose cold calls use the own scheduler
        return names if self.kb is not None else \
            [n for n in names if not n.startswith("ragdp") or n == "ragdp-warm"]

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
            "max_committed": self.max_committed,
            "samplers": self.samplers, "max_steps": self.noise_model.max_steps,
            "defaults": plan_summary(self.plan()),
            "sampler_defaults": {s: plan_summary(self.plan(sampler=s)) for s in self.samplers},
            "knowledge_base_entries": len(self.kb) if self.kb is not None else 0,
            "fingerprint": self.fingerprint,
        }

    # -- requests -----------------------------------------------------------------------------
    def plan(self, request: SamplingRequest | None = None, **settings) -> SamplingPlan:
        """The plan of a sampling request (`request` and/or its fields as keywords; unset
        fields: this policy's defaults), resolved once (ragdp.sampling.resolve) and cached per
        request."""
        request = sampling_request(request, **settings)
        key = request.key()
        plan = self._plans.get(key)
        if plan is None:                        # plans are immutable: one per request kind
            plan = resolve(self.noise_model, request, self.spec.defaults,
                           offered=self.samplers)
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
            images: Mapping[str, np.ndarray] | None = None,
            executed: list[int | None] | None = None,
            committed: list[np.ndarray | None] | None = None) -> ActResult:
        """Actions for a batch of raw observation windows (B, T_o, obs_dim), every row with its
        own seed. `previous` (warm plans): per row the session's previous call, or None;
        `executed`: per row the steps the robot executed since that call (unset: T_a).
        `committed`: per row the raw actions (k, A), k <= `max_committed`, the robot executes
        from the window's last step on: held fixed in the chunk (ragdp.sampling.Inpainted).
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
        kb = self.kb                    # one knowledge base for the whole call
        start = choose_start(plan, kb, obs, previous if plan.warm else None, executed,
                             self._jump_limit(kb), self.horizons.n_action_steps)
        t1 = time.perf_counter()
        # image policies: each frame encoded once (those of the session's previous call reused)
        frames = FrameFeatures.of(images, list(self.images), previous) \
            if pixels is not None else None
        cond = self._condition(obs, pixels, frames)
        held = commitment(self._committed(committed, B), start,
                          self.horizons.n_obs_steps - 1, self.horizons.horizon,
                          device=self.device)
        if "cold" in start.kinds:       # ragdp-warm without a knowledge base (choose_start)
            x, nfe, row_nfe = self._denoise_cold(plan, cond, seeds, start, held)
        else:
            x, nfe = self._denoise(plan, cond, seeds, start, held)
            row_nfe = None
        chunks = self.action_norm.unnormalize(x)
        t2 = time.perf_counter()
        keys = start.keys
        if keys is None:
            keys = embed_windows(kb.embed, obs) if kb is not None else \
                (np.zeros((B, 0), np.float32) if plan.warm else None)
        if frames is not None:          # (without a knowledge base: the frames alone)
            nexts = [ImagePrevious(x[i], keys[i] if keys is not None else np.zeros(0, np.float32),
                                   frames.row(i)) for i in range(B)]
        else:
            nexts = None if keys is None else [Previous(x[i], keys[i]) for i in range(B)]
        return ActResult(actions=chunks[:, self.horizons.window.action_slice], chunks=chunks,
                         nfe=nfe, retrieve_ms=(t1 - t0) * 1e3, denoise_ms=(t2 - t1) * 1e3,
                         retrieval=start.retrieval, starts=[
                             "prior" if k == "cold" else k for k in start.kinds],
                         errors=start.errors, previous=nexts, row_nfe=row_nfe)

    @property
    def max_committed(self) -> int:
        """The most actions a call may hold fixed: the chunk's steps from the window's last."""
        return self.horizons.horizon - self.horizons.n_obs_steps + 1

    def _committed(self, rows: list[np.ndarray | None] | None,
                   batch: int) -> list[np.ndarray | None] | None:
        """Rows' committed actions (raw (k, A)), checked and normalised."""
        if rows is None or all(r is None for r in rows):
            return None
        if len(rows) != batch:
            raise ValueError(f"{len(rows)} committed rows for {batch} observations")
        out: list[np.ndarray | None] = []
        for r in rows:
            if r is None:
                out.append(None)
                continue
            r = np.asarray(r, np.float32)
            if r.ndim != 2 or r.shape[1] != self.action_dim or \
                    not 1 <= len(r) <= self.max_committed:
                raise ObservationError(f"committed: 1 to {self.max_committed} actions of "
                                       f"{self.action_dim} values, got shape {r.shape}")
            out.append(np.asarray(self.action_norm.normalize(r), np.float32))
        return out

    def _denoise_cold(self, plan: SamplingPlan, cond: torch.Tensor, seeds: list[int],
                      start: Start, held: Committed | None
                      ) -> tuple[np.ndarray, int, list[int]]:
        """A warm batch on a policy without a knowledge base: its warm rows on `plan`, its cold
        rows (no previous chunk) on the policy's own scheduler (the model's default sampler
        and step count), each row with its own seed and committed actions as alone."""
        own = self.plan(sampler=self.noise_model.cfg.default_sampler,
                        num_steps=self.noise_model.cfg.default_steps)
        x = np.zeros((len(seeds), self.horizons.horizon, self.action_dim), np.float32)
        nfes = [0] * len(seeds)
        for rows, p in (([i for i, k in enumerate(start.kinds) if k == "cold"], own),
                        ([i for i, k in enumerate(start.kinds) if k != "cold"], plan)):
            if not rows:
                continue
            sub = Start(None if p is own else start.chunks[rows],
                        None if p is own else start.found[rows], [start.kinds[i] for i in rows])
            part = None if held is None else Committed(held.values[rows], held.mask[rows])
            x[rows], n = self._denoise(p, cond[rows], [seeds[i] for i in rows], sub, part)
            for i in rows:
                nfes[i] = n
        return x, max(nfes), nfes

    def _denoise(self, plan: SamplingPlan, cond: torch.Tensor, seeds: list[int],
                 start: Start, committed: Committed | None = None) -> tuple[np.ndarray, int]:
        shape = (self.horizons.horizon, self.action_dim)
        noise = RowNoise(seeds, shape, device=self.device, draws=plan.noise_draws)
        net = self.backend.bind(cond)
        chunks = None if start.chunks is None else torch.as_tensor(start.chunks,
                                                                   device=self.device)
        found = None if start.found is None else torch.as_tensor(start.found)
        out = run_plan(plan, self.noise_model, self.noise_model.denoiser(net, cond), noise,
                       chunks, found, committed=committed)
        return out.x.float().cpu().numpy(), out.nfe


def plan_summary(plan: SamplingPlan) -> dict:
    """A resolved request as the listing shows it (contract SamplerDefaults)."""
    return {**plan.request.as_dict(), "nfe": plan.expected_nfe}
