"""The actions every shipped policy gives for every sampler it lists (and a few settings past
its defaults) on fixed observations and seeds, saved or compared: a refactoring of the
sampling path must give the same actions.

    python -m bench.actions_digest --save /tmp/before.npz          # on the old tree
    python -m bench.actions_digest --compare /tmp/before.npz       # on the new one

Per bundle in models/, per policy, per case: a batch of three knowledge-base windows, seeds
1, 2, 3, the eager network; ragdp-warm also continues from the first call's chunks. The
comparison prints the largest difference of actions and chunks per case and fails (exit 1)
above `--atol` (1e-6) or when a case's NFE or starts differ.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ragdp.bundle import load_bundle
from ragdp.errors import cli
from ragdp.threads import set_threads
from ragdp_wire.contract import SamplingRequest

ROOT = Path(__file__).resolve().parents[1]


def cases(sampler: str, kind: str) -> dict[str, SamplingRequest]:
    """The requests to run for `sampler` on a model of `kind`: its listed default and a few
    settings past it."""
    r = SamplingRequest
    out = {"default": r(sampler=sampler)}
    if sampler in ("ddpm", "ddim", "dpmpp", "euler", "heun", "ctm"):
        out["steps3"] = r(sampler=sampler, num_steps=3)
    if sampler == "ragdp-vp":
        other = "ddim" if kind == "vp" else "euler"
        out.update(leap0=r(sampler=sampler, leap_ratio=0.0, num_steps=10),
                   leap05=r(sampler=sampler, leap_ratio=0.5, num_steps=10),
                   leap1=r(sampler=sampler, leap_ratio=0.95, num_steps=10),
                   base=r(sampler=sampler, leap_ratio=0.8, num_steps=20, base=other),
                   k3=r(sampler=sampler, leap_ratio=0.8, num_steps=20, retrieval_k=3))
    if sampler == "ragdp-ve":
        out.update(leap08=r(sampler=sampler, leap_ratio=0.8, num_steps=20),
                   only=r(sampler=sampler, leap_ratio=0.99, num_steps=20))
    if sampler in ("ragdp-sde", "ragdp-warm"):
        out.update(one=r(sampler=sampler, num_steps=1, start_sigma=0.3),
                   k3=r(sampler=sampler, num_steps=2, retrieval_k=3),
                   base=r(sampler=sampler, num_steps=3, base="euler" if kind == "ve" else "ddim"))
    return out


def run() -> dict[str, np.ndarray]:
    set_threads(1)
    out: dict[str, np.ndarray] = {}
    for bundle_dir in sorted((ROOT / "models").iterdir()):
        if not (bundle_dir / "bundle.json").is_file():
            continue
        bundle = load_bundle(bundle_dir)
        for name, policy in bundle.policies.items():
            kb = policy.kb
            T = policy.horizons.n_obs_steps
            idx = [len(kb) // 4, len(kb) // 2, 3 * len(kb) // 4]
            obs = np.stack([kb.embed.unnormalize(kb.keys[i].reshape(T, -1)) for i in idx])
            obs = obs.astype(np.float32)
            seeds = [1, 2, 3]
            for sampler in policy.samplers:
                for case, req in cases(sampler, policy.noise_model.kind).items():
                    key = f"{bundle_dir.name}/{name}/{sampler}/{case}"
                    plan = policy.plan(req)
                    res = policy.act(obs, plan, seeds)
                    _store(out, key, res)
                    if plan.warm:             # the next call continues from this one
                        nxt = np.roll(obs, -1, axis=1)
                        nxt[:, -1] = obs[:, -1] + 0.001
                        res2 = policy.act(nxt, plan, [4, 5, 6], previous=res.previous)
                        _store(out, key + "/next", res2)
    return out


def _store(out: dict, key: str, res) -> None:
    out[key + ":actions"] = np.asarray(res.actions)
    out[key + ":chunks"] = np.asarray(res.chunks)
    out[key + ":nfe"] = np.asarray(res.nfe)
    out[key + ":starts"] = np.asarray(res.starts)


@cli("python -m bench.actions_digest", needs=("policy",))
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.actions_digest", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--save", type=Path)
    g.add_argument("--compare", type=Path)
    ap.add_argument("--atol", type=float, default=1e-6)
    args = ap.parse_args(argv)
    now = run()
    if args.save:
        np.savez_compressed(args.save, **now)
        print(f"saved {len(now) // 4} cases to {args.save}")
        return 0
    before = dict(np.load(args.compare))
    bad = sorted(set(before) ^ set(now))
    worst = 0.0
    for k in sorted(set(before) & set(now)):
        a, b = before[k], now[k]
        if k.endswith((":nfe", ":starts")):
            if not np.array_equal(a, b):
                bad.append(k)
            continue
        d = float(np.max(np.abs(a - b))) if a.shape == b.shape else float("inf")
        worst = max(worst, d)
        if d > args.atol:
            bad.append(f"{k} ({d:.3g})")
    print(f"{len(now) // 4} cases, largest difference {worst:.3g}")
    for k in bad:
        print("DIFFERS:", k, file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
