"""The episode worker: what every process that runs episodes holds (its environment and its
act-function, built once), and the executors that run episodes in such processes.

`LocalExecutor` runs them in local worker processes; `envs.ray_pool.RayExecutor` as Ray tasks
on a cluster. Both run `run_one`, so a seed gives the same episode either way, and both offer
`submit(seed, n_obs_steps, n_action_steps, max_steps) -> Future[dict]`, `terminate()` and
`shutdown()` (`EpisodeExecutor`): `envs.runner.run_episodes` takes one. An `EpisodeEnv` says
what the workers' envs render beyond the task's observation: an image policy's cameras, and
the run's videos (envs.video), which only the recorded seeds' episodes draw."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import traceback
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any, Protocol

from ragdp.errors import ConfigError

from .episode import ActFn, EpisodeRecord, run_episode
from .realtime import Realtime, run_realtime_episode
from .video import VideoConfig

_STATE: dict[str, Any] = {}


@dataclass(frozen=True)
class EpisodeEnv:
    """What a worker's env renders: `cameras` ((camera key, (H, W)) pairs) into every
    observation, for an image policy; `video`: the run's videos (its recorded seeds only);
    `realtime`: the run's episodes on the simulated clock (envs.realtime)."""
    cameras: tuple[tuple[str, tuple[int, int]], ...] = ()
    video: VideoConfig | None = None
    realtime: Realtime | None = None        # run on the simulated clock (envs.realtime)


class WorkerSetupError(ConfigError):
    """A worker could not build its environment or act-function (bad task, bundle or sampling
    settings): no episode can run, so the run stops with this message."""


class EpisodeExecutor(Protocol):
    in_flight: int          # how many episodes to keep submitted at once

    def submit(self, seed: int, n_obs_steps: int, n_action_steps: int,
               max_steps: int | None) -> Future: ...

    def terminate(self) -> None:
        """Stop the episodes still running or waiting (Ctrl-C, a setup error)."""

    def shutdown(self) -> None: ...


def setup(task: str, make_act: Callable[[], ActFn], env: EpisodeEnv | None = None) -> None:
    """Build this process's environment and act-function; a failure is kept and reported by
    the first episode (a raising initializer would only break the pool, hiding the message)."""
    _STATE.clear()
    env = env or EpisodeEnv()
    _STATE["video"] = env.video
    _STATE["realtime"] = env.realtime
    try:
        from .tasks import make_env
        _STATE["env"] = make_env(task, cameras=dict(env.cameras),
                                 video_size=env.video.size if env.video else None)
        _STATE["act"] = make_act()
    except Exception as e:  # noqa: BLE001 - reported by run_one
        _STATE["setup_error"] = f"{type(e).__name__}: {e}".strip()[:2000]


def run_one(seed: int, n_obs_steps: int, n_action_steps: int, max_steps: int | None) -> dict:
    """One episode in this worker: its record as JSON, or {"setup_error": why}."""
    if "setup_error" in _STATE:
        return {"setup_error": _STATE["setup_error"]}
    config: VideoConfig | None = _STATE.get("video")
    video = None
    try:
        if config is not None and config.records(seed):
            from .video import EpisodeVideo
            video = EpisodeVideo(config, seed)
        rt: Realtime | None = _STATE.get("realtime")
        if rt is None:
            rec = run_episode(_STATE["env"], seed, _STATE["act"], n_obs_steps, n_action_steps,
                              max_steps, video=video)
        else:
            rec = run_realtime_episode(_STATE["env"], seed, _STATE["act"], n_obs_steps,
                                       n_action_steps, rt, max_steps, video=video)
        if video is not None:
            video.close(rec.success)
    except Exception as e:  # noqa: BLE001 - recorded, not swallowed
        if video is not None:
            video.abort()
        rec = EpisodeRecord(seed=seed, success=False, length=0, score={}, calls=0, call_ms=[],
                            call_info=[], wall_s=0.0,
                            error=f"{type(e).__name__}: {e}".strip()[:2000])
        if os.environ.get("RAGDP_DEBUG"):
            traceback.print_exc()
    return rec.to_json()


def _init_local(task: str, make_act: Callable[[], ActFn], env: EpisodeEnv | None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # the parent handles Ctrl-C
    setup(task, make_act, env)


class LocalExecutor:
    """`workers` local processes (spawned: no state inherited from the parent), each with its
    own environment and act-function; two episodes per worker kept submitted."""

    def __init__(self, workers: int, task: str, make_act: Callable[[], ActFn],
                 env: EpisodeEnv | None = None):
        self.in_flight = 2 * workers
        self._before = set(mp.active_children())
        self._pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                         initializer=_init_local,
                                         initargs=(task, make_act, env))

    def submit(self, seed: int, n_obs_steps: int, n_action_steps: int,
               max_steps: int | None) -> Future:
        return self._pool.submit(run_one, seed, n_obs_steps, n_action_steps, max_steps)

    def terminate(self) -> None:
        """Stop the running episodes too: the workers ignore SIGINT, so the interpreter's exit
        would otherwise wait for each to finish its episode (minutes on a long episode)."""
        self._pool.shutdown(wait=False, cancel_futures=True)
        for proc in set(mp.active_children()) - self._before:
            proc.terminate()

    def shutdown(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
