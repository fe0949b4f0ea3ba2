"""The typed, validated description of a policy: what it observes, what it outputs, its
network and its noise model. Saved inside every bundle manifest."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from ragdp_wire.contract import SamplingRequest

from .noise import NoiseModel, noise_model_from_dict
from .normalize import Normalizer
from .sampling import samplers_for
from .unet import UNetConfig
from .windows import WindowSpec


class Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class ObservationSpec(Frozen):
    keys: list[str] = Field(min_length=1)
    dims: dict[str, int]

    @model_validator(mode="after")
    def _keys_have_dims(self):
        missing = [k for k in self.keys if k not in self.dims]
        if missing:
            raise ValueError(f"observation keys without a dimension: {missing}")
        if any(d <= 0 for d in self.dims.values()):
            raise ValueError("observation dimensions must be positive")
        return self

    @property
    def dim(self) -> int:
        return sum(self.dims[k] for k in self.keys)

    def slices(self) -> dict[str, slice]:
        out, i = {}, 0
        for k in self.keys:
            out[k] = slice(i, i + self.dims[k])
            i += self.dims[k]
        return out


class Horizons(Frozen):
    n_obs_steps: int = Field(2, ge=1)       # T_o
    horizon: int = Field(16, ge=1)          # T_p
    n_action_steps: int = Field(8, ge=1)    # T_a

    @model_validator(mode="after")
    def _fits(self):
        WindowSpec(self.n_obs_steps, self.horizon, self.n_action_steps)
        return self

    @property
    def window(self) -> WindowSpec:
        return WindowSpec(self.n_obs_steps, self.horizon, self.n_action_steps)


class ImageSpec(Frozen):
    """One camera observation: frames of shape (C, H, W), uint8 (scaled to [0, 1] by / 255) or
    float in [0, 1], normalised per channel, (x - offset[c]) * scale[c], before the encoder."""

    shape: tuple[int, int, int]             # (C, H, W), as LeRobot's VISUAL features
    normalizer: dict                        # ragdp.normalize.Normalizer.to_dict(), C values

    @model_validator(mode="after")
    def _fits(self):
        if any(s <= 0 for s in self.shape):
            raise ValueError(f"image shape {self.shape} must be positive")
        n = Normalizer.from_dict(self.normalizer)
        if n.dim != self.shape[0]:
            raise ValueError(f"image normaliser has {n.dim} channels, the shape {self.shape}")
        return self


class EncoderSpec(Frozen):
    """A policy's image encoder: LeRobot's DiffusionRgbEncoder (ragdp.vision: ResNet-18 trunk,
    spatial softmax, Linear + ReLU), its weights under `encoder.` in the policy's safetensors.
    The condition of one observation step is [the `before` observation keys, every camera's
    features in `cameras` order, the other observation keys], as LeRobot builds it."""

    kind: Literal["lerobot-rgb"] = "lerobot-rgb"
    cameras: list[str] = Field(min_length=1)
    resize_shape: tuple[int, int] | None = None
    crop_shape: tuple[int, int] | None = None
    group_norm: bool = True
    num_keypoints: int = Field(32, ge=1)
    separate_encoders: bool = False         # one encoder per camera (else one shared)
    before: list[str] = Field(default_factory=list)

    @property
    def feature_dim(self) -> int:
        """Features of all cameras in one observation step."""
        return len(self.cameras) * 2 * self.num_keypoints


class PolicySpec(Frozen):
    """One trained network inside a bundle."""

    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$")
    preset: str
    network: dict
    noise: dict
    defaults: SamplingRequest               # its default request: sampler and num_steps set
    weights: str = Field(pattern=r"^[A-Za-z0-9_.-]+\.safetensors$")
    weights_dtype: Literal["float32", "float16"] = "float32"   # on disk; loaded as float32
    provenance: dict = Field(default_factory=dict)
    encoder: EncoderSpec | None = None      # image policies only

    @model_validator(mode="after")
    def _consistent(self):
        UNetConfig.from_dict(self.network)
        model = noise_model_from_dict(self.noise)
        d = self.defaults
        if d.sampler is None or d.num_steps is None:
            raise ValueError("defaults: a default request names its sampler and num_steps")
        d.check()
        if d.sampler not in samplers_for(model.kind):
            raise ValueError(f"default sampler {self.defaults.sampler!r} is not valid for a "
                             f"{model.kind.upper()} model")
        return self

    def noise_model(self) -> NoiseModel:
        return noise_model_from_dict(self.noise)

    def unet_config(self) -> UNetConfig:
        return UNetConfig.from_dict(self.network)


NormMode = Literal["identity", "minmax", "zscore"]


class DataSpec(Frozen):
    """How observations and actions are normalised for the network."""

    obs_normalization: NormMode = "minmax"
    action_normalization: NormMode = "identity"
    canonical_quaternions: bool = True   # see ragdp/quat.py
