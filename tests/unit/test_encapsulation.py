"""One module owns one thing: no code of the project reads or writes another object's private
attributes (``obj._name``), read from the AST of every .py file of every package.

Allowed: ``self._x`` and ``cls._x``; a module's private helpers used through the module
(``import qball_flights.harness as h; h._wait_bound(...)``: a package's modules share their
internals); and the few cases in :data:`ALLOWED`, each with its reason. Tests and benchmarks
are not checked (they look inside on purpose). A unit test over synthetic sources shows that
the rule fails when it is broken.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("qball_common", "sitl", "autopilot", "gcs_tools", "qball_flights",
            "qball_experiments", "qball_faults")
#: (file, expression) -> why it is allowed
ALLOWED = {
    ("autopilot/mission/timing.py", "prof._fix_end"):
        "a classmethod finishing the instance it has just built",
    ("qball_common/signing.py", "mav._qb_verifier"):
        "the project's own attribute on a pymavlink MAVLink object (prefixed to stay clear "
        "of pymavlink's names)",
    ("qball_common/signing.py", "m._qb_verified"):
        "the project's own attribute on a pymavlink message (prefixed as above)",
    ("qball_common/jit_inner.py", "self._codegen._engine"):
        "a numba code library (a subclass of numba's own) finalizing itself through its "
        "codegen's JIT engine, as numba's libraries do",
    ("qball_common/jit_inner.py", "self._codegen._create_empty_module"):
        "the same: the module of a helper's execution environments, made as numba makes one",
    ("qball_common/jit_inner.py", "self._codegen._add_module"):
        "the same: that module added to the JIT engine as numba adds a library's",
}


def _module_aliases(tree: ast.AST) -> set[str]:
    """Names bound to modules by the file's imports (``import a.b as x``, ``from a import b``
    where b may be a module: both count, a private helper of a sibling module is shared)."""
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                names.add(a.asname or a.name.split(".")[0])
        elif isinstance(node, ast.ImportFrom):
            for a in node.names:
                names.add(a.asname or a.name)
    return names


def private_accesses(source: str) -> list[tuple[int, str]]:
    """(line, expression) of every ``X._name`` in ``source`` whose X is not self, cls or a
    module the file imports (dunder names are not private)."""
    tree = ast.parse(source)
    modules = _module_aliases(tree)
    out = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Attribute):
            continue
        name = node.attr
        if not name.startswith("_") or (name.startswith("__") and name.endswith("__")):
            continue
        base = node.value
        if isinstance(base, ast.Name) and (base.id in ("self", "cls") or base.id in modules):
            continue
        if isinstance(base, ast.Call) and isinstance(base.func, ast.Name) \
                and base.func.id == "super":
            continue
        out.append((node.lineno, ast.unparse(node)))
    return sorted(out)


def violations(root: Path) -> list[str]:
    found = []
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            rel = path.relative_to(root).as_posix()
            for line, expr in private_accesses(path.read_text(encoding="utf-8")):
                if (rel, expr) not in ALLOWED:
                    found.append(f"{rel}:{line}: {expr}")
    return found


def test_no_module_reaches_into_another_objects_private_attributes():
    assert violations(REPO) == []


def test_every_allowed_case_still_exists():
    # an allowance whose code is gone would let the same expression back in unnoticed
    for (rel, expr), _why in ALLOWED.items():
        exprs = {e for _, e in private_accesses((REPO / rel).read_text(encoding="utf-8"))}
        assert expr in exprs, f"{rel}: {expr} is allowed but no longer there"


@pytest.mark.parametrize("source, expected", [
    ("def f(bridge):\n    return bridge._peer\n", [(2, "bridge._peer")]),
    ("def f(b):\n    b._stop = True\n", [(2, "b._stop")]),
    ("def f(v):\n    v.bridge._hil.sendto(b'', 0)\n", [(2, "v.bridge._hil")]),
    ("def f(x):\n    return x.__class__, x.__len__()\n", []),
    ("class A:\n    def f(self):\n        return self._x, super()._y()\n", []),
    ("from . import harness as h\n\ndef f():\n    return h._wait_bound\n", []),
    ("import sitl.bridge\n\ndef f():\n    return sitl._x\n", []),
])
def test_the_rule_finds_what_it_should(source, expected):
    assert private_accesses(source) == expected


def test_a_synthetic_package_that_breaks_the_rule_is_named(tmp_path):
    pkg = tmp_path / "sitl"
    pkg.mkdir()
    (pkg / "fleet.py").write_text("def f(b):\n    return b._peer\n", encoding="utf-8")
    (pkg / "ok.py").write_text("def g(b):\n    return b.peer\n", encoding="utf-8")
    assert violations(tmp_path) == ["sitl/fleet.py:2: b._peer"]
