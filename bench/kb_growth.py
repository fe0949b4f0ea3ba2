"""Does a knowledge base that grows while serving help? Success before and after adding
demonstrations of the situations where the policy failed, on a running server.

    python -m bench.kb_growth --task square_ph --bundle models/square_ph --sampler ragdp-sde \
        --num-steps 1 --start-sigma 0.5 --episodes 50 --seed 500000 --fresh-seed 600000 \
        --work runs/kb-growth/square_ph --out bench/results/kb_growth-square_ph.json

1. The bundle is copied into WORK and served (`python -m service`, an admin key set).
2. `before`: the rollout client runs EPISODES episodes from --seed (set A) and from
   --fresh-seed (set B), over HTTP, and set B once more (`control_B`): the same knowledge base,
   so its flips against `before_B` are the run-to-run noise (a served row's actions depend on
   its batch in the last float bits, and at 1 NFE that can flip an episode).
3. For every failed seed of set A, the task's scripted expert demonstrates that situation (the
   same initial state; in a deployment, an operator's correction), written as a robomimic file
   in WORK and added to the running server with `python -m ragdp.kb add` (its admin call: the
   index is swapped while serving, the bundle persisted, the fingerprint changes).
4. `after`: the same two seed sets again. Set A says whether the added demonstrations fix the
   situations they show; set B, which no added demonstration shows, whether they help or
   hurt elsewhere.

Each phase's episodes go to WORK/<phase>.json(l) (`client.rollout --resume`, so an interrupted
run continues), the added demonstrations are recorded in WORK/added.json; OUT is written
atomically at the end.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import secrets
import shutil
import subprocess
import sys
import time
from pathlib import Path

from bench.common import wait_http
from envs.episode import wilson_interval
from envs.runner import read_records, records_path
from ragdp.atomic import write_json_atomic
from ragdp.errors import ConfigError, cli
from ragdp_wire.contract import add_sampling_arguments, sampling_argv, sampling_from_args

ROOT = Path(__file__).resolve().parents[1]


def run(cmd: list[str], **kw) -> None:
    print("+", " ".join(cmd), file=sys.stderr, flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT, **kw)


def rollout(args, server: str, phase: str, seed: int) -> dict:
    out = Path(args.work) / f"{phase}.json"
    cmd = [sys.executable, "-m", "client.rollout", "--task", args.task, "--server", server,
           "--policy", args.policy, *sampling_argv(args.request),
           "--episodes", str(args.episodes), "--seed", str(seed),
           "--num-envs", str(args.num_envs), "--out", str(out), "--no-progress"]
    if records_path(out).exists():
        cmd.append("--resume")
    run(cmd)
    return json.loads(out.read_text())


def outcomes(summary_path: Path) -> dict[int, bool]:
    return {r.seed: bool(r.success) for r in read_records(records_path(summary_path))}


def flips(first: Path, second: Path) -> dict:
    """Seeds that failed in `first` and succeeded in `second` (gained), and the reverse."""
    a, b = outcomes(first), outcomes(second)
    return {"gained": sorted(s for s in a if not a[s] and b.get(s)),
            "lost": sorted(s for s in a if a[s] and s in b and not b[s])}


def expert_demos(task: str, seeds: list[int], path: Path) -> list[str]:
    """The scripted expert from each seed's initial state, into a robomimic file; returns the
    seeds it succeeded from (as demo names are demo_<i>, in that order)."""
    from envs.generate import Attempt
    from envs.generate import rollout as expert_rollout
    from envs.tasks import get_task
    from ragdp.robomimic import RobomimicWriter

    spec = get_task(task)
    env_args = {"env_name": spec.env_name, "type": spec.env_type,
                "env_kwargs": dict(spec.env_kwargs), "task": spec.name}
    kept = []
    with RobomimicWriter(path, env_args) as w:
        for i, seed in enumerate(seeds):
            stats, arrays = expert_rollout(task, Attempt(0, i, seed, None))
            print(f"expert from seed {seed}: {'ok' if arrays is not None else 'failed'} "
                  f"({stats['length']} steps)", file=sys.stderr, flush=True)
            if arrays is None:
                continue
            w.add_demo(obs={k: arrays[f"obs/{k}"] for k in spec.obs_keys},
                       final_obs={k: arrays[f"final_obs/{k}"][0] for k in spec.obs_keys},
                       actions=arrays["actions"], rewards=arrays["rewards"],
                       dones=arrays["dones"], states=arrays["states"], attrs={"seed": seed})
            kept.append(seed)
    return kept


def rate(summary: dict) -> dict:
    s, n = summary["successes"], summary["episodes"]
    lo, hi = wilson_interval(s, n)
    return {"successes": s, "episodes": n, "success_rate": s / n, "ci95": [lo, hi],
            "fingerprint": summary.get("policy_fingerprint")}


@cli("python -m bench.kb_growth")
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.kb_growth", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", required=True)
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--policy", default="edm", help="policy inside the bundle")
    add_sampling_arguments(ap)      # default: ragdp-sde, 1 step from sigma 0.5
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=500_000, help="set A: failures are shown")
    ap.add_argument("--fresh-seed", type=int, default=600_000, help="set B: never shown")
    ap.add_argument("--num-envs", type=int, default=2)
    ap.add_argument("--port", type=int, default=18470)
    ap.add_argument("--work", required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    try:
        asked = sampling_from_args(args)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    args.request = asked if asked.sampler else dataclasses.replace(
        asked, sampler="ragdp-sde", num_steps=asked.num_steps or 1,
        start_sigma=asked.start_sigma or 0.5)
    if abs(args.seed - args.fresh_seed) < args.episodes:
        raise ConfigError("--seed and --fresh-seed ranges overlap")
    work = Path(args.work)
    bundle = work / "bundle"
    if not bundle.exists():
        work.mkdir(parents=True, exist_ok=True)
        tmp = work / ".bundle.partial"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(args.bundle, tmp)
        os.replace(tmp, bundle)
    key = secrets.token_hex(16)
    env = {**os.environ, "RAGDP_ADMIN_KEY": key, "MUJOCO_GL": "disable"}
    server_url = f"http://127.0.0.1:{args.port}"
    log = open(work / "server.log", "a")
    srv = subprocess.Popen([sys.executable, "-m", "service", "--bundle", f"{args.task}={bundle}",
                            "--http-port", str(args.port), "--grpc-port", str(args.port + 1)],
                           cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        wait_http(f"{server_url}/readyz", srv, f"the server (log: {work}/server.log)")
        args.policy = f"{args.task}-{args.policy}"
        added_path = work / "added.json"
        phases = {}
        if not added_path.exists():
            phases["before_A"] = rollout(args, server_url, "before_A", args.seed)
            phases["before_B"] = rollout(args, server_url, "before_B", args.fresh_seed)
            phases["control_B"] = rollout(args, server_url, "control_B", args.fresh_seed)
            failed = sorted(s for s, ok in outcomes(work / "before_A.json").items() if not ok)
            demos = work / "failed_situations.hdf5"
            shown = expert_demos(args.task, failed, demos)
            t = time.perf_counter()
            answer = None
            if shown:
                out = subprocess.run(
                    [sys.executable, "-m", "ragdp.kb", "add", "--server", server_url,
                     "--data", str(demos), "--policy", args.policy,
                     "--source", f"bench.kb_growth: expert at the failed seeds of {args.seed}+"],
                    cwd=ROOT, env=env, capture_output=True, text=True, check=True)
                answer = json.loads(out.stdout)
            write_json_atomic(added_path, {"failed_seeds": failed, "shown_seeds": shown,
                                           "admin_answer": answer,
                                           "call_s": time.perf_counter() - t})
        else:       # resumed after the demonstrations went in: the bundle holds them already
            for phase in ("before_A", "before_B", "control_B"):
                phases[phase] = json.loads((work / f"{phase}.json").read_text())
        added = json.loads(added_path.read_text())
        phases["after_A"] = rollout(args, server_url, "after_A", args.seed)
        phases["after_B"] = rollout(args, server_url, "after_B", args.fresh_seed)
    finally:
        srv.terminate()
        srv.wait(timeout=30)
    shown = set(added["shown_seeds"])
    pairs = {"A": ("before_A", "after_A"), "B": ("before_B", "after_B"),
             "B_control": ("before_B", "control_B")}
    result = {
        "command": "python -m bench.kb_growth " + " ".join(argv or sys.argv[1:]),
        "task": args.task, "policy": args.policy,
        **{k: v for k, v in args.request.as_dict().items() if v is not None},
        "seeds_A": [args.seed, args.seed + args.episodes - 1],
        "seeds_B": [args.fresh_seed, args.fresh_seed + args.episodes - 1],
        "phases": {k: rate(v) for k, v in phases.items()},
        "failed_seeds_A": added["failed_seeds"], "shown_seeds": sorted(shown),
        "shown_fixed": sum(outcomes(work / "after_A.json").get(s, False) for s in shown),
        "flips": {k: flips(work / f"{a}.json", work / f"{b}.json") for k, (a, b) in pairs.items()},
        "admin": added["admin_answer"], "admin_call_s": added["call_s"],
        "machine": {"cores": os.cpu_count(), "load_avg_1m": os.getloadavg()[0]},
    }
    write_json_atomic(Path(args.out), result)
    print(json.dumps({k: result[k] for k in ("phases", "shown_fixed", "flips")}, indent=1))


if __name__ == "__main__":
    sys.exit(main())
