"""Many robots on one server: a load generator that plays R robots at their control rate, each
asking for its next chunk as the real-time client does, and what they get.

    python -m bench.robots [--bundle models/square_ph] [--policy edm] [--hz 20]
        [--robots 1 4 16 32 64 128 256] [--seconds 20] [--mode prefix|async]
        [--server URL] [--out bench/results/robots-square_ph.json]

Each robot replays a recorded episode: the windows of one demonstration of the bundle's
knowledge base, in order (so no simulator competes for the CPU), one step per 1/hz s. It keeps
ragdp_client.realtime's action queue: when the queue holds at most d + max(d, 1) actions (d its
delay estimate in steps, DelayEstimate.threshold) it sends the next request (the bundle's
default request, ragdp-warm in a session of its own, with the committed prefix in `prefix`
mode) on its own kept-alive HTTP connection, and merges the answer when it comes. Robots
start at phases spread over one control period.

Reported per R, after a 3 s ramp, over `--seconds`: answers/s, call latency p50 / p99 of
the answered calls, **deadline misses** (answers that came after the robot's queue ran out:
the robot stalled waiting for them; and calls refused at the server's capacity or cut, which
count as missed and are asked again at the robot's next step) as a share of the calls,
stalled steps per robot-second, the mean batch the server reported, and the serving
process's CPU (cores busy). The capacity model of
docs/scaling.md is checked against it: from the per-request CPU the server spends at the
smallest R, the largest R one core could take (1000 ms / CPU ms per request x T_a / hz),
beside the largest R measured with under 1 % misses, per core the server used.

The client is one asyncio process with a minimal HTTP/1.1 client over pre-encoded bodies
(~0.1 ms a request), so that the robots' side costs little of the 2 cores the server shares.
Without `--server` the bench starts `python -m service --bundle BUNDLE` itself.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import time
from collections import Counter
from pathlib import Path

import numpy as np
import orjson

from bench.clients import Connection
from bench.common import machine, write_json
from bench.serving import Process
from ragdp.bundle import load_bundle
from ragdp.errors import cli
from ragdp_client.realtime import ActionQueue, DelayEstimate

RAMP_S = 3.0


def episodes(bundle: str, policy: str) -> tuple[list[np.ndarray], dict]:
    """The knowledge base's demonstrations as observation-window sequences (n, T_o, obs_dim),
    in step order, and the policy's layout."""
    b = load_bundle(bundle)
    p = b.policies[policy]
    kb, T = p.kb, p.horizons.n_obs_steps
    keys = np.asarray(kb.embed.unnormalize(kb.keys.reshape(len(kb), T, -1)), np.float32)
    out = []
    for d in np.unique(kb.origins[:, 0]):
        idx = np.flatnonzero(kb.origins[:, 0] == d)
        idx = idx[np.argsort(kb.origins[idx, 1])]
        out.append(keys[idx])
    info = {"policy": f"{b.manifest.task}-{policy}", "n_obs_steps": T,
            "n_action_steps": p.horizons.n_action_steps, "max_committed": p.max_committed,
            "task": b.manifest.task}
    return out, info


class Robot:
    def __init__(self, i: int, windows: np.ndarray, info: dict, hz: float, mode: str,
                 conn: Connection, t0: float):
        self.i, self.windows, self.info, self.hz, self.mode = i, windows, info, hz, mode
        self.conn, self.t0 = conn, t0 + (i % 97) / 97 / hz        # phases over a period
        self.queue, self.delay = ActionQueue("latest"), DelayEstimate()
        self.step, self.chunks, self.calls = 0, 0, 0
        self.in_flight = False
        self.last_sent: int | None = None
        self.session = f"robot-{i}-{os.getpid()}"
        self.stalls = 0
        self.refused: Counter = Counter()    # calls that got no chunk, by why
        self.log: list[tuple[float, float, bool, int]] = []   # (sent, latency s, missed, batch)

    async def run(self, until: float) -> None:
        period = 1.0 / self.hz
        while True:
            t = self.t0 + self.step * period
            now = time.monotonic()
            if t > until:
                return
            if t > now:
                await asyncio.sleep(t - now)
            if not self.in_flight and self.queue.ahead(self.step) <= self.delay.threshold():
                k = min(self.delay.steps, self.info["max_committed"]) \
                    if self.mode == "prefix" else 0
                committed = self.queue.peek(self.step, k)
                self.in_flight = True
                asyncio.ensure_future(self._ask(self.step, committed, self.queue.ahead(
                    self.step)))
            item = self.queue.pop(self.step)
            if item is None and self.chunks:
                self.stalls += 1
            self.step += 1

    async def _ask(self, sent: int, committed, queued: int) -> None:
        w = self.windows[sent % len(self.windows)]
        req = {"observation": w, "policy": self.info["policy"], "session": self.session,
               "reset": self.calls == 0, "seed": self.i * 100_000 + self.calls,
               "return_chunk": True, "sampler": "ragdp-warm"}
        if committed is not None:
            req["committed"] = committed
        if self.last_sent is not None:
            req["executed_steps"] = sent - self.last_sent
        body = orjson.dumps(req, option=orjson.OPT_SERIALIZE_NUMPY)
        start = time.monotonic()
        deadline = self.t0 + (sent + queued) / self.hz      # when the queue runs out
        try:
            r = await self.conn.act(body)
        except (OSError, RuntimeError, asyncio.IncompleteReadError, ValueError) as e:
            # refused (503 at capacity) or cut: a call that brought nothing, as late as can
            # be; the robot asks again at its next step, on a fresh connection if this one broke
            self.refused[type(e).__name__ if not isinstance(e, RuntimeError) else
                         str(e).split(":", 1)[0]] += 1
            if not isinstance(e, RuntimeError):
                self.conn.close()
            self.log.append((start, time.monotonic() - start, True, 0))
            return
        finally:
            self.in_flight = False
        end = time.monotonic()
        self.calls += 1
        self.last_sent = sent
        now_step = self.step                  # the next step to execute
        self.delay.add(now_step - sent)
        ahead = np.asarray(r["chunk"], np.float32)[self.info["n_obs_steps"] - 1:]
        self.queue.merge(ahead, sent, self.chunks, now_step, self.info["n_action_steps"])
        self.chunks += 1
        missed = self.chunks > 1 and end > deadline
        self.log.append((start, end - start, missed, int(r["batch_size"])))


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def fleet(url: str, n: int, eps: list[np.ndarray], info: dict, hz: float, mode: str,
                seconds: float) -> dict:
    host, port = url.split("://")[1].rsplit(":", 1)
    conns = [Connection(host, int(port)) for _ in range(n)]
    t0 = time.monotonic() + 0.2
    robots = [Robot(i, eps[i % len(eps)], info, hz, mode, conns[i], t0) for i in range(n)]
    until = t0 + RAMP_S + seconds
    await asyncio.gather(*(r.run(until) for r in robots))
    await asyncio.sleep(0.5)
    for c in conns:
        c.close()
    lo, hi = t0 + RAMP_S, until
    calls = [x for r in robots for x in r.log if lo <= x[0] <= hi]
    answered = [c for c in calls if c[3]]
    lat = np.array([c[1] for c in answered]) * 1e3
    stalls = sum(r.stalls for r in robots)
    return {"robots": n, "requests": len(calls), "rps": len(answered) / seconds,
            "p50_ms": float(np.percentile(lat, 50)) if len(lat) else None,
            "p99_ms": float(np.percentile(lat, 99)) if len(lat) else None,
            "deadline_misses": sum(c[2] for c in calls) / max(1, len(calls)),
            "stalled_steps_per_robot_s": stalls / n / (RAMP_S + seconds),
            "mean_batch": float(np.mean([c[3] for c in answered])) if answered else None,
            "answered": len(answered),
            "refused": dict(sum((r.refused for r in robots), Counter()))}


@cli("python -m bench.robots", needs=("serve",))
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.robots", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", default="models/square_ph")
    ap.add_argument("--policy", default="edm")
    ap.add_argument("--hz", type=float, default=None, help="default: the task's control rate")
    ap.add_argument("--robots", type=int, nargs="+", default=[1, 4, 16, 32, 64, 128, 256])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--mode", choices=("prefix", "async"), default="prefix")
    ap.add_argument("--server", default=None, help="a running server (default: start one)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    eps, info = episodes(args.bundle, args.policy)
    hz = args.hz or {"pusht": 10.0}.get(info["task"], 20.0)
    proc = None
    if args.server is None:
        proc = Process(["service", "--bundle", str(Path(args.bundle).resolve())],
                       {"RAGDP_TORCH_THREADS": "1"})
    url = args.server or proc.url
    result: dict = {"machine": machine(), "bundle": args.bundle, "policy": info["policy"],
                    "hz": hz, "mode": args.mode, "seconds": args.seconds, "ramp_s": RAMP_S,
                    "n_action_steps": info["n_action_steps"], "runs": []}
    try:
        for n in args.robots:
            pid = proc.serving_pid() if proc else None
            c0, w0 = (cpu_seconds(pid) if pid else None), time.monotonic()
            r = asyncio.run(fleet(url, n, eps, info, hz, args.mode, args.seconds))
            if pid:
                r["server_cores"] = (cpu_seconds(pid) - c0) / (time.monotonic() - w0)
                r["server_cpu_ms_per_request"] = 1e3 * (cpu_seconds(pid) - c0) / max(
                    1, r["answered"] * (time.monotonic() - w0) / args.seconds)
            result["runs"].append(r)
            print(f"R={n:4d}  {r['rps']:7.1f} req/s  p50 {r['p50_ms'] or 0:7.1f}  p99 "
                  f"{r['p99_ms'] or 0:7.1f} ms  misses {100 * r['deadline_misses']:5.1f} %  "
                  f"stalls/robot-s {r['stalled_steps_per_robot_s']:.2f}  batch "
                  f"{r['mean_batch'] or 0:4.1f}  server cores {r.get('server_cores', 0):.2f}",
                  flush=True)
    finally:
        if proc:
            proc.close()
    runs = result["runs"]
    ok = [r["robots"] for r in runs if r["deadline_misses"] < 0.01]
    result["largest_r_under_1pct_misses"] = max(ok, default=0)
    best = next((r for r in runs if r["robots"] == result["largest_r_under_1pct_misses"]), None)
    if best and best.get("server_cores"):
        result["largest_r_per_core"] = best["robots"] / max(best["server_cores"], 1e-9)
    first = next((r for r in runs if r.get("server_cpu_ms_per_request")), None)
    if first:
        ms = first["server_cpu_ms_per_request"]
        result["model"] = {"cpu_ms_per_request": ms,
                           "robots_per_core": 1000 / ms * info["n_action_steps"] / hz}
    write_json(args.out or Path(f"bench/results/robots-{info['task']}.json"), result)


if __name__ == "__main__":
    main()
