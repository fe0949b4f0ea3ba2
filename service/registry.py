"""The loaded policies, by serving name ("<task>-<policy>" or "<NAME>-<policy>")."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ragdp.bundle import MANIFEST, BundleError, load_bundle, read_manifest
from ragdp.policy import Policy

from .config import DEFAULT_BUNDLE, BundleRef

log = logging.getLogger("service.registry")


@dataclass
class Entry:
    name: str
    policy: Policy
    bundle: Path

    def describe(self) -> dict:
        return {**self.policy.describe(), "name": self.name, "policy": self.policy.name,
                "bundle": str(self.bundle)}


# A loader returns the entries to serve; the default reads bundles from disk. Tests pass their
# own (e.g. one that blocks) to exercise readiness.
Loader = Callable[[], list[Entry]]


def check_bundles(refs: list[BundleRef]) -> None:
    """Fail fast, before any port is opened, when a bundle is missing or not a bundle."""
    for ref in refs:
        if not (ref.path / MANIFEST).is_file():
            hint = ""
            if ref.path.resolve() == DEFAULT_BUNDLE.resolve():
                hint = (" (the shipped default bundle; train it with `python -m ragdp.train` "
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
            entries.append(Entry(name, policy, ref.path))
        log.info("loaded %s (%s) in %.2f s", ref.path, ", ".join(bundle.policies),
                 time.perf_counter() - t)
    return entries


def bundle_loader(refs: list[BundleRef], device: str = "cpu") -> Loader:
    return lambda: load_entries(refs, device)


def warm_up(entry: Entry) -> float:
    """One act with the policy's default plan (first-call allocations, FAISS, torch kernels).
    Returns its time in ms."""
    p = entry.policy
    obs = np.zeros((1, p.horizons.n_obs_steps, p.observation.dim), np.float32)
    t = time.perf_counter()
    p.act(obs, p.plan(), [0])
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

    def lookup(self, name: str | None) -> Entry | None:
        """The named entry; with no name, the only one (None when ambiguous or unknown)."""
        if not name:
            return next(iter(self._entries.values())) if len(self._entries) == 1 else None
        return self._entries.get(name)
