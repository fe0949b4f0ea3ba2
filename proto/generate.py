"""Regenerate the checked-in Python code for every .proto under proto/.

    python -m proto.generate            # writes proto/ragdp/v1/policy_pb2{,_grpc}.py{,i}
    python -m proto.generate --out DIR  # writes the same tree under DIR (used by the tests)

Runs grpc_tools.protoc (the `dev` extra) with the repository root as the include path, so the
generated modules import each other as `proto.ragdp.v1...` and never shadow the `ragdp`
package. The output depends only on the .proto files and the grpcio-tools version.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROTO_DIR = Path(__file__).resolve().parent


def proto_files() -> list[Path]:
    return sorted(PROTO_DIR.rglob("*.proto"))


def generate(out: Path = ROOT) -> list[Path]:
    """Run protoc; returns the generated files (relative to `out`)."""
    try:
        from grpc_tools import protoc
    except ImportError:  # pragma: no cover
        sys.exit("grpcio-tools is not installed: pip install -e '.[dev]'")
    import grpc_tools

    out.mkdir(parents=True, exist_ok=True)
    include = Path(grpc_tools.__file__).parent / "_proto"
    files = [str(p.relative_to(ROOT)) for p in proto_files()]
    args = ["grpc_tools.protoc", f"-I{ROOT}", f"-I{include}", f"--python_out={out}",
            f"--pyi_out={out}", f"--grpc_python_out={out}", *files]
    if protoc.main(args) != 0:
        raise RuntimeError(f"protoc failed: {' '.join(args)}")
    generated = []
    for f in files:
        stem = Path(f).with_suffix("")
        generated += [Path(f"{stem}_pb2.py"), Path(f"{stem}_pb2.pyi"), Path(f"{stem}_pb2_grpc.py")]
    return generated


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m proto.generate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT)
    args = ap.parse_args(argv)
    for f in generate(args.out):
        print(args.out / f)


if __name__ == "__main__":
    main()
