"""Episodes as Ray tasks: the `--ray` executor of `envs.runner.run_episodes`.

Each episode is one task (1 CPU) on the cluster; a task builds its worker process's
environment and act-function (one simulator and one client connection per process, as a
local worker does) from the run's picklable factory on its first episode and reuses them for
the next episodes of the same run that Ray schedules on that process. The episode itself is
`envs.worker.run_one`, the same function the local workers run, so a seed gives the same
episode locally and on Ray. Ray retries a task whose worker or node died (the episode starts
again from its seed).

Only the run's own factory (built by this client) travels to the workers, inside one cluster:
nothing received from a server or a robot is unpickled.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable
from concurrent.futures import Future
from functools import partial
from typing import Any

from ragdp.errors import ConfigError

from . import worker
from .episode import ActFn

_RUN: dict[str, Any] = {"id": None}


def _episode(run_id: str, task: str, make_act: Callable[[], ActFn],
             env: worker.EpisodeEnv | None, seed: int, n_obs_steps: int, n_action_steps: int,
             max_steps: int | None) -> dict:
    if _RUN["id"] != run_id:          # first episode of this run in this process
        worker.setup(task, make_act, env)
        _RUN["id"] = run_id
    return worker.run_one(seed, n_obs_steps, n_action_steps, max_steps)


def connect(address: str) -> None:
    """`local`: a Ray cluster of this machine, started here; `auto`: the one `ray start
    --head` started on this machine (or RAY_ADDRESS); HOST:PORT: that cluster. MUJOCO_GL and
    NUMBA_CACHE_DIR, when set here, travel to the workers."""
    try:
        import ray
    except ImportError:
        raise ConfigError("--ray needs Ray: pip install './[ray]'") from None
    if ray.is_initialized():
        return
    env = {k: os.environ[k] for k in ("MUJOCO_GL", "NUMBA_CACHE_DIR") if k in os.environ}
    try:
        ray.init(address=address, runtime_env={"env_vars": env} if env else None,
                 include_dashboard=False if address == "local" else None,
                 log_to_driver=False, logging_level="WARNING")
    except ConnectionError as e:
        raise ConfigError(f"no Ray cluster at {address!r} ({e}): start one with `ray start "
                          f"--head`, or use --ray local") from None


class RayExecutor:
    """`submit(seed, n_obs_steps, n_action_steps, max_steps)` -> a Future of the episode's
    record (a dict, as a local worker returns it); an envs.worker.EpisodeExecutor with
    `workers` episodes in flight."""

    def __init__(self, address: str, task: str, make_act: Callable[[], ActFn], workers: int,
                 env: worker.EpisodeEnv | None = None):
        import ray
        connect(address)
        self.in_flight = workers
        self._ray = ray
        self._fn = ray.remote(num_cpus=1, max_retries=2)(_episode)
        self._args = (uuid.uuid4().hex, task, ray.put(make_act), env)
        self._refs: list = []

    def submit(self, seed: int, *args) -> Future:
        ref = self._fn.remote(*self._args, seed, *args)
        self._refs.append(ref)
        return ref.future()

    def terminate(self) -> None:
        """Stop the episodes still running or waiting (Ctrl-C, a setup error)."""
        for ref in self._refs:
            try:
                self._ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001 - finished already
                pass

    def shutdown(self) -> None:
        self._refs.clear()


def ray_executor(address: str, task: str, make_act: Callable[[], ActFn],
                 env: worker.EpisodeEnv | None = None) -> Callable[[int], RayExecutor]:
    """What `envs.runner.run_episodes(executor=...)` takes: Ray tasks on the cluster at
    `address` (local, auto or HOST:PORT) for this run's episodes (`env`: their cameras and
    videos, as a local worker's; a video is written on the node that ran its episode)."""
    return partial(RayExecutor, address, task, make_act, env=env)
