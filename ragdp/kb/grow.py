"""Adding demonstrations to a bundle's knowledge base, offline (`python -m ragdp.kb build
--extend`) or while a server runs (its admin call, service/admin.py).

The new entries are cut, canonicalised and normalised exactly as the training pipeline does
it and keyed with the bundle's own embedding statistics, so old and new keys are comparable;
the old entries are kept bit for bit. The bundle on disk is rewritten atomically (its weights
copied byte for byte) and its manifest records the source; the policies' fingerprints change
with the knowledge base files, so results recorded before and after never mix.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..bundle import BundleError, Manifest, manifest_quat, replace_knowledge_base
from ..dataset import DemoSet
from ..digest import KB_DIR
from ..errors import ConfigError
from ..normalize import Normalizer
from .store import KnowledgeBase, auto_index, embed_windows


class DemoNameTaken(ConfigError):
    """A demonstration's name is already in the knowledge base (added before?)."""


def _named(what: str) -> Callable[[int, str], str]:
    return lambda i, name: f"{what}: {name!r}"


def check_demos(demos: DemoSet, manifest: Manifest, what: str = "demonstrations",
                error: type[Exception] | Callable[[str], Exception] = ConfigError,
                label: Callable[[int, str], str] | None = None) -> None:
    """The one check of demonstrations before they join a knowledge base (`grow_bundle`
    does not check them again): at least one; unique names; every demo with the bundle's
    observation and action widths, finite values, as many actions as observations and enough
    steps for one window. `label(i, name)` names the i-th demo in a message (default
    "WHAT: 'name'")."""
    label = label or _named(what)
    obs_dim, A = sum(manifest.observation.dims.values()), manifest.action_dim
    shortest = manifest.horizons.window.min_length
    if not len(demos):
        raise error(f"{what}: no demonstrations")
    repeated = sorted(n for n, count in Counter(demos.names).items() if count > 1)
    if repeated:
        raise error(f"{what}: names must be unique; repeated: {repeated[:5]}")
    for i, (name, o, a) in enumerate(zip(demos.names, demos.obs, demos.actions)):
        where = label(i, name)
        if o.ndim != 2 or o.shape[1] != obs_dim:
            raise error(f"{where} has observations of shape {o.shape}, the bundle's are "
                        f"(steps, {obs_dim}) (keys {manifest.observation.keys})")
        if a.ndim != 2 or a.shape[1] != A:
            raise error(f"{where} has actions of shape {a.shape}, the bundle's are "
                        f"(steps, {A})")
        if len(o) != len(a) or len(o) < shortest:
            raise error(f"{where} has {len(o)} observations and {len(a)} actions; they must "
                        f"be equal and at least {shortest} (a window's worth)")
        if not (np.isfinite(o).all() and np.isfinite(a).all()):
            raise error(f"{where} holds NaN or infinity")


def demo_entries(demos: DemoSet, manifest: Manifest, embed: Normalizer
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(keys, normalised action chunks, (demo, step) origins) of every window of `demos`."""
    quat = manifest_quat(manifest)
    obs = [quat.apply(o) for o in demos.obs] if quat is not None else demos.obs
    w = DemoSet(demos.names, obs, demos.actions).windows(manifest.horizons)
    action_norm = Normalizer.from_dict(manifest.normalizers["action"])
    return (embed_windows(embed, w.obs), action_norm.normalize(w.actions).astype(np.float32),
            np.stack([w.demo, w.step], axis=1))


def extended(kb: KnowledgeBase, demos: DemoSet, manifest: Manifest) -> KnowledgeBase:
    """A new knowledge base: `kb`'s entries followed by those of `demos`. An exact index
    becomes an approximate one once the keys pass APPROX_MIN_FLOATS (`auto_index`)."""
    keys, values, origins = demo_entries(demos, manifest, kb.embed)
    factory, params = auto_index(len(kb) + len(keys), kb.keys.shape[1], kb.index_factory,
                                 kb.search_params)
    return KnowledgeBase(np.concatenate([kb.keys, keys]), np.concatenate([kb.values, values]),
                         np.concatenate([kb.origins, origins + np.array([len(kb.demo_names), 0])]),
                         kb.embed, kb.n_obs_steps, kb.demo_names + list(demos.names),
                         index_factory=factory, search_params=params)


def kb_files(manifest: Manifest) -> dict[str, str]:
    """The knowledge base's files in a manifest, with their sha256."""
    return {k: v for k, v in manifest.files.items() if k.startswith(f"{KB_DIR}/")}


def check_loaded(bundle: str | Path, manifest: Manifest, loaded: dict[str, str] | None) -> None:
    """`loaded`: the knowledge base files a caller (a server) loaded; BundleError when the
    bundle's manifest holds others (it was rebuilt since), so that nothing is overwritten."""
    if loaded is not None and kb_files(manifest) != loaded:
        raise BundleError(f"{bundle}: its knowledge base on disk is not the one loaded (it was "
                          "rebuilt since): reload it before adding to it")


def grow_bundle(bundle: str | Path, manifest: Manifest, kb: KnowledgeBase, demos: DemoSet,
                source: dict) -> tuple[KnowledgeBase, Manifest]:
    """Add `demos` to `kb` and write the bundle with the result. `manifest` is the bundle's as
    the caller read it (once: nothing here reads it again), `kb` its knowledge base, `demos`
    already checked against it (`check_demos`). The bundle is rewritten only if its files on
    disk still match `manifest` (`replace_knowledge_base` verifies them). Returns the new
    knowledge base and the bundle's new manifest."""
    taken = set(kb.demo_names) & set(demos.names)
    if taken:
        raise DemoNameTaken(f"demo names must be new: {sorted(taken)[:5]} already in the "
                            "knowledge base (added before?)")
    new = extended(kb, demos, manifest)
    windows = len(new) - len(kb)
    after = replace_knowledge_base(bundle, new, {**source, "demos": len(demos),
                                                 "entries": windows, "mode": "extend"},
                                   manifest)
    return new, after
