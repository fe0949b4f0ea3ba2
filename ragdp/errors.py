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
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_CONFIG = 2
EXIT_INTERRUPTED = 130


class ConfigError(ValueError):
    """A configuration or input that cannot work; the message says what and where."""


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
                    from .extras import require
                    require(prog, *needs)
                return int(main(argv) or EXIT_OK)
            except (ConfigError, FileNotFoundError, NotADirectoryError, PermissionError) as e:
                print(f"{prog}: error: {e}", file=sys.stderr)
                return EXIT_CONFIG
            except ModuleNotFoundError as e:
                from .extras import EXTRAS, install_hint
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
