"""`python -m ragdp.extras EXTRA...`: exit 2 with the install command when an optional extra
(pyproject.toml's [project.optional-dependencies]) is not installed in this Python; what
scripts run before a stage's work (scripts/lerobot_pusht.sh). The check itself (`require`,
`EXTRAS`) lives in ragdp.errors, the tools' one error boundary, where `cli(prog, needs=...)`
runs it before a tool starts; it looks the modules up without importing them
(importlib.util.find_spec): milliseconds, no torch.
"""

from __future__ import annotations

import sys

from .errors import EXTRAS, INCLUDES, MissingExtra, cli, install_hint, missing, require

__all__ = ["EXTRAS", "INCLUDES", "MissingExtra", "install_hint", "missing", "require"]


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
