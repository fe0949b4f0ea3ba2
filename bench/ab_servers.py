"""Two versions of the server, side by side in one run: a server from each source tree (e.g. a
`git worktree` of the last commit and the working tree), both up at once, one request at a
time to each in turn over HTTP and gRPC (bench.serving's one-at-a-time loop), so that the
VM's drift hits both alike.

    git worktree add /tmp/base HEAD
    python -m bench.ab_servers --tree /tmp/base --tree . [--requests 300] \
        [--env-a K=V ...] [--env-b K=V ...] [--out bench/results/ab_servers.json]

Per transport and tree: the p50 of the client's wall time, of the server's `timing_ms.total`
and of its compute (retrieve + denoise), and of wall minus compute (what the server adds
around its computation); B - A for each. The bundle's default request on a knowledge-base
window, batching off, 1 intra-op thread. With one tree twice (A/A) the differences show the
noise of the comparison (here ~0.01-0.07 ms).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bench.common import machine, write_json
from bench.serving import Process, default_request, one_at_a_time
from ragdp.errors import cli


def _env(pairs: list[str]) -> dict[str, str]:
    out = {}
    for p in pairs:
        k, sep, v = p.partition("=")
        if not sep:
            raise SystemExit(f"--env-a/--env-b take KEY=VALUE, got {p!r}")
        out[k] = v
    return out


@cli("python -m bench.ab_servers")
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.ab_servers", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tree", action="append", type=Path, required=True,
                    help="a source tree to run `python -m service` from (twice: A, then B)")
    ap.add_argument("--bundle", default="models/square_ph")
    ap.add_argument("--requests", type=int, default=300)
    ap.add_argument("--env-a", nargs="*", default=[], help="KEY=VALUE for server A")
    ap.add_argument("--env-b", nargs="*", default=[], help="KEY=VALUE for server B")
    ap.add_argument("--out", type=Path, default=Path("bench/results/ab_servers.json"))
    args = ap.parse_args(argv)
    if len(args.tree) != 2:
        raise SystemExit("give --tree twice: A (the baseline), then B")
    _, served, _, body, msg = default_request(args.bundle)
    bundle = str(Path(args.bundle).resolve())
    procs: list[Process] = []
    try:
        for tree, extra in zip(args.tree, (_env(args.env_a), _env(args.env_b))):
            procs.append(Process(["service", "--bundle", bundle], {
                "RAGDP_MAX_WAIT_MS": "0", "RAGDP_TORCH_THREADS": "1", **extra},
                tree=tree.resolve()))
        one = one_at_a_time({name: (p.url, f"127.0.0.1:{p.grpc}")
                             for name, p in zip("ab", procs)}, body, msg, args.requests,
                            servers=("a", "b"), warmup=40)
    finally:
        for p in procs:
            p.close()
    result: dict = {"machine": machine(), "bundle": args.bundle, "policy": served,
                    "trees": [str(t) for t in args.tree], "env": [args.env_a, args.env_b],
                    "requests": args.requests}
    for tr in ("http", "grpc"):
        out = {}
        for name, key in (("wall", tr), ("total", f"{tr}_total"), ("compute", f"{tr}_compute"),
                          ("around_compute", f"{tr}_around")):
            a, b = one["a"][key]["p50_ms"], one["b"][key]["p50_ms"]
            out[name] = {"a_ms": a, "b_ms": b, "b_minus_a_ms": b - a}
            print(f"{tr:4s} {name:15s} A {a:7.3f}  B {b:7.3f}  B-A {b - a:+.3f} ms")
        result[tr] = out
    write_json(args.out, result)


if __name__ == "__main__":
    sys.exit(main())
