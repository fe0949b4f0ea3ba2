"""The fast runtime on the networks users bring: LeRobot's default-size Diffusion Policy U-Net
(down_dims 512/1024/2048) and an image policy's ResNet-18 encoder, in one run.

    python -m bench.runtime_large [--dir /tmp/img] [--rounds 5] [--batches 1 4 16] \
        [--threads 1] [--out bench/results/runtime_large.json] \
        [--lerobot-python .venv-lerobot/bin/python]

DIR holds a converted default-size LeRobot image policy (Push-T features: state 2, one 3x96x96
camera cropped to 84x84, ResNet-18 with GroupNorm, U-Net 512/1024/2048; random weights, which
timing does not depend on): DIR/ckpt is made by `scripts/lerobot_image_policy.py DIR
--checkpoint-only` in LeRobot's venv and DIR/bundle by `python -m ragdp.convert lerobot
--checkpoint DIR/ckpt --out DIR/bundle --data tests/fixtures/lerobot/pusht_v3 --task
pusht_image` (a knowledge base: its default request is ragdp-warm at 2 network evaluations);
both are made here when missing and the LeRobot venv exists, and the bundle is converted again
from DIR/ckpt when its stored default request is not the converter's current one
(ragdp.sampling.PARTIAL_DEFAULTS["vp"]), so that the request timed is today's default.

Measured in this one process on `--threads` intra-op threads (default 1, what the server runs:
service.config torch_threads; torch, OpenVINO and ONNX Runtime alike, and LeRobot's peer on the
same count), interleaved in rounds so that the load of a shared machine falls on everything
alike. Every timed call records its wall time and the process's CPU time: on a machine shared
with other busy processes the wall time includes the spells the process waits for a core, the
CPU time does not (a memory-bound read stalls on the CPU, so its CPU time still counts the
memory's time); the targets are judged on wall time, the CPU-time ratios say how much of a miss
is time-slicing:

- memory bandwidth: a streaming read (torch.sum, on the same threads) of a 1 GiB buffer, far
  larger than the last-level cache, sampled between the forwards; and a 512 x 512 SGEMM;
- each backend's U-Net forward at each batch size (the trunk after the FiLM split, as a sampler
  calls it), f32 and the opt-in bf16 / int8 forms, against its weight-streaming floor: the
  bytes of weights one forward reads in that form (ragdp.runtime.compress.weight_bytes) over
  the bandwidth measured in the same rounds;
- the compressed forms' effect on actions: max and RMS difference from the f32 actions, in the
  network's normalised units, of the default request on knowledge-base windows (demonstration
  observations; random camera frames for the image policy), here and on the shipped bundles;
- the camera encoder per engine, for 1 frame and for a call's T_o frames;
- the full default request (`Policy.act`, batch 1, a session's warm start) on the fast runtime
  (auto: U-Net and encoder), with both frames new (a robot that executes T_a >= T_o actions
  between calls) and with the older frame's features reused (a robot that calls every step),
  and on eager torch; ragdp's own DDIM-10 on eager for the same network;
- LeRobot's `select_action` at DDIM-10 on the same checkpoint (bench/lerobot_image_peer.py
  --serve in LeRobot's venv, same thread count), when the venv exists: its calls interleaved
  one by one with the f32 default request's (max(--rounds, --lerobot-calls) each).

Prints a table and writes JSON (with the CPU model, ISA and load averages).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from bench.common import machine, write_json
from ragdp.bundle import load_bundle
from ragdp.runtime import make_backend
from ragdp.runtime.auto import build_auto
from ragdp.runtime.compress import weight_bytes
from ragdp.threads import set_threads

ROOT = Path(__file__).resolve().parents[1]
F32 = ("openvino", "openvino_matmul", "onnxruntime", "torch", "eager")
COMPRESSED = ("openvino-bf16", "openvino_matmul-bf16", "openvino-int8", "onnxruntime-int8")
TARGET_FLOOR_RATIO = 1.5
TARGET_LEROBOT_SPEEDUP = 20.0


def rss_gib() -> float:
    return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**30


class Probe:
    """Bandwidth (GB/s of a streaming read of a buffer larger than the LLC) and SGEMM GFLOP/s
    samples, taken between the timed calls."""

    def __init__(self, gib: float = 1.0):
        self.buf = torch.ones(int(gib * 2**30) // 4)
        self.a, self.b, self.c = torch.randn(512, 512), torch.randn(512, 512), torch.empty(512, 512)
        self.bw: list[float] = []
        self.bw_cpu: list[float] = []     # the same reads over their CPU time
        self.gflops: list[float] = []
        self.sample()                     # first touch, not recorded
        self.bw.clear()
        self.bw_cpu.clear()
        self.gflops.clear()

    def sample(self) -> None:
        t, c = time.perf_counter(), time.process_time()
        self.buf.sum()
        nbytes = self.buf.numel() * 4
        self.bw.append(nbytes / (time.perf_counter() - t) / 1e9)
        self.bw_cpu.append(nbytes / max(time.process_time() - c, 1e-6) / 1e9)
        t = time.perf_counter()
        torch.mm(self.a, self.b, out=self.c)
        self.gflops.append(2 * 512**3 / (time.perf_counter() - t) / 1e9)

    def summary(self) -> dict:
        return {"bandwidth_gbs": statistics.median(self.bw), "bandwidth_gbs_max": max(self.bw),
                "bandwidth_gbs_cpu_time": statistics.median(self.bw_cpu),
                "bandwidth_samples": len(self.bw), "sgemm_gflops": statistics.median(self.gflops)}


def interleaved(fns: dict, rounds: int, probe: Probe, cpu: dict | None = None
                ) -> dict[str, list[float]]:
    """ms per call (wall) of every function over `rounds` rounds (after one untimed round), a
    probe sample before each function's call; the calls' CPU-time ms go to `cpu` if given."""
    times = {k: [] for k in fns}
    if cpu is not None:
        cpu.update({k: [] for k in fns})
    for r in range(rounds + 1):
        for k, fn in fns.items():
            probe.sample()
            t, c = time.perf_counter(), time.process_time()
            fn()
            if r:
                times[k].append((time.perf_counter() - t) * 1e3)
                if cpu is not None:
                    cpu[k].append((time.process_time() - c) * 1e3)
    return times


def _inputs(p, batch: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    sample = torch.randn(batch, p.horizons.horizon, p.action_dim, generator=g)
    cond = torch.rand(batch, p.net.cfg.cond_dim, generator=g) * 2 - 1
    return sample, torch.tensor(50.0).expand(batch), cond


def build(p, name: str, batches, cache: Path) -> object | None:
    kind, _, precision = name.partition("-")
    t = time.perf_counter()
    before = rss_gib()
    be = make_backend(p.net, kind, horizon=p.horizons.horizon, cache_dir=cache,
                      fingerprint=p.fingerprint, precision=precision or "f32",
                      buckets=tuple(batches))
    if be.kind != kind:
        print(f"{name}: not available ({be.describe().get('fallback_reason')})", file=sys.stderr)
        return None
    be.build_s, be.rss_gib = time.perf_counter() - t, rss_gib() - before
    print(f"{name}: built in {be.build_s:.1f} s (+{be.rss_gib:.2f} GiB)", file=sys.stderr)
    return be


def forward_rows(p, backends: dict, batches, rounds: int, probe: Probe) -> list[dict]:
    """Every backend at every batch size, interleaved; floors from this group's bandwidth."""
    first = len(probe.bw)
    fns, cpu = {}, {}
    for name, be in backends.items():
        for B in batches:
            sample, step, cond = _inputs(p, B)
            ctx = be.prepare(cond)
            fns[(name, B)] = (lambda be=be, s=sample, st=step, c=ctx: be.forward(s, st, c))
    with torch.inference_mode():
        times = interleaved(fns, rounds, probe, cpu)
    bw = statistics.median(probe.bw[first:])
    bw_cpu = statistics.median(probe.bw_cpu[first:])
    rows = []
    for (name, B), ts in times.items():
        kind, _, precision = name.partition("-")
        precision = precision or "f32"
        nbytes = weight_bytes(p.net, precision, kind)
        floor = nbytes / bw / 1e6
        ms = statistics.median(ts)
        cpu_ms, cpu_floor = statistics.median(cpu[(name, B)]), nbytes / bw_cpu / 1e6
        rows.append({"backend": name, "precision": precision, "batch": B, "median_ms": ms,
                     "min_ms": min(ts), "weight_bytes": nbytes, "bandwidth_gbs": bw,
                     "floor_ms": floor, "ratio_to_floor": ms / floor,
                     "min_ratio_to_floor": min(ts) / floor,
                     "cpu_median_ms": cpu_ms, "bandwidth_gbs_cpu_time": bw_cpu,
                     "cpu_floor_ms": cpu_floor, "cpu_ratio_to_floor": cpu_ms / cpu_floor})
    return rows


def request_errors(p, engines: dict, reference, windows: int = 16) -> dict:
    """max / RMS |actions - f32 actions| in normalised units, default request, knowledge-base
    windows (random camera frames for an image policy), seeds 0.."""
    kb = p.kb
    idx = np.linspace(0, len(kb) - 1, windows).round().astype(int)
    obs = np.asarray(kb.embed.unnormalize(kb.keys[idx].reshape(windows, p.horizons.n_obs_steps,
                                                                 -1)), np.float32)
    rng = np.random.default_rng(0)
    images = {k: rng.integers(0, 256, (windows, p.horizons.n_obs_steps, *s.shape), np.uint8)
              for k, s in p.images.items()} or None
    plan, seeds = p.plan(), list(range(windows))
    saved = p.backend

    def actions(be):
        p.backend = be
        r = p.act(obs, plan, seeds, images=images)
        return p.action_norm.normalize(r.actions)

    try:
        ref = actions(reference)
        out = {}
        for name, be in engines.items():
            d = actions(be) - ref
            out[name] = {"max_abs": float(np.abs(d).max()), "rms": float(np.sqrt((d * d).mean())),
                         "windows": windows, "request": plan.sampler, "nfe": plan.expected_nfe}
        return out
    finally:
        p.backend = saved


def shipped_errors(cache: Path) -> dict:
    """The compressed forms on the shipped bundles' policies (their cpu-preset networks)."""
    out = {}
    for bundle in ("square_ph", "pusht"):
        for name, p in load_bundle(ROOT / "models" / bundle).policies.items():
            ref = make_backend(p.net, "auto", horizon=p.horizons.horizon, cache_dir=cache,
                               fingerprint=p.fingerprint, buckets=(16,))
            engines = {}
            for form in COMPRESSED:
                kind, _, prec = form.partition("-")
                be = make_backend(p.net, kind, horizon=p.horizons.horizon, cache_dir=cache,
                                  fingerprint=p.fingerprint, precision=prec, buckets=(16,))
                if be.kind == kind:
                    engines[form] = be
            out[f"{bundle}-{name}"] = request_errors(p, engines, ref)
    return out


def act_ms(p, plan, obs, stream, rounds: int) -> dict:
    """Policy.act at batch 1 as a session calls it (each call gets the previous call's result:
    its warm start and its frames' features); `stream(i)` gives call i's camera windows."""
    times, cpu = [], []
    prev = None
    for i in range(rounds + 2):                  # two calls untimed
        imgs = stream(i)
        t, c = time.perf_counter(), time.process_time()
        r = p.act(obs, plan, [i], previous=[prev], images=imgs)
        if i >= 2:
            times.append((time.perf_counter() - t) * 1e3)
            cpu.append((time.process_time() - c) * 1e3)
        prev = r.previous[0] if r.previous else None
    return {"median_ms": statistics.median(times), "min_ms": min(times), "calls": len(times),
            "ms": times, "cpu_median_ms": statistics.median(cpu)}


def current_default(bundle: Path) -> bool:
    """Whether the bundle's stored default request is what the converter writes today
    (ragdp-warm at ragdp.sampling.PARTIAL_DEFAULTS["vp"]); a bundle converted before those
    values changed is converted again."""
    from ragdp.sampling import PARTIAL_DEFAULTS
    try:
        pol = json.loads((bundle / "bundle.json").read_text())["policies"][0]
        d = pol["defaults"]
    except (OSError, ValueError, KeyError, IndexError):
        return False
    steps, sigma = PARTIAL_DEFAULTS["vp"]
    return d.get("sampler") == "ragdp-warm" and d.get("num_steps") == steps \
        and d.get("start_sigma") is not None and abs(d["start_sigma"] - sigma) < 1e-9


def ensure_policy(directory: Path, lerobot_python: Path) -> Path | None:
    bundle = directory / "bundle"
    from ragdp.digest import MANIFEST
    ckpt = directory / "ckpt" / "model.safetensors"
    if (bundle / MANIFEST).is_file():
        if current_default(bundle) or not ckpt.is_file():   # (no checkpoint: as it is)
            return bundle
        print(f"{bundle}: its default request predates ragdp.sampling.PARTIAL_DEFAULTS['vp']; "
              "converting it again", file=sys.stderr)
    if not ckpt.is_file():
        if not lerobot_python.exists():
            return None
        subprocess.run([str(lerobot_python), str(ROOT / "scripts/lerobot_image_policy.py"),
                        str(directory), "--checkpoint-only"], check=True)
    subprocess.run([sys.executable, "-m", "ragdp.convert", "lerobot", "--checkpoint",
                    str(directory / "ckpt"), "--out", str(bundle), "--data",
                    str(ROOT / "tests/fixtures/lerobot/pusht_v3"), "--task", "pusht_image"],
                   check=True)
    return bundle


class LeRobotPeer:
    """LeRobot's select_action in its own venv's process (bench/lerobot_image_peer.py --serve),
    one timed call per `call()`, so that its calls interleave with ours."""

    def __init__(self, py: Path, ckpt: Path, steps: int, threads: int):
        self.proc = subprocess.Popen(
            [str(py), str(ROOT / "bench/lerobot_image_peer.py"), "--checkpoint", str(ckpt),
             "--scheduler", "DDIM", "--steps", str(steps), "--threads", str(threads),
             "--serve"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self._reply("ready")

    def _reply(self, key: str) -> dict:
        """The next JSON line holding `key` (LeRobot may print other lines on stdout)."""
        while line := self.proc.stdout.readline():
            try:
                x = json.loads(line)
            except ValueError:
                continue
            if isinstance(x, dict) and key in x:
                return x
        raise RuntimeError(f"the LeRobot peer exited ({self.proc.wait()})")

    def call(self) -> dict:
        self.proc.stdin.write("call\n")
        self.proc.stdin.flush()
        return self._reply("ms")

    def close(self) -> dict:
        """The peer's summary (versions, load time, every call's ms)."""
        self.proc.stdin.close()
        out = self._reply("median_ms_per_chunk")
        self.proc.wait(timeout=60)
        return out


def start_peer(py: Path, ckpt: Path, steps: int, threads: int):
    """A LeRobotPeer, or the reason there is none."""
    if not py.exists():
        return None, f"{py} not found: create it with bash scripts/lerobot_venv.sh"
    try:
        return LeRobotPeer(py, ckpt, steps, threads), None
    except (OSError, ValueError, RuntimeError) as e:
        return None, f"the LeRobot peer failed: {type(e).__name__}: {e}"


def headline(p, plan, obs, streams: dict, peer, rounds: int) -> tuple[dict, dict]:
    """The default request on a session per stream, and LeRobot's select_action, interleaved
    call by call (two untimed calls per session first): {label: act_ms-like row}, peer's
    {ms, cpu_ms} lists."""
    prev = {k: None for k in streams}
    times = {k: [] for k in streams}
    cpu = {k: [] for k in streams}
    peer_ms, peer_cpu = [], []
    for i in range(rounds + 2):
        for k, stream in streams.items():
            t, c = time.perf_counter(), time.process_time()
            r = p.act(obs, plan, [i], previous=[prev[k]], images=stream(i))
            if i >= 2:
                times[k].append((time.perf_counter() - t) * 1e3)
                cpu[k].append((time.process_time() - c) * 1e3)
            prev[k] = r.previous[0] if r.previous else None
        if peer is not None and i >= 2:
            x = peer.call()
            peer_ms.append(x["ms"])
            peer_cpu.append(x["cpu_ms"])
    rows = {k: {"median_ms": statistics.median(v), "min_ms": min(v), "calls": len(v), "ms": v,
                "cpu_median_ms": statistics.median(cpu[k]), "interleaved_with_lerobot":
                peer is not None} for k, v in times.items()}
    return rows, {"ms": peer_ms, "cpu_ms": peer_cpu}


def lerobot_peer(py: Path, ckpt: Path, steps: int, calls: int, threads: int) -> dict:
    """LeRobot's calls on their own (not interleaved): --skip call with the LeRobot run kept."""
    if not py.exists():
        return {"skipped": f"{py} not found: create it with bash scripts/lerobot_venv.sh"}
    try:
        r = subprocess.run([str(py), str(ROOT / "bench/lerobot_image_peer.py"), "--checkpoint",
                            str(ckpt), "--scheduler", "DDIM", "--steps", str(steps), "--calls",
                            str(calls), "--threads", str(threads)], capture_output=True, text=True,
                           timeout=1800, check=True)
        return json.loads(r.stdout.strip().splitlines()[-1])
    except (subprocess.SubprocessError, OSError, ValueError) as e:
        return {"skipped": f"the LeRobot run failed: {type(e).__name__}: {e}"}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.runtime_large", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dir", type=Path, default=Path(tempfile.gettempdir()) / "ragdp-img")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1,
                    help="intra-op threads of every engine here and of LeRobot's peer")
    ap.add_argument("--cache-dir", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=Path("bench/results/runtime_large.json"))
    ap.add_argument("--lerobot-python", type=Path, default=ROOT / ".venv-lerobot/bin/python")
    ap.add_argument("--lerobot-calls", type=int, default=3)
    ap.add_argument("--skip", nargs="*", default=[],
                    help="sections to leave out: compressed errors encoder call lerobot")
    args = ap.parse_args(argv)
    set_threads(args.threads)
    results: dict = {"machine": machine(), "threads": args.threads,
                     "load_avg_start": os.getloadavg(),
                     "command": "python -m bench.runtime_large " + " ".join(argv or sys.argv[1:])}
    bundle = ensure_policy(args.dir, args.lerobot_python)
    if bundle is None:
        print("no default-size image policy (needs the LeRobot venv: bash scripts/lerobot_venv.sh)",
              file=sys.stderr)
        return 2
    cache = args.cache_dir or Path(tempfile.mkdtemp(prefix="ragdp-large-"))
    p = load_bundle(bundle).policies["diffusion"]
    batches = sorted(set(args.batches))
    with FlopCounterMode(display=False) as fc, torch.inference_mode():
        p.net(*(_inputs(p, 1)[i] for i in (0, 1, 2)))
    results["network"] = {
        "parameters": sum(t.numel() for t in p.net.parameters()),
        "encoder_parameters": sum(t.numel() for t in p.encoder.parameters()),
        "down_dims": list(p.net.cfg.down_dims), "cond_dim": p.net.cfg.cond_dim,
        "flops_batch1": int(fc.get_total_flops()),
        "weight_bytes": {pr: weight_bytes(p.net, pr) for pr in ("f32", "bf16", "int8")}}
    probe = Probe()

    # -- f32 engines, interleaved; auto from them (what the server runs) ---------------------
    f32 = {n: b for n in F32 if (b := build(p, n, batches, cache)) is not None}
    key = {"fingerprint": p.fingerprint, "precision": "f32", "threads": args.threads}
    t = time.perf_counter()
    auto = build_auto({k: v for k, v in f32.items()}, tuple(batches), p.horizons.horizon, cache,
                      key, remeasure=True)
    auto.precision = "f32"
    results["auto"] = {"table": {str(b): k for b, k in auto.table.items()},
                       "measure_s": time.perf_counter() - t}
    print(f"auto: {auto.table} in {results['auto']['measure_s']:.1f} s", file=sys.stderr)
    rows = forward_rows(p, {**f32, "auto": auto}, batches, args.rounds, probe)
    builds = {n: {"build_s": b.build_s, "rss_gib": b.rss_gib} for n, b in f32.items()}
    f32.clear()                           # auto keeps the engines its table uses
    gc.collect()
    # -- the compressed forms, with the f32 OpenVINO engine beside them ----------------------
    errors: dict = {}
    if "compressed" not in args.skip:
        comp = {n: b for n in COMPRESSED if (b := build(p, n, batches, cache)) is not None}
        builds.update({n: {"build_s": b.build_s, "rss_gib": b.rss_gib} for n, b in comp.items()})
        group = {**({"openvino": auto.engines["openvino"]} if "openvino" in auto.engines
                    else {}), **comp}
        rows += [dict(r, group="compressed")
                 for r in forward_rows(p, group, batches, args.rounds, probe)]
        if "errors" not in args.skip:
            errors["default-size image policy"] = request_errors(p, comp, auto)
            errors.update(shipped_errors(cache))
    else:
        comp = {}
    results["forward"], results["builds"], results["action_errors"] = rows, builds, errors

    # -- the camera encoder, per engine --------------------------------------------------------
    T = p.horizons.n_obs_steps
    rgb = p.encoder.encoders[0]
    if "encoder" not in args.skip:
        from ragdp.runtime.encoder import make_encoder_engine
        engines = {k: make_encoder_engine(rgb, k, cache_dir=cache, fingerprint=p.fingerprint,
                                          buckets=(1, T)) for k in ("torch", "openvino",
                                                                    "onnxruntime")}
        fns = {}
        for k, e in engines.items():
            for n in (1, T):
                x = torch.randn(n, *e.shape)
                fns[(k, n)] = (lambda e=e, x=x: e(x))
        times = interleaved(fns, max(args.rounds, 5), probe)
        results["encoder"] = [{"engine": k, "frames": n, "median_ms": statistics.median(v),
                               "min_ms": min(v)} for (k, n), v in times.items()]

    # -- the full default request ----------------------------------------------------------
    if "call" not in args.skip:
        obs = np.asarray(p.kb.embed.unnormalize(p.kb.keys[:1].reshape(1, T, -1)), np.float32)
        rng = np.random.default_rng(0)
        key_img = next(iter(p.images))
        frames = rng.integers(0, 256, ((max(args.rounds, args.lerobot_calls) + 3) * T,
                                       *p.images[key_img].shape), np.uint8)
        new = lambda i: {key_img: frames[None, i * T:(i + 1) * T]}  # noqa: E731
        step = lambda i: {key_img: frames[None, i:i + T]}  # noqa: E731
        plan = p.plan()
        calls: dict = {}
        p.backend = auto
        p.encoder.use_engines("auto", cache_dir=cache, fingerprint=p.fingerprint,
                              buckets=(1, T, 4 * T, 16 * T))
        peer, why = (None, "left out (--skip lerobot)") if "lerobot" in args.skip else \
            start_peer(args.lerobot_python, args.dir / "ckpt", 10, args.threads)
        rows, peer_times = headline(p, plan, obs, {"frames new": new, "older frame cached": step},
                                    peer, args.rounds if peer is None
                                    else max(args.rounds, args.lerobot_calls))
        for k, v in rows.items():
            calls[f"default, auto (f32), {k}"] = v
        if peer is not None:
            results["lerobot"] = {**peer.close(), "interleaved": True,
                                  "median_ms_per_chunk": statistics.median(peer_times["ms"]),
                                  "cpu_median_ms_per_chunk":
                                      statistics.median(peer_times["cpu_ms"])}
        elif "lerobot" not in args.skip:
            results["lerobot"] = {"skipped": why}
        for label, be in comp.items():
            p.backend = be
            calls[f"default, {label}, frames new"] = act_ms(p, plan, obs, new, args.rounds)
            calls[f"default, {label}, older frame cached"] = act_ms(p, plan, obs, step,
                                                                    args.rounds)
        p.backend = make_backend(p.net, "eager")
        p.encoder.use_engines("torch")
        calls["default, eager, frames new"] = act_ms(p, plan, obs, new, max(2, args.rounds // 2))
        calls["ddim-10, eager"] = act_ms(p, p.plan(sampler="ddim", num_steps=10), obs, new, 2)
        results["calls"] = calls
        results["default_request"] = {"sampler": plan.sampler, "nfe": plan.expected_nfe,
                                      "start_sigma": plan.start_sigma}
        del comp
        gc.collect()

    # -- LeRobot's select_action, same checkpoint (interleaved above with the calls) ------------
    if "lerobot" not in args.skip and "lerobot" not in results:
        results["lerobot"] = lerobot_peer(args.lerobot_python, args.dir / "ckpt", 10,
                                          args.lerobot_calls, args.threads)
    results["probe"] = probe.summary()
    results["load_avg_end"] = os.getloadavg()
    results["targets"] = targets(results)
    _print(results)
    write_json(args.out, results)
    return 0


def targets(r: dict) -> dict:
    out = {}
    b1 = [x for x in r["forward"] if x["batch"] == 1 and x["precision"] == "f32"
          and x.get("group") is None and x["backend"] != "auto"]
    if b1:
        best = min(b1, key=lambda x: x["median_ms"])
        out["f32_batch1_best"] = {"backend": best["backend"], "ms": best["median_ms"],
                                  "floor_ms": best["floor_ms"],
                                  "ratio_to_floor": best["ratio_to_floor"],
                                  "target": TARGET_FLOOR_RATIO,
                                  "target_met": best["ratio_to_floor"] <= TARGET_FLOOR_RATIO,
                                  "cpu_ratio_to_floor": best.get("cpu_ratio_to_floor")}
        out["f32_batch1_ratio_per_backend"] = {x["backend"]: x["ratio_to_floor"] for x in b1}
    le, calls = r.get("lerobot", {}), r.get("calls", {})
    if "median_ms_per_chunk" in le and calls:
        ours = calls["default, auto (f32), frames new"]["median_ms"]
        cached = calls["default, auto (f32), older frame cached"]["median_ms"]
        out["lerobot_ddim10_ms"] = le["median_ms_per_chunk"]
        out["speedup_default_f32"] = le["median_ms_per_chunk"] / ours
        out["speedup_default_f32_older_frame_cached"] = le["median_ms_per_chunk"] / cached
        if "cpu_median_ms_per_chunk" in le and "cpu_median_ms" in calls[
                "default, auto (f32), frames new"]:
            out["speedup_default_f32_cpu_time"] = le["cpu_median_ms_per_chunk"] / calls[
                "default, auto (f32), frames new"]["cpu_median_ms"]
            out["speedup_default_f32_older_frame_cached_cpu_time"] = \
                le["cpu_median_ms_per_chunk"] / calls[
                    "default, auto (f32), older frame cached"]["cpu_median_ms"]
        out["lerobot_interleaved"] = bool(le.get("interleaved"))
        out["speedup_target"] = TARGET_LEROBOT_SPEEDUP
        out["speedup_target_met"] = out["speedup_default_f32"] >= TARGET_LEROBOT_SPEEDUP
        out["threads"] = {"ragdp": r.get("threads"), "lerobot": le.get("threads")}
        out["default_request"] = r.get("default_request")
    return out


def _print(r: dict) -> None:
    m, pr = r["machine"], r["probe"]
    print(f"{m['cpu_model']['model']} ({', '.join(m['cpu_model']['isa'])}), load "
          f"{r['load_avg_start'][0]:.2f} -> {r['load_avg_end'][0]:.2f}; bandwidth "
          f"{pr['bandwidth_gbs']:.1f} GB/s (max {pr['bandwidth_gbs_max']:.1f}), SGEMM "
          f"{pr['sgemm_gflops']:.0f} GFLOP/s; U-Net {r['network']['parameters'] / 1e6:.1f}M")
    print("| backend | batch | ms (median) | weight MB | floor ms | x floor |")
    for x in r["forward"]:
        print(f"| {x['backend']}{' (c)' if x.get('group') else ''} | {x['batch']} | "
              f"{x['median_ms']:.1f} | {x['weight_bytes'] / 1e6:.0f} | {x['floor_ms']:.1f} | "
              f"{x['ratio_to_floor']:.2f} |")
    for pol, errs in r.get("action_errors", {}).items():
        for k, v in errs.items():
            print(f"{pol} {k}: max {v['max_abs']:.2e} rms {v['rms']:.2e} (normalised actions)")
    for x in r.get("encoder", []):
        print(f"encoder {x['engine']:<12} {x['frames']} frame(s): {x['median_ms']:.1f} ms")
    for k, v in r.get("calls", {}).items():
        print(f"Policy.act {k}: {v['median_ms']:.1f} ms")
    le = r.get("lerobot", {})
    if "median_ms_per_chunk" in le:
        print(f"LeRobot select_action DDIM-10: {le['median_ms_per_chunk']:.0f} ms per chunk")
    elif le:
        print(f"LeRobot: {le.get('skipped')}")
    print(json.dumps(r["targets"], indent=1))


if __name__ == "__main__":
    sys.exit(main())
