"""The exported trunk (ONNX) and its cache directory.

The trunk is exported once per (policy, network config, torch version, graph version) into
`<cache_dir>/trunk-<key>/trunk.onnx`, beside a `meta.json` that records the key and the file's
sha256; a cached file is used only when both match. Files are written to a temporary name and
renamed, so a concurrent or interrupted build never leaves a partial file under the final name.
Without a cache directory the export goes to a temporary directory owned by the caller.

Two forms of the same graph: `conv` (the network's own convolutions, what the f32 and bf16
engines run) and `matmul` (every convolution as a matrix product, ragdp/runtime/matmul.py: what
int8 weight compression needs). Derived files of a form (an engine's compressed copy) live in
the same folder, each with its own sha256 in `meta.json`.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import tempfile
import warnings
from contextlib import redirect_stdout
from pathlib import Path

import torch

from ..unet import ConditionalUnet1D
from .base import BackendError
from .film import FilmSplit, Trunk

log = logging.getLogger("ragdp.runtime")
GRAPH_VERSION = 1   # bump when the exported graph changes
OPSET = 18
INPUTS, OUTPUT = ("sample", "films"), "out"


def weights_digest(net: ConditionalUnet1D) -> str:
    """sha256 over the network's config and tensors (names, dtypes, shapes, bytes)."""
    h = hashlib.sha256(json.dumps(net.cfg.to_dict(), sort_keys=True).encode())
    for name, t in net.state_dict().items():
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


FORMS = ("conv", "matmul")


def cache_key(net: ConditionalUnet1D, horizon: int, fingerprint: str | None,
              form: str = "conv") -> dict:
    key = {"fingerprint": fingerprint or weights_digest(net), "network": net.cfg.to_dict(),
           "horizon": horizon, "graph_version": GRAPH_VERSION, "opset": OPSET,
           "torch": torch.__version__}
    if form != "conv":              # (conv keys as before the matmul form existed)
        key["form"] = form
    return key


def export_onnx(net: ConditionalUnet1D, split: FilmSplit, horizon: int, path: Path,
                form: str = "conv") -> None:
    """torch.onnx.export of the trunk for chunks of `horizon` steps, with a dynamic batch axis
    (the TorchScript exporter, else the dynamo exporter where the former is gone)."""
    if form not in FORMS:
        raise BackendError(f"unknown export form {form!r}; choose one of {FORMS}")
    if form == "matmul":
        from .matmul import matmul_form
        net = matmul_form(net)
    trunk = Trunk(net, split.widths).eval()
    example = (torch.zeros(2, horizon, net.cfg.input_dim), torch.zeros(2, split.dim))
    dyn = {n: {0: "batch"} for n in (*INPUTS, OUTPUT)}
    errors = []
    with warnings.catch_warnings(), torch.no_grad(), redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        for kwargs in ({"dynamo": False, "dynamic_axes": dyn},
                       {"dynamo": True, "dynamic_shapes": ({0: torch.export.Dim("batch")},) * 2}):
            try:
                torch.onnx.export(trunk, example, str(path), input_names=list(INPUTS),
                                  output_names=[OUTPUT], opset_version=OPSET, **kwargs)
                return
            except Exception as e:  # noqa: BLE001 - try the other exporter, then report both
                errors.append(f"{'dynamo' if kwargs['dynamo'] else 'torchscript'}: "
                              f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
    raise BackendError("ONNX export of the network failed (" + "; ".join(errors) + ")")


class TrunkFile:
    """The exported trunk on disk; keeps its temporary directory alive when there is no cache."""

    def __init__(self, path: Path, cached: bool, tmp: tempfile.TemporaryDirectory | None = None):
        self.path, self.cached, self._tmp = path, cached, tmp

    def derived(self, name: str, make) -> Path:
        """A file derived from the trunk (e.g. a compressed copy) beside it, made once by
        `make(src, dst)` and reused while its recorded sha256 matches (meta.json)."""
        path = self.path.with_name(name)
        meta_path = self.path.with_name("meta.json")
        meta = {}
        if meta_path.is_file():
            try:
                meta = json.loads(meta_path.read_text())
            except (OSError, ValueError):
                meta = {}
        want = meta.get("derived", {}).get(name)
        if want and path.is_file() and sha256_file(path) == want:
            return path
        fd, tmp_name = tempfile.mkstemp(prefix=f".{name}.", dir=path.parent)
        os.close(fd)
        try:
            make(self.path, Path(tmp_name))
            os.replace(tmp_name, path)
        finally:
            if os.path.exists(tmp_name):
                os.unlink(tmp_name)
        if meta_path.is_file():          # a cached trunk: record the derived file's hash
            meta.setdefault("derived", {})[name] = sha256_file(path)
            tmp_meta = meta_path.with_name(f".meta.{os.getpid()}.json")
            tmp_meta.write_text(json.dumps(meta, indent=1))
            os.replace(tmp_meta, meta_path)
        return path


def trunk_onnx(net: ConditionalUnet1D, split: FilmSplit, horizon: int,
               cache_dir: str | Path | None, fingerprint: str | None = None,
               rebuild: bool = False, form: str = "conv") -> TrunkFile:
    """The trunk's ONNX file in `form`: from the cache when its key and hash match, else
    exported."""
    return cached_onnx(cache_dir, "trunk", cache_key(net, horizon, fingerprint, form),
                       lambda path: export_onnx(net, split, horizon, path, form), rebuild)


def cached_onnx(cache_dir: str | Path | None, name: str, key: dict, export, rebuild: bool = False
                ) -> TrunkFile:
    """`<cache_dir>/<name>-<hash of key>/<name>.onnx`, written by `export(path)` unless a
    cached file's recorded key and sha256 match; without a cache directory, a temporary one."""
    if cache_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="ragdp-runtime-")
        path = Path(tmp.name) / f"{name}.onnx"
        export(path)
        return TrunkFile(path, False, tmp)
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]
    folder = Path(cache_dir) / f"{name}-{digest}"
    path, meta_path = folder / f"{name}.onnx", folder / "meta.json"
    if not rebuild and meta_path.is_file() and path.is_file():
        try:
            meta = json.loads(meta_path.read_text())
            if meta.get("key") == key and meta.get("sha256") == sha256_file(path):
                return TrunkFile(path, True)
            log.warning("runtime cache %s does not match its key or hash: rebuilding", folder)
        except (OSError, ValueError) as e:
            log.warning("runtime cache %s unreadable (%s): rebuilding", folder, e)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{name}.", suffix=".onnx", dir=folder)
        os.close(fd)
    except OSError as e:
        raise BackendError(f"runtime cache directory {folder} is not writable: {e}") from None
    try:
        export(Path(tmp_name))
        os.replace(tmp_name, path)
    finally:
        if os.path.exists(tmp_name):
            os.unlink(tmp_name)
    meta = {"key": key, "sha256": sha256_file(path)}
    tmp_meta = folder / f".meta.{os.getpid()}.json"
    tmp_meta.write_text(json.dumps(meta, indent=1))
    os.replace(tmp_meta, meta_path)
    return TrunkFile(path, False)
