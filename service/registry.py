"""The loaded policies, by serving name ("<task>-<policy>" or "<NAME>-<policy>")."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ragdp.bundle import BundleError, load_bundle, read_manifest
from ragdp.digest import MANIFEST
from ragdp.policy import Policy
from ragdp.sampling import SamplingError
from ragdp_wire.contract import PolicyInfo, SamplerDefaults

from .config import DEFAULT_BUNDLES, BundleRef

log = logging.getLogger("service.registry")


@dataclass
class Entry:
    name: str
    policy: Policy
    bundle: Path
    is_default: bool = False      # its bundle's default policy
    # what runs its network (the listing's `engine`): "eager" until the service says
    # otherwise; "building" -> "ready" | "failed" | "stopped" by service/engines.py
    engine: str = "eager"

    def describe(self, max_nfe: int) -> PolicyInfo:
        d = self.policy.describe()
        return PolicyInfo(**{**d, "defaults": SamplerDefaults(**d["defaults"]),
                             "sampler_defaults": {k: SamplerDefaults(**v) for k, v in
                                                  d["sampler_defaults"].items()}},
                          name=self.name, bundle=str(self.bundle), is_default=self.is_default,
                          max_nfe=max_nfe, engine=self.engine)


# A loader returns the entries to serve; the default reads bundles from disk. Tests pass their
# own (e.g. one that blocks) to exercise readiness.
Loader = Callable[[], list[Entry]]


def check_bundles(refs: list[BundleRef]) -> None:
    """Fail fast, before any port is opened, when a bundle is missing or not a bundle."""
    for ref in refs:
        if not (ref.path / MANIFEST).is_file():
            hint = ""
            if ref.path.resolve() in {p.resolve() for p in DEFAULT_BUNDLES}:
                hint = (" (a shipped default bundle; train it with `python -m ragdp.train` "
                        "or name one with --bundle DIR / RAGDP_BUNDLES)")
            raise BundleError(f"no policy bundle at {ref.path}: {MANIFEST} is missing{hint}")
        read_manifest(ref.path)


def load_entries(refs: list[BundleRef], device: str = "cpu") -> list[Entry]:
    entries: list[Entry] = []
    seen: dict[str, Path] = {}
    for ref in refs:
        t = time.perf_counter()
        bundle = load_bundle(ref.path, device=device)
        prefix = ref.name or bundle.manifest.task
        for pname, policy in bundle.policies.items():
            name = f"{prefix}-{pname}"
            if name in seen:
                raise BundleError(f"policy name {name!r} from {ref.path} is already taken by "
                                  f"{seen[name]}; name the bundle: --bundle OTHER={ref.path}")
            seen[name] = ref.path
            entries.append(Entry(name, policy, ref.path, pname == bundle.manifest.default))
        log.info("loaded %s (%s) in %.2f s", ref.path, ", ".join(bundle.policies),
                 time.perf_counter() - t)
    return entries


def bundle_loader(refs: list[BundleRef], device: str = "cpu") -> Loader:
    return lambda: load_entries(refs, device)


def warm_up(entry: Entry) -> float:
    """One act with the policy's default sampler at 2 steps (first-call allocations, FAISS,
    torch kernels: the default plan's own length adds nothing but time, 1.3 s for DDPM's 100
    steps at every start). Returns its time in ms."""
    p = entry.policy
    obs = np.zeros((1, p.horizons.n_obs_steps, p.observation.dim), np.float32)
    images = {k: np.zeros((1, p.horizons.n_obs_steps, *s.shape), np.uint8)
              for k, s in p.images.items()} or None
    plan = p.plan()
    if plan.num_steps > 2:
        try:
            plan = p.plan(sampler=plan.sampler, num_steps=2)
        except SamplingError:
            pass
    t = time.perf_counter()
    p.act(obs, plan, [0], images=images)
    return (time.perf_counter() - t) * 1e3


class Registry:
    def __init__(self) -> None:
        self._entries: dict[str, Entry] = {}

    def add(self, entries: list[Entry]) -> None:
        for e in entries:
            self._entries[e.name] = e

    def __len__(self) -> int:
        return len(self._entries)

    def names(self) -> list[str]:
        return list(self._entries)

    def entries(self) -> list[Entry]:
        return list(self._entries.values())

    def default(self) -> Entry | None:
        """The entry a request without a policy gets: the only one, else the first bundle's
        default policy (None when the first bundle declares none)."""
        entries = list(self._entries.values())
        if len(entries) == 1:
            return entries[0]
        first = entries[0].bundle if entries else None
        return next((e for e in entries if e.bundle == first and e.is_default), None)

    def lookup(self, name: str | None) -> Entry | None:
        """The named entry, or with no name the default one (None when unknown)."""
        if name is None:
            return self.default()
        return self._entries.get(name)
