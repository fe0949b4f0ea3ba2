"""Policy bundles: everything the server needs for one task, in one directory.

    bundle.json            manifest: format and version, task, observation keys and dims,
                           horizons, normalisers, the policies (network preset and config, noise
                           model, default sampler, provenance) and the sha256 of every file
    <policy>.safetensors   EMA weights of each policy (an image policy's encoder under `encoder.`)
    kb/                    the knowledge base built from the training demonstrations, shared
                           by the bundle's policies (they share data, windows and normalisers)

Loading checks the format and version, validates the manifest, and verifies every file against
its hash before reading it, with a message that says what is wrong. Writing is atomic: a
bundle is assembled in a temporary sibling directory and renamed into place.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
from pydantic import Field, ValidationError, model_validator
from safetensors.torch import load_file, save_file

from ragdp_wire.contract import SamplingRequest, add_sampling_arguments, sampling_from_args

from . import __version__
from .config import DataSpec, Frozen, Horizons, ImageSpec, ObservationSpec, PolicySpec
from .digest import (
    KB_DIR,
    MANIFEST,
    DigestError,
    check_digests,
    fingerprint,
    read_raw_manifest,
    seal,
    sha256_file,
    write_manifest,
)
from .errors import ConfigError, cli
from .kb import KnowledgeBase
from .normalize import Normalizer
from .policy import Policy
from .quat import QuaternionCanonicalizer
from .unet import ConditionalUnet1D
from .vision import ImageConditioning, conditioning

FORMAT = "ragdp.bundle"
VERSION = 1
ENCODER = "encoder."            # an image policy's encoder weights, in its safetensors


class BundleError(ConfigError):
    """A bundle that cannot be loaded; the message says which file and why."""


class Manifest(Frozen):
    format: Literal["ragdp.bundle"]
    version: int = Field(ge=1)
    task: str
    observation: ObservationSpec
    # image policies: camera key -> frame shape and per-channel normaliser, in the order the
    # policies' encoders concatenate their features; None for state-only bundles
    images: dict[str, ImageSpec] | None = None
    action_dim: int = Field(ge=1)
    horizons: Horizons
    data: DataSpec
    normalizers: dict[str, dict]
    policies: list[PolicySpec] = Field(min_length=1)
    has_kb: bool = True
    dataset: dict = Field(default_factory=dict)
    kb_sources: list[dict] = Field(default_factory=list)
    code_version: str = ""
    files: dict[str, str] = Field(default_factory=dict)
    # The policy a client that names none gets; None: the only policy, when there is one.
    default_policy: str | None = None

    @model_validator(mode="after")
    def _default_is_a_policy(self):
        names = [p.name for p in self.policies]
        if self.default_policy is not None and self.default_policy not in names:
            raise ValueError(f"default_policy {self.default_policy!r} is not one of {names}")
        return self

    @model_validator(mode="after")
    def _images_fit_the_encoders(self):
        images, keys = self.images, self.observation.keys
        if images is not None and (not images or set(images) & set(keys)):
            raise ValueError(f"images {list(images)} must be non-empty and apart from the "
                             f"observation keys {keys}")
        for p in self.policies:
            enc = p.encoder
            if (enc is None) != (images is None):
                raise ValueError(f"policy {p.name!r}: an image encoder exactly when the bundle "
                                 f"has images (images: {None if images is None else list(images)}"
                                 f", encoder: {enc is not None})")
            if enc is None:
                continue
            if enc.cameras != list(images):
                raise ValueError(f"policy {p.name!r}: encoder cameras {enc.cameras} are not the "
                                 f"bundle's images {list(images)}")
            if len({images[k].shape for k in enc.cameras}) != 1:
                raise ValueError(f"policy {p.name!r}: its cameras differ in shape")
            if keys[:len(enc.before)] != enc.before:
                raise ValueError(f"policy {p.name!r}: encoder.before {enc.before} is not a "
                                 f"prefix of the observation keys {keys}")
            cond = self.horizons.n_obs_steps * (self.observation.dim + enc.feature_dim)
            if p.unet_config().cond_dim != cond:
                raise ValueError(f"policy {p.name!r}: the network's cond_dim "
                                 f"{p.unet_config().cond_dim} is not n_obs_steps x (obs_dim + "
                                 f"image features) = {cond}")
        return self

    @property
    def default(self) -> str | None:
        """The bundle's default policy."""
        if self.default_policy is not None:
            return self.default_policy
        return self.policies[0].name if len(self.policies) == 1 else None


@dataclass
class Bundle:
    path: Path
    manifest: Manifest
    policies: dict[str, Policy]
    kb: KnowledgeBase | None


def code_version() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, cwd=Path(__file__).parent, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        rev = ""
    return f"{__version__}+{rev}" if rev else __version__


def save_bundle(path: str | Path, *, task: str, observation: ObservationSpec, action_dim: int,
                horizons: Horizons, data: DataSpec, obs_norm: Normalizer,
                action_norm: Normalizer, policies: list[tuple[PolicySpec, dict]],
                kb: KnowledgeBase | None, quat: QuaternionCanonicalizer | None = None,
                dataset: dict | None = None,
                kb_sources: list[dict] | None = None, default_policy: str | None = None,
                images: dict[str, ImageSpec] | None = None) -> Path:
    """Write a bundle atomically. `policies`: (spec, EMA state dict) pairs; an image policy's
    state dict holds its encoder's weights under `encoder.`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with _staged(path) as tmp:
        files: dict[str, str] = {}
        for spec, state in policies:
            dtype = getattr(torch, spec.weights_dtype)
            weights = {k: (v.detach().cpu().to(dtype) if v.is_floating_point()
                           else v.detach().cpu()).contiguous()
                       for k, v in state.items()}
            save_file(weights, str(tmp / spec.weights), metadata={"policy": spec.name})
            files[spec.weights] = sha256_file(tmp / spec.weights)
        if kb is not None:
            for name, digest in kb.save(tmp / KB_DIR).items():
                files[f"{KB_DIR}/{name}"] = digest
        manifest = Manifest(
            format=FORMAT, version=VERSION, task=task, observation=observation, images=images,
            action_dim=action_dim, horizons=horizons, data=data,
            normalizers={"obs": obs_norm.to_dict(), "action": action_norm.to_dict(),
                         **({"quaternions": quat.to_dict()} if quat is not None else {})},
            policies=[spec for spec, _ in policies], has_kb=kb is not None,
            dataset=dataset or {}, code_version=code_version(), files=files,
            kb_sources=kb_sources if kb_sources is not None else
            ([{"path": dataset.get("path"), "sha256": dataset.get("sha256"),
               "filter": dataset.get("train_filter"), "mode": "training data"}]
             if dataset and kb is not None else []),
            default_policy=default_policy)
        write_manifest(tmp, manifest.model_dump_json(indent=1))
    return path


@contextlib.contextmanager
def _staged(dest: Path) -> Iterator[Path]:
    """A temporary sibling directory that replaces `dest` when the block succeeds and is
    removed when it fails, so a bundle on disk is always complete."""
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", dir=dest.parent))
    try:
        yield tmp
        _replace_dir(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _publish_permissions(root: Path) -> None:
    """mkdtemp makes 0700 directories and safetensors writes 0600 files: give the bundle the
    ordinary umask-based modes, so another user (a container's non-root server) can read it."""
    umask = os.umask(0)
    os.umask(umask)
    for p in [root, *root.rglob("*")]:
        os.chmod(p, (0o777 if p.is_dir() else 0o666) & ~umask)


def _replace_dir(new: Path, dest: Path) -> None:
    _publish_permissions(new)
    if dest.exists():
        old = dest.with_name(f".{dest.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(dest, old)
        os.replace(new, dest)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(new, dest)


def read_manifest(path: str | Path) -> Manifest:
    """The validated manifest, after checking it against its digest file."""
    path = Path(path)
    mpath = path / MANIFEST
    try:
        raw = read_raw_manifest(path)
    except FileNotFoundError as e:      # a DigestError stays one (ragdp.digest)
        raise BundleError(str(e)) from None
    if raw.get("format") != FORMAT:
        raise BundleError(f"{mpath}: not a ragdp bundle (format {raw.get('format')!r}, "
                          f"expected {FORMAT!r})")
    version = raw.get("version")
    if not isinstance(version, int) or version > VERSION:
        raise BundleError(f"{mpath}: bundle format version {version!r} is newer than this "
                          f"ragdp {__version__} reads (up to {VERSION}); upgrade ragdp")
    try:
        return Manifest.model_validate(raw)
    except ValidationError as e:
        raise BundleError(f"{mpath}: invalid manifest: {e}") from None


def verify_files(path: Path, manifest: Manifest) -> None:
    check_digests(path, manifest.files, MANIFEST, "bundle")
    for spec in manifest.policies:
        if spec.weights not in manifest.files:
            raise BundleError(f"{path / MANIFEST}: policy {spec.name!r} weights "
                              f"{spec.weights!r} are not listed with a hash")


def load_bundle(path: str | Path, device: str | torch.device = "cpu",
                policies: list[str] | None = None) -> Bundle:
    """Load and verify a bundle; `policies` restricts which of its policies are built."""
    path = Path(path)
    manifest = read_manifest(path)
    verify_files(path, manifest)
    kb = None
    if manifest.has_kb:
        try:
            kb = KnowledgeBase.load(path / KB_DIR)
        except DigestError:
            raise
        except (OSError, ValueError, KeyError) as e:
            raise BundleError(f"{path / KB_DIR}: {e}") from None
    obs_norm = Normalizer.from_dict(manifest.normalizers["obs"])
    action_norm = Normalizer.from_dict(manifest.normalizers["action"])
    quat = manifest_quat(manifest)
    if obs_norm.dim != manifest.observation.dim or action_norm.dim != manifest.action_dim:
        raise BundleError(f"{path / MANIFEST}: normaliser sizes do not match the observation "
                          f"({manifest.observation.dim}) and action ({manifest.action_dim}) dims")
    built: dict[str, Policy] = {}
    for spec in manifest.policies:
        if policies is not None and spec.name not in policies:
            continue
        net = ConditionalUnet1D(spec.unet_config())
        encoder = None
        try:
            state = {k: v.float() if v.is_floating_point() else v
                     for k, v in load_file(str(path / spec.weights)).items()}
            enc_state = {k[len(ENCODER):]: state.pop(k) for k in list(state)
                         if k.startswith(ENCODER)}
            net.load_state_dict(state, strict=True)
            if spec.encoder is not None or enc_state:
                encoder = _encoder(manifest, spec)
                encoder.load_state_dict(enc_state, strict=True)
        except (RuntimeError, OSError, ValueError) as e:
            raise BundleError(f"{path / spec.weights}: weights do not fit policy "
                              f"{spec.name!r}: {str(e).splitlines()[0]}") from None
        built[spec.name] = Policy(spec, manifest.observation, manifest.horizons,
                                  manifest.action_dim, obs_norm, action_norm, net, kb,
                                  manifest.task, device, quat,
                                  fingerprint=policy_fingerprint(manifest, spec),
                                  images=manifest.images, encoder=encoder)
    if policies is not None and set(policies) - set(built):
        raise BundleError(f"{path}: no policy named {sorted(set(policies) - set(built))}; "
                          f"it has {[p.name for p in manifest.policies]}")
    return Bundle(path, manifest, built, kb)


def _encoder(manifest: Manifest, spec: PolicySpec) -> ImageConditioning:
    if spec.encoder is None:
        raise ValueError(f"encoder weights ({ENCODER}*) but no encoder in the manifest")
    return conditioning(spec.encoder, manifest.images[spec.encoder.cameras[0]].shape)


def policy_fingerprint(manifest: Manifest, spec: PolicySpec) -> str:
    """sha256 over what decides a policy's actions for a request: its weights file, network and
    noise settings, the knowledge base files, normalisers, observation layout and horizons (not
    its name, defaults or provenance); for image policies also the images' shapes and
    normalisers and the encoder's settings (its weights are in the weights file). Results
    recorded with one fingerprint are comparable (and resumable) only with the same fingerprint.
    """
    return fingerprint(manifest.model_dump(mode="json"), spec.model_dump(mode="json"))


def manifest_quat(manifest: Manifest) -> QuaternionCanonicalizer | None:
    d = manifest.normalizers.get("quaternions")
    return QuaternionCanonicalizer.from_dict(d) if d else None


def _load_weights(path: Path, spec: PolicySpec) -> dict[str, torch.Tensor]:
    return load_file(str(path / spec.weights))


def merge_bundles(out: str | Path, sources: list[str | Path],
                  weights_dtype: str | None = None, replace: bool = False) -> Path:
    """One bundle holding the policies of several bundles that share their task, observation,
    horizons, normalisers and knowledge base (e.g. the DDPM and EDM policies of one dataset).
    With `replace`, a policy of a later source replaces an earlier one of the same name (a
    retrained policy into a shipped bundle); otherwise names must be unique. `out` may be one
    of the sources."""
    loaded = [(Path(s), read_manifest(s)) for s in sources]
    for p, m in loaded:
        verify_files(p, m)
    first_path, first = loaded[0]
    shared = ("task", "observation", "images", "action_dim", "horizons", "data", "normalizers",
              "has_kb")
    for p, m in loaded[1:]:
        for field in shared:
            if getattr(m, field) != getattr(first, field):
                raise BundleError(f"cannot merge {p} into {first_path}: {field} differs")
        kb_a = {k: v for k, v in first.files.items() if k.startswith(f"{KB_DIR}/")}
        kb_b = {k: v for k, v in m.files.items() if k.startswith(f"{KB_DIR}/")}
        if kb_a != kb_b:
            raise BundleError(f"cannot merge {p} into {first_path}: knowledge bases differ")
    names = [spec.name for _, m in loaded for spec in m.policies]
    if len(set(names)) != len(names) and not replace:
        raise BundleError(f"policy names must be unique across the merged bundles: {names} "
                          "(--replace lets a later source's policy replace an earlier one)")
    chosen = {spec.name: (p, spec) for p, m in loaded for spec in m.policies}   # last one wins
    policies = [(spec.model_copy(update={"weights_dtype": weights_dtype or spec.weights_dtype}),
                 _load_weights(p, spec)) for p, spec in chosen.values()]
    kb = KnowledgeBase.load(first_path / KB_DIR) if first.has_kb else None
    return save_bundle(out, task=first.task, observation=first.observation,
                       action_dim=first.action_dim, horizons=first.horizons, data=first.data,
                       obs_norm=Normalizer.from_dict(first.normalizers["obs"]),
                       action_norm=Normalizer.from_dict(first.normalizers["action"]),
                       policies=policies, kb=kb, quat=manifest_quat(first), dataset=first.dataset,
                       kb_sources=first.kb_sources, images=first.images,
                       default_policy=next((m.default_policy for _, m in loaded
                                            if m.default_policy in chosen), None))


def replace_knowledge_base(path: str | Path, kb: KnowledgeBase, source: dict,
                           manifest: Manifest | None = None) -> Manifest:
    """Rewrite a bundle with a new knowledge base; weights are carried over byte for byte.
    `manifest`: the bundle's, when the caller has read it (the files on disk are verified
    against it either way). Returns the new manifest."""
    path = Path(path)
    m = manifest if manifest is not None else read_manifest(path)
    verify_files(path, m)
    with _staged(path) as tmp:
        files = {k: v for k, v in m.files.items() if not k.startswith(f"{KB_DIR}/")}
        for name in files:
            shutil.copy2(path / name, tmp / name)
        for name, digest in kb.save(tmp / KB_DIR).items():
            files[f"{KB_DIR}/{name}"] = digest
        sources = (m.kb_sources if source.get("mode") == "extend" else []) + [source]
        new = m.model_copy(update={"files": files, "has_kb": True, "kb_sources": sources})
        write_manifest(tmp, new.model_dump_json(indent=1))
    return new


def set_defaults(path: str | Path, policy: str, request: SamplingRequest,
                 make_default: bool = False) -> Manifest:
    """Change a policy's default request (the settings `request` sets; and, with
    `make_default`, make it the bundle's default policy) in place; weights and fingerprints
    are untouched."""
    path = Path(path)
    m = read_manifest(path)
    specs = {p.name: p for p in m.policies}
    if policy not in specs:
        raise BundleError(f"{path}: no policy {policy!r}; it has {list(specs)}")
    d = dataclasses.asdict(specs[policy].defaults)
    d.update({k: v for k, v in request.as_dict().items() if v is not None})
    try:
        spec = PolicySpec.model_validate({**specs[policy].model_dump(), "defaults": d})
        new = Manifest.model_validate({
            **m.model_dump(), "policies": [spec if p.name == policy else p for p in m.policies],
            "default_policy": policy if make_default else m.default_policy})
        spec.noise_model()
        from .sampling import SamplingError, check_default
        check_default(spec.noise_model(), spec.defaults)
    except (ValidationError, SamplingError, ValueError) as e:
        raise BundleError(f"{path}: invalid defaults for {policy!r}: {e}") from None
    write_manifest(path, new.model_dump_json(indent=1))
    return new


@cli("python -m ragdp.bundle", needs=("policy",))
def main(argv: list[str] | None = None) -> None:
    import argparse
    ap = argparse.ArgumentParser(prog="python -m ragdp.bundle",
                                 description="Inspect, verify, merge and configure policy "
                                             "bundles.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    show = sub.add_parser("show", help="verify a bundle and print what it holds")
    show.add_argument("bundle")
    merge = sub.add_parser("merge", help="merge bundles sharing data and knowledge base")
    merge.add_argument("--out", required=True)
    merge.add_argument("sources", nargs="+")
    merge.add_argument("--weights-dtype", choices=["float32", "float16"], default=None,
                       help="store the weights in this dtype (float16 halves the size)")
    merge.add_argument("--replace", action="store_true",
                       help="a later source's policy replaces an earlier one of the same name")
    dflt = sub.add_parser("defaults", help="set a policy's default request (and make it the "
                                           "bundle's default policy)")
    dflt.add_argument("bundle")
    dflt.add_argument("--policy", required=True)
    add_sampling_arguments(dflt)
    dflt.add_argument("--make-default", action="store_true",
                      help="also make it the policy a request without `policy` gets")
    sl = sub.add_parser("seal", help="accept bundle.json as it is now (after an intended "
                                     "edit): record its digest")
    sl.add_argument("bundle")
    args = ap.parse_args(argv)
    if args.cmd == "merge":
        print(merge_bundles(args.out, args.sources, args.weights_dtype, args.replace))
        return
    if args.cmd == "defaults":
        try:
            request = sampling_from_args(args)
        except ValueError as e:
            raise BundleError(str(e)) from None
        m = set_defaults(args.bundle, args.policy, request, args.make_default)
        print(json.dumps({"default_policy": m.default_policy, "defaults": {
            p.name: dataclasses.asdict(p.defaults) for p in m.policies}}, indent=1))
        return
    if args.cmd == "seal":
        print(seal(args.bundle))
        return
    b = load_bundle(args.bundle)
    print(json.dumps({"task": b.manifest.task, "code_version": b.manifest.code_version,
                      "default_policy": b.manifest.default,
                      "knowledge_base_entries": len(b.kb) if b.kb else 0,
                      "policies": [p.describe() for p in b.policies.values()]}, indent=1))


if __name__ == "__main__":
    import sys
    sys.exit(main())
