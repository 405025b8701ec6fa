"""Child processes: finding the children of a process on Linux (``/proc``; what tests and
benchmarks use to find the flight processes a campaign worker started), and
:class:`ChildProcess`, the one way the launchers start and stop a program of the stack (argv,
environment, output to a log file; stop = SIGTERM, then SIGKILL after a timeout, for the
child's whole process group)."""
from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path
from typing import Mapping, Sequence

__all__ = ["children", "descendants", "ChildProcess"]


def children(pid: int) -> list[int]:
    """Child processes of ``pid``, of any of its threads (Linux lists children per thread: a
    flight process is started by a worker thread). Empty where ``/proc`` has no such list."""
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (children first, then theirs)."""
    out, todo = [], children(pid)
    while todo:
        p = todo.pop(0)
        out.append(p)
        todo += children(p)
    return out


class ChildProcess:
    """A program of the stack run as a child, its stdout and stderr in ``log_path``.

    :meth:`start` opens the log and starts ``argv`` (stdin from /dev/null, ``env`` added to
    this process's environment, ``cwd``) in a session of its own, so that :meth:`stop` can
    reach everything it started: SIGTERM to the process group (the programs close their logs
    and exit 0), SIGKILL to the group after ``timeout_s``, and whatever of its process tree is
    still alive after that."""

    def __init__(self, name: str, argv: Sequence[str], log_path: Path | str, *,
                 env: Mapping[str, str] | None = None, cwd: Path | str | None = None):
        self.name = name
        self.argv = list(argv)
        self.log_path = Path(log_path)
        self.env = dict(env) if env is not None else None
        self.cwd = cwd
        self.proc: subprocess.Popen | None = None
        self._log = None

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def start(self) -> "ChildProcess":
        self._log = open(self.log_path, "w", encoding="utf-8")
        env = None if self.env is None else {**os.environ, **self.env}
        self.proc = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL, stdout=self._log,
                                     stderr=subprocess.STDOUT, start_new_session=True, env=env,
                                     cwd=None if self.cwd is None else str(self.cwd))
        return self

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGTERM, SIGKILL after ``timeout_s``; the exit code (None if never started)."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            tree = descendants(self.proc.pid)
            self._signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self._signal(signal.SIGKILL)
                self.proc.wait(5.0)
            for pid in tree:  # anything that left the group and outlived its parent
                try:
                    os.kill(pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
        if self._log is not None:
            self._log.close()
            self._log = None
        return self.proc.returncode

    def kill(self) -> int | None:
        """SIGKILL to the process group at once (no clean stop); the exit code."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self._signal(signal.SIGKILL)
            try:
                self.proc.wait(10.0)
            except subprocess.TimeoutExpired:  # pragma: no cover - SIGKILL is not refused
                pass
        if self._log is not None:
            self._log.close()
            self._log = None
        return self.proc.returncode

    def _signal(self, sig: int) -> None:
        try:
            os.killpg(self.proc.pid, sig)  # its own session: the group id is its pid
        except (ProcessLookupError, PermissionError):
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                pass

    def tail(self, n: int = 5) -> str:
        """The last ``n`` lines of the log, joined by " | " ("" when there is none)."""
        try:
            lines = self.log_path.read_text(encoding="utf-8", errors="replace").splitlines()
        except OSError:
            return ""
        return " | ".join(line.strip() for line in lines[-n:])

    def __enter__(self) -> "ChildProcess":
        return self.start() if self.proc is None else self

    def __exit__(self, *exc) -> None:
        self.stop()
