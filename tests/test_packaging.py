"""What the wheel installs and how the tree's modules depend on each other.

- The wheel's top-level import names are ours alone: the robot install works beside
  proto-plus (import name `proto`, which the Google Cloud client libraries depend on), in a
  fresh virtual environment holding the built wheel.
- No import cycle among the first-party modules (every `import` statement, deferred ones in
  functions included, resolved to the module it names).
"""

from __future__ import annotations

import ast
import subprocess
import sys
import sysconfig
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOP_LEVEL = {"client", "envs", "ragdp", "ragdp_client", "ragdp_wire", "service"}   # README
FIRST_PARTY = [*sorted(TOP_LEVEL), "bench", "scripts"]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "-q", "-w", str(out), str(ROOT)], check=True, cwd=out, timeout=300)
    (whl,) = out.glob("ragdp-*.whl")
    return whl


def test_the_wheel_installs_only_our_import_names(wheel):
    with zipfile.ZipFile(wheel) as z:
        tops = {n.split("/", 1)[0].removesuffix(".py") for n in z.namelist()
                if not n.split("/", 1)[0].endswith((".dist-info", ".data"))}
    assert tops == TOP_LEVEL
    assert "proto" not in tops          # proto-plus's import name


@pytest.mark.slow
def test_the_robot_client_imports_beside_proto_plus_in_a_fresh_venv(wheel, tmp_path):
    pytest.importorskip("proto", reason="proto-plus (the dev extra) is not installed")
    env_dir = tmp_path / "fresh"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                          capture_output=True, text=True, check=True).stdout.strip()
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps",
                    "--no-index", "-q", str(wheel)], check=True, timeout=300)
    # the robot extra's dependencies and proto-plus from this environment's site-packages; a
    # path added by a .pth file is not a site directory, so this environment's editable
    # install of the repository (a .pth finder there) stays out
    here = sysconfig.get_path("purelib")
    (Path(site) / "deps.pth").write_text(here + "\n")
    code = ("import proto, ragdp_wire.contract, ragdp_wire.wire, ragdp_client\n"
            "from ragdp_client import RemotePolicy\n"
            "assert hasattr(proto, 'Message') and hasattr(proto, 'Field'), proto.__file__\n"
            f"assert ragdp_client.__file__.startswith({site!r}), ragdp_client.__file__\n"
            "import sys; assert 'torch' not in sys.modules\n"
            "print(proto.__file__)")
    r = subprocess.run([str(py), "-c", code], capture_output=True, text=True, cwd=tmp_path,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().startswith(here), r.stdout      # proto-plus, not a package of ours


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in FIRST_PARTY:
        for f in (ROOT / pkg).rglob("*.py"):
            parts = list(f.relative_to(ROOT).with_suffix("").parts)
            mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return mods


def _imports(name: str, path: Path, mods: dict[str, Path]) -> set[str]:
    """The first-party modules `name`'s import statements name (`from pkg import mod` is the
    module when one of that name exists, else the package)."""
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join([*package[:len(package) - node.level + 1], *filter(None, [base])])
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base
                     for a in node.names]
        else:
            continue
        for n in names:
            while n and n not in mods:
                n = n.rpartition(".")[0]
            if n and n != name:
                out.add(n)
    return out


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, stack, on, comps, counter = {}, {}, [], set(), [], 0
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        comps.append(sorted(comp))
    return comps


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_among_first_party_modules():
    mods = _modules()
    graph = {m: _imports(m, f, mods) for m, f in mods.items()}
    assert graph["envs.runner"] >= {"envs.worker", "envs.episode"}       # the walk sees imports
    assert _cycles(graph) == []


# What each package may import of the first-party ones (README: service -> ragdp ->
# ragdp_wire; client -> envs + ragdp_client -> ragdp_wire; envs and client use ragdp's torch-free
# modules, which tests/test_client.py checks by importing them).
MAY_IMPORT = {
    "ragdp_wire": {"ragdp_wire"},
    "ragdp_client": {"ragdp_client", "ragdp_wire"},
    "ragdp": {"ragdp", "ragdp_wire"},
    "envs": {"envs", "ragdp", "ragdp_wire", "ragdp_client"},
    "client": {"client", "envs", "ragdp", "ragdp_wire", "ragdp_client"},
    "service": {"service", "ragdp", "ragdp_wire"},
}


def _layering_breaks(graph: dict[str, set[str]]) -> list[str]:
    return sorted(f"{m} imports {n}" for m, deps in graph.items()
                  if m.split(".")[0] in MAY_IMPORT for n in deps
                  if n.split(".")[0] not in MAY_IMPORT[m.split(".")[0]])


def test_the_layering_finder_finds_an_arrow_back_up():
    graph = {"ragdp.convert.lerobot": {"envs.tasks", "ragdp.bundle"}, "envs.tasks": {"ragdp"}}
    assert _layering_breaks(graph) == ["ragdp.convert.lerobot imports envs.tasks"]


def test_dependencies_point_one_way():
    """No module of ragdp/ imports envs, service or client (deferred imports in functions
    included); the wire and robot packages import nothing above them; service imports no
    simulator-side package."""
    mods = _modules()
    graph = {m: _imports(m, f, mods) for m, f in mods.items()}
    assert "ragdp.task_features" in graph["envs.base"]               # the walk sees imports
    assert _layering_breaks(graph) == []
