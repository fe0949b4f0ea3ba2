"""A complete LeRobot checkpoint of one of the image-policy fixtures, to convert and serve.

The fixtures (tests/fixtures/lerobot/image_crop, image_2cam_resize) leave out the ResNet-18
trunk's weights (11M parameters); this puts them back from the seeded formula they were made
with (scripts/lerobot_fixtures.py `backbone_tensor`, the same as the tests use):

    .venv/bin/python scripts/lerobot_image_checkpoint.py image_crop /tmp/ckpt
    .venv/bin/python -m ragdp.convert lerobot --checkpoint /tmp/ckpt/image_crop --out /tmp/x
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from test_convert_lerobot import IMAGE_POLICIES, image_checkpoint  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("name", choices=IMAGE_POLICIES)
    ap.add_argument("out", type=Path, help="directory to write OUT/NAME into")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    print(image_checkpoint(args.out, args.name))


if __name__ == "__main__":
    main()
