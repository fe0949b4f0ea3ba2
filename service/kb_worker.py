"""An admin knowledge-base call's work, in a child process of the server: decoding the body,
checking its demonstrations, cutting and keying them, building the new index and rewriting the
bundle (ragdp.kb.grow). The server only hands the body over and, once the bundle on disk holds
the new knowledge base, loads it back in pieces that leave the GIL to /act
(service/admin.py). So an add of any size neither stalls serving (in a thread of the server it
held the GIL for seconds: 23 answers in 5 s instead of ~500) nor keeps its memory: what the
decoding costs (several times the body) is the child's, returned when it exits.

    python -m service.kb_worker JOB < body.json > answer.json

JOB is JSON: {"served": {policy: bundle dir}, "default": policy or null, "loaded": {bundle dir:
{kb file: sha256}}} (the knowledge base files each bundle was loaded with: a bundle rebuilt on
disk since is not overwritten). The answer is one JSON object, {"bundle", "demonstrations_added",
"entries_before", "entries", "kb_files", "index"} or {"error": {"code", "detail"}}; the exit
status is 0 either way. Only JSON crosses (no pickle): the body is a client's.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from ragdp.bundle import BundleError, Manifest, read_manifest
from ragdp.dataset import DemoSet
from ragdp.digest import KB_DIR, DigestError
from ragdp.errors import ConfigError
from ragdp.kb.grow import DemoNameTaken, check_demos, check_loaded, grow_bundle, kb_files
from ragdp.kb.store import KnowledgeBase
from ragdp.threads import set_threads
from ragdp_wire.contract import Code

from .errors import ServiceError, bounded, invalid
from .schemas import AddDemonstrationsModel, validation_error

MAX_DEMONSTRATIONS = 10_000       # per call
MAX_STEPS = 100_000               # per demonstration
MAX_NAME = 256                    # characters of a demonstration's name


def demo_set(body, manifest: Manifest) -> DemoSet:
    """The body's demonstrations (AddDemonstrationsModel) as arrays in the bundle's observation
    key order, checked once (their JSON form here, then ragdp.kb.grow.check_demos); the body's
    lists are dropped as they are converted."""
    keys, dims = list(manifest.observation.keys), manifest.observation.dims
    demos = body.demonstrations
    if len(demos) > MAX_DEMONSTRATIONS:
        raise invalid(f"demonstrations: at most {MAX_DEMONSTRATIONS} per call, got {len(demos)}")
    names, obs, actions = [], [], []
    for i, d in enumerate(demos):
        where = _where(i, d.name)
        if not d.name.strip() or len(d.name) > MAX_NAME or not d.name.isprintable():
            raise invalid(f"{where}.name: 1 to {MAX_NAME} printable characters, not only "
                          "spaces")
        if set(d.observation) != set(keys):
            raise invalid(f"{where}.observation: keys {bounded(str(sorted(d.observation)), 300)}"
                          f", the policy observes {keys}")
        if len(d.actions) > MAX_STEPS:
            raise invalid(f"{where}: {len(d.actions)} steps, at most {MAX_STEPS}")
        parts = []
        for k in keys:
            try:
                a = np.asarray(d.observation[k], dtype=np.float32)
            except ValueError:
                raise invalid(f"{where}.observation[{k!r}]: rows of unequal length") from None
            if a.ndim != 2 or a.shape[1] != dims[k]:
                raise invalid(f"{where}.observation[{k!r}]: rows of {dims[k]} values, got "
                              f"shape {a.shape}")
            parts.append(a)
        if len({len(a) for a in parts}) != 1:
            raise invalid(f"{where}.observation: keys have different step counts "
                          f"{[len(a) for a in parts]}")
        try:
            a = np.asarray(d.actions, dtype=np.float32)
        except ValueError:
            raise invalid(f"{where}.actions: rows of unequal length") from None
        names.append(d.name)
        obs.append(np.concatenate(parts, axis=1))
        actions.append(a)
        d.observation, d.actions = {}, []          # free the lists as we go
    out = DemoSet(names, obs, actions)
    check_demos(out, manifest, error=invalid, label=_where)
    return out


def _where(i: int, name: str) -> str:
    return f"demonstrations[{i}] ({bounded(repr(name), 80)})"


def choose(served: dict[str, str], default: str | None, policy: str | None) -> str:
    """The bundle whose knowledge base grows: the named policy's, else the default's, else the
    only bundle's."""
    if policy is not None:
        if policy not in served:
            raise invalid(f"policy: unknown {bounded(repr(policy), 80)}; the server serves "
                          f"{sorted(served)}")
        return served[policy]
    if default is not None:
        return served[default]
    if len(set(served.values())) == 1:
        return next(iter(served.values()))
    raise invalid("policy: required: the server serves several bundles and none is the "
                  f"default; name one of {sorted(served)}")


def run(body: bytes, job: dict) -> dict:
    try:
        parsed = AddDemonstrationsModel.model_validate_json(body)
    except ValidationError as e:
        raise ServiceError(*validation_error(e, "demonstrations")) from None
    del body
    bundle = choose(job["served"], job.get("default"), parsed.policy)
    try:
        manifest = read_manifest(bundle)        # the one read: every step below takes it
        check_loaded(bundle, manifest, job["loaded"].get(bundle))
    except (BundleError, DigestError) as e:
        raise ServiceError(Code.CONFLICT, f"{bundle}: {e}") from None
    if not manifest.has_kb:
        raise invalid(f"the bundle {bundle} has no knowledge base to grow")
    demos = demo_set(parsed, manifest)
    source = {"via": "admin", "source": parsed.source or "",
              "names": demos.names[:20] + (["..."] if len(demos) > 20 else [])}
    del parsed
    try:
        kb = KnowledgeBase.load(Path(bundle) / KB_DIR)
        new, after = grow_bundle(bundle, manifest, kb, demos, source)
    except (BundleError, DigestError, DemoNameTaken, OSError) as e:
        raise ServiceError(Code.CONFLICT, f"{bundle}: {e}") from None
    except ConfigError as e:
        raise invalid(str(e)) from None
    return {"bundle": bundle, "demonstrations_added": len(demos), "entries_before": len(kb),
            "entries": len(new), "kb_files": kb_files(after),
            "index": [new.index_factory, new.search_params]}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    set_threads(1)
    job = json.loads(argv[0])
    body = sys.stdin.buffer.read()
    try:
        out = run(body, job)
    except ServiceError as e:
        out = {"error": {"code": e.code.label, "detail": e.message}}
    sys.stdout.write(json.dumps(out))
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
