"""Import a LeRobot DiffusionPolicy checkpoint as a ragdp bundle.

A checkpoint is the directory LeRobot's `save_pretrained` writes (`config.json`,
`model.safetensors`) with, since LeRobot 0.4, its pre/post-processors
(`policy_preprocessor.json`, `policy_postprocessor.json` and their normaliser statistics in
safetensors). Nothing is unpickled and LeRobot is not imported: the config is JSON, the weights
and statistics safetensors.

What it maps, so that the bundle's network and actions are LeRobot's (tests/test_convert_lerobot.py
checks them against LeRobot's own outputs):

- the U-Net (`diffusion.unet.*`): down_dims, kernel_size, n_groups, diffusion_step_embed_dim,
  use_film_scale_modulation; its final conv block has GroupNorm(8) whatever n_groups is;
- the scheduler: num_train_timesteps, beta_schedule (linear, scaled_linear, squaredcos_cap_v2),
  beta_start / beta_end, prediction_type (epsilon, sample), clip_sample / clip_sample_range,
  diffusers' default "leading" timestep spacing, num_inference_steps (default: all); a DDPM or
  DDIM scheduler becomes the bundle's default sampler `ddpm` or `ddim`, and, as every VP model,
  the bundle also serves dpmpp and ragdp-vp;
- the normalisation of every feature (MIN_MAX, MEAN_STD, QUANTILES, QUANTILE10, IDENTITY by
  feature type, LeRobot's eps), observations in LeRobot's conditioning order
  (observation.state, then observation.environment_state);
- the horizons: n_obs_steps, horizon, n_action_steps; LeRobot executes chunk steps
  n_obs_steps - 1 .. n_obs_steps - 2 + n_action_steps, as ragdp does;
- image features (VISUAL): the bundle's `images` (shape (C, H, W), per-channel normaliser) and
  the policy's encoder (ragdp.vision, LeRobot's DiffusionRgbEncoder: ResNet-18, spatial softmax,
  resize / crop, shared or per-camera) with its weights under `encoder.`; the condition of a step
  is [state, camera features, environment state] as LeRobot's. Knowledge-base keys stay the
  state features.

Refused, with a `ConversionError` naming the option: other policy types (ACT, VQ-BeT,
transformer noise networks, ...), vision backbones other than resnet18, other schedulers, beta
schedules or prediction types, config options this converter does not know, missing
normalisation statistics, weights that do not fit the network or the image encoder.
"""

from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file

from ragdp_wire.contract import SamplingRequest

from ..bundle import ENCODER, save_bundle
from ..config import (
    DataSpec,
    EncoderSpec,
    Horizons,
    ImageSpec,
    ObservationSpec,
    PolicySpec,
)
from ..errors import ConfigError
from ..kb import KnowledgeBase, sha256_file
from ..lerobot_dataset import LeRobotDataset
from ..noise import VPConfig, VPNoiseModel
from ..normalize import Normalizer
from ..task_features import TASK_FEATURES
from ..unet import ConditionalUnet1D, UNetConfig
from ..vision import ImageConditioning, from_lerobot
from ..windows import WindowSpec

STATE, ENV, ACTION = "observation.state", "observation.environment_state", "action"
OBS_KEYS = (STATE, ENV)                      # LeRobot's conditioning order
CONFIG, WEIGHTS = "config.json", "model.safetensors"
PREPROCESSOR, POSTPROCESSOR = "policy_preprocessor.json", "policy_postprocessor.json"
FINAL_N_GROUPS = 8                           # DiffusionConv1dBlock's default in final_conv

# DiffusionConfig (LeRobot 0.4) fields that decide the network, its sampling or its inputs,
# with LeRobot's defaults for the ones an older config may lack.
MODEL_DEFAULTS: dict = {
    "n_obs_steps": 2, "horizon": 16, "n_action_steps": 8,
    "normalization_mapping": {"VISUAL": "MEAN_STD", "STATE": "MIN_MAX", "ACTION": "MIN_MAX"},
    "down_dims": [512, 1024, 2048], "kernel_size": 5, "n_groups": 8,
    "diffusion_step_embed_dim": 128, "use_film_scale_modulation": True,
    "noise_scheduler_type": "DDPM", "num_train_timesteps": 100,
    "beta_schedule": "squaredcos_cap_v2", "beta_start": 1e-4, "beta_end": 0.02,
    "prediction_type": "epsilon", "clip_sample": True, "clip_sample_range": 1.0,
    "num_inference_steps": None,
}
# Fields that do not change inference, or that are not read here: training, hub and device
# settings, and the image encoder's options (read by ragdp.vision.conditioning_from_lerobot_config,
# which refuses the ones it cannot reproduce; crop_is_random only matters in training).
IGNORED = {
    "type", "input_features", "output_features", "device", "use_amp", "use_peft",
    "push_to_hub", "repo_id", "private", "tags", "license", "pretrained_path",
    "drop_n_last_frames", "vision_backbone", "resize_shape", "crop_ratio", "crop_shape",
    "crop_is_random", "pretrained_backbone_weights", "use_group_norm",
    "spatial_softmax_num_keypoints", "use_separate_rgb_encoder_per_camera",
    "compile_model", "compile_mode", "do_mask_loss_for_padding", "optimizer_lr",
    "optimizer_betas", "optimizer_eps", "optimizer_weight_decay", "scheduler_name",
    "scheduler_warmup_steps",
}
BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")
SCHEDULERS = {"DDPM": "ddpm", "DDIM": "ddim"}
PREDICTION_TYPES = ("epsilon", "sample")
NORM_MODES = ("MIN_MAX", "MEAN_STD", "QUANTILES", "QUANTILE10", "IDENTITY")
# Pipeline steps that do not transform the numbers (the normaliser steps are read separately).
PASSIVE_STEPS = {"rename_observations_processor", "to_batch_processor", "device_processor"}
DEFAULT_EPS = 1e-8
# ragdp's normaliser label for a LeRobot mode (the offsets and scales decide, the label informs)
LABELS = {"MIN_MAX": "minmax", "QUANTILES": "minmax", "QUANTILE10": "minmax",
          "MEAN_STD": "zscore", "IDENTITY": "identity"}


class ConversionError(ConfigError):
    """A checkpoint that cannot be converted exactly; the message names the option or file."""


@dataclass(frozen=True)
class FeatureNorm:
    """One feature's LeRobot normalisation: normalised = (x - offset) * scale."""

    mode: str
    offset: np.ndarray
    scale: np.ndarray


@dataclass
class LeRobotCheckpoint:
    path: Path
    config: dict                    # the model-deciding fields, LeRobot's defaults filled in
    obs_keys: list[str]
    dims: dict[str, int]            # observation key -> size
    action_dim: int
    norms: dict[str, FeatureNorm]   # every observation key and "action"
    state: dict[str, torch.Tensor]  # ragdp ConditionalUnet1D state dict
    unet: UNetConfig
    noise: VPConfig
    horizons: Horizons
    defaults: SamplingRequest
    files: dict[str, str]           # checkpoint file -> sha256
    rename_map: dict
    image_keys: list[str]           # camera features (read with allow_images only)
    raw_config: dict                # config.json as written
    weights: dict[str, torch.Tensor]  # model.safetensors as written
    encoder: ImageConditioning | None = None   # image policies: the loaded image encoder


# -- reading --------------------------------------------------------------------------------

def _json(path: Path) -> dict:
    if not path.is_file():
        raise ConversionError(f"{path} is missing")
    try:
        raw = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ConversionError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(raw, dict):
        raise ConversionError(f"{path}: expected a JSON object")
    return raw


def _safetensors(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise ConversionError(f"{path} is missing")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise ConversionError(f"{path}: not a readable safetensors file ({e})") from None


def _model_config(raw: dict, where: Path) -> dict:
    kind = raw.get("type")
    if kind != "diffusion":
        raise ConversionError(
            f"{where}: policy type {kind!r} is not supported: only LeRobot's 'diffusion' policy "
            "(the Diffusion Policy U-Net) converts; ACT, VQ-BeT, pi0 and transformer noise "
            "networks do not")
    unknown = sorted(set(raw) - set(MODEL_DEFAULTS) - IGNORED)
    if unknown:
        raise ConversionError(
            f"{where}: option {unknown[0]!r} is unknown to this converter (written for LeRobot "
            "0.4's DiffusionConfig"
            f"{'; also ' + ', '.join(map(repr, unknown[1:])) if unknown[1:] else ''}); "
            "it could change the network, so the checkpoint is refused")
    cfg = {**MODEL_DEFAULTS, **{k: v for k, v in raw.items() if k in MODEL_DEFAULTS}}
    checks = [("noise_scheduler_type", SCHEDULERS), ("beta_schedule", BETA_SCHEDULES),
              ("prediction_type", PREDICTION_TYPES)]
    for key, allowed in checks:
        if cfg[key] not in allowed:
            raise ConversionError(f"{where}: {key} {cfg[key]!r} is not supported (supported: "
                                  f"{', '.join(allowed)})")
    for key in ("n_obs_steps", "horizon", "n_action_steps", "kernel_size", "n_groups",
                "diffusion_step_embed_dim", "num_train_timesteps"):
        if not isinstance(cfg[key], int) or isinstance(cfg[key], bool) or cfg[key] < 1:
            raise ConversionError(f"{where}: {key} must be a positive integer, got {cfg[key]!r}")
    dims = cfg["down_dims"]
    if not isinstance(dims, list) or not dims or not all(isinstance(d, int) and d > 0
                                                          for d in dims):
        raise ConversionError(f"{where}: down_dims must be a list of positive integers, "
                              f"got {dims!r}")
    if cfg["horizon"] % 2 ** len(dims):
        raise ConversionError(f"{where}: horizon {cfg['horizon']} is not a multiple of the "
                              f"U-Net's downsampling factor 2**len(down_dims) = {2 ** len(dims)}")
    steps = cfg["num_inference_steps"]
    if steps is not None and not (isinstance(steps, int) and 1 <= steps
                                  <= cfg["num_train_timesteps"]):
        raise ConversionError(f"{where}: num_inference_steps {steps!r} is not in [1, "
                              f"num_train_timesteps={cfg['num_train_timesteps']}]")
    mapping = cfg["normalization_mapping"]
    if not isinstance(mapping, dict) or any(m not in NORM_MODES for m in mapping.values()):
        raise ConversionError(f"{where}: normalization_mapping {mapping!r} has a mode other "
                              f"than {', '.join(NORM_MODES)}")
    return cfg


def _features(raw: dict, where: Path, allow_images: bool = False
              ) -> tuple[list[str], dict[str, int], dict[str, str], int, list[str]]:
    """(observation keys, their sizes, every feature's type, action size, image keys)."""
    inputs, outputs = raw.get("input_features"), raw.get("output_features")
    if not isinstance(inputs, dict) or not isinstance(outputs, dict):
        raise ConversionError(f"{where}: input_features and output_features are required")
    types: dict[str, str] = {}
    dims: dict[str, int] = {}
    for key, ft in {**inputs, **outputs}.items():
        if not isinstance(ft, dict) or "type" not in ft or "shape" not in ft:
            raise ConversionError(f"{where}: feature {key!r} needs a type and a shape")
        types[key] = ft["type"]
        dims[key] = int(np.prod(ft["shape"]))
    images = [k for k in inputs if types[k] == "VISUAL"]
    if images and not allow_images:
        raise ConversionError(f"{where}: image features {images} (this reader was asked for "
                              "state-only policies: allow_images=False)")
    other = sorted(set(inputs) - set(OBS_KEYS) - set(images))
    if other:
        raise ConversionError(f"{where}: input feature {other[0]!r} is not supported (a "
                              f"diffusion policy conditions on {STATE!r}, {ENV!r} and images)")
    if STATE not in inputs:
        raise ConversionError(f"{where}: the required input feature {STATE!r} is missing")
    if ENV not in inputs and not images:
        raise ConversionError(f"{where}: a state-only diffusion policy needs the input feature "
                              f"{ENV!r} (LeRobot's own requirement without images)")
    if set(outputs) != {ACTION} or types[ACTION] != "ACTION":
        raise ConversionError(f"{where}: output_features must be exactly {ACTION!r}, got "
                              f"{sorted(outputs)}")
    for k in images:                        # per-channel statistics
        dims[k] = int(inputs[k]["shape"][0])
    keys = [k for k in OBS_KEYS if k in inputs]
    return keys, {k: dims[k] for k in keys}, types, dims[ACTION], images


def _affine(mode: str, stats: dict[str, np.ndarray], eps: float, key: str, where: str,
            dim: int) -> FeatureNorm:
    """LeRobot's transform of one feature as offset and scale (computed in float64)."""
    if mode == "IDENTITY":
        return FeatureNorm(mode, np.zeros(dim, np.float32), np.ones(dim, np.float32))
    need = {"MEAN_STD": ("mean", "std"), "MIN_MAX": ("min", "max"),
            "QUANTILES": ("q01", "q99"), "QUANTILE10": ("q10", "q90")}[mode]
    missing = [s for s in need if s not in stats]
    if missing:
        raise ConversionError(f"{where}: feature {key!r} is normalised with {mode} but its "
                              f"statistics {missing} are missing")
    a, b = (np.asarray(stats[s], dtype=np.float64).reshape(-1) for s in need)
    if a.shape != (dim,) or b.shape != (dim,):
        raise ConversionError(f"{where}: statistics of {key!r} have {a.size} values, the "
                              f"feature {dim}")
    if mode == "MEAN_STD":
        offset, scale = a, 1.0 / (b + eps)
    else:
        denom = np.where(b - a == 0, eps, b - a)
        offset, scale = a + denom / 2, 2.0 / denom
    if not (np.isfinite(offset).all() and np.isfinite(scale).all()) or (scale == 0).any():
        raise ConversionError(f"{where}: statistics of {key!r} give a non-finite normaliser")
    return FeatureNorm(mode, offset.astype(np.float32), scale.astype(np.float32))


def _pipeline(path: Path, step_name: str) -> tuple[dict, dict[str, np.ndarray], dict]:
    """(normaliser step config, flat stats, rename map) of a saved processor pipeline."""
    raw = _json(path)
    steps = raw.get("steps")
    if not isinstance(steps, list):
        raise ConversionError(f"{path}: no 'steps' list")
    found, rename = None, {}
    for step in steps:
        name = step.get("registry_name") if isinstance(step, dict) else None
        if name == step_name:
            found = step
        elif name == "rename_observations_processor":
            rename = dict(step.get("config", {}).get("rename_map") or {})
        elif name not in PASSIVE_STEPS:
            raise ConversionError(f"{path}: processor step {name!r} is not supported (it could "
                                  "transform the inputs or outputs; known steps: "
                                  f"{', '.join(sorted(PASSIVE_STEPS | {step_name}))})")
    if found is None:
        raise ConversionError(f"{path}: no {step_name!r} step")
    flat: dict[str, np.ndarray] = {}
    if found.get("state_file"):
        tensors = _safetensors(path.parent / found["state_file"])
        flat = {k: v.double().numpy() for k, v in tensors.items()}
    return dict(found.get("config") or {}), flat, rename


def _nest(flat: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    out: dict[str, dict[str, np.ndarray]] = {}
    for k, v in flat.items():
        key, stat = k.rsplit(".", 1)
        out.setdefault(key, {})[stat] = v
    return out


def _norms(path: Path, cfg: dict, keys: list[str], types: dict[str, str], dims: dict[str, int],
           action_dim: int, weights: dict[str, torch.Tensor],
           data_stats: dict | None) -> tuple[dict[str, FeatureNorm], dict, str]:
    """Per-feature normalisers from the saved processors, else from the dataset's statistics.
    `keys` are the observation keys (image keys included: per channel)."""
    pre, post = path / PREPROCESSOR, path / POSTPROCESSOR
    all_dims = {**dims, ACTION: action_dim}
    if pre.is_file() or post.is_file():
        pre_cfg, pre_flat, rename = _pipeline(pre, "normalizer_processor")
        post_cfg, post_flat, _ = _pipeline(post, "unnormalizer_processor")
        norms = {}
        for key in [*keys, ACTION]:
            step_cfg, flat, where = (post_cfg, post_flat, post) if key == ACTION \
                else (pre_cfg, pre_flat, pre)
            norm_map = step_cfg.get("norm_map") or {}
            mode = norm_map.get(types[key], "IDENTITY")
            if mode not in NORM_MODES:
                raise ConversionError(f"{where}: normalisation mode {mode!r} of {types[key]} "
                                      "features is not supported")
            only = step_cfg.get("normalize_observation_keys")
            if key != ACTION and only is not None and key not in only:
                mode = "IDENTITY"
            stats = _nest(flat).get(key, {})
            if mode != "IDENTITY" and not stats:
                raise ConversionError(f"{where}: feature {key!r} is normalised with {mode} but "
                                      "the processor holds no statistics for it")
            norms[key] = _affine(mode, stats, float(step_cfg.get("eps", DEFAULT_EPS)), key,
                                 str(where), all_dims[key])
        return norms, rename, "checkpoint processors"
    if any(k.startswith(("normalize_inputs.", "normalize_targets.", "unnormalize_outputs."))
           for k in weights):
        raise ConversionError(
            f"{path / WEIGHTS}: normalisation buffers inside the weights (a LeRobot < 0.4 "
            "checkpoint): convert it to processors first with LeRobot's "
            "lerobot/processor/migrate_policy_normalization.py, then convert the result")
    if data_stats is None:
        raise ConversionError(
            f"{path}: no {PREPROCESSOR} / {POSTPROCESSOR} with normalisation statistics. "
            "lerobot-train writes them beside config.json and model.safetensors (with "
            f"{PREPROCESSOR.replace('.json', '_step_*_normalizer_processor.safetensors')} and "
            f"{POSTPROCESSOR.replace('.json', '_step_*_unnormalizer_processor.safetensors')}); "
            "DiffusionPolicy.save_pretrained alone does not: save the pipelines of "
            "make_diffusion_pre_post_processors(config, dataset_stats) into the same directory "
            "with their save_pretrained, or pass --data with the policy's training dataset to "
            "take the statistics from its meta/stats.json")
    mapping = cfg["normalization_mapping"]
    norms = {key: _affine(mapping.get(types[key], "IDENTITY"), data_stats.get(key, {}),
                          DEFAULT_EPS, key, "the dataset's statistics", all_dims[key])
             for key in [*keys, ACTION]}
    return norms, {}, "dataset statistics"


_RENAMES = [
    (r"diffusion_step_encoder\.", "step_encoder."),
    (r"down_modules\.", "down."),
    (r"mid_modules\.", "mid."),
    (r"up_modules\.", "up."),
    (r"final_conv\.0\.block\.", "final.0."),
    (r"final_conv\.1\.", "final.1."),
    (r"\.conv([12])\.block\.", r".conv\1."),
    (r"\.cond_encoder\.", ".film."),
    (r"\.residual_conv\.", ".skip."),
]


def _unet_state(weights: dict[str, torch.Tensor], where: Path,
                allow_images: bool = False) -> dict[str, torch.Tensor]:
    prefix = "diffusion.unet."
    encoder = "diffusion.rgb_encoder."
    other = sorted(k for k in weights if not k.startswith(prefix)
                   and not (allow_images and k.startswith(encoder)))
    if other:
        raise ConversionError(f"{where}: weights outside the U-Net ({other[0]!r}, ...): not a "
                              "state-only diffusion policy this converter supports")
    state = {}
    for key, value in weights.items():
        if not key.startswith(prefix):
            continue
        name = key[len(prefix):]
        for pattern, repl in _RENAMES:
            name = re.sub(pattern, repl, name)
        state[name] = value.float() if value.is_floating_point() else value
    return state


def read_checkpoint(path: str | Path, data_stats: dict | None = None,
                    allow_images: bool = True) -> LeRobotCheckpoint:
    """Read and check a LeRobot DiffusionPolicy directory; nothing is written. An image
    policy's encoder is loaded too (ragdp.vision.from_lerobot, strictly); `allow_images=False`
    refuses image policies."""
    path = Path(path)
    if not path.is_dir():
        raise ConversionError(f"{path} is not a directory (a LeRobot checkpoint is the "
                              "directory save_pretrained writes)")
    raw = _json(path / CONFIG)
    cfg = _model_config(raw, path / CONFIG)
    keys, dims, types, action_dim, images = _features(raw, path / CONFIG, allow_images)
    weights = _safetensors(path / WEIGHTS)
    image_dims = {k: int(raw["input_features"][k]["shape"][0]) for k in images}
    norms, rename, norm_source = _norms(path, cfg, [*keys, *images], types,
                                        {**dims, **image_dims}, action_dim, weights, data_stats)
    try:
        horizons = Horizons(n_obs_steps=cfg["n_obs_steps"], horizon=cfg["horizon"],
                            n_action_steps=cfg["n_action_steps"])
    except ValueError:
        raise ConversionError(f"{path / CONFIG}: n_action_steps {cfg['n_action_steps']} > "
                              f"horizon - n_obs_steps + 1 = "
                              f"{cfg['horizon'] - cfg['n_obs_steps'] + 1}") from None
    image_features = len(images) * 2 * int(raw.get("spatial_softmax_num_keypoints", 32))
    cond_dim = (sum(dims.values()) + image_features) * cfg["n_obs_steps"]
    unet = UNetConfig(input_dim=action_dim, cond_dim=cond_dim, down_dims=tuple(cfg["down_dims"]),
                      kernel_size=cfg["kernel_size"], n_groups=cfg["n_groups"],
                      step_embed_dim=cfg["diffusion_step_embed_dim"],
                      cond_predict_scale=bool(cfg["use_film_scale_modulation"]),
                      final_n_groups=FINAL_N_GROUPS)
    state = _unet_state(weights, path / WEIGHTS, allow_images)
    try:
        ConditionalUnet1D(unet).load_state_dict(state, strict=True)
    except (RuntimeError, ValueError) as e:
        raise ConversionError(f"{path / WEIGHTS}: the weights do not fit the network its config "
                              f"describes: {str(e).splitlines()[0]}") from None
    encoder = None
    if images:
        try:
            encoder = from_lerobot(raw, weights)
        except ValueError as e:
            raise ConversionError(f"{path / CONFIG}: image encoder: {e}") from None
        except RuntimeError as e:
            raise ConversionError(f"{path / WEIGHTS}: the image encoder's weights do not fit "
                                  f"its config: {str(e).splitlines()[0]}") from None
    sampler = SCHEDULERS[cfg["noise_scheduler_type"]]
    steps = cfg["num_inference_steps"] or cfg["num_train_timesteps"]
    noise = VPConfig(num_train_steps=cfg["num_train_timesteps"],
                     beta_schedule=cfg["beta_schedule"], beta_start=float(cfg["beta_start"]),
                     beta_end=float(cfg["beta_end"]), clip_sample=bool(cfg["clip_sample"]),
                     clip_sample_range=float(cfg["clip_sample_range"]),
                     prediction_type=cfg["prediction_type"], timestep_spacing="leading",
                     default_sampler=sampler, default_steps=steps)
    VPNoiseModel(noise)
    files = {f.name: sha256_file(f) for f in sorted(path.iterdir())
             if f.is_file() and f.suffix in (".json", ".safetensors")}
    cfg["normalization_source"] = norm_source
    return LeRobotCheckpoint(path, cfg, keys, dims, action_dim, norms, state, unet, noise,
                             horizons, SamplingRequest(sampler=sampler, num_steps=steps),
                             files, rename, images, raw, weights, encoder)


# -- writing --------------------------------------------------------------------------------

def _label(norms: list[FeatureNorm]) -> str:
    labels = {LABELS[n.mode] for n in norms}
    return labels.pop() if len(labels) == 1 else "minmax"


def _concat(norms: list[FeatureNorm]) -> Normalizer:
    return Normalizer(_label(norms), np.concatenate([n.offset for n in norms]),
                      np.concatenate([n.scale for n in norms]))


def obs_normalizer(ckpt: LeRobotCheckpoint) -> Normalizer:
    return _concat([ckpt.norms[k] for k in ckpt.obs_keys])


def action_normalizer(ckpt: LeRobotCheckpoint) -> Normalizer:
    return _concat([ckpt.norms[ACTION]])


# The leap samplers' (ragdp-vp, ragdp-ve) default share of the scheduler's T when the default
# request is ragdp-warm: 0.9 of LeRobot's 100 steps is 10 network evaluations.
LEAP_RATIO = 0.9


def default_request(ckpt: LeRobotCheckpoint, has_kb: bool) -> tuple[SamplingRequest, str]:
    """The converted policy's default request and why. With a knowledge base: ragdp-warm at
    ragdp.sampling.PARTIAL_DEFAULTS["vp"] (read now, at conversion: the values chosen on
    development seeds for VP models) and LEAP_RATIO for the leap samplers; without one (the
    ragdp samplers need it): LeRobot's own scheduler."""
    from ..sampling import PARTIAL_DEFAULTS, check_default, samplers_for

    own = ckpt.defaults
    lerobot = f"{own.sampler} at {own.num_steps} steps (the checkpoint's own scheduler)"
    if not has_kb:
        return own, (f"{lerobot}: without a knowledge base the ragdp samplers are not served; "
                     "convert with --data DATASET_DIR (the policy's training dataset) for "
                     "ragdp-warm at a few network evaluations")
    if "ragdp-warm" not in samplers_for("vp") or "vp" not in PARTIAL_DEFAULTS:
        return dataclasses.replace(own, leap_ratio=LEAP_RATIO), (
            f"{lerobot}: this ragdp serves no ragdp-warm for VP models")
    steps, sigma = PARTIAL_DEFAULTS["vp"]
    model = VPNoiseModel(ckpt.noise)
    sigma = min(float(sigma), float(model.sigma_max))
    defaults = SamplingRequest(sampler="ragdp-warm", num_steps=steps, leap_ratio=LEAP_RATIO,
                               start_sigma=sigma)
    check_default(model, defaults)      # valid here
    return defaults, (
        f"ragdp-warm, {steps} network evaluations from sigma {sigma:g} "
        "(ragdp.sampling.PARTIAL_DEFAULTS['vp'] at conversion); ragdp-vp and ragdp-ve at leap "
        f"ratio {LEAP_RATIO} of {ckpt.noise.default_steps} steps; the checkpoint's own "
        f"scheduler is --sampler {own.sampler} ({own.num_steps} steps)")


def task_features(task: str, ckpt: LeRobotCheckpoint) -> dict[str, list[str]] | None:
    """For one of ragdp's tasks (ragdp.task_features.TASK_FEATURES), the task's observation
    keys behind each of the policy's features (an image policy's cameras: the task's camera
    key, TaskFeatures.cameras); a ConversionError when the policy does not observe what the
    task provides (an image policy may observe a part of the task's state and needs a camera
    the task renders for each image feature). None for a name ragdp does not know."""
    spec = TASK_FEATURES.get(task)
    if spec is None:
        return None
    try:
        spec.observation_index(ckpt.obs_keys, ckpt.dims, partial=bool(ckpt.image_keys))
        cameras = spec.camera_keys(ckpt.image_keys)
    except ValueError as e:
        raise ConversionError(f"{ckpt.path}: the policy {e}; pass another --task") from None
    if spec.action_dim != ckpt.action_dim:
        raise ConversionError(f"{ckpt.path}: the policy outputs {ckpt.action_dim}-d actions; "
                              f"task {task!r} takes {spec.action_dim}; pass another --task")
    return {**{k: list(spec.lerobot_features.get(k, (k,))) for k in ckpt.obs_keys},
            **{k: [cameras[k]] for k in ckpt.image_keys}}


def registry_tasks() -> list[str]:
    return sorted(TASK_FEATURES)


def convert(checkpoint: str | Path, out: str | Path, data: str | Path | None = None,
            task: str | None = None, name: str = "diffusion", filter: str | None = None,
            index: str = "Flat", search_params: str = "") -> Path:
    """Write a ragdp bundle (atomically) from a LeRobot checkpoint; with `data` (a
    LeRobotDataset directory) also its knowledge base, and the normalisation statistics when
    the checkpoint has none."""
    dataset = LeRobotDataset(data) if data is not None else None
    stats = dataset.stats() if dataset is not None else None
    ckpt = read_checkpoint(checkpoint, stats)
    task = task or _task_name(ckpt, dataset)
    features = task_features(task, ckpt)
    obs_norm, action_norm = obs_normalizer(ckpt), action_normalizer(ckpt)
    kb, info = None, {}
    if dataset is not None:
        for key, dim in [*ckpt.dims.items(), (ACTION, ckpt.action_dim)]:
            if dataset.dim(key) != dim:
                raise ConversionError(f"{dataset.root}: feature {key!r} has {dataset.dim(key)} "
                                      f"values, the policy expects {dim}")
        episodes = dataset.read(ckpt.obs_keys, dataset.split(filter) if filter else None)
        kb = knowledge_base(episodes, ckpt.horizons.window, action_norm, index, search_params)
        info = {"path": str(dataset.root), "sha256": dataset.digest(), "format":
                f"lerobot {dataset.version}", "train_filter": filter,
                "episodes": len(episodes), "entries": len(kb)}
    defaults, why = default_request(ckpt, kb is not None)
    provenance = {
        "source": "lerobot", "checkpoint": str(ckpt.path), "files": ckpt.files,
        "notes": notes(ckpt, stats),
        "default_request": why,
        **({"task_features": features} if features else {}),
        "lerobot_config": dict(ckpt.config),
        "normalization": {k: n.mode for k, n in ckpt.norms.items()},
        "rename_map": ckpt.rename_map,
    }
    images, encoder, state = image_parts(ckpt)
    spec = PolicySpec(name=name, preset="lerobot", network=ckpt.unet.to_dict(),
                      noise=VPNoiseModel(ckpt.noise).to_dict(), defaults=defaults,
                      weights=f"{name}.safetensors", provenance=provenance, encoder=encoder)
    spec_data = DataSpec(obs_normalization=obs_norm.mode, action_normalization=action_norm.mode,
                         canonical_quaternions=False)
    observation = ObservationSpec(keys=ckpt.obs_keys, dims=ckpt.dims)
    return save_bundle(out, task=task, observation=observation,
                       action_dim=ckpt.action_dim, horizons=ckpt.horizons, data=spec_data,
                       obs_norm=obs_norm, action_norm=action_norm, policies=[(spec, state)],
                       kb=kb, dataset=info, images=images)


def image_parts(ckpt: LeRobotCheckpoint) -> tuple[dict[str, ImageSpec] | None,
                                                   EncoderSpec | None, dict[str, torch.Tensor]]:
    """The bundle's images, the policy's encoder spec and its whole state dict (the U-Net's,
    and the encoder's under `encoder.`); (None, None, the U-Net's) for a state-only policy."""
    if ckpt.encoder is None:
        return None, None, ckpt.state
    shape = tuple(ckpt.encoder.cfg.image_shape)
    images = {k: ImageSpec(shape=shape, normalizer=_concat([ckpt.norms[k]]).to_dict())
              for k in ckpt.image_keys}
    cfg = ckpt.encoder.cfg
    encoder = EncoderSpec(cameras=list(ckpt.image_keys), resize_shape=cfg.resize_shape,
                          crop_shape=cfg.crop_shape, group_norm=cfg.group_norm,
                          num_keypoints=cfg.num_keypoints,
                          separate_encoders=ckpt.encoder.separate, before=[STATE])
    state = {**ckpt.state, **{f"{ENCODER}{k}": v for k, v in ckpt.encoder.state_dict().items()}}
    return images, encoder, state


def notes(ckpt: LeRobotCheckpoint, stats: dict | None = None) -> list[str]:
    """Where a ragdp sampler is not LeRobot's sampling step for step, and observations the
    policy sees un-normalised (LeRobot's default for ENV features: `stats`, the dataset's
    statistics, give their range)."""
    out = []
    for key in ckpt.obs_keys:
        if ckpt.norms[key].mode != "IDENTITY":
            continue
        st = (stats or {}).get(key, {})
        span = (f" (the dataset's values span [{float(np.min(st['min'])):.4g}, "
                f"{float(np.max(st['max'])):.4g}])" if "min" in st and "max" in st else "")
        out.append(f"{key} is not normalised: its processor maps its feature type to IDENTITY "
                   "(LeRobot's default for ENV features), so the network was trained on raw "
                   f"values{span}; ragdp serves it the same way. If the policy acts poorly, "
                   "retrain with normalization_mapping ENV: MIN_MAX")
    if ckpt.config["noise_scheduler_type"] == "DDIM" and ckpt.config["clip_sample"]:
        out.append(
            "LeRobot's DDIM scheduler with clip_sample steps with the network's unclipped "
            "epsilon (diffusers' use_clipped_model_output=False); ragdp's ddim uses the "
            "epsilon of the clipped x0 (use_clipped_model_output=True): the two differ where "
            "clipping is active. ragdp's ddpm is LeRobot's DDPM step for step.")
    return out


def knowledge_base(episodes, window: WindowSpec, action_norm: Normalizer, index: str = "Flat",
                   search_params: str = "") -> KnowledgeBase:
    """Windows of every episode, keyed by the z-scored observation window (ragdp's f)."""
    from ..windows import cut_all
    w = cut_all(list(zip(episodes.obs, episodes.actions)), window)
    embed = Normalizer.fit(np.concatenate(episodes.obs), "zscore")
    return KnowledgeBase.from_windows(w.obs, action_norm.normalize(w.actions).astype(np.float32),
                                      w.demo, w.step, embed, demo_names=episodes.names,
                                      index_factory=index, search_params=search_params)


def _task_name(ckpt: LeRobotCheckpoint, dataset: LeRobotDataset | None) -> str:
    """The dataset's ragdp task (written by python -m envs.to_lerobot), else its directory's
    name, else the checkpoint's."""
    if dataset is not None:
        return dataset.source_task() or dataset.root.name
    return ckpt.path.name if ckpt.path.name not in ("", ".", "pretrained_model") \
        else ckpt.path.parent.name or "lerobot"
