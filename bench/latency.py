"""Inference latency of every configuration of a sweep grid, one request at a time.

    python -m bench.latency --bundle models/square_ph [--grid paper] [--calls 30] \
        [--threads 1] [--out bench/results/latency-square_ph.json]

The sweeps' own latencies (client.sweep) are wall times over the network on a machine that also
runs the simulators, so they move with whatever else runs there. This measures the policy
alone: `Policy.act` at batch 1 with `--threads` torch threads (the server's default is 1), on
observation windows of the bundle's own knowledge base (its keys mapped back through the
embedding normaliser, so retrieval does the same work as in an episode), seeds 0.. per call.
The configurations are timed in rounds, one call of each per round, so that a slow spell of a
shared machine falls on all of them alike.
Configurations whose policy or sampler the bundle lacks are skipped when the grid marks them
optional (the `ctm` rows without a student), as the sweep does (the same `resolve_grid`).
Per configuration: NFE, p10 / median / p90 ms per call and the median per executed action
(ms / T_a).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from bench.common import machine, write_json
from client.sweep import load_grid, resolve_grid
from ragdp.bundle import load_bundle
from ragdp.policy import Policy
from ragdp.threads import set_threads
from ragdp_wire.contract import SAMPLING_FIELDS


def observation_windows(policy: Policy, n: int) -> np.ndarray:
    """n raw (T_o, obs_dim) windows: knowledge-base keys mapped back to observation space."""
    kb = policy.kb
    if kb is None:
        raise SystemExit("the bundle has no knowledge base to draw observation windows from")
    idx = np.linspace(0, len(kb) - 1, n).round().astype(int)
    keys = kb.keys[idx].reshape(n, policy.horizons.n_obs_steps, -1)
    return np.asarray(kb.embed.unnormalize(keys), dtype=np.float32)


def time_configs(policies: list[Policy], configs: list[dict], obs: list[np.ndarray],
                 calls: int, warmup: int = 2) -> list[dict]:
    """Time every configuration in rounds (one call of each per round, `warmup` rounds not
    counted), so that a slow spell of a shared machine lands on all of them alike."""
    plans = [p.plan(**{k: v for k, v in c.items() if k in SAMPLING_FIELDS})
             for p, c in zip(policies, configs)]
    times: list[list[float]] = [[] for _ in configs]
    nfe: list[int | None] = [None] * len(configs)
    for i in range(-warmup, calls):
        for k, (policy, plan) in enumerate(zip(policies, plans)):
            window = obs[k][max(i, 0) % len(obs[k])][None]
            t = time.perf_counter()
            r = policy.act(window, plan, [max(i, 0)])
            if i >= 0:
                times[k].append((time.perf_counter() - t) * 1e3)
            nfe[k] = r.nfe
    rows = []
    for c, policy, plan, ts, n in zip(configs, policies, plans, times, nfe):
        p10, p50, p90 = np.percentile(ts, [10, 50, 90])
        rows.append({"name": c["name"], "policy": policy.name, "sampler": plan.sampler,
                     "num_steps": plan.num_steps, "leap_ratio": plan.leap_ratio, "nfe": n,
                     "calls": len(ts), "p10_ms": p10, "median_ms": p50, "p90_ms": p90,
                     "median_ms_per_action": p50 / policy.horizons.n_action_steps})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.latency", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", required=True, type=Path)
    ap.add_argument("--grid", default="paper", help="'paper' or a JSON/YAML grid file")
    ap.add_argument("--calls", type=int, default=30, help="timed calls per configuration")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.calls < 1:
        ap.error("--calls must be at least 1")
    set_threads(args.threads)
    bundle = load_bundle(args.bundle)
    task = bundle.manifest.task
    offered = {name: SimpleNamespace(samplers=p.samplers) for name, p in bundle.policies.items()}
    configs = resolve_grid(load_grid(args.grid), task, offered)
    policies = [bundle.policies[c["policy"]] for c in configs]
    rows = time_configs(policies, configs, [observation_windows(p, args.calls) for p in policies],
                        args.calls)
    for row in rows:
        print(f"{row['name']:<22} NFE {row['nfe']:>3}  median {row['median_ms']:8.1f} ms/call  "
              f"{row['median_ms_per_action']:6.2f} ms/action", file=sys.stderr)
    out = args.out or Path("bench/results") / f"latency-{task}.json"
    write_json(out, {"bundle": str(args.bundle), "task": task, "batch": 1,
                     "machine": machine(), "configs": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
