"""Training steps per second for each network preset on this machine.

    python -m bench.train [--out bench/results/train.json] [--threads 1] [--batch-sizes 64 256]

One AdamW step of the EDM loss (the DDPM loss costs the same network passes) on Square's
shapes: action 7 x T_p 16, condition 23 x T_o 2.
"""

from __future__ import annotations

import argparse

import torch

from bench.common import machine, time_call, write_json
from ragdp.noise import VENoiseModel
from ragdp.unet import PRESETS, ConditionalUnet1D, count_parameters, preset_config


def bench_preset(preset: str, batch: int) -> dict:
    torch.manual_seed(0)
    net = ConditionalUnet1D(preset_config(preset, input_dim=7, cond_dim=46))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4)
    model = VENoiseModel()
    x, cond = torch.randn(batch, 16, 7), torch.randn(batch, 46)

    def step():
        loss = model.loss(net, x, cond)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    stats = time_call(step, warmup=2, min_runs=5, min_seconds=3.0)
    return {"preset": preset, "batch": batch, "params": count_parameters(net),
            "steps_per_s": 1e3 / stats["median_ms"], **stats}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="bench/results/train.json")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--presets", nargs="+", default=list(PRESETS))
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[64, 256])
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    results = {"machine": machine(), "train_step": []}
    for preset in args.presets:
        for b in args.batch_sizes:
            r = bench_preset(preset, b)
            print(f"{preset:>6} ({r['params'] / 1e6:.2f}M) batch {b:>3}: "
                  f"{r['steps_per_s']:.2f} steps/s ({r['median_ms']:.0f} ms/step)")
            results["train_step"].append(r)
    results["machine"]["load_avg_1m_end"] = machine()["load_avg_1m"]
    write_json(args.out, results)


if __name__ == "__main__":
    main()
