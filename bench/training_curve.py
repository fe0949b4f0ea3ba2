"""Success against training time: evaluate a training run's snapshots on its task.

    python -m bench.training_curve --run runs/sq-edm-cpu-b64 --task square_ph \
        --sampler dpmpp --num-steps 10 --every 4000 --episodes 20 [--watch] \
        [--out bench/results/curve-square_ph.json]

Each snapshot (`RUN/snapshots/step-N/`, written by `ragdp.train --snapshots`) whose step is a
multiple of --every is evaluated with `python -m envs.evaluate` on seeds from 100000; results go
to `results/curve/<run>-step-N-<sampler>.json` (+ .jsonl) and are reused, so the script resumes
where it stopped. `--watch` keeps polling until the run's final step has been evaluated. The
summary JSON lists, per run, each point's step, training time (from the snapshot's provenance),
success and Wilson interval; a PNG plot is written beside it.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from bench.common import new_figure, save_success_plot, success_errorbar
from envs.base import EVAL_SEED_START
from ragdp.atomic import write_json_atomic


def snapshots(run: Path, every: int) -> list[tuple[int, Path]]:
    found = []
    for d in (run / "snapshots").glob("step-*"):
        step = int(d.name.split("-", 1)[1])
        if step % every == 0 and (d / "bundle.json").exists():
            found.append((step, d))
    return sorted(found)


def final_step(run: Path) -> int:
    return int(json.loads((run / "config.json").read_text())["steps"])


def point_path(out_dir: Path, run: Path, step: int, label: str) -> Path:
    return out_dir / f"{run.name}-step-{step}-{label}.json"


def finished(path: Path) -> dict | None:
    """A point's summary when it exists and says all its episodes ran (a killed evaluation
    leaves one with "complete": false, resumed on the next pass), else None."""
    try:
        r = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return r if r.get("complete") else None


def evaluate(snapshot: Path, path: Path, args) -> None:
    cmd = [sys.executable, "-m", "envs.evaluate", "--bundle", str(snapshot), "--task", args.task,
           "--sampler", args.sampler, "--episodes", str(args.episodes),
           "--seed", str(args.seed), "--workers", str(args.workers), "--out", str(path),
           "--resume", "--no-progress"]
    if args.num_steps:
        cmd += ["--num-steps", str(args.num_steps)]
    if args.leap_ratio is not None:
        cmd += ["--leap-ratio", str(args.leap_ratio)]
    print(f"evaluating {snapshot} -> {path}", file=sys.stderr, flush=True)
    subprocess.run(cmd, check=True)


def collect(runs: list[Path], out_dir: Path, label: str, every: int) -> dict:
    curves = {}
    for run in runs:
        points = []
        for step, snap in snapshots(run, every):
            path = point_path(out_dir, run, step, label)
            r = finished(path)
            if r is None:
                continue
            prov = json.loads((snap / "bundle.json").read_text())["policies"][0]["provenance"]
            points.append({"step": step, "training_time_s": prov.get("training_time_s"),
                           "final_loss": prov.get("final_loss"),
                           "episodes": r["episodes"], "successes": r["successes"],
                           "success_rate": r["success_rate"], "ci95": r["ci95"],
                           "result": str(path)})
        curves[run.name] = points
    return curves


def plot(curves: dict, path: Path, title: str) -> None:
    fig, ax = new_figure()
    for name, pts in curves.items():
        if pts:
            success_errorbar(ax, [p["training_time_s"] / 3600 for p in pts], pts, label=name)
    save_success_plot(fig, ax, path, "training time on this machine (h)", title)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.training_curve", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, nargs="+", required=True)
    ap.add_argument("--task", required=True)
    ap.add_argument("--sampler", default="dpmpp")
    ap.add_argument("--num-steps", type=int, default=10)
    ap.add_argument("--leap-ratio", type=float, default=None)
    ap.add_argument("--every", type=int, default=4000)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=EVAL_SEED_START)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--results", type=Path, default=Path("results/curve"))
    ap.add_argument("--out", type=Path, default=None,
                    help="summary JSON (default bench/results/curve-TASK.json) + .png")
    ap.add_argument("--watch", action="store_true", help="poll until every run's last step is done")
    args = ap.parse_args(argv)
    label = args.sampler + (str(args.num_steps) if args.num_steps else "") + (
        f"-r{args.leap_ratio}" if args.leap_ratio is not None else "")
    out = args.out or Path("bench/results") / f"curve-{args.task}.json"
    args.results.mkdir(parents=True, exist_ok=True)
    while True:
        pending = [(run, step, snap) for run in args.run
                   for step, snap in snapshots(run, args.every)
                   if not finished(point_path(args.results, run, step, label))]
        for run, step, snap in pending:
            evaluate(snap, point_path(args.results, run, step, label), args)
        curves = collect(args.run, args.results, label, args.every)
        summary = {"task": args.task, "sampler": args.sampler, "num_steps": args.num_steps,
                   "leap_ratio": args.leap_ratio, "episodes": args.episodes, "seed": args.seed,
                   "curves": curves}
        write_json_atomic(out, summary)
        plot(curves, out.with_suffix(".png"),
             f"{args.task}: {label}, {args.episodes} episodes per point")
        done = all(any(p["step"] == final_step(run) for p in curves[run.name]) or
                   final_step(run) % args.every for run in args.run)
        if not args.watch or (done and not pending):
            break
        if not pending:
            time.sleep(60)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
