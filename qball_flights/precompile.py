"""Compile every kernel of the simulator and the autopilot at once, on all cores (a first run).

    python -m qball_flights.precompile [--jobs N]

The JIT compiles the kernels of one process one after another, and a first start of
``qball-sitl`` and ``qball-autopilot`` compiles them on first use. This splits the compile into
four independent parts (:data:`PARTS`: the physics, the HIL frame encoder, the flight core, the
autopilot's HIL codec), shares them out over one worker process per core (fresh interpreters,
each compiling its parts one after the other; :func:`schedule`), all into the shared cache
directory (:mod:`qball_common.jit_cache`), then marks both groups ready, so that the processes
started afterwards load them in about a second. The main job (``qball-paper-flight``),
``qball-stack`` and the test session run it when the cache is empty or stale; on a warm cache
it does nothing.
"""
from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

from qball_common import jit_cache

__all__ = ["PARTS", "WORKER_START_S", "schedule", "precompile", "main"]

#: the independent parts of the compile: name (``PACKAGE-NAME``: ``PACKAGE.warmup.NAME()``
#: compiles it), the kernel group it belongs to, and what it costs, s: the wall time of
#: ``python -m qball_flights.precompile --part NAME`` on an empty cache and an idle core of a
#: 2-core machine less :data:`WORKER_START_S` (medians of 3, with :mod:`qball_common.jit_typing`
#: and the helpers of :mod:`qball_common.jit_inner`); only their ratios matter (:func:`schedule`)
PARTS = (("sitl-physics", "sitl", 6.6), ("autopilot-core", "autopilot", 6.3),
         ("sitl-frame", "sitl", 2.6), ("autopilot-codec", "autopilot", 1.8))
#: what a worker pays once before its first part, s: the interpreter, numba's import and its
#: first compile's set-up (the same machine)
WORKER_START_S = 1.2
_COST = {name: cost for name, _, cost in PARTS}


def schedule(parts, jobs: int) -> list[list[str]]:
    """Share ``parts`` (names of :data:`PARTS`) out over at most ``jobs`` workers: the largest
    first, each to the worker with the least work so far (the longest-processing-time rule; a
    worker's work is :data:`WORKER_START_S` plus its parts; with two workers and these four
    parts, physics + codec beside core + frame). Returns each worker's parts, in the order it
    compiles them; no empty worker."""
    if jobs < 1:
        raise ValueError(f"jobs must be at least 1, not {jobs}")
    unknown = [p for p in parts if p not in _COST]
    if unknown:
        raise ValueError(f"unknown part(s) {', '.join(map(repr, unknown))}; "
                         f"known: {', '.join(_COST)}")
    workers: list[list[str]] = [[] for _ in range(min(jobs, len(parts)))]
    load = [WORKER_START_S] * len(workers)
    for part in sorted(parts, key=lambda p: -_COST[p]):
        k = load.index(min(load))
        workers[k].append(part)
        load[k] += _COST[part]
    return workers


def _compile_part(part: str) -> str:
    """In a worker process: compile one part into the cache (its package configures it). A
    part ``PACKAGE-NAME`` is ``PACKAGE.warmup.NAME()``."""
    if part not in _COST:
        raise ValueError(f"unknown part {part!r}")
    package, name = part.split("-", 1)
    getattr(importlib.import_module(f"{package}.warmup"), name)()
    return part


def _run_worker(parts: list[str]) -> list[str]:
    """One worker: its parts in a fresh interpreter that imports only what they compile (not the
    caller's modules: a forked or spawned worker would import the main job's again)."""
    argv = [sys.executable, "-m", "qball_flights.precompile"]
    for part in parts:
        argv += ["--part", part]
    r = subprocess.run(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    if r.returncode != 0:
        raise RuntimeError(f"compiling {', '.join(parts)} failed (exit code {r.returncode}): "
                           f"{r.stdout.decode(errors='replace')[-2000:]}")
    return parts


def precompile(groups=("sitl", "autopilot"), jobs: int | None = None) -> list[str]:
    """Compile the parts of ``groups`` not marked ready in ``jobs`` worker processes at once
    (default: one per core), and mark the groups ready. Returns the parts compiled (empty on a
    warm cache)."""
    todo_groups = [g for g in groups if not jit_cache.is_ready(g)]
    parts = [p for p, g, _ in PARTS if g in todo_groups]
    if not parts:
        return []
    workers = schedule(parts, jobs or os.cpu_count() or 1)
    with ThreadPoolExecutor(max_workers=len(workers)) as pool:
        done = [p for ps in pool.map(_run_worker, workers) for p in ps]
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
    p.add_argument("--part", choices=list(_COST), action="append", default=None,
                   help=argparse.SUPPRESS)  # one worker's parts (what precompile runs)
    args = p.parse_args(argv)
    if args.jobs is not None and args.jobs < 1:
        p.error(f"--jobs must be at least 1, not {args.jobs}")
    if args.part is not None:
        for part in args.part:
            _compile_part(part)
        return 0
    if not jit_cache.announce(("sitl", "autopilot"), "precompile"):
        print(f"precompile: the kernels are compiled (in {jit_cache.current_dir()})",
              file=sys.stderr)
        return 0
    precompile(jobs=args.jobs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
