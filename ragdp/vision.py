"""LeRobot's image observation encoder (DiffusionRgbEncoder) in plain torch.nn, and the
global conditioning of an image Diffusion Policy.

Per image (B, C, H, W) in [0, 1], already normalised by the policy's VISUAL statistics:
optional resize (bilinear, antialiased, as torchvision's tensor Resize) -> optional centre crop
(evaluation mode: torchvision's CenterCrop rounding) -> ResNet-18 trunk (the stem and the four
residual stages, no pooling or classifier; GroupNorm with C // 16 groups in place of BatchNorm
unless the backbone was pretrained) -> spatial softmax over K keypoints (a 1x1 conv to K maps,
then the expected (x, y) of each map on a [-1, 1] grid) -> Linear(2K, 2K) -> ReLU.

The conditioning of one observation step is [state, the features of every camera, environment
state], flattened over the n_obs_steps steps, as LeRobot's `_prepare_global_conditioning`.
Module and parameter names follow LeRobot's state dict (`rgb_encoder.backbone.4.0.conv1.weight`
...), so its weights load as they are. torchvision is not used (its registry wheels do not load
beside the project's CPU torch). In a bundle the encoder is a policy's `encoder`
(ragdp.config.EncoderSpec, built by `conditioning`), its weights under `encoder.` in the policy's
safetensors; `Policy.act` runs it on the request's image windows.

Two things make it fast (ragdp/runtime/encoder.py, `Policy.use_backend`): each camera encoder's
trunk runs on an engine (OpenVINO, ONNX Runtime or torch, picked per number of frames), and
each frame is encoded once: `FrameFeatures` keys every frame of a call by a digest of its
bytes, encodes only the frames it has not seen (in the session's previous call, kept in its
`ImagePrevious`, or earlier in the same window: the first call of an episode repeats its first
frame T_o times) and reuses the features of the others, which are what encoding them again
would give.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .config import EncoderSpec
from .warm import Previous

STAGES = ((64, 1), (128, 2), (256, 2), (512, 2))   # ResNet-18: channels, first stride; 2 blocks


@dataclass(frozen=True)
class EncoderConfig:
    image_shape: tuple[int, int, int]           # (C, H, W) of the camera images
    resize_shape: tuple[int, int] | None = None
    crop_shape: tuple[int, int] | None = None
    group_norm: bool = True
    num_keypoints: int = 32

    @property
    def feature_dim(self) -> int:
        return 2 * self.num_keypoints

    @property
    def trunk_input(self) -> tuple[int, int]:
        return self.crop_shape or self.resize_shape or self.image_shape[1:]


def _norm(channels: int, group_norm: bool) -> nn.Module:
    return nn.GroupNorm(channels // 16, channels) if group_norm else nn.BatchNorm2d(channels)


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int, group_norm: bool):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = _norm(c_out, group_norm)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = _norm(c_out, group_norm)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False),
                                            _norm(c_out, group_norm))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.relu(out + (x if self.downsample is None else self.downsample(x)))


def resnet18_trunk(in_channels: int, group_norm: bool) -> nn.Sequential:
    """Indices as in LeRobot's `nn.Sequential(*list(resnet18.children())[:-2])`."""
    layers: list[nn.Module] = [nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False),
                               _norm(64, group_norm), nn.ReLU(), nn.MaxPool2d(3, 2, 1)]
    c_in = 64
    for c_out, stride in STAGES:
        layers.append(nn.Sequential(BasicBlock(c_in, c_out, stride, group_norm),
                                    BasicBlock(c_out, c_out, 1, group_norm)))
        c_in = c_out
    return nn.Sequential(*layers)


class SpatialSoftmax(nn.Module):
    def __init__(self, channels: int, height: int, width: int, num_keypoints: int | None):
        super().__init__()
        self.nets = nn.Conv2d(channels, num_keypoints, 1) if num_keypoints else None
        self.keypoints = num_keypoints or channels
        self.hw = height * width
        # the grid in float64 first, as numpy's linspace, then float32
        xs, ys = np.meshgrid(np.linspace(-1.0, 1.0, width), np.linspace(-1.0, 1.0, height))
        grid = np.stack([xs.reshape(-1), ys.reshape(-1)], axis=1)
        self.register_buffer("pos_grid", torch.from_numpy(grid).float())

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        if self.nets is not None:
            features = self.nets(features)
        attention = F.softmax(features.reshape(-1, self.hw), dim=-1)
        return (attention @ self.pos_grid).view(-1, self.keypoints, 2)


def center_crop(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    h, w = x.shape[-2:]
    ch, cw = size
    if ch > h or cw > w:
        raise ValueError(f"crop {size} is larger than the image {(h, w)}")
    top, left = round((h - ch) / 2.0), round((w - cw) / 2.0)    # torchvision CenterCrop
    return x[..., top:top + ch, left:left + cw]


class RgbEncoder(nn.Module):
    """One camera's image (B, C, H, W) -> (B, 2K) features (evaluation-mode behaviour)."""

    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = resnet18_trunk(cfg.image_shape[0], cfg.group_norm)
        h, w = cfg.trunk_input
        for _ in range(5):                       # stem conv, max pool, three strided stages
            h, w = (h + 1) // 2, (w + 1) // 2
        self.pool = SpatialSoftmax(512, h, w, cfg.num_keypoints)
        self.out = nn.Linear(cfg.feature_dim, cfg.feature_dim)
        # what runs `head` (ragdp.runtime.encoder, set by ImageConditioning.use_engines); None:
        # the module itself
        self.engine = None

    def preprocess(self, x: torch.Tensor) -> torch.Tensor:
        """The resize and centre crop: (B, C, H, W) -> (B, C, h, w)."""
        if self.cfg.resize_shape is not None:
            x = F.interpolate(x, size=list(self.cfg.resize_shape), mode="bilinear",
                              align_corners=False, antialias=True)
        if self.cfg.crop_shape is not None:
            x = center_crop(x, self.cfg.crop_shape)
        return x

    def head(self, x: torch.Tensor) -> torch.Tensor:
        """Trunk, spatial softmax and output layer of preprocessed frames (what engines run)."""
        return F.relu(self.out(torch.flatten(self.pool(self.backbone(x)), start_dim=1)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.preprocess(x)
        if self.engine is not None and len(x):
            return self.engine(x.contiguous())
        return self.head(x)


class ImageConditioning(nn.Module):
    """Normalised state (B, T, Ds), camera images (B, T, N, C, H, W) and optional environment
    state (B, T, De) -> the U-Net's global condition (B, T * (Ds + N * 2K + De))."""

    def __init__(self, cfg: EncoderConfig, num_cameras: int, separate_encoders: bool):
        super().__init__()
        self.cfg = cfg
        self.num_cameras, self.separate = num_cameras, separate_encoders
        self.rgb_encoder = nn.ModuleList([RgbEncoder(cfg) for _ in range(num_cameras)]) \
            if separate_encoders else RgbEncoder(cfg)

    @property
    def encoders(self) -> list[RgbEncoder]:
        return list(self.rgb_encoder) if self.separate else [self.rgb_encoder]

    def use_engines(self, kind: str = "auto", **options) -> list[dict]:
        """Run each camera encoder's trunk on `kind` (ragdp.runtime.encoder: auto, openvino,
        onnxruntime, torch), built now and checked against torch; returns their descriptions."""
        from .runtime.encoder import make_encoder_engine
        out = []
        for i, enc in enumerate(self.encoders):
            engine = make_encoder_engine(enc, kind, camera=i, **options)
            enc.engine = None if engine.kind == "torch" else engine
            out.append(engine.describe())
        return out

    def encode(self, images: torch.Tensor, frames: FrameFeatures | None = None) -> torch.Tensor:
        B, T, N = images.shape[:3]
        if N != self.num_cameras:
            raise ValueError(f"expected {self.num_cameras} camera images per step, got {N}")
        if frames is not None:
            return frames.encode(self, images)
        if self.separate:
            feats = [enc(images[:, :, i].reshape(B * T, *images.shape[3:]))
                     for i, enc in enumerate(self.rgb_encoder)]
            return torch.cat([f.reshape(B, T, -1) for f in feats], dim=-1)
        return self.rgb_encoder(images.reshape(B * T * N, *images.shape[3:])).reshape(B, T, -1)

    def forward(self, state: torch.Tensor, images: torch.Tensor,
                env_state: torch.Tensor | None = None,
                frames: FrameFeatures | None = None) -> torch.Tensor:
        parts = [state, self.encode(images, frames)]
        if env_state is not None:
            parts.append(env_state)
        return torch.cat(parts, dim=-1).flatten(start_dim=1)


@dataclass(frozen=True)
class ImagePrevious(Previous):
    """A session's previous call (ragdp.warm.Previous) with the features of its frames: frame
    digest -> (2K,) features, at most T_o per camera."""

    frames: Mapping[bytes, torch.Tensor] = field(default_factory=dict)


def frame_digests(images: Mapping[str, np.ndarray], cameras: list[str]) -> list:
    """Per row, step and camera (B x T x N) a 16-byte digest of the frame's bytes (with its
    camera, dtype and shape): equal digests, equal frames."""
    arrays = [np.ascontiguousarray(images[k]) for k in cameras]
    B, T = arrays[0].shape[:2]
    out = []
    for b in range(B):
        row = []
        for t in range(T):
            step = []
            for i, a in enumerate(arrays):
                f = a[b, t]
                h = hashlib.blake2b(digest_size=16)
                h.update(f"{cameras[i]}|{f.dtype.str}|{f.shape}|".encode())
                h.update(f.tobytes())
                step.append(h.digest())
            row.append(step)
        out.append(row)
    return out


class FrameFeatures:
    """One call's frames by digest, the features already known per row (its session's previous
    call), and after `encode` the features of every frame of each row (`row(b)`)."""

    def __init__(self, digests: list, known: list[Mapping[bytes, torch.Tensor] | None]):
        self.digests, self.known = digests, known
        self.features: dict[bytes, torch.Tensor] = {}
        self.encoded = 0            # frames run through an encoder by the last `encode`
        self.reused = 0             # frames whose features came from a previous call

    @classmethod
    def of(cls, images: Mapping[str, np.ndarray], cameras: list[str],
           previous: list | None) -> FrameFeatures:
        digests = frame_digests(images, cameras)
        known = [getattr(p, "frames", None) for p in previous] if previous is not None \
            else [None] * len(digests)
        return cls(digests, known)

    def encode(self, cond: ImageConditioning, images: torch.Tensor) -> torch.Tensor:
        """(B, T, N, C, H, W) normalised frames -> (B, T, N * 2K): each camera's unseen frames
        through its encoder in one batch (a digest seen twice, once), the rest reused."""
        B, T, N = images.shape[:3]
        encoders = cond.encoders
        todo: list[list[tuple[int, int]]] = [[] for _ in encoders]
        first: dict[bytes, tuple[int, int, int]] = {}
        self.reused = 0
        for b in range(B):
            known = self.known[b] or {}
            for t in range(T):
                for i in range(N):
                    d = self.digests[b][t][i]
                    if d in self.features or d in first:
                        continue
                    if d in known:
                        self.features[d] = known[d]
                        self.reused += 1
                        continue
                    first[d] = (b, t, i)
                    todo[i if cond.separate else 0].append((b, t, i))
        self.encoded = 0
        for e, rows in enumerate(todo):
            if not rows:
                continue
            x = torch.stack([images[b, t, i] for b, t, i in rows])
            feats = encoders[e](x)
            self.encoded += len(rows)
            for (b, t, i), f in zip(rows, feats):
                self.features[self.digests[b][t][i]] = f
        return torch.stack([torch.cat([self.features[self.digests[b][t][i]] for i in range(N)])
                            for b in range(B) for t in range(T)]).reshape(B, T, -1)

    def row(self, b: int) -> dict[bytes, torch.Tensor]:
        return {d: self.features[d] for step in self.digests[b] for d in step}


def conditioning(spec: EncoderSpec, image_shape: tuple[int, int, int]) -> ImageConditioning:
    """The (untrained) conditioning module a bundle's encoder spec describes."""
    cfg = EncoderConfig(image_shape=tuple(image_shape), resize_shape=spec.resize_shape,
                        crop_shape=spec.crop_shape, group_norm=spec.group_norm,
                        num_keypoints=spec.num_keypoints)
    return ImageConditioning(cfg, len(spec.cameras), spec.separate_encoders)


def conditioning_from_lerobot_config(config: dict) -> ImageConditioning:
    """The (untrained) conditioning module a LeRobot image DiffusionPolicy's config.json
    describes: cameras in the config's feature order, as LeRobot stacks them."""
    images = [k for k, ft in config["input_features"].items() if ft["type"] == "VISUAL"]
    if not images:
        raise ValueError("the policy has no image features")
    shapes = {tuple(config["input_features"][k]["shape"]) for k in images}
    if len(shapes) != 1:
        raise ValueError(f"image features {images} differ in shape: {sorted(shapes)}")
    if config.get("vision_backbone", "resnet18") != "resnet18":
        raise ValueError(f"vision_backbone {config['vision_backbone']!r} is not supported "
                         "(resnet18 only)")
    resize = config.get("resize_shape")
    crop = config.get("crop_shape")
    ratio = float(config.get("crop_ratio", 1.0))
    if resize is not None:                      # LeRobot's __post_init__ derives the crop
        crop = [int(resize[0] * ratio), int(resize[1] * ratio)] if ratio < 1.0 else None
    cfg = EncoderConfig(image_shape=shapes.pop(), resize_shape=tuple(resize) if resize else None,
                        crop_shape=tuple(crop) if crop else None,
                        group_norm=bool(config.get("use_group_norm", True)),
                        num_keypoints=int(config.get("spatial_softmax_num_keypoints", 32)))
    return ImageConditioning(cfg, len(images),
                             bool(config.get("use_separate_rgb_encoder_per_camera", False)))


def from_lerobot(config: dict, weights: dict[str, torch.Tensor]) -> ImageConditioning:
    """The conditioning module of a LeRobot image DiffusionPolicy from its config.json fields
    and model.safetensors tensors (strict: every encoder weight must fit)."""
    module = conditioning_from_lerobot_config(config)
    prefix = "diffusion."
    state = {k[len(prefix):]: v.float() if v.is_floating_point() else v
             for k, v in weights.items() if k.startswith(prefix + "rgb_encoder.")}
    module.load_state_dict(state, strict=True)
    return module.eval()
