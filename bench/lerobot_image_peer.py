"""LeRobot's own `select_action` on a LeRobot checkpoint, timed per action chunk; run by
bench.runtime_large with the LeRobot venv's Python (scripts/lerobot_venv.sh), never imported by
ragdp. Prints one JSON object; with `--serve`, times one call per line read on stdin (one JSON
line each), so that bench.runtime_large interleaves LeRobot's calls with its own and a busy
spell of a shared machine falls on both sides alike.

    .venv-lerobot/bin/python bench/lerobot_image_peer.py --checkpoint DIR --scheduler DDIM \
        --steps 10 --calls 3 --threads 1 [--serve]

The checkpoint is what `save_pretrained` wrote (e.g. scripts/lerobot_image_policy.py's
DIR/ckpt); its scheduler is switched to `--scheduler` with `--steps` inference steps, as a
LeRobot user would (the config's noise_scheduler_type and num_inference_steps). The call timed is
the `select_action` that draws a chunk (after `reset()`: LeRobot computes a chunk when its action
queue is empty, then returns its actions one call at a time), at batch 1, on the preprocessed
observation (state and camera frames), torch.inference_mode, on `--threads` intra-op threads
(bench.runtime_large passes its own count); wall and CPU time per chunk.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--scheduler", default="DDIM", choices=["DDIM", "DDPM"])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--calls", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--serve", action="store_true",
                    help="after one warm-up call, time one call per line read on stdin and "
                         "print its JSON line (wall and CPU ms); the summary at EOF")
    args = ap.parse_args()
    import lerobot
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    torch.set_num_threads(args.threads)
    cfg = PreTrainedConfig.from_pretrained(args.checkpoint)
    cfg.noise_scheduler_type = args.scheduler
    cfg.num_inference_steps = args.steps
    cfg.device = "cpu"
    t = time.perf_counter()
    policy = DiffusionPolicy.from_pretrained(args.checkpoint, config=cfg).eval()
    load_s = time.perf_counter() - t
    g = torch.Generator().manual_seed(0)
    batch = {}
    for key, ft in cfg.input_features.items():
        shape = tuple(ft.shape)
        batch[key] = torch.rand((1, *shape), generator=g) if len(shape) == 3 \
            else torch.randn((1, *shape), generator=g)
    ms, cpu = [], []

    def call() -> tuple[float, float]:
        policy.reset()
        t, c = time.perf_counter(), time.process_time()
        policy.select_action(dict(batch))
        return (time.perf_counter() - t) * 1e3, (time.process_time() - c) * 1e3

    with torch.inference_mode():
        call()                                   # the first call warms up
        if args.serve:                           # interleaved with the caller's own calls
            print(json.dumps({"ready": True}), flush=True)
            for _ in sys.stdin:
                w, c = call()
                ms.append(w)
                cpu.append(c)
                print(json.dumps({"ms": w, "cpu_ms": c}), flush=True)
        else:
            for _ in range(args.calls):
                w, c = call()
                ms.append(w)
                cpu.append(c)
    print(json.dumps({"lerobot": lerobot.__version__, "torch": torch.__version__,
                      "scheduler": args.scheduler, "steps": args.steps, "calls": len(ms),
                      "threads": args.threads, "load_s": load_s,
                      "parameters": sum(p.numel() for p in policy.parameters()),
                      "median_ms_per_chunk": statistics.median(ms), "ms": ms,
                      "cpu_median_ms_per_chunk": statistics.median(cpu)}))


if __name__ == "__main__":
    main()
