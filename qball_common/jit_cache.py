"""Keep numba's on-disk cache of the project's kernels consistent with their sources.

numba invalidates a cached kernel when its own file changes, but not when a kernel it calls in
another file changes, and kernels call across packages: the in-process flight loop
(``qball_flights.inprocess``) compiles the simulator's physics and the autopilot's control
into one function. So every kernel of the project is cached in one directory named by a hash of
all the kernel sources (the modules of ``sitl``, ``autopilot`` and ``qball_flights`` that
mention numba): an edit of any of them selects a fresh directory for all. ``configure`` must
run before any kernel module is imported (the ``sitl`` and ``autopilot`` package ``__init__``
call it; the second call does nothing). ``NUMBA_CACHE_DIR`` set by the user wins.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

__all__ = ["configure", "cache_dir", "KERNEL_PACKAGES"]

#: the packages whose numba modules make up the key
KERNEL_PACKAGES = ("sitl", "autopilot", "qball_flights")
#: shared modules the kernels read at compile time (layouts), also part of the key
KERNEL_INPUTS = ("qball_common/truth_layout.py", "qball_common/layouts.py",
                 "qball_common/mavwire.py", "qball_common/sensor_frame.py")
_ROOT = Path(__file__).resolve().parents[1]
_configured: Path | None = None


def cache_dir(root: Path = _ROOT) -> Path:
    """The cache directory for the kernel sources under ``root`` as they are now."""
    digest = hashlib.sha256()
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
