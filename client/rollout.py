"""Roll a policy out over the network and measure success rate and latency.

    python -m client.rollout --task square_ph [--server http://127.0.0.1:8000 | grpc://127.0.0.1:50051]
        [--policy NAME] [--sampler ragdp-ve] [--leap-ratio 0.75] [--num-steps 40] [--base dpmpp]
        [--episodes 50] [--seed 100000] [--num-envs 4] [--out OUT.json] [--resume | --overwrite]
        [--video DIR [--video-episodes 4] [--video-size 256x256]]

With only --task, the server's default policy for the task runs its default request (listed
by GET /v1/policies); with --sampler alone, the task's policy that offers it. Environments run
in parallel worker processes (one client connection each), so concurrent requests reach the
server and its batching. Every finished episode is appended to OUT.jsonl.gz as it ends; --resume
continues an interrupted run without repeating finished seeds (and refuses episodes recorded
with another policy or configuration); Ctrl-C leaves a valid partial result. Without --out, a
run writes rollouts/<task>-<policy>-<every setting of its request>.json under $RAGDP_RESULTS
(else ~/.local/share/ragdp/results), so two configurations never share a file; a complete
result is replaced only with --overwrite. The summary table goes to stdout, progress to stderr.
A server that has just become ready answers on the eager network while its fast engines build
(the same actions, slower): the rollout waits for its policy's engine first (--engine-wait).
A call that keeps failing transiently for the whole retry budget (--retry-budget seconds, long
enough to outlast a server restart) ends its episode as an error, counted apart, never as a
success.

--video DIR writes an MP4 of each of the run's first --video-episodes episodes (envs/video.py:
seed, outcome, policy and request in the file name; step, NFE and call latency on the frame);
only those episodes render. An image policy (`image_shapes` in the listing) gets the task's
cameras at its frame size (TaskSpec.cameras: Push-T's `pixels` as `observation.image`, the
robosuite tasks' `agentview_image` and `robot0_eye_in_hand_image`), sent as uint8 frames over
HTTP and gRPC alike. Robosuite renders offscreen with MUJOCO_GL=egl (set when unset).

Exit status: 0 all episodes finished; 1 some ended in errors (--resume retries them);
2 a configuration the server would reject, or no server; 130 interrupted.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from envs.base import EVAL_SEED_START
from envs.episode import Chunk, call_seed
from envs.ray_pool import ray_executor
from envs.realtime import Realtime, add_realtime_arguments, realtime_from_args, realtime_tag
from envs.runner import (
    add_max_steps_argument,
    begin_run,
    default_results_dir,
    read_records,
    records_path,
    refuse_complete,
    run_episodes,
    run_summary,
)
from envs.tasks import get_task, task_names
from envs.video import add_video_arguments, request_tag, video_config, videos_of
from envs.worker import EpisodeEnv
from ragdp.atomic import write_json_atomic
from ragdp.errors import ConfigError, EpisodesFailed, cli
from ragdp.extras import require
from ragdp_client import (
    HttpTransport,
    PolicyChoiceError,
    RemoteError,
    RetryPolicy,
    connect,
    select_policy,
)
from ragdp_wire.contract import (
    ActRequest,
    AddDemonstrations,
    Code,
    Demonstration,
    PolicyInfo,
    SamplingRequest,
    add_sampling_arguments,
    sampling_from_args,
)
from ragdp_wire.wire import to_json


@dataclasses.dataclass(frozen=True)
class GrowKB:
    """Where a run's successful episodes go: the server's admin call (HTTP)."""
    server: str                   # the HTTP base URL
    admin_key: str
    policy: str                   # the served policy whose bundle's knowledge base grows
    task: str
    keys: tuple[str, ...]         # the policy's observation keys and dims, in the flat order
    dims: tuple[int, ...]
    index: tuple[int, ...] | None = None   # the policy's flat order in the task's (None: same)

    def add(self, transport: HttpTransport, seed: int, observations, actions) -> None:
        """Post one episode over the run's own transport (its TLS settings, timeouts and
        retries); a failure is reported on stderr, never fails the episode."""
        if self.index is not None:
            observations = observations[:, list(self.index)]
        bounds = np.cumsum((0, *self.dims))
        demo = Demonstration(
            name=f"client.rollout:{self.task}:seed-{seed}:{uuid.uuid4().hex[:8]}",
            observation={k: observations[:, bounds[i]:bounds[i + 1]]
                         for i, k in enumerate(self.keys)},
            actions=actions)
        try:
            transport.add_demonstrations(AddDemonstrations(
                [demo], policy=self.policy,
                source=f"client.rollout --grow-kb, {self.task} seed {seed}"),
                self.admin_key, timeout_s=120)
        except RemoteError as e:
            print(f"--grow-kb: seed {seed} not added: {e}", file=sys.stderr)


class RemoteAct:
    """An act-function over the network; per-call seeds derive from the episode seed. `index`
    (observation_index) puts the task's flat observation into the policy's order; `cameras`
    ({the policy's image key: the task's camera key}, image policies) names the frames."""

    def __init__(self, server: str, api_key: str | None, timeout_s: float, budget_s: float,
                 policy: str, request: SamplingRequest, grow: GrowKB | None = None,
                 index: tuple[int, ...] | None = None,
                 cameras: dict[str, str] | None = None, n_obs_steps: int = 2,
                 max_committed: int = 0):
        self.transport = connect(server, api_key, timeout_s, RetryPolicy(budget_s=budget_s))
        # real time (envs.realtime): the chunk from the window's last step, the prefix cap
        self.n_obs_steps, self.max_committed = n_obs_steps, max_committed
        self.policy, self.request, self.grow = policy, request, grow
        self.index = None if index is None else np.asarray(index)
        self.cameras = dict(cameras or {})
        self.episode_seed, self.calls = 0, 0
        self.session = ""

    def begin_episode(self, seed: int) -> None:
        """A new episode: its own warm-start session, reset at its first call."""
        self.episode_seed, self.calls = seed, 0
        self.session = f"rollout-{uuid.uuid4().hex[:12]}-{seed}"

    def __call__(self, obs, images: dict[str, np.ndarray] | None = None,
                 committed: np.ndarray | None = None, executed_steps: int | None = None,
                 ahead: bool = False) -> Chunk:
        """One call. Real time (envs.realtime): `committed` and `executed_steps` go with the
        request, and with `ahead` the chunk's actions from the window's last step come back."""
        if self.index is not None:
            obs = obs[..., self.index]
        frames = ({key: images[camera] for key, camera in self.cameras.items()}
                  if self.cameras else None)
        r = self.transport.act(ActRequest(observation=obs, images=frames, policy=self.policy,
                                          seed=call_seed(self.episode_seed, self.calls),
                                          session=self.session, reset=self.calls == 0,
                                          return_chunk=ahead, committed=committed,
                                          executed_steps=executed_steps,
                                          **self.request.as_dict()))
        self.calls += 1
        info = {k: v for k, v in to_json(r).items() if k not in ("actions", "chunk", "policy")}
        return Chunk(r.actions, info,
                     ahead=r.chunk[self.n_obs_steps - 1:] if ahead and r.chunk is not None
                     else None)

    def end_episode(self, seed: int, success: bool, observations, actions) -> None:
        if self.grow is not None and success:
            self.grow.add(self.transport, seed, observations, actions)


def _make_remote(*args) -> RemoteAct:
    return RemoteAct(*args)


def choose_policy(policies: list[PolicyInfo], task: str, name: str | None,
                  request: SamplingRequest) -> PolicyInfo:
    """The policy `name` (or, unset, `request`) means for `task`; a ConfigError whose message
    lists the choices that can run the task (`check_compatible`) with a command to copy, or
    says to serve one when none can."""
    try:
        return select_policy(policies, task, name, request.sampler)
    except PolicyChoiceError as e:
        by_name = {p.name: p for p in policies}
        fits = [n for n in e.choices if n in by_name and runs_task(by_name[n], task)]
        if not fits:
            fits = [p.name for p in policies if runs_task(p, task)]
        if not fits:
            raise ConfigError(
                f"{e}\nnone of the served policies can run task {task!r} (it provides "
                f"{list(get_task(task).obs_keys)}, {get_task(task).action_dim}-d actions): "
                f"serve one, e.g. its bundle with `python -m service --bundle DIR` (with no "
                f"--bundle, `python -m service` serves every shipped bundle)") from None
        e = PolicyChoiceError(str(e), fits)
        offering = [n for n in e.choices if n in by_name
                    and (request.sampler is None or request.sampler in by_name[n].samplers)]
        if request.sampler and e.choices and not offering:
            # no policy offers the sampler: the commands that would work name what each serves
            cmds = "\n".join(
                f"  python -m client.rollout --task {task} --policy {n} --sampler "
                f"{{{','.join(by_name[n].samplers)}}}" for n in e.choices if n in by_name)
            why = ("" if not request.sampler.startswith("ragdp") or any(
                by_name[n].knowledge_base_entries for n in e.choices if n in by_name) else
                f"\n{request.sampler} needs a knowledge base, which none of these policies has "
                "(a converted LeRobot policy gets one from ragdp.convert lerobot --data "
                "DATASET_DIR, or later from ragdp.kb build)")
            raise ConfigError(f"{e}{why}\nwhat they serve instead:\n{cmds}") from None
        flag = f" --sampler {request.sampler}" if request.sampler else ""
        cmds = "\n".join(f"  python -m client.rollout --task {task} --policy {n}{flag}"
                         for n in (offering or e.choices))
        raise ConfigError(f"{e}\nchoose one:\n{cmds}") from None


def observation_index(policy: PolicyInfo, task: str) -> tuple[int, ...] | None:
    """Where the policy's flat observation is in the task's (None: the same order): a policy
    observes the task's own keys, or LeRobot's feature names for them (TaskSpec.lerobot_features,
    e.g. a converted LeRobot policy's observation.state and observation.environment_state); an
    image policy may observe a part of them (it sees the rest through its cameras)."""
    try:
        index = get_task(task).observation_index(list(policy.observation_keys),
                                                 dict(policy.observation_dims),
                                                 partial=bool(policy.image_shapes))
    except ValueError as e:
        raise ConfigError(f"policy {policy.name!r} {e}") from None
    return None if index is None else tuple(int(i) for i in index)


def policy_cameras(policy: PolicyInfo, task: str) -> tuple[dict[str, str], EpisodeEnv]:
    """An image policy's cameras: {its image key: the task's camera key}, and the env they
    need (each camera at the policy's frame size); a ConfigError naming what the task renders
    when the policy needs a camera the task does not render."""
    if not policy.image_shapes:
        return {}, EpisodeEnv()
    spec = get_task(task)
    try:
        cameras = spec.camera_keys(list(policy.image_shapes))
    except ValueError as e:
        raise ConfigError(f"policy {policy.name!r} {e}") from None
    sizes = {}
    for key, shape in policy.image_shapes.items():
        if len(shape) != 3 or int(shape[0]) != 3:
            raise ConfigError(f"policy {policy.name!r} takes {key} frames of shape {shape}; "
                              f"task {task!r} renders RGB frames, (3, H, W)")
        sizes[cameras[key]] = (int(shape[1]), int(shape[2]))
    return cameras, EpisodeEnv(cameras=tuple(sizes.items()))


def runs_task(policy: PolicyInfo, task: str) -> bool:
    """Whether `policy` can run `task` (`check_compatible` passes)."""
    try:
        check_compatible(policy, task)
    except ConfigError:
        return False
    return True


def check_compatible(policy: PolicyInfo, task: str) -> None:
    spec = get_task(task)
    observation_index(policy, task)
    policy_cameras(policy, task)
    if policy.action_dim != spec.action_dim:
        raise ConfigError(f"policy {policy.name!r} outputs {policy.action_dim}-d actions; "
                          f"task {task!r} takes {spec.action_dim}")


def resolve(policy: PolicyInfo, request: SamplingRequest) -> SamplingRequest:
    """Every setting made explicit from the listing (what the server would run: its
    `sampler_defaults` for the sampler asked for, else its `defaults`), so that a run's summary
    records its configuration and a resume can compare it. Whether the server runs it at all
    is the server's to say (`probe`)."""
    try:
        request.check()
    except ValueError as e:
        raise ConfigError(str(e)) from None
    sampler = request.sampler or policy.defaults.sampler
    if sampler not in policy.samplers:
        raise ConfigError(f"sampler {sampler!r} is not offered by {policy.name}: it serves "
                          f"{policy.samplers}")
    return request.filled(policy.sampler_defaults[sampler] if request.sampler
                          else policy.defaults)


def probe(server: str, policy: PolicyInfo, request: SamplingRequest, api_key: str | None,
          timeout_s: float, budget_s: float) -> None:
    """One call with `request` on a neutral observation (the middle of nothing: zeros, blank
    frames): a ConfigError with the server's own message for a request it refuses, before
    any episode runs (the server validates; the client does not repeat its rules)."""
    obs = np.zeros((policy.n_obs_steps, policy.obs_dim), np.float32)
    images = {k: np.zeros((policy.n_obs_steps, *shape), np.uint8)
              for k, shape in policy.image_shapes.items()} or None
    transport = connect(server, api_key, timeout_s, RetryPolicy(budget_s=budget_s))
    try:
        transport.act(ActRequest(observation=obs, images=images, policy=policy.name, seed=0,
                                 **request.as_dict()))
    except RemoteError as e:
        if e.code == Code.INVALID_ARGUMENT.label:
            raise ConfigError(f"the server refuses this request: {e}") from None
        raise ConfigError(f"{server}: {e}") from None
    finally:
        transport.close()


def format_summary(s: dict[str, Any]) -> str:
    def ms(d: dict, k: str) -> str:
        return "-" if d.get(k) is None else f"{d[k]:.1f}"
    lo, hi = s["ci95"]
    rate = "-" if s["success_rate"] is None else f"{s['success_rate']:.3f}"
    rows = [
        ("policy / sampler", f"{s['policy']} / {s['sampler']} steps={s['num_steps']} "
                             f"r={s['leap_ratio']} base={s.get('base')}"
                             + "".join(f" {k}={s[key]}" for k, key in (
                                 ("sigma", "start_sigma"), ("k", "retrieval_k"))
                                 if s.get(key) is not None)),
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
    for label, key in (("round trip ms", "call_latency_ms"),
                       ("server total ms", "server_compute_ms"),
                       ("server queue ms", "server_queue_ms"), ("overhead ms", "overhead_ms")):
        d = s[key]
        rows.append((label, f"p50 {ms(d, 'p50')}  p95 {ms(d, 'p95')}  p99 {ms(d, 'p99')}"))
    aps = s.get("actions_per_s")
    rows.append(("actions per second", "-" if aps is None else f"{aps:.1f}"))
    rt = s.get("realtime")
    if rt:
        cfg = s.get("realtime_config") or {}
        d = rt["delay_steps"]

        def f(v, spec=".2f"):
            return "-" if v is None else format(v, spec)
        rows += [
            ("real time", f"{rt['mode']} (delay {cfg.get('delay_steps', '-')} steps / "
                          f"+{cfg.get('delay_ms', 0):g} ms, aggregate {cfg.get('aggregate')})"),
            ("delay steps per call", f"p50 {f(d.get('p50'), '.0f')}  p99 "
                                     f"{f(d.get('p99'), '.0f')}"),
            ("stalls / idle steps", f"{f(rt['stalls'], '.1f')} / {f(rt['idle_steps'], '.1f')} "
                                    f"per episode ({rt['stall_episodes']} episodes stalled)"),
            ("jerk boundary / within", f"{f(rt['boundary_jerk'], '.4f')} / "
                                       f"{f(rt['within_jerk'], '.4f')} (ratio "
                                       f"{f(rt['jerk_ratio'])})"),
            ("time to success s", f(rt["time_to_success_s"])),
        ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def server_policies(server: str, api_key: str | None = None, timeout_s: float = 30.0,
                    budget_s: float = 20.0) -> list[PolicyInfo]:
    """What the server serves; a ConfigError when it cannot be asked."""
    probe = connect(server, api_key, timeout_s, RetryPolicy(budget_s=budget_s))
    try:
        return probe.policies()
    except RemoteError as e:
        raise ConfigError(f"{server}: {e}") from None
    finally:
        probe.close()


ENGINE_WAIT_S = 300.0
"""How long a rollout waits by default for its policy's fast engine (60 s under load here)."""


def wait_for_engine(server: str, policy: PolicyInfo, api_key: str | None = None,
                    timeout_s: float = 30.0, budget_s: float = 20.0,
                    wait_s: float = ENGINE_WAIT_S) -> PolicyInfo:
    """The policy's listing once the server runs it on its fast engine: a server that has just
    become ready answers on the eager reference network while the engines build (the same
    actions, several times slower: a run's latencies would be the eager network's), so while
    the listing's `engine` says `building`, this polls it, at most `wait_s` seconds (0: not
    at all), saying so on stderr."""
    if wait_s <= 0 or policy.engine != "building":
        return policy
    print(f"waiting up to {wait_s:g} s for {policy.name}'s fast engine: the server answers on "
          f"the eager network while it is built, the same actions, slower "
          f"(--engine-wait 0 starts at once)", file=sys.stderr)
    t0 = time.monotonic()
    while time.monotonic() - t0 < wait_s:
        time.sleep(min(1.0, max(0.0, wait_s - (time.monotonic() - t0))))
        now = next((p for p in server_policies(server, api_key, timeout_s, budget_s)
                    if p.name == policy.name), None)
        if now is None:
            raise ConfigError(f"{server}: the policy {policy.name!r} is no longer served")
        if now.engine != "building":
            print(f"{policy.name}: engine {now.engine} after {time.monotonic() - t0:.0f} s",
                  file=sys.stderr)
            return now
        policy = now
    print(f"{policy.name}: its engine is still building after {wait_s:g} s: starting on the "
          "eager network (latencies will be the eager network's until it is in)",
          file=sys.stderr)
    return policy


def default_out(task: str, policy: PolicyInfo, request: SamplingRequest, seed: int,
                max_steps: int | None, realtime: Realtime | None = None) -> Path:
    """Where a rollout writes without --out: under $RAGDP_RESULTS (envs.runner.
    default_results_dir) rollouts/, named by the task, the policy, every setting of the
    resolved request and a first seed or episode cap that is not the default, so that runs
    of two configurations never share a file (and one configuration's runs do: --resume)."""
    tag = request_tag(policy.name, request.as_dict())
    parts = [tag if tag.startswith(f"{task}-") else f"{task}-{tag}"]
    if seed != EVAL_SEED_START:
        parts.append(f"seed{seed}")
    if max_steps is not None:
        parts.append(f"max{max_steps}")
    if realtime is not None:
        parts.append(realtime_tag(realtime))
    return default_results_dir() / "rollouts" / f"{'-'.join(parts)}.json"


def plan_run(task: str, server: str, request: SamplingRequest, api_key: str | None = None,
             timeout_s: float = 30.0, budget_s: float = 20.0, policy: str | None = None,
             check: bool = True) -> tuple[PolicyInfo, SamplingRequest]:
    """Ask the server what it serves; the policy and the fully resolved request of a run
    (with `check`, also whether the server runs that request: `probe`)."""
    info = choose_policy(server_policies(server, api_key, timeout_s, budget_s), task, policy,
                         request)
    check_compatible(info, task)
    resolved = resolve(info, request)
    if check:
        probe(server, info, resolved, api_key, timeout_s, budget_s)
    return info, resolved


def rollout(task: str, server: str, request: SamplingRequest, episodes: int, seed: int,
            num_envs: int, out: Path | None, resume: bool = False, api_key: str | None = None,
            timeout_s: float = 30.0, budget_s: float = 20.0, max_steps: int | None = None,
            progress: bool = True, ray: str | None = None, grow_kb: bool = False,
            policy: str | None = None, video: str | Path | None = None,
            video_episodes: int = 4, video_size: tuple[int, int] | None = None,
            overwrite: bool = False, engine_wait_s: float = ENGINE_WAIT_S,
            realtime: Realtime | None = None) -> dict[str, Any]:
    """Run a rollout and return (and write) its summary. KeyboardInterrupt carries the partial
    summary in its args. `grow_kb`: every successful episode is added to the server's
    knowledge base as it ends (the admin call; RAGDP_ADMIN_KEY), so later episodes retrieve
    from it. `video`: a directory for MP4s of the first `video_episodes` episodes
    (envs/video.py), listed in the summary's `videos`. A complete result in `out` is replaced
    only with `overwrite` (or continued with `resume`). Before the first episode it waits up
    to `engine_wait_s` for the policy's fast engine (`wait_for_engine`). `realtime`: the
    episodes run on the simulated clock (envs.realtime), the robot moving while calls are in
    flight."""
    policy, request = plan_run(task, server, request, api_key, timeout_s, budget_s, policy)
    if out and not resume and not overwrite:
        refuse_complete(out)            # before waiting for anything
    policy = wait_for_engine(server, policy, api_key, timeout_s, budget_s, engine_wait_s)
    grow = None
    if grow_kb:
        key = os.environ.get("RAGDP_ADMIN_KEY")
        if not server.startswith(("http://", "https://")):
            raise ConfigError("--grow-kb adds episodes through the HTTP admin call: give an "
                              "http:// --server")
        if not key:
            raise ConfigError("--grow-kb needs the server's admin key in RAGDP_ADMIN_KEY")
        if resume:
            raise ConfigError("--grow-kb changes the policy's fingerprint as it runs: such a "
                              "run cannot be resumed; start a new one")
    index = observation_index(policy, task)
    if grow_kb:
        grow = GrowKB(server, key, policy.name, task, tuple(policy.observation_keys),
                      tuple(int(policy.observation_dims[k]) for k in policy.observation_keys),
                      index)
    cameras, env = policy_cameras(policy, task)
    factory = functools.partial(_make_remote, server, api_key, timeout_s, budget_s,
                                policy.name, request, grow, index, cameras,
                                policy.n_obs_steps, policy.max_committed)
    if realtime is not None:
        if realtime.mode == "prefix" and not policy.max_committed:
            raise ConfigError(f"--realtime prefix: the server's policy {policy.name!r} takes no "
                              "committed actions (an older server); use --realtime async")
        env = dataclasses.replace(env, realtime=realtime)
    seeds = list(range(seed, seed + episodes))
    if video is not None:
        try:
            env = dataclasses.replace(env, video=video_config(
                task, video, seeds, video_episodes, request_tag(policy.name, request.as_dict()),
                video_size, get_task(task).control_freq))
        except ValueError as e:
            raise ConfigError(str(e)) from None
    jsonl = records_path(out) if out else None
    header = {"task": task, "server": server, "policy": policy.name,
              "policy_fingerprint": policy.fingerprint or None,
              **request.as_dict(),
              "max_steps": max_steps or get_task(task).max_steps,
              "seeds": [seeds[0], seeds[-1]], "num_envs": num_envs,
              "engine": policy.engine or None,        # what ran the network at the start
              "realtime_config": realtime.as_dict() if realtime else None,
              **({"grow_kb": True} if grow_kb else {})}
    if out:
        begin_run(out, header, resume, overwrite)
    interrupted = False
    try:
        records = run_episodes(task, seeds, factory, n_obs_steps=policy.n_obs_steps,
                               n_action_steps=policy.n_action_steps, workers=num_envs,
                               max_steps=max_steps, record_file=jsonl, resume=resume,
                               progress=progress,
                               desc=f"{task} {policy.name} {request.sampler}",
                               executor=ray_executor(ray, task, factory, env) if ray else None,
                               env=env)
    except KeyboardInterrupt:
        interrupted = True
        records = read_records(jsonl) if jsonl else []
    summary = run_summary(header, records, episodes, interrupted)
    if env.video is not None:
        summary["videos"] = videos_of(env.video)
    if grow_kb:                 # what the run grew the policy into
        after = next((p for p in server_policies(server, api_key, timeout_s)
                      if p.name == policy.name), None)
        summary["policy_fingerprint_after"] = after.fingerprint if after else None
        summary["knowledge_base_entries"] = [policy.knowledge_base_entries,
                                             after.knowledge_base_entries if after else None]
    if out:
        write_json_atomic(out, summary)
    if interrupted:
        raise KeyboardInterrupt(summary)
    return summary


def add_server_args(ap: argparse.ArgumentParser, timeout: float = 30.0) -> None:
    ap.add_argument("--server", default=os.environ.get("RAGDP_SERVER", "http://127.0.0.1:8000"))
    ap.add_argument("--timeout", type=float, default=timeout, help="per-call timeout, seconds")
    ap.add_argument("--retry-budget", type=float, default=20.0,
                    help="seconds to keep retrying transient failures of a call (default 20)")
    ap.add_argument("--api-key", default=os.environ.get("RAGDP_API_KEY"))
    ap.add_argument("--ray", nargs="?", const=os.environ.get("RAY_ADDRESS", "local"),
                    default=None, metavar="local|auto|ADDRESS",
                    help="run the episodes as Ray tasks on a cluster (bare --ray: RAY_ADDRESS, "
                         "else a local one); --num-envs of them at once")


@cli("python -m client.rollout", needs=("sim", "robot"))
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m client.rollout", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", required=True, choices=task_names())
    add_server_args(ap)
    ap.add_argument("--policy", default=None)
    add_sampling_arguments(ap)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=EVAL_SEED_START)
    ap.add_argument("--num-envs", type=int, default=4)
    add_max_steps_argument(ap)
    ap.add_argument("--out", type=Path, default=None,
                    help="the summary JSON (episodes beside it, OUT.jsonl.gz); default: "
                         "rollouts/TASK-POLICY-REQUEST.json under $RAGDP_RESULTS, else "
                         "~/.local/share/ragdp/results, named by every sampling setting")
    ap.add_argument("--resume", action="store_true",
                    help="continue the run in OUT: its finished episodes are kept")
    ap.add_argument("--overwrite", action="store_true",
                    help="replace a complete result in OUT (without it, or --resume, a "
                         "complete result is never replaced)")
    ap.add_argument("--engine-wait", type=float, default=ENGINE_WAIT_S, metavar="SECONDS",
                    help="wait this long at most for the policy's fast engine when the server "
                         "is still building it (0: start at once, on the eager network; "
                         "default %(default)g)")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--grow-kb", action="store_true",
                    help="add every successful episode to the server's knowledge base as it "
                         "ends (its admin call: RAGDP_ADMIN_KEY; HTTP; not resumable)")
    add_video_arguments(ap)
    add_realtime_arguments(ap)
    args = ap.parse_args(argv)
    if args.ray:
        require("python -m client.rollout --ray", "ray")
    try:
        request = sampling_from_args(args)
        realtime = realtime_from_args(args)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    out = args.out
    if out is None:
        info, resolved = plan_run(args.task, args.server, request, args.api_key, args.timeout,
                                  args.retry_budget, args.policy, check=False)
        out = default_out(args.task, info, resolved, args.seed, args.max_steps, realtime)
    try:
        s = rollout(args.task, args.server, request, args.episodes, args.seed, args.num_envs,
                    out, args.resume, args.api_key, args.timeout, args.retry_budget,
                    args.max_steps, not args.no_progress, args.ray, args.grow_kb, args.policy,
                    args.video, args.video_episodes, args.video_size, args.overwrite,
                    args.engine_wait, realtime)
    except KeyboardInterrupt as e:
        s = e.args[0] if e.args and isinstance(e.args[0], dict) else None
        if s:
            print(format_summary(s), flush=True)
        print(f"interrupted: partial result in {out} (resume with --resume)", file=sys.stderr)
        raise
    # the summary is the tool's output (stdout: `> out.txt` keeps it); progress and notes
    # go to stderr
    print(format_summary(s))
    print(f"results: {out} and {records_path(out)}", flush=True)
    if s.get("videos") is not None:
        print(f"videos: {len(s['videos'])} in {args.video}", file=sys.stderr)
    if s["errors"]:
        raise EpisodesFailed(f"{s['errors']} episode(s) ended in errors: rerun with --resume "
                             f"to retry them")
    return 0


if __name__ == "__main__":
    sys.exit(main())
