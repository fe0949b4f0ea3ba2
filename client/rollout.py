"""Roll a policy out over the network and measure success rate and latency.

    python -m client.rollout --task square_ph [--server http://127.0.0.1:8000 | grpc://127.0.0.1:50051]
        [--policy NAME] [--sampler ragdp-ve] [--leap-ratio 0.75] [--num-steps 40] [--base dpmpp]
        [--episodes 50] [--seed 100000] [--num-envs 4] [--out results/NAME.json] [--resume]

Environments run in parallel worker processes (one client connection each), so concurrent
requests reach the server and its batching. Every finished episode is appended to
OUT.jsonl as it ends; --resume continues an interrupted run without repeating finished seeds;
Ctrl-C leaves a valid partial result. An episode whose calls keep failing after the retries is
recorded as an error, counted apart, never as a success.

Exit status: 0 all episodes finished; 1 some ended in errors (--resume retries them);
2 a configuration the server would reject; 130 interrupted.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
from pathlib import Path
from typing import Any

from envs.base import EVAL_SEED_START
from envs.episode import Chunk, call_seed
from envs.runner import (
    ResumeMismatch,
    WorkerSetupError,
    begin_run,
    run_episodes,
    run_summary,
    write_json_atomic,
)
from envs.tasks import get_task, task_names

from .transport import ActParams, RequestRejected, RetryPolicy, ServerUnavailable, connect


class RemotePolicy:
    """An act-function that asks the server; per-call seeds derive from the episode seed."""

    def __init__(self, server: str, api_key: str | None, timeout_s: float, retries: int,
                 params: ActParams):
        self.client = connect(server, api_key, timeout_s, RetryPolicy(attempts=retries + 1))
        self.params = params
        self.episode_seed, self.calls = 0, 0

    def begin_episode(self, seed: int) -> None:
        self.episode_seed, self.calls = seed, 0

    def __call__(self, obs) -> Chunk:
        reply = self.client.act(obs, self.params, call_seed(self.episode_seed, self.calls))
        self.calls += 1
        return Chunk(reply.actions, reply.info)


def _make_remote(*args) -> RemotePolicy:
    return RemotePolicy(*args)


def choose_policy(policies: list[dict], task: str, name: str | None) -> dict:
    if name is not None:
        for p in policies:
            if p["name"] == name:
                return p
        raise SystemExit(f"the server has no policy {name!r}; it serves "
                         f"{[p['name'] for p in policies]}")
    matching = [p for p in policies if p["task"] == task] or policies
    if len(matching) != 1:
        raise SystemExit(f"the server serves {[p['name'] for p in matching]} for {task!r}: "
                         f"choose one with --policy")
    return matching[0]


def check_compatible(policy: dict, task: str) -> None:
    spec = get_task(task)
    keys, dims = list(policy["observation_keys"]), dict(policy["observation_dims"])
    if keys != list(spec.obs_keys) or any(int(dims[k]) != spec.obs_dims[k] for k in keys):
        raise SystemExit(f"policy {policy['name']!r} observes {keys} {dims}, but task {task!r} "
                         f"provides {list(spec.obs_keys)} {spec.obs_dims}")
    if int(policy["action_dim"]) != spec.action_dim:
        raise SystemExit(f"policy {policy['name']!r} outputs {policy['action_dim']}-d actions; "
                         f"task {task!r} takes {spec.action_dim}")


def check_request(policy: dict, params: ActParams) -> None:
    """Catch what the server would reject for every call before any episode starts."""
    name = policy["name"]
    if params.sampler is not None and params.sampler not in policy["samplers"]:
        raise SystemExit(f"sampler {params.sampler!r} is not offered by {name}: it serves "
                         f"{policy['samplers']}")
    if params.num_steps is not None and not 1 <= params.num_steps <= int(policy["max_steps"]):
        raise SystemExit(f"--num-steps must be in [1, {policy['max_steps']}] for {name}")
    if params.leap_ratio is not None and not 0 <= params.leap_ratio < 1:
        raise SystemExit("--leap-ratio must be in [0, 1)")


def format_summary(s: dict[str, Any]) -> str:
    def ms(d: dict, k: str) -> str:
        return "-" if d.get(k) is None else f"{d[k]:.1f}"
    lo, hi = s["ci95"]
    rate = "-" if s["success_rate"] is None else f"{s['success_rate']:.3f}"
    rows = [
        ("policy / sampler", f"{s['policy']} / {s['sampler']} steps={s['num_steps']} "
                             f"r={s['leap_ratio']}"),
        ("episodes (errors)", f"{s['episodes']} ({s['errors']})"),
        ("success", f"{s['successes']}/{s['episodes']} = {rate}  95% CI [{lo:.3f}, {hi:.3f}]"),
    ]
    if "mean_max_coverage" in s:
        rows.append(("mean max coverage", f"{s['mean_max_coverage']:.3f}"))
    if s.get("milestones"):
        rows.append(("reached", "  ".join(f"{k} {v:.2f}" for k, v in s["milestones"].items())))
    rows += [
        ("episode length", f"mean {s['length']['mean'] or 0:.1f}, min {s['length']['min']}, "
                           f"max {s['length']['max']}"),
        ("NFE per call", "-" if s["nfe_per_call"] is None else f"{s['nfe_per_call']:.1f}"),
    ]
    for label, key in (("round trip ms", "call_latency_ms"), ("server total ms", "server_compute_ms"),
                       ("server queue ms", "server_queue_ms"), ("overhead ms", "overhead_ms")):
        d = s[key]
        rows.append((label, f"p50 {ms(d, 'p50')}  p95 {ms(d, 'p95')}  p99 {ms(d, 'p99')}"))
    aps = s.get("actions_per_s")
    rows.append(("actions per second", "-" if aps is None else f"{aps:.1f}"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def rollout(task: str, server: str, params: ActParams, episodes: int, seed: int, num_envs: int,
            out: Path | None, resume: bool = False, api_key: str | None = None,
            timeout_s: float = 30.0, retries: int = 3, horizon: int | None = None,
            progress: bool = True) -> dict[str, Any]:
    """Run a rollout and return (and write) its summary."""
    probe = connect(server, api_key, timeout_s, RetryPolicy(attempts=retries + 1))
    try:
        policy = choose_policy(probe.policies(), task, params.policy)
    finally:
        probe.close()
    check_compatible(policy, task)
    check_request(policy, params)
    params = ActParams(policy=policy["name"], sampler=params.sampler, num_steps=params.num_steps,
                       leap_ratio=params.leap_ratio, base=params.base)
    factory = functools.partial(_make_remote, server, api_key, timeout_s, retries, params)
    seeds = list(range(seed, seed + episodes))
    jsonl = out.with_suffix(".jsonl") if out else None
    header = {"task": task, "server": server, "policy": policy["name"],
              "policy_fingerprint": policy.get("fingerprint") or None,
              "sampler": params.sampler or policy["defaults"]["sampler"],
              "num_steps": params.num_steps, "leap_ratio": params.leap_ratio, "base": params.base,
              "seeds": [seeds[0], seeds[-1]], "num_envs": num_envs}
    if out:
        try:
            begin_run(out, header, resume)
        except ResumeMismatch as e:
            raise SystemExit(str(e)) from None
    interrupted = False
    try:
        records = run_episodes(task, seeds, factory, n_obs_steps=int(policy["n_obs_steps"]),
                               n_action_steps=int(policy["n_action_steps"]), workers=num_envs,
                               horizon=horizon, jsonl=jsonl, resume=resume, progress=progress,
                               desc=f"{task} {policy['name']} {header['sampler']}")
    except KeyboardInterrupt:
        interrupted = True
        from envs.runner import read_records
        records = read_records(jsonl) if jsonl else []
    used = next((i for r in records for i in r.call_info if "num_steps" in i), {})
    for key in ("num_steps", "leap_ratio", "sampler"):
        if header[key] is None and key in used:
            header[key] = used[key]
    summary = run_summary(header, records, episodes, interrupted)
    if out:
        write_json_atomic(out, summary)
    if interrupted:
        raise KeyboardInterrupt(summary)
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m client.rollout", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", required=True, choices=task_names())
    ap.add_argument("--server", default=os.environ.get("RAGDP_SERVER", "http://127.0.0.1:8000"))
    ap.add_argument("--policy", default=None)
    ap.add_argument("--sampler", default=None)
    ap.add_argument("--leap-ratio", type=float, default=None)
    ap.add_argument("--num-steps", type=int, default=None)
    ap.add_argument("--base", default=None, help="base solver of a ragdp sampler")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=EVAL_SEED_START)
    ap.add_argument("--num-envs", type=int, default=4)
    ap.add_argument("--horizon", type=int, default=None, help="override the task's horizon")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--timeout", type=float, default=30.0, help="per-call timeout, seconds")
    ap.add_argument("--retries", type=int, default=3)
    ap.add_argument("--api-key", default=os.environ.get("RAGDP_API_KEY"))
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    params = ActParams(policy=args.policy, sampler=args.sampler, num_steps=args.num_steps,
                       leap_ratio=args.leap_ratio, base=args.base)
    out = args.out
    if out is None:
        tag = "-".join(str(x) for x in (args.task, args.policy or "default", args.sampler or "default",
                                        args.num_steps or "", args.leap_ratio or "") if x != "")
        out = Path("results") / f"{tag}.json"
    try:
        s = rollout(args.task, args.server, params, args.episodes, args.seed, args.num_envs, out,
                    args.resume, args.api_key, args.timeout, args.retries, args.horizon,
                    not args.no_progress)
    except (ServerUnavailable, RequestRejected) as e:
        print(f"error: {args.server}: {e}", file=sys.stderr)
        return 2
    except (SystemExit, WorkerSetupError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        s = e.args[0] if e.args and isinstance(e.args[0], dict) else None
        if s:
            print(format_summary(s), file=sys.stderr)
        print(f"interrupted: partial result in {out} (resume with --resume)", file=sys.stderr)
        return 130
    print(format_summary(s), file=sys.stderr)
    print(f"results: {out} and {out.with_suffix('.jsonl')}", file=sys.stderr)
    if s["errors"]:
        print(f"{s['errors']} episode(s) ended in errors: rerun with --resume to retry them",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
