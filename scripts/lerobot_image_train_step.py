"""Time per training step of a small LeRobot image DiffusionPolicy on Push-T's image features,
in LeRobot's venv (bash scripts/lerobot_venv.sh): does training one on this CPU fit?

    .venv-lerobot/bin/python scripts/lerobot_image_train_step.py [--threads 2] [--batch 64] \
        [--steps 5] [--out bench/results/lerobot-image-train-step.json]

The policy is LeRobot 0.4.4's DiffusionPolicy with `observation.image` (3, 96, 96) centre/random
cropped to 84 x 84 and `observation.state` (2): ResNet-18 trunk with GroupNorm (no pretrained
weights), 32 keypoints, U-Net 64 / 128 / 256 (ragdp's `cpu` preset size, as
scripts/lerobot_pusht.py trains the state policy), n_obs_steps 2, horizon 16. One step is
LeRobot's own loss (`policy.forward`), backward and AdamW on a random batch (timing does not
depend on the data). Medians over --steps steps after one warm-up step; the machine's load
average before and after goes into the JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--resize", type=int, default=None,
                    help="resize the 96 x 96 frames to N x N first (LeRobot's resize_shape)")
    ap.add_argument("--crop", type=int, default=84, help="crop to N x N (default 84)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    torch.set_num_threads(args.threads)
    load0 = os.getloadavg()
    cfg = DiffusionConfig(
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (2,)),
                        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 96, 96))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))}, device="cpu",
        n_obs_steps=2, horizon=16, n_action_steps=8, crop_shape=(args.crop, args.crop),
        resize_shape=(args.resize, args.resize) if args.resize else None,
        vision_backbone="resnet18", pretrained_backbone_weights=None, use_group_norm=True,
        spatial_softmax_num_keypoints=32, down_dims=(64, 128, 256), kernel_size=5, n_groups=8,
        diffusion_step_embed_dim=64)
    policy = DiffusionPolicy(cfg)
    policy.train()
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    B = args.batch
    batch = {"observation.state": torch.randn(B, 2, 2),
             "observation.image": torch.rand(B, 2, 3, 96, 96),
             "action": torch.randn(B, 16, 2), "action_is_pad": torch.zeros(B, 16, dtype=bool)}
    times = []
    for i in range(args.steps + 1):
        t = time.perf_counter()
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i:
            times.append(time.perf_counter() - t)
        print(f"step {i}: {time.perf_counter() - t:.2f} s", flush=True)
    times.sort()
    out = {"threads": args.threads, "batch": B, "steps": args.steps, "resize": args.resize,
           "crop": args.crop,
           "median_s_per_step": times[len(times) // 2], "min_s": times[0], "max_s": times[-1],
           "encoder_params_M": sum(p.numel() for p in policy.diffusion.rgb_encoder.parameters())
           / 1e6, "unet_params_M": sum(p.numel() for p in policy.diffusion.unet.parameters())
           / 1e6, "torch": torch.__version__, "lerobot": __import__("lerobot").__version__,
           "load_before": list(load0), "load_after": list(os.getloadavg()),
           "nice": os.nice(0)}
    print(json.dumps(out))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_suffix(".tmp")
        tmp.write_text(json.dumps(out, indent=1))
        os.replace(tmp, args.out)


if __name__ == "__main__":
    main()
