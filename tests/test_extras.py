"""Every tool checks its optional extras before it starts work (ragdp/extras.py): a missing one
is exit 2 with the install command, in milliseconds, without a traceback. A module is made
missing the way Python sees an uninstalled one (None in sys.modules, set by a sitecustomize on
the child's PYTHONPATH)."""

from __future__ import annotations

import importlib.metadata as md
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from ragdp.errors import EXIT_CONFIG, cli
from ragdp.extras import EXTRAS, INCLUDES, missing

ROOT = Path(__file__).resolve().parents[1]


def _pyproject_extras() -> dict[str, list[str]]:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return meta["project"]["optional-dependencies"]


def _dist(requirement: str) -> str:
    return re.split(r"[\[<>=!~; ]", requirement, maxsplit=1)[0].lower().replace("_", "-")


def test_the_table_says_what_pyproject_says():
    declared = {k: v for k, v in _pyproject_extras().items() if k != "dev"}
    assert set(EXTRAS) == set(declared)
    by_module = md.packages_distributions()
    for extra, reqs in declared.items():
        own = {_dist(r) for r in reqs if not r.startswith("ragdp[")}
        included = {x for r in reqs if r.startswith("ragdp[")
                    for x in r[len("ragdp["):-1].split(",")}
        assert set(INCLUDES.get(extra, ())) == included - {"fast"}, extra   # fast: optional
        covered = {_dist(d) for m in EXTRAS[extra]
                   for d in by_module.get(m.split(".")[0], ())}
        assert own <= covered, (extra, own - covered)
    assert missing(*EXTRAS) == {}                       # the dev install has every one


def _without(tmp_path: Path, *modules: str) -> dict:
    site = tmp_path / "site"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(
        "import sys\n" + "".join(f"sys.modules[{m!r}] = None\n" for m in modules))
    import os
    return {**os.environ, "PYTHONPATH": f"{site}:{ROOT}", "MUJOCO_GL": "disable"}


def test_a_tool_without_its_extra_stops_at_once_with_the_install_command(tmp_path):
    env = _without(tmp_path, "pyarrow")
    out = tmp_path / "lerobot"
    r = subprocess.run([sys.executable, "-m", "envs.to_lerobot", "--task", "pusht", "--data",
                        str(tmp_path / "demos.hdf5"), "--out", str(out)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == EXIT_CONFIG, r.stderr
    assert "needs the lerobot extra" in r.stderr and "pip install -e '.[lerobot]'" in r.stderr
    assert "bash scripts/setup.sh lerobot" in r.stderr and "pyarrow" in r.stderr
    assert "Traceback" not in r.stderr and not out.exists()
    r = subprocess.run([sys.executable, "-m", "ragdp.extras", "sim", "lerobot"], cwd=ROOT,
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == EXIT_CONFIG and "lerobot extra" in r.stderr, r.stderr
    r = subprocess.run([sys.executable, "-m", "ragdp.extras", "sim", "lerobot"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_the_rollout_without_the_simulators_stops_before_asking_the_server(tmp_path):
    r = subprocess.run([sys.executable, "-m", "client.rollout", "--task", "pusht", "--server",
                        "http://127.0.0.1:1"], cwd=ROOT, env=_without(tmp_path, "gym_pusht"),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == EXIT_CONFIG and "needs the sim extra" in r.stderr, r.stderr
    assert "Connect" not in r.stderr and "Traceback" not in r.stderr


def test_a_deferred_import_of_a_missing_extra_is_exit_2(monkeypatch, capsys):
    @cli("python -m some.tool")
    def main(argv=None):
        import pyarrow  # noqa: F401
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    assert main([]) == EXIT_CONFIG
    err = capsys.readouterr().err
    assert "no module 'pyarrow'" in err and ".[lerobot]" in err

    @cli("python -m some.tool")
    def ours(argv=None):
        import ragdp.no_such_module  # noqa: F401   a bug of ours, not an extra
    with pytest.raises(ModuleNotFoundError):
        ours([])


def test_the_walkthrough_stops_within_seconds_without_the_lerobot_extra(tmp_path):
    """docs/byo-policy.md's `bash scripts/lerobot_pusht.sh data` in the demo's .venv (no
    pyarrow) stops before generating anything, with the install command."""
    env = {**_without(tmp_path, "pyarrow"), "DATA": str(tmp_path / "data")}
    r = subprocess.run(["bash", "scripts/lerobot_pusht.sh", "data"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == EXIT_CONFIG, r.stderr
    assert "bash scripts/setup.sh lerobot" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "data").exists()
