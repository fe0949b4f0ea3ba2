"""Exact against approximate knowledge-base search as the knowledge base grows: what a query
costs at batch 1 and 16, and the approximate index's recall@1 (the share of queries that
retrieve the exact nearest entry), for the index `ragdp.kb.store.auto_index` picks.

    python -m bench.kb_index [--bundle models/square_ph] [--copies 7] [--queries 2000] \
        [--out bench/results/kb_index.json]

The knowledge base is the bundle's own keys followed by `--copies - 1` jittered copies of them
(N(0, 0.05) in the embedding's z-units: new demonstrations of the same task), the queries are
its keys with N(0, 0.1) noise (robots near, not on, a demonstration). One FAISS thread, as the
server runs it.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import faiss
import numpy as np

from bench.common import machine, write_json
from ragdp.errors import cli
from ragdp.kb.store import APPROX_MIN_FLOATS, KnowledgeBase, auto_index


def per_query_ms(index: faiss.Index, q: np.ndarray, batch: int, runs: int = 200) -> float:
    t = time.perf_counter()
    for i in range(runs):
        j = (i * batch) % (len(q) - batch)
        index.search(q[j:j + batch], 1)
    return (time.perf_counter() - t) / runs * 1e3


@cli("python -m bench.kb_index")
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.kb_index", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", default="models/square_ph")
    ap.add_argument("--copies", type=int, default=7)
    ap.add_argument("--queries", type=int, default=2000)
    ap.add_argument("--out", type=Path, default=Path("bench/results/kb_index.json"))
    args = ap.parse_args(argv)
    faiss.omp_set_num_threads(1)
    kb = KnowledgeBase.load(Path(args.bundle) / "kb")
    rng = np.random.default_rng(0)
    keys = np.concatenate([kb.keys] + [
        kb.keys + rng.normal(0, 0.05, kb.keys.shape).astype(np.float32)
        for _ in range(args.copies - 1)])
    d = keys.shape[1]
    q = (kb.keys[rng.choice(len(kb), args.queries)]
         + rng.normal(0, 0.1, (args.queries, d))).astype(np.float32)
    rows = []
    sizes = sorted({len(kb), *(int(f * len(keys)) for f in (0.25, 0.5, 0.75, 1.0)),
                    APPROX_MIN_FLOATS // d + 1})
    for n in sizes:
        if n > len(keys):
            continue
        flat = faiss.IndexFlatL2(d)
        flat.add(keys[:n])
        _, truth = flat.search(q, 1)
        row = {"entries": n, "key_floats": n * d, "flat_b1_ms": per_query_ms(flat, q, 1),
               "flat_b16_ms": per_query_ms(flat, q, 16)}
        factory, params = auto_index(n, d)
        if factory == "Flat":                  # what auto_index would pick were it past the size
            factory, params = auto_index(max(n, APPROX_MIN_FLOATS // d + 1), d)
            row["auto"] = "Flat"
        else:
            row["auto"] = f"{factory} {params}"
        t = time.perf_counter()
        approx = faiss.index_factory(d, factory)
        approx.train(keys[:n])
        approx.add(keys[:n])
        row["approx_build_s"] = time.perf_counter() - t
        for nprobe in (8, 16, 32):
            faiss.ParameterSpace().set_index_parameters(approx, f"nprobe={nprobe}")
            _, found = approx.search(q, 1)
            row[f"{factory} nprobe={nprobe}"] = {
                "recall_at_1": float((found[:, 0] == truth[:, 0]).mean()),
                "b1_ms": per_query_ms(approx, q, 1), "b16_ms": per_query_ms(approx, q, 16)}
        rows.append(row)
        best = row[f"{factory} {params or 'nprobe=16'}"]
        print(f"{n:7d} entries: flat {row['flat_b1_ms']:.3f} / {row['flat_b16_ms']:.2f} ms "
              f"(b1 / b16); {factory} {params}: recall@1 {best['recall_at_1']:.4f}, "
              f"{best['b1_ms']:.3f} / {best['b16_ms']:.2f} ms, built in "
              f"{row['approx_build_s']:.1f} s; auto: {row['auto']}", flush=True)
    write_json(args.out, {"machine": machine(), "bundle": args.bundle, "key_dim": d,
                          "approx_min_floats": APPROX_MIN_FLOATS, "queries": args.queries,
                          "rows": rows})


if __name__ == "__main__":
    main()
