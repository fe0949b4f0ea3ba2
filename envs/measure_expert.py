"""Measure a scripted expert's success rate over a range of seeds (one process).

    python -m envs.measure_expert --task square_ph --seeds 0:100 [--profile worse]

Prints successes, a 95% Wilson interval, episode lengths and wall time; --json writes the
per-seed results.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from envs.base import parse_seeds
from envs.episode import wilson_interval
from envs.tasks import task_names


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m envs.measure_expert",
                                description=__doc__.split("\n")[0])
    p.add_argument("--task", required=True, choices=task_names())
    p.add_argument("--seeds", type=parse_seeds, default=list(range(100)),
                   help="START:STOP or a,b,c")
    p.add_argument("--profile", default=None)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "disable")
    from envs.generate import Attempt, rollout

    t0 = time.perf_counter()
    results = []
    for seed in args.seeds:
        stats, _ = rollout(args.task, Attempt(0, seed, seed, args.profile))
        results.append(stats)
        if not stats["success"]:
            print(f"seed {seed}: failed after {stats['length']} steps")
    wall = time.perf_counter() - t0
    k, n = sum(r["success"] for r in results), len(results)
    lo, hi = wilson_interval(k, n)
    lengths = np.array([r["length"] for r in results if r["success"]] or [0])
    print(f"{args.task} profile={args.profile}: {k}/{n} succeeded ({100 * k / n:.1f}%, 95% Wilson "
          f"[{100 * lo:.1f}, {100 * hi:.1f}]); successful lengths mean {lengths.mean():.0f} "
          f"min {lengths.min()} max {lengths.max()}; {wall:.0f} s ({wall / n:.2f} s/episode)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
