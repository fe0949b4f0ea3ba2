"""Write the LeRobot parity fixtures under tests/fixtures/lerobot/, with LeRobot itself.

Runs only in the separate LeRobot venv (bash scripts/lerobot_venv.sh), never in CI:

    .venv/bin/python -m envs.generate --task pusht --demos 20 --out /tmp/pusht.hdf5
    .venv-lerobot/bin/python scripts/lerobot_fixtures.py --pusht /tmp/pusht.hdf5
    PYTHONPATH=.venv-lerobot/lerobot-0.3.3 .venv-lerobot/bin/python \
        scripts/lerobot_fixtures.py --pusht /tmp/pusht.hdf5 --dataset-only

What it writes (safetensors, JSON and LeRobot's parquet only, no pickle; each file well under
1 MB):

- `pusht_v3/` (LeRobot 0.4.4) and, with --dataset-only under LeRobot 0.3.3, `pusht_v21/`: a
  LeRobotDataset written by LeRobot's own writer (codebase v3.0 / v2.1, no videos) of the first
  `--episodes` scripted-expert Push-T demonstrations: observation.state (agent position, 2),
  observation.environment_state (the T's keypoints, 16), action (2).
- `<policy>/checkpoint/`: a randomly initialised, tiny LeRobot DiffusionPolicy as written by
  its `save_pretrained` plus its pre/post-processors (normalisation statistics), in several
  configurations (CONFIGS below).
- `<policy>/reference.safetensors` + `reference.json`: what LeRobot computes for fixed inputs:
  the U-Net's output for random (sample, timestep, condition) triples; the normalised
  observation windows its preprocessor makes; `conditional_sample` from a generator shared by
  the batch rows (its normalised chunk, the chunk its postprocessor un-normalises, and the
  n_action_steps slice `generate_actions` keeps); and the actions `select_action` returns
  over two action chunks of an episode, after `torch.manual_seed(seed)` before each chunk.
- `image_policy/config.json`: the config of an image (ResNet-18) policy, without weights, for
  the converter's refusal test.
- `<image policy>/`: image policies (IMAGE_CONFIGS): the checkpoint without the ResNet-18
  trunk's weights (`weights_without_backbone.safetensors`: 11M parameters would not be a small
  fixture), which are instead set to `backbone_tensor(key, shape)` (below; the test recomputes
  them, torch.randn from a seeded CPU generator), and LeRobot's image features, global
  condition and a DDIM run for fixed inputs.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shutil
import zlib
from pathlib import Path

import h5py
import lerobot
import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION, LeRobotDataset
from safetensors.torch import save_file

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "tests" / "fixtures" / "lerobot"
DATASET = "pusht_" + CODEBASE_VERSION.replace(".0", "").replace(".", "")   # pusht_v3, pusht_v21
FPS = 10
TASK = "Push the T onto the target."

# name -> (features, DiffusionConfig options). Tiny sizes keep the weights ~100 kB.
TINY = {"down_dims": (8, 16), "kernel_size": 3, "diffusion_step_embed_dim": 8}
CONFIGS: dict[str, tuple[dict, dict]] = {
    # DDIM, epsilon, cosine betas, FiLM scale, no clipping, the ENV feature z-scored.
    "eps_cos_ddim": ({"state": 3, "env": 4, "action": 3}, dict(
        TINY, n_groups=4, n_obs_steps=2, horizon=8, n_action_steps=4,
        noise_scheduler_type="DDIM", prediction_type="epsilon", beta_schedule="squaredcos_cap_v2",
        use_film_scale_modulation=True, clip_sample=False, num_inference_steps=10,
        normalization_mapping={"VISUAL": "MEAN_STD", "STATE": "MIN_MAX", "ENV": "MEAN_STD",
                               "ACTION": "MEAN_STD"})),
    # DDPM, sample prediction, linear betas, FiLM bias only, clipping to +-1.5, one obs step,
    # n_groups 2 (the final block keeps GroupNorm(8)), ENV left un-normalised (LeRobot's default).
    "sample_linear_ddpm": ({"state": 2, "env": 3, "action": 2}, dict(
        TINY, n_groups=2, n_obs_steps=1, horizon=8, n_action_steps=8,
        noise_scheduler_type="DDPM", prediction_type="sample", beta_schedule="linear",
        beta_start=0.0002, beta_end=0.03, use_film_scale_modulation=False, clip_sample=True,
        clip_sample_range=1.5, num_inference_steps=20)),
    # LeRobot's defaults (DDPM, 100 steps, epsilon, cosine, clipping) on the Push-T dataset's
    # features and statistics: the policy the dataset's knowledge base is built for.
    "pusht_ddpm": ({"state": 2, "env": 16, "action": 2, "dataset": True}, dict(
        TINY, n_groups=8, n_obs_steps=2, horizon=16, n_action_steps=8)),
    # DDIM with epsilon prediction and clipping: LeRobot's scheduler steps with the unclipped
    # epsilon (use_clipped_model_output=False); recorded both ways (see the tests).
    "eps_cos_ddim_clip": ({"state": 2, "env": 3, "action": 2}, dict(
        TINY, n_groups=4, n_obs_steps=2, horizon=8, n_action_steps=6,
        noise_scheduler_type="DDIM", prediction_type="epsilon", clip_sample=True,
        num_inference_steps=10)),
}
# name -> (features, cameras {key: (C, H, W)}, DiffusionConfig options)
IMAGE_CONFIGS: dict[str, tuple[dict, dict, dict]] = {
    # one camera, centre crop, GroupNorm trunk, no environment state
    "image_crop": ({"state": 2, "action": 2}, {"observation.image": (3, 40, 48)}, dict(
        TINY, n_groups=4, n_obs_steps=2, horizon=8, n_action_steps=4, crop_shape=(32, 40),
        spatial_softmax_num_keypoints=8, noise_scheduler_type="DDIM", clip_sample=False,
        num_inference_steps=10)),
    # two cameras with one encoder each, resize then crop (crop_ratio), environment state
    "image_2cam_resize": ({"state": 3, "env": 2, "action": 2},
                          {"observation.images.left": (3, 36, 44),
                           "observation.images.right": (3, 36, 44)}, dict(
        TINY, n_groups=4, n_obs_steps=2, horizon=8, n_action_steps=4, resize_shape=(32, 32),
        crop_ratio=0.875, use_separate_rgb_encoder_per_camera=True,
        spatial_softmax_num_keypoints=4, noise_scheduler_type="DDIM", clip_sample=False,
        num_inference_steps=10)),
}
UNET_ROWS = 4
RUN_ROWS = 3
RUN_SEED = 1234
EPISODE_SEEDS = (7, 8)


# -- the dataset ----------------------------------------------------------------------------

def _demo_names(f: h5py.File) -> list[str]:
    names = [n for n in f["data"] if re.fullmatch(r"demo_\d+", n)]
    return sorted(names, key=lambda n: int(n.split("_")[1]))


def write_dataset(hdf5: Path, episodes: int) -> Path:
    root = OUT / DATASET
    shutil.rmtree(root, ignore_errors=True)
    with h5py.File(hdf5, "r") as f:
        names = _demo_names(f)[:episodes]
        first = f["data"][names[0]]
        features = {
            "observation.state": {"dtype": "float32", "shape": (first["obs/agent_pos"].shape[1],),
                                  "names": None},
            "observation.environment_state": {
                "dtype": "float32", "shape": (first["obs/environment_state"].shape[1],),
                "names": None},
            "action": {"dtype": "float32", "shape": (first["actions"].shape[1],), "names": None},
        }
        ds = LeRobotDataset.create(repo_id="ragdp/pusht_scripted", fps=FPS, features=features,
                                   root=root, robot_type="pusht", use_videos=False)
        for name in names:
            demo = f["data"][name]
            state = demo["obs/agent_pos"][()].astype(np.float32)
            env = demo["obs/environment_state"][()].astype(np.float32)
            act = demo["actions"][()].astype(np.float32)
            for i in range(len(act)):
                frame = {"observation.state": state[i], "observation.environment_state": env[i],
                         "action": act[i]}
                if CODEBASE_VERSION == "v2.1":
                    ds.add_frame(frame, task=TASK)
                else:
                    ds.add_frame({**frame, "task": TASK})
            ds.save_episode()
        if hasattr(ds, "finalize"):
            ds.finalize()
    for junk in root.rglob("*"):
        if junk.is_dir() and junk.name == "images":
            shutil.rmtree(junk)
    return root


def dataset_stats(root: Path) -> dict[str, dict[str, torch.Tensor]]:
    meta = json.loads((root / "meta" / "stats.json").read_text())
    return {k: {s: torch.tensor(v, dtype=torch.float32) for s, v in st.items()
                if s in ("min", "max", "mean", "std")}
            for k, st in meta.items() if k in ("observation.state",
                                               "observation.environment_state", "action")}


# -- the policies ---------------------------------------------------------------------------

def synthetic_stats(dims: dict, g: torch.Generator) -> dict[str, dict[str, torch.Tensor]]:
    out = {}
    for key, name in (("observation.state", "state"), ("observation.environment_state", "env"),
                      ("action", "action")):
        d = dims[name]
        lo = torch.randn(d, generator=g) * 2 - 1
        span = torch.rand(d, generator=g) * 3 + 0.5
        out[key] = {"min": lo, "max": lo + span, "mean": lo + span / 2,
                    "std": span / 4 + 0.05 * torch.rand(d, generator=g)}
    return out


def make_policy(dims: dict, options: dict):
    from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    options = dict(options)
    if "normalization_mapping" in options:
        options["normalization_mapping"] = {k: NormalizationMode(v) for k, v in
                                            options["normalization_mapping"].items()}
    cfg = DiffusionConfig(
        input_features={
            "observation.state": PolicyFeature(FeatureType.STATE, (dims["state"],)),
            "observation.environment_state": PolicyFeature(FeatureType.ENV, (dims["env"],))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (dims["action"],))},
        device="cpu", **options)
    return DiffusionPolicy(cfg).eval(), cfg


def raw_episode(stats: dict, steps: int, g: torch.Generator) -> dict[str, torch.Tensor]:
    """A smooth random episode of raw observations inside the statistics' ranges."""
    out = {}
    for key in ("observation.state", "observation.environment_state"):
        lo, hi = stats[key]["min"], stats[key]["max"]
        phase = torch.rand(len(lo), generator=g) * 6.28
        t = torch.arange(steps, dtype=torch.float32)[:, None]
        out[key] = lo + (hi - lo) * (0.5 + 0.45 * torch.sin(0.3 * t + phase))
    return out


@torch.no_grad()
def record(name: str, dims: dict, options: dict, stats: dict, g: torch.Generator) -> None:
    from lerobot.policies.diffusion.processor_diffusion import (
        make_diffusion_pre_post_processors,
    )

    torch.manual_seed(zlib.crc32(name.encode()))
    policy, cfg = make_policy(dims, options)
    # randomly initialised, but not a trivial network: perturb every parameter
    for p in policy.parameters():
        p.add_(0.3 * torch.randn(p.shape, generator=g))
    pre, post = make_diffusion_pre_post_processors(cfg, stats)
    base = OUT / name
    shutil.rmtree(base, ignore_errors=True)
    ckpt = base / "checkpoint"
    policy.save_pretrained(ckpt)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)
    model = policy.diffusion
    To, H, A = cfg.n_obs_steps, cfg.horizon, dims["action"]
    cond_dim = To * (dims["state"] + dims["env"])
    arrays: dict[str, torch.Tensor] = {}

    # 1. the U-Net alone
    arrays["unet.sample"] = torch.randn((UNET_ROWS, H, A), generator=g)
    arrays["unet.timestep"] = torch.randint(0, cfg.num_train_timesteps, (UNET_ROWS,),
                                            generator=g)
    arrays["unet.cond"] = torch.randn((UNET_ROWS, cond_dim), generator=g)
    arrays["unet.out"] = model.unet(arrays["unet.sample"], arrays["unet.timestep"],
                                    global_cond=arrays["unet.cond"])

    # 2. conditional_sample from one generator shared by the batch rows
    episode = raw_episode(stats, 2 * cfg.n_action_steps + To, g)
    windows = {k: torch.stack([v[i:i + To] for i in range(RUN_ROWS)]) for k, v in episode.items()}
    normed = pre({k: v for k, v in windows.items()})
    arrays["run.obs.state"] = windows["observation.state"]
    arrays["run.obs.env"] = windows["observation.environment_state"]
    arrays["run.norm.state"] = normed["observation.state"]
    arrays["run.norm.env"] = normed["observation.environment_state"]
    batch = {"observation.state": normed["observation.state"],
             "observation.environment_state": normed["observation.environment_state"]}
    global_cond = model._prepare_global_conditioning(batch)
    arrays["run.global_cond"] = global_cond
    gen = torch.Generator().manual_seed(RUN_SEED)
    arrays["run.noise"] = torch.randn((RUN_ROWS, H, A), generator=torch.Generator()
                                      .manual_seed(RUN_SEED))
    chunk = model.conditional_sample(RUN_ROWS, global_cond=global_cond, generator=gen)
    arrays["run.chunk_normalized"] = chunk
    arrays["run.chunk"] = post(chunk)
    start = To - 1
    arrays["run.executed"] = arrays["run.chunk"][:, start:start + cfg.n_action_steps]
    if cfg.noise_scheduler_type == "DDIM" and cfg.clip_sample:
        # the same run stepping with the clipped model output (the other DDIM variant)
        sched = model.noise_scheduler
        sched.set_timesteps(model.num_inference_steps)
        x = torch.randn((RUN_ROWS, H, A), generator=torch.Generator().manual_seed(RUN_SEED))
        for t in sched.timesteps:
            out = model.unet(x, torch.full((RUN_ROWS,), t, dtype=torch.long),
                             global_cond=global_cond)
            x = sched.step(out, t, x, use_clipped_model_output=True).prev_sample
        arrays["run.chunk_normalized_clipped_eps"] = x

    # 3. select_action over two chunks of an episode (LeRobot's queues), global RNG seeded
    policy.reset()
    executed, frames = [], []
    for i in range(2 * cfg.n_action_steps):
        if i % cfg.n_action_steps == 0:
            torch.manual_seed(EPISODE_SEEDS[i // cfg.n_action_steps])
        obs = {k: v[i][None] for k, v in episode.items()}
        frames.append(torch.cat([obs["observation.state"][0],
                                 obs["observation.environment_state"][0]]))
        action = post(policy.select_action(pre(obs)))
        executed.append(action[0])
    arrays["episode.frames"] = torch.stack(frames)
    arrays["episode.actions"] = torch.stack(executed)

    base.mkdir(parents=True, exist_ok=True)
    save_file({k: v.clone().contiguous().float() if v.is_floating_point()
               else v.clone().contiguous()
               for k, v in arrays.items()}, str(base / "reference.safetensors"))
    meta = {"lerobot": lerobot.__version__, "torch": torch.__version__,
            "scheduler": cfg.noise_scheduler_type,
            "num_inference_steps": model.num_inference_steps,
            "run_seed": RUN_SEED, "episode_seeds": list(EPISODE_SEEDS),
            "n_obs_steps": To, "horizon": H, "n_action_steps": cfg.n_action_steps,
            "dims": {k: v for k, v in dims.items() if k != "dataset"},
            "notes": "run.*: DiffusionModel.conditional_sample(B, global_cond, generator="
                     "torch.Generator().manual_seed(run_seed)); episode.*: select_action on "
                     "frames 0.., torch.manual_seed(episode_seeds[c]) before chunk c."}
    (base / "reference.json").write_text(json.dumps(meta, indent=1))


def backbone_tensor(key: str, shape: tuple[int, ...]) -> torch.Tensor:
    """The fixtures' ResNet-18 trunk parameters: He-scaled normal convolutions, GroupNorm
    scales near 1 and biases near 0, from a CPU generator seeded with crc32(key)."""
    g = torch.Generator().manual_seed(zlib.crc32(key.encode()))
    x = torch.randn(shape, generator=g)
    if len(shape) == 4:
        return x * math.sqrt(2.0 / (shape[1] * shape[2] * shape[3]))
    return 1 + 0.1 * x if key.endswith(".weight") else 0.1 * x


@torch.no_grad()
def record_image(name: str, dims: dict, cameras: dict, options: dict,
                 g: torch.Generator) -> None:
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.diffusion.processor_diffusion import (
        make_diffusion_pre_post_processors,
    )

    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (dims["state"],))}
    inputs.update({k: PolicyFeature(FeatureType.VISUAL, shape) for k, shape in cameras.items()})
    if "env" in dims:
        inputs["observation.environment_state"] = PolicyFeature(FeatureType.ENV, (dims["env"],))
    cfg = DiffusionConfig(input_features=inputs, device="cpu",
                          output_features={"action": PolicyFeature(FeatureType.ACTION,
                                                                   (dims["action"],))},
                          **options)
    torch.manual_seed(zlib.crc32(name.encode()))
    policy = DiffusionPolicy(cfg).eval()
    for key, p in policy.state_dict(keep_vars=True).items():
        if ".backbone." in key:
            p.copy_(backbone_tensor(key, tuple(p.shape)))
        elif p.is_floating_point() and "pos_grid" not in key:
            p.add_(0.3 * torch.randn(p.shape, generator=g))
    stats = synthetic_stats({"env": 1, **dims}, g)
    for k, (c, _, _) in cameras.items():
        stats[k] = {"mean": 0.4 + 0.2 * torch.rand(c, 1, 1, generator=g),
                    "std": 0.2 + 0.1 * torch.rand(c, 1, 1, generator=g)}
    pre, post = make_diffusion_pre_post_processors(cfg, stats)
    base = OUT / name
    shutil.rmtree(base, ignore_errors=True)
    ckpt = base / "checkpoint"
    policy.save_pretrained(ckpt)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)
    from safetensors.torch import load_file
    weights = load_file(str(ckpt / "model.safetensors"))
    (ckpt / "model.safetensors").unlink()
    save_file({k: v for k, v in weights.items() if ".backbone." not in k},
              str(base / "weights_without_backbone.safetensors"))

    model, To = policy.diffusion, cfg.n_obs_steps
    B = RUN_ROWS
    raw = {"observation.state": torch.rand((B, To, dims["state"]), generator=g) * 2 - 0.5}
    if "env" in dims:
        raw["observation.environment_state"] = torch.rand((B, To, dims["env"]), generator=g)
    for k, shape in cameras.items():
        raw[k] = torch.rand((B, To, *shape), generator=g)
    normed = pre(dict(raw))
    batch = {"observation.state": normed["observation.state"],
             "observation.images": torch.stack([normed[k] for k in cameras], dim=-4)}
    if "env" in dims:
        batch["observation.environment_state"] = normed["observation.environment_state"]
    arrays = {f"raw.{k}": v for k, v in raw.items()}
    arrays.update({f"norm.{k}": v for k, v in normed.items() if k in raw})
    flat = batch["observation.images"].reshape(-1, *next(iter(cameras.values())))
    encoders = model.rgb_encoder if isinstance(model.rgb_encoder, torch.nn.ModuleList) \
        else [model.rgb_encoder]
    arrays["features.first_encoder"] = encoders[0](flat)
    arrays["run.global_cond"] = model._prepare_global_conditioning(batch)
    arrays["run.chunk_normalized"] = model.conditional_sample(
        B, global_cond=arrays["run.global_cond"],
        generator=torch.Generator().manual_seed(RUN_SEED))
    arrays["run.chunk"] = post(arrays["run.chunk_normalized"])
    save_file({k: v.clone().contiguous().float() for k, v in arrays.items()},
              str(base / "reference.safetensors"))
    meta = {"lerobot": lerobot.__version__, "torch": torch.__version__,
            "scheduler": cfg.noise_scheduler_type,
            "num_inference_steps": model.num_inference_steps, "run_seed": RUN_SEED,
            "cameras": list(cameras), "backbone": "backbone_tensor(key, shape) in "
            "scripts/lerobot_fixtures.py: randn(shape, generator=manual_seed(crc32(key))) x "
            "sqrt(2 / fan_in) for convolutions, 1 + 0.1 randn for norm weights, 0.1 randn "
            "for norm biases; key as in LeRobot's state dict"}
    (base / "reference.json").write_text(json.dumps(meta, indent=1))


def write_image_config() -> None:
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    cfg = DiffusionConfig(
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (2,)),
                        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 96, 96))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
        crop_shape=(84, 84), device="cpu")
    d = OUT / "image_policy"
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir(parents=True)
    cfg._save_pretrained(d)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pusht", type=Path, required=True, help="robomimic-layout Push-T demos")
    ap.add_argument("--episodes", type=int, default=12)
    ap.add_argument("--dataset-only", action="store_true",
                    help="write only the dataset (with LeRobot 0.3.3: the v2.1 layout)")
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    root = write_dataset(args.pusht, args.episodes)
    print("wrote", root, "with LeRobot", lerobot.__version__, CODEBASE_VERSION)
    if args.dataset_only:
        return
    g = torch.Generator().manual_seed(0)
    for name, (dims, options) in CONFIGS.items():
        stats = dataset_stats(root) if dims.get("dataset") else synthetic_stats(dims, g)
        record(name, dims, options, stats, g)
        print("wrote", OUT / name)
    write_image_config()
    for name, (dims, cameras, options) in IMAGE_CONFIGS.items():
        record_image(name, dims, cameras, options, g)
        print("wrote", OUT / name)
    for f in sorted(OUT.rglob("*")):
        if f.is_file() and f.stat().st_size > 1 << 20:
            raise SystemExit(f"{f} is over 1 MB")


if __name__ == "__main__":
    main()
