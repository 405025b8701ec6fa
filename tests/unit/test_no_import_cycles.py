"""No import cycle anywhere in the project's packages, at module level.

The import graph is built from the source (AST, nothing is imported): a node per module (a
package is its ``__init__``), an edge for every ``import`` and ``from ... import`` of a project
module anywhere in the file -- at the top, inside functions and methods, under ``if
TYPE_CHECKING`` -- with relative imports resolved. ``from pkg import name`` is an edge to
``pkg.name`` when that is a module, else to ``pkg``. A cycle (e.g. a mission server importing
the executor inside a function while the executor imports the server's module) fails with the
modules of the cycle named.
"""
from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
NOT_LIBRARY = {"tests"}  # the test tree imports everything; it is not a package of the project


def project_packages(root: Path) -> list[str]:
    """The top-level packages under ``root`` (folders with an ``__init__.py``)."""
    return sorted(p.parent.name for p in root.glob("*/__init__.py")
                  if p.parent.name not in NOT_LIBRARY and not p.parent.name.startswith("."))


def module_files(root: Path, packages: list[str]) -> dict[str, Path]:
    """Dotted module name -> file, for every module of ``packages``."""
    out: dict[str, Path] = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            rel = path.relative_to(root).with_suffix("")
            parts = list(rel.parts)
            if any(p.startswith(".") or p == "__pycache__" for p in parts):
                continue
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The project module ``name`` is, or the longest project module it is inside."""
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in modules:
            return candidate
        parts.pop()
    return None


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules that ``module`` imports anywhere in its source."""
    is_package = path.name == "__init__.py"
    package = module if is_package else module.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = _resolve(alias.name, modules)
                if target is not None:
                    out.add(target)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = package.split(".") if package else []
                base_parts = base_parts[:len(base_parts) - (node.level - 1)]
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            for alias in node.names:
                full = f"{base}.{alias.name}" if base else alias.name
                target = full if full in modules else _resolve(base, modules)
                if target is not None:
                    out.add(target)
    out.discard(module)
    return out


def import_graph(root: Path) -> dict[str, set[str]]:
    modules = module_files(root, project_packages(root))
    return {m: imports_of(m, p, modules) for m, p in modules.items()}


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    cycles: list[list[str]] = []
    counter = 0

    def visit(v: str) -> None:  # iterative, so that a deep graph cannot overflow the stack
        nonlocal counter
        work = [(v, iter(sorted(graph.get(v, ()))))]
        index[v] = low[v] = counter
        counter += 1
        stack.append(v)
        on_stack.add(v)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    component.append(w)
                    if w == node:
                        break
                if len(component) > 1:
                    cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


# ------------------------------------------------------------------------------ tests
def test_the_project_packages_import_each_other_without_cycles():
    graph = import_graph(REPO)
    assert {"sitl", "autopilot", "gcs_tools", "qball_common"} <= set(project_packages(REPO))
    assert "autopilot.gcs.link" in graph and "autopilot.mission.executor" in graph
    assert find_cycles(graph) == []


def test_the_check_sees_a_cycle_through_a_function_level_relative_import(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "server.py").write_text("from .sub.store import Store\n")
    (pkg / "sub" / "store.py").write_text(
        "def build():\n    from ..server import Server  # a cycle hidden in a function\n")
    (pkg / "leaf.py").write_text("import pkg.sub\nfrom pkg import server\n")
    graph = import_graph(tmp_path)
    assert graph["pkg.server"] == {"pkg.sub.store"}
    assert graph["pkg.sub.store"] == {"pkg.server"}
    assert graph["pkg.leaf"] == {"pkg.sub", "pkg.server"}
    assert find_cycles(graph) == [["pkg.server", "pkg.sub.store"]]


def test_an_acyclic_synthetic_tree_passes(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("from .a import A\n")
    (pkg / "a.py").write_text("from .b import B\n")
    (pkg / "b.py").write_text("import os\n")
    graph = import_graph(tmp_path)
    assert graph == {"pkg": {"pkg.a"}, "pkg.a": {"pkg.b"}, "pkg.b": set()}
    assert find_cycles(graph) == []
