"""Importers of policies trained elsewhere into ragdp bundles (`python -m ragdp.convert`).

- `lerobot`: a LeRobot DiffusionPolicy checkpoint directory (ragdp/convert/lerobot.py).

diffusion_policy's (real-stanford) `.ckpt` files are not importable: they are pickles of the
whole training workspace (dill, hydra/OmegaConf objects, the optimizer), which cannot be read
without executing code from the file; see docs/byo-policy.md.
"""

from .lerobot import ConversionError, convert, read_checkpoint

__all__ = ["ConversionError", "convert", "read_checkpoint"]
