"""Which optional extras (pyproject.toml's [project.optional-dependencies]) a tool needs, checked
before it starts work (standard library only: the clients and the robot install use it too).

    python -m ragdp.extras lerobot sim     # exit 2 with the install command when one is missing

Each tool names its extras in `ragdp.errors.cli(prog, needs=...)`; a tool whose work depends
on a flag (`--ray`) calls `require` after parsing. The check looks the modules up without
importing them (importlib.util.find_spec), so it costs milliseconds and imports no torch.
"""

from __future__ import annotations

import importlib.util
import sys

from .errors import ConfigError, cli

# Per extra, the import names of the packages it adds itself (not those of the extras it
# includes: `lerobot` is `policy` + pyarrow); tests/test_packaging.py checks the names against
# pyproject.toml.
EXTRAS: dict[str, tuple[str, ...]] = {
    "robot": ("httpx", "grpc", "google.protobuf"),
    "policy": ("torch", "faiss", "safetensors", "h5py", "pydantic", "tqdm"),
    "lerobot": ("pyarrow",),
    "sim": ("robosuite", "mujoco", "gym_pusht", "pymunk", "shapely", "gymnasium", "h5py",
            "tqdm", "av", "PIL"),
    "serve": ("fastapi", "uvicorn", "httptools", "uvloop", "orjson", "grpc", "grpc_health",
              "grpc_reflection", "google.protobuf", "prometheus_client", "PIL"),
    "client": ("matplotlib", "yaml"),
    "fast": ("onnx", "onnxscript", "onnxruntime", "openvino"),
    "ray": ("ray",),
}
# What an extra includes (pyproject.toml's ragdp[...] entries): checked with it. Not `fast`
# under `serve`: without it the server runs the eager network (slower, the same answers).
INCLUDES: dict[str, tuple[str, ...]] = {
    "lerobot": ("policy",), "serve": ("policy",), "client": ("sim", "robot"),
}


class MissingExtra(ConfigError):
    """A tool's optional dependencies are not installed; the message names the install."""


def _found(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):        # a parent package missing, or a broken one
        return False


def missing(*extras: str) -> dict[str, list[str]]:
    """Per extra (with the ones it includes), its modules that cannot be imported here."""
    out: dict[str, list[str]] = {}
    seen: set[str] = set()
    todo = list(extras)
    while todo:
        extra = todo.pop(0)
        if extra in seen:
            continue
        seen.add(extra)
        todo += INCLUDES.get(extra, ())
        lacking = [m for m in EXTRAS[extra] if not _found(m)]
        if lacking:
            out[extra] = lacking
    return out


def install_hint(extras: list[str]) -> str:
    names = ",".join(extras)
    return (f"pip install -e '.[{names}]' from the repository root (into its .venv: "
            f"`bash scripts/setup.sh {names}`, which adds them to what it has)")


def require(prog: str, *extras: str) -> None:
    """MissingExtra naming what `prog` needs and how to install it, when an extra (or one it
    includes) is not installed."""
    lacking = missing(*extras)
    if not lacking:
        return
    names = [e for e in extras if e in lacking or any(i in lacking for i in INCLUDES.get(e, ()))]
    what = "; ".join(f"{e}: {', '.join(m)}" for e, m in lacking.items())
    raise MissingExtra(
        f"{prog} needs the {' and '.join(names) or ', '.join(lacking)} extra"
        f"{'s' if len(names) > 1 else ''}, which this Python ({sys.executable}) lacks "
        f"(missing modules: {what}): {install_hint(names or list(lacking))}")


@cli("python -m ragdp.extras")
def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] in ("-h", "--help") or set(args) - set(EXTRAS):
        print(__doc__.split("\n\n")[0] + f"\n\nusage: python -m ragdp.extras EXTRA ...   "
              f"(extras: {', '.join(EXTRAS)})", file=sys.stderr)
        return 0 if args and args[0] in ("-h", "--help") else 2
    require(f"this step ({' '.join(args)})", *args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
