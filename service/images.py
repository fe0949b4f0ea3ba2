"""A request's camera frames (contract `ActRequest.images`) as the uint8 windows a policy takes,
{camera: (T_o, C, H, W)}: gRPC's uint8 tensors and HTTP's nested lists as they are, HTTP's
base64 PNG / JPEG frames decoded with Pillow. Every frame is checked against the server's limits
(pixels per frame, bytes per encoded frame) before it is decoded, and against the policy's
shape; anything else is a ServiceError (INVALID_ARGUMENT) naming the camera and the frame."""

from __future__ import annotations

import base64
import binascii
import io
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ragdp.policy import Policy
from ragdp_wire.contract import MAX_IMAGE_BYTES, MAX_IMAGE_PIXELS

from .errors import invalid

DATA_URL = re.compile(r"^data:image/[A-Za-z0-9.+-]+;base64,")
MODES = {1: "L", 3: "RGB", 4: "RGBA"}       # Pillow's mode for C channels


@dataclass(frozen=True)
class ImageLimits:
    max_pixels: int = MAX_IMAGE_PIXELS      # H x W of one frame
    max_bytes: int = MAX_IMAGE_BYTES        # one PNG / JPEG frame, after base64 decoding

    @classmethod
    def of(cls, settings: Any) -> ImageLimits:
        """The limits of the server's Settings (max_image_pixels, max_image_bytes)."""
        return cls(settings.max_image_pixels, settings.max_image_bytes)


def image_windows(policy: Policy, images: Mapping[str, Any] | None,
                  limits: ImageLimits = ImageLimits()) -> dict[str, np.ndarray] | None:
    """{camera: (T_o, C, H, W) uint8} for `policy`; None for a policy without images."""
    cameras, T = policy.images, policy.horizons.n_obs_steps
    if not cameras:
        if images:
            raise invalid(f"images: policy {policy.name!r} observes no images, got "
                          f"{sorted(images)}")
        return None
    shapes = {k: list(s.shape) for k, s in cameras.items()}
    if not images:
        raise invalid(f"images: required: policy {policy.name!r} observes the cameras "
                      f"{shapes} (C, H, W), {T} frames each")
    unknown = sorted(set(images) - set(cameras))
    missing = [k for k in cameras if k not in images]
    if unknown or missing:
        raise invalid(f"images: unknown camera(s) {unknown}, missing {missing}; policy "
                      f"{policy.name!r} observes {shapes} (C, H, W)")
    return {k: _window(images[k], f"images[{k!r}]", T, tuple(s.shape), limits)
            for k, s in cameras.items()}


def _window(value: Any, what: str, T: int, shape: tuple[int, int, int],
            limits: ImageLimits) -> np.ndarray:
    if isinstance(value, np.ndarray):           # gRPC's Tensor8 (or an in-process array)
        _pixels(value.shape[-2:], what, limits)
        if value.shape != (T, *shape):
            raise invalid(f"{what}: must be {T} frames of C x H x W = {_dims(shape)}, got "
                          f"shape {tuple(value.shape)}")
        return _uint8(value, what)
    if not isinstance(value, (list, tuple)):
        raise invalid(f"{what}: a list of {T} frames")
    if len(value) != T:
        raise invalid(f"{what}: must be {T} frames (n_obs_steps), got {len(value)}")
    return np.stack([_frame(f, f"{what}[{t}]", shape, limits) for t, f in enumerate(value)])


def _frame(f: Any, what: str, shape: tuple[int, int, int], limits: ImageLimits) -> np.ndarray:
    if isinstance(f, str):
        return _decode(f, what, shape, limits)
    try:
        a = np.asarray(f)
    except ValueError:
        raise invalid(f"{what}: not a C x H x W = {_dims(shape)} array (rows of unequal "
                      "length)") from None
    if a.ndim == 3:
        _pixels(a.shape[1:], what, limits)
    if a.shape != shape:
        raise invalid(f"{what}: must be C x H x W = {_dims(shape)}, got shape {a.shape}")
    return _uint8(a, what)


def _decode(text: str, what: str, shape: tuple[int, int, int],
            limits: ImageLimits) -> np.ndarray:
    m = DATA_URL.match(text)
    if m:
        text = text[m.end():]
    over = f"{what}: over the {limits.max_bytes}-byte limit for one PNG / JPEG frame"
    if len(text) > 4 * -(-limits.max_bytes // 3):
        raise invalid(over)
    try:
        raw = base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise invalid(f"{what}: not valid base64 (a PNG or JPEG file, base64-encoded)") from None
    if len(raw) > limits.max_bytes:
        raise invalid(over)
    try:
        from PIL import Image
    except ImportError:
        raise invalid(f"{what}: this server cannot decode PNG / JPEG (Pillow is not installed: "
                      "the serve extra); send the frame as C x H x W integers") from None
    C, H, W = shape
    try:
        with warnings.catch_warnings():
            # Pillow's own bomb check (a warning, then an error, far above our limit) runs
            # before ours can read the size: both are this request's fault
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            im = Image.open(io.BytesIO(raw), formats=("PNG", "JPEG"))
    except (Image.DecompressionBombError, Image.DecompressionBombWarning):
        raise invalid(f"{what}: a decompression bomb: its header claims more pixels than the "
                      f"server's limit of {limits.max_pixels} per frame") from None
    except (OSError, SyntaxError, ValueError) as e:     # PIL.UnidentifiedImageError is OSError
        raise invalid(f"{what}: not a PNG or JPEG image that decodes ({e})") from None
    try:
        with im:
            w, h = im.size                  # from the header: nothing decoded yet
            _pixels((h, w), what, limits)
            if (h, w) != (H, W):
                raise invalid(f"{what}: a {w} x {h} (W x H) image, the policy takes C x H x W "
                              f"= {_dims(shape)}")
            if C not in MODES:
                raise invalid(f"{what}: {C}-channel frames cannot be PNG / JPEG; send C x H x W "
                              "integers")
            a = np.asarray(im if im.mode == MODES[C] else im.convert(MODES[C]))
    except (OSError, SyntaxError, ValueError) as e:     # PIL.UnidentifiedImageError is OSError
        raise invalid(f"{what}: not a PNG or JPEG image that decodes ({e})") from None
    return np.ascontiguousarray(a.reshape(H, W, C).transpose(2, 0, 1))


def _pixels(hw: tuple[int, ...], what: str, limits: ImageLimits) -> None:
    h, w = (int(x) for x in hw)
    if h * w > limits.max_pixels:
        raise invalid(f"{what}: {h} x {w} = {h * w} pixels, over the server's limit of "
                      f"{limits.max_pixels} per frame")


def _uint8(a: np.ndarray, what: str) -> np.ndarray:
    if a.dtype == np.uint8:
        return a
    if a.dtype.kind not in "iu":
        raise invalid(f"{what}: pixels must be integers in [0, 255], got {a.dtype}")
    if a.size and (a.min() < 0 or a.max() > 255):
        raise invalid(f"{what}: pixels must be in [0, 255], got {a.min()} to {a.max()}")
    return a.astype(np.uint8)


def _dims(shape: tuple[int, ...]) -> str:
    return " x ".join(map(str, shape))
