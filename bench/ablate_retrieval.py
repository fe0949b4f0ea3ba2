"""Ablations of RAGDP's start: the retrieved chunk replaced by zeros (`--chunk zeros`: the same
sigmas, solver and seeds, so what remains is RAGDP-VE's coarse schedule), and RAGDP-VE's start
noise scale (`--start-noise 1`: chunk + N(0, I), as the Consistency Policy code starts EDM
sampling, instead of chunk + sigma_max N(0, I)).

    python -m bench.ablate_retrieval --bundle models/square_ph --task square_ph --policy edm \
        --sampler ragdp-ve --leap-ratio 0.95 --chunk zeros --episodes 50 \
        --out results/ablation/ve-0.95-zero.json

In-process (envs.evaluate's episode loop and workers); with `--chunk zeros` the knowledge base
still runs, its chunks are zeroed (in normalised action space) before sampling starts.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
from pathlib import Path

from envs.base import EVAL_SEED_START
from envs.evaluate import InProcessPolicy, describe, evaluate
from envs.runner import WorkerSetupError


class ZeroChunks:
    """A knowledge base whose retrievals carry all-zero chunks."""

    def __init__(self, kb):
        self.kb = kb

    def __len__(self) -> int:
        return len(self.kb)

    def __getattr__(self, name):
        return getattr(self.kb, name)

    def retrieve(self, obs, k: int = 1):
        import numpy as np
        r = self.kb.retrieve(obs, k=k)
        return dataclasses.replace(r, chunks=np.zeros_like(r.chunks))


def _make(zero_chunks: bool, start_noise: float | None, *args) -> InProcessPolicy:
    from ragdp.sampling import make_plan
    p = InProcessPolicy(*args)
    if zero_chunks:
        p.policy.kb = ZeroChunks(p.policy.kb)
    if start_noise is not None:
        q = p.plan
        p.plan = make_plan(p.policy.noise_model, q.sampler, q.num_steps, q.leap_ratio, q.base,
                           start_noise=start_noise)
    return p


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.ablate_retrieval", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--task", required=True)
    ap.add_argument("--policy", default=None)
    ap.add_argument("--sampler", default="ragdp-ve", choices=["ragdp-ve", "ragdp-vp"])
    ap.add_argument("--num-steps", type=int, default=None)
    ap.add_argument("--leap-ratio", type=float, required=True)
    ap.add_argument("--base", default=None)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=EVAL_SEED_START)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--chunk", choices=["retrieved", "zeros"], default="zeros")
    ap.add_argument("--start-noise", type=float, default=None,
                    help="RAGDP-VE's start noise scale (default sigma_max)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    info = describe(args.bundle, args.policy)
    factory = functools.partial(_make, args.chunk == "zeros", args.start_noise, args.bundle,
                                info["policy"], args.sampler, args.num_steps, args.leap_ratio,
                                args.base)
    try:
        summary = evaluate(args.task, args.bundle, info, factory,
                           list(range(args.seed, args.seed + args.episodes)),
                           {"sampler": args.sampler, "leap_ratio": args.leap_ratio,
                            "chunk": args.chunk, "start_noise": args.start_noise},
                           workers=args.workers, out=args.out, resume=True, progress=False)
    except WorkerSetupError as e:
        raise SystemExit(f"python -m bench.ablate_retrieval: {e}") from None
    print(f"{args.sampler} r={args.leap_ratio} chunk {args.chunk} start noise "
          f"{args.start_noise or 'sigma_max'}: {summary['successes']}/"
          f"{summary['episodes']} {summary['ci95']}", file=sys.stderr)
    print(json.dumps({k: v for k, v in summary.items() if k != "seeds"}))


if __name__ == "__main__":
    main()
