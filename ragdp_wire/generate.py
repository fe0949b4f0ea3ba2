"""Regenerate the checked-in Python code for every .proto under proto/.

    python -m ragdp_wire.generate            # writes ragdp_wire/v1/policy_pb2{,_grpc}.py{,i}
    python -m ragdp_wire.generate --out DIR  # writes the same tree under DIR (used by the tests)

Runs grpc_tools.protoc (the `dev` extra) with proto/ as the include path, so the contract's
file is `ragdp/v1/policy.proto` (package ragdp.v1) as every other language sees it. protoc
names the Python modules after that path (`ragdp.v1.policy_pb2`), which would shadow the
`ragdp` package, so it writes into a scratch folder and the modules are moved under
`ragdp_wire/v1/` with their one cross-import (and module name) rewritten to match. The output
depends only on the .proto files and the grpcio-tools version.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROTO_DIR = ROOT / "proto"          # the .proto files, as the repository layout keeps them
PACKAGE = "ragdp_wire"


def proto_files() -> list[Path]:
    return sorted(PROTO_DIR.rglob("*.proto"))


def _relocate(text: str, folder: str, name: str) -> str:
    """protoc's Python module names for `folder/name.proto` (`ragdp.v1.name_pb2`, in the grpc
    module's import and the builder's module name) -> ours (`ragdp_wire.v1.name_pb2`). The
    proto package (`ragdp.v1`, in the gRPC method paths) is the wire's and stays."""
    theirs, ours = folder.replace("/", "."), ".".join((PACKAGE, *folder.split("/")[1:]))
    text = text.replace(f"from {theirs} import {name}_pb2 ", f"from {ours} import {name}_pb2 ")
    return text.replace(f"'{theirs}.{name}_pb2'", f"'{ours}.{name}_pb2'")


def generate(out: Path = ROOT) -> list[Path]:
    """Run protoc; returns the generated files (relative to `out`)."""
    try:
        from grpc_tools import protoc
    except ImportError:  # pragma: no cover
        sys.exit("grpcio-tools is not installed: pip install -e '.[dev]'")
    import grpc_tools

    include = Path(grpc_tools.__file__).parent / "_proto"
    files = [p.relative_to(PROTO_DIR).as_posix() for p in proto_files()]
    generated = []
    with tempfile.TemporaryDirectory() as scratch:
        args = ["grpc_tools.protoc", f"-I{PROTO_DIR}", f"-I{include}", f"--python_out={scratch}",
                f"--pyi_out={scratch}", f"--grpc_python_out={scratch}", *files]
        if protoc.main(args) != 0:
            raise RuntimeError(f"protoc failed: {' '.join(args)}")
        for f in files:
            stem = f.removesuffix(".proto")                  # ragdp/v1/policy
            package_dir = Path(PACKAGE, *Path(stem).parent.parts[1:])   # ragdp_wire/v1
            for suffix in ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py"):
                text = (Path(scratch) / f"{stem}{suffix}").read_text()
                text = _relocate(text, str(Path(stem).parent), Path(stem).name)
                rel = package_dir / f"{Path(stem).name}{suffix}"
                (out / rel).parent.mkdir(parents=True, exist_ok=True)
                (out / rel).write_text(text)
                generated.append(rel)
    return generated


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m ragdp_wire.generate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT)
    args = ap.parse_args(argv)
    for f in generate(args.out):
        print(args.out / f)


if __name__ == "__main__":
    main()
