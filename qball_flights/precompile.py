"""Compile every kernel of the simulator and the autopilot at once, on all cores (a first run).

    python -m qball_flights.precompile [--jobs N]

The JIT compiles the kernels of one process one after another, and a first start of
``qball-sitl`` and ``qball-autopilot`` compiles them on first use. This splits the compile into
four independent parts (:data:`PARTS`: the physics, the HIL frame encoder, the flight core, the
autopilot's HIL codec), shares them out over one worker process per core (each compiling its
parts one after the other; :func:`schedule`), all into the shared cache directory
(:mod:`qball_common.jit_cache`), then marks both groups ready, so that the processes started
afterwards load them in about a second. The main job (``qball-paper-flight``),
``qball-stack`` and the test session run it when the cache is empty or stale; on a warm cache
it does nothing.

A worker is forked from the calling process when that is safe (Linux, no other Python thread,
no zenoh session: a fork copies only the calling thread, so a lock another thread held would
stay held in the child): it starts with numba imported and the cache configured, where a
fresh interpreter pays the interpreter's and numba's start first. Otherwise (or with
``QBALL_PRECOMPILE_FORK=0``) each worker is a fresh interpreter,
``python -m qball_flights.precompile --part NAME ...``. Either way a worker compiles its parts
into the cache and exits; the kernels are the same.
"""
from __future__ import annotations

import argparse
import gc
import importlib
import os
import signal
import subprocess
import sys
import tempfile
import threading
import traceback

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


def _fork_ok() -> bool:
    """Whether a worker may be forked from this process (module doc)."""
    return (sys.platform.startswith("linux") and hasattr(os, "fork")
            and os.environ.get("QBALL_PRECOMPILE_FORK", "1") != "0"
            and threading.active_count() == 1 and "zenoh" not in sys.modules)


class _Worker:
    """One worker process compiling ``parts`` one after the other (module doc): forked from
    this process (``fork``) or a fresh interpreter. Its output goes to a temporary file, shown
    when it fails."""

    def __init__(self, parts: list[str], fork: bool):
        self.parts = parts
        self._out = tempfile.TemporaryFile()
        self._proc = None
        self._pid = None
        self._code = None
        if not fork:
            argv = [sys.executable, "-m", "qball_flights.precompile"]
            for part in parts:
                argv += ["--part", part]
            self._proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=self._out,
                                          stderr=subprocess.STDOUT)
            return
        for stream in (sys.stdout, sys.stderr):  # nothing buffered goes out twice
            if stream is not None:
                stream.flush()
        # the caller's objects out of the collector's reach in the worker: a collection there
        # would write to every one of them and so copy the caller's memory page by page
        gc.freeze()
        pid = -1
        try:
            pid = os.fork()
        finally:
            if pid != 0:
                gc.unfreeze()
        if pid == 0:  # the worker: compile, then exit without the caller's exit handlers
            code = 1
            try:
                signal.signal(signal.SIGINT, signal.SIG_DFL)
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
                os.dup2(self._out.fileno(), 1)
                os.dup2(self._out.fileno(), 2)
                # (the caller's sys.stdout / sys.stderr need not be those descriptors)
                sys.stdout = sys.stderr = open(2, "w", buffering=1, closefd=False)
                for part in parts:
                    _compile_part(part)
                code = 0
            except BaseException:  # noqa: BLE001 - reported by the exit code and the output
                traceback.print_exc()
            finally:
                try:
                    for stream in (sys.stdout, sys.stderr):
                        if stream is not None:
                            stream.flush()
                finally:
                    os._exit(code)
        self._pid = pid

    def wait(self) -> None:
        """Until the worker exits; RuntimeError with its output when it failed."""
        if self._proc is not None:
            self._code = self._proc.wait()
        else:
            self._code = os.waitstatus_to_exitcode(os.waitpid(self._pid, 0)[1])
        if self._code != 0:
            self._out.seek(0)
            text = self._out.read().decode(errors="replace")
            raise RuntimeError(f"compiling {', '.join(self.parts)} failed (exit code "
                               f"{self._code}): {text[-2000:]}")

    def stop(self) -> None:
        """Kill the worker if it still runs (the caller was interrupted or another failed)."""
        if self._code is None:
            if self._proc is not None:
                self._proc.kill()
                self._proc.wait()
            else:
                try:
                    os.kill(self._pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                os.waitpid(self._pid, 0)
            self._code = -signal.SIGKILL
        self._out.close()


def precompile(groups=("sitl", "autopilot"), jobs: int | None = None) -> list[str]:
    """Compile the parts of ``groups`` not marked ready in ``jobs`` worker processes at once
    (default: one per core), and mark the groups ready. Returns the parts compiled (empty on a
    warm cache)."""
    todo_groups = [g for g in groups if not jit_cache.is_ready(g)]
    parts = [p for p, g, _ in PARTS if g in todo_groups]
    if not parts:
        return []
    fork = _fork_ok()
    workers: list[_Worker] = []
    try:
        for share in schedule(parts, jobs or os.cpu_count() or 1):
            workers.append(_Worker(share, fork))
        for w in workers:
            w.wait()
    finally:
        for w in workers:
            w.stop()
    for g in todo_groups:
        jit_cache.mark_ready(g)
    return [p for w in workers for p in w.parts]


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
