"""Keep numba's on-disk cache of the project's kernels consistent with their sources.

numba invalidates a cached kernel when its own file changes, but not when a kernel it calls in
another file changes, and kernels call across packages: the in-process flight loop
(``qball_flights.inprocess``) compiles the simulator's physics and the autopilot's control
into one function; and a kernel compiles in the module-level constants of the modules it
imports (layouts, gain indices) without numba noticing an edit of those. So every kernel of the
project is cached in one directory named by a hash of all the kernel sources and of the folder
they are in: the modules of ``sitl``, ``autopilot`` and ``qball_flights`` that import numba,
every project module they import (at any depth, also inside functions), and
:data:`KERNEL_INPUTS`. An edit of any of them, or the same sources in another checkout, selects
a fresh directory for all; an edit of a module no kernel reads (a launcher, a CLI, a test) keeps
the cache. ``configure`` must
run before any kernel module is imported (the ``sitl`` and ``autopilot`` package ``__init__``
call it; the second call does nothing). ``NUMBA_CACHE_DIR`` set by the user wins. It also
installs :mod:`qball_common.jit_typing` (a compile that types each operation once).

A first run compiles for tens of seconds, so the wait is announced: each group of kernels
(``sitl``: the simulator's, ``autopilot``: the flight stack's) leaves a marker file in the
cache directory once all its kernels are compiled (:func:`mark_ready`); a process that finds
no marker (an empty cache, or a fresh directory after an edit of a kernel source) prints one
line on stderr while it compiles (:func:`announce`), a warm start prints nothing.
"""
from __future__ import annotations

import hashlib
import os
import re
import sys
from pathlib import Path

from qball_common import jit_typing

__all__ = ["configure", "cache_dir", "source_digest", "current_dir", "is_ready", "mark_ready", "announce",
           "kernel_sources", "KERNEL_PACKAGES", "KERNEL_GROUPS"]

#: the packages whose numba modules make up the key
KERNEL_PACKAGES = ("sitl", "autopilot", "qball_flights")
#: shared modules the kernels read at compile time (layouts), also part of the key
KERNEL_INPUTS = ("qball_common/truth_layout.py", "qball_common/layouts.py",
                 "qball_common/mavwire.py", "qball_common/sensor_frame.py",
                 "qball_common/jit_inner.py", "qball_common/wirebytes.py")
#: the groups of kernels that are compiled (and marked ready) together, with what they are and
#: the compile time of a first run on an idle core of a 2-core machine, s (for the notice: the
#: process started alone on an empty cache until it serves, benchmarks/bench_compile.py)
KERNEL_GROUPS = {"sitl": ("the simulator's kernels", 10),
                 "autopilot": ("the flight stack's kernels", 10)}
#: the project's packages a kernel module may import from (their modules join the key)
PROJECT_PACKAGES = ("sitl", "autopilot", "qball_flights", "qball_common")
_ROOT = Path(__file__).resolve().parents[1]
_IMPORTS_NUMBA = re.compile(rb"^[ \t]*(?:import numba\b|from numba\b)", re.M)
_FROM = re.compile(rb"^[ \t]*from[ \t]+([.\w]+)[ \t]+import[ \t]+(\([^)]*\)|[^\n#]*)", re.M)
_IMPORT = re.compile(rb"^[ \t]*import[ \t]+([\w.]+(?:[ \t]*(?:as[ \t]+\w+)?[ \t]*,[ \t]*[\w.]+)*)",
                     re.M)
_configured: Path | None = None


def _module_file(root: Path, dotted: str) -> Path | None:
    """The source file of project module ``dotted`` under ``root`` (None: not ours)."""
    parts = dotted.split(".")
    if not parts or parts[0] not in PROJECT_PACKAGES:
        return None
    base = root.joinpath(*parts)
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _imports(root: Path, src: Path, text: bytes) -> set[Path]:
    """The project modules ``src`` imports (module level or in a function; ``from X import
    name`` also counts ``X.name`` when that is a module)."""
    package = src.relative_to(root).with_suffix("").parts[:-1]
    if src.name == "__init__.py":
        package = src.relative_to(root).parts[:-1]
    out: set[Path] = set()
    for m in _FROM.finditer(text):
        mod = m.group(1).decode()
        if mod.startswith("."):
            level = len(mod) - len(mod.lstrip("."))
            if level - 1 > len(package):
                continue
            base = list(package[:len(package) - (level - 1)])
            mod = ".".join(base + ([mod.lstrip(".")] if mod.lstrip(".") else []))
        names = m.group(2).decode().strip("() \t\n").replace("\n", " ")
        for target in [mod] + [f"{mod}.{n.split()[0]}" for n in names.split(",") if n.strip()]:
            f = _module_file(root, target)
            if f is not None:
                out.add(f)
    for m in _IMPORT.finditer(text):
        for item in m.group(1).decode().split(","):
            f = _module_file(root, item.split()[0]) if item.strip() else None
            if f is not None:
                out.add(f)
    return out


def kernel_sources(root: Path = _ROOT) -> list[Path]:
    """Every source file in the key under ``root``, sorted: the modules of
    :data:`KERNEL_PACKAGES` that import numba, the project modules they import (transitively)
    and :data:`KERNEL_INPUTS`."""
    todo = []
    for package in KERNEL_PACKAGES:
        for src in sorted((root / package).rglob("*.py")):
            if _IMPORTS_NUMBA.search(src.read_bytes()):
                todo.append(src)
    todo += [root / rel for rel in KERNEL_INPUTS]
    seen: set[Path] = set()
    while todo:
        src = todo.pop()
        if src in seen:
            continue
        seen.add(src)
        todo.extend(_imports(root, src, src.read_bytes()) - seen)
    return sorted(seen)


def source_digest(root: Path = _ROOT) -> str:
    """SHA-256 (hex) of the kernel sources under ``root`` (:func:`kernel_sources`: paths
    relative to ``root`` and contents), not of where they are: what a flight's built-in code
    is, for identities that outlive a checkout (a campaign's flights)."""
    digest = hashlib.sha256()
    for src in kernel_sources(root):
        digest.update(src.relative_to(root).as_posix().encode())
        digest.update(src.read_bytes())
    return digest.hexdigest()


def cache_dir(root: Path = _ROOT) -> Path:
    """The cache directory for the kernel sources under ``root`` as they are now."""
    digest = hashlib.sha256()
    # numba files a kernel under a name derived from its source file's absolute folder, so a
    # second checkout of the same sources elsewhere compiles its own: the key names the
    # checkout too, or that checkout would find the ready markers and compile without notice
    digest.update(str(root.resolve()).encode())
    for src in kernel_sources(root):
        digest.update(src.relative_to(root).as_posix().encode())
        digest.update(src.read_bytes())
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "qball-sitl"
    return base / f"kernels-{digest.hexdigest()[:16]}"


def configure() -> None:
    global _configured
    jit_typing.install()    # a faster compile, the same code (its module says how)
    if _configured is not None or os.environ.get("NUMBA_CACHE_DIR"):
        return
    import numba

    _configured = cache_dir()
    numba.config.CACHE_DIR = str(_configured)


def current_dir() -> Path:
    """The directory the kernels of this process are cached in (``NUMBA_CACHE_DIR`` if set)."""
    user = os.environ.get("NUMBA_CACHE_DIR")
    if user:
        return Path(user)
    return _configured if _configured is not None else cache_dir()


def _marker(group: str, where: Path | None) -> Path:
    if group not in KERNEL_GROUPS:
        raise ValueError(f"unknown kernel group {group!r}; one of {', '.join(KERNEL_GROUPS)}")
    return (where if where is not None else current_dir()) / f"ready-{group}"


def is_ready(group: str, where: Path | None = None) -> bool:
    """Whether all kernels of ``group`` were compiled into the cache directory ``where``
    (default :func:`current_dir`): a start then loads them in about a second."""
    return _marker(group, where).is_file()


def mark_ready(group: str, where: Path | None = None) -> None:
    """Record that all kernels of ``group`` are in the cache (after compiling them)."""
    marker = _marker(group, where)
    marker.parent.mkdir(parents=True, exist_ok=True)
    marker.write_text("compiled\n", encoding="utf-8")


def announce(groups, prog: str, stream=None, where: Path | None = None) -> list[str]:
    """Print one line on ``stream`` (default stderr) when some of ``groups`` are not compiled
    yet, naming them, roughly how long it takes and where they are kept. Returns the groups
    to compile (empty on a warm cache: nothing is printed)."""
    todo = [g for g in groups if not is_ready(g, where)]
    if todo:
        what = " and ".join(KERNEL_GROUPS[g][0] for g in todo)
        # several groups compile side by side, one worker per core (qball_flights.precompile)
        times = [KERNEL_GROUPS[g][1] for g in todo]
        about_s = round(max(max(times), sum(times) / max(1, min(len(times), os.cpu_count() or 1))))
        home = where if where is not None else current_dir()
        print(f"{prog}: compiling {what} (first run, about {about_s} s; cached afterwards in "
              f"{_home_relative(home)})", file=stream or sys.stderr, flush=True)
    return todo


def _home_relative(path: Path) -> str:
    try:
        return "~/" + path.relative_to(Path.home()).as_posix()
    except ValueError:
        return str(path)
