"""Train a DDPM or EDM Diffusion Policy on a robomimic-format file into a policy bundle, or
distil a consistency-trajectory (CTM) student from an EDM policy.

    python -m ragdp.train --data data/square_ph.hdf5 --model edm --preset cpu \
        --out runs/square_ph-edm [--steps 20000] [--resume]
    python -m ragdp.train --data data/square_ph.hdf5 --model ctm --teacher models/square_ph \
        [--teacher-policy edm] --out runs/square_ph-ctm [--steps 5000]

A CTM student has the teacher's network (plus a target-step input), starts from its weights and
is trained for the teacher's bundle; see ragdp/distill.py for the objective.

`--like BUNDLE` trains for an existing bundle: the bundle's normalisers, quaternion references
and knowledge base replace the ones fitted on --data, so that the new policy merges into it
(`python -m ragdp.bundle merge`), e.g. a retrained DDPM policy beside a shipped EDM one, on
demonstrations regenerated on another machine (equal up to floating-point noise, so a refit
would differ slightly). --data must have the bundle's observation, action and window layout,
and the bundle's min-max normalisers must cover it to within a quarter of their range. A CTM
student is always trained like its teacher's bundle.

The Diffusion Policy recipe: windows of T_o observations and T_p actions with edge padding,
normalisers fitted on the training split, AdamW with a cosine schedule and linear warm-up, EMA
weights (power 0.75, max 0.9999), validation loss of the EMA network on the valid split.

The run directory holds `config.json`, `log.jsonl` (loss, validation loss, lr, steps/s),
`checkpoint/` (weights, EMA, optimiser and RNG state in safetensors; written atomically every
--ckpt-every steps; `--resume` continues from it bit-for-bit) and `bundle/`, the servable policy
bundle with the EMA weights and the knowledge base, refreshed at every checkpoint
(`--snapshots` also keeps each one as `snapshots/step-N/`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from ragdp_wire.contract import SamplingRequest

from .bundle import KB_DIR, manifest_quat, read_manifest, save_bundle, verify_files
from .config import Horizons, PolicySpec
from .dataset import TrainingData, load_training_data
from .distill import CTMObjective
from .errors import ConfigError, cli
from .kb import KnowledgeBase
from .noise import CTMConfig, CTMNoiseModel, VEConfig, VENoiseModel, VPConfig, VPNoiseModel
from .normalize import Normalizer
from .unet import ConditionalUnet1D, count_parameters, preset_config


class TrainConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    data: str
    model: Literal["ddpm", "edm", "ctm"]
    preset: str = "cpu"
    out: str
    steps: int = Field(20_000, ge=1)
    batch_size: int = Field(256, ge=1)
    lr: float = Field(1e-4, gt=0)
    warmup: int = Field(500, ge=0)
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.95, 0.999)
    ema_power: float = 0.75
    ema_max: float = 0.9999
    val_every: int = Field(1000, ge=1)
    ckpt_every: int = Field(2000, ge=1)
    log_every: int = Field(100, ge=1)
    seed: int = 0
    device: str = "auto"
    threads: int | None = None
    obs_keys: list[str] | None = None
    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    kb_index: str = "Flat"
    kb_search_params: str = ""
    val_windows: int = Field(2048, ge=1)
    snapshots: bool = False   # keep every checkpoint's bundle in OUT/snapshots/step-N
    like: str | None = None   # train for this bundle (its normalisers and knowledge base)
    # CTM distillation only
    teacher: str | None = None          # bundle directory holding the EDM teacher
    teacher_policy: str | None = None   # its policy name, when it holds several
    ctm_bins: int = Field(40, ge=2)     # the teacher's Karras grid the sigmas are drawn on
    ctm_dsm_weight: float = Field(1.0, ge=0)

    @model_validator(mode="after")
    def _teacher_iff_ctm(self):
        if (self.model == "ctm") != (self.teacher is not None):
            raise ValueError("--teacher is required for --model ctm and only valid with it")
        if self.teacher is not None and self.like not in (None, self.teacher):
            raise ValueError("a CTM student is trained like its teacher's bundle: drop --like")
        return self


def lr_at(cfg: TrainConfig, step: int) -> float:
    """Linear warm-up, then cosine decay to 0 at cfg.steps."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    progress = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def ema_decay(cfg: TrainConfig, step: int) -> float:
    """Diffusion Policy's EMA warm-up: 1 - (1 + step)^-power, capped at ema_max."""
    if step <= 0:
        return 0.0
    return min(cfg.ema_max, 1 - (1 + step) ** -cfg.ema_power)


def make_noise_model(kind: str):
    return VPNoiseModel(VPConfig()) if kind == "ddpm" else VENoiseModel(VEConfig())


def load_teacher(cfg: TrainConfig):
    """The EDM policy a CTM student distils (the data was made to fit its bundle: for_bundle)."""
    from .bundle import load_bundle
    bundle = load_bundle(cfg.teacher)
    names = sorted(bundle.policies)
    name = cfg.teacher_policy or (names[0] if len(names) == 1 else None)
    if name not in bundle.policies:
        raise ValueError(f"{cfg.teacher} holds {names}: choose the teacher with --teacher-policy")
    teacher = bundle.policies[name]
    if teacher.noise_model.kind != "ve":
        raise ValueError(f"the teacher must be an EDM (VE) policy; {name!r} is "
                         f"{teacher.noise_model.kind.upper()}")
    for p in teacher.net.parameters():
        p.requires_grad_(False)
    return teacher


MINMAX_SLACK = 0.25   # how far past [-1, 1] a bundle's min-max normalisers may map --data


def for_bundle(data: TrainingData, path: str | Path) -> TrainingData:
    """`data` with the normalisers, quaternion references and knowledge base of the bundle at
    `path`, checked to fit it (see the module docstring, --like)."""
    path = Path(path)
    m = read_manifest(path)
    verify_files(path, m)
    for field, ours in (("observation", data.observation), ("action_dim", data.action_dim),
                        ("horizons", data.horizons), ("data", data.data)):
        if getattr(m, field) != ours:
            raise ValueError(f"{path} has {field} {getattr(m, field)}, but {data.info['path']} "
                             f"gives {ours}: not data for that bundle")
    kb = KnowledgeBase.load(path / KB_DIR) if m.has_kb else None
    adopted = replace(data, obs_norm=Normalizer.from_dict(m.normalizers["obs"]),
                      action_norm=Normalizer.from_dict(m.normalizers["action"]),
                      embed=kb.embed if kb is not None else data.embed, quat=manifest_quat(m),
                      kb=kb, info={**data.info, "task": m.task})
    obs, actions = adopted.normalized_windows("train")
    for what, mode, x in (("observations", m.data.obs_normalization, obs),
                          ("actions", m.data.action_normalization, actions)):
        worst = float(np.abs(x).max())
        if mode == "minmax" and worst > 1 + MINMAX_SLACK:
            raise ValueError(f"{data.info['path']}: its {what} reach {worst:.2f} under the "
                             f"min-max normaliser of {path} (at most {1 + MINMAX_SLACK}): not "
                             "data of that bundle's task")
    return adopted


class Trainer:
    def __init__(self, cfg: TrainConfig, data: TrainingData):
        self.cfg, self.data = cfg, data
        self.out = Path(cfg.out)
        self.device = torch.device(("cuda" if torch.cuda.is_available() else "cpu")
                                   if cfg.device == "auto" else cfg.device)
        torch.manual_seed(cfg.seed)
        cond_dim = data.observation.dim * cfg.n_obs_steps
        if cfg.model == "ctm":
            teacher = load_teacher(cfg)
            ve = {k: v for k, v in asdict(teacher.noise_model.cfg).items()
                  if k not in ("default_sampler", "default_steps", "max_steps")}
            self.noise_model = CTMNoiseModel(CTMConfig(**ve))
            self.net_cfg = replace(teacher.spec.unet_config(), target_step=True)
            self.preset = teacher.spec.preset
            self.net = ConditionalUnet1D(self.net_cfg).to(self.device)
            missing, unexpected = self.net.load_state_dict(teacher.net.state_dict(), strict=False)
            assert not unexpected and all(k.startswith("target_encoder.") for k in missing)
        else:
            self.noise_model = make_noise_model(cfg.model)
            self.net_cfg = preset_config(cfg.preset, data.action_dim, cond_dim)
            self.preset = cfg.preset
            self.net = ConditionalUnet1D(self.net_cfg).to(self.device)
        self.ema = {k: v.detach().clone() for k, v in self.net.state_dict().items()}
        self.ema_net = ConditionalUnet1D(self.net_cfg).to(self.device).eval().requires_grad_(False)
        if cfg.model == "ctm":
            # the target network of the consistency loss is the EMA student
            self.objective = CTMObjective(self.noise_model, teacher.noise_model,
                                          teacher.net.to(self.device), self.ema_net,
                                          bins=cfg.ctm_bins, dsm_weight=cfg.ctm_dsm_weight)
        else:
            self.objective = self.noise_model.loss
        self.opt = torch.optim.AdamW(self.net.parameters(), lr=cfg.lr, betas=cfg.betas,
                                     weight_decay=cfg.weight_decay)
        obs, act = data.normalized_windows("train")
        self.cond = torch.as_tensor(obs.reshape(len(obs), -1), device=self.device)
        self.actions = torch.as_tensor(act, device=self.device)
        self.val = None
        if data.valid is not None:
            vobs, vact = data.normalized_windows("valid")
            g = torch.Generator().manual_seed(1234)
            idx = torch.randperm(len(vobs), generator=g)[:cfg.val_windows]
            self.val = (torch.as_tensor(vobs.reshape(len(vobs), -1)[idx.numpy()],
                                        device=self.device),
                        torch.as_tensor(vact[idx.numpy()], device=self.device))
        self.batch_rng = torch.Generator().manual_seed(cfg.seed + 1)
        self.noise_rng = torch.Generator(device=self.device).manual_seed(cfg.seed + 2)
        self.step = 0

    # -- one step -----------------------------------------------------------------------------
    def train_step(self) -> float:
        cfg = self.cfg
        idx = torch.randint(len(self.actions), (cfg.batch_size,), generator=self.batch_rng)
        idx = idx.to(self.device)
        for group in self.opt.param_groups:
            group["lr"] = lr_at(cfg, self.step)
        if self.cfg.model == "ctm":
            self.ema_net.load_state_dict(self.ema)
        loss = self.objective(self.net, self.actions[idx], self.cond[idx], self.noise_rng)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.step += 1
        self._update_ema()
        return loss.item()

    @torch.no_grad()
    def _update_ema(self) -> None:
        decay = ema_decay(self.cfg, self.step)
        for k, v in self.net.state_dict().items():
            if v.dtype.is_floating_point:
                self.ema[k].mul_(decay).add_(v.detach(), alpha=1 - decay)
            else:
                self.ema[k].copy_(v)

    @torch.no_grad()
    def validation_loss(self) -> float | None:
        if self.val is None:
            return None
        self.ema_net.load_state_dict(self.ema)
        g = torch.Generator(device=self.device).manual_seed(99)
        cond, act = self.val
        losses = [float(self.noise_model.loss(self.ema_net, act[i:i + 512], cond[i:i + 512], g))
                  * len(act[i:i + 512]) for i in range(0, len(act), 512)]
        return sum(losses) / len(act)

    # -- persistence --------------------------------------------------------------------------
    def save_checkpoint(self, extra: dict) -> None:
        ckpt = self.out / "checkpoint"
        tmp = Path(tempfile.mkdtemp(prefix=".checkpoint.", dir=self.out))
        save_file({k: v.contiguous() for k, v in self.net.state_dict().items()},
                  str(tmp / "model.safetensors"))
        save_file({k: v.contiguous() for k, v in self.ema.items()}, str(tmp / "ema.safetensors"))
        opt_tensors, opt_meta = _flatten_optimizer(self.opt)
        save_file(opt_tensors, str(tmp / "optimizer.safetensors"))
        save_file({"batch": self.batch_rng.get_state(), "noise": self.noise_rng.get_state().cpu()},
                  str(tmp / "rng.safetensors"))
        (tmp / "state.json").write_text(json.dumps({"step": self.step, "optimizer": opt_meta,
                                                    **extra}, indent=1))
        old = self.out / ".checkpoint.old"
        shutil.rmtree(old, ignore_errors=True)
        if ckpt.exists():
            os.replace(ckpt, old)
        os.replace(tmp, ckpt)
        shutil.rmtree(old, ignore_errors=True)

    def load_checkpoint(self) -> dict:
        ckpt = self.out / "checkpoint"
        state = json.loads((ckpt / "state.json").read_text())
        self.net.load_state_dict(load_file(str(ckpt / "model.safetensors"),
                                           device=str(self.device)))
        self.ema = load_file(str(ckpt / "ema.safetensors"), device=str(self.device))
        _restore_optimizer(self.opt, load_file(str(ckpt / "optimizer.safetensors")),
                           state["optimizer"])
        rng = load_file(str(ckpt / "rng.safetensors"))
        self.batch_rng.set_state(rng["batch"])
        self.noise_rng.set_state(rng["noise"].to(self.noise_rng.device)
                                 if self.device.type != "cuda" else rng["noise"])
        self.step = int(state["step"])
        return state

    def export_bundle(self, losses: dict) -> Path:
        cfg = self.cfg
        defaults = SamplingRequest(sampler=self.noise_model.cfg.default_sampler,
                                   num_steps=self.noise_model.cfg.default_steps,
                                   leap_ratio=0.0 if cfg.model == "ctm" else 0.75)
        spec = PolicySpec(
            name=cfg.model, preset=self.preset, network=self.net_cfg.to_dict(),
            noise=self.noise_model.to_dict(), defaults=defaults,
            weights=f"{cfg.model}.safetensors",
            provenance={"training_steps": self.step, "seed": cfg.seed,
                        "dataset_fingerprint": self.data.info["fingerprint"],
                        "parameters": count_parameters(self.net),
                        "train_config": cfg.model_dump(), **losses})
        return save_bundle(
            self.out / "bundle", task=_task_name(self.data), observation=self.data.observation,
            action_dim=self.data.action_dim, horizons=self.data.horizons, data=self.data.data,
            obs_norm=self.data.obs_norm, action_norm=self.data.action_norm,
            policies=[(spec, self.ema)], quat=self.data.quat,
            kb=self.data.knowledge_base(index_factory=cfg.kb_index,
                                        search_params=cfg.kb_search_params),
            dataset=self.data.info)


def _task_name(data: TrainingData) -> str:
    return data.info.get("task") or Path(data.info["path"]).stem


def _flatten_optimizer(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        for name, value in st.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{pid}.{name}"] = value.detach().cpu().contiguous()
            else:
                scalars[f"{pid}.{name}"] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _restore_optimizer(opt: torch.optim.Optimizer, tensors: dict, meta: dict) -> None:
    state: dict[int, dict] = {}
    for key, value in [*tensors.items(), *meta["scalars"].items()]:
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = value
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True,
          stop_at_step: int | None = None, time_limit_s: float | None = None) -> Path:
    """Train (or resume) until cfg.steps; `stop_at_step` / `time_limit_s` end this run early
    with a checkpoint, for a later `resume`."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    data = load_training_data(cfg.data, Horizons(n_obs_steps=cfg.n_obs_steps, horizon=cfg.horizon,
                                                 n_action_steps=cfg.n_action_steps),
                              obs_keys=cfg.obs_keys)
    if cfg.teacher or cfg.like:
        data = for_bundle(data, cfg.teacher or cfg.like)
    trainer = Trainer(cfg, data)
    state = {}
    if resume and (out / "checkpoint" / "state.json").exists():
        state = trainer.load_checkpoint()
    (out / "config.json").write_text(cfg.model_dump_json(indent=1))
    log = open(out / "log.jsonl", "a")
    bar = tqdm(total=cfg.steps, initial=trainer.step, disable=not progress, dynamic_ncols=True,
               desc=f"{cfg.model}/{cfg.preset}", unit="step")
    running, val, t_last, s_last = (state.get("loss"), state.get("val_loss"),
                                    time.perf_counter(), trainer.step)
    elapsed = float(state.get("elapsed_s", 0.0))
    t_start = time.perf_counter()
    last = min(cfg.steps, stop_at_step or cfg.steps)

    def checkpoint() -> None:
        extra = {"loss": running, "val_loss": val,
                 "elapsed_s": elapsed + time.perf_counter() - t_start}
        trainer.save_checkpoint(extra)
        bundle = trainer.export_bundle({"final_loss": running, "final_val_loss": val,
                                        "training_time_s": extra["elapsed_s"]})
        if cfg.snapshots:   # for success-against-training-time curves
            snap = out / "snapshots" / f"step-{trainer.step}"
            shutil.rmtree(snap, ignore_errors=True)
            shutil.copytree(bundle, snap)

    out_of_time = False
    try:
        while trainer.step < last:
            if time_limit_s is not None and time.perf_counter() - t_start > time_limit_s:
                out_of_time = True
                break
            loss = trainer.train_step()
            running = loss if running is None else 0.98 * running + 0.02 * loss
            bar.update(1)
            s = trainer.step
            if s % cfg.val_every == 0 or s == cfg.steps:
                val = trainer.validation_loss()
            if s % cfg.log_every == 0 or s == cfg.steps:
                now = time.perf_counter()
                rate = (s - s_last) / (now - t_last)
                t_last, s_last = now, s
                rec = {"step": s, "loss": running, "val_loss": val, "lr": lr_at(cfg, s - 1),
                       "steps_per_s": rate, "elapsed_s": elapsed + now - t_start}
                log.write(json.dumps(rec) + "\n")
                log.flush()
                bar.set_postfix(loss=f"{running:.4f}", val=f"{val:.4f}" if val else "-",
                                sps=f"{rate:.2f}")
            if s % cfg.ckpt_every == 0 or s == last:
                checkpoint()
        if out_of_time and trainer.step % cfg.ckpt_every:
            checkpoint()
    finally:
        bar.close()
        log.close()
    return out / "bundle"


# What a resumed run may change: the schedule's length and the bookkeeping, never the data,
# model or optimiser settings it was started with.
RESUME_OVERRIDES = ("steps", "snapshots", "threads", "ckpt_every", "val_every", "log_every")


def resume_config(saved: dict, given: dict) -> TrainConfig:
    """The config a resumed run continues with: the saved one, with the RESUME_OVERRIDES
    among `given` applied; any other given flag that differs from the saved value is refused
    (it would silently be ignored, or silently change the experiment)."""
    changed = {k: (saved.get(k), v) for k, v in given.items()
               if k not in RESUME_OVERRIDES and _norm(saved.get(k)) != _norm(v)}
    if changed:
        lines = ", ".join(f"--{k.replace('_', '-')} {new!r} (the run has {old!r})"
                          for k, (old, new) in changed.items())
        raise ConfigError(f"--resume continues the run's recorded settings; these flags "
                          f"differ: {lines}. Only {', '.join(RESUME_OVERRIDES)} may change on "
                          f"a resume; start a new --out for other settings")
    return TrainConfig(**{**saved, **{k: v for k, v in given.items() if k in RESUME_OVERRIDES}})


def _norm(v):
    return list(v) if isinstance(v, tuple) else v


@cli("python -m ragdp.train", needs=("policy",))
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m ragdp.train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--model", choices=["ddpm", "edm", "ctm"], required=True)
    ap.add_argument("--preset", default=None, help="network size preset (default cpu)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--resume", action="store_true",
                    help="continue from OUT/checkpoint (its config wins, except the flags in "
                         "RESUME_OVERRIDES: --steps, --snapshots, --threads, --ckpt-every, "
                         "--val-every, --log-every)")
    for name, field in TrainConfig.model_fields.items():
        flag = f"--{name.replace('_', '-')}"
        if name in ("data", "model", "preset", "out"):
            continue
        if field.annotation is bool:
            ap.add_argument(flag, action="store_const", const=True, default=None)
        elif field.annotation in (int, float, str, int | None, str | None):
            kind = {float: float, int: int, int | None: int}.get(field.annotation, str)
            ap.add_argument(flag, type=kind, default=None)
    ap.add_argument("--obs-keys", nargs="+", default=None)
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--stop-at-step", type=int, default=None,
                    help="end this run at that step with a checkpoint (resume later)")
    ap.add_argument("--time-limit", type=float, default=None,
                    help="end this run after that many seconds with a checkpoint")
    args = ap.parse_args(argv)
    given = {k: v for k, v in vars(args).items()
             if v is not None and k in TrainConfig.model_fields}
    out = Path(args.out)
    try:
        if args.resume and (out / "config.json").exists():
            cfg = resume_config(json.loads((out / "config.json").read_text()), given)
        else:
            cfg = TrainConfig(**given)
    except ValidationError as e:
        raise ConfigError(f"invalid training settings: {e}") from None
    print(f"training {cfg.model} ({cfg.preset}) on {cfg.data} -> {cfg.out}", file=sys.stderr)
    bundle = train(cfg, resume=args.resume, progress=not args.no_progress,
                   stop_at_step=args.stop_at_step, time_limit_s=args.time_limit)
    print(f"bundle: {bundle}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
