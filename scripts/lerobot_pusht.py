"""The LeRobot user's path on Push-T, in LeRobot's own venv (bash scripts/lerobot_venv.sh):
train a LeRobot DiffusionPolicy with LeRobot's policy class and loss, and roll a checkpoint out
with LeRobot's own `select_action` loop on ragdp's Push-T env (the same env, seeds and success
criterion as `python -m client.rollout --task pusht`). The whole walk-through, with ragdp's
conversion and serving, is scripts/lerobot_pusht.sh; docs/byo-policy.md explains it.

    PYTHONPATH=. .venv-lerobot/bin/python scripts/lerobot_pusht.py train \
        --data data/pusht-lerobot --out runs/lerobot-pusht [--steps 12000] [--batch-size 64]
    PYTHONPATH=. .venv-lerobot/bin/python scripts/lerobot_pusht.py rollout \
        --checkpoint runs/lerobot-pusht/pretrained_model --seed 300000 --episodes 20 \
        [--scheduler DDIM --num-inference-steps 10] --out results/lerobot-ddpm100.json

**train.** `DiffusionPolicy(DiffusionConfig(...))` of LeRobot 0.4, a small network (down_dims
64 / 128 / 256, kernel 5, step embedding 64: the size of ragdp's `cpu` preset), n_obs_steps 2,
horizon 16, n_action_steps 8, LeRobot's default scheduler (DDPM, 100 steps, squaredcos,
epsilon, clip_sample), and `normalization_mapping` with **ENV: MIN_MAX** (LeRobot's default
leaves `observation.environment_state`, Push-T's keypoint pixels, un-normalised). The samples
are what LeRobot's own `LeRobotDataset` gives with the policy's `delta_timestamps` (padding and
`action_is_pad` included), of the dataset's `train` split, without the last
`drop_n_last_frames` frames of each episode (lerobot-train's EpisodeAwareSampler); they are
read once, normalised by the policy's own preprocessor and kept in memory, and each step is
`policy.forward(batch)` (LeRobot's loss) on a random batch of them: a plain loop instead of
lerobot-train's DataLoader. Optimiser and schedule are ragdp's recipe for this network size
(AdamW lr 5e-4, betas 0.95 / 0.999, weight decay 1e-6, 500 warm-up steps, cosine to 0;
gradient norm clipped at 10 as lerobot-train does; EMA of the weights, power 0.75 up to 0.9999,
as Diffusion Policy's recipe: LeRobot's trainer keeps none). One torch thread.

Every --ckpt-every steps it writes `OUT/checkpoints/step-N/pretrained_model/` with LeRobot's own
`save_pretrained` (config.json, model.safetensors: the EMA weights) and the policy's pre- and
post-processors (policy_preprocessor.json, policy_postprocessor.json and their statistics in
safetensors), i.e. what lerobot-train writes and what `ragdp.convert lerobot` reads, plus
`OUT/pretrained_model` as a copy of the latest. Training state (weights, EMA, optimiser, RNG) is
in `OUT/checkpoints/step-N/training_state.safetensors` + `.json` (no pickle); rerunning the
same command resumes from the latest checkpoint. Every checkpoint is written under a temporary
name and renamed. Progress: one line every --log-every steps (loss, steps/s, ETA).

**rollout.** Per episode: `env.reset(seed)`, `policy.reset()`, then per control step the
observation (the task's keys as LeRobot features, by `TaskSpec.lerobot_features`) through the
preprocessor, `policy.select_action`, the postprocessor, `env.step`, until success or the
task's max_steps. Before each call that draws a new chunk, `torch.manual_seed(call_seed(seed,
chunk))` (envs.episode's per-call seed, as ragdp's rollout sends). Timed per chunk: the
`select_action` call that drew the chunk (`call_ms`, the time the table compares), and the
whole control step with the pre- and post-processors (`call_info[i]["step_ms"]`). The
summary has the fields of envs.episode.summarize (success, Wilson interval, `call_latency_ms`
= time per chunk); episodes go to OUT.jsonl.gz as they end; --resume continues.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

TASK = "pusht"
NETWORK = dict(down_dims=(64, 128, 256), kernel_size=5, n_groups=8,
               diffusion_step_embed_dim=64, use_film_scale_modulation=True)
HORIZONS = dict(n_obs_steps=2, horizon=16, n_action_steps=8)
NORMALIZATION = {"VISUAL": "MEAN_STD", "STATE": "MIN_MAX", "ENV": "MIN_MAX", "ACTION": "MIN_MAX"}


def _log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def _atomic_dir(final: Path, write) -> None:
    """write(tmp_dir), then rename tmp_dir to `final` (replacing an older one)."""
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    write(tmp)
    old = final.with_name(f".{final.name}.old-{os.getpid()}")
    if final.exists():
        final.rename(old)
    tmp.rename(final)
    shutil.rmtree(old, ignore_errors=True)


# -- train --------------------------------------------------------------------------------------

def make_config(ds_meta, scheduler: str = "DDPM", num_inference_steps: int | None = None):
    from lerobot.configs.types import NormalizationMode
    from lerobot.datasets.utils import dataset_to_policy_features
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    from envs.tasks import get_task

    spec = get_task(TASK)
    features = dataset_to_policy_features(ds_meta.features)
    inputs = {k: features[k] for k in spec.lerobot_features}
    return DiffusionConfig(
        input_features=inputs, output_features={"action": features["action"]}, device="cpu",
        normalization_mapping={k: NormalizationMode(v) for k, v in NORMALIZATION.items()},
        noise_scheduler_type=scheduler, num_inference_steps=num_inference_steps,
        **HORIZONS, **NETWORK)


def load_samples(data: Path, cfg, cache: Path) -> dict:
    """Every training sample of the train split as LeRobot's dataset gives it, in memory."""
    import torch
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from safetensors.torch import load_file, save_file

    meta = LeRobotDatasetMetadata("local/pusht", root=data)
    lo, hi = (int(v) for v in meta.info["splits"]["train"].split(":"))
    key = json.dumps({"data": str(data.resolve()), "frames": meta.total_frames,
                      "episodes": [lo, hi], "drop": cfg.drop_n_last_frames,
                      "horizons": HORIZONS, "mtime": (data / "meta" / "info.json").stat().st_mtime})
    if cache.exists():
        tensors = load_file(str(cache))
        if json.loads((cache.with_suffix(".json")).read_text()).get("key") == key:
            return tensors
    ds = LeRobotDataset("local/pusht", root=data, episodes=list(range(lo, hi)),
                        delta_timestamps=resolve_delta_timestamps(cfg, meta))
    keys = [*cfg.input_features, "action", "action_is_pad"]
    ep = np.asarray(ds.hf_dataset["episode_index"])
    frame = np.asarray(ds.hf_dataset["frame_index"])
    lengths = {int(e): int((ep == e).sum()) for e in np.unique(ep)}
    keep = [i for i in range(len(ds))
            if frame[i] < lengths[int(ep[i])] - cfg.drop_n_last_frames]
    _log(f"reading {len(keep)} samples of {len(lengths)} train episodes with LeRobot's dataset")
    out: dict[str, list] = {k: [] for k in keys}
    for n, i in enumerate(keep):
        item = ds[i]
        for k in keys:
            out[k].append(item[k])
        if n % 5000 == 0:
            _log(f"  {n}/{len(keep)}")
    tensors = {k: torch.stack(v).contiguous() for k, v in out.items()}
    save_file(tensors, str(cache))
    cache.with_suffix(".json").write_text(json.dumps({"key": key}))
    return tensors


def lr_at(step: int, lr: float, warmup: int, steps: int) -> float:
    if step < warmup:
        return lr * (step + 1) / warmup
    return 0.5 * lr * (1 + math.cos(math.pi * (step - warmup) / max(1, steps - warmup)))


def ema_decay(step: int, power: float = 0.75, cap: float = 0.9999) -> float:
    return 0.0 if step <= 0 else min(cap, 1 - (1 + step) ** -power)


def train(args) -> None:
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.diffusion.processor_diffusion import (
        make_diffusion_pre_post_processors,
    )
    from safetensors.torch import load_file, save_file

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = Path(args.data)
    meta = LeRobotDatasetMetadata("local/pusht", root=data)
    cfg = make_config(meta)
    pre, post = make_diffusion_pre_post_processors(cfg, dataset_stats=meta.stats)
    raw = load_samples(data, cfg, out / "samples.safetensors")
    with torch.no_grad():       # normalised once by the policy's own preprocessor
        norm = pre({k: v for k, v in raw.items()})
    batch_all = {k: norm[k].contiguous() for k in [*cfg.input_features, "action"]}
    batch_all["action_is_pad"] = raw["action_is_pad"]
    n = len(batch_all["action"])
    torch.manual_seed(args.seed)
    policy = DiffusionPolicy(cfg)
    policy.train()
    ema = DiffusionPolicy(cfg)
    ema.load_state_dict(policy.state_dict())
    ema.eval().requires_grad_(False)
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=args.lr, betas=(0.95, 0.999), weight_decay=1e-6)
    gen = torch.Generator().manual_seed(args.seed)
    step, history = 0, []
    ckdir = out / "checkpoints"
    latest = sorted(ckdir.glob("step-*"), key=lambda p: int(p.name.split("-")[1])) \
        if ckdir.exists() else []
    latest = [p for p in latest if (p / "training_state.json").exists()]
    if latest:
        last = latest[-1]
        state = load_file(str(last / "training_state.safetensors"))
        info = json.loads((last / "training_state.json").read_text())
        if info["config"] != vars(args) | {"resume": None}:
            diff = {k: (info["config"].get(k), v) for k, v in vars(args).items()
                    if info["config"].get(k) != v and k not in ("resume",)}
            if diff:
                sys.exit(f"error: {last} was trained with other settings {diff}; use another "
                         "--out")
        policy.load_state_dict({k[6:]: v for k, v in state.items() if k.startswith("model.")})
        ema.load_state_dict({k[4:]: v for k, v in state.items() if k.startswith("ema.")})
        for i in range(len(params)):
            if f"opt.{i}.exp_avg" in state:
                opt.state[params[i]] = {"step": state[f"opt.{i}.step"],
                                        "exp_avg": state[f"opt.{i}.exp_avg"],
                                        "exp_avg_sq": state[f"opt.{i}.exp_avg_sq"]}
        gen.set_state(state["rng.batches"])
        torch.set_rng_state(state["rng.torch"])
        step, history = info["step"], info["history"]
        _log(f"resumed from {last} at step {step}")
    _log(f"{sum(p.numel() for p in policy.diffusion.unet.parameters()) / 1e6:.2f}M U-Net "
         f"parameters, {n} samples, batch {args.batch_size}, {args.steps} steps")

    def checkpoint() -> None:
        final = ckdir / f"step-{step:06d}"

        def write(tmp: Path) -> None:
            model_dir = tmp / "pretrained_model"
            ema.save_pretrained(model_dir)          # LeRobot's own writer: config + weights
            pre.save_pretrained(model_dir)          # and its processors, as lerobot-train
            post.save_pretrained(model_dir)
            tensors = {f"model.{k}": v.contiguous() for k, v in policy.state_dict().items()}
            tensors.update({f"ema.{k}": v.contiguous() for k, v in ema.state_dict().items()})
            for i, p in enumerate(params):
                s = opt.state.get(p)
                if s:
                    tensors.update({f"opt.{i}.step": torch.as_tensor(s["step"]).reshape(()),
                                    f"opt.{i}.exp_avg": s["exp_avg"],
                                    f"opt.{i}.exp_avg_sq": s["exp_avg_sq"]})
            tensors["rng.batches"] = gen.get_state()
            tensors["rng.torch"] = torch.get_rng_state()
            save_file(tensors, str(tmp / "training_state.safetensors"))
            (tmp / "training_state.json").write_text(json.dumps(
                {"step": step, "config": vars(args) | {"resume": None}, "history": history,
                 "samples": n}, indent=1))
        _atomic_dir(final, write)
        _atomic_dir(out / "pretrained_model",
                    lambda tmp: [shutil.copy2(f, tmp / f.name)
                                 for f in (final / "pretrained_model").iterdir()])
        for old in sorted(ckdir.glob("step-*"))[:-args.keep]:
            shutil.rmtree(old, ignore_errors=True)
        _log(f"checkpoint {final}")

    t0, s0, running = time.perf_counter(), step, []
    while step < args.steps:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, args.lr, args.warmup, args.steps)
        idx = torch.randint(0, n, (args.batch_size,), generator=gen)
        batch = {k: v[idx] for k, v in batch_all.items()}
        loss, _ = policy.forward(batch)             # LeRobot's own diffusion loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        opt.step()
        step += 1
        d = ema_decay(step)
        with torch.no_grad():
            for e, p in zip(ema.state_dict().values(), policy.state_dict().values()):
                if e.dtype.is_floating_point:
                    e.mul_(d).add_(p, alpha=1 - d)
                else:
                    e.copy_(p)
        running.append(loss.item())
        if step % args.log_every == 0 or step == args.steps:
            rate = (step - s0) / (time.perf_counter() - t0)
            history.append({"step": step, "loss": float(np.mean(running)),
                            "steps_per_s": rate})
            running = []
            _log(f"step {step}/{args.steps}  loss {history[-1]['loss']:.4f}  "
                 f"{rate:.2f} steps/s ({1 / rate:.3f} s/step)  "
                 f"ETA {(args.steps - step) / rate / 60:.1f} min")
        if step % args.ckpt_every == 0 or step == args.steps:
            checkpoint()
    _log(f"done: {out / 'pretrained_model'}")


# -- rollout ------------------------------------------------------------------------------------

def rollout(args) -> dict:
    import torch
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.processor.converters import (
        policy_action_to_transition,
        transition_to_policy_action,
    )
    from lerobot.processor.pipeline import PolicyProcessorPipeline

    from envs.episode import EpisodeRecord, call_seed
    from envs.runner import RecordSink, begin_run, read_records, records_path, run_summary
    from envs.tasks import get_task, make_env
    from ragdp.atomic import write_json_atomic

    torch.set_num_threads(args.threads)
    ckpt = Path(args.checkpoint)
    overrides = {}
    if args.scheduler:
        overrides["noise_scheduler_type"] = args.scheduler
    if args.num_inference_steps:
        overrides["num_inference_steps"] = args.num_inference_steps
    policy = _load_policy(DiffusionPolicy, ckpt, overrides)
    pre = PolicyProcessorPipeline.from_pretrained(ckpt, "policy_preprocessor.json")
    post = PolicyProcessorPipeline.from_pretrained(
        ckpt, "policy_postprocessor.json", to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action)
    spec = get_task(TASK)
    max_steps = args.max_steps or spec.max_steps
    cfg = policy.config
    nfe = cfg.num_inference_steps or cfg.num_train_timesteps
    seeds = list(range(args.seed, args.seed + args.episodes))
    out = Path(args.out) if args.out else None
    header = {"task": TASK, "runner": "lerobot select_action", "checkpoint": str(ckpt),
              "scheduler": cfg.noise_scheduler_type, "num_inference_steps": nfe,
              "max_steps": max_steps, "seeds": [seeds[0], seeds[-1]], "threads": args.threads,
              "torch": torch.__version__, "lerobot": __import__("lerobot").__version__,
              "checkpoint_sha256": _sha256(ckpt / "model.safetensors")}
    records: list[EpisodeRecord] = []
    if out and args.resume and out.exists():
        prev = json.loads(out.read_text())
        diff = {k: (prev.get(k), header[k]) for k in ("checkpoint_sha256", "scheduler",
                                                       "num_inference_steps")
                if prev.get(k) is not None and prev.get(k) != header[k]}
        if diff:
            sys.exit(f"error: {out} holds episodes of another checkpoint or scheduler {diff}: "
                     "write to another --out")
    if out:
        begin_run(out, header, args.resume)
        records = read_records(records_path(out)) if args.resume else []
        if not args.resume:
            records_path(out).unlink(missing_ok=True)
        sink = RecordSink(records_path(out), records)
    done = {r.seed for r in records}
    env = make_env(TASK)
    for seed in seeds:
        if seed in done:
            continue
        rec = _episode(env, spec, policy, pre, post, seed, nfe, max_steps, torch, call_seed)
        records.append(rec)
        if out:
            sink.add(rec)
        wins = sum(r.success for r in records)
        _log(f"seed {seed}: {'success' if rec.success else 'failure'} in {rec.length} steps, "
             f"{np.median(rec.call_ms):.0f} ms/chunk; {wins}/{len(records)}")
    summary = run_summary(header, records, len(seeds))
    if out:
        write_json_atomic(out, summary)
    lo, hi = summary["ci95"]
    _log(f"{cfg.noise_scheduler_type}-{nfe}: {summary['successes']}/{summary['episodes']} "
         f"[{lo:.2f}, {hi:.2f}], {summary['call_latency_ms']['p50']:.1f} ms per chunk (p50)")
    return summary


def _sha256(path: Path) -> str:
    import hashlib
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _load_policy(cls, ckpt: Path, overrides: dict):
    """LeRobot's from_pretrained, with scheduler overrides written into a copy of config.json
    (how a LeRobot user runs the same checkpoint at DDIM-10)."""
    if not overrides:
        return cls.from_pretrained(ckpt).eval()
    import tempfile
    tmp = Path(tempfile.mkdtemp(prefix="lerobot-ckpt-"))
    for f in ckpt.iterdir():
        (tmp / f.name).symlink_to(f.resolve())
    raw = json.loads((ckpt / "config.json").read_text())
    raw.update(overrides)
    (tmp / "config.json").unlink()
    (tmp / "config.json").write_text(json.dumps(raw))
    return cls.from_pretrained(tmp).eval()


def _episode(env, spec, policy, pre, post, seed, nfe, max_steps, torch, call_seed):
    from envs.episode import EpisodeRecord

    t0 = time.perf_counter()
    obs = env.reset(seed)
    policy.reset()
    steps, success, chunk, call_ms, call_info = 0, False, 0, [], []
    with torch.inference_mode():
        while steps < max_steps and not success:
            t = time.perf_counter()
            batch = {f: torch.from_numpy(np.concatenate(
                [np.asarray(obs[k], dtype=np.float32).reshape(-1) for k in keys]))
                for f, keys in spec.lerobot_features.items()}
            drawing = len(policy._queues["action"]) == 0
            if drawing:
                torch.manual_seed(call_seed(seed, chunk))
                chunk += 1
            normed = pre(batch)
            t1 = time.perf_counter()
            raw = policy.select_action(normed)
            t2 = time.perf_counter()
            action = post(raw)
            if drawing:
                t3 = time.perf_counter()
                call_ms.append((t2 - t1) * 1e3)
                call_info.append({"nfe": nfe, "select_action_ms": (t2 - t1) * 1e3,
                                  "step_ms": (t3 - t) * 1e3})
            result = env.step(action[0].numpy().astype(np.float64))
            obs, steps = result.obs, steps + 1
            success = bool(result.success)
    return EpisodeRecord(seed=seed, success=success, length=steps, score=env.score(),
                         calls=len(call_ms), call_ms=call_ms, call_info=call_info,
                         wall_s=time.perf_counter() - t0)


# -- table --------------------------------------------------------------------------------------

RUNS = (("ragdp", "ragdp server, default request, over HTTP (client.rollout)"),
        ("lerobot-ddpm100", "LeRobot select_action, DDPM-100 (its default)"),
        ("lerobot-ddim10", "LeRobot select_action, DDIM-10"))


def _infos(records: Path) -> list[dict]:
    """Every chunk's call_info of a run's episodes (the last record of each seed)."""
    from envs.runner import read_records
    return [i for r in read_records(records) if r.error is None for i in r.call_info]


def table(args) -> dict:
    """The comparison's one table from the three runs' summaries (RESULTS/<run>.json), written
    to --out as JSON (no per-episode records) and printed as markdown."""
    import platform

    results = Path(args.results)
    runs = {k: json.loads((results / f"{k}.json").read_text()) for k, _ in RUNS}
    base = runs["ragdp"]["call_latency_ms"]
    rows = []
    for key, label in RUNS:
        r = runs[key]
        ms = r["call_latency_ms"]
        nfe = r.get("nfe_per_call") or r.get("num_inference_steps")
        step_ms = [i["step_ms"] for i in _infos(results / f"{key}.jsonl.gz") if "step_ms" in i]
        rows.append({"run": key, "what": label, "successes": r["successes"],
                     "episodes": r["episodes"], "errors": r["errors"],
                     "success_rate": r["success_rate"], "ci95": r["ci95"],
                     "nfe_per_chunk": nfe, "chunks": r["calls"],
                     "ms_per_chunk_p50": ms["p50"], "ms_per_chunk_mean": ms["mean"],
                     "ms_per_chunk_p95": ms["p95"],
                     **({"ms_per_chunk_with_processors_p50": float(np.median(step_ms))}
                        if step_ms else {}),
                     "x_ragdp_p50": ms["p50"] / base["p50"],
                     "x_ragdp_mean": ms["mean"] / base["mean"],
                     "complete": r["complete"],
                     **({"sampler": r.get("sampler"), "num_steps": r.get("num_steps"),
                         "start_sigma": r.get("start_sigma"),
                         "policy_fingerprint": r.get("policy_fingerprint")}
                        if key == "ragdp" else {"checkpoint_sha256": r.get("checkpoint_sha256")})})
    by = {r["run"]: r for r in rows}
    gap = by["ragdp"]["success_rate"] - by["lerobot-ddpm100"]["success_rate"]
    seeds = {k: tuple(r["seeds"]) for k, r in runs.items()}
    cpu = ""
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo")
                   if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    summary = {
        "what": "LeRobot-trained Push-T DiffusionPolicy: ragdp's server at the converted "
                "policy's default request against LeRobot's own select_action loop, same "
                "checkpoint, env (envs/pusht_env.py), seeds and success criterion",
        "seeds": seeds["ragdp"], "same_seeds": len(set(seeds.values())) == 1,
        "rows": rows,
        "checks": {"success_gap_points": 100 * gap, "within_5_points": abs(gap) <= 0.05 + 1e-9,
                   "x_ddpm100_p50": by["lerobot-ddpm100"]["x_ragdp_p50"],
                   "at_least_30x": by["lerobot-ddpm100"]["x_ragdp_p50"] >= 30,
                   "x_ddim10_p50": by["lerobot-ddim10"]["x_ragdp_p50"],
                   "at_least_3x": by["lerobot-ddim10"]["x_ragdp_p50"] >= 3},
        "machine": {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
                    "note": args.note or None},
        "commands": "bash scripts/lerobot_pusht.sh compare (docs/byo-policy.md)",
    }
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.name}.tmp")
        tmp.write_text(json.dumps(summary, indent=1) + "\n")
        tmp.rename(out)
    print("| run | success | 95 % interval | NFE per chunk | ms per chunk (p50) | mean | "
          "x ragdp (p50) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        lo, hi = r["ci95"]
        print(f"| {r['what']} | {r['successes']}/{r['episodes']} = "
              f"{100 * r['success_rate']:.0f} % | [{100 * lo:.1f}, {100 * hi:.1f}] | "
              f"{r['nfe_per_chunk']:g} | {r['ms_per_chunk_p50']:.1f} | "
              f"{r['ms_per_chunk_mean']:.1f} | {r['x_ragdp_p50']:.1f} |")
    print(json.dumps(summary["checks"]))
    return summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("--data", required=True, help="the LeRobotDataset (python -m envs.to_lerobot)")
    t.add_argument("--out", required=True)
    t.add_argument("--steps", type=int, default=12000)
    t.add_argument("--batch-size", type=int, default=64)
    t.add_argument("--lr", type=float, default=5e-4)
    t.add_argument("--warmup", type=int, default=500)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=1)
    t.add_argument("--ckpt-every", type=int, default=1000)
    t.add_argument("--keep", type=int, default=3, help="checkpoints kept")
    t.add_argument("--log-every", type=int, default=100)
    t.add_argument("--resume", default=None, help=argparse.SUPPRESS)
    r = sub.add_parser("rollout")
    r.add_argument("--checkpoint", required=True, help="a pretrained_model directory")
    r.add_argument("--seed", type=int, default=300000)
    r.add_argument("--episodes", type=int, default=20)
    r.add_argument("--scheduler", choices=["DDPM", "DDIM"], default=None)
    r.add_argument("--num-inference-steps", type=int, default=None)
    r.add_argument("--threads", type=int, default=1)
    r.add_argument("--max-steps", type=int, default=None,
                   help="end an episode after this many control steps (default: the task's)")
    r.add_argument("--out", default=None)
    r.add_argument("--resume", action="store_true")
    tb = sub.add_parser("table")
    tb.add_argument("--results", required=True, help="directory of ragdp.json, "
                    "lerobot-ddpm100.json and lerobot-ddim10.json")
    tb.add_argument("--out", default=None, help="the summary JSON to write")
    tb.add_argument("--note", default=None, help="a word on the machine's load")
    args = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "disable")
    {"train": train, "rollout": rollout, "table": table}[args.cmd](args)


if __name__ == "__main__":
    main()
