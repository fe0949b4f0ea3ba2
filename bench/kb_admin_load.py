"""A large knowledge-base add while robots are served (issue 26's probe, reproducible): per
source tree, a server on a copy of the bundle with 8 closed-loop /act clients, three runs of
`--seconds` each: without an add, with one admin add of `--demos` x `--steps` synthetic
demonstrations posted `--add-at` s in (a ~32 MB body at the defaults), and after it (the grown
knowledge base).

    git archive HEAD~1 | (mkdir -p /tmp/before && tar -x -C /tmp/before)
    python -m bench.kb_admin_load --tree before=/tmp/before --tree after=. \
        [--demos 60 --steps 2000] [--clients 8] [--seconds 20] \
        [--out bench/results/kb_admin_load.json]

Reported per run: the clients' answers, p50 / p99 / max latency and req/s; for the run with the
add, the answers in the 5 s after the add was posted, the add's status and duration, the
server's RSS (before, most during); the knowledge base's entries and index after. The demos are
random walks inside the bundle's normaliser ranges (valid, finite, new names), the request the
bundle's default on a knowledge-base window, the clients in one client process.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import shutil
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import httpx
import numpy as np

from bench.common import machine, write_json
from bench.serving import Process, default_request
from ragdp.bundle import read_manifest
from ragdp.errors import cli
from ragdp.kb.store import KnowledgeBase
from ragdp.normalize import Normalizer

ADMIN = "bench-admin-key"


def demos_body(bundle: str, n: int, steps: int, seed: int = 0) -> bytes:
    """`n` demonstrations of `steps` steps: smooth random walks in the normalised range."""
    m = read_manifest(bundle)
    kb = KnowledgeBase.load(Path(bundle) / "kb")
    act = Normalizer.from_dict(m.normalizers["action"])
    rng = np.random.default_rng(seed)
    keys, dims = list(m.observation.keys), m.observation.dims
    offsets = np.cumsum([0] + [dims[k] for k in keys])

    def walk(width: int) -> np.ndarray:
        x = np.cumsum(rng.normal(0, 0.02, (steps, width)), axis=0)
        return np.clip(x + rng.uniform(-0.5, 0.5, width), -1, 1).astype(np.float32)

    demos = []
    for i in range(n):
        obs = np.asarray(kb.embed.unnormalize(walk(kb.embed.dim)), np.float64).round(4)
        actions = np.asarray(act.unnormalize(walk(m.action_dim)), np.float64).round(4)
        demos.append({"name": f"bench-{seed}-{i}", "observation": {
            k: obs[:, offsets[j]:offsets[j + 1]].tolist() for j, k in enumerate(keys)},
            "actions": actions.tolist()})
    return json.dumps({"demonstrations": demos, "source": "bench.kb_admin_load"}).encode()


def _clients(url: str, body: bytes, clients: int, seconds: float, start: float) -> list:
    """Closed-loop clients (threads, one keep-alive connection each): [(end, ms, status)]."""
    out: list = []
    time.sleep(max(0.0, start - time.perf_counter()))
    stop = time.perf_counter() + seconds

    def worker() -> None:
        with httpx.Client(base_url=url, timeout=60) as cl:
            while time.perf_counter() < stop:
                t = time.perf_counter()
                try:
                    status = cl.post("/act", content=body,
                                     headers={"content-type": "application/json"}).status_code
                except httpx.HTTPError:
                    status = 0
                out.append((time.perf_counter(), (time.perf_counter() - t) * 1e3, status))

    threads = [threading.Thread(target=worker) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


def run(proc: Process, body: bytes, clients: int, seconds: float,
        add: bytes | None = None, add_at: float = 3.0) -> dict:
    ctx = multiprocessing.get_context("spawn")
    start = time.perf_counter() + 4.0
    added: dict = {}
    rss = [proc.rss_mib()]

    def post() -> None:
        time.sleep(max(0.0, start + add_at - time.perf_counter()))
        added["posted"] = time.perf_counter()
        r = httpx.post(f"{proc.url}/v1/admin/knowledge-base", content=add, timeout=900,
                       headers={"x-admin-key": ADMIN, "content-type": "application/json"})
        added.update(status=r.status_code, seconds=time.perf_counter() - added["posted"],
                     answer=r.json())

    def sample() -> None:
        while time.perf_counter() < start + seconds + 1 or (add and "status" not in added):
            rss.append(proc.rss_mib())
            time.sleep(0.25)

    side = [threading.Thread(target=sample)] + ([threading.Thread(target=post)] if add else [])
    for t in side:
        t.start()
    with ProcessPoolExecutor(1, mp_context=ctx) as pool:
        rows = pool.submit(_clients, proc.url, body, clients, seconds, start).result()
    for t in side:
        t.join()
    lat = np.array([ms for _, ms, s in rows if s == 200])
    out = {"answers": len(lat), "errors": sum(s != 200 for *_, s in rows),
           "req_s": len(lat) / seconds, "p50_ms": float(np.percentile(lat, 50)),
           "p99_ms": float(np.percentile(lat, 99)), "max_ms": float(lat.max()),
           "rss_mib": {"before": rss[0], "max": max(rss), "of": proc.memory()["rss_of"]}}
    if add:
        t0 = added["posted"]
        window = [ms for end, ms, s in rows if s == 200 and t0 <= end <= t0 + 5]
        out["add"] = {"status": added["status"], "seconds": added["seconds"],
                      "answer": added["answer"], "answers_in_5s_after": len(window),
                      "max_ms_in_5s_after": max(window) if window else None,
                      "body_mb": len(add) / 1e6}
    return out


@cli("python -m bench.kb_admin_load")
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.kb_admin_load", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tree", action="append", required=True, metavar="LABEL=DIR")
    ap.add_argument("--bundle", default="models/square_ph")
    ap.add_argument("--demos", type=int, default=60)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--add-at", type=float, default=3.0)
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--out", type=Path, default=Path("bench/results/kb_admin_load.json"))
    args = ap.parse_args(argv)
    _, served, _, body, _ = default_request(args.bundle)
    add = demos_body(args.bundle, args.demos, args.steps)
    print(f"add body: {len(add) / 1e6:.1f} MB", flush=True)
    result: dict = {"machine": machine(), "bundle": args.bundle, "policy": served,
                    "demos": args.demos, "steps": args.steps, "clients": args.clients,
                    "seconds": args.seconds, "body_mb": len(add) / 1e6, "trees": {}}
    for spec in args.tree:
        label, _, tree = spec.partition("=")
        work = Path(tempfile.mkdtemp(prefix="ragdp-kbload-"))
        bundle = work / "bundle"
        shutil.copytree(args.bundle, bundle)
        proc = Process(["service", "--bundle", str(bundle)], {
            "RAGDP_BACKEND": args.backend, "RAGDP_TORCH_THREADS": "1", "RAGDP_ADMIN_KEY": ADMIN,
            "RAGDP_MAX_ADMIN_BODY_BYTES": str(256 << 20), "RAGDP_MAX_WAIT_MS": "2"},
            tree=Path(tree).resolve())
        try:
            runs = {"without_add": run(proc, body, args.clients, args.seconds)}
            runs["with_add"] = run(proc, body, args.clients, args.seconds, add, args.add_at)
            runs["after_add"] = run(proc, body, args.clients, args.seconds)
        finally:
            proc.close()
        kb = json.loads((bundle / "kb" / "kb.json").read_text())
        runs["kb_after"] = {"entries": kb["entries"], "index": kb["index_factory"],
                            "search_params": kb["search_params"]}
        runs["p99_with_over_without"] = runs["with_add"]["p99_ms"] / runs["without_add"]["p99_ms"]
        shutil.rmtree(work, ignore_errors=True)
        result["trees"][label] = runs
        for name in ("without_add", "with_add", "after_add"):
            r = runs[name]
            extra = ""
            if "add" in r:
                a = r["add"]
                extra = (f" | add {a['status']} in {a['seconds']:.1f} s, {a['answers_in_5s_after']}"
                         f" answers in the 5 s after (max {a['max_ms_in_5s_after'] or 0:.0f} ms)")
            print(f"{label:8s} {name:12s} {r['req_s']:6.1f} req/s p50 {r['p50_ms']:6.1f} p99 "
                  f"{r['p99_ms']:7.1f} max {r['max_ms']:7.1f} ms rss {r['rss_mib']['before']:.0f}"
                  f"->{r['rss_mib']['max']:.0f} MiB{extra}", flush=True)
        print(f"{label:8s} kb after: {runs['kb_after']}; p99 with/without add "
              f"{runs['p99_with_over_without']:.2f}", flush=True)
    write_json(args.out, result)


if __name__ == "__main__":
    main()
