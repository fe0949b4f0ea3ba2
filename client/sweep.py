"""Speed/accuracy sweeps: the paper's grid (or your own) against a running server.

    python -m client.sweep --task square_ph --grid paper [--episodes 50] [--server URL]
        [--out DIR] [--num-envs 4]     # default DIR: sweeps/TASK-GRID under $RAGDP_RESULTS,
                                       # else under ~/.local/share/ragdp/results (a grid
                                       # file: TASK-GRID-HASH, a hash of its configurations)
    python -m client.sweep --task square_ph --grid my_grid.yaml

The paper grid, per task (policies "<task>-ddpm" and "<task>-edm"):
  DDPM policy: ddpm-100 (base); dpmpp at 25, 10, 5 steps; ragdp-vp (DDPM-100 schedule) at
               r = 0.75, 0.9, 0.95 (25, 10, 5 steps)
  EDM policy:  dpmpp-40 (base); dpmpp at 10, 4, 2 steps; ragdp-ve at r = 0.75, 0.875, 0.95
  CTM policy:  ctm at 1..4 steps, when the server offers a "<task>-ctm" policy
A custom grid is a YAML or JSON list of {name, policy, sampler, num_steps?, leap_ratio?,
base?, start_sigma?, retrieval_k?, reference?, realtime?}: `policy` is a full name or a suffix
after "<task>-"; `reference` names the config whose success is the recovery-rate denominator
(a config without one is its own); `realtime` ({mode, delay_steps?, delay_ms?, threshold?,
aggregate?}, envs/realtime.py) runs that configuration on the simulated clock (`--realtime`
and its flags: every configuration without one of its own).

Every configuration is one rollout with its own result file in OUT/, so a sweep resumes
configuration by configuration (and inside an unfinished one, episode by episode). At the end
it writes OUT/table.md, OUT/table.csv and the plots OUT/success_vs_steps.png and
OUT/success_vs_latency.png. `--video DIR [--video-episodes N]`: every configuration's first N
episodes as MP4s in DIR (client.rollout's --video; the request is in each file's name).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import sys
from pathlib import Path
from typing import Any

from envs.base import EVAL_SEED_START
from envs.realtime import Realtime, add_realtime_arguments, realtime_from_args
from envs.runner import add_max_steps_argument, check_same_run, default_results_dir
from envs.tasks import get_task, task_names
from envs.video import add_video_arguments
from ragdp.errors import ConfigError, EpisodesFailed, cli
from ragdp.extras import require
from ragdp_wire.contract import SAMPLING_FIELDS, PolicyInfo, SamplingRequest

from .rollout import add_server_args, plan_run, rollout, server_policies


def paper_grid() -> list[dict[str, Any]]:
    g: list[dict[str, Any]] = [{"name": "ddpm-100", "policy": "ddpm", "sampler": "ddpm",
                                "num_steps": 100}]
    for n in (25, 10, 5):
        g.append({"name": f"ddpm-dpmpp-{n}", "policy": "ddpm", "sampler": "dpmpp",
                  "num_steps": n, "reference": "ddpm-100"})
    for r in (0.75, 0.9, 0.95):
        g.append({"name": f"ddpm-ragdp-vp-{r}", "policy": "ddpm", "sampler": "ragdp-vp",
                  "num_steps": 100, "leap_ratio": r, "base": "ddpm", "reference": "ddpm-100"})
    g.append({"name": "edm-dpmpp-40", "policy": "edm", "sampler": "dpmpp", "num_steps": 40})
    for n in (10, 4, 2):
        g.append({"name": f"edm-dpmpp-{n}", "policy": "edm", "sampler": "dpmpp",
                  "num_steps": n, "reference": "edm-dpmpp-40"})
    for r in (0.75, 0.875, 0.95):
        g.append({"name": f"edm-ragdp-ve-{r}", "policy": "edm", "sampler": "ragdp-ve",
                  "num_steps": 40, "leap_ratio": r, "reference": "edm-dpmpp-40"})
    for n in (1, 2, 4):
        g.append({"name": f"ctm-{n}", "policy": "ctm", "sampler": "ctm", "num_steps": n,
                  "reference": "edm-dpmpp-40", "optional": True})
    return g


def demo_grid() -> list[dict[str, Any]]:
    """ragdp's headline on one screen: the EDM policy's 40-step base; the shipped default,
    ragdp-warm at 2 network evaluations, beside DPM-Solver++ at the same 2; and the paper's
    RAGDP-VE at 5."""
    return [
        {"name": "base-dpmpp-40", "policy": "edm", "sampler": "dpmpp", "num_steps": 40},
        {"name": "ragdp-warm-2", "policy": "edm", "sampler": "ragdp-warm", "num_steps": 2,
         "start_sigma": 2.0, "reference": "base-dpmpp-40"},
        {"name": "dpmpp-2", "policy": "edm", "sampler": "dpmpp", "num_steps": 2,
         "reference": "base-dpmpp-40"},
        {"name": "ragdp-ve-0.875", "policy": "edm", "sampler": "ragdp-ve", "num_steps": 40,
         "leap_ratio": 0.875, "reference": "base-dpmpp-40"},
    ]


GRIDS = {"paper": paper_grid, "demo": demo_grid}


def load_grid(spec: str) -> list[dict[str, Any]]:
    if spec in GRIDS:
        return GRIDS[spec]()
    text = Path(spec).read_text()
    if spec.endswith((".yaml", ".yml")):
        import yaml
        grid = yaml.safe_load(text)
    else:
        grid = json.loads(text)
    if not isinstance(grid, list) or not all(isinstance(c, dict) and "name" in c and "policy" in c
                                             and "sampler" in c for c in grid):
        raise ConfigError(f"{spec}: a grid is a list of {{name, policy, sampler, ...}} entries")
    names = [c["name"] for c in grid]
    if len(set(names)) != len(names):
        raise ConfigError(f"{spec}: configuration names must be unique")
    return grid


def grid_dir_name(task: str, spec: str, configs: list[dict]) -> str:
    """A sweep's default folder: TASK-GRID, and for a grid file a short hash of its
    configurations, so that an edited grid file gets a folder of its own instead of meeting
    the old results (which a changed configuration could not resume anyway)."""
    if spec in GRIDS:
        return f"{task}-{spec}"
    digest = hashlib.sha256(json.dumps(configs, sort_keys=True).encode()).hexdigest()[:8]
    return f"{task}-{Path(spec).stem}-{digest}"


def resolve_grid(grid: list[dict], task: str, offered: dict[str, PolicyInfo]) -> list[dict]:
    """Full policy names; drop optional configs whose policy or sampler is not served."""
    out = []
    for c in grid:
        name = c["policy"] if c["policy"] in offered else f"{task}-{c['policy']}"
        ok = name in offered and c["sampler"] in offered[name].samplers
        if not ok:
            if c.get("optional"):
                continue
            raise ConfigError(f"configuration {c['name']!r}: no policy {name!r} with sampler "
                              f"{c['sampler']!r} is offered (offered: "
                              f"{ {k: v.samplers for k, v in offered.items()} })")
        out.append({**c, "policy": name})
    return out


def config_realtime(c: dict, default: Realtime | None) -> Realtime | None:
    """A configuration's real-time settings: its own `realtime` entry, else `default`."""
    if "realtime" not in c:
        return default
    try:
        return Realtime(**c["realtime"]) if c["realtime"] else None
    except (TypeError, ValueError) as e:
        raise ConfigError(f"configuration {c['name']!r}: realtime: {e}") from None


def table_rows(configs: list[dict], results: dict[str, dict]) -> list[dict[str, Any]]:
    rows = []
    for c in configs:
        s = results[c["name"]]
        ref = results.get(c.get("reference", c["name"]))
        base_rate = ref["success_rate"] if ref else None
        recovery = (s["success_rate"] / base_rate) if base_rate else None
        rows.append({
            "config": c["name"], "policy": c["policy"], "sampler": c["sampler"],
            "num_steps": s.get("num_steps"), "leap_ratio": s.get("leap_ratio"),
            "episodes": s["episodes"], "errors": s["errors"], "success": s["success_rate"],
            "ci_low": s["ci95"][0], "ci_high": s["ci95"][1], "recovery": recovery,
            "nfe": s["nfe_per_call"], "latency_p50_ms": s["call_latency_ms"]["p50"],
            "latency_per_action_ms": s["latency_per_action_ms"],
            "coverage": s.get("mean_max_coverage"),
            **realtime_columns(s),
        })
    return rows


def realtime_columns(s: dict) -> dict[str, Any]:
    """A real-time result's columns (none for a result of the waiting simulator)."""
    rt, cfg = s.get("realtime"), s.get("realtime_config")
    if not rt or not cfg:
        return {}
    return {"mode": cfg["mode"], "delay_steps": cfg.get("delay_steps"),
            "delay_ms": cfg.get("delay_ms"), "aggregate": cfg.get("aggregate"),
            "delay_p50": rt["delay_steps"]["p50"], "stalls": rt["stalls"],
            "idle_steps": rt["idle_steps"], "jerk_ratio": rt["jerk_ratio"],
            "time_to_success_s": rt["time_to_success_s"]}


def _fmt(v: Any, pct: bool = False) -> str:
    if v is None:
        return "-"
    if pct:
        return f"{100 * v:.1f}%"
    return f"{v:.1f}" if isinstance(v, float) else str(v)


def write_table(rows: list[dict], out: Path) -> None:
    with open(out / "table.csv", "w", newline="") as f:
        fields = list(dict.fromkeys(k for r in rows for k in r))
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    lines = ["| config | sampler | NFE | success | 95% CI | recovery | latency p50 (ms/call) | "
             "ms/action | episodes (errors) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['config']} | {r['sampler']} | {_fmt(r['nfe'])} | "
                     f"{_fmt(r['success'], True)} | "
                     f"[{_fmt(r['ci_low'], True)}, {_fmt(r['ci_high'], True)}] | "
                     f"{_fmt(r['recovery'], True)} | "
                     f"{_fmt(r['latency_p50_ms'])} | {_fmt(r['latency_per_action_ms'])} | "
                     f"{r['episodes']} ({r['errors']}) |")
    timed = [r for r in rows if "mode" in r]
    if timed:
        lines += ["", "| config | real time | delay steps (p50) | stalls / episode | idle steps "
                  "/ episode | boundary / within jerk | time to success (s) |",
                  "|---|---|---|---|---|---|---|"]
        for r in timed:
            lines.append(f"| {r['config']} | {r['mode']} {r['aggregate']} | "
                         f"{_fmt(r['delay_p50'])} | {_fmt(r['stalls'])} | "
                         f"{_fmt(r['idle_steps'])} | {_fmt(r['jerk_ratio'])} | "
                         f"{_fmt(r['time_to_success_s'])} |")
    (out / "table.md").write_text("\n".join(lines) + "\n")


def family(r: dict) -> str:
    return f"{r['sampler']} ({r['policy'].rsplit('-', 1)[-1]})"


def write_plots(rows: list[dict], out: Path, task: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(family(r), []).append(r)
    for x_key, label, fname in (("nfe", "network evaluations per action chunk",
                                 "success_vs_steps.png"),
                                ("latency_p50_ms", "round-trip latency per call, p50 (ms)",
                                 "success_vs_latency.png")):
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        for name, rs in sorted(groups.items()):
            rs = sorted((r for r in rs if r[x_key]), key=lambda r: r[x_key])
            if not rs:
                continue
            xs = [r[x_key] for r in rs]
            ys = [r["success"] for r in rs]
            # clamped: summaries written before wilson_interval pinned its edges can hold an
            # upper bound a rounding error below a 100 % success rate
            err = [[max(0.0, y - r["ci_low"]) for y, r in zip(ys, rs)],
                   [max(0.0, r["ci_high"] - y) for y, r in zip(ys, rs)]]
            ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, label=name)
        ax.set_xscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("success rate (95% Wilson CI)")
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(f"{task}: success against {'steps' if x_key == 'nfe' else 'latency'}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / fname, dpi=120)
        plt.close(fig)


def run_grid(task: str, configs: list[dict], out: Path, *, server: str, episodes: int,
             seed: int, num_envs: int, max_steps: int | None = None, api_key: str | None = None,
             timeout_s: float = 60.0, budget_s: float = 20.0,
             progress: bool = True, ray: str | None = None, video: Path | None = None,
             video_episodes: int = 4, video_size: tuple[int, int] | None = None,
             overwrite: bool = False,
             realtime: Realtime | None = None) -> list[dict[str, Any]]:
    """Run every configuration (reusing finished rows of the same configuration; with
    `overwrite`, running each again from scratch), then write the table and the plots into
    `out`; returns the rows."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "grid.json").write_text(json.dumps(configs, indent=1))
    results: dict[str, dict] = {}
    for i, c in enumerate(configs, 1):
        path = out / f"{c['name']}.json"
        request = SamplingRequest(**{k: c.get(k) for k in SAMPLING_FIELDS})
        rt = config_realtime(c, realtime)
        if path.exists() and not overwrite:
            prev = json.loads(path.read_text())
            policy, resolved = plan_run(task, server, request, api_key, timeout_s, budget_s,
                                        c["policy"], check=False)
            header = {"task": task, "policy": policy.name,
                      "policy_fingerprint": policy.fingerprint or None, **resolved.as_dict(),
                      "max_steps": max_steps or get_task(task).max_steps, "seeds": [seed],
                      "realtime_config": rt.as_dict() if rt else None}
            check_same_run(path, prev, header)
            if prev.get("complete") and prev["episodes"] == episodes:
                results[c["name"]] = prev
                print(f"[{i}/{len(configs)}] {c['name']}: done earlier", file=sys.stderr)
                continue
        print(f"[{i}/{len(configs)}] {c['name']}", file=sys.stderr)
        try:
            results[c["name"]] = rollout(task, server, request, episodes, seed, num_envs, path,
                                         resume=not overwrite, overwrite=overwrite,
                                         api_key=api_key, timeout_s=timeout_s,
                                         budget_s=budget_s, max_steps=max_steps, progress=progress,
                                         ray=ray, policy=c["policy"], video=video,
                                         video_episodes=video_episodes,
                                         video_size=video_size, realtime=rt)
        except KeyboardInterrupt:
            print(f"interrupted in {c['name']}: rerun the same command to resume",
                  file=sys.stderr)
            raise
    rows = table_rows(configs, results)
    write_table(rows, out)
    write_plots(rows, out, task)
    return rows


@cli("python -m client.sweep", needs=("client",))
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m client.sweep", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", required=True, choices=task_names())
    ap.add_argument("--grid", default="paper", help='"paper", "demo" or a YAML/JSON grid file')
    add_server_args(ap, timeout=60.0)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=EVAL_SEED_START)
    ap.add_argument("--num-envs", type=int, default=4)
    add_max_steps_argument(ap)
    ap.add_argument("--out", type=Path, default=None,
                    help="default: sweeps/TASK-GRID under $RAGDP_RESULTS (a grid file's name "
                         "also holds a short hash of its configurations)")
    ap.add_argument("--overwrite", action="store_true",
                    help="run every configuration again, replacing its finished result")
    ap.add_argument("--no-progress", action="store_true")
    add_video_arguments(ap)
    add_realtime_arguments(ap)
    args = ap.parse_args(argv)
    if args.ray:
        require("python -m client.sweep --ray", "ray")
    try:
        realtime = realtime_from_args(args)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    offered = {p.name: p for p in server_policies(args.server, args.api_key, args.timeout,
                                                   args.retry_budget)}
    configs = resolve_grid(load_grid(args.grid), args.task, offered)
    out = args.out or default_results_dir() / "sweeps" / grid_dir_name(args.task, args.grid,
                                                                      configs)
    rows = run_grid(args.task, configs, out, server=args.server, episodes=args.episodes,
                    seed=args.seed, num_envs=args.num_envs, max_steps=args.max_steps,
                    api_key=args.api_key, timeout_s=args.timeout, budget_s=args.retry_budget,
                    progress=not args.no_progress, ray=args.ray, video=args.video,
                    video_episodes=args.video_episodes, video_size=args.video_size,
                    overwrite=args.overwrite, realtime=realtime)
    print((out / "table.md").read_text())
    print(f"sweep results in {out}", file=sys.stderr)
    if any(r["errors"] for r in rows):
        raise EpisodesFailed("some episodes ended in errors: rerun the same command to retry "
                             "them")
    return 0


if __name__ == "__main__":
    sys.exit(main())
