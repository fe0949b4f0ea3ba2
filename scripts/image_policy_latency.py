"""A converted LeRobot image policy: its actions against LeRobot's, and its latency per call.

    .venv-lerobot/bin/python scripts/lerobot_image_policy.py /dev/shm/img     # LeRobot's side
    .venv/bin/python -m ragdp.convert lerobot --checkpoint /dev/shm/img/ckpt \
        --out /dev/shm/img/bundle --data tests/fixtures/lerobot/pusht_v3 --task pusht_image
    MUJOCO_GL=disable .venv/bin/python scripts/image_policy_latency.py /dev/shm/img [--rounds 3]

Prints (1) the largest difference between ragdp's `Policy.act` (seed 7) and the actions LeRobot's
`select_action` executed after torch.manual_seed(7), at 100 and 10 DDPM steps; (2) `Policy.act`
at batch 1, 1 torch thread, per sampler (median of the timed rounds after one warm-up) and the
image encoder + conditioning alone; (3) the same policy through a server on loopback ports
(eager backend, no batching wait), the request's frames as a gRPC uint8 Tensor8, HTTP nested
integers and HTTP base64 PNG, calls interleaved so that the machine's load noise falls on all.
"""

from __future__ import annotations

import argparse
import base64
import dataclasses
import io
import sys
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.torch import load_file

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from ragdp.bundle import load_bundle  # noqa: E402
from ragdp_client import GrpcTransport, HttpTransport  # noqa: E402
from ragdp_wire import contract as c  # noqa: E402

CONFIGS = [("ddpm", 100, None), ("ddpm", 10, None), ("ddim", 10, None), ("dpmpp", 10, None),
           ("dpmpp", 5, None), ("ragdp-vp", 100, 0.9), ("ragdp-vp", 100, 0.95)]


def median_ms(fn, rounds: int) -> float:
    fn()
    times = []
    for _ in range(rounds):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return float(np.median(times))


def png(frame: np.ndarray) -> str:
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(frame.transpose(1, 2, 0))).save(buf, "PNG")
    return base64.b64encode(buf.getvalue()).decode()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", type=Path, help="the directory of lerobot_image_policy.py")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--server-rounds", type=int, default=6)
    args = ap.parse_args()
    torch.set_num_threads(1)
    p = load_bundle(args.dir / "bundle").policies["diffusion"]
    ref = load_file(str(args.dir / "lerobot_ref.safetensors"))
    T = p.horizons.n_obs_steps
    obs = np.repeat(ref["state"].numpy()[None, None], T, axis=1)   # LeRobot's first window
    images = {"observation.image": np.repeat(ref["image"].numpy()[None, None], T, axis=1)}
    for steps in (100, 10):
        r = p.act(obs, p.plan(sampler="ddpm", num_steps=steps), [7], images=images)
        want = ref[f"actions_{steps}"].numpy()
        print(f"ddpm {steps}: max |ragdp - LeRobot| = {np.abs(r.actions[0] - want).max():.2g} "
              f"(actions up to {np.abs(want).max():.0f})")
    print(f"encoder + conditioning: {median_ms(lambda: p.condition(obs, images), 10):.1f} ms")
    print("| sampler | num_steps | leap_ratio | NFE | ms / call | ms / executed action |")
    for sampler, steps, leap in CONFIGS:
        plan = p.plan(sampler=sampler, num_steps=steps, leap_ratio=leap)
        ms = median_ms(lambda plan=plan: p.act(obs, plan, [0], images=images), args.rounds)
        print(f"| {sampler} | {steps} | {leap or '-'} | {plan.expected_nfe} | {ms:.0f} | "
              f"{ms / p.horizons.n_action_steps:.1f} |")
    serve(args.dir / "bundle", obs[0], {k: v[0] for k, v in images.items()}, args.server_rounds)


def serve(bundle: Path, obs: np.ndarray, images: dict[str, np.ndarray], rounds: int) -> None:
    from test_service_support import running
    with running(bundle, max_body_bytes=8 << 20) as srv:
        http, grpc_ = HttpTransport(srv.http_url), GrpcTransport(srv.grpc_target)
        req = c.ActRequest(observation=obs, images=images, sampler="dpmpp", num_steps=5, seed=1)
        pngs = dataclasses.replace(req, images={k: [png(f) for f in v] for k, v in images.items()})
        forms = {"gRPC uint8 Tensor8": (grpc_, req), "HTTP nested integers": (http, req),
                 "HTTP base64 PNG": (http, pngs)}
        times: dict[str, list[float]] = {k: [] for k in forms}
        for i in range(-1, rounds):
            for name, (transport, r) in forms.items():
                t = time.perf_counter()
                transport.act(r)
                if i >= 0:
                    times[name].append((time.perf_counter() - t) * 1e3)
        for name, ts in times.items():
            print(f"server, dpmpp 5 steps, {name}: {np.median(ts):.0f} ms per call")
        http.close()
        grpc_.close()


if __name__ == "__main__":
    main()
