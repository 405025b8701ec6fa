"""The packages keep their layers, read from the imports (AST of every .py file of every package,
function-level imports included).

* ``qball_common`` (shared leaf helpers) imports none of the project's other packages;
* ``sitl`` and ``autopilot`` never import each other (nor any package above them);
* ``gcs_tools`` (the operator's ground station) imports neither of them, nor the launching,
  experiment or fault packages;
* ``qball_experiments`` and ``qball_faults`` import neither ``sitl`` nor ``autopilot`` (they fly
  through ``qball_flights``);
* ``qball_flights`` is the only package that imports both ``sitl`` and ``autopilot``.

A unit test over synthetic trees shows that each rule fails when it is broken.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

#: every package of the project, bottom up
PACKAGES = ("qball_common", "sitl", "autopilot", "gcs_tools", "qball_flights",
            "qball_experiments", "qball_faults")
#: the packages that are not part of the layers (they may import anything)
NOT_LAYERED = ("tests", "benchmarks")
_ABOVE_CORE = {"gcs_tools", "qball_flights", "qball_experiments", "qball_faults"}
#: package -> the project's packages it must not import
FORBIDDEN: dict[str, set[str]] = {
    "qball_common": set(PACKAGES) - {"qball_common"},
    "sitl": {"autopilot"} | _ABOVE_CORE,
    "autopilot": {"sitl"} | _ABOVE_CORE,
    "gcs_tools": {"sitl", "autopilot", "qball_flights", "qball_experiments", "qball_faults"},
    "qball_experiments": {"sitl", "autopilot"},
    "qball_faults": {"sitl", "autopilot"},
}
#: the one package that wires the simulator and the autopilot together
WIRING = "qball_flights"
#: (file, imported module) pairs allowed despite the rules: none
KNOWN_EXCEPTIONS: set[tuple[str, str]] = set()


def imports_of(src: Path, root: Path) -> list[tuple[str, int]]:
    """(absolute module name, line) of every import in ``src``, relative ones resolved."""
    rel = src.relative_to(root).with_suffix("")
    parts = list(rel.parts[:-1])  # the package that holds the module (or the __init__)
    found = []
    for node in ast.walk(ast.parse(src.read_text(encoding="utf-8"), str(src))):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # from . import x / from ..pkg import y
                base = parts[:len(parts) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            found.append((module, node.lineno))
    return found


def violations(root: Path, packages=PACKAGES, forbidden=FORBIDDEN, wiring=WIRING,
               known=frozenset(KNOWN_EXCEPTIONS)) -> list[str]:
    """Every broken rule under ``root``, one line each naming the file, line and import."""
    out = []
    imported: dict[str, set[str]] = {}
    for package in packages:
        seen = imported.setdefault(package, set())
        for src in sorted((root / package).rglob("*.py")):
            rel = src.relative_to(root).as_posix()
            for module, line in imports_of(src, root):
                top = module.split(".")[0]
                if top not in packages or top == package or (rel, module) in known:
                    continue
                seen.add(top)
                if top in forbidden.get(package, ()):
                    out.append(f"{rel}:{line}: {package} imports {module}")
    for package, tops in imported.items():
        if package != wiring and {"sitl", "autopilot"} <= tops:
            out.append(f"{package} imports both sitl and autopilot (only {wiring} may)")
    return out


def test_the_project_keeps_its_layers():
    assert violations(REPO) == []


def test_every_package_of_the_project_is_layered():
    """A new package must take its place in the rules (else nothing checks it)."""
    found = {p.parent.name for p in REPO.glob("*/__init__.py")} - set(NOT_LAYERED)
    assert found == set(PACKAGES), sorted(found ^ set(PACKAGES))


def _tree(root: Path, extra: dict[str, str] | None = None) -> Path:
    """A synthetic project that keeps every rule, plus ``extra`` files (path -> source)."""
    files = {
        "qball_common/__init__.py": "",
        "qball_common/net.py": "import socket\n",
        "sitl/__init__.py": "from qball_common import net\n",
        "sitl/sim.py": "from . import __name__ as _n\n",
        "autopilot/__init__.py": "import qball_common.net\n",
        "gcs_tools/__init__.py": "",
        "gcs_tools/cli.py": "from gcs_tools import report\nfrom .report import x\n",
        "gcs_tools/report.py": "x = 1\n",
        "qball_flights/__init__.py": "",
        "qball_flights/inprocess.py": "import sitl.sim\nfrom autopilot import core\n",
        "qball_experiments/__init__.py": "from qball_flights import inprocess\n",
        "qball_faults/__init__.py": "import gcs_tools.cli\n",
    }
    files.update(extra or {})
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text, encoding="utf-8")
    return root


def test_a_tree_that_keeps_the_rules_passes(tmp_path):
    assert violations(_tree(tmp_path), known=frozenset()) == []


@pytest.mark.parametrize(("path", "source", "expected"), [
    ("sitl/bridge.py", "def f():\n    from autopilot import core\n",
     "sitl/bridge.py:2: sitl imports autopilot"),
    ("autopilot/app.py", "import sitl.layout\n", "autopilot/app.py:1: autopilot imports sitl"),
    ("gcs_tools/report.py", "def f():\n    import sitl.layout\n",
     "gcs_tools/report.py:2: gcs_tools imports sitl.layout"),
    ("gcs_tools/fly.py", "from autopilot.control import params\n",
     "gcs_tools/fly.py:1: gcs_tools imports autopilot.control"),
    ("gcs_tools/cli2.py", "from qball_flights.paper_flight import main\n",
     "gcs_tools imports qball_flights.paper_flight"),
    ("gcs_tools/report2.py", "import qball_experiments.experiment\n",
     "gcs_tools imports qball_experiments.experiment"),
    ("gcs_tools/x.py", "from qball_faults import netem\n", "gcs_tools imports qball_faults"),
    ("qball_common/geo.py", "import gcs_tools.geo\n", "qball_common imports gcs_tools.geo"),
    ("qball_common/x.py", "from qball_flights import stack\n",
     "qball_common imports qball_flights"),
    ("qball_experiments/campaign.py", "def f():\n    from sitl.params import ConfigError\n",
     "qball_experiments imports sitl.params"),
    ("qball_faults/fuzz.py", "from autopilot.trajectory import paper_reference_array\n",
     "qball_faults imports autopilot.trajectory"),
    ("sitl/relative.py", "from ..autopilot import core\n",
     "sitl/relative.py:1: sitl imports autopilot"),
])
def test_a_broken_rule_is_found_and_named(tmp_path, path, source, expected):
    found = violations(_tree(tmp_path, {path: source}), known=frozenset())
    assert any(expected in v for v in found), found


def test_a_second_package_wiring_sitl_and_autopilot_is_found(tmp_path):
    """Given a package allowed to import each (no rule of its own) that imports both, it is
    named: only the launching package wires the two together."""
    packages = PACKAGES + ("qball_other",)
    root = _tree(tmp_path, {"qball_other/__init__.py": "import sitl\n",
                            "qball_other/x.py": "def f():\n    import autopilot.core\n"})
    found = violations(root, packages=packages, known=frozenset())
    assert found == ["qball_other imports both sitl and autopilot (only qball_flights may)"]


def test_a_known_exception_is_allowed_only_for_its_file_and_module(tmp_path):
    root = _tree(tmp_path, {"gcs_tools/bus_common.py": "from sitl.bus import SCHEMA_WIND\n",
                            "gcs_tools/other.py": "from sitl.bus import SCHEMA_WIND\n"})
    found = violations(root, known=frozenset({("gcs_tools/bus_common.py", "sitl.bus")}))
    assert found == ["gcs_tools/other.py:1: gcs_tools imports sitl.bus"]
