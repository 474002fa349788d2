"""The import graph of ``psp/``: layers that go one way, no cycles, nothing imports ``tests/``.

Every import statement counts, at module level or inside a function (a lazy import is still a
dependency). Layers, lowest first; a module may import its own package and packages of lower
layers only, so packages that share a layer (anatomy and sim) never import each other.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

LAYERS: list[tuple[str, ...]] = [
    ("psp.core",),  # labels, grids, instances, frames, cylinder sampling, measures
    ("psp.anatomy", "psp.sim"),  # procedural and imported anatomy, planner | batched simulator
    ("psp.envs", "psp.policies"),  # TorchRL adapter | scripted policies
    ("psp.models",),  # encoders, actor-critic, safety ensemble and filter
    ("psp.objectives",),  # PPO and safety losses
    ("psp.config",),  # typed training config, protocol resolution
    ("psp.training",),  # trainer, tracker, checkpoints, schedules, run folders
    ("psp.evaluation",),  # rollouts, metrics, tables, gather, figures, diagnostics
    ("psp.results",),  # run folders and results read back, for notebooks and plots
    ("psp.pipeline",),  # a fold's stages in one run folder: policy, safety, select, test
    ("psp.train", "psp.evaluate", "psp.bench", "psp.diagnose", "psp.plot"),  # entry points
]


def _modules(root: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every .py under ``root/psp``."""
    out = {}
    for path in sorted((root / "psp").rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """Modules of ``known`` (and outside ones under psp/tests) that ``path`` imports."""
    is_pkg = path.name == "__init__.py"
    package = name if is_pkg else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            # ``from pkg import sub`` imports the submodule; ``from pkg import name`` the package
            subs = {f"{mod}.{a.name}" for a in node.names} & known
            found.update(subs)
            if len(subs) < len(node.names):
                found.add(mod)
    return {m for m in found if m.split(".")[0] in ("psp", "tests")}


def _graph(root: Path = ROOT) -> dict[str, set[str]]:
    mods = _modules(root)
    known = set(mods)
    return {name: _imports(name, path, known) for name, path in mods.items()}


def _package(module: str) -> str:
    """``psp.sim.kernel`` -> ``psp.sim``; ``psp.train`` -> ``psp.train``."""
    return ".".join(module.split(".")[:2])


def _layer_of(package: str) -> int | None:
    for i, members in enumerate(LAYERS):
        if package in members:
            return i
    return None


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """One line per import that breaks the layering."""
    bad = []
    for mod, deps in sorted(graph.items()):
        if mod == "psp":
            continue
        own = _package(mod)
        mine = _layer_of(own)
        if mine is None:
            bad.append(f"{mod}: package {own} is in no layer of tests/test_architecture.py LAYERS")
            continue
        for dep in sorted(deps):
            if dep.startswith("tests"):
                bad.append(f"{mod} imports {dep} (nothing under psp/ imports tests/)")
                continue
            theirs = _package(dep)
            if dep == "psp" or theirs == own:
                continue
            layer = _layer_of(theirs)
            if layer is None or layer >= mine:
                bad.append(f"{mod} (layer {mine}) imports {dep} (layer {layer})")
    return bad


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in graph:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_imports_go_one_way():
    bad = upward_imports(_graph())
    assert not bad, "imports against the layering:\n" + "\n".join(bad)


def test_no_import_cycles():
    found = cycles(_graph())
    assert not found, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in found)


def test_experiments_do_not_import_tests():
    bad = []
    for path in sorted((ROOT / "experiments").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            bad += [f"{path.relative_to(ROOT)} imports {n}" for n in names if n.split(".")[0] == "tests"]
    assert not bad, "\n".join(bad)


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)


@pytest.mark.parametrize(
    ("files", "expect"),
    [
        # sim importing anatomy: same layer, refused
        ({"psp/sim/a.py": "from psp.anatomy.b import x\n", "psp/anatomy/b.py": "x = 1\n"},
         "psp.sim.a (layer 1) imports psp.anatomy.b (layer 1)"),
        # core importing training inside a function: upward, refused
        ({"psp/core/a.py": "def f():\n    from psp.training import t\n", "psp/training/t.py": ""},
         "psp.core.a (layer 0) imports psp.training.t (layer 6)"),
        ({"psp/evaluation/a.py": "import tests.helpers\n"}, "imports tests.helpers"),
        ({"psp/newpkg/a.py": ""}, "package psp.newpkg is in no layer"),
    ],
)
def test_checker_catches_bad_imports(tmp_path, files, expect):
    _write(tmp_path, files)
    bad = upward_imports(_graph(tmp_path))
    assert any(expect in line for line in bad), bad


def test_checker_catches_a_cycle_through_a_lazy_import(tmp_path):
    _write(tmp_path, {
        "psp/anatomy/a.py": "from psp.anatomy import b\n",
        "psp/anatomy/b.py": "def f():\n    from psp.anatomy.a import g\n",
        "psp/anatomy/c.py": "from psp.anatomy.a import g\n",
    })
    assert cycles(_graph(tmp_path)) == [["psp.anatomy.a", "psp.anatomy.b"]]
