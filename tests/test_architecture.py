"""The layers of docs/design.md hold: import-linter's contracts pass on the tree and fail on a wrong import, and no
two packages of the library (nor two modules of the CLI) import each other."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")


def _lint(cwd: Path, pythonpath: Path | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(pythonpath)} if pythonpath else dict(os.environ)
    return subprocess.run(
        [str(LINT), "--no-cache", "--config", str(ROOT / "pyproject.toml")],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_import_contracts_hold():
    r = _lint(ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 broken" in r.stdout


@pytest.fixture(scope="module")
def tree_copy(tmp_path_factory) -> Path:
    """The library and the CLI copied under the names they install as, for mutation."""
    tmp = tmp_path_factory.mktemp("tree")
    ignore = shutil.ignore_patterns("__pycache__")
    shutil.copytree(ROOT / "stamp_deploy", tmp / "stamp_deploy", ignore=ignore)
    shutil.copytree(ROOT / "cli", tmp / "stamp_cli", ignore=ignore)
    return tmp


@pytest.mark.parametrize(
    "module, line, contract",
    [
        ("stamp_deploy/runtime/wire.py", "import torch", "pack, runtime and the server never import torch"),
        ("stamp_deploy/runtime/engine.py", "import kserve", "The vehicle side never imports the server"),
        ("stamp_deploy/pack/io.py", "from .. import serve", "The vehicle side never imports the server"),
        ("stamp_deploy/pack/triton.py", "from ..runtime import engine", "The vehicle side goes one way"),
        ("stamp_deploy/models/layers.py", "from ..evaluate import report", "The torch side goes one way"),
        ("stamp_deploy/geometry/pose.py", "from ..world import labels", "The torch side goes one way"),
        ("stamp_deploy/cfa/fit.py", "from ..runtime import engine", "Nothing below export imports the vehicle side"),
        ("stamp_cli/bench.py", "from . import pack", "The command line"),
    ],
)
def test_a_wrong_import_breaks_its_contract(tree_copy, module, line, contract):
    path = tree_copy / module
    original = path.read_text()
    path.write_text(original + f"\n{line}  # deliberately wrong\n")
    try:
        r = _lint(tree_copy, pythonpath=tree_copy)
    finally:
        path.write_text(original)
    assert r.returncode != 0, r.stdout
    assert "Broken contracts" in r.stdout, r.stdout
    assert contract in r.stdout.split("Broken contracts", 1)[1], r.stdout  # named among the broken ones


def _cycles(edges: dict[str, set[str]]) -> list[set[str]]:
    """Strongly connected components of more than one node (Tarjan's algorithm)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(comp)

    for v in list(edges):
        if v not in index:
            visit(v)
    return out


def _edges(graph, package: str, depth: int) -> dict[str, set[str]]:
    """Imports between the modules of ``package`` cut to ``depth`` dotted parts (a package and its modules as one)."""
    cut = lambda m: ".".join(m.split(".")[:depth])  # noqa: E731
    edges: dict[str, set[str]] = {}
    for m in graph.modules:
        if not m.startswith(package + "."):
            continue
        for i in graph.find_modules_directly_imported_by(m):
            if i.startswith(package + ".") and cut(i) != cut(m):
                edges.setdefault(cut(m), set()).add(cut(i))
    return edges


def test_no_import_cycle_between_packages_nor_inside_the_cli():
    graph = grimp.build_graph("stamp_deploy", "stamp_cli")
    assert _cycles(_edges(graph, "stamp_deploy", 2)) == []
    assert _cycles(_edges(graph, "stamp_cli", 2)) == []


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [{"a", "b", "c"}]
