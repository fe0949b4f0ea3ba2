"""Write the camera-policy fixtures under tests/fixtures/lerobot/, with LeRobot itself: tiny,
randomly initialised LeRobot image DiffusionPolicies with the features of ragdp's tasks'
cameras (TaskSpec.cameras), for the end-to-end rollout tests of image policies
(tests/test_image_rollout.py). Runs only in the separate LeRobot venv, never in CI:

    bash scripts/lerobot_venv.sh
    .venv-lerobot/bin/python scripts/lerobot_camera_fixtures.py

- `image_pusht/`: Push-T's image features as LeRobot's Push-T image policy has them:
  `observation.image` (3, 96, 96), centre-cropped to 84 x 84, and `observation.state` (the
  agent position, 2); the statistics of state and action are the pusht_v3 fixture dataset's
  (pixels, 0..512), the camera's mean / std synthetic.
- `image_square/`: one robosuite camera, `observation.images.agentview` (3, 84, 84) cropped to
  76 x 76, and `observation.state` (eef position, quaternion, gripper: 9); actions in [-1, 1].

Each is a checkpoint as `save_pretrained` writes it with its pre- and post-processors, without
the ResNet-18 trunk's weights (`weights_without_backbone.safetensors`), which are
`backbone_tensor(key, shape)` of scripts/lerobot_fixtures.py (the tests put them back:
tests/test_convert_lerobot.py `image_checkpoint`). No reference outputs: parity with LeRobot is
the image_crop / image_2cam_resize fixtures' test; these only have to convert and act.
"""

from __future__ import annotations

import shutil
import sys
import zlib
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from lerobot_fixtures import OUT, TINY, backbone_tensor, dataset_stats  # noqa: E402

# name -> (state dim, action dim, cameras, DiffusionConfig options, state/action stats source)
CAMERA_CONFIGS = {
    "image_pusht": (2, 2, {"observation.image": (3, 96, 96)}, dict(
        TINY, n_groups=4, n_obs_steps=2, horizon=16, n_action_steps=8, crop_shape=(84, 84),
        spatial_softmax_num_keypoints=8, noise_scheduler_type="DDIM", clip_sample=False,
        num_inference_steps=10), "pusht_v3"),
    "image_square": (9, 7, {"observation.images.agentview": (3, 84, 84)}, dict(
        TINY, n_groups=4, n_obs_steps=2, horizon=16, n_action_steps=8, crop_shape=(76, 76),
        spatial_softmax_num_keypoints=8, noise_scheduler_type="DDIM", clip_sample=False,
        num_inference_steps=10), None),
}


@torch.no_grad()
def write(name: str, state: int, action: int, cameras: dict, options: dict,
          source: str | None) -> Path:
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.diffusion.processor_diffusion import (
        make_diffusion_pre_post_processors,
    )

    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (state,))}
    inputs.update({k: PolicyFeature(FeatureType.VISUAL, shape) for k, shape in cameras.items()})
    cfg = DiffusionConfig(input_features=inputs, device="cpu",
                          output_features={"action": PolicyFeature(FeatureType.ACTION,
                                                                   (action,))}, **options)
    torch.manual_seed(zlib.crc32(name.encode()))
    policy = DiffusionPolicy(cfg).eval()
    for key, p in policy.state_dict(keep_vars=True).items():
        if ".backbone." in key:
            p.copy_(backbone_tensor(key, tuple(p.shape)))
    g = torch.Generator().manual_seed(zlib.crc32(name.encode()) + 1)
    if source is not None:
        stats = dataset_stats(OUT / source)
        stats.pop("observation.environment_state", None)
    else:
        lo = -0.5 - torch.rand(state, generator=g)
        stats = {"observation.state": {"min": lo, "max": lo + 1 + torch.rand(state, generator=g)},
                 "action": {"min": -torch.ones(action), "max": torch.ones(action)}}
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
    weights = load_file(str(ckpt / "model.safetensors"))
    (ckpt / "model.safetensors").unlink()
    save_file({k: v for k, v in weights.items() if ".backbone." not in k},
              str(base / "weights_without_backbone.safetensors"))
    return base


def main() -> None:
    for name, args in CAMERA_CONFIGS.items():
        print("wrote", write(name, *args))
    for f in sorted(OUT.rglob("*")):
        if f.is_file() and f.stat().st_size > 1 << 20:
            raise SystemExit(f"{f} is over 1 MB")


if __name__ == "__main__":
    main()
