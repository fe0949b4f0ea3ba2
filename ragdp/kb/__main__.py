"""Rebuild or extend a bundle's knowledge base from any robomimic-format file or LeRobotDataset
directory, without touching its weights, so a policy can retrieve from more or other
demonstrations than it was trained on.

    python -m ragdp.kb build --bundle models/square_ph --data data/square_mh.hdf5 \
        [--filter train] [--extend] [--index HNSW32 --search-params efSearch=128] \
        [--refit-embedding]

--data is a robomimic HDF5 file or a LeRobotDataset directory (v2.x / v3.0, detected by its
meta/info.json; --filter then names one of its splits). Keys come from the bundle's observation
keys, state features only (ragdp/lerobot_dataset.py).

Keys keep the bundle's embedding statistics (so old and new entries are comparable) unless
--refit-embedding z-scores with the new data's statistics instead (not with --extend). The
bundle is rewritten atomically; its manifest records every source of the knowledge base.

    python -m ragdp.kb add --server http://HOST:8000 --data new_demos.hdf5 \
        [--policy square_ph-edm] [--filter F] [--demos demo_3,demo_7] [--source TEXT]

adds the file's demonstrations to the knowledge base of a *running* server's bundle through its
admin call (POST /v1/admin/knowledge-base, the admin key in RAGDP_ADMIN_KEY): the server swaps
its index between two batches, persists the bundle and reports the policies' new fingerprints.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from ..bundle import load_bundle, manifest_quat, read_manifest, replace_knowledge_base
from ..dataset import DemoSet, read_demo_set
from ..errors import ConfigError, cli
from ..lerobot_dataset import LeRobotDataset, LeRobotDatasetError, is_lerobot_dataset
from ..normalize import Normalizer
from ..robomimic import RobomimicFormatError
from .grow import check_demos, demo_entries, grow_bundle
from .store import KnowledgeBase, sha256_file


def read_demos(data: str, keys: list[str], filter: str | None = None
               ) -> tuple[DemoSet, dict[str, int], str, type[ConfigError]]:
    """Demos of a robomimic file or a LeRobotDataset directory: (demos, observation dims,
    sha256 of the source, the source format's error type)."""
    if is_lerobot_dataset(data):
        ds = LeRobotDataset(data)
        episodes = ds.read(keys, ds.split(filter) if filter else None)
        return (DemoSet(episodes.names, episodes.obs, episodes.actions), episodes.dims,
                ds.digest(), LeRobotDatasetError)
    demos, spec, _ = read_demo_set(data, keys, filter)
    return demos, dict(spec.dims), sha256_file(data), RobomimicFormatError


def build(bundle: str, data: str, filter: str | None = None, extend: bool = False,
          index: str | None = None, search_params: str | None = None,
          refit_embedding: bool = False) -> KnowledgeBase:
    manifest = read_manifest(bundle)
    current = load_bundle(bundle, policies=[]).kb
    if extend and current is None:
        raise ConfigError(f"{bundle} has no knowledge base to extend")
    if extend and refit_embedding:
        raise ConfigError("--refit-embedding would make old and new keys incomparable; "
                          "rebuild without --extend instead")
    if extend and (index is not None or search_params is not None):
        raise ConfigError("--extend keeps the bundle's index; rebuild (without --extend) to "
                          "change --index or --search-params")
    demos, dims, digest, FormatError = read_demos(data, manifest.observation.keys, filter)
    if dims != manifest.observation.dims:
        raise FormatError(f"{data}: observation dims {dims} do not match the "
                          f"bundle's {manifest.observation.dims}")
    check_demos(demos, manifest, str(data), FormatError)
    source = {"path": str(data), "sha256": digest, "filter": filter}
    if extend:
        names = [f"{data}:{n}" for n in demos.names]
        kb, _ = grow_bundle(bundle, manifest, current,
                            DemoSet(names, demos.obs, demos.actions), source)
        return kb
    if refit_embedding or current is None:          # z-score with the new data's statistics
        quat = manifest_quat(manifest)
        obs = [quat.apply(o) for o in demos.obs] if quat is not None else demos.obs
        embed = Normalizer.fit(np.concatenate(obs), "zscore")
    else:
        embed = current.embed
    keys, values, origins = demo_entries(demos, manifest, embed)
    names = list(demos.names)
    factory = index or (current.index_factory if current is not None else "Flat")
    params = search_params if search_params is not None else \
        (current.search_params if current is not None and index is None else "")
    kb = KnowledgeBase(keys, values, origins, embed, manifest.horizons.n_obs_steps, names,
                       index_factory=factory, search_params=params)
    replace_knowledge_base(bundle, kb, {**source, "demos": len(demos), "entries": len(kb),
                                        "mode": "rebuild"})
    return kb


def add_remote(server: str, data: str, policy: str | None = None, filter: str | None = None,
               only: list[str] | None = None, source: str | None = None,
               admin_key: str | None = None, timeout_s: float = 600.0) -> dict:
    """Send a file's demonstrations to a running server's admin call; returns its answer."""
    import httpx
    base = server.rstrip("/")
    verify = _verify()
    try:
        listing = httpx.get(f"{base}/v1/policies", timeout=30, verify=verify,
                            headers=_auth(os.environ.get("RAGDP_API_KEY"))).raise_for_status()
    except httpx.HTTPError as e:
        raise ConfigError(f"{base}/v1/policies: {e}") from None
    infos = listing.json()["policies"]
    info = next((p for p in infos if p["name"] == policy), None) if policy else \
        next((p for p in infos if p["is_default"]), infos[0] if len(infos) == 1 else None)
    if info is None:
        raise ConfigError(f"the server serves {[p['name'] for p in infos]}; choose one with "
                          "--policy")
    keys, dims = info["observation_keys"], info["observation_dims"]
    demos, file_dims, digest, FormatError = read_demos(data, keys, filter)
    if file_dims != dims:
        raise FormatError(f"{data}: observation dims {file_dims} do not match the policy's "
                          f"{dims}")
    chosen = [i for i, n in enumerate(demos.names) if only is None or n in only]
    missing = sorted(set(only or []) - set(demos.names))
    if missing or not chosen:
        raise ConfigError(f"{data}: no demonstrations {missing or only} in it")
    offsets = np.cumsum([0] + [dims[k] for k in keys])
    body = {"policy": info["name"], "source": source or f"{data} (sha256 {digest[:12]})",
            "demonstrations": [{
                "name": f"{data}:{demos.names[i]}",
                "observation": {k: demos.obs[i][:, offsets[j]:offsets[j + 1]].tolist()
                                for j, k in enumerate(keys)},
                "actions": demos.actions[i].tolist()} for i in chosen]}
    key = admin_key if admin_key is not None else os.environ.get("RAGDP_ADMIN_KEY")
    r = httpx.post(f"{base}/v1/admin/knowledge-base", json=body, timeout=timeout_s,
                   headers={"x-admin-key": key} if key else {}, verify=verify)
    if r.status_code != 200:
        try:
            detail = r.json().get("detail", r.text)
        except ValueError:
            detail = r.text
        raise ConfigError(f"{base}: HTTP {r.status_code}: {detail}")
    return r.json()


def _verify():
    """What an https:// server's certificate is checked against: RAGDP_CA_FILE (and the client
    certificate RAGDP_CLIENT_CERT / RAGDP_CLIENT_KEY for mutual TLS), else the system's CAs."""
    import ssl
    env = os.environ.get
    if not (env("RAGDP_CA_FILE") or env("RAGDP_CLIENT_CERT")):
        return True
    ctx = ssl.create_default_context(cafile=env("RAGDP_CA_FILE") or None)
    if env("RAGDP_CLIENT_CERT"):
        ctx.load_cert_chain(env("RAGDP_CLIENT_CERT"), env("RAGDP_CLIENT_KEY") or None)
    return ctx


def _auth(key: str | None) -> dict[str, str]:
    return {"x-api-key": key} if key else {}


@cli("python -m ragdp.kb", needs=("policy",))
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m ragdp.kb", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="rebuild or extend a bundle's knowledge base")
    b.add_argument("--bundle", required=True)
    b.add_argument("--data", required=True,
                   help="robomimic HDF5 file or LeRobotDataset directory")
    b.add_argument("--filter", default=None,
                   help="mask filter of the file, or split of a LeRobotDataset (default: all)")
    b.add_argument("--extend", action="store_true", help="add to the existing entries")
    b.add_argument("--index", default=None, help="FAISS factory string (default: keep; Flat)")
    b.add_argument("--search-params", default=None, help='e.g. "efSearch=128" or "nprobe=16"')
    b.add_argument("--refit-embedding", action="store_true")
    a = sub.add_parser("add", help="add a file's demonstrations to a running server's bundle")
    a.add_argument("--server", required=True, help="the server's HTTP URL")
    a.add_argument("--data", required=True,
                   help="robomimic HDF5 file or LeRobotDataset directory")
    a.add_argument("--policy", default=None, help="a served policy of the bundle to grow "
                                                   "(default: the server's default)")
    a.add_argument("--filter", default=None, help="mask filter or split (default: all)")
    a.add_argument("--demos", default=None, help="comma-separated demo names (default: all)")
    a.add_argument("--source", default=None, help="recorded in the manifest (default: the "
                                                  "file and its sha256)")
    args = ap.parse_args(argv)
    if args.cmd == "add":
        out = add_remote(args.server, args.data, args.policy, args.filter,
                         args.demos.split(",") if args.demos else None, args.source)
        print(json.dumps(out, indent=1))
        return
    kb = build(args.bundle, args.data, args.filter, args.extend, args.index,
               args.search_params, args.refit_embedding)
    print(f"{args.bundle}: knowledge base now {len(kb)} entries from {len(kb.demo_names)} demos "
          f"({kb.index_factory}{' ' + kb.search_params if kb.search_params else ''})",
          file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
