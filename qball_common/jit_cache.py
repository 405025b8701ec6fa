"""Keep numba's on-disk cache of the project's kernels consistent with their sources.

numba invalidates a cached kernel when its own file changes, but not when a kernel it calls in
another file changes, and kernels call across packages: the in-process flight loop
(``qball_flights.inprocess``) compiles the simulator's physics and the autopilot's control
into one function. So every kernel of the project is cached in one directory named by a hash of
all the kernel sources (the modules of ``sitl``, ``autopilot`` and ``qball_flights`` that
mention numba) and of the folder they are in: an edit of any of them, or the same sources in
another checkout, selects a fresh directory for all. ``configure`` must
run before any kernel module is imported (the ``sitl`` and ``autopilot`` package ``__init__``
call it; the second call does nothing). ``NUMBA_CACHE_DIR`` set by the user wins.

A first run compiles for tens of seconds, so the wait is announced: each group of kernels
(``sitl``: the simulator's, ``autopilot``: the flight stack's) leaves a marker file in the
cache directory once all its kernels are compiled (:func:`mark_ready`); a process that finds
no marker (an empty cache, or a fresh directory after an edit of a kernel source) prints one
line on stderr while it compiles (:func:`announce`), a warm start prints nothing.
"""
from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

__all__ = ["configure", "cache_dir", "current_dir", "is_ready", "mark_ready", "announce",
           "KERNEL_PACKAGES", "KERNEL_GROUPS"]

#: the packages whose numba modules make up the key
KERNEL_PACKAGES = ("sitl", "autopilot", "qball_flights")
#: shared modules the kernels read at compile time (layouts), also part of the key
KERNEL_INPUTS = ("qball_common/truth_layout.py", "qball_common/layouts.py",
                 "qball_common/mavwire.py", "qball_common/sensor_frame.py")
#: the groups of kernels that are compiled (and marked ready) together, with what they are and
#: the compile time of a first run on an idle core of a 2-core machine, s (for the notice)
KERNEL_GROUPS = {"sitl": ("the simulator's kernels", 15),
                 "autopilot": ("the flight stack's kernels", 8)}
_ROOT = Path(__file__).resolve().parents[1]
_configured: Path | None = None


def cache_dir(root: Path = _ROOT) -> Path:
    """The cache directory for the kernel sources under ``root`` as they are now."""
    digest = hashlib.sha256()
    # numba files a kernel under a name derived from its source file's absolute folder, so a
    # second checkout of the same sources elsewhere compiles its own: the key names the
    # checkout too, or that checkout would find the ready markers and compile without notice
    digest.update(str(root.resolve()).encode())
    for package in KERNEL_PACKAGES:
        here = root / package
        for src in sorted(here.rglob("*.py")):
            text = src.read_bytes()
            if b"numba" not in text:
                continue
            digest.update(src.relative_to(root).as_posix().encode())
            digest.update(text)
    for rel in KERNEL_INPUTS:
        digest.update(rel.encode())
        digest.update((root / rel).read_bytes())
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "qball-sitl"
    return base / f"kernels-{digest.hexdigest()[:16]}"


def configure() -> None:
    global _configured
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
        about_s = sum(KERNEL_GROUPS[g][1] for g in todo)
        home = where if where is not None else current_dir()
        print(f"{prog}: compiling {what} (first run, about {about_s} s; cached afterwards in "
              f"{_home_relative(home)})", file=stream or sys.stderr, flush=True)
    return todo


def _home_relative(path: Path) -> str:
    try:
        return "~/" + path.relative_to(Path.home()).as_posix()
    except ValueError:
        return str(path)
