"""The compiled-kernel cache is keyed by every kernel source of the project, across packages:
the in-process flight loop compiles the simulator's physics into its own kernel, so an edit of
the physics must not leave a stale in-process flight behind."""
from __future__ import annotations

from pathlib import Path

import pytest

from qball_common.jit_cache import KERNEL_INPUTS, KERNEL_PACKAGES, cache_dir, kernel_sources


def _tree(root: Path) -> None:
    for package, text in (("sitl", "from numba import njit\nPHYSICS = 1\n"),
                          ("autopilot", "import numba\nGAINS = 1\n"),
                          ("qball_flights", "from numba import njit  # flight loop\n")):
        (root / package).mkdir(parents=True)
        (root / package / "kernels.py").write_text(text, encoding="utf-8")
        (root / package / "plain.py").write_text("X = 1\n", encoding="utf-8")
    for rel in KERNEL_INPUTS:  # shared layouts the kernels read at compile time
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text("N = 1\n", encoding="utf-8")


def test_any_kernel_source_of_any_package_selects_a_fresh_cache(tmp_path):
    _tree(tmp_path)
    first = cache_dir(tmp_path)
    assert cache_dir(tmp_path) == first  # the same sources, the same directory
    (tmp_path / "sitl" / "plain.py").write_text("X = 2\n", encoding="utf-8")
    assert cache_dir(tmp_path) == first  # a module without kernels is not part of the key
    seen = {first}
    for package in KERNEL_PACKAGES:
        src = tmp_path / package / "kernels.py"
        src.write_text(src.read_text(encoding="utf-8") + "# edited\n", encoding="utf-8")
        d = cache_dir(tmp_path)
        assert d not in seen, package  # e.g. a physics edit invalidates the in-process loop
        seen.add(d)
    for rel in KERNEL_INPUTS:  # a layout edit changes every kernel that indexes with it
        (tmp_path / rel).write_text("N = 2\n", encoding="utf-8")
        d = cache_dir(tmp_path)
        assert d not in seen, rel
        seen.add(d)


def test_what_a_kernel_module_imports_is_in_the_key_and_a_mere_mention_is_not(tmp_path):
    """A kernel compiles in the constants of the modules it imports (a gain index, a layout),
    at any depth and whatever the import's form; a launcher that only names numba in a
    comment is no kernel input, and editing it keeps the cache."""
    _tree(tmp_path)
    (tmp_path / "qball_common").mkdir(exist_ok=True)
    (tmp_path / "sitl" / "__init__.py").write_text("", encoding="utf-8")
    (tmp_path / "sitl" / "gains.py").write_text("from qball_common import deep\nK = 1\n",
                                                encoding="utf-8")
    (tmp_path / "qball_common" / "deep.py").write_text("D = 1\n", encoding="utf-8")
    (tmp_path / "sitl" / "shape.py").write_text("S = 1\n", encoding="utf-8")
    (tmp_path / "autopilot" / "late.py").write_text("L = 1\n", encoding="utf-8")
    (tmp_path / "sitl" / "kernels.py").write_text(
        "from numba import njit\nfrom .gains import (\n    K,\n)\nimport sitl.shape as sh\n"
        "def f():\n    from autopilot.late import L\n    return L\n", encoding="utf-8")
    (tmp_path / "qball_flights" / "launcher.py").write_text(
        "# starts the processes; the first start compiles the numba kernels\n",
        encoding="utf-8")
    keyed = {p.relative_to(tmp_path).as_posix() for p in kernel_sources(tmp_path)}
    assert {"sitl/gains.py", "qball_common/deep.py", "sitl/shape.py",
            "autopilot/late.py"} <= keyed
    assert "qball_flights/launcher.py" not in keyed and "sitl/plain.py" not in keyed
    seen = {cache_dir(tmp_path)}
    for rel in ("sitl/gains.py", "qball_common/deep.py", "sitl/shape.py", "autopilot/late.py"):
        src = tmp_path / rel
        src.write_text(src.read_text(encoding="utf-8") + "X = 2  # edited\n", encoding="utf-8")
        d = cache_dir(tmp_path)
        assert d not in seen, rel
        seen.add(d)
    (tmp_path / "qball_flights" / "launcher.py").write_text("# numba, edited\n",
                                                            encoding="utf-8")
    assert cache_dir(tmp_path) in seen


def test_the_project_s_gain_indices_and_layouts_are_in_the_key_and_its_launchers_not():
    root = Path(__file__).resolve().parents[2]
    keyed = {p.relative_to(root).as_posix() for p in kernel_sources(root)}
    assert {"autopilot/control/params.py", "autopilot/control/layout.py", "sitl/layout.py",
            "sitl/dynamics.py", "qball_flights/inprocess.py"} <= keyed
    assert not {"qball_flights/stack.py", "qball_flights/harness.py",
                "qball_flights/paper_flight.py"} & keyed


def test_the_same_sources_in_another_checkout_get_their_own_cache(tmp_path):
    """numba names a cached kernel after its source file's absolute folder: a second checkout
    sharing the first's directory would find its ready markers and compile without notice."""
    _tree(tmp_path / "a")
    _tree(tmp_path / "b")
    assert cache_dir(tmp_path / "a") != cache_dir(tmp_path / "b")
    assert cache_dir(tmp_path / "a") == cache_dir(tmp_path / "a" / ".." / "a")


def test_the_project_s_kernel_modules_are_in_the_key():
    root = Path(__file__).resolve().parents[2]
    for module in ("sitl/dynamics.py", "autopilot/control/laws.py", "qball_flights/inprocess.py"):
        assert b"numba" in (root / module).read_bytes(), module


def test_every_package_that_compiles_kernels_is_in_the_key():
    """A module of the project that compiles a kernel (calls numba's njit/jit) whose package is
    not in KERNEL_PACKAGES, and is not itself one of the KERNEL_INPUTS, would keep a stale
    compiled kernel after an edit of its source."""
    import ast

    compilers = {"njit", "jit", "vectorize", "guvectorize", "inner_njit"}
    root = Path(__file__).resolve().parents[2]
    holders = set()
    for init in root.glob("*/__init__.py"):
        package = init.parent.name
        if package in ("tests", "benchmarks"):
            continue
        for src in init.parent.rglob("*.py"):
            if src.relative_to(root).as_posix() in KERNEL_INPUTS:
                continue  # keyed file by file
            for node in ast.walk(ast.parse(src.read_text(encoding="utf-8"))):
                if (isinstance(node, ast.Name) and node.id in compilers
                        or isinstance(node, ast.Attribute) and node.attr in compilers):
                    holders.add(package)
    assert {"sitl", "autopilot", "qball_flights"} <= holders  # physics, control, flight loop
    assert holders <= set(KERNEL_PACKAGES), sorted(holders - set(KERNEL_PACKAGES))


def test_a_first_run_is_announced_once_and_a_warm_cache_is_silent(tmp_path, monkeypatch):
    """The line while kernels compile: printed when a group has no ready marker in the cache
    directory (empty or stale: a fresh directory after an edit), not once it is marked, and a
    tiny kernel compiled into that directory is found there by numba."""
    import io

    import numba

    from qball_common import jit_cache

    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    assert jit_cache.current_dir() == tmp_path
    err = io.StringIO()
    assert jit_cache.announce(("sitl", "autopilot"), "prog", stream=err) == ["sitl", "autopilot"]
    line = err.getvalue()
    assert line.count("\n") == 1 and line.startswith("prog: compiling the simulator's kernels "
                                                     "and the flight stack's kernels (first run")
    assert str(tmp_path) in line

    monkeypatch.setattr(numba.config, "CACHE_DIR", str(tmp_path))

    def twice(x):
        return 2.0 * x

    kernel = numba.njit("float64(float64)", cache=True)(twice)
    assert kernel(1.5) == 3.0
    assert any(tmp_path.rglob("*.nbi"))  # numba's index of the cached kernel
    jit_cache.mark_ready("sitl")
    err = io.StringIO()
    assert jit_cache.announce(("sitl", "autopilot"), "prog", stream=err) == ["autopilot"]
    assert "the flight stack's kernels" in err.getvalue()
    assert "simulator" not in err.getvalue()
    jit_cache.mark_ready("autopilot")
    err = io.StringIO()
    assert jit_cache.announce(("sitl", "autopilot"), "prog", stream=err) == []
    assert err.getvalue() == ""  # warm: silent
    fresh = tmp_path / "kernels-after-an-edit"  # a stale cache is a fresh directory
    assert jit_cache.announce(("sitl",), "prog", stream=err, where=fresh) == ["sitl"]


@pytest.mark.parametrize("cores, about_s", [(1, 20), (2, 10), (8, 10)])
def test_the_notice_estimates_groups_compiled_side_by_side(tmp_path, monkeypatch, cores, about_s):
    # one worker per core (qball_flights.precompile): the larger group bounds the wait, or the
    # two groups' sum shared over the cores when that is longer
    import io

    from qball_common import jit_cache

    monkeypatch.setattr(jit_cache.os, "cpu_count", lambda: cores)
    err = io.StringIO()
    jit_cache.announce(("sitl", "autopilot"), "prog", stream=err, where=tmp_path)
    sitl_s, autopilot_s = (jit_cache.KERNEL_GROUPS[g][1] for g in ("sitl", "autopilot"))
    assert about_s == round(max(sitl_s, autopilot_s, (sitl_s + autopilot_s) / min(2, cores)))
    assert f"(first run, about {about_s} s;" in err.getvalue()
    err = io.StringIO()
    jit_cache.announce(("autopilot",), "prog", stream=err, where=tmp_path)
    assert f"about {autopilot_s} s;" in err.getvalue()
