"""Keep numba's on-disk cache of this package's kernels consistent with their sources.

numba invalidates a cached kernel when its own file changes, but not when a kernel it calls
(in another file) changes. This package therefore caches its kernels in a directory named by a
hash of its kernel sources (the modules that use numba): any edit of one selects a fresh
directory. Must run before any kernel
module is imported (the package ``__init__`` calls it). ``NUMBA_CACHE_DIR`` set by the user
wins.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path


def configure(package_dir: str, package: str) -> None:
    import numba

    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    here = Path(package_dir)
    digest = hashlib.sha256()
    for src in sorted(here.rglob("*.py")):
        text = src.read_bytes()
        if b"numba" not in text or src.name == "_jit_cache.py":
            continue
        digest.update(src.relative_to(here).as_posix().encode())
        digest.update(text)
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "qball-sitl"
    numba.config.CACHE_DIR = str(base / f"{package}-{digest.hexdigest()[:16]}")
