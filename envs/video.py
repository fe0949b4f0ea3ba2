"""Videos of episodes: one MP4 per recorded episode, with a small overlay per frame.

`--video DIR [--video-episodes N] [--video-size HxW]` of `client.rollout`, `envs.evaluate` and
`client.sweep` record the run's first N seeds (default 4): the episode worker builds its env
with a renderer (`make_env(video_size=...)`) and, for those seeds only, `envs.episode.run_episode`
adds the scene after the reset and after every control step (`length + 1` frames), so the
other episodes render nothing and their numbers are made as without --video.

The writer is PyAV (FFmpeg's libraries in the wheel, no ffmpeg binary or subprocess): H.264
(libx264, yuv420p, so players and browsers show it) at the task's control rate. PyAV is what
LeRobot writes its dataset videos with; imageio-ffmpeg would pipe raw frames into a separate
ffmpeg process. A frame of odd size is padded by one black row / column (yuv420p needs even
sizes).

The overlay takes its fields from the step's record: `step` (control steps executed), then the
info of the policy call whose chunk the step executed (`Chunk.info`: `nfe`, and a real-time
mode's `stalls` when a call reports one) and the call's wall time as seen by the client
(`call_ms`); fields a record lacks are left out.

File names say the seed, the outcome, the policy and the request, e.g.
`pusht-seed100000-success-pusht-diffusion-ragdp-warm-n2-s0.5.mp4`; a video is written under
a temporary name and renamed when its episode ends, so a killed run leaves no file that looks
complete.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_EPISODES = 4
DEFAULT_SIZE = 256                     # the video's height and width unless --video-size
# (field, format): what the overlay shows of a step's record, in this order, when present
OVERLAY: tuple[tuple[str, str], ...] = (
    ("step", "step {}"), ("nfe", "NFE {}"), ("call_ms", "call {:.1f} ms"), ("stalls", "stalls {}"))
# the request's settings in a file name: sampler, then n<num_steps>, r<leap_ratio> ...
_TAGS = {"num_steps": "n", "leap_ratio": "r", "start_sigma": "s", "base": "base-",
         "retrieval_k": "k"}


@dataclass(frozen=True)
class VideoConfig:
    """Which episodes of a run are recorded, where, and at which size (picklable: it travels
    to the episode workers)."""
    dir: str
    seeds: tuple[int, ...]                  # the recorded episodes' seeds
    task: str
    tag: str                                # the policy and its request, for file names
    size: tuple[int, int] = (DEFAULT_SIZE, DEFAULT_SIZE)   # (H, W)
    fps: float = 10.0

    def records(self, seed: int) -> bool:
        return seed in self.seeds

    def path(self, seed: int, success: bool) -> Path:
        outcome = "success" if success else "failure"
        return Path(self.dir) / f"{self.task}-seed{seed}-{outcome}-{self.tag}.mp4"


def request_tag(policy: str, request: Mapping[str, Any]) -> str:
    """`policy-sampler-n<steps>-r<leap>-s<sigma>...` from a resolved request's settings (what
    the summary records), safe as a file name."""
    parts = [policy, str(request.get("sampler") or "default")]
    for key, value in request.items():
        if key == "sampler" or value is None:
            continue
        parts.append(f"{_TAGS.get(key, key + '-')}{value:g}" if isinstance(value, float)
                     else f"{_TAGS.get(key, key + '-')}{value}")
    return re.sub(r"[^A-Za-z0-9._+-]", "_", "-".join(parts))


def video_config(task: str, out_dir: str | os.PathLike, seeds: Sequence[int], episodes: int,
                 tag: str, size: tuple[int, int] | None, fps: float) -> VideoConfig:
    """The config of a run that records its first `episodes` seeds into `out_dir`."""
    if episodes < 0:
        raise ValueError(f"--video-episodes must be >= 0, got {episodes}")
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    return VideoConfig(str(out_dir), tuple(int(s) for s in seeds[:episodes]), task, tag,
                       tuple(size or (DEFAULT_SIZE, DEFAULT_SIZE)), float(fps))


def videos_of(config: VideoConfig) -> list[str]:
    """The videos a run with `config` has written so far, in seed order."""
    return [str(p) for seed in config.seeds for p in (config.path(seed, True),
                                                       config.path(seed, False)) if p.exists()]


def parse_size(text: str) -> tuple[int, int]:
    """`256` or `240x320` (H x W) -> (H, W); a ValueError for anything else."""
    m = re.fullmatch(r"\s*(\d+)\s*(?:[xX]\s*(\d+))?\s*", text)
    if not m:
        raise ValueError(f"a size is N or HxW (pixels), got {text!r}")
    h = int(m.group(1))
    w = int(m.group(2) or h)
    if not (16 <= h <= 4096 and 16 <= w <= 4096):
        raise ValueError(f"a size must be 16..4096 pixels a side, got {h}x{w}")
    return h, w


def add_video_arguments(ap) -> None:
    """`--video DIR`, `--video-episodes N`, `--video-size HxW`: the episode tools' flags."""
    ap.add_argument("--video", type=Path, default=None, metavar="DIR",
                    help="write an MP4 of each of the first --video-episodes episodes into DIR "
                         "(robosuite renders with MUJOCO_GL=egl)")
    ap.add_argument("--video-episodes", type=int, default=DEFAULT_EPISODES, metavar="N",
                    help=f"how many episodes --video records, the run's first seeds (default "
                         f"{DEFAULT_EPISODES})")
    ap.add_argument("--video-size", type=_size_arg, default=None, metavar="HxW",
                    help=f"video frame size in pixels (default {DEFAULT_SIZE}x{DEFAULT_SIZE})")


def _size_arg(text: str) -> tuple[int, int]:
    import argparse
    try:
        return parse_size(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def overlay_text(fields: Mapping[str, Any]) -> str:
    parts = []
    for key, fmt in OVERLAY:
        value = fields.get(key)
        if value is None:
            continue
        try:
            parts.append(fmt.format(value))
        except (TypeError, ValueError):
            parts.append(f"{key} {value}")
    return "  ".join(parts)


_FONTS: dict[int, Any] = {}


def _font(size: int):
    from PIL import ImageFont
    if size not in _FONTS:
        try:
            _FONTS[size] = ImageFont.load_default(size=size)
        except TypeError:                   # Pillow < 10.1: the fixed bitmap font
            _FONTS[size] = ImageFont.load_default()
    return _FONTS[size]


def draw_overlay(frame: np.ndarray, fields: Mapping[str, Any]) -> np.ndarray:
    """The frame with `overlay_text(fields)` in white on a dark band along its top."""
    from PIL import Image, ImageDraw
    text = overlay_text(fields)
    if not text:
        return frame
    image = Image.fromarray(frame)
    size = max(8, frame.shape[0] // 22)
    draw = ImageDraw.Draw(image)
    font = _font(size)
    left, top, right, bottom = draw.textbbox((3, 2), text, font=font)
    band = np.asarray(image).copy()
    band[:bottom + 3, :min(frame.shape[1], right + 4)] //= 3
    image = Image.fromarray(band)
    ImageDraw.Draw(image).text((3, 2), text, fill=(255, 255, 255), font=font)
    return np.asarray(image)


class EpisodeVideo:
    """One episode's MP4, written as frames come (`add`) and named by its outcome at `close`."""

    def __init__(self, config: VideoConfig, seed: int):
        import av
        self.config, self.seed = config, seed
        self.frames = 0
        self._tmp = Path(config.dir) / f".{config.task}-seed{seed}.{os.getpid()}.mp4.partial"
        self._container = av.open(str(self._tmp), mode="w", format="mp4")
        h, w = config.size
        self._stream = self._container.add_stream("libx264", rate=_rate(config.fps))
        self._stream.height, self._stream.width = h + h % 2, w + w % 2
        self._stream.pix_fmt = "yuv420p"
        self._stream.options = {"crf": "23", "preset": "veryfast"}

    def add(self, frame: np.ndarray, fields: Mapping[str, Any] | None = None) -> None:
        import av
        frame = np.asarray(frame, dtype=np.uint8)
        h, w = self.config.size
        if frame.shape != (h, w, 3):
            raise ValueError(f"a video frame is ({h}, {w}, 3), got {frame.shape}")
        if fields:
            frame = draw_overlay(frame, fields)
        if h % 2 or w % 2:
            frame = np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)))
        for packet in self._stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
            self._container.mux(packet)
        self.frames += 1

    def close(self, success: bool) -> Path:
        """Flush, close and rename to the final name (replacing an older video of the seed)."""
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()
        final = self.config.path(self.seed, success)
        # the other outcome's video of a rerun seed
        self.config.path(self.seed, not success).unlink(missing_ok=True)
        os.replace(self._tmp, final)
        return final

    def abort(self) -> None:
        try:
            self._container.close()
        except Exception:  # noqa: BLE001 - the partial file goes anyway
            pass
        self._tmp.unlink(missing_ok=True)


def _rate(fps: float):
    from fractions import Fraction
    return Fraction(fps).limit_denominator(1000)


def read_video(path: str | os.PathLike) -> tuple[int, int, int]:
    """(frames, height, width) of an MP4, by decoding every frame (tests, checks)."""
    import av
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        n, h, w = 0, stream.height, stream.width
        for frame in container.decode(stream):
            n += 1
            h, w = frame.height, frame.width
    return n, h, w
