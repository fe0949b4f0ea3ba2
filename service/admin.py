"""Growing a served bundle's knowledge base while serving (`POST /v1/admin/knowledge-base`).

The new index is built off the event loop while the old one keeps serving; the bundle is
rewritten on disk first (atomically: ragdp.kb.grow), and only then do its policies switch to the
new index, between two batches (a batch running finishes on the old one). Calls are serialised;
the policies' fingerprints change with the knowledge base and are reported. Authenticated by
the admin key (RAGDP_ADMIN_KEY), apart from the API key: without one, admin calls are off.
"""

from __future__ import annotations

import asyncio
import logging
import time

import numpy as np

from proto.contract import AddDemonstrations, KnowledgeBaseUpdate
from ragdp.bundle import BundleError, policy_fingerprint, read_manifest
from ragdp.dataset import DemoSet
from ragdp.errors import ConfigError
from ragdp.kb.grow import DemoNameTaken, check_demos, grow_bundle, kb_files

from .errors import Code, ServiceError, invalid
from .registry import Entry, Registry

log = logging.getLogger("service.admin")

MAX_DEMONSTRATIONS = 10_000       # per call
MAX_STEPS = 100_000               # per demonstration


def demo_set(body: AddDemonstrations, entry: Entry) -> DemoSet:
    """The request's demonstrations as arrays in the policy's observation key order."""
    p = entry.policy
    keys, dims = list(p.observation.keys), p.observation.dims
    manifest = read_manifest(entry.bundle)
    if not body.demonstrations:
        raise invalid("demonstrations: at least one")
    if len(body.demonstrations) > MAX_DEMONSTRATIONS:
        raise invalid(f"demonstrations: at most {MAX_DEMONSTRATIONS} per call, got "
                      f"{len(body.demonstrations)}")
    names, obs, actions = [], [], []
    for i, d in enumerate(body.demonstrations):
        where = f"demonstrations[{i}] ({d.name!r})"
        if set(d.observation) != set(keys):
            raise invalid(f"{where}.observation: keys {sorted(d.observation)}, the policy "
                          f"observes {keys}")
        parts = []
        for k in keys:
            a = np.asarray(d.observation[k], dtype=np.float32)
            if a.ndim != 2 or a.shape[1] != dims[k]:
                raise invalid(f"{where}.observation[{k!r}]: rows of {dims[k]} values, got "
                              f"shape {a.shape}")
            parts.append(a)
        if len({len(a) for a in parts}) != 1:
            raise invalid(f"{where}.observation: keys have different step counts "
                          f"{[len(a) for a in parts]}")
        o = np.concatenate(parts, axis=1)
        a = np.asarray(d.actions, dtype=np.float32)
        if len(o) > MAX_STEPS:
            raise invalid(f"{where}: {len(o)} steps, at most {MAX_STEPS}")
        check_demos(DemoSet([d.name], [o], [a]), manifest, what=where, error=invalid)
        names.append(d.name)
        obs.append(o)
        actions.append(a)
    if len(set(names)) != len(names):
        raise invalid("demonstrations: names must be unique within the call")
    return DemoSet(names, obs, actions)


class KnowledgeBaseAdmin:
    def __init__(self, registry: Registry):
        self.registry = registry
        self._lock = asyncio.Lock()
        self._loaded: dict[str, dict[str, str]] = {}   # bundle -> the kb files being served
        self.refuse: str | None = None      # why this server takes no admin calls, if it does not

    def remember(self, entries: list[Entry]) -> None:
        """Record the knowledge base files each bundle was loaded with."""
        for e in entries:
            key = str(e.bundle)
            if key not in self._loaded and e.policy.kb is not None:
                self._loaded[key] = kb_files(read_manifest(e.bundle))

    async def add(self, body: AddDemonstrations) -> KnowledgeBaseUpdate:
        if self.refuse:
            raise ServiceError(Code.CONFLICT, self.refuse)
        entry = self.registry.lookup(body.policy)
        bundles = {str(e.bundle): e for e in self.registry.entries()}
        if entry is None and body.policy is None and len(bundles) == 1:
            entry = next(iter(bundles.values()))          # one bundle: no choice to make
        if entry is None:
            raise invalid(f"policy: unknown {body.policy!r}; the server serves "
                          f"{self.registry.names()}" if body.policy else
                          "policy: required: the server serves several bundles and none is "
                          f"the default; name one of {self.registry.names()}")
        if entry.policy.kb is None:
            raise invalid(f"policy {entry.name!r} has no knowledge base to grow")
        demos = await asyncio.to_thread(demo_set, body, entry)    # large: off the event loop
        async with self._lock:
            t = time.perf_counter()
            kb = entry.policy.kb
            source = {"via": "admin", "source": body.source or "",
                      "names": demos.names[:20] + (["..."] if len(demos) > 20 else [])}
            key = str(entry.bundle)
            try:
                new, manifest = await asyncio.to_thread(grow_bundle, entry.bundle, kb, demos,
                                                        source, self._loaded.get(key))
            except (BundleError, DemoNameTaken, OSError) as e:
                raise ServiceError(Code.CONFLICT, f"{entry.bundle}: {e}") from None
            except ConfigError as e:
                raise invalid(str(e)) from None
            self._loaded[key] = kb_files(manifest)
            specs = {s.name: s for s in manifest.policies}
            fingerprints = {}
            for e in self.registry.entries():
                if e.bundle == entry.bundle and e.policy.name in specs:
                    fp = policy_fingerprint(manifest, specs[e.policy.name])
                    e.policy.swap_knowledge_base(new, fp)
                    fingerprints[e.name] = fp
            ms = (time.perf_counter() - t) * 1e3
            log.info("knowledge base of %s: %d -> %d entries (%d demonstrations) in %.0f ms",
                     entry.bundle, len(kb), len(new), len(demos), ms)
            return KnowledgeBaseUpdate(bundle=key, demonstrations_added=len(demos),
                                       entries_before=len(kb), entries=len(new),
                                       fingerprints=fingerprints, ms=ms)
