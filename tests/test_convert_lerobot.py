"""`python -m ragdp.convert lerobot`: LeRobot DiffusionPolicy checkpoints become ragdp bundles
whose network, normalisation, sampling and executed actions are LeRobot's own.

The references are computed by LeRobot 0.4.4 itself (scripts/lerobot_fixtures.py, run in the
separate LeRobot venv) and committed under tests/fixtures/lerobot/: randomly initialised tiny
policies, their saved directories and LeRobot's outputs for fixed inputs and seeds. LeRobot is
not installed here; nothing below imports it.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from ragdp.bundle import load_bundle
from ragdp.convert import ConversionError, convert
from ragdp.sampling import PARTIAL_DEFAULTS, make_plan, run_plan

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = Path(__file__).parent / "fixtures" / "lerobot"
DATASET = FIXTURES / "pusht_v3"
POLICIES = ["eps_cos_ddim", "sample_linear_ddpm", "pusht_ddpm", "eps_cos_ddim_clip"]
# Runs whose scheduler ragdp's sampler of the same name reproduces step for step.
EXACT = ["eps_cos_ddim", "sample_linear_ddpm", "pusht_ddpm"]


def reference(name: str) -> tuple[dict[str, torch.Tensor], dict]:
    return (load_file(str(FIXTURES / name / "reference.safetensors")),
            json.loads((FIXTURES / name / "reference.json").read_text()))


@pytest.fixture(scope="module")
def bundles(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("converted")
    out = {}
    for name in POLICIES:
        data = DATASET if name == "pusht_ddpm" else None
        out[name] = convert(FIXTURES / name / "checkpoint", root / name, data=data)
    return out


def policy(bundles, name):
    return load_bundle(bundles[name]).policies["diffusion"]


class SharedGeneratorNoise:
    """RowNoise's call interface, drawing the whole batch from one generator as LeRobot's
    conditional_sample(batch, generator=g) does (initial sample, then one draw per DDPM step)."""

    def __init__(self, seed: int, shape: tuple[int, ...]):
        self.generator = torch.Generator().manual_seed(seed)
        self.shape = shape

    def __call__(self) -> torch.Tensor:
        return torch.randn(self.shape, generator=self.generator)


def assert_actions_close(p, got: np.ndarray, want: np.ndarray) -> None:
    """Un-normalised actions to 1e-4, or to 1e-4 of a dimension's normalised unit where that
    is larger (Push-T's actions are pixels up to ~500, where float32 itself resolves 3e-5)."""
    tol = 1e-4 * np.maximum(1.0, 1.0 / p.action_norm.scale)
    err = np.abs(got - want)
    assert (err <= tol).all(), f"max error {err.max():.3g} (tolerance {tol.min():.3g}..)"


def lerobot_plan(p):
    """The plan of the checkpoint's own scheduler (the noise model's sampler and steps; the
    bundle's default request is ragdp-warm where it has a knowledge base)."""
    cfg = p.noise_model.cfg
    return p.plan(sampler=cfg.default_sampler, num_steps=cfg.default_steps)


def run_like_lerobot(p, ref, meta) -> torch.Tensor:
    """ragdp's run of the checkpoint's own scheduler, from LeRobot's conditioning and noise."""
    plan = lerobot_plan(p)
    cond = ref["run.global_cond"]
    noise = SharedGeneratorNoise(meta["run_seed"], (len(cond), p.horizons.horizon, p.action_dim))
    with torch.inference_mode():
        return run_plan(plan, p.noise_model, p.noise_model.denoiser(p.net, cond), noise).x


@pytest.mark.parametrize("name", POLICIES)
def test_unet_matches_lerobot(bundles, name):
    ref, _ = reference(name)
    p = policy(bundles, name)
    with torch.inference_mode():
        out = p.net(ref["unet.sample"], ref["unet.timestep"].float(), ref["unet.cond"])
    torch.testing.assert_close(out, ref["unet.out"], rtol=0, atol=1e-5)


@pytest.mark.parametrize("name", POLICIES)
def test_observation_normalisation_and_conditioning_match_lerobot(bundles, name):
    ref, _ = reference(name)
    p = policy(bundles, name)
    obs = torch.cat([ref["run.obs.state"], ref["run.obs.env"]], dim=-1).numpy()
    normed = p.obs_norm.normalize(obs)
    want = torch.cat([ref["run.norm.state"], ref["run.norm.env"]], dim=-1).numpy()
    np.testing.assert_allclose(normed, want, rtol=0, atol=1e-5)
    # LeRobot's global condition: the normalised window flattened step-major, as ragdp's cond
    np.testing.assert_allclose(normed.reshape(len(obs), -1), ref["run.global_cond"].numpy(),
                               rtol=0, atol=1e-5)


@pytest.mark.parametrize("name", EXACT)
def test_full_sampling_run_matches_lerobot(bundles, name):
    """DDIM / DDPM from the same initial noise (and, for DDPM, the same step noise): the
    normalised chunk, the un-normalised chunk and the executed slice are LeRobot's."""
    ref, meta = reference(name)
    p = policy(bundles, name)
    assert p.noise_model.cfg.default_sampler == meta["scheduler"].lower()
    assert p.noise_model.cfg.default_steps == meta["num_inference_steps"]
    x = run_like_lerobot(p, ref, meta)
    torch.testing.assert_close(x, ref["run.chunk_normalized"], rtol=0, atol=1e-4)
    chunk = p.action_norm.unnormalize(x.numpy())
    assert_actions_close(p, chunk, ref["run.chunk"].numpy())
    assert_actions_close(p, chunk[:, p.horizons.window.action_slice], ref["run.executed"].numpy())


@pytest.mark.parametrize("name", EXACT)
def test_policy_act_executes_lerobots_actions(bundles, name):
    """Policy.act (the server's call) with seed s gives the n_action_steps actions LeRobot's
    select_action executed after torch.manual_seed(s), over two chunks of an episode (the first
    window is the first frame repeated, as LeRobot's queue fills it)."""
    ref, meta = reference(name)
    p = policy(bundles, name)
    frames, executed = ref["episode.frames"].numpy(), ref["episode.actions"].numpy()
    To, Ta = p.horizons.n_obs_steps, p.horizons.n_action_steps
    plan = lerobot_plan(p)
    for c, seed in enumerate(meta["episode_seeds"]):
        start = c * Ta
        window = frames[[max(j, 0) for j in range(start - To + 1, start + 1)]]
        result = p.act(window[None], plan, [seed])
        assert_actions_close(p, result.actions[0], executed[start:start + Ta])


def test_ddim_with_clipping_steps_with_the_clipped_epsilon(bundles):
    """LeRobot's DDIM with clip_sample steps with the network's unclipped epsilon; ragdp's
    ddim (Euler in sigma space) with the epsilon of the clipped x0, which is diffusers' DDIM
    with use_clipped_model_output=True, recorded from LeRobot's own scheduler. The converter
    says so in the bundle."""
    ref, meta = reference("eps_cos_ddim_clip")
    p = policy(bundles, "eps_cos_ddim_clip")
    x = run_like_lerobot(p, ref, meta)
    torch.testing.assert_close(x, ref["run.chunk_normalized_clipped_eps"], rtol=0, atol=1e-4)
    assert (x - ref["run.chunk_normalized"]).abs().max() > 1e-2
    notes = p.spec.provenance["notes"]
    assert any("use_clipped_model_output" in n for n in notes)
    exact = policy(bundles, "eps_cos_ddim")
    assert exact.spec.provenance["notes"] == []


def test_converted_bundle_serves_every_vp_sampler_and_retrieval(bundles):
    p = policy(bundles, "pusht_ddpm")
    assert {"ddpm", "ddim", "dpmpp", "ragdp-vp", "ragdp-warm"} <= set(p.samplers)
    ref, _ = reference("pusht_ddpm")
    window = ref["episode.frames"].numpy()[:2][None]
    for sampler, steps, leap in [("ddpm", 10, None), ("ddim", 10, None), ("dpmpp", 5, None),
                                 ("ragdp-vp", 20, 0.75)]:
        r = p.act(window, p.plan(sampler=sampler, num_steps=steps, leap_ratio=leap), [0])
        assert r.actions.shape == (1, 8, 2) and np.isfinite(r.actions).all()
        assert r.nfe == (5 if sampler == "ragdp-vp" else steps)
    assert r.retrieval    # ragdp-vp started from a retrieved chunk


def test_default_request_is_ragdp_warm_with_a_knowledge_base(bundles):
    """With a knowledge base the default request is ragdp-warm at the VP defaults of this
    code (PARTIAL_DEFAULTS["vp"]), the leap samplers a leap ratio of 0.9 (10 of LeRobot's 100
    steps, not all 100); without one, the checkpoint's own scheduler, and the provenance says
    why."""
    p = policy(bundles, "pusht_ddpm")
    steps, sigma = PARTIAL_DEFAULTS["vp"]
    d = p.spec.defaults
    assert (d.sampler, d.num_steps, d.start_sigma) == ("ragdp-warm", steps,
                                                       min(sigma, p.noise_model.sigma_max))
    assert p.plan().expected_nfe == steps and p.plan().warm
    assert p.plan(sampler="ragdp-vp").expected_nfe == 10
    assert p.plan(sampler="ragdp-ve").expected_nfe == 10
    assert "PARTIAL_DEFAULTS" in p.spec.provenance["default_request"]
    ref, _ = reference("pusht_ddpm")
    window = ref["episode.frames"].numpy()[:2][None]
    r = p.act(window, p.plan(), [0])
    assert r.nfe == steps and r.retrieval and np.isfinite(r.actions).all()
    plain = policy(bundles, "eps_cos_ddim")
    assert (plain.spec.defaults.sampler, plain.spec.defaults.num_steps) == ("ddim", 10)
    assert "without a knowledge base" in plain.spec.provenance["default_request"]


def test_cli_says_what_the_default_request_is_and_why(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "ragdp.convert", "lerobot", "--checkpoint",
                           str(FIXTURES / "eps_cos_ddim" / "checkpoint"), "--out",
                           str(tmp_path / "b")], check=False, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "default request: ddim at 10 steps" in proc.stderr
    assert "convert with --data" in proc.stderr
    # a task outside ragdp's registry converts, with a note that client.rollout won't find it
    assert "'checkpoint', which is none of ragdp's tasks" in proc.stderr
    assert json.loads(proc.stderr.strip().splitlines()[-1])["default_nfe"] == 10


def test_a_registered_task_checks_the_features_and_records_the_mapping(tmp_path):
    """--task pusht: the policy's observation.state / observation.environment_state are
    Push-T's agent_pos / environment_state (envs.tasks' one mapping); --task square_ph, whose
    features are 9 + 14 values, is refused before anything is written."""
    ckpt = FIXTURES / "pusht_ddpm" / "checkpoint"
    p = load_bundle(convert(ckpt, tmp_path / "b", task="pusht")).policies["diffusion"]
    assert p.task == "pusht"
    assert p.spec.provenance["task_features"] == {
        "observation.state": ["agent_pos"], "observation.environment_state": ["environment_state"]}
    with pytest.raises(ConversionError, match="task 'square_ph' provides"):
        convert(ckpt, tmp_path / "c", task="square_ph")
    assert not (tmp_path / "c").exists()


def test_an_unnormalised_environment_state_is_noted(bundles):
    """LeRobot's default mapping leaves ENV features raw (sample_linear_ddpm keeps it): the
    bundle serves them raw too, and says so."""
    notes = policy(bundles, "sample_linear_ddpm").spec.provenance["notes"]
    assert any(n.startswith("observation.environment_state is not normalised") for n in notes)
    assert not any("is not normalised" in n
                   for n in policy(bundles, "eps_cos_ddim").spec.provenance["notes"])


def test_cli_converts_and_loads(tmp_path):
    out = tmp_path / "bundle"
    proc = subprocess.run([sys.executable, "-m", "ragdp.convert", "lerobot", "--checkpoint",
                           str(FIXTURES / "pusht_ddpm" / "checkpoint"), "--out", str(out),
                           "--data", str(DATASET), "--task", "pusht_lerobot"],
                          check=False, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    b = load_bundle(out)
    assert b.manifest.task == "pusht_lerobot"
    assert b.manifest.observation.keys == ["observation.state", "observation.environment_state"]
    assert len(b.kb) > 0 and b.manifest.kb_sources[0]["sha256"]


# -- refused checkpoints -----------------------------------------------------------------------

def _copy(tmp_path: Path, name: str = "eps_cos_ddim") -> Path:
    dst = tmp_path / "ckpt"
    shutil.copytree(FIXTURES / name / "checkpoint", dst)
    return dst


def _edit_config(path: Path, **changes) -> None:
    cfg = json.loads((path / "config.json").read_text())
    for k, v in changes.items():
        if v is None:
            cfg.pop(k)
        else:
            cfg[k] = v
    (path / "config.json").write_text(json.dumps(cfg))


@pytest.mark.parametrize("change, message", [
    ({"type": "act"}, "policy type 'act'"),
    ({"noise_net": "transformer"}, "option 'noise_net' is unknown"),
    ({"noise_scheduler_type": "PNDM"}, "noise_scheduler_type 'PNDM'"),
    ({"beta_schedule": "sigmoid"}, "beta_schedule 'sigmoid'"),
    ({"prediction_type": "v_prediction"}, "prediction_type 'v_prediction'"),
    ({"horizon": 6}, "horizon 6 is not a multiple"),
    ({"n_action_steps": 8}, "n_action_steps 8"),
])
def test_unsupported_options_are_refused_by_name(tmp_path, change, message):
    ckpt = _copy(tmp_path)
    _edit_config(ckpt, **change)
    with pytest.raises(ConversionError, match=message):
        convert(ckpt, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_a_missing_feature_is_refused(tmp_path):
    ckpt = _copy(tmp_path)
    cfg = json.loads((ckpt / "config.json").read_text())
    del cfg["input_features"]["observation.environment_state"]
    (ckpt / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ConversionError, match="observation.environment_state"):
        convert(ckpt, tmp_path / "out")


def test_an_image_policy_without_weights_is_refused_naming_the_file(tmp_path):
    with pytest.raises(ConversionError, match="model.safetensors is missing"):
        convert(FIXTURES / "image_policy", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_missing_statistics_are_refused_unless_the_dataset_gives_them(tmp_path):
    ckpt = _copy(tmp_path, "pusht_ddpm")
    for f in ckpt.glob("policy_*processor*"):
        f.unlink()
    with pytest.raises(ConversionError, match="pass --data") as e:
        convert(ckpt, tmp_path / "out")
    # the message names what lerobot-train writes and save_pretrained alone does not
    for name in ("policy_preprocessor.json", "policy_postprocessor.json",
                 "policy_preprocessor_step_*_normalizer_processor.safetensors",
                 "make_diffusion_pre_post_processors"):
        assert name in str(e.value)
    # the dataset's meta/stats.json are the statistics LeRobot's processors were made from
    with_stats = convert(ckpt, tmp_path / "out", data=DATASET)
    ref, _ = reference("pusht_ddpm")
    p = load_bundle(with_stats).policies["diffusion"]
    obs = torch.cat([ref["run.obs.state"], ref["run.obs.env"]], dim=-1).numpy()
    want = torch.cat([ref["run.norm.state"], ref["run.norm.env"]], dim=-1).numpy()
    np.testing.assert_allclose(p.obs_norm.normalize(obs), want, rtol=0, atol=1e-5)


def test_statistics_missing_for_a_normalised_feature_are_refused(tmp_path):
    ckpt = _copy(tmp_path)
    step = ckpt / "policy_preprocessor_step_3_normalizer_processor.safetensors"
    stats = {k: v for k, v in load_file(str(step)).items()
             if not k.startswith("observation.state.")}
    save_file(stats, str(step))
    with pytest.raises(ConversionError, match="'observation.state' is normalised with MIN_MAX"):
        convert(ckpt, tmp_path / "out")


def test_weights_that_do_not_fit_are_refused(tmp_path):
    ckpt = _copy(tmp_path)
    weights = load_file(str(ckpt / "model.safetensors"))
    weights.pop("diffusion.unet.mid_modules.1.conv2.block.0.weight")
    save_file(weights, str(ckpt / "model.safetensors"))
    with pytest.raises(ConversionError, match="do not fit the network"):
        convert(ckpt, tmp_path / "out")


def test_cli_reports_a_refusal_with_exit_status_2(tmp_path):
    ckpt = _copy(tmp_path)
    _edit_config(ckpt, noise_scheduler_type="PNDM")
    proc = subprocess.run([sys.executable, "-m", "ragdp.convert", "lerobot", "--checkpoint",
                           str(ckpt), "--out", str(tmp_path / "out")],
                          check=False, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "error:" in proc.stderr and "noise_scheduler_type 'PNDM'" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt"]    # no staging directory left


# -- image policies: LeRobot's DiffusionRgbEncoder in ragdp.vision ------------------------------

IMAGE_POLICIES = ["image_crop", "image_2cam_resize"]


def backbone_tensor(key: str, shape: tuple[int, ...]) -> torch.Tensor:
    """The fixtures' ResNet-18 trunk weights (scripts/lerobot_fixtures.py, same formula)."""
    import math
    import zlib
    g = torch.Generator().manual_seed(zlib.crc32(key.encode()))
    x = torch.randn(shape, generator=g)
    if len(shape) == 4:
        return x * math.sqrt(2.0 / (shape[1] * shape[2] * shape[3]))
    return 1 + 0.1 * x if key.endswith(".weight") else 0.1 * x


def image_checkpoint(tmp_path: Path, name: str) -> Path:
    """The fixture's checkpoint with its ResNet-18 trunk weights put back."""
    from ragdp.vision import conditioning_from_lerobot_config
    ckpt = tmp_path / name
    shutil.copytree(FIXTURES / name / "checkpoint", ckpt)
    weights = load_file(str(FIXTURES / name / "weights_without_backbone.safetensors"))
    config = json.loads((ckpt / "config.json").read_text())
    for key, value in conditioning_from_lerobot_config(config).state_dict().items():
        if ".backbone." in key:
            weights[f"diffusion.{key}"] = backbone_tensor(f"diffusion.{key}", tuple(value.shape))
    save_file(weights, str(ckpt / "model.safetensors"))
    return ckpt


@pytest.mark.parametrize("name", IMAGE_POLICIES)
def test_image_encoder_and_conditioning_match_lerobot(tmp_path, name):
    from ragdp.convert.lerobot import read_checkpoint
    from ragdp.vision import from_lerobot
    ref, meta = reference(name)
    ckpt = read_checkpoint(image_checkpoint(tmp_path, name), allow_images=True)
    assert ckpt.image_keys == meta["cameras"]
    cond_net = from_lerobot(ckpt.raw_config, ckpt.weights)
    norm = {}
    for key in ["observation.state", "observation.environment_state", *ckpt.image_keys]:
        if f"raw.{key}" not in ref:
            continue
        n = ckpt.norms[key]
        shape = (-1, 1, 1) if key in ckpt.image_keys else (-1,)
        offset, scale = (torch.as_tensor(v).reshape(shape) for v in (n.offset, n.scale))
        norm[key] = (ref[f"raw.{key}"] - offset) * scale
        torch.testing.assert_close(norm[key], ref[f"norm.{key}"], rtol=0, atol=1e-5)
    images = torch.stack([norm[k] for k in ckpt.image_keys], dim=2)
    with torch.inference_mode():
        first = cond_net.rgb_encoder[0] if cond_net.separate else cond_net.rgb_encoder
        features = first(images.reshape(-1, *images.shape[3:]))
        cond = cond_net(norm["observation.state"], images,
                        norm.get("observation.environment_state"))
    torch.testing.assert_close(features, ref["features.first_encoder"], rtol=0, atol=1e-5)
    torch.testing.assert_close(cond, ref["run.global_cond"], rtol=0, atol=1e-5)
    # the U-Net on that condition: LeRobot's DDIM run from the same noise
    from ragdp.noise import VPNoiseModel
    from ragdp.unet import ConditionalUnet1D
    net = ConditionalUnet1D(ckpt.unet).eval()
    net.load_state_dict(ckpt.state)
    model = VPNoiseModel(ckpt.noise)
    plan = make_plan(model, sampler=ckpt.defaults.sampler, num_steps=ckpt.defaults.num_steps)
    noise = SharedGeneratorNoise(meta["run_seed"], (len(cond), ckpt.horizons.horizon,
                                                    ckpt.action_dim))
    with torch.inference_mode():
        x = run_plan(plan, model, model.denoiser(net, cond), noise).x
    torch.testing.assert_close(x, ref["run.chunk_normalized"], rtol=0, atol=1e-4)


@pytest.fixture(scope="module")
def image_bundles(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("image_bundles")
    return {name: convert(image_checkpoint(root, name), root / f"{name}_bundle")
            for name in IMAGE_POLICIES}


def lerobot_inputs(p, ref) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The fixture's raw observation and camera windows in Policy.act's layout."""
    obs = torch.cat([ref[f"raw.{k}"] for k in p.observation.keys], dim=-1).numpy()
    return obs, {k: ref[f"raw.{k}"].numpy() for k in p.images}


@pytest.mark.parametrize("name", IMAGE_POLICIES)
def test_converted_image_policy_acts_as_lerobot(image_bundles, name):
    """The bundle's policy conditions as LeRobot does (state, camera features, environment
    state), a DDIM run from LeRobot's noise gives its chunks, and Policy.act (the server's
    call) with seed s gives the chunk LeRobot's run drew from a generator seeded s."""
    ref, meta = reference(name)
    b = load_bundle(image_bundles[name])
    p = b.policies["diffusion"]
    assert list(p.images) == meta["cameras"] == p.spec.encoder.cameras
    assert p.describe()["image_shapes"] == {k: list(ref[f"raw.{k}"].shape[2:])
                                            for k in meta["cameras"]}
    assert p.observation.keys[0] == "observation.state" and "observation.image" not in \
        p.observation.keys          # knowledge-base keys: the state features only
    obs, images = lerobot_inputs(p, ref)
    cond = p.condition(obs, images)
    torch.testing.assert_close(cond, ref["run.global_cond"], rtol=0, atol=1e-5)
    plan = p.plan()
    assert (plan.sampler, plan.num_steps) == ("ddim", meta["num_inference_steps"])
    noise = SharedGeneratorNoise(meta["run_seed"], (len(obs), p.horizons.horizon, p.action_dim))
    with torch.inference_mode():
        x = run_plan(plan, p.noise_model, p.noise_model.denoiser(p.net, cond), noise).x
    torch.testing.assert_close(x, ref["run.chunk_normalized"], rtol=0, atol=1e-4)
    assert_actions_close(p, p.action_norm.unnormalize(x.numpy()), ref["run.chunk"].numpy())
    # row 0 of LeRobot's batch drew the first sample of its generator: what seed s draws
    r = p.act(obs[:1], plan, [meta["run_seed"]], images={k: v[:1] for k, v in images.items()})
    chunk = ref["run.chunk"].numpy()[:1]
    assert_actions_close(p, r.chunks, chunk)
    assert_actions_close(p, r.actions, chunk[:, p.horizons.window.action_slice])


def test_image_policy_takes_uint8_frames_and_refuses_bad_ones(image_bundles, tmp_path):
    from ragdp.policy import ObservationError
    ref, _ = reference("image_2cam_resize")
    p = load_bundle(image_bundles["image_2cam_resize"]).policies["diffusion"]
    obs, _ = lerobot_inputs(p, ref)
    rng = np.random.default_rng(0)
    u8 = {k: rng.integers(0, 256, (len(obs), 2, *s.shape), dtype=np.uint8)
          for k, s in p.images.items()}
    as_float = {k: (v.astype(np.float32) / 255) for k, v in u8.items()}
    plan = p.plan()
    a = p.act(obs, plan, [1, 2, 3], images=u8)
    b = p.act(obs, plan, [1, 2, 3], images=as_float)
    assert np.array_equal(a.chunks, b.chunks)         # uint8 is x / 255, exactly
    c = p.act(obs[1:2], plan, [2], images={k: v[1:2] for k, v in u8.items()})
    np.testing.assert_allclose(c.chunks[0], a.chunks[1], rtol=1e-5, atol=1e-5)   # batch-free
    left = "observation.images.left"
    for bad, words in [(None, "images: required"), ({left: u8[left]}, "missing"),
                       ({**u8, "cam": u8[left]}, "unknown"),
                       ({**u8, left: u8[left][:, :, :, :8]}, "must be 2 frames of C x H x W"),
                       ({**u8, left: as_float[left] * 2}, r"in \[0, 1\]"),
                       ({**u8, left: u8[left].astype(np.int32)}, "neither uint8 nor float")]:
        with pytest.raises(ObservationError, match=words):
            p.act(obs, plan, [1, 2, 3], images=bad)
    state_only = load_bundle(convert(FIXTURES / "eps_cos_ddim" / "checkpoint",
                                     tmp_path / "state")).policies["diffusion"]
    window = reference("eps_cos_ddim")[0]["episode.frames"].numpy()[:2][None]
    with pytest.raises(ObservationError, match="observes no images"):
        state_only.act(window, state_only.plan(), [0], images={left: u8[left][:1]})


def test_image_bundle_manifest_holds_images_and_encoder(image_bundles):
    """The manifest's images (shape, per-channel normaliser) and the policy's encoder go
    together and fit the network; the encoder's weights are in the policy's safetensors
    (checked by its digest)."""
    from pydantic import ValidationError

    from ragdp.bundle import Manifest, read_manifest
    path = image_bundles["image_2cam_resize"]
    m = read_manifest(path)
    assert list(m.images) == ["observation.images.left", "observation.images.right"]
    assert m.images["observation.images.left"].shape == (3, 36, 44)
    enc = m.policies[0].encoder
    assert (enc.resize_shape, enc.crop_shape, enc.separate_encoders, enc.num_keypoints,
            enc.before) == ((32, 32), (28, 28), True, 4, ["observation.state"])
    weights = load_file(str(path / m.policies[0].weights))
    assert any(k.startswith("encoder.rgb_encoder.1.backbone.") for k in weights)
    raw = m.model_dump(mode="json")
    for change, words in [({"images": None}, "an image encoder exactly when"),
                          ({"images": {k: raw["images"][k] for k in list(raw["images"])[:1]}},
                           "are not the bundle's images")]:
        with pytest.raises(ValidationError, match=words):
            Manifest.model_validate({**raw, **change})
    spec = {**raw["policies"][0], "encoder": {**raw["policies"][0]["encoder"],
                                              "num_keypoints": 8}}
    with pytest.raises(ValidationError, match="cond_dim"):
        Manifest.model_validate({**raw, "policies": [spec]})


def test_fingerprints_cover_images_only_when_present(image_bundles):
    """A state-only manifest fingerprints as before images existed (no `images` or `encoder`
    in what is hashed); an image policy's changes with its image normaliser and encoder."""
    import hashlib

    from ragdp.bundle import policy_fingerprint, read_manifest
    from ragdp.digest import fingerprint
    m = read_manifest(ROOT / "models" / "pusht")
    d, spec = m.model_dump(mode="json"), m.policies[0].model_dump(mode="json")
    assert d["images"] is None and spec["encoder"] is None
    files = d["files"]
    old = {"weights": files[spec["weights"]], "network": spec["network"], "noise": spec["noise"],
           "knowledge_base": {k: v for k, v in sorted(files.items()) if k.startswith("kb/")},
           "normalizers": d["normalizers"], "observation": d["observation"],
           "horizons": d["horizons"], "action_dim": d["action_dim"]}
    assert policy_fingerprint(m, m.policies[0]) == \
        hashlib.sha256(json.dumps(old, sort_keys=True).encode()).hexdigest()
    im = read_manifest(image_bundles["image_crop"])
    d, spec = im.model_dump(mode="json"), im.policies[0].model_dump(mode="json")
    base = fingerprint(d, spec)
    key = "observation.image"
    scaled = {**d["images"][key], "normalizer": {**d["images"][key]["normalizer"],
                                                 "scale": [1.0, 1.0, 1.0]}}
    assert fingerprint({**d, "images": {key: scaled}}, spec) != base
    assert fingerprint(d, {**spec, "encoder": {**spec["encoder"], "crop_shape": [30, 40]}}) \
        != base


def test_cli_converts_an_image_policy_with_a_state_knowledge_base(tmp_path):
    ckpt = image_checkpoint(tmp_path, "image_crop")
    out = tmp_path / "bundle"
    proc = subprocess.run([sys.executable, "-m", "ragdp.convert", "lerobot", "--checkpoint",
                           str(ckpt), "--out", str(out), "--data", str(DATASET)],
                          check=False, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stderr.strip().splitlines()[-1])
    assert summary["image_shapes"] == {"observation.image": [3, 40, 48]}
    p = load_bundle(out).policies["diffusion"]
    assert p.kb.keys.shape[1] == p.horizons.n_obs_steps * 2     # observation.state only
    assert "ragdp-vp" in p.samplers
    ref, _ = reference("image_crop")
    obs, images = lerobot_inputs(p, ref)
    plan = p.plan(sampler="ragdp-vp", num_steps=10, leap_ratio=0.5)
    r = p.act(obs, plan, [0, 1, 2], images=images)
    assert r.retrieval[0] is not None and r.nfe == 5 and np.isfinite(r.actions).all()


def test_an_image_policy_with_another_backbone_is_refused(tmp_path):
    ckpt = image_checkpoint(tmp_path, "image_crop")
    _edit_config(ckpt, vision_backbone="resnet34")
    with pytest.raises(ConversionError, match="vision_backbone 'resnet34' is not supported"):
        convert(ckpt, tmp_path / "out")
    assert not (tmp_path / "out").exists()


# -- the noise-model and network options the conversion added ----------------------------------

def test_new_options_leave_existing_manifests_unchanged():
    from ragdp.noise import VPConfig, VPNoiseModel
    from ragdp.unet import UNetConfig
    assert set(VPNoiseModel(VPConfig()).to_dict()) == {
        "kind", "num_train_steps", "beta_schedule", "beta_start", "beta_end", "clip_sample",
        "timestep_spacing", "default_sampler", "default_steps"}
    assert "final_n_groups" not in UNetConfig(input_dim=2, cond_dim=4).to_dict()
    d = VPNoiseModel(VPConfig(prediction_type="sample", clip_sample_range=1.5)).to_dict()
    assert (d["prediction_type"], d["clip_sample_range"]) == ("sample", 1.5)


@pytest.mark.parametrize("schedule", ["linear", "scaled_linear", "squaredcos_cap_v2"])
def test_beta_schedules_match_diffusers(schedule):
    from diffusers import DDPMScheduler

    from ragdp.noise import VPConfig, VPNoiseModel
    ours = VPNoiseModel(VPConfig(beta_schedule=schedule, beta_start=2e-4, beta_end=0.03))
    ref = DDPMScheduler(num_train_timesteps=100, beta_schedule=schedule, beta_start=2e-4,
                        beta_end=0.03)
    torch.testing.assert_close(ours.alphas_cumprod.float(), ref.alphas_cumprod, rtol=1e-5,
                               atol=1e-7)
