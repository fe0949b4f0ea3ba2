"""Evaluate a policy bundle in-process (no server): success rate and latency on a task.

    python -m envs.evaluate --bundle runs/square_ph-edm/bundle --task square_ph \
        [--policy edm] [--sampler dpmpp --num-steps 10 | --sampler ragdp-ve --leap-ratio 0.75] \
        [--episodes 20] [--seed 100000] [--workers 2] [--out results/eval.json] \
        [--video DIR [--video-episodes 4] [--video-size 256x256]]

Each worker process loads the bundle (torch limited to one thread) and runs the same episode
loop as the network rollout client. This is the one module of `envs` that imports the
algorithm (and so torch), and only inside the workers. --video and an image policy's cameras
work as in client.rollout (envs/video.py, TaskSpec.cameras).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
from pathlib import Path

from ragdp.atomic import write_json_atomic
from ragdp.errors import ConfigError, EpisodesFailed, cli
from ragdp_wire.contract import SamplingRequest, add_sampling_arguments, sampling_from_args

from .base import EVAL_SEED_START
from .episode import Chunk, call_seed
from .realtime import Realtime, add_realtime_arguments, realtime_from_args
from .runner import (
    add_max_steps_argument,
    begin_run,
    records_path,
    run_episodes,
    run_summary,
)
from .tasks import get_task
from .video import add_video_arguments
from .worker import WorkerSetupError


class InProcessPolicy:
    """An act-function over a loaded bundle; per-call seeds derive from the episode seed."""

    def __init__(self, bundle: str, policy: str | None, request: SamplingRequest,
                 backend: str = "auto", threads: int = 1,
                 index: tuple[int, ...] | None = None,
                 cameras: dict[str, str] | None = None):
        import tempfile
        from pathlib import Path

        from ragdp.bundle import load_bundle
        from ragdp.threads import set_threads
        set_threads(threads)
        b = load_bundle(bundle, policies=[policy] if policy else None)
        policy = policy or b.manifest.default
        if policy is None:
            raise ConfigError(f"{bundle} holds {sorted(b.policies)}: choose one with --policy")
        self.policy = b.policies[policy]
        self.plan = self.policy.plan(request)
        if backend != "eager":
            self.policy.use_backend(backend, cache_dir=Path(tempfile.gettempdir()) / "ragdp-cache",
                                    buckets=(1,))
        self.episode_seed, self.calls, self.previous = 0, 0, None
        # the policy's flat observation in the task's (describe's "observation_index")
        self.index = None if index is None else list(index)
        self.cameras = dict(cameras or {})        # the policy's image key -> the task's camera

    def begin_episode(self, seed: int) -> None:
        """A new episode: new per-call seeds, and no warm start from the last one."""
        self.episode_seed, self.calls, self.previous = seed, 0, None

    @property
    def max_committed(self) -> int:
        return self.policy.max_committed

    def __call__(self, obs, images=None, committed=None, executed_steps=None, ahead=False):
        """One call; real time (envs.realtime): `committed` held fixed, the previous chunk
        shifted by `executed_steps`, and with `ahead` the chunk from the window's last step."""
        if self.index is not None:
            obs = obs[..., self.index]
        frames = ({key: images[camera][None] for key, camera in self.cameras.items()}
                  if self.cameras else None)
        r = self.policy.act(obs[None], self.plan, [call_seed(self.episode_seed, self.calls)],
                            previous=[self.previous] if self.plan.warm else None, images=frames,
                            executed=None if executed_steps is None else [executed_steps],
                            committed=None if committed is None else [committed])
        self.calls += 1
        if r.errors:
            raise RuntimeError(r.errors[0])
        self.previous = r.previous[0] if r.previous else None
        first = self.policy.horizons.n_obs_steps - 1
        return Chunk(r.actions[0], {"nfe": r.nfe,
                                    "start": r.starts[0],
                                    "retrieve_ms": r.retrieve_ms, "denoise_ms": r.denoise_ms},
                     ahead=r.chunks[0][first:] if ahead else None)


def _make_policy(*args, **kwargs) -> InProcessPolicy:
    return InProcessPolicy(*args, **kwargs)


def describe(bundle: str, policy: str | None, task: str | None = None) -> dict:
    """The policy's layout and fingerprint from the bundle's checked manifest, without torch
    (the workers load the bundle itself). With `task`, also where the policy's observation is
    in the task's ("observation_index", None when in the task's order: the task's own keys, or
    its LeRobot features, TaskSpec.lerobot_features); a ConfigError when the policy observes
    or does something else than the task provides."""
    from ragdp.digest import fingerprint, read_raw_manifest
    m = read_raw_manifest(bundle)
    specs = {p["name"]: p for p in m.get("policies", [])}
    if policy is None:
        policy = m.get("default_policy") or (next(iter(specs)) if len(specs) == 1 else None)
    if policy not in specs:
        raise ConfigError(f"{bundle}: choose --policy from {list(specs)}")
    h = m["horizons"]
    info = {"policy": policy, "n_obs_steps": h["n_obs_steps"],
            "n_action_steps": h["n_action_steps"], "task": m["task"],
            "fingerprint": fingerprint(m, specs[policy]), "observation_index": None,
            "cameras": {}, "camera_sizes": (), "defaults": specs[policy].get("defaults")}
    if task is not None:
        spec = get_task(task)
        obs = m["observation"]
        images = m.get("images") or {}
        try:
            index = spec.observation_index(obs["keys"], obs["dims"], partial=bool(images))
            cameras = spec.camera_keys(list(images))
        except ValueError as e:
            raise ConfigError(f"{bundle}: policy {policy!r} {e}") from None
        for key, image in images.items():
            shape = [int(x) for x in image["shape"]]
            if shape[0] != 3:
                raise ConfigError(f"{bundle}: policy {policy!r} takes {key} frames of shape "
                                  f"{shape}; task {task!r} renders RGB frames, (3, H, W)")
        info["cameras"] = cameras
        info["camera_sizes"] = tuple((cameras[k], (int(v["shape"][1]), int(v["shape"][2])))
                                     for k, v in images.items())
        if int(m["action_dim"]) != spec.action_dim:
            raise ConfigError(f"{bundle}: policy {policy!r} outputs {m['action_dim']}-d actions; "
                              f"task {task!r} takes {spec.action_dim}")
        info["observation_index"] = None if index is None else tuple(int(i) for i in index)
    return info


def evaluate(task: str, bundle: str, info: dict, factory, seeds: list[int], config: dict, *,
             workers: int, max_steps: int | None = None, out: Path | None = None,
             resume: bool = False, progress: bool = True, video: Path | None = None,
             video_episodes: int = 4, video_size: tuple[int, int] | None = None,
             realtime: Realtime | None = None) -> dict:
    """Run `factory`'s act-function over `seeds` and summarise; `config` describes the run in
    the summary. With `out`, episodes go to out.jsonl.gz as they end and the summary to out.
    `video`: MP4s of the first `video_episodes` episodes there (envs/video.py); an image
    policy's cameras come from `info` (describe)."""
    from .video import request_tag, video_config, videos_of
    from .worker import EpisodeEnv
    env = EpisodeEnv(cameras=tuple(info.get("camera_sizes", ())))
    if video is not None:       # the file names say the request (unset: the policy's default)
        shown = config if config.get("sampler") or not info.get("defaults") else {
            **info["defaults"], **{k: v for k, v in config.items() if v is not None}}
        try:
            env = EpisodeEnv(env.cameras, video_config(
                task, video, seeds, video_episodes, request_tag(info["policy"], shown),
                video_size, get_task(task).control_freq))
        except ValueError as e:
            raise ConfigError(str(e)) from None
    if realtime is not None:        # episodes on the simulated clock (envs.realtime)
        env = dataclasses.replace(env, realtime=realtime)
    header = {"task": task, "bundle": bundle, "policy": info["policy"],
              "policy_fingerprint": info.get("fingerprint"), **config,
              "max_steps": max_steps or get_task(task).max_steps, "seeds": [seeds[0], seeds[-1]],
              "realtime_config": realtime.as_dict() if realtime else None}
    existed = out is not None and out.exists()
    if out:
        begin_run(out, header, resume)
    try:
        records = run_episodes(task, seeds, factory, n_obs_steps=info["n_obs_steps"],
                               n_action_steps=info["n_action_steps"], workers=workers,
                               max_steps=max_steps,
                               record_file=records_path(out) if out else None,
                               resume=resume, progress=progress,
                               desc=f"{task} {info['policy']}", env=env)
    except WorkerSetupError:   # bad settings: no episode ran, leave no summary behind
        if out and not existed:
            out.unlink(missing_ok=True)
        raise
    summary = run_summary(header, records, len(seeds))
    if env.video is not None:
        summary["videos"] = videos_of(env.video)
    if out:
        write_json_atomic(out, summary)
    return summary


@cli("python -m envs.evaluate", needs=("sim", "policy"))
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m envs.evaluate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--task", required=True)
    ap.add_argument("--policy", default=None)
    add_sampling_arguments(ap)
    ap.add_argument("--backend", default="auto", help="network engine (default auto)")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=EVAL_SEED_START)
    ap.add_argument("--workers", type=int, default=2)
    add_max_steps_argument(ap)
    ap.add_argument("--out", type=Path, default=None, help="summary JSON (+ .jsonl.gz episodes)")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--no-progress", action="store_true")
    add_video_arguments(ap)
    add_realtime_arguments(ap)
    args = ap.parse_args(argv)
    try:
        realtime = realtime_from_args(args)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    try:
        get_task(args.task)
    except KeyError as e:
        raise ConfigError(str(e.args[0])) from None
    try:
        request = sampling_from_args(args)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    info = describe(args.bundle, args.policy, args.task)
    factory = functools.partial(_make_policy, args.bundle, info["policy"], request,
                                args.backend, index=info["observation_index"],
                                cameras=info["cameras"])
    summary = evaluate(args.task, args.bundle, info, factory,
                       list(range(args.seed, args.seed + args.episodes)), request.as_dict(),
                       workers=args.workers, max_steps=args.max_steps, out=args.out,
                       resume=args.resume, progress=not args.no_progress, video=args.video,
                       video_episodes=args.video_episodes, video_size=args.video_size,
                       realtime=realtime)
    lo, hi = summary["ci95"]
    rate, ms = summary["success_rate"], summary["latency_per_action_ms"]
    print(f"{args.task} {info['policy']} {args.sampler or 'default'}: success "
          f"{summary['successes']}/{summary['episodes']} = "
          f"{'-' if rate is None else f'{rate:.2f}'} [{lo:.2f}, {hi:.2f}], errors "
          f"{summary['errors']}, {'-' if ms is None else f'{ms:.1f}'} ms/action",
          file=sys.stderr)
    print(json.dumps(summary))
    if summary["errors"]:
        raise EpisodesFailed(f"{summary['errors']} episode(s) ended in errors: rerun with "
                             f"--resume to retry them")
    return 0


if __name__ == "__main__":
    sys.exit(main())
