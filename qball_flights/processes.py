"""The processes of a stack: started with their output in a log file, stopped so that none is
left behind.

:meth:`Child.start` starts a process in a session of its own (its own process group) and, on
Linux, with ``PR_SET_PDEATHSIG``: it gets SIGTERM when the process that started it dies, so a
test process killed outright does not leave its simulators running. (The kernel sends that
signal when the *thread* that forked the child ends, so a child started from any thread other
than the main one is forked by one spawner thread that lives as long as the process,
:func:`_popen`.) :func:`stop_children`
sends SIGTERM (qball-sitl and qball-autopilot close their logs and exit), waits, then SIGKILLs
whatever is left together with its process group and every process it started
(:mod:`qball_common.proctree`).
"""
from __future__ import annotations

import contextlib
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from qball_common import proctree

__all__ = ["Child", "descendants", "stop_children"]


def _load_prctl():
    """libc's prctl, looked up here and not in the forked child (no import after fork)."""
    if sys.platform != "linux":
        return None
    try:
        import ctypes
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


_PRCTL = _load_prctl()
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    """SIGTERM to this child when the thread that started it dies (Linux)."""
    _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGTERM))


_spawn_jobs: "queue.Queue | None" = None
_spawn_lock = threading.Lock()


def _spawner(jobs: "queue.Queue") -> None:  # the spawner thread: forks every child it is given
    while True:
        kwargs, done = jobs.get()
        try:
            done.append(("ok", subprocess.Popen(**kwargs)))
        except BaseException as exc:  # handed back to the thread that asked
            done.append(("error", exc))


def _popen(**kwargs) -> subprocess.Popen:
    """``subprocess.Popen(**kwargs)`` with the child tied to this process's life (module
    doc): forked here from the main thread, else by the spawner thread."""
    global _spawn_jobs
    if _PRCTL is None:
        return subprocess.Popen(**kwargs)
    kwargs["preexec_fn"] = _die_with_parent
    if threading.current_thread() is threading.main_thread():
        return subprocess.Popen(**kwargs)
    with _spawn_lock:
        if _spawn_jobs is None:
            _spawn_jobs = queue.Queue()
            threading.Thread(target=_spawner, args=(_spawn_jobs,), name="qball-spawner",
                             daemon=True).start()
        jobs = _spawn_jobs
    done: list = []
    jobs.put((kwargs, done))
    deadline = time.monotonic() + 60.0
    while not done:  # a fork takes milliseconds; bounded in case the spawner is gone
        if time.monotonic() > deadline:
            raise RuntimeError("the process spawner thread did not start the child in 60 s")
        time.sleep(0.001)
    kind, value = done[0]
    if kind == "error":
        raise value
    return value


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    _log: object | None = None

    def start(self, env: dict) -> None:
        self._log = open(self.log_path, "w", encoding="utf-8")
        self.proc = _popen(args=self.argv, stdin=subprocess.DEVNULL, stdout=self._log,
                           stderr=subprocess.STDOUT, env=env, start_new_session=True)

    def close_log(self) -> None:
        """Close the child's log file (after it exited)."""
        if self._log is not None:
            self._log.close()
            self._log = None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def tail(self, n: int = 5) -> str:
        try:
            lines = self.log_path.read_text(encoding="utf-8", errors="replace").splitlines()
        except OSError:
            return "(no log)"
        return " | ".join(line.strip() for line in lines[-n:] if line.strip()) or "(no output)"


def descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    for _ in range(10_000):  # bounded: a process tree is far smaller
        if not todo:
            break
        kids = proctree.children(todo.pop())
        out += kids
        todo += kids
    return out


def stop_children(children: Sequence[Child], timeout_s: float) -> None:
    """SIGTERM every child, wait ``timeout_s`` in all, then SIGKILL each one still running
    with its process group and every process it started."""
    trees = {}
    for c in children:
        if c.alive():
            trees[c.name] = descendants(c.proc.pid)
            with contextlib.suppress(OSError):
                c.proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    for c in children:
        if c.proc is None:
            continue
        try:
            c.proc.wait(max(0.05, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
        if c.proc.poll() is None:
            for pid in trees.get(c.name, []) + descendants(c.proc.pid):
                with contextlib.suppress(OSError):
                    os.kill(pid, signal.SIGKILL)
            with contextlib.suppress(OSError):
                os.killpg(c.proc.pid, signal.SIGKILL)
            c.proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                c.proc.wait(10.0)
        else:  # it exited: whatever it left in its group goes too
            for pid in trees.get(c.name, []):
                with contextlib.suppress(OSError):
                    os.kill(pid, signal.SIGKILL)
        c.close_log()
