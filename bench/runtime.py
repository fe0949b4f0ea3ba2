"""One network forward on each denoiser backend, against this machine's compute floor.

    python -m bench.runtime [--bundle models/square_ph] [--policy edm] [--batches 1 4 16] \
        [--backends eager torch compile onnxruntime openvino openvino-bf16 auto] \
        [--ablations] [--rounds 15] [--out bench/results/runtime.json]

Measured in one process, one torch thread (and one ORT / OpenVINO thread):

- the floor: a 512 x 512 single-thread SGEMM (torch.mm), in GFLOP/s;
- the FLOPs of one forward at each batch size (torch.utils.flop_counter.FlopCounterMode), so
  the floor time of a forward is flops / SGEMM rate;
- each backend's forward (prepare once, then forward per evaluation, as a sampler calls it)
  at each batch size: the median over interleaved rounds (every round times a few consecutive
  calls of every backend at every batch size and the SGEMM, so a slow spell of a shared machine
  falls on all of them alike), its ratio to the floor and its rows/s;
- with --ablations: the same engines on the whole network exported without the FiLM split
  (`*-nosplit`), and what the noise model's denoiser wrapper adds per evaluation.

The targets (issue 17): batch-1 forward <= 4x the floor; batch-16 rows/s >= 6x batch-1 rows/s,
both for the best backend at that batch size. Absolute times drift 2x on a shared VM: compare
the ratios, which come from the same run.

Extend it by adding a section: a function (Bench) -> dict, listed in SECTIONS.
"""

from __future__ import annotations

import argparse
import io
import json
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from contextlib import redirect_stdout
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from bench.common import machine, write_json
from ragdp.bundle import load_bundle
from ragdp.policy import Policy
from ragdp.runtime import make_backend
from ragdp.threads import set_threads

DEFAULT_BACKENDS = ("eager", "torch", "compile", "onnxruntime", "openvino", "openvino_matmul",
                    "openvino-bf16", "auto")
TARGET_FLOOR_RATIO = 4.0
TARGET_BATCH_GAIN = 6.0


@dataclass
class Bench:
    """What every section gets: the policy, its inputs per batch size, the built backends."""

    args: argparse.Namespace
    policy: Policy
    batches: list[int]
    inputs: dict[int, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]
    cache_dir: Path
    backends: dict[str, object] = field(default_factory=dict)
    results: dict = field(default_factory=dict)


def sgemm_ms(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor) -> float:
    t = time.perf_counter()
    torch.mm(a, b, out=out)
    return (time.perf_counter() - t) * 1e3


def forward_flops(policy: Policy, batch: int) -> int:
    sample, step, cond = _inputs(policy, batch)
    with FlopCounterMode(display=False) as counter, torch.inference_mode():
        policy.net(sample, step, cond)
    return int(counter.get_total_flops())


def _inputs(policy: Policy, batch: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    sample = torch.randn(batch, policy.horizons.horizon, policy.action_dim, generator=g)
    cond = torch.rand(batch, policy.net.cfg.cond_dim, generator=g) * 2 - 1
    step = torch.tensor(50.0 if policy.noise_model.kind == "vp" else 0.25).expand(batch)
    return sample, step, cond


def build_backends(bench: Bench, names: list[str]) -> dict:
    p = bench.policy
    built = {}
    for name in names:
        kind, _, precision = name.partition("-")
        t = time.perf_counter()
        backend = make_backend(p.net, kind, horizon=p.horizons.horizon, cache_dir=bench.cache_dir,
                               fingerprint=p.fingerprint, precision=precision or "f32",
                               buckets=tuple(bench.batches))
        info = backend.describe()
        if backend.kind != kind:
            print(f"{name}: not available ({info.get('fallback_reason')}); skipped",
                  file=sys.stderr)
            continue
        built[name] = backend
        print(f"{name}: built in {time.perf_counter() - t:.1f} s", file=sys.stderr)
    return built


class _WholeNetwork:
    """The network exported without the FiLM split, on ONNX Runtime or OpenVINO (static
    batch shapes, as the OpenVINO backend): what the split saves."""

    def __init__(self, policy: Policy, engine: str, batches: list[int], folder: Path):
        net, h = policy.net, policy.horizons.horizon
        path = folder / "whole.onnx"
        if not path.exists():
            ex = (torch.zeros(2, h, policy.action_dim), torch.zeros(2),
                  torch.zeros(2, net.cfg.cond_dim))
            with warnings.catch_warnings(), redirect_stdout(io.StringIO()), torch.no_grad():
                warnings.simplefilter("ignore")
                torch.onnx.export(net, ex, str(path), input_names=["sample", "step", "cond"],
                                  output_names=["out"], opset_version=18, dynamo=False,
                                  dynamic_axes={n: {0: "b"}
                                                for n in ("sample", "step", "cond", "out")})
        self.engine = engine
        if engine == "onnxruntime":
            import onnxruntime as ort
            opts = ort.SessionOptions()
            opts.intra_op_num_threads, opts.inter_op_num_threads = 1, 1
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        else:
            import openvino as ov
            core, self.compiled = ov.Core(), {}
            for b in batches:
                m = core.read_model(str(path))
                m.reshape({"sample": [b, h, policy.action_dim], "step": [b],
                           "cond": [b, net.cfg.cond_dim]})
                cfg = {"INFERENCE_NUM_THREADS": 1, "INFERENCE_PRECISION_HINT": "f32"}
                try:
                    cm = core.compile_model(m, "CPU", cfg)
                except RuntimeError:
                    cm = core.compile_model(m, "CPU", {**cfg, "SNIPPETS_MODE": "DISABLE"})
                self.compiled[b] = cm.create_infer_request()

    def prepare(self, cond):
        return cond.numpy()

    def forward(self, sample, step, cond):
        feeds = [sample.numpy(), np.ascontiguousarray(step.numpy()), cond]
        if self.engine == "onnxruntime":
            return self.session.run(None, dict(zip(("sample", "step", "cond"), feeds)))[0]
        req = self.compiled[len(sample)]
        req.infer(feeds)
        return req.get_output_tensor(0).data.copy()


def measure(bench: Bench, backends: dict, rounds: int, calls: int = 5) -> dict:
    """Median ms per forward of every backend at every batch size, and of the SGEMM, over
    interleaved rounds. Each round runs, per backend and batch size, one untimed call and then
    `calls` timed ones back to back, as a sampler's evaluations follow each other (at batch 1 a
    forward streams ~17 MB of weights: timed alone after other engines ran, it reads them
    from memory instead of the cache and takes up to 2x longer)."""
    a, b, out = torch.randn(512, 512), torch.randn(512, 512), torch.empty(512, 512)
    ctxs = {(n, B): be.prepare(bench.inputs[B][2]) for n, be in backends.items()
            for B in bench.batches}
    times: dict = {(n, B): [] for n in backends for B in bench.batches}
    sgemm = []
    with torch.inference_mode():
        for r in range(rounds + 1):       # round 0 warms up
            for _ in range(calls):
                s = sgemm_ms(a, b, out)
                if r:
                    sgemm.append(s)
            for B in bench.batches:
                sample, step, _ = bench.inputs[B]
                for n, be in backends.items():
                    be.forward(sample, step, ctxs[(n, B)])
                    for _ in range(calls):
                        t = time.perf_counter()
                        be.forward(sample, step, ctxs[(n, B)])
                        if r:
                            times[(n, B)].append((time.perf_counter() - t) * 1e3)
    return {"sgemm_ms": statistics.median(sgemm), "sgemm_p10_ms": _p10(sgemm),
            "forward_ms": {k: statistics.median(v) for k, v in times.items()},
            "forward_p10_ms": {k: _p10(v) for k, v in times.items()}}


def _p10(v: list[float]) -> float:
    return sorted(v)[len(v) // 10]


def section_forward(bench: Bench) -> dict:
    """Floor, FLOPs and every backend's forward at every batch size."""
    flops = {B: forward_flops(bench.policy, B) for B in bench.batches}
    backends = dict(bench.backends)
    if bench.args.ablations:
        folder = Path(tempfile.mkdtemp(prefix="ragdp-bench-"))
        for engine in ("onnxruntime", "openvino"):
            try:
                backends[f"{engine}-nosplit"] = _WholeNetwork(bench.policy, engine,
                                                              bench.batches, folder)
            except ImportError:
                pass
    m = measure(bench, backends, bench.args.rounds)
    gflops = 2 * 512**3 / m["sgemm_ms"] / 1e6
    gflops_p10 = 2 * 512**3 / m["sgemm_p10_ms"] / 1e6
    rows = []
    for n in backends:
        for B in bench.batches:
            ms, p10 = m["forward_ms"][(n, B)], m["forward_p10_ms"][(n, B)]
            floor_ms = flops[B] / gflops / 1e6
            rows.append({"backend": n, "batch": B, "median_ms": ms, "p10_ms": p10,
                         "floor_ms": floor_ms, "ratio_to_floor": ms / floor_ms,
                         "p10_ratio_to_floor": p10 / (flops[B] / gflops_p10 / 1e6),
                         "rows_per_s": B / ms * 1e3, "gflop_per_s": flops[B] / ms / 1e6})
    # the median is what a loaded machine gives; p10 (of forwards and SGEMM alike) is closer to
    # what the engine does when it has the core to itself
    summary = {"median": _targets(rows, bench.batches, "median_ms", "ratio_to_floor"),
               "p10": _targets(rows, bench.batches, "p10_ms", "p10_ratio_to_floor")}
    lo, hi = min(bench.batches), max(bench.batches)
    if hi > lo:
        need = TARGET_BATCH_GAIN / TARGET_FLOOR_RATIO * lo / hi * flops[hi] / flops[lo]
        summary["note"] = (f"both targets together need batch {hi} to run at {need:.2f}x "
                           "the SGEMM rate")
    return {"sgemm_512_gflops": gflops, "sgemm_512_gflops_p10": gflops_p10,
            "flops": {str(B): f for B, f in flops.items()}, "rows": rows, "summary": summary}


def _targets(rows: list[dict], batches: list[int], time_key: str, ratio_key: str) -> dict:
    """The fastest f32 backend per batch size and the two targets, on one statistic."""
    best = {B: min((r for r in rows if r["batch"] == B and not r["backend"].endswith("bf16")
                    and not r["backend"].endswith("nosplit")), key=lambda r: r[time_key])
            for B in batches}
    out = {"best_f32": {str(B): {"backend": r["backend"], "ms": r[time_key],
                                 "ratio_to_floor": r[ratio_key]} for B, r in best.items()}}
    lo, hi = min(batches), max(batches)
    if lo == 1:
        out["batch1_ratio_to_floor"] = best[1][ratio_key]
        out["batch1_target_met"] = best[1][ratio_key] <= TARGET_FLOOR_RATIO
    if hi > lo:
        gain = (hi / best[hi][time_key]) / (lo / best[lo][time_key])
        out[f"batch{hi}_rows_per_s_over_batch{lo}"] = gain
        out["batch_gain_target_met"] = gain >= TARGET_BATCH_GAIN
    return out


def section_wrapper(bench: Bench) -> dict:
    """What the noise model's denoiser wrapper (sigma -> step input, preconditioning) adds to
    one evaluation, on the fastest f32 backend at batch 1."""
    p, rounds = bench.policy, bench.args.rounds
    name = next(n for n in ("openvino", "onnxruntime", "torch", "eager") if n in bench.backends)
    backend = bench.backends[name]
    out = {}
    for B in (1, max(bench.batches)):
        sample, _, cond = bench.inputs[B]
        model = p.noise_model
        sigma = model.schedule(10)[3].float()
        bound = backend.bind(cond)
        den = model.denoiser(bound, cond)
        step = model.sigma_to_t(sigma).float().expand(B) if model.kind == "vp" \
            else (torch.log(sigma) / 4).expand(B)
        a, b = [], []
        with torch.inference_mode():
            for r in range(rounds * 5 + 1):
                t = time.perf_counter()
                den(sample, sigma)
                t1 = time.perf_counter()
                bound(sample, step, cond)
                t2 = time.perf_counter()
                if r:
                    a.append((t1 - t) * 1e3)
                    b.append((t2 - t1) * 1e3)
        out[str(B)] = {"backend": name, "denoiser_ms": statistics.median(a),
                       "forward_ms": statistics.median(b),
                       "wrapper_ms": statistics.median(a) - statistics.median(b)}
    return out


def _act_ms(policy: Policy, plan, obs: np.ndarray, calls: int) -> float:
    seeds = list(range(len(obs)))
    for _ in range(3):
        policy.act(obs, plan, seeds)
    ms = []
    for _ in range(calls):
        t = time.perf_counter()
        policy.act(obs, plan, seeds)
        ms.append((time.perf_counter() - t) * 1e3)
    return statistics.median(ms)


def act_requests(policy: Policy) -> list[tuple[str, dict]]:
    """The requests timed end to end: the policy's default, and each offered sampler at the
    step counts the paper grid uses."""
    kind = policy.noise_model.kind
    if kind == "vp":
        return [("ddpm-100", {"sampler": "ddpm", "num_steps": 100}),
                ("ddim-10", {"sampler": "ddim", "num_steps": 10}),
                ("dpmpp-10", {"sampler": "dpmpp", "num_steps": 10}),
                ("ragdp-vp-0.9", {"sampler": "ragdp-vp", "leap_ratio": 0.9})]
    return [("dpmpp-40", {"sampler": "dpmpp", "num_steps": 40}),
            ("dpmpp-4", {"sampler": "dpmpp", "num_steps": 4}),
            ("heun-10", {"sampler": "heun", "num_steps": 10}),
            ("ragdp-ve-0.875", {"sampler": "ragdp-ve", "leap_ratio": 0.875}),
            ("ragdp-ve-0.95", {"sampler": "ragdp-ve", "leap_ratio": 0.95})]


def _windows(policy: Policy, n: int) -> np.ndarray:
    """n raw observation windows from the knowledge base's keys (retrieval does real work)."""
    kb = policy.kb
    idx = np.linspace(0, len(kb) - 1, n).round().astype(int)
    keys = kb.keys[idx].reshape(n, policy.horizons.n_obs_steps, -1)
    return np.asarray(kb.embed.unnormalize(keys), dtype=np.float32)


def section_policy_act(bench: Bench) -> dict:
    """`Policy.act` end to end (retrieval, denoising, un-normalising) per request, at batch 1
    and 16, on eager and on the fastest backend built (auto if it was asked for)."""
    p = bench.policy
    fast = next((n for n in ("auto", "openvino", "onnxruntime", "torch") if n in bench.backends),
                None)
    engines = {"eager": make_backend(p.net, "eager")}
    if fast:
        engines[fast] = bench.backends[fast]
    calls = max(10, bench.args.rounds)
    obs = {B: _windows(p, B) for B in (1, 16)}
    rows = []
    saved = p.backend
    try:
        for name, req in act_requests(p):
            plan = p.plan(**req)
            for engine, backend in engines.items():
                p.backend = backend
                ms = {B: _act_ms(p, plan, obs[B], calls if B == 1 else max(5, calls // 3))
                      for B in (1, 16)}
                rows.append({"request": name, "backend": engine, "nfe": plan.expected_nfe,
                             "batch1_ms": ms[1], "batch16_ms": ms[16],
                             "batch16_rows_per_s_over_batch1": (16 / ms[16]) / (1 / ms[1])})
    finally:
        p.backend = saved
    default = next((r for r in rows if r["request"] == "ragdp-ve-0.875" and r["backend"] == fast),
                   None)
    out = {"rows": rows, "fastest_backend": fast}
    if default:
        out["targets"] = {
            "ragdp_ve_0.875_batch1_ms": default["batch1_ms"],
            "ragdp_ve_0.875_batch1_target_met": default["batch1_ms"] <= 10.0,
            "batch16_gain": default["batch16_rows_per_s_over_batch1"],
            "batch16_gain_target_met": default["batch16_rows_per_s_over_batch1"] >= 6.0}
    return out


def section_lerobot(bench: Bench) -> dict:
    """ms per denoising step of LeRobot's DiffusionPolicy against ragdp's Policy.act (DDIM,
    10 steps, batch 1) on the same 4.26 M-parameter network, in this run. LeRobot runs in its
    own venv (scripts/lerobot_venv.sh; it needs another torch), here as a subprocess."""
    py = bench.args.lerobot_python
    if not py.exists():
        return {"skipped": f"{py} not found: create it with bash scripts/lerobot_venv.sh"}
    steps = 10
    try:
        r = subprocess.run([str(py), str(Path(__file__).with_name("lerobot_peer.py")),
                            "--steps", str(steps), "--calls", str(max(10, bench.args.rounds)),
                            "--threads", "1"], capture_output=True, text=True, timeout=900,
                           check=True)
        peer = json.loads(r.stdout.strip().splitlines()[-1])
    except (subprocess.SubprocessError, OSError, ValueError) as e:
        return {"skipped": f"the LeRobot run failed: {type(e).__name__}: {e}"}
    ours = load_bundle(bench.args.bundle, policies=["ddpm"]).policies["ddpm"]
    out = {"lerobot": peer, "steps": steps}
    for name in ("eager", next((n for n in ("auto", "openvino") if n in bench.backends), None)):
        if name is None:
            continue
        ours.backend = make_backend(ours.net, "eager") if name == "eager" else make_backend(
            ours.net, bench.backends[name].kind if name != "auto" else "auto",
            horizon=ours.horizons.horizon, cache_dir=bench.cache_dir,
            fingerprint=ours.fingerprint, buckets=(1,))
        ms = _act_ms(ours, ours.plan(sampler="ddim", num_steps=steps), _windows(ours, 1),
                     max(10, bench.args.rounds))
        out[f"ragdp_{name}_ms_per_step"] = ms / steps
        out[f"speedup_{name}"] = peer["median_ms_per_step"] / (ms / steps)
    best = max(v for k, v in out.items() if k.startswith("speedup_"))
    out["target_3x_met"] = best >= 3.0
    return out


SECTIONS: list[tuple[str, Callable[[Bench], dict]]] = [
    ("forward", section_forward),
    ("policy_act", section_policy_act),
    ("lerobot", section_lerobot),
]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.runtime", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=Path("models/square_ph"))
    ap.add_argument("--policy", default="edm")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--backends", nargs="+", default=list(DEFAULT_BACKENDS))
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--ablations", action="store_true",
                    help="also: the engines without the FiLM split, and the wrapper overhead")
    ap.add_argument("--cache-dir", type=Path, default=None,
                    help="runtime cache (default: a temporary directory)")
    ap.add_argument("--out", type=Path, default=Path("bench/results/runtime.json"))
    ap.add_argument("--lerobot-python", type=Path,
                    default=Path(__file__).resolve().parents[1] / ".venv-lerobot/bin/python",
                    help="the LeRobot venv's Python (skipped with a reason when missing)")
    args = ap.parse_args(argv)
    set_threads(1)
    policy = load_bundle(args.bundle, policies=[args.policy]).policies[args.policy]
    batches = sorted(set(args.batches))
    cache_dir = args.cache_dir or Path(tempfile.mkdtemp(prefix="ragdp-runtime-"))
    bench = Bench(args, policy, batches, {B: _inputs(policy, B) for B in batches}, cache_dir)
    bench.backends = build_backends(bench, args.backends)
    sections = SECTIONS + ([("denoiser_wrapper", section_wrapper)] if args.ablations else [])
    results = {"bundle": str(args.bundle), "policy": args.policy, "machine": machine(),
               "backends": {n: b.describe() for n, b in bench.backends.items()}}
    for name, fn in sections:
        results[name] = bench.results[name] = fn(bench)
    _print(results)
    results["machine"]["load_avg_1m_end"] = machine()["load_avg_1m"]
    write_json(args.out, results)
    return 0


def _print(results: dict) -> None:
    f = results["forward"]
    print(f"SGEMM 512 (1 thread): {f['sgemm_512_gflops']:.1f} GFLOP/s (p10 "
          f"{f['sgemm_512_gflops_p10']:.1f}); forward "
          + ", ".join(f"batch {b}: {v / 1e6:.1f} MFLOP" for b, v in f["flops"].items()))
    for r in f["rows"]:
        print(f"{r['backend']:<20} batch {r['batch']:>3}: median {r['median_ms']:7.3f} ms "
              f"{r['ratio_to_floor']:5.1f}x floor {r['rows_per_s']:6.0f} rows/s | p10 "
              f"{r['p10_ms']:7.3f} ms {r['p10_ratio_to_floor']:5.1f}x floor")
    for stat in ("median", "p10"):
        s = f["summary"][stat]
        print(f"{stat}: " + "; ".join(f"batch {b} best {v['backend']} {v['ratio_to_floor']:.1f}x"
                                      for b, v in s["best_f32"].items())
              + "".join(f"; {k} {v:.2f}" if isinstance(v, float) else f"; {k} {v}"
                        for k, v in s.items() if k != "best_f32"))
    if "note" in f["summary"]:
        print(f["summary"]["note"])
    for r in results.get("policy_act", {}).get("rows", []):
        print(f"Policy.act {r['request']:<15} {r['backend']:<9} NFE {r['nfe']:>3}: batch 1 "
              f"{r['batch1_ms']:7.2f} ms, batch 16 {r['batch16_ms']:7.2f} ms "
              f"({r['batch16_rows_per_s_over_batch1']:.1f}x rows/s)")
    for k, v in results.get("policy_act", {}).get("targets", {}).items():
        print(f"  {k}: {v}")
    le = results.get("lerobot", {})
    if "skipped" in le:
        print(f"LeRobot comparison skipped: {le['skipped']}")
    elif le:
        print(f"LeRobot DiffusionPolicy {le['lerobot']['median_ms_per_step']:.2f} ms/step; "
              + ", ".join(f"{k} {v:.2f}" for k, v in le.items()
                          if k.startswith(("ragdp_", "speedup_"))))
    for B, w in results.get("denoiser_wrapper", {}).items():
        print(f"denoiser wrapper at batch {B} ({w['backend']}): +{w['wrapper_ms']:.3f} ms "
              f"over a {w['forward_ms']:.3f} ms forward")


if __name__ == "__main__":
    sys.exit(main())
