"""Success against mean network evaluations per call: the frontier of the EDM policies (issue
18, bench/grids/frontier.yaml) or of the DDPM ones (issue 25, bench/grids/frontier-ddpm.yaml),
from client.sweep folders and, beside each retrieving row, its ablations (bench.ablate_retrieval
outputs named <task>-<config>-<zeros|scrambled>.json).

    python -m bench.frontier docs/sweeps/square_ph-frontier docs/sweeps/pusht-frontier \
        [--ablations docs/sweeps/frontier-ablation] \
        [--students docs/sweeps/square_ph docs/sweeps/pusht] [--out bench/results/frontier.json]

Prints one markdown table per task (success with its 95 % Wilson interval, mean NFE per call,
recovery = success / the base's), the mean recovery over the tasks per configuration, and
writes the JSON and a plot (PNG beside the JSON) of success against mean NFE per family.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from bench.common import write_json

FAMILIES = {"edm-dpmpp": "DPM-Solver++", "edm-ragdp-ve": "RAGDP-VE (paper)",
            "ddpm-dpmpp": "DPM-Solver++", "ddim": "DDIM", "vp": "RAGDP-VP (paper)",
            "sde": "ragdp-sde", "warm": "ragdp-warm", "auto": "ragdp-auto (removed)",
            "ctm": "CTM (distilled)"}
"""Config-name prefixes and their family in the plot: the EDM frontier
(bench/grids/frontier.yaml) and the DDPM one (bench/grids/frontier-ddpm.yaml)."""
STUDENTS = ("ctm-1", "ctm-2", "ctm-4")      # the paper sweep's Consistency Policy rows


def family(name: str) -> str:
    return next((v for k, v in FAMILIES.items() if name.startswith(k)), name)


def load(folder: Path) -> tuple[str, dict[str, dict]]:
    grid = json.loads((folder / "grid.json").read_text())
    rows = {}
    task = None
    for c in grid:
        path = folder / f"{c['name']}.json"
        if not path.exists():
            continue
        s = json.loads(path.read_text())
        if not s.get("complete"):
            continue
        task = s["task"]
        rows[c["name"]] = {"config": c, "successes": s["successes"], "episodes": s["episodes"],
                           "success": s["success_rate"], "ci95": s["ci95"],
                           "nfe": s["nfe_per_call"], "reference": c.get("reference")}
    return task, rows


def students(folders: list[Path], task: str) -> dict[str, dict]:
    """The distilled student's rows (ctm-N.json) of the given paper sweep folders that ran
    `task`: the same evaluation seeds; the caller vouches for the same teacher (a student the
    shipped bundles do not carry)."""
    rows: dict[str, dict] = {}
    for folder, name in ((f, n) for f in folders for n in STUDENTS):
        path = folder / f"{name}.json"
        if not path.exists():
            continue
        s = json.loads(path.read_text())
        if s.get("task") == task and s.get("complete", True) and s.get("episodes"):
            rows[name] = {"config": {"name": name, "from": str(path)},
                          "successes": s["successes"], "episodes": s["episodes"],
                          "success": s["success_rate"], "ci95": s["ci95"],
                          "nfe": s["nfe_per_call"], "reference": "base", "from": str(path)}
    return rows


def ablations(folder: Path | None, task: str) -> dict[str, dict]:
    out: dict[str, dict] = {}
    if folder is None or not folder.exists():
        return out
    for path in sorted(folder.glob(f"{task}-*.json")):
        s = json.loads(path.read_text())
        if not s.get("complete"):
            continue
        name, chunk = path.stem[len(task) + 1:].rsplit("-", 1)
        out.setdefault(name, {})[chunk] = {"successes": s["successes"], "episodes": s["episodes"],
                                           "success": s["success_rate"], "ci95": s["ci95"]}
    return out


def pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.0f} %"


def table(task: str, rows: dict, abl: dict) -> list[str]:
    base = next((r for r in rows.values() if r["reference"] is None), None)
    lines = [f"**{task}** (base {base['config']['name']}: {base['successes']}/{base['episodes']})"
             if base else f"**{task}**", "",
             "| config | mean NFE | success | 95 % CI | recovery | zero chunk | scrambled chunk |",
             "|---|---|---|---|---|---|---|"]
    for name, r in sorted(rows.items(), key=lambda kv: (kv[1]["nfe"], kv[0])):
        rec = r["success"] / base["success"] if base and base["success"] else None
        r["recovery"] = rec
        a = abl.get(name, {})
        cells = [f"{a[k]['successes']}/{a[k]['episodes']}" if k in a else "" for k in
                 ("zeros", "scrambled")]
        lo, hi = r["ci95"]
        lines.append(f"| {name} | {r['nfe']:.2f} | {r['successes']}/{r['episodes']} | "
                     f"[{100 * lo:.0f}, {100 * hi:.0f}] % | {pct(rec)} | {cells[0]} | "
                     f"{cells[1]} |")
    return lines


def plot(results: dict, out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    tasks = list(results)
    fig, axes = plt.subplots(1, len(tasks), figsize=(6.2 * len(tasks), 4.2), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        rows = results[task]["rows"]
        groups: dict[str, list] = {}
        for name, r in rows.items():
            if r["reference"] is None:
                ax.axhline(r["success"], color="grey", ls="--", lw=1,
                           label=f"base ({r['nfe']:.0f} NFE)")
                continue
            groups.setdefault(family(name), []).append(r)
        for fam, rs in sorted(groups.items()):
            rs = sorted(rs, key=lambda r: r["nfe"])
            xs, ys = [r["nfe"] for r in rs], [r["success"] for r in rs]
            err = [[y - r["ci95"][0] for y, r in zip(ys, rs)],
                   [r["ci95"][1] - y for y, r in zip(ys, rs)]]
            ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, label=fam,
                        color=f"C{list(FAMILIES.values()).index(fam) % 10}"
                        if fam in FAMILIES.values() else None)
        ax.set_xscale("log", base=2)
        ax.set_xlabel("network evaluations per call (mean)")
        ax.set_ylabel("success (95 % Wilson CI)")
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(task)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.frontier", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweeps", type=Path, nargs="+")
    ap.add_argument("--ablations", type=Path, default=None)
    ap.add_argument("--students", type=Path, nargs="*", default=[],
                    help="paper sweep folders whose ctm-N.json rows (a CTM student of the same "
                         "teacher, same seeds) join their task's table")
    ap.add_argument("--out", type=Path, default=Path("bench/results/frontier.json"))
    args = ap.parse_args(argv)
    results: dict = {}
    for folder in args.sweeps:
        task, rows = load(folder)
        if task is None:
            continue
        rows.update(students(args.students, task))
        abl = ablations(args.ablations, task)
        print("\n".join(table(task, rows, abl)) + "\n")
        results[task] = {"folder": str(folder), "rows": rows, "ablations": abl}
    names = sorted({n for t in results.values() for n in t["rows"]})
    mean = {}
    for n in names:
        recs = [t["rows"][n].get("recovery") for t in results.values() if n in t["rows"]]
        if recs and all(r is not None for r in recs) and len(recs) == len(results):
            mean[n] = {"recovery": sum(recs) / len(recs),
                       # a task above its base cannot make up for one below it
                       "recovery_capped": sum(min(r, 1.0) for r in recs) / len(recs),
                       "nfe": sum(t["rows"][n]["nfe"] for t in results.values()) / len(recs)}
    print(f"| config | mean NFE | mean recovery over {len(results)} tasks | each task capped at "
          f"100 % |\n|---|---|---|---|")
    for n, m in sorted(mean.items(), key=lambda kv: (kv[1]["nfe"], kv[0])):
        print(f"| {n} | {m['nfe']:.2f} | {pct(m['recovery'])} | {pct(m['recovery_capped'])} |")
    write_json(args.out, {"tasks": results, "mean_recovery": mean})
    plot(results, args.out.with_suffix(".png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
