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
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from ..bundle import load_bundle, manifest_quat, read_manifest, replace_knowledge_base
from ..dataset import DemoSet, read_demo_set
from ..errors import ConfigError, cli
from ..lerobot_dataset import LeRobotDataset, LeRobotDatasetError, is_lerobot_dataset
from ..normalize import Normalizer
from ..robomimic import RobomimicFormatError
from .store import KnowledgeBase, embed_windows, sha256_file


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
    demos, dims, digest, FormatError = read_demos(data, manifest.observation.keys, filter)
    if dims != manifest.observation.dims:
        raise FormatError(f"{data}: observation dims {dims} do not match the "
                          f"bundle's {manifest.observation.dims}")
    width = {a.shape[1] for a in demos.actions}
    if width != {manifest.action_dim}:
        raise FormatError(f"{data}: action dim {sorted(width)} != bundle's "
                          f"{manifest.action_dim}")
    action_norm = Normalizer.from_dict(manifest.normalizers["action"])
    quat = manifest_quat(manifest)
    if quat is not None:
        demos.obs = [quat.apply(o) for o in demos.obs]
    embed = Normalizer.fit(np.concatenate(demos.obs), "zscore") \
        if refit_embedding or current is None else current.embed
    w = demos.windows(manifest.horizons)
    tag = data if extend else None
    names = [f"{tag}:{n}" for n in demos.names] if tag else list(demos.names)
    keys = embed_windows(embed, w.obs)
    values = action_norm.normalize(w.actions).astype(np.float32)
    origins = np.stack([w.demo, w.step], axis=1)
    factory = index or (current.index_factory if current is not None else "Flat")
    params = search_params if search_params is not None else \
        (current.search_params if current is not None and index is None else "")
    if extend:
        offset = len(current.demo_names)
        keys = np.concatenate([current.keys, keys])
        values = np.concatenate([current.values, values])
        origins = np.concatenate([current.origins, origins + np.array([offset, 0])])
        names = current.demo_names + names
    kb = KnowledgeBase(keys, values, origins, embed, manifest.horizons.n_obs_steps, names,
                       index_factory=factory, search_params=params)
    source = {"path": str(data), "sha256": digest, "filter": filter,
              "demos": len(demos), "entries": len(w), "mode": "extend" if extend else "rebuild"}
    replace_knowledge_base(bundle, kb, source)
    return kb


@cli("python -m ragdp.kb")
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
    args = ap.parse_args(argv)
    kb = build(args.bundle, args.data, args.filter, args.extend, args.index,
               args.search_params, args.refit_embedding)
    print(f"{args.bundle}: knowledge base now {len(kb)} entries from {len(kb.demo_names)} demos "
          f"({kb.index_factory}{' ' + kb.search_params if kb.search_params else ''})",
          file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
