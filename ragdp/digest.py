"""Hashes that keep a bundle honest, without torch (an evaluator's parent process and the
clients read manifests too):

- `sha256_file`: every file a manifest lists is checked against its digest before it is read;
- the manifest's own digest, `bundle.json.sha256` beside it in `sha256sum` format (so
  `sha256sum -c bundle.json.sha256` checks it too): a value changed inside bundle.json, still
  valid JSON, is refused instead of served. `python -m ragdp.bundle seal DIR` accepts an
  intended edit;
- `fingerprint`: a policy's identity, sha256 over what decides its actions.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from .atomic import write_atomic
from .errors import ConfigError

MANIFEST = "bundle.json"
MANIFEST_DIGEST = "bundle.json.sha256"
KB_DIR = "kb"


class DigestError(ConfigError):
    """A file does not match its recorded digest, has none, or is missing though a digest is
    recorded for it; the message says which. The one error of every digest check (a bundle's
    manifest and files, a knowledge base's files)."""


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def check_digests(directory: Path, files: dict[str, str], listed_in: str, what: str) -> None:
    """Every file `files` names (name -> sha256 hex) is in `directory` with that digest; else a
    DigestError naming the first that is missing or differs. The one check behind a bundle's
    files (bundle.json) and a knowledge base's (kb.json)."""
    for name, digest in files.items():
        path = directory / name
        if not path.is_file():
            raise DigestError(f"{what} file {path} is missing (listed with its sha256 in "
                              f"{listed_in})")
        if sha256_file(path) != digest:
            raise DigestError(f"{what} file {path} does not match its sha256 in {listed_in}: "
                              f"corrupted or replaced")


def write_manifest(directory: Path, text: str) -> None:
    """bundle.json and its digest file."""
    data = text.encode()
    write_atomic(directory / MANIFEST, data)
    digest = hashlib.sha256(data).hexdigest()
    write_atomic(directory / MANIFEST_DIGEST, f"{digest}  {MANIFEST}\n".encode())


def seal(directory: str | Path) -> str:
    """Record bundle.json's current digest (after an intended edit); returns it."""
    directory = Path(directory)
    write_manifest(directory, (directory / MANIFEST).read_text())
    return sha256_file(directory / MANIFEST)


def check_manifest_digest(directory: Path) -> None:
    mpath, dpath = directory / MANIFEST, directory / MANIFEST_DIGEST
    if not dpath.is_file():
        raise DigestError(f"{dpath} is missing: the manifest's integrity cannot be checked "
                          f"(`python -m ragdp.bundle seal {directory}` accepts it as it is)")
    recorded = dpath.read_text().split()[:1]
    if not recorded or recorded[0] != sha256_file(mpath):
        raise DigestError(f"{mpath} does not match its digest in {MANIFEST_DIGEST}: changed "
                          f"since it was written (`python -m ragdp.bundle seal {directory}` "
                          f"accepts an intended edit)")


def read_raw_manifest(directory: str | Path) -> dict[str, Any]:
    """bundle.json as checked JSON (digest verified), before any validation."""
    directory = Path(directory)
    mpath = directory / MANIFEST
    if not mpath.is_file():
        raise FileNotFoundError(f"{directory} is not a policy bundle: {MANIFEST} is missing")
    check_manifest_digest(directory)
    try:
        raw = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DigestError(f"{mpath}: not valid JSON ({e})") from None
    if not isinstance(raw, dict):
        raise DigestError(f"{mpath}: not a JSON object")
    return raw


def fingerprint(manifest: dict[str, Any], spec: dict[str, Any]) -> str:
    """sha256 over what decides a policy's actions for a request, from the JSON form of the
    manifest and of the policy's entry in it (`spec`): its weights file digest, network and noise
    settings, the knowledge base files, normalisers, observation layout and horizons (not its
    name, defaults or provenance); with images, also their shapes and normalisers and the
    policy's encoder settings. Results recorded with one fingerprint are comparable (and
    resumable) only with the same."""
    files = manifest.get("files", {})
    kb = {k: v for k, v in sorted(files.items()) if k.startswith(f"{KB_DIR}/")}
    ident = {"weights": files.get(spec["weights"]), "network": spec["network"],
             "noise": spec["noise"], "knowledge_base": kb, "normalizers": manifest["normalizers"],
             "observation": manifest["observation"], "horizons": manifest["horizons"],
             "action_dim": manifest["action_dim"]}
    # image policies only, so that the fingerprints of state-only bundles stay what they were
    if manifest.get("images"):
        ident["images"] = manifest["images"]
    if spec.get("encoder"):
        ident["encoder"] = spec["encoder"]
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()
