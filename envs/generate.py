"""Generate scripted-expert demonstrations into a robomimic HDF5 file.

    python -m envs.generate --task square_ph --demos 200 --out data/square_ph.hdf5 --workers 2
    python -m envs.generate --task pusht --cameras pixels --out data/pusht-pixels.hdf5
    python -m envs.generate --task square_ph --cameras agentview,robot0_eye_in_hand \
        [--camera-size 84x84] --out data/square_ph-image.hdf5

`--cameras` (the task's, TaskSpec.cameras; `agentview` for `agentview_image`) also records each
camera's frame of every step as `obs/<camera key>` (N, H, W, 3) uint8, robomimic's image
datasets' layout (gzip-compressed HDF5 datasets), beside the low-dim keys; the frames are
rendered as the expert acts (robosuite offscreen: MUJOCO_GL=egl, 0.2-0.9 s per step for two
84 x 84 cameras here; Push-T's pygame drawing a few ms). The expert sees only the state, so the
demonstrations are the same with or without cameras.

Each attempt runs the task's expert from one seed (all seeds < EVAL_SEED_START) and keeps the
episode only if it succeeds. Tasks with operator profiles (square_mh) get `--demos` split evenly
over the profiles, each profile drawing its own disjoint seeds, plus one mask per profile.

Which demos are kept is deterministic for a given --seed, whatever the number of workers: demos
are the first successes in attempt order. Finished attempts are journaled in `<out>.parts/`
(one .npz per successful attempt plus `attempts.jsonl`), so an interrupted run continues where
it stopped when started again with the same arguments. The final file is written under a
temporary name and renamed, and the journal is removed only after that.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import shutil
import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from envs.base import EVAL_SEED_START, TaskSpec
from envs.tasks import PROFILES, get_task, make_env, make_expert, task_names
from ragdp.errors import ConfigError, cli

DEFAULT_DEMOS = {"square_mh": 300}
DEFAULT_DEMOS_OTHER = 200
VALID_FRACTION = 0.1
JOURNAL = "attempts.jsonl"
CONFIG = "config.json"


# -- one attempt (runs in a worker process) ---------------------------------------------------

@dataclass(frozen=True)
class Attempt:
    stream: int            # index into the run's profile list
    index: int             # attempt number within the stream
    seed: int
    profile: str | None


_WORKER_ENV: dict[Any, Any] = {}
Cameras = tuple[tuple[str, tuple[int, int]], ...]      # (camera key, (H, W)) pairs


def _worker_env(task: str, cameras: Cameras = ()):
    if (task, cameras) not in _WORKER_ENV:
        _WORKER_ENV[(task, cameras)] = make_env(task, cameras=dict(cameras))
    return _WORKER_ENV[(task, cameras)]


def rollout(task: str, attempt: Attempt, cameras: Cameras = ()
            ) -> tuple[dict[str, Any], dict[str, np.ndarray] | None]:
    """Run the expert once; returns (stats, arrays) with arrays None if it failed."""
    spec = get_task(task)
    env = _worker_env(task, cameras)
    keys = (*spec.obs_keys, *(k for k, _ in cameras))
    expert = make_expert(task, env, np.random.default_rng([attempt.seed, attempt.stream]),
                         profile=attempt.profile)
    t0 = time.perf_counter()
    obs = env.reset(attempt.seed)
    expert.reset(attempt.seed)
    steps: dict[str, list[np.ndarray]] = {"states": [], "actions": [], "rewards": [], "dones": []}
    obs_seq: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    success = False
    for _ in range(spec.max_steps):
        steps["states"].append(env.get_state())
        for k in keys:
            obs_seq[k].append(np.asarray(obs[k]))
        action = np.asarray(expert.act(obs), dtype=np.float64)
        result = env.step(action)
        steps["actions"].append(action)
        steps["rewards"].append(np.float64(result.reward))
        steps["dones"].append(np.int64(result.done or result.success))
        obs = result.obs
        if result.success:
            success = True
            break
    stats: dict[str, Any] = {**asdict(attempt), "success": success,
                             "length": len(steps["actions"]),
                             "wall_s": round(time.perf_counter() - t0, 3)}
    for extra in ("grasp_attempts",):   # optional expert diagnostics
        if hasattr(expert, extra):
            stats[extra] = int(getattr(expert, extra))
    if not success:
        return stats, None
    arrays = {k: np.stack(v) for k, v in steps.items()}
    arrays.update({f"obs/{k}": np.stack(v) for k, v in obs_seq.items()})
    arrays.update({f"final_obs/{k}": np.asarray(obs[k])[None] for k in keys})
    return stats, arrays


def _run_and_store(task: str, attempt: Attempt, parts: str, cameras: Cameras = ()
                   ) -> dict[str, Any]:
    """Worker entry point: roll out, and write a successful episode to the journal dir."""
    stats, arrays = rollout(task, attempt, cameras)
    if arrays is not None:
        path = Path(parts) / _part_name(attempt)
        tmp = path.with_suffix(".tmp.npz")
        save = np.savez_compressed if cameras else np.savez
        save(tmp, **{k.replace("/", "."): v for k, v in arrays.items()})
        os.replace(tmp, path)
    return stats


def _part_name(a: Attempt) -> str:
    return f"s{a.stream}_a{a.index:06d}.npz"


# -- journal --------------------------------------------------------------------------------

class Journal:
    """`<out>.parts/`: the run's config, one JSON line per finished attempt, episode files."""

    def __init__(self, out: Path, config: dict[str, Any], fresh: bool):
        self.dir = out.with_name(out.name + ".parts")
        if fresh and self.dir.exists():
            shutil.rmtree(self.dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        cfg_path = self.dir / CONFIG
        if cfg_path.exists():
            old = json.loads(cfg_path.read_text())
            if old != config:
                raise ConfigError(f"{self.dir} holds an unfinished run with different settings "
                                  f"({old}); rerun with those, or pass --fresh to discard it")
        else:
            cfg_path.write_text(json.dumps(config, indent=1))
        self.done: dict[tuple[int, int], dict[str, Any]] = {}
        path = self.dir / JOURNAL
        if path.exists():
            for line in path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue    # a line cut short by an interrupt: that attempt reruns
                a = Attempt(rec["stream"], rec["index"], rec["seed"], rec["profile"])
                if rec["success"] and not (self.dir / _part_name(a)).exists():
                    continue
                self.done[(a.stream, a.index)] = rec
        self._fh = open(path, "a")

    def record(self, stats: dict[str, Any]) -> None:
        self.done[(stats["stream"], stats["index"])] = stats
        self._fh.write(json.dumps(stats) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def load(self, a: Attempt) -> dict[str, np.ndarray]:
        with np.load(self.dir / _part_name(a), allow_pickle=False) as z:
            return {k.replace(".", "/", 1): z[k] for k in z.files}

    def close(self) -> None:
        self._fh.close()

    def remove(self) -> None:
        self.close()
        shutil.rmtree(self.dir)


# -- scheduling -----------------------------------------------------------------------------

class Stream:
    """Attempts for one profile: seeds seed_order[stream::n_streams], first `target` successes."""

    def __init__(self, stream: int, profile: str | None, target: int,
                 seed_order: np.ndarray, n_streams: int):
        self.stream, self.profile, self.target = stream, profile, target
        self._seeds = seed_order[stream::n_streams]
        self.next_index = 0

    def attempt(self, index: int) -> Attempt:
        if index >= len(self._seeds):
            raise RuntimeError(f"stream {self.profile}: ran out of seeds below {EVAL_SEED_START}")
        return Attempt(self.stream, index, int(self._seeds[index]), self.profile)

    def kept(self, done: dict[tuple[int, int], dict[str, Any]]) -> list[int]:
        """Indices of the first `target` successes within the finished prefix of attempts."""
        out = []
        i = 0
        while (self.stream, i) in done and len(out) < self.target:
            if done[(self.stream, i)]["success"]:
                out.append(i)
            i += 1
        return out

    def complete(self, done: dict[tuple[int, int], dict[str, Any]]) -> bool:
        return len(self.kept(done)) >= self.target


def _split_counts(total: int, profiles: tuple[str | None, ...]) -> list[int]:
    base, extra = divmod(total, len(profiles))
    return [base + (i < extra) for i in range(len(profiles))]


def run_generation(task: str, demos: int, out: Path, workers: int, seed: int,
                   fresh: bool = False, max_failures: int | None = None,
                   progress: bool = True, cameras: Cameras = ()) -> dict[str, Any]:
    spec = get_task(task)
    profiles: tuple[str | None, ...] = PROFILES.get(task, (None,))
    targets = _split_counts(demos, profiles)
    config = {"task": task, "demos": demos, "seed": seed, "profiles": list(profiles)}
    if cameras:
        config["cameras"] = {k: list(hw) for k, hw in cameras}
    journal = Journal(out, config, fresh)
    seed_order = np.random.default_rng(seed).permutation(EVAL_SEED_START)
    streams = [Stream(i, p, t, seed_order, len(profiles)) for i, (p, t)
               in enumerate(zip(profiles, targets))]
    max_failures = max_failures if max_failures is not None else 2 * demos + 20
    t0 = time.perf_counter()
    resumed = len(journal.done)
    try:
        _run_attempts(task, streams, journal, workers, max_failures, progress, cameras)
        summary = _write_dataset(spec, streams, journal, out, seed, workers,
                                 wall_s=time.perf_counter() - t0, resumed=resumed,
                                 cameras=cameras)
    except BaseException:
        journal.close()
        raise
    journal.remove()
    return summary


def _run_attempts(task: str, streams: list[Stream], journal: Journal, workers: int,
                  max_failures: int, progress: bool, cameras: Cameras = ()) -> None:
    from tqdm import tqdm

    def n_kept() -> int:
        return sum(len(s.kept(journal.done)) for s in streams)

    def n_failed() -> int:
        return sum(not r["success"] for r in journal.done.values())

    bar = tqdm(total=sum(s.target for s in streams), initial=n_kept(), desc=task, unit="demo",
               disable=not progress, dynamic_ncols=True)
    ctx = mp.get_context("spawn")
    pending: dict[Future[dict[str, Any]], Attempt] = {}
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        try:
            while True:
                for s in streams:   # no more attempts in flight than demos still missing
                    while (not s.complete(journal.done) and len(pending) < 2 * workers
                           and _in_flight(pending, s) < s.target - len(s.kept(journal.done))):
                        a = s.attempt(s.next_index)
                        s.next_index += 1
                        if (a.stream, a.index) not in journal.done:
                            pending[pool.submit(_run_and_store, task, a, str(journal.dir),
                                                cameras)] = a
                if not pending:
                    break
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    pending.pop(fut)
                    journal.record(fut.result())
                bar.n = n_kept()
                bar.set_postfix(failed=n_failed())
                bar.refresh()
                if n_failed() > max_failures:
                    raise RuntimeError(f"{task}: {n_failed()} failed attempts (limit "
                                       f"{max_failures}); the expert looks broken")
        except BaseException:
            for fut in pending:
                fut.cancel()
            raise
        finally:
            bar.close()


def _in_flight(pending: dict[Future[dict[str, Any]], Attempt], s: Stream) -> int:
    return sum(a.stream == s.stream for a in pending.values())


def _valid_split(names_by_stream: list[list[str]], seed: int) -> tuple[list[str], list[str]]:
    """Deterministic train/valid split, stratified by stream (profile)."""
    rng = np.random.default_rng([seed, 1])
    train, valid = [], []
    for names in names_by_stream:
        order = rng.permutation(len(names))
        n_valid = max(1, int(round(VALID_FRACTION * len(names)))) if len(names) > 1 else 0
        valid += [names[i] for i in order[:n_valid]]
        train += [names[i] for i in order[n_valid:]]
    return train, valid


def _camera_kwargs(spec: TaskSpec, cameras: Cameras) -> dict[str, Any]:
    """What robomimic's image datasets record in env_kwargs about their cameras."""
    if not cameras:
        return {}
    if spec.env_type == 1:      # robosuite
        return {"use_camera_obs": True, "has_offscreen_renderer": True,
                "camera_names": [k[:-len("_image")] for k, _ in cameras],
                "camera_heights": [int(h) for _, (h, _) in cameras],
                "camera_widths": [int(w) for _, (_, w) in cameras]}
    (h, w), = [hw for _, hw in cameras]     # gym-pusht's pixels_agent_pos frame size
    return {"observation_height": int(h), "observation_width": int(w)}


def _write_dataset(spec: TaskSpec, streams: list[Stream], journal: Journal, out: Path,
                   seed: int, workers: int, wall_s: float, resumed: int,
                   cameras: Cameras = ()) -> dict[str, Any]:
    from ragdp.robomimic import RobomimicWriter

    env_args = {"env_name": spec.env_name, "type": spec.env_type,
                "env_kwargs": {**spec.env_kwargs, **_camera_kwargs(spec, cameras)},
                "task": spec.name}
    if cameras:
        env_args["cameras"] = {k: list(hw) for k, hw in cameras}
    keys = (*spec.obs_keys, *(k for k, _ in cameras))
    names_by_stream: list[list[str]] = []
    lengths: list[int] = []
    with RobomimicWriter(out, env_args) as writer:
        for s in streams:
            names = []
            for i in s.kept(journal.done):
                a = s.attempt(i)
                arrays = journal.load(a)
                stats = journal.done[(a.stream, a.index)]
                obs = {k: arrays[f"obs/{k}"] for k in keys}
                final = {k: arrays[f"final_obs/{k}"][0] for k in keys}
                names.append(writer.add_demo(
                    obs=obs, final_obs=final, actions=arrays["actions"],
                    rewards=arrays["rewards"], dones=arrays["dones"], states=arrays["states"],
                    attrs={k: v for k, v in stats.items() if v is not None and k != "success"}))
                lengths.append(int(arrays["actions"].shape[0]))
            names_by_stream.append(names)
        train, valid = _valid_split(names_by_stream, seed)
        writer.set_mask("train", train)
        writer.set_mask("valid", valid)
        for s, names in zip(streams, names_by_stream):
            if s.profile is not None:
                writer.set_mask(s.profile, names)
        summary = _summary(spec, streams, journal, lengths, seed, workers, wall_s, resumed)
        writer.set_attr("generation", summary)
        writer.commit()
    out.with_name(out.name + ".stats.json").write_text(json.dumps(
        {**summary, "attempts": sorted(journal.done.values(),
                                       key=lambda r: (r["stream"], r["index"]))}, indent=1))
    return summary


def _summary(spec: TaskSpec, streams: list[Stream], journal: Journal, lengths: list[int],
             seed: int, workers: int, wall_s: float, resumed: int) -> dict[str, Any]:
    per_stream = {}
    for s in streams:
        recs = [r for (st, _), r in journal.done.items() if st == s.stream]
        ok = sum(r["success"] for r in recs)
        per_stream[s.profile or "default"] = {
            "kept": len(s.kept(journal.done)), "attempts": len(recs), "successes": ok,
            "failures": len(recs) - ok}
    attempts = list(journal.done.values())
    return {
        "task": spec.name, "seed": seed, "workers": workers, "demos": len(lengths),
        "attempts": len(attempts), "failures": sum(not r["success"] for r in attempts),
        "success_rate": sum(r["success"] for r in attempts) / max(1, len(attempts)),
        "length_mean": float(np.mean(lengths)), "length_min": int(min(lengths)),
        "length_max": int(max(lengths)), "wall_s": round(wall_s, 1),
        "attempts_resumed": resumed, "per_profile": per_stream,
        "machine": f"{platform.machine()} {os.cpu_count()} cpus", "python": sys.version.split()[0],
    }


def parse_cameras(spec: TaskSpec, names: str | None, size: str | None) -> Cameras:
    """`agentview,robot0_eye_in_hand` (or the keys, `agentview_image`) and `84x84` -> the
    task's (camera key, (H, W)) pairs; a ValueError naming the task's cameras."""
    if not names:
        if size:
            raise ValueError("--camera-size needs --cameras")
        return ()
    from envs.video import parse_size
    hw = parse_size(size) if size else tuple(spec.camera_size)
    out = []
    for name in (n.strip() for n in names.split(",") if n.strip()):
        key = name if name in spec.cameras else f"{name}_image"
        if key not in spec.cameras:
            raise ValueError(f"task {spec.name!r} has no camera {name!r}; its cameras: "
                             f"{', '.join(spec.cameras) or 'none'}")
        if key not in dict(out):
            out.append((key, hw))
    return tuple(out)


@cli("python -m envs.generate", needs=("sim",))
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m envs.generate", description=__doc__.split("\n")[0])
    p.add_argument("--task", required=True, choices=task_names())
    p.add_argument("--demos", type=int, default=None,
                   help=f"demos to keep (default {DEFAULT_DEMOS_OTHER}; square_mh 300)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0, help="base seed of the demo seed sequence")
    p.add_argument("--fresh", action="store_true",
                   help="discard an unfinished run's journal instead of resuming it")
    p.add_argument("--max-failures", type=int, default=None)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--cameras", default=None, metavar="CAM[,CAM...]",
                   help="also record these cameras' frames (the task's: pusht `pixels`, "
                        "robosuite `agentview`, `robot0_eye_in_hand`)")
    p.add_argument("--camera-size", default=None, metavar="HxW",
                   help="the cameras' frame size (default: the task's, Push-T 96x96, "
                        "robosuite 84x84)")
    args = p.parse_args(argv)
    demos = args.demos or DEFAULT_DEMOS.get(args.task, DEFAULT_DEMOS_OTHER)
    if demos < 1 or args.workers < 1:
        p.error("--demos and --workers must be positive")
    if args.out.exists() and not args.fresh:
        p.error(f"{args.out} exists; remove it or pass --fresh to overwrite")
    try:
        cameras = parse_cameras(get_task(args.task), args.cameras, args.camera_size)
    except ValueError as e:
        p.error(str(e))
    if cameras and os.environ.get("MUJOCO_GL", "disable") in ("", "disable"):
        os.environ["MUJOCO_GL"] = "egl"             # robosuite renders offscreen
    os.environ.setdefault("MUJOCO_GL", "disable")   # inherited by the spawned workers
    try:
        s = run_generation(args.task, demos, args.out, args.workers, args.seed, args.fresh,
                           args.max_failures, progress=not args.no_progress, cameras=cameras)
    except KeyboardInterrupt:
        print(f"\ninterrupted; finished attempts are kept in {args.out}.parts/ - rerun the same "
              "command to resume", file=sys.stderr)
        raise
    print(f"{s['task']}: kept {s['demos']} demos from {s['attempts']} attempts "
          f"({s['failures']} failed, success {100 * s['success_rate']:.1f}%), length mean "
          f"{s['length_mean']:.0f} min {s['length_min']} max {s['length_max']}, "
          f"{s['wall_s']:.0f} s with {s['workers']} workers -> {args.out}")
    for name, st in s["per_profile"].items():
        if name != "default":
            print(f"  {name}: {st['kept']} kept, {st['failures']} failed of {st['attempts']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
