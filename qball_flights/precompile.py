"""Compile every kernel of the simulator and the autopilot at once, on all cores (a first run).

    python -m qball_flights.precompile [--jobs N]

The JIT compiles the kernels of one process one after another, and a first start of
``qball-sitl`` and ``qball-autopilot`` compiles them on first use. This compiles the three
independent parts (the physics, the HIL frame encoder, the flight stack) in separate worker
processes (fresh interpreters) into the shared cache directory (:mod:`qball_common.jit_cache`),
then marks both groups ready, so that the processes started afterwards load them in about a
second. The main
job (``qball-paper-flight``) runs it when the cache is empty or stale; on a warm cache it does
nothing.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

from qball_common import jit_cache

__all__ = ["PARTS", "precompile", "main"]

#: the independent parts of the compile and the kernel group each belongs to, largest first
PARTS = (("sitl-physics", "sitl"), ("autopilot", "autopilot"), ("sitl-frame", "sitl"))


def _compile_part(part: str) -> str:
    """In a worker process: compile one part into the cache (its package configures it)."""
    if part == "sitl-physics":
        from sitl import warmup
        warmup.physics()
    elif part == "sitl-frame":
        from sitl import warmup
        warmup.frame()
    elif part == "autopilot":
        from autopilot import warmup as ap_warmup
        ap_warmup.compile_all()
    else:
        raise ValueError(f"unknown part {part!r}")
    return part


def _run_part(part: str) -> str:
    """One part in a fresh interpreter that imports only what that part compiles (not the
    caller's modules: a forked or spawned worker would import the main job's again)."""
    r = subprocess.run([sys.executable, "-m", "qball_flights.precompile", "--part", part],
                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    if r.returncode != 0:
        raise RuntimeError(f"compiling {part} failed (exit code {r.returncode}): "
                           f"{r.stdout.decode(errors='replace')[-2000:]}")
    return part


def precompile(groups=("sitl", "autopilot"), jobs: int | None = None) -> list[str]:
    """Compile the parts of ``groups`` not marked ready, ``jobs`` worker processes at a time
    (default: one per core, at most one per part), and mark the groups ready. Returns the parts
    compiled (empty on a warm cache)."""
    todo_groups = [g for g in groups if not jit_cache.is_ready(g)]
    parts = [p for p, g in PARTS if g in todo_groups]
    if not parts:
        return []
    jobs = max(1, min(len(parts), jobs or os.cpu_count() or 1))
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        done = list(pool.map(_run_part, parts))
    for g in todo_groups:
        jit_cache.mark_ready(g)
    return done


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m qball_flights.precompile",
        description="Compile the simulator's and the flight stack's kernels into the cache, "
                    "in parallel worker processes (a first run; nothing to do on a warm cache).")
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="worker processes (default: one per core)")
    p.add_argument("--part", choices=[name for name, _ in PARTS], default=None,
                   help=argparse.SUPPRESS)  # one worker's part (what precompile runs)
    args = p.parse_args(argv)
    if args.part is not None:
        _compile_part(args.part)
        return 0
    if not jit_cache.announce(("sitl", "autopilot"), "precompile"):
        print(f"precompile: the kernels are compiled (in {jit_cache.current_dir()})",
              file=sys.stderr)
        return 0
    precompile(jobs=args.jobs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
