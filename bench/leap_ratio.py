"""Success against RAGDP-VE's leap ratio r (the paper's hyperparameter figure), from the output
folder of `python -m client.sweep --grid bench/grids/leap_ratio.yaml`.

    python -m bench.leap_ratio docs/sweeps/square_ph-leap-ratio \
        [--out bench/results/leap_ratio.json]

Writes the points (r, NFE, success, 95 % Wilson interval) as JSON and a PNG beside it, with the
base sampler's success as a horizontal band.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bench.common import new_figure, save_success_plot, success_errorbar
from ragdp.atomic import write_json_atomic


def points(sweep: Path) -> tuple[list[dict], dict | None]:
    pts, base = [], None
    for p in sorted(sweep.glob("*.json")):
        d = json.loads(p.read_text()) if p.name != "grid.json" else {}
        if "success_rate" not in d or d.get("complete") is False:
            continue
        if d.get("sampler") == "ragdp-ve":
            pts.append({"config": p.stem, "leap_ratio": d["leap_ratio"], "nfe": d["nfe_per_call"],
                        "episodes": d["episodes"], "successes": d["successes"],
                        "success_rate": d["success_rate"], "ci95": d["ci95"],
                        "latency_per_action_ms": d["latency_per_action_ms"]})
        elif d.get("sampler") == "dpmpp" and d.get("num_steps") == 40:
            base = {"config": p.stem, "episodes": d["episodes"], "successes": d["successes"],
                    "success_rate": d["success_rate"], "ci95": d["ci95"]}
    return sorted(pts, key=lambda q: q["leap_ratio"]), base


def plot(pts: list[dict], base: dict | None, path: Path, title: str) -> None:
    fig, ax = new_figure()
    success_errorbar(ax, [q["leap_ratio"] for q in pts], pts, label="RAGDP-VE")
    for q in pts:
        ax.annotate(f"{q['nfe']:.0f} NFE", (q["leap_ratio"], 100 * q["success_rate"]),
                    textcoords="offset points", xytext=(4, -12), fontsize=8)
    if base:
        ax.axhspan(100 * base["ci95"][0], 100 * base["ci95"][1], alpha=0.15, color="gray")
        ax.axhline(100 * base["success_rate"], color="gray", ls="--",
                   label=f"DPM++ 40 steps (base): {100 * base['success_rate']:.0f} %")
    save_success_plot(fig, ax, path, "leap ratio r", title, legend_loc="lower left")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.leap_ratio", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweep", type=Path)
    ap.add_argument("--out", type=Path, default=Path("bench/results/leap_ratio.json"))
    args = ap.parse_args(argv)
    pts, base = points(args.sweep)
    if not pts:
        raise SystemExit(f"{args.sweep}: no ragdp-ve results")
    write_json_atomic(args.out, {"sweep": str(args.sweep), "base": base, "points": pts})
    n = pts[0]["episodes"]
    plot(pts, base, args.out.with_suffix(".png"), f"RAGDP-VE leap ratio, {n} episodes per point")
    for q in pts:
        print(f"r={q['leap_ratio']:<6} NFE {q['nfe']:>4.0f}  {q['successes']}/{q['episodes']} "
              f"[{100 * q['ci95'][0]:.0f}, {100 * q['ci95'][1]:.0f}] %")


if __name__ == "__main__":
    main()
