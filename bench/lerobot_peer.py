"""LeRobot's DiffusionPolicy on ragdp's `cpu`-preset network, timed per denoising step; run by
bench.runtime with the LeRobot venv's Python (scripts/lerobot_venv.sh), never imported by
ragdp. Prints one JSON object.

    .venv-lerobot/bin/python bench/lerobot_peer.py --steps 10 --calls 30 --threads 1

The network: the U-Net of ragdp's `cpu` preset on Square's layout (down dims 64-128-256,
kernel 5, 8 groups, step embedding 64, FiLM scale, T_o = 2, T_p = 16, 23 observation and 7
action dims), randomly initialised: timing does not depend on the weights. The call timed is
`policy.diffusion.generate_actions` (conditioning, DDIM loop, un-padding), at batch 1.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--calls", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    import lerobot
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    torch.set_num_threads(args.threads)
    cfg = DiffusionConfig(
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (9,)),
                        "observation.environment_state": PolicyFeature(FeatureType.ENV, (14,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))}, device="cpu",
        n_obs_steps=2, horizon=16, n_action_steps=8, down_dims=(64, 128, 256), kernel_size=5,
        n_groups=8, diffusion_step_embed_dim=64, use_film_scale_modulation=True,
        noise_scheduler_type="DDIM", num_train_timesteps=100,
        num_inference_steps=args.steps, beta_schedule="squaredcos_cap_v2")
    policy = DiffusionPolicy(cfg).eval()
    params = sum(p.numel() for p in policy.diffusion.unet.parameters())
    batch = {"observation.state": torch.zeros(1, 2, 9),
             "observation.environment_state": torch.zeros(1, 2, 14)}
    ms = []
    with torch.inference_mode():
        for i in range(args.calls + 5):
            t = time.perf_counter()
            policy.diffusion.generate_actions(batch)
            if i >= 5:
                ms.append((time.perf_counter() - t) * 1e3)
    med = statistics.median(ms)
    print(json.dumps({"lerobot": lerobot.__version__, "torch": torch.__version__,
                      "unet_parameters": params, "steps": args.steps, "calls": args.calls,
                      "median_ms_per_call": med, "median_ms_per_step": med / args.steps}))


if __name__ == "__main__":
    main()
