"""Real-time results in one table and one plot: success against delay per mode, and success
against wall-clock latency per request (from client.sweep folders of real-time runs).

    python -m bench.realtime runs/realtime/pusht-delay runs/realtime/square_ph-delay \
        [--latency runs/realtime/pusht-latency ...] [--out bench/results/realtime]

Writes OUT.json (every configuration: task, policy, request, mode, aggregate, delay, success
with its 95 % interval, stalls, idle steps, jerks, time to success, call latency), OUT.md (the
tables docs/results.md shows) and OUT-delay.png / OUT-latency.png.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from bench.common import write_json
from ragdp.errors import cli


def rows_of(folder: Path) -> list[dict[str, Any]]:
    """One row per finished real-time configuration of a sweep folder."""
    grid = json.loads((folder / "grid.json").read_text())
    out = []
    for c in grid:
        path = folder / f"{c['name']}.json"
        if not path.exists():
            continue
        s = json.loads(path.read_text())
        rt, cfg = s.get("realtime"), s.get("realtime_config")
        if not rt or not cfg or not s.get("episodes"):
            continue
        out.append({
            "task": s["task"], "config": c["name"], "policy": s["policy"],
            "request": f"{s['sampler']}-{s['num_steps']}", "mode": cfg["mode"],
            "aggregate": cfg["aggregate"], "delay_steps": cfg["delay_steps"],
            "delay_ms": cfg["delay_ms"], "episodes": s["episodes"], "complete": s["complete"],
            "successes": s["successes"], "success": s["success_rate"], "ci95": s["ci95"],
            "stalls": rt["stalls"], "idle_steps": rt["idle_steps"],
            "delay_p50": rt["delay_steps"]["p50"], "boundary_jerk": rt["boundary_jerk"],
            "within_jerk": rt["within_jerk"], "jerk_ratio": rt["jerk_ratio"],
            "time_to_success_s": rt["time_to_success_s"],
            "call_p50_ms": s["call_latency_ms"]["p50"], "call_p99_ms": s["call_latency_ms"]["p99"],
            "nfe": s["nfe_per_call"]})
    return out


MODES = (("prefix", "latest"), ("async", "latest"), ("async", "average"), ("async", "weighted"),
         ("sync", "latest"))
"""The modes of the tables and plots (mode, aggregate), in their colour order."""


def label(mode: str, aggregate: str) -> str:
    """A mode as the tables and plots name it: `async weighted`, or the mode alone."""
    return mode if aggregate == "latest" else f"{mode} {aggregate}"


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.0f}"


def _f(v: float | None, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


def tables(rows: list[dict]) -> str:
    """Success against delay (the default request), per task, policy and mode; then every
    other row in full."""
    lines = []
    default = [r for r in rows if r["request"].startswith("ragdp-warm")]
    for task in sorted({r["task"] for r in default}):
        for policy in sorted({r["policy"] for r in default if r["task"] == task}):
            rs = [r for r in default if r["task"] == task and r["policy"] == policy
                  and r["delay_steps"] is not None]
            delays = sorted({r["delay_steps"] for r in rs})
            lines += [f"**{policy}** (default request, 50 episodes each; success % "
                      "[95 % interval], then boundary / within jerk)", "",
                      "| mode | " + " | ".join(f"d = {d}" for d in delays) + " |",
                      "|---|" + "---|" * len(delays)]
            for mode, agg in MODES:
                cells = []
                for d in delays:
                    r = next((x for x in rs if x["mode"] == mode and x["aggregate"] == agg
                              and x["delay_steps"] == d), None)
                    cells.append("-" if r is None else
                                 f"{_pct(r['success'])} [{_pct(r['ci95'][0])}, "
                                 f"{_pct(r['ci95'][1])}] {_f(r['jerk_ratio'], '.1f')}")
                lines.append(f"| {label(mode, agg)} | " + " | ".join(cells) + " |")
            lines.append("")
    lines += ["| task | policy | request | mode | delay | success | 95 % CI | stalls / ep | "
              "idle / ep | jerk b / w | t success s | call p50 / p99 ms |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        delay = f"{r['delay_steps']} steps" if r["delay_steps"] is not None else \
            f"measured + {r['delay_ms']:g} ms (p50 {_f(r['delay_p50'], '.0f')} steps)"
        lines.append(f"| {r['task']} | {r['policy']} | {r['request']} | "
                     f"{label(r['mode'], r['aggregate'])} | {delay} | "
                     f"{r['successes']}/{r['episodes']} | [{_pct(r['ci95'][0])}, "
                     f"{_pct(r['ci95'][1])}] | {_f(r['stalls'], '.1f')} | "
                     f"{_f(r['idle_steps'], '.1f')} | {_f(r['jerk_ratio'])} | "
                     f"{_f(r['time_to_success_s'], '.1f')} | {_f(r['call_p50_ms'], '.0f')} / "
                     f"{_f(r['call_p99_ms'], '.0f')} |")
    return "\n".join(lines) + "\n"


def wall_latency(r: dict) -> float:
    """A timed row's latency as the robot sees it: the call's p50 plus the delay both ways."""
    return (r["call_p50_ms"] or 0) + 2 * r["delay_ms"]


def plots(rows: list[dict], out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fixed = [r for r in rows if r["delay_steps"] is not None and
             r["request"].startswith("ragdp-warm")]
    panels = sorted({(r["task"], r["policy"]) for r in fixed})
    if panels:
        fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False)
        for ax, (task, policy) in zip(axes[0], panels):
            for i, (mode, agg) in enumerate(MODES):
                rs = sorted((r for r in fixed if (r["task"], r["policy"]) == (task, policy)
                             and r["mode"] == mode and r["aggregate"] == agg),
                            key=lambda r: r["delay_steps"])
                if rs:
                    ys = [r["success"] for r in rs]
                    err = [[max(0, y - r["ci95"][0]) for y, r in zip(ys, rs)],
                           [max(0, r["ci95"][1] - y) for y, r in zip(ys, rs)]]
                    ax.errorbar([r["delay_steps"] for r in rs], ys, yerr=err, marker="o",
                                capsize=2, color=f"C{i}")
            ax.set_title(policy, fontsize=9)
            ax.set_xlabel("delay d (control steps)")
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
        axes[0][0].set_ylabel("success (95 % Wilson CI)")
        # one legend for every panel, the same colour per mode in each
        handles = [plt.Line2D([], [], color=f"C{i}", marker="o", label=label(mode, agg))
                   for i, (mode, agg) in enumerate(MODES)]
        axes[0][-1].legend(handles=handles, fontsize=7)
        fig.tight_layout()
        fig.savefig(out.with_name(out.name + "-delay.png"), dpi=120)
        plt.close(fig)
    timed = [r for r in rows if r["delay_steps"] is None]
    if timed:
        tasks = sorted({r["task"] for r in timed})
        fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.8), squeeze=False)
        for ax, task in zip(axes[0], tasks):
            for key in sorted({(r["policy"], r["request"]) for r in timed if r["task"] == task}):
                rs = sorted((r for r in timed if (r["policy"], r["request"]) == key
                             and r["task"] == task), key=wall_latency)
                xs = [wall_latency(r) for r in rs]
                ax.plot(xs, [r["success"] for r in rs], marker="o",
                        label=f"{key[0].rsplit('-', 1)[-1]} {key[1]}")
            ax.set_xscale("log")
            ax.set_xlabel("call latency + 2 x network delay, p50 (ms)")
            ax.set_title(f"{task}: prefix mode on this CPU", fontsize=9)
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        axes[0][0].set_ylabel("success")
        fig.tight_layout()
        fig.savefig(out.with_name(out.name + "-latency.png"), dpi=120)
        plt.close(fig)


@cli("python -m bench.realtime", needs=("client",))
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.realtime", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--out", type=Path, default=Path("bench/results/realtime"))
    args = ap.parse_args(argv)
    rows = [r for f in args.folders for r in rows_of(f)]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out.with_suffix(".json"), {"rows": rows,
                                               "folders": [str(f) for f in args.folders]})
    args.out.with_suffix(".md").write_text(tables(rows))
    plots(rows, args.out)
    print(tables(rows))


if __name__ == "__main__":
    main()
