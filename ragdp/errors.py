"""The one error boundary of every command-line tool (torch-free: the clients use it too).

Library functions raise typed errors; only entry points turn them into exit statuses, with the
same meaning in every CLI (docs/evaluation.md#exit-status):

    0    done
    1    done, but some episodes ended in errors (rerun with --resume to retry them), or an
         unexpected failure (a traceback is printed)
    2    bad configuration or input: the message says what (argparse's own errors too)
    130  interrupted (Ctrl-C / SIGINT); partial results are kept

Every typed error that means "this configuration or input cannot work" derives from
`ConfigError` (BundleError, SamplingError, RobomimicFormatError, ResumeMismatch, ...).

A tool names the optional extras it needs (pyproject.toml's [project.optional-dependencies]) in
`cli(prog, needs=...)`: they are checked before it starts work (`require`, here because it is
the boundary's: a missing one is exit 2 with the install command). `python -m ragdp.extras
EXTRA...` is the same check for scripts.
"""

from __future__ import annotations

import functools
import importlib.util
import sys
from collections.abc import Callable

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_CONFIG = 2
EXIT_INTERRUPTED = 130


class ConfigError(ValueError):
    """A configuration or input that cannot work; the message says what and where."""


# Per extra, the import names of the packages it adds itself (not those of the extras it
# includes: `lerobot` is `policy` + pyarrow); tests/test_extras.py checks the names against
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


class EpisodesFailed(Exception):
    """The run finished, but some of its episodes ended in errors (exit 1)."""


def cli(prog: str, needs: tuple[str, ...] = ()
        ) -> Callable[[Callable[..., int | None]], Callable[..., int]]:
    """Wrap an entry point `main(argv) -> int | None` so that it returns the exit status:
    ConfigError and missing files -> 2 with `error: ...`; EpisodesFailed -> 1;
    KeyboardInterrupt -> 130. `needs`: the optional extras the tool needs (ragdp.extras),
    checked before `main` runs (exit 2 naming the install command); a module of an extra that
    turns out missing later (a deferred import) exits 2 the same way. Anything else propagates
    (a bug: Python prints the traceback and exits 1)."""
    def wrap(main: Callable[..., int | None]) -> Callable[..., int]:
        @functools.wraps(main)
        def run(argv: list[str] | None = None) -> int:
            try:
                if needs and not (argv is None and {"-h", "--help"} & set(sys.argv[1:])):
                    require(prog, *needs)
                return int(main(argv) or EXIT_OK)
            except (ConfigError, FileNotFoundError, NotADirectoryError, PermissionError) as e:
                print(f"{prog}: error: {e}", file=sys.stderr)
                return EXIT_CONFIG
            except ModuleNotFoundError as e:
                top = (e.name or "").split(".")[0]
                extras = [x for x, mods in EXTRAS.items()
                          if any(m.split(".")[0] == top for m in mods)]
                if not top or not extras:
                    raise
                print(f"{prog}: error: no module {e.name!r}, which the {extras[0]} extra "
                      f"installs: {install_hint(extras[:1])}", file=sys.stderr)
                return EXIT_CONFIG
            except EpisodesFailed as e:
                print(f"{prog}: {e}", file=sys.stderr)
                return EXIT_FAILED
            except KeyboardInterrupt:
                print(f"{prog}: interrupted", file=sys.stderr)
                return EXIT_INTERRUPTED
        return run
    return wrap
