"""Runs many episodes in worker processes: the shared machinery of `envs.evaluate` (policy in
each worker) and `client.rollout` (policy behind the network).

Each worker builds its environment and its act-function once (from a picklable factory) and
runs `envs.episode.run_episode` per seed. Finished episodes are appended to a records file
(X.jsonl.gz beside the summary X.json, `records_path`) as they end (`RecordSink`), so an
interrupted run keeps them, and `resume` skips the seeds already finished there (errored ones
run again). An episode whose act-function keeps failing
is recorded with `error` set, never as a success.
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import zlib
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, wait
from pathlib import Path

from tqdm import tqdm

from ragdp.atomic import write_atomic, write_json_atomic
from ragdp.errors import ConfigError
from ragdp_wire.contract import SAMPLING_FIELDS

from .episode import ActFn, EpisodeRecord, summarize
from .worker import EpisodeEnv, EpisodeExecutor, LocalExecutor, WorkerSetupError

RECORDS_SUFFIX = ".jsonl.gz"


def records_path(out: Path) -> Path:
    """Where the per-episode records of the run summarised in `out` (X.json) go: X.jsonl.gz,
    one gzip member per episode (a torn last member from a crash is ignored on reading)."""
    return out.with_suffix(RECORDS_SUFFIX)


def default_results_dir() -> Path:
    """Where the tools write when no --out is given: $RAGDP_RESULTS, else ragdp/ under
    $XDG_DATA_HOME (~/.local/share): outside the source tree."""
    if os.environ.get("RAGDP_RESULTS"):
        return Path(os.environ["RAGDP_RESULTS"])
    base = os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share"
    return Path(base) / "ragdp" / "results"


def read_lines(path: Path) -> list[str]:
    """The JSON lines of a records file: gzip members (X.jsonl.gz), or plain text for the
    X.jsonl files of runs written before 2026-12-20; a torn tail is dropped."""
    if path.suffix != ".gz":
        return path.read_text().splitlines() if path.exists() else []
    if not path.exists():
        legacy = path.with_suffix("")              # X.jsonl
        return legacy.read_text().splitlines() if legacy.exists() else []
    data, text = path.read_bytes(), []
    while data:
        d = zlib.decompressobj(wbits=31)
        try:
            member = d.decompress(data)
        except zlib.error:
            break
        if not d.eof:                             # the last member was cut short
            break
        text.append(member)
        data = d.unused_data
    return b"".join(text).decode(errors="replace").splitlines()


def read_records(path: Path) -> list[EpisodeRecord]:
    """Episodes in a records file (records_path), the last record of each seed (a resumed run
    re-runs errored episodes); a torn last record from a crash is ignored."""
    by_seed: dict[int, EpisodeRecord] = {}
    for line in read_lines(path):
        try:
            rec = EpisodeRecord(**json.loads(line))
        except (json.JSONDecodeError, TypeError):
            continue
        by_seed[rec.seed] = rec
    return list(by_seed.values())


def _member(rec: EpisodeRecord) -> bytes:
    return gzip.compress((json.dumps(rec.to_json()) + "\n").encode(), mtime=0)


class RecordSink:
    """Appends episode records to a records file, each one a gzip member fsynced as it ends.

    The file is opened per record and its (inode, size) checked against what this run last
    wrote: when something replaced or truncated it under the run (an editor, a `git checkout`
    or `git stash` of a results folder), it is rewritten atomically with the records held in
    memory merged over what is there now, so no finished episode is lost to a stale handle."""

    def __init__(self, path: Path, records: list[EpisodeRecord]):
        self.path = path
        self.records = {r.seed: r for r in records}
        self._written: tuple[int, int] | None = self._stat()

    def _stat(self) -> tuple[int, int] | None:
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return None
        return st.st_ino, st.st_size

    def add(self, rec: EpisodeRecord) -> None:
        self.records[rec.seed] = rec
        if self._stat() != self._written:
            self.sync()
            return
        with open(self.path, "ab") as f:
            f.write(_member(rec))
            f.flush()
            os.fsync(f.fileno())
        self._written = self._stat()

    def sync(self) -> None:
        """Make the file hold every record of this run: rewrite it if it changed under us."""
        if self._stat() == self._written and self._written is not None:
            return
        merged = {r.seed: r for r in read_records(self.path)} | self.records
        write_atomic(self.path, b"".join(_member(r) for r in merged.values()))
        self._written = self._stat()


def run_episodes(task: str, seeds: list[int], make_act: Callable[[], ActFn], *,
                 n_obs_steps: int, n_action_steps: int, workers: int = 1,
                 max_steps: int | None = None, record_file: Path | None = None,
                 resume: bool = False,
                 progress: bool = True, desc: str = "episodes",
                 executor: Callable[[int], EpisodeExecutor] | None = None,
                 env: EpisodeEnv | None = None) -> list[EpisodeRecord]:
    """Run an episode per seed; returns the records (earlier ones first when resuming).
    `workers` episodes run at once, in local worker processes (envs.worker.LocalExecutor) or
    in what `executor(workers)` makes (envs.ray_pool.ray_executor: Ray tasks on a cluster).
    KeyboardInterrupt stops new episodes, keeps the finished ones, and re-raises. `env`: what
    the local workers' envs render (cameras, videos; envs.worker.EpisodeEnv); an `executor`
    takes its own."""
    done: list[EpisodeRecord] = []
    if record_file is not None:
        record_file.parent.mkdir(parents=True, exist_ok=True)
        if resume:   # finished episodes are kept; errored ones run again
            done = [r for r in read_records(record_file)
                    if r.seed in set(seeds) and r.error is None]
        elif record_file.exists():
            record_file.unlink()
    finished = {r.seed for r in done}
    todo = [s for s in seeds if s not in finished]
    bar = tqdm(total=len(seeds), initial=len(finished), desc=desc, disable=not progress,
               dynamic_ncols=True)
    sink = RecordSink(record_file, done) if record_file is not None else None
    n = max(1, min(workers, len(todo) or 1))
    pool = executor(n) if executor is not None else LocalExecutor(n, task, make_act, env)
    pending: set[Future] = set()
    queue = list(todo)
    try:
        while queue or pending:
            while queue and len(pending) < pool.in_flight:
                pending.add(pool.submit(queue.pop(0), n_obs_steps, n_action_steps, max_steps))
            finished_now, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished_now:
                result = fut.result()
                if "setup_error" in result:
                    raise WorkerSetupError(result["setup_error"])
                rec = EpisodeRecord(**result)
                done.append(rec)
                if sink is not None:
                    sink.add(rec)
                bar.update(1)
                k = sum(r.success for r in done if r.error is None)
                n = sum(r.error is None for r in done)
                bar.set_postfix(success=f"{k}/{n}", errors=len(done) - n)
    except (KeyboardInterrupt, WorkerSetupError):
        for fut in pending:
            fut.cancel()
        pool.terminate()        # their results would be dropped anyway
        raise
    finally:
        pool.shutdown()
        bar.close()
        if sink is not None and sink.records:
            sink.sync()
    order = {s: i for i, s in enumerate(seeds)}
    return sorted(done, key=lambda r: order.get(r.seed, -1))


class ResumeMismatch(ConfigError):
    """Recorded episodes came from another policy or configuration than the run about to
    continue (or reuse) them."""


# What makes two runs' episodes the same experiment; a summary's header records them all.
RUN_KEYS = ("task", "policy", *SAMPLING_FIELDS, "max_steps", "realtime_config")


def add_max_steps_argument(ap: argparse.ArgumentParser) -> None:
    """`--max-steps`: the episode cap of every episode tool (`--horizon`, its former name, is
    still read; the chunk length is the policy's horizon)."""
    ap.add_argument("--max-steps", type=int, default=None,
                    help="end an episode after this many control steps (default: the task's)")
    ap.add_argument("--horizon", dest="max_steps", type=int, help=argparse.SUPPRESS)


def check_same_run(path: Path, prev: dict, header: dict) -> None:
    """Raise ResumeMismatch when the summary `prev` (read from `path`) was recorded with
    another policy fingerprint or configuration (RUN_KEYS, the first seed) than `header`.
    A value an older summary did not record (missing or null) is not compared; an older
    summary's `horizon` is its max_steps (the episode cap's former name)."""
    if "max_steps" not in prev and "horizon" in prev:
        prev = {**prev, "max_steps": prev["horizon"]}
    old, new = prev.get("policy_fingerprint"), header.get("policy_fingerprint")
    if old and new and old != new:
        raise ResumeMismatch(
            f"{path} holds episodes of policy {prev.get('policy')!r} with fingerprint "
            f"{old[:12]}..., the policy now served has {new[:12]}... (other weights, "
            f"knowledge base or normalisers): resume against the bundle that made them, or "
            f"write to another --out")
    diffs = [f"{k} {prev[k]!r} -> {header.get(k)!r}" for k in RUN_KEYS
             if prev.get(k) is not None and prev.get(k) != header.get(k)]
    first_old = (prev.get("seeds") or [None])[0]
    first_new = (header.get("seeds") or [None])[0]
    if first_old is not None and first_old != first_new:
        diffs.append(f"first seed {first_old} -> {first_new}")
    if diffs:
        raise ResumeMismatch(f"{path} holds episodes of another configuration ("
                             f"{'; '.join(diffs)}): rerun with the recorded settings, or write "
                             f"to another --out")


class ResultExists(ConfigError):
    """A run would replace a complete result without --overwrite."""


def refuse_complete(out: Path) -> None:
    """ResultExists when `out` holds a complete result (a run about to replace it has neither
    --overwrite nor --resume)."""
    try:
        prev = json.loads(out.read_text())
    except (OSError, json.JSONDecodeError):
        return
    if isinstance(prev, dict) and prev.get("complete"):
        raise ResultExists(
            f"{out} holds a complete result ({prev.get('episodes')} episodes of "
            f"{prev.get('policy')!r}, success {prev.get('successes')}/{prev.get('episodes')}): "
            f"--overwrite replaces it, --resume continues it (more --episodes of the same "
            f"configuration), --out writes elsewhere")


def begin_run(out: Path, header: dict, resume: bool, overwrite: bool = True) -> None:
    """Before a run's episodes: refuse to resume episodes that another policy or
    configuration produced (`check_same_run`); without `overwrite` or `resume`, refuse to
    replace a complete result (ResultExists); then write out's summary at once, so that even
    a killed run's episodes say which policy made them."""
    jsonl = records_path(out)
    if not resume and not overwrite:
        refuse_complete(out)
    if resume and out.exists():
        try:
            prev = json.loads(out.read_text())
        except (OSError, json.JSONDecodeError):
            prev = {}
        check_same_run(out, prev, header)
    records = read_records(jsonl) if resume else []
    write_json_atomic(out, {**header, "complete": False, **summarize(records)})


def run_summary(header: dict, records: list[EpisodeRecord], n_seeds: int,
                interrupted: bool = False) -> dict:
    """A run's summary: `header`, whether every seed finished without error, the statistics."""
    complete = (not interrupted and len(records) == n_seeds
                and all(r.error is None for r in records))
    return {**header, "complete": complete, **summarize(records)}
