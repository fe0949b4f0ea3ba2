"""What rendering costs per control step: video frames (envs/video.py) and camera observations
(TaskSpec.cameras), on the real simulators, in one process.

    MUJOCO_GL=egl python -m bench.render [--tasks pusht,square_ph] [--steps 40] \
        [--video-size 256x256] [--out bench/results/render.json]

Per task, the same seeded random actions are stepped in four envs: plain (no renderer), with a
video renderer, with the task's cameras at their default size (Push-T `pixels` 96 x 96; the
robosuite tasks' `agentview_image` and `robot0_eye_in_hand_image`, 84 x 84 each), and it
times: a plain step; `render_video()`; the overlay and H.264 encoding of that frame (PyAV,
EpisodeVideo.add); a step with the cameras (robosuite renders them inside `step`). Medians
over --steps steps after 3 warm-up steps; the per-episode cost is the per-frame cost times
(mean episode length + 1). Prints a table and writes JSON (the machine's load average in it).
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from envs.tasks import get_task, make_env
from envs.video import DEFAULT_SIZE, EpisodeVideo, VideoConfig, parse_size
from ragdp.atomic import write_json_atomic

# mean episode length of the shipped default policies (docs/results.md, 50 episodes each)
EPISODE_STEPS = {"pusht": 150, "square_ph": 200}


def _actions(task: str, steps: int) -> np.ndarray:
    spec = get_task(task)
    rng = np.random.default_rng(0)
    if task == "pusht":
        return rng.uniform(150, 350, (steps, spec.action_dim))
    return rng.uniform(-0.3, 0.3, (steps, spec.action_dim))


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return (time.perf_counter() - t) * 1e3


def measure(task: str, steps: int, size: tuple[int, int]) -> dict:
    spec = get_task(task)
    actions = _actions(task, steps + 3)
    cams = {k: tuple(spec.camera_size) for k in spec.cameras}
    out: dict = {"task": task, "steps": steps, "video_size": list(size),
                 "cameras": {k: list(v) for k, v in cams.items()}}
    plain = make_env(task)
    plain.reset(100000)
    out["step_ms"] = float(np.median([_timed(lambda a=a: plain.step(a)) for a in actions][3:]))
    plain.close()
    env = make_env(task, video_size=size)
    env.reset(100000)
    with tempfile.TemporaryDirectory() as tmp:
        video = EpisodeVideo(VideoConfig(tmp, (0,), task, "bench", size, spec.control_freq), 0)
        render, encode = [], []
        for a in actions:
            env.step(a)
            t = time.perf_counter()
            frame = env.render_video()
            render.append((time.perf_counter() - t) * 1e3)
            encode.append(_timed(lambda f=frame: video.add(f, {"step": 1, "nfe": 2,
                                                               "call_ms": 3.0})))
        path = video.close(False)
        out["video_bytes_per_frame"] = path.stat().st_size / len(actions)
    env.close()
    out["render_video_ms"] = float(np.median(render[3:]))
    out["overlay_encode_ms"] = float(np.median(encode[3:]))
    cam = make_env(task, cameras=cams)
    cam.reset(100000)
    out["step_with_cameras_ms"] = float(np.median([_timed(lambda a=a: cam.step(a))
                                                   for a in actions][3:]))
    cam.close()
    out["video_frame_ms"] = out["render_video_ms"] + out["overlay_encode_ms"]
    out["cameras_ms_per_step"] = out["step_with_cameras_ms"] - out["step_ms"]
    n = EPISODE_STEPS.get(task, spec.max_steps // 2)
    out["video_s_per_episode"] = out["video_frame_ms"] * (n + 1) / 1e3
    out["episode_steps_assumed"] = n
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.render", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default="pusht,square_ph")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--video-size", type=parse_size, default=(DEFAULT_SIZE, DEFAULT_SIZE))
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    load0 = os.getloadavg()
    rows = [measure(t, args.steps, args.video_size) for t in args.tasks.split(",")]
    result = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus",
              "mujoco_gl": os.environ.get("MUJOCO_GL"), "load_start": list(load0),
              "load_end": list(os.getloadavg()), "rows": rows}
    print("| task | plain step | video frame: render + overlay/encode | per episode | "
          "step with cameras (extra) |")
    for r in rows:
        print(f"| {r['task']} | {r['step_ms']:.1f} ms | {r['render_video_ms']:.1f} + "
              f"{r['overlay_encode_ms']:.1f} ms | {r['video_s_per_episode']:.1f} s "
              f"({r['episode_steps_assumed']} steps) | {r['step_with_cameras_ms']:.1f} ms "
              f"(+{r['cameras_ms_per_step']:.1f}) |")
    print(f"load average {load0[0]:.2f} -> {os.getloadavg()[0]:.2f}")
    if args.out:
        write_json_atomic(args.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
