"""Per-call cost of the algorithm's parts on this machine.

    python -m bench.core [--out bench/results/core.json] [--kb-sizes 30000 1000000]

- one denoiser evaluation (VP wrapper around the U-Net, Square low-dim shapes: action 7 x
  T_p 16, condition 23 x T_o 2) for each network preset at batch 1 and 16;
- one knowledge-base query (batch 1, k = 1) on random 46-d keys at each size, exact (Flat) and
  HNSW32 (efSearch 128; built only for sizes <= --hnsw-max).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from bench.common import machine, time_call, write_json
from ragdp.kb import KnowledgeBase
from ragdp.noise import VPNoiseModel
from ragdp.normalize import Normalizer
from ragdp.unet import PRESETS, ConditionalUnet1D, count_parameters, preset_config


def bench_denoiser(preset: str, batch: int) -> dict:
    net = ConditionalUnet1D(preset_config(preset, input_dim=7, cond_dim=46)).eval()
    model = VPNoiseModel()
    cond = torch.randn(batch, 46)
    x = torch.randn(batch, 16, 7)
    den = model.denoiser(net, cond)
    sigma = model.train_sigmas[50]
    with torch.inference_mode():
        stats = time_call(lambda: den(x, sigma))
    return {"preset": preset, "batch": batch, "params": count_parameters(net), **stats}


def bench_kb(n: int, factory: str, params: str) -> dict:
    rng = np.random.default_rng(0)
    keys = rng.standard_normal((n, 46)).astype(np.float32)
    embed = Normalizer.fit(np.zeros((2, 23)), "identity")
    t = time.perf_counter()
    kb = KnowledgeBase(keys, np.zeros((n, 1, 1), np.float32), np.zeros((n, 2), np.int64), embed, 2,
                       index_factory=factory, search_params=params)
    build_s = time.perf_counter() - t
    queries = rng.standard_normal((256, 46)).astype(np.float32)
    i = iter(range(10**9))
    stats = time_call(lambda: kb.search(queries[next(i) % 256:][:1]))
    return {"entries": n, "index": factory, "search_params": params, "build_s": build_s, **stats}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="bench/results/core.json")
    ap.add_argument("--kb-sizes", type=int, nargs="+", default=[30_000, 1_000_000])
    ap.add_argument("--hnsw-max", type=int, default=100_000)
    ap.add_argument("--presets", nargs="+", default=list(PRESETS))
    ap.add_argument("--threads", type=int, default=None,
                    help="torch intra-op threads (default: torch's own choice)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    results = {"machine": machine(), "denoiser": [], "kb_query": []}
    for preset in args.presets:
        for batch in (1, 16):
            r = bench_denoiser(preset, batch)
            print(f"denoiser {preset:>6} ({r['params'] / 1e6:.2f}M params) batch {batch:>2}: "
                  f"{r['median_ms']:.2f} ms (p90 {r['p90_ms']:.2f})")
            results["denoiser"].append(r)
    for n in args.kb_sizes:
        configs = [("Flat", "")] + ([("HNSW32", "efSearch=128")] if n <= args.hnsw_max else [])
        for factory, params in configs:
            r = bench_kb(n, factory, params)
            print(f"kb query {n:>8} entries {factory:>6}: {r['median_ms'] * 1e3:.0f} us "
                  f"(p90 {r['p90_ms'] * 1e3:.0f}); build {r['build_s']:.1f} s")
            results["kb_query"].append(r)
    results["machine"]["load_avg_1m_end"] = machine()["load_avg_1m"]
    write_json(args.out, results)


if __name__ == "__main__":
    main()
