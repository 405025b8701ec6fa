"""The package as a user gets it: build a wheel, install it into a fresh virtual environment
(its dependencies from the package index, as CI installs them), copy the example tests of
``examples/`` into an empty folder outside the checkout and run pytest there. The harness,
the pytest plugin (``pytest11`` entry point) and the shipped simulator configuration must all
come from the installed package.

The fresh environment is made in the same folder on every run (emptied before and removed
after): numba files its cache of a kernel under the folder of the kernel's source file, so
only a stable folder lets a later run load the installed package's kernels instead of
compiling them all again (tens of seconds on 2 cores); the cache directory itself is the one
of :mod:`qball_common.jit_cache`, named by the kernel sources, so an edit of a kernel still
compiles afresh. A lock file keeps two runs on one machine out of each other's way."""
from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
#: what a wheel is built from: the packaging files and everything they ship
SOURCES = ("pyproject.toml", "sitl", "autopilot", "gcs_tools", "qball_common", "qball_flights",
           "configs", "missions", "LICENSE", "README.md")
#: wall seconds for pip (downloads on a cold cache) and for the example flights: hang bounds
PIP_TIMEOUT_S = 1200
RUN_TIMEOUT_S = 900
#: the fresh environment's folder, the same on every run (see the module docstring)
ENV_HOME = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "qball-sitl"
ENV_DIR = ENV_HOME / "wheel-test-venv"


def _run(argv, cwd, timeout_s, env=None) -> subprocess.CompletedProcess:
    out = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True,
                         timeout=timeout_s)
    assert out.returncode == 0, (f"{' '.join(map(str, argv))} exited with {out.returncode}:\n"
                                 f"{out.stdout[-4000:]}\n{out.stderr[-4000:]}")
    return out


@contextlib.contextmanager
def _fresh_env_dir(env_dir: Path = ENV_DIR):
    """``env_dir`` empty and this process's alone while the ``with`` body runs; removed
    afterwards (the kernels compiled from it stay in the kernel cache)."""
    env_dir.parent.mkdir(parents=True, exist_ok=True)
    with open(env_dir.with_name(env_dir.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another run's test: wait until it is done
        shutil.rmtree(env_dir, ignore_errors=True)  # what a killed run may have left
        try:
            yield env_dir
        finally:
            shutil.rmtree(env_dir, ignore_errors=True)


@pytest.fixture
def env_dir():
    with _fresh_env_dir() as path:
        yield path


@pytest.mark.slow
def test_examples_pass_from_an_installed_wheel(tmp_path, env_dir):
    src = tmp_path / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in SOURCES:
        p = REPO / name
        if p.is_dir():
            shutil.copytree(p, src / name, ignore=ignore)
        else:
            shutil.copy2(p, src / name)
    wheels = tmp_path / "wheels"
    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(wheels), str(src)],
         tmp_path, PIP_TIMEOUT_S)
    (wheel,) = wheels.glob("qball_sitl-*.whl")

    venv.EnvBuilder(with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    # --no-compile: no .pyc of the dependencies now (they are compiled as they are imported)
    _run([str(py), "-m", "pip", "install", "-q", "--no-compile", str(wheel), "pytest"], tmp_path,
         PIP_TIMEOUT_S)

    user = tmp_path / "user"  # an empty folder: no conftest, no checkout on the path
    user.mkdir()
    for example in sorted((REPO / "examples").glob("test_*.py")):
        shutil.copy2(example, user / example.name)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    where = _run([str(py), "-c", "import qball_flights, sitl; "
                  "from qball_flights.harness import shipped_config; "
                  "print(qball_flights.__file__); print(sitl.__file__); "
                  "print(shipped_config('paper_strong'))"], user, 120, env).stdout.split()
    for path in where:  # all from the new environment, none from the checkout
        assert Path(path).resolve().is_relative_to(env_dir.resolve()), where

    out = _run([str(py), "-m", "pytest", "-q", "-p", "no:cacheprovider",
                "--qball-keep-logs", str(tmp_path / "kept")], user, RUN_TIMEOUT_S, env)
    n = len(list(user.glob("test_*.py")))
    assert f"{n} passed" in out.stdout, out.stdout[-3000:]
    assert not (tmp_path / "kept").exists() or not any((tmp_path / "kept").iterdir())

    # the main job, its shipped configuration and mission found in the environment (before,
    # it looked for configs/ beside the packages and stopped), and a shipped mission by name
    bin_dir = env_dir / "bin"
    out = _run([str(bin_dir / "qball-paper-flight"), "--free-ports", "--no-plots", "-q",
                "--out", str(user / "main-job")], user, RUN_TIMEOUT_S, env)
    shared = str((env_dir / "share" / "qball-sitl").resolve())
    sitl_log = (user / "main-job" / "sitl.log").read_text()
    assert f"simulator configuration {shared}/configs/paper_strong.toml" in sitl_log, sitl_log
    table = (user / "main-job" / "table.md").read_text()
    assert f"mission {shared}/missions/paper_spiral.plan" in table, table[:2000]
    assert "## Verdict\n\n**ok**" in table, table
    out = _run([str(bin_dir / "qball-gcs"), "mission", "validate", "square"], user, 120, env)
    assert "square" in out.stdout and "valid" in out.stdout, out.stdout
