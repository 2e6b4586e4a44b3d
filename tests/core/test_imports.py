"""The core's imports run one way: module-level imports between core modules form no cycle
(the render loop on top, core.progress a leaf), core never imports bpy, and no core
module hides an import of another inside a function, except where it must be late (below),
never to dodge a cycle.  Registering the add-on imports no compiled kernels (numba, which
imports scipy): Blender's start-up stays light."""
import ast
from pathlib import Path

import pytest

CORE = Path(__file__).resolve().parents[2] / "core"
DEFERRED_BY_DESIGN = {
    # A worker imports it before it knows the parent's sys.path (its module docstring).
    "processes",
    # engine.export imports it at registration; core.bsdf would bring numba along.
    "budget",
    # engine.export imports it at registration; the kernels that place instances' rows
    # (core.geometry_kernels: flattened, world_corners, corner_bounds) would bring numba along.
    "scene",
}


def _module_name(path: Path) -> str:
    rel = path.relative_to(CORE).with_suffix("")
    parts = [p for p in rel.parts if p != "__init__"]
    return ".".join(parts) or "__init__"


def _resolve(importer: str, is_package: bool, node: ast.ImportFrom) -> list[str]:
    """Core modules named by a relative ``from ... import ...`` in ``importer``."""
    if node.level == 0:
        return []
    base = importer.split(".") if importer != "__init__" else []
    if not is_package:
        base = base[:-1]
    base = base[:len(base) - (node.level - 1)] if node.level > 1 else base
    target = base + (node.module.split(".") if node.module else [])
    names = []
    for alias in node.names:
        candidate = ".".join(target + [alias.name])
        names.append(candidate if _exists(candidate) else ".".join(target))
    return [n for n in names if n and _exists(n)]


def _exists(name: str) -> bool:
    p = CORE.joinpath(*name.split("."))
    return p.with_suffix(".py").exists() or (p / "__init__.py").exists()


def _graph():
    graph, deferred = {}, {}
    for path in sorted(CORE.rglob("*.py")):
        name = _module_name(path)
        tree = ast.parse(path.read_text())
        is_package = path.name == "__init__.py"
        top = set()
        for node in tree.body:
            if isinstance(node, ast.ImportFrom):
                top.update(_resolve(name, is_package, node))
        inner = set()
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for sub in ast.walk(node):
                    if isinstance(sub, ast.ImportFrom):
                        inner.update(_resolve(name, is_package, sub))
        graph[name] = top - {name}
        deferred[name] = inner
    return graph, deferred


def test_module_level_imports_have_no_cycle():
    graph, _ = _graph()
    state = {}

    def visit(node, stack):
        state[node] = "open"
        for nxt in graph.get(node, ()):
            if state.get(nxt) == "open":
                cycle = stack[stack.index(nxt):] + [nxt]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = "done"

    for node in graph:
        if node not in state:
            visit(node, [node])
    assert "render" in graph and "progress" in graph
    assert graph["progress"] == set()                # a leaf


def test_no_core_module_defers_a_core_import_to_dodge_a_cycle():
    _, deferred = _graph()
    hidden = {m: sorted(d) for m, d in deferred.items() if d and m not in DEFERRED_BY_DESIGN}
    assert hidden == {}


def test_core_never_imports_bpy():
    for path in CORE.rglob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                assert not any(a.name.split(".")[0] == "bpy" for a in node.names), path
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                assert node.module.split(".")[0] != "bpy", path


def test_registering_the_add_on_imports_no_kernels():
    """What Blender imports when it registers Kaustika (engine.render_engine, ui) pulls in
    neither numba nor scipy nor Embree: those load with the first render."""
    import os
    import subprocess
    import sys
    code = ("import sys, importlib; importlib.import_module('kaustika.engine.render_engine'); "
            "print(sorted(m for m in ('numba', 'scipy', 'embreex', 'llvmlite') if m in sys.modules))")
    # A fresh interpreter finds kaustika as this one did (the development link or the
    # environment's PYTHONPATH); this process's sys.path is not handed on, since the bpy
    # module, once imported, puts its own script folders on it.
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env=dict(os.environ))
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout
