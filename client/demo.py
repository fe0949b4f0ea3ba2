"""ragdp in a few minutes: the same seeds under the slow base sampler and under the fast ones,
one table of success (95 % Wilson interval), NFE and p50 latency.

    python -m client.demo [--task square_ph] [--episodes 10] [--server URL] [--num-envs 2]
    python -m client.demo --sampler ragdp-ve --leap-ratio 0.75      # base beside one request

By default it runs `client.sweep`'s "demo" grid (the EDM policy's DPM++-40 base; the shipped
default, ragdp-warm at 2 NFE, beside DPM++ at 2 steps; the paper's RAGDP-VE at r = 0.875 =
5 NFE); with sampler settings it runs the base beside that one request. Rows finished earlier
with the same policy and configuration are reused.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from envs.base import EVAL_SEED_START
from envs.runner import add_max_steps_argument, default_results_dir
from envs.tasks import task_names
from envs.video import request_tag
from ragdp.errors import EpisodesFailed, cli
from ragdp_wire.contract import add_sampling_arguments, sampling_from_args

from .rollout import add_server_args, server_policies
from .sweep import demo_grid, resolve_grid, run_grid


def grid_for(args: argparse.Namespace) -> list[dict]:
    grid = demo_grid()
    asked = {k: v for k, v in sampling_from_args(args).as_dict().items() if v is not None}
    if not asked and args.policy is None:
        return grid
    base = grid[0]
    # named by every setting asked for (`--num-steps 2` and `--retrieval-k 2` differ)
    name = request_tag(args.policy or base["policy"], asked)
    return [base, {"name": name, "policy": args.policy or base["policy"],
                   "sampler": asked.get("sampler", "ragdp-ve"), "reference": base["name"],
                   **{k: v for k, v in asked.items() if k != "sampler"}}]


@cli("python -m client.demo", needs=("client",))
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m client.demo", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="square_ph", choices=task_names())
    add_server_args(ap, timeout=60.0)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=EVAL_SEED_START)
    ap.add_argument("--num-envs", type=int, default=2)
    add_max_steps_argument(ap)
    ap.add_argument("--out", type=Path, default=None,
                    help="default: demo/ under $RAGDP_RESULTS, else ~/.local/share/ragdp/results")
    ap.add_argument("--policy", default=None, help="a policy of the task (default: edm)")
    add_sampling_arguments(ap)
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    offered = {p.name: p for p in server_policies(args.server, args.api_key, args.timeout,
                                                   args.retry_budget)}
    configs = resolve_grid(grid_for(args), args.task, offered)
    out = args.out or default_results_dir() / "demo"
    rows = run_grid(args.task, configs, out, server=args.server, episodes=args.episodes,
                    seed=args.seed, num_envs=args.num_envs, max_steps=args.max_steps,
                    api_key=args.api_key, timeout_s=args.timeout, budget_s=args.retry_budget,
                    progress=not args.no_progress)
    print(f"\n{args.task}, {args.episodes} episodes per row from seed {args.seed} "
          f"(the same seeds in every row):\n")
    print((out / "table.md").read_text())
    print(f"results in {out}", file=sys.stderr)
    if any(r["errors"] for r in rows):
        raise EpisodesFailed("some episodes ended in errors: rerun to retry them")
    return 0


if __name__ == "__main__":
    sys.exit(main())
