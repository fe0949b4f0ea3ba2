"""The paper's speed/accuracy table from `client.sweep --grid paper` outputs.

    python -m bench.paper_table docs/sweeps/square_ph [docs/sweeps/square_mh ...] \
        [--out bench/results/paper_table.json]

It prints two tables: for every method (base model) and speed-up x4 / x10 / x20 the recovery
rate (success / the base sampler's success) averaged over the tasks given, beside the paper's
average; then, per task, the recovery with the success and its 95 % Wilson interval. A task
whose base succeeded in no episode has no recovery rate; the average then says over how many
tasks it was taken. Configurations a sweep
did not run, or did not finish (a summary with `"complete": false`, e.g. an interrupted
configuration), are shown as "-" and named on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

# method -> (base config, {speed-up: config name}); names are those of client.sweep's paper grid
METHODS: dict[str, tuple[str, dict[str, str]]] = {
    "DPM++ (DDPM-100)": ("ddpm-100", {"x4": "ddpm-dpmpp-25", "x10": "ddpm-dpmpp-10",
                                      "x20": "ddpm-dpmpp-5"}),
    "RAGDP-VP (DDPM-100)": ("ddpm-100", {"x4": "ddpm-ragdp-vp-0.75", "x10": "ddpm-ragdp-vp-0.9",
                                         "x20": "ddpm-ragdp-vp-0.95"}),
    "DPM++ (EDM-40)": ("edm-dpmpp-40", {"x4": "edm-dpmpp-10", "x10": "edm-dpmpp-4",
                                        "x20": "edm-dpmpp-2"}),
    "CP / CTM (EDM-40 teacher)": ("edm-dpmpp-40", {"x10": "ctm-4", "x20": "ctm-2"}),
    "RAGDP-VE (EDM-40)": ("edm-dpmpp-40", {"x4": "edm-ragdp-ve-0.75", "x10": "edm-ragdp-ve-0.875",
                                           "x20": "edm-ragdp-ve-0.95"}),
}
# The paper's average recovery rates (reference notes, from its table)
PAPER = {"DPM++ (DDPM-100)": (0.9997, 0.6114, 0.1646),
         "RAGDP-VP (DDPM-100)": (0.7258, 0.6851, 0.6398),
         "DPM++ (EDM-40)": (0.9629, 0.9184, 0.7962),
         "CP / CTM (EDM-40 teacher)": (None, 0.7593, 0.6944),
         "RAGDP-VE (EDM-40)": (1.0336, 0.9572, 0.8186)}
SPEEDUPS = ("x4", "x10", "x20")


def load(sweep: Path) -> dict[str, dict]:
    out = {}
    for p in sweep.glob("*.json"):
        if p.name == "grid.json":
            continue
        d = json.loads(p.read_text())
        if "success_rate" not in d:
            continue
        if not d.get("complete", False):
            print(f"{p}: not complete ({d.get('episodes', 0)} episodes), left out", file=sys.stderr)
            continue
        out[p.stem] = d
    return out


def cells(results: dict[str, dict]) -> dict[str, dict[str, dict]]:
    table: dict[str, dict[str, dict]] = {}
    for method, (base, configs) in METHODS.items():
        b = results.get(base)
        row = {}
        for sp in SPEEDUPS:
            r = results.get(configs.get(sp, ""))
            if r is None:
                continue
            rec = r["success_rate"] / b["success_rate"] if b and b["success_rate"] else None
            row[sp] = {"config": configs[sp], "success": r["success_rate"], "ci95": r["ci95"],
                       "episodes": r["episodes"], "recovery": rec,
                       "latency_per_action_ms": r.get("latency_per_action_ms")}
        table[method] = row
    return table


def pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.0f}%"


def mean_recovery(per_task: dict[str, dict], method: str, sp: str) -> tuple[float | None, int, int]:
    """(mean recovery over the tasks where it is defined, how many those are, how many tasks);
    None when a task lacks the cell (not run) or no task has a base success to divide by."""
    cs = [per_task[t][method].get(sp) for t in per_task]
    if any(c is None for c in cs):
        return None, 0, len(cs)
    recs = [c["recovery"] for c in cs if c["recovery"] is not None]
    return (sum(recs) / len(recs) if recs else None), len(recs), len(cs)


def cell_text(c: dict | None) -> str:
    if c is None:
        return "-"
    return f"{pct(c['recovery'])} ({pct(c['success'])} [{pct(c['ci95'][0])}, {pct(c['ci95'][1])}])"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.paper_table", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweeps", type=Path, nargs="+",
                    help="client.sweep output folders, one per task")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    loaded = {s.name: load(s) for s in args.sweeps}
    per_task = {t: cells(r) for t, r in loaded.items()}
    bases = {t: {b: r.get(b) for b in ("ddpm-100", "edm-dpmpp-40")} for t, r in loaded.items()}
    means: dict[str, dict[str, dict]] = {}
    lines = ["| method (base) | "
             + " | ".join(f"{sp} mean recovery | {sp} paper" for sp in SPEEDUPS) + " |",
             "|---" * (1 + 2 * len(SPEEDUPS)) + "|"]
    for method in METHODS:
        row = [method]
        means[method] = {}
        for sp, paper in zip(SPEEDUPS, PAPER[method]):
            m, k, n = mean_recovery(per_task, method, sp)
            means[method][sp] = {"recovery": m, "tasks": k, "of": n}
            row += [pct(m) + (f" ({k} of {n} tasks)" if m is not None and k < n else ""),
                    pct(paper)]
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "| task | method (base) | " + " | ".join(SPEEDUPS) + " |",
              "|---" * (2 + len(SPEEDUPS)) + "|"]
    for t in per_task:
        for method in METHODS:
            lines.append(f"| {t} | {method} | "
                         + " | ".join(cell_text(per_task[t][method].get(sp)) for sp in SPEEDUPS)
                         + " |")
    for t, b in bases.items():
        for name, r in b.items():
            if r:
                lines.append(f"\nbase {t} {name}: {r['successes']}/{r['episodes']} = "
                             f"{pct(r['success_rate'])} [{pct(r['ci95'][0])}, {pct(r['ci95'][1])}]")
    text = "\n".join(lines)
    print(text)
    if args.out:
        from ragdp.atomic import write_json_atomic
        write_json_atomic(args.out, {"tasks": per_task, "mean": means, "bases": bases,
                                     "paper": PAPER})


if __name__ == "__main__":
    main()
