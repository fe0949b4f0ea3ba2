"""Growing a served bundle's knowledge base while serving (`POST /v1/admin/knowledge-base`).

The work runs in a child process (`service.kb_worker`, at a lower CPU priority): it decodes
and checks the body, cuts and keys the demonstrations, builds the new index and rewrites the
bundle on disk (atomically: ragdp.kb.grow). The server then loads the new knowledge base back
in a thread, in pieces that leave the GIL to /act (file reads, FAISS), and only then do the
bundle's policies switch to it, between two batches (a batch running finishes on the old one).
One call runs at a time and one more may wait (each holds its body, at most
RAGDP_MAX_ADMIN_BODY_BYTES); more are refused at once (503, retryable) before their body is
read. The policies' fingerprints change with the knowledge base and are reported.
Authenticated by the admin key (RAGDP_ADMIN_KEY), apart from the API key: without one, admin
calls are off.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import sys
import time
from pathlib import Path

from ragdp.bundle import policy_fingerprint, read_manifest
from ragdp.digest import KB_DIR
from ragdp.kb.grow import kb_files
from ragdp.kb.store import KnowledgeBase
from ragdp_wire.contract import KnowledgeBaseUpdate

from .errors import Code, ServiceError
from .registry import Entry, Registry

log = logging.getLogger("service.admin")

MAX_CALLS = 2                 # running + waiting admin calls; more are refused at once
WORKER_TIMEOUT_S = 1800.0     # a child that has not answered by then is killed
# the child: lower priority first, then its imports (torch among them)
_LAUNCH = "import os, sys; os.nice(int(sys.argv[1])); from service.kb_worker import main; " \
          "sys.exit(main(sys.argv[2:]))"


class KnowledgeBaseAdmin:
    def __init__(self, registry: Registry, nice: int = 10):
        self.registry, self.nice = registry, nice
        self._lock = asyncio.Lock()
        self._calls = 0
        self._loaded: dict[str, dict[str, str]] = {}   # bundle -> the kb files being served
        self.refuse: str | None = None      # why this server takes no admin calls, if it does not

    @property
    def full(self) -> bool:
        """As many admin calls as allowed are running or waiting."""
        return self._calls >= MAX_CALLS

    def remember(self, entries: list[Entry]) -> None:
        """Record the knowledge base files each bundle was loaded with."""
        for e in entries:
            key = str(e.bundle)
            if key not in self._loaded and e.policy.kb is not None:
                self._loaded[key] = kb_files(read_manifest(e.bundle))

    def _job(self) -> dict:
        entries = self.registry.entries()
        default = self.registry.default()
        return {"served": {e.name: str(e.bundle) for e in entries if e.policy.kb is not None},
                "default": default.name if default is not None and default.policy.kb is not None
                else None, "loaded": self._loaded}

    async def add(self, body: bytes) -> KnowledgeBaseUpdate:
        """Add the demonstrations of an admin call's body (its raw JSON)."""
        if self.refuse:
            raise ServiceError(Code.CONFLICT, self.refuse)
        if self.full:
            raise busy()
        self._calls += 1
        try:
            async with self._lock:
                t = time.perf_counter()
                out = await run_worker(body, self._job(), self.nice)
                del body
                bundle = out["bundle"]
                new, manifest = await asyncio.to_thread(_reload, Path(bundle), out["kb_files"])
                self._loaded[bundle] = kb_files(manifest)
                specs = {s.name: s for s in manifest.policies}
                fingerprints = {}
                for e in self.registry.entries():
                    if str(e.bundle) == bundle and e.policy.name in specs:
                        fp = policy_fingerprint(manifest, specs[e.policy.name])
                        e.policy.swap_knowledge_base(new, fp)
                        fingerprints[e.name] = fp
                ms = (time.perf_counter() - t) * 1e3
                log.info("knowledge base of %s: %d -> %d entries (%d demonstrations, index %s) "
                         "in %.0f ms", bundle, out["entries_before"], out["entries"],
                         out["demonstrations_added"], new.index_factory, ms)
                return KnowledgeBaseUpdate(
                    bundle=bundle, demonstrations_added=out["demonstrations_added"],
                    entries_before=out["entries_before"], entries=out["entries"],
                    fingerprints=fingerprints, ms=ms)
        finally:
            self._calls -= 1


def busy() -> ServiceError:
    return ServiceError(Code.RESOURCE_EXHAUSTED, "a knowledge-base update is running and another "
                        "is waiting: retry when they end")


def _reload(bundle: Path, files: dict[str, str]) -> tuple[KnowledgeBase, object]:
    """The bundle's new knowledge base (as the child wrote it) and manifest."""
    manifest = read_manifest(bundle)
    if kb_files(manifest) != files:
        raise ServiceError(Code.CONFLICT, f"{bundle}: changed on disk during the update: "
                           "reload it")
    return KnowledgeBase.load(bundle / KB_DIR), manifest


async def run_worker(body: bytes, job: dict, nice: int) -> dict:
    """Run service.kb_worker on `body`; its answer, or its error as a ServiceError."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-c", _LAUNCH, str(nice), json.dumps(job),
        stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE, env=env, cwd=Path(__file__).resolve().parents[1])
    try:
        out, err = await asyncio.wait_for(proc.communicate(body), WORKER_TIMEOUT_S)
    except BaseException:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        raise
    try:
        answer = json.loads(out) if proc.returncode == 0 else None
    except ValueError:
        answer = None
    if not isinstance(answer, dict):
        log.error("knowledge-base worker failed (exit %s): %s", proc.returncode,
                  err.decode(errors="replace")[-2000:])
        raise ServiceError(Code.INTERNAL, f"the knowledge-base update failed inside the server "
                           f"(worker exit {proc.returncode}); nothing was changed")
    if "error" in answer:
        code = Code.from_label(answer["error"].get("code")) or Code.INTERNAL
        raise ServiceError(code, str(answer["error"].get("detail", "")))
    return answer
