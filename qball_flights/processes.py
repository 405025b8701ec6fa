"""The processes of a stack: started with their output in a log file, stopped so that none is
left behind.

:meth:`Child.start` starts a process in a session of its own (its own process group) and, on
Linux, with ``PR_SET_PDEATHSIG``: it gets SIGTERM when the process that started it dies, so a
test process killed outright does not leave its simulators running
(:func:`qball_common.proctree.popen_tied`). :func:`stop_children`
sends SIGTERM (qball-sitl and qball-autopilot close their logs and exit), waits, then SIGKILLs
whatever is left together with its process group and every process it started
(:mod:`qball_common.proctree`).
"""
from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from qball_common import proctree
from qball_common.proctree import popen_tied as _popen

__all__ = ["Child", "descendants", "stop_children"]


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
