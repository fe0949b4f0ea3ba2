"""What --video costs in a real rollout: a run with --video against the same seeds without.

    python -m client.rollout --task pusht --video DIR --episodes 8 --out results/v.json
    python -m client.rollout --task pusht --episodes 8 --out results/p.json
    python -m bench.video_runs results/v.json results/p.json [--out bench/results/video-runs.json]

Per seed: whether both runs made the same episode (length and outcome; the largest difference
of a score such as Push-T's coverage beside it: float noise of the server's batching), both
wall times,
the extra, the recorded video's frames (decoded) and each run's median call latency; then the
extra wall time per recorded frame and per recorded episode, and the median call latency of the
recorded and the unrecorded episodes in each run. Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

from envs.runner import read_records, records_path
from envs.video import read_video
from ragdp.atomic import write_json_atomic


def compare(video_run: Path, plain_run: Path) -> dict:
    summary = json.loads(video_run.read_text())
    a = {r.seed: r for r in read_records(records_path(video_run))}
    b = {r.seed: r for r in read_records(records_path(plain_run))}
    frames = {}
    for v in summary.get("videos", []):
        seed = int(Path(v).name.split("-seed")[1].split("-")[0])
        frames[seed] = read_video(v)
    rows = []
    for seed in sorted(set(a) & set(b)):
        ra, rb = a[seed], b[seed]
        rows.append({"seed": seed, "length": ra.length, "recorded": seed in frames,
                     "same_episode": (ra.length, ra.success) == (rb.length, rb.success),
                     # the server batches rows differently from run to run: float noise
                     "score_diff": max((abs(ra.score[k] - rb.score.get(k, np.nan))
                                        for k in ra.score), default=0.0),
                     "video_wall_s": ra.wall_s, "plain_wall_s": rb.wall_s,
                     "extra_s": round(ra.wall_s - rb.wall_s, 3),
                     "frames": list(frames[seed]) if seed in frames else None,
                     "call_p50_ms_video_run": float(np.median(ra.call_ms)),
                     "call_p50_ms_plain_run": float(np.median(rb.call_ms))})
    rec = [r for r in rows if r["recorded"]]
    other = [r for r in rows if not r["recorded"]]
    out = {"video_run": str(video_run), "plain_run": str(plain_run), "task": summary["task"],
           "num_envs": summary.get("num_envs"), "rows": rows,
           "same_episodes": all(r["same_episode"] for r in rows),
           "frames_match_lengths": all(r["frames"][0] == r["length"] + 1 for r in rec)}
    if rec:
        extra = sum(r["extra_s"] for r in rec)
        out["extra_ms_per_frame"] = 1e3 * extra / sum(r["length"] + 1 for r in rec)
        out["extra_s_per_recorded_episode"] = extra / len(rec)
    for name, group in (("recorded", rec), ("unrecorded", other)):
        if group:
            out[f"call_p50_ms_{name}"] = {
                "video_run": float(np.median([r["call_p50_ms_video_run"] for r in group])),
                "plain_run": float(np.median([r["call_p50_ms_plain_run"] for r in group]))}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.video_runs", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("video_run", type=Path)
    ap.add_argument("plain_run", type=Path)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    out = compare(args.video_run, args.plain_run)
    out["load_at_report"] = list(os.getloadavg())
    for r in out["rows"]:
        print(f"seed {r['seed']} length {r['length']} {'video' if r['recorded'] else '     '} "
              f"same {r['same_episode']} wall {r['video_wall_s']:.2f} vs {r['plain_wall_s']:.2f}"
              f" s, call p50 {r['call_p50_ms_video_run']:.0f} vs "
              f"{r['call_p50_ms_plain_run']:.0f} ms, frames {r['frames']}")
    out["max_score_diff"] = max((r["score_diff"] for r in out["rows"]), default=0.0)
    keys = ("same_episodes", "max_score_diff", "frames_match_lengths", "extra_ms_per_frame",
            "extra_s_per_recorded_episode", "call_p50_ms_recorded", "call_p50_ms_unrecorded")
    print(json.dumps({k: out[k] for k in keys if k in out}))
    if args.out:
        write_json_atomic(args.out, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
