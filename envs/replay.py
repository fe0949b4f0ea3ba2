"""Replay recorded demos open-loop and report how many reproduce success.

    python -m envs.replay --data data/square_ph.hdf5 [--demos N] [--filter valid]

Each demo is restored to its first recorded state and its actions are executed unchanged.
robosuite replays are not bit-exact (contact solver warm starts and controller caches are
not part of the flattened state), so some demos drift and miss: this tool measures that rate.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from envs.base import TaskEnv
from envs.tasks import TASKS, get_task, make_env
from ragdp.errors import ConfigError, cli
from ragdp.robomimic import RobomimicDataset, open_dataset


@dataclass(frozen=True)
class ReplayResult:
    demo: str
    steps: int
    success: bool
    first_success_step: int | None   # 1-based step at which success was first reached
    max_state_error: float           # max |replayed - recorded| over states (inf-norm)


def task_for(ds: RobomimicDataset) -> str:
    """The registry task of a dataset: env_args["task"] if present, else by simulator name."""
    args = ds.env_args
    if "task" in args:
        get_task(args["task"])
        return str(args["task"])
    matches = [n for n, s in TASKS.items() if s.env_name == args["env_name"]]
    if not matches:
        raise ValueError(f"{ds.path}: no registered task runs env {args['env_name']!r}; "
                         "pass --task")
    return sorted(matches)[0]


def replay_demo(env: TaskEnv, states: np.ndarray, actions: np.ndarray, name: str
                ) -> ReplayResult:
    env.reset_to_state(states[0])
    first = None
    err = 0.0
    for t, a in enumerate(actions):
        if t > 0:
            err = max(err, float(np.max(np.abs(env.get_state() - states[t]))))
        r = env.step(a)
        if r.success and first is None:
            first = t + 1
    return ReplayResult(name, len(actions), first is not None, first, err)


def replay_dataset(path: str | os.PathLike[str], demos: int | None = None,
                   filter: str | None = None, task: str | None = None,
                   verbose: bool = True) -> list[ReplayResult]:
    with open_dataset(path) as ds:
        task = task or task_for(ds)
        names = ds.demo_names(filter)[:demos]
        env = make_env(task)
        try:
            results = []
            for name in names:
                d = ds.load(name, obs_keys=[])
                assert d.states is not None
                res = replay_demo(env, d.states, d.actions, name)
                results.append(res)
                if verbose:
                    print(f"{name}: {'ok  ' if res.success else 'MISS'} steps {res.steps} "
                          f"first success {res.first_success_step} "
                          f"max state error {res.max_state_error:.4f}")
        finally:
            env.close()
    return results


@cli("python -m envs.replay", needs=("sim",))
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m envs.replay", description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--demos", type=int, default=None, help="replay only the first N demos")
    p.add_argument("--filter", default=None, help="a mask filter, e.g. train or valid")
    p.add_argument("--task", default=None, help="registry task (default: from env_args)")
    p.add_argument("--json", type=Path, default=None, help="also write per-demo results here")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "disable")
    results = replay_dataset(args.data, args.demos, args.filter, args.task, not args.quiet)
    ok = sum(r.success for r in results)
    print(f"replayed {len(results)} demos: {ok} reproduce success "
          f"({100 * ok / max(1, len(results)):.1f}%)")
    if args.json:
        args.json.write_text(json.dumps([asdict(r) for r in results], indent=1))
    if not results:
        raise ConfigError(f"{args.data}: no demos to replay")
    return 0


if __name__ == "__main__":
    sys.exit(main())
