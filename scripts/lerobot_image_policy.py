"""A LeRobot image DiffusionPolicy of LeRobot's default size, and what LeRobot executes with it.

Runs in the LeRobot venv (bash scripts/lerobot_venv.sh), never in CI (the checkpoint is 1 GB):

    .venv-lerobot/bin/python scripts/lerobot_image_policy.py /dev/shm/img [--checkpoint-only]

writes OUT/ckpt (Push-T image features: observation.state 2 + observation.image 3x96x96, crop
84x84, ResNet-18 with GroupNorm, U-Net 512/1024/2048; randomly initialised by LeRobot, the
dataset's state / action statistics, image mean 0.5 / std 0.25) and OUT/lerobot_ref.safetensors:
the 8 actions `select_action` executes for one (state, image) frame after torch.manual_seed(7),
at 100 and 10 DDPM steps, with the time it took (1 torch thread). scripts/image_policy_latency.py
compares ragdp's converted policy with them and measures it. With --checkpoint-only it writes the
checkpoint alone (what bench.runtime_large needs; no 100-step reference run).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.diffusion.processor_diffusion import make_diffusion_pre_post_processors
from safetensors.torch import save_file

ROOT = Path(__file__).resolve().parents[1]
SEED = 7


def main() -> None:
    out = Path(sys.argv[1])
    only = "--checkpoint-only" in sys.argv[2:]
    torch.set_num_threads(1)
    raw = json.loads((ROOT / "tests/fixtures/lerobot/pusht_v3/meta/stats.json").read_text())
    stats = {k: {s: torch.tensor(v) for s, v in raw[k].items() if s in ("min", "max", "mean",
                                                                          "std")}
             for k in ("observation.state", "action")}
    stats["observation.image"] = {"mean": torch.full((3, 1, 1), 0.5),
                                  "std": torch.full((3, 1, 1), 0.25)}
    cfg = DiffusionConfig(device="cpu", crop_shape=(84, 84), input_features={
        "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 96, 96))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))})
    pre, post = make_diffusion_pre_post_processors(cfg, stats)
    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg).eval()
    print(f"{sum(p.numel() for p in policy.parameters()) / 1e6:.1f}M parameters")
    for part in (policy, pre, post):
        part.save_pretrained(out / "ckpt")
    if only:
        return
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (3, 96, 96), dtype=np.uint8)
    state = np.array([250.0, 300.0], np.float32)
    obs = {"observation.state": torch.from_numpy(state)[None],
           "observation.image": (torch.from_numpy(image).float() / 255)[None]}
    ref = {"image": torch.from_numpy(image), "state": torch.from_numpy(state)}
    for steps in (100, 10):
        policy.diffusion.num_inference_steps = steps
        policy.reset()
        torch.manual_seed(SEED)
        t = time.perf_counter()
        with torch.no_grad():
            actions = [post(policy.select_action(pre(dict(obs))))[0]
                       for _ in range(cfg.n_action_steps)]
        print(f"LeRobot select_action, {steps} DDPM steps: {time.perf_counter() - t:.2f} s "
              "(the first call computes the chunk)")
        ref[f"actions_{steps}"] = torch.stack(actions)
    save_file(ref, str(out / "lerobot_ref.safetensors"))


if __name__ == "__main__":
    main()
