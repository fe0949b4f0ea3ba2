"""Print the flattened requirements of pyproject.toml extras, one per line, leaving out some
packages: the client image installs robosuite without its keyboard-teleoperation dependency
(pynput -> evdev, which has no wheel and cannot compile in debian:bookworm-slim).

    python3 docker/requirements.py client --without robosuite   # everything else, with deps
    python3 docker/requirements.py client --only robosuite      # installed with --no-deps

Standard library only (tomllib, Python 3.11).
"""

from __future__ import annotations

import argparse
import re
import tomllib
from pathlib import Path

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"
SELF = re.compile(r"^ragdp\[(?P<extras>[^\]]+)\]$")


def name_of(req: str) -> str:
    return re.split(r"[\s<>=!~\[;]", req, maxsplit=1)[0].lower().replace("_", "-")


def flatten(project: dict, extras: list[str], seen: set[str] | None = None) -> list[str]:
    seen = set() if seen is None else seen
    out = list(project.get("dependencies", [])) if not seen else []
    for extra in extras:
        if extra in seen:
            continue
        seen.add(extra)
        for req in project["optional-dependencies"][extra]:
            m = SELF.match(req)
            if m:
                out += flatten(project, m["extras"].split(","), seen)
            else:
                out.append(req)
    return list(dict.fromkeys(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("extras", nargs="+")
    ap.add_argument("--without", nargs="*", default=[])
    ap.add_argument("--only", nargs="*", default=None)
    args = ap.parse_args()
    project = tomllib.loads(PYPROJECT.read_text())["project"]
    reqs = flatten(project, args.extras)
    if args.only is not None:
        reqs = [r for r in reqs if name_of(r) in args.only]
    reqs = [r for r in reqs if name_of(r) not in args.without]
    print("\n".join(reqs))


if __name__ == "__main__":
    main()
