"""Ablations of RAGDP's start: the retrieved chunk replaced by zeros (`--chunk zeros`: the same
sigmas, solver and seeds, so what remains is the schedule), or by a chunk that carries no
information about the situation (`--chunk scrambled`: the entry at the same place of the next
demonstration, time-reversed), and RAGDP-VE's start noise scale (`--ve-noise-scale 1`: chunk +
N(0, I), as the Consistency Policy code starts EDM sampling, instead of chunk + sigma_max
N(0, I)). Every retrieving sampler, ragdp-sde / ragdp-warm included (a warm start
still uses the session's previous chunk: only what the knowledge base supplies changes).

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
from envs.worker import WorkerSetupError
from ragdp_wire.contract import add_sampling_arguments, sampling_from_args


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


class ScrambledChunks(ZeroChunks):
    """A knowledge base whose retrievals carry another demonstration's chunk, time-reversed:
    the entry at the same relative place of the next demonstration."""

    def __init__(self, kb):
        super().__init__(kb)
        import numpy as np
        demo, step = kb.origins[:, 0], kb.origins[:, 1]
        demos = np.unique(demo)
        nxt = {d: demos[(i + 1) % len(demos)] for i, d in enumerate(demos)}
        by_demo = {d: np.flatnonzero(demo == d) for d in demos}
        self.other = np.empty(len(demo), np.int64)
        for i, (d, st) in enumerate(zip(demo, step)):
            rows = by_demo[nxt[d]]
            self.other[i] = rows[min(len(rows) - 1, int(st * len(rows) / len(by_demo[d])))]

    def retrieve(self, obs, k: int = 1):
        import numpy as np
        r = self.kb.retrieve(obs, k=k)
        safe = np.where(r.found, r.ids, 0)
        chunks = self.kb.values[self.other[safe]][..., ::-1, :].copy()
        return dataclasses.replace(r, chunks=np.where(r.found[..., None, None], chunks, 0.0))


def _make(chunk: str, ve_noise_scale: float | None, *args) -> InProcessPolicy:
    from ragdp.sampling import make_plan
    p = InProcessPolicy(*args)
    if chunk == "zeros":
        p.policy.kb = ZeroChunks(p.policy.kb)
    elif chunk == "scrambled":
        p.policy.kb = ScrambledChunks(p.policy.kb)
    if ve_noise_scale is not None:
        p.plan = make_plan(p.policy.noise_model, p.plan.request, ve_noise_scale=ve_noise_scale)
    return p


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.ablate_retrieval", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--task", required=True)
    ap.add_argument("--policy", default=None)
    add_sampling_arguments(ap)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=EVAL_SEED_START)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--chunk", choices=["retrieved", "zeros", "scrambled"], default="zeros")
    ap.add_argument("--ve-noise-scale", type=float, default=None,
                    help="RAGDP-VE's start noise scale (default sigma_max; not a request's "
                         "start_sigma: the schedule still starts at sigma_max)")
    ap.add_argument("--start-noise", dest="ve_noise_scale", type=float,
                    help=argparse.SUPPRESS)            # its former name
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    request = sampling_from_args(args)
    request = dataclasses.replace(request, sampler=request.sampler or "ragdp-ve")
    if not request.sampler.startswith("ragdp"):
        raise SystemExit("python -m bench.ablate_retrieval: --sampler must be a retrieving "
                         "(ragdp-*) sampler")
    info = describe(args.bundle, args.policy)
    factory = functools.partial(_make, args.chunk, args.ve_noise_scale, args.bundle,
                                info["policy"], request)
    try:
        summary = evaluate(args.task, args.bundle, info, factory,
                           list(range(args.seed, args.seed + args.episodes)),
                           {**request.as_dict(), "chunk": args.chunk,
                            "ve_noise_scale": args.ve_noise_scale},
                           workers=args.workers, out=args.out, resume=True, progress=False)
    except WorkerSetupError as e:
        raise SystemExit(f"python -m bench.ablate_retrieval: {e}") from None
    print(f"{request.sampler} steps={request.num_steps} r={request.leap_ratio} start_sigma="
          f"{request.start_sigma} chunk {args.chunk} start noise "
          f"{args.ve_noise_scale or 'sigma_max'}: {summary['successes']}/"
          f"{summary['episodes']} {summary['ci95']}", file=sys.stderr)
    print(json.dumps({k: v for k, v in summary.items() if k != "seeds"}))


if __name__ == "__main__":
    main()
