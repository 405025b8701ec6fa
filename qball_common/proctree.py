"""Child processes: finding the children of a process on Linux (``/proc``; what tests and
benchmarks use to find the flight processes a campaign worker started), and
:class:`ChildProcess`, the one way the project starts and stops a child process (launchers,
campaign workers, benchmarks, test harnesses: argv, environment, output to a log file, to a
stream or inherited; stop = SIGTERM, then SIGKILL after a timeout, for the child's whole
process group; on Linux tied to this process's life, :func:`popen_tied`)."""
from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Mapping, Sequence, TextIO

__all__ = ["children", "descendants", "ChildProcess", "popen_tied"]

_KEPT_LINES = 5  # lines of forwarded output kept for :meth:`ChildProcess.tail`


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


def popen_tied(**kwargs) -> subprocess.Popen:
    """``subprocess.Popen(**kwargs)`` with the child tied to this process's life: on Linux
    it gets SIGTERM (``PR_SET_PDEATHSIG``) when this process dies, even by SIGKILL. The kernel
    sends that signal when the *thread* that forked the child ends, so a child asked for from
    any thread other than the main one is forked by one spawner thread that lives as long as
    the process. Elsewhere: a plain ``Popen``."""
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


class ChildProcess:
    """A program of the stack run as a child, its stdout and stderr in ``log_path``.

    :meth:`start` opens the log and starts ``argv`` (stdin from /dev/null, ``env`` added to
    this process's environment, ``cwd``) in a session of its own, so that :meth:`stop` can
    reach everything it started: SIGTERM to the process group (the programs close their logs
    and exit 0), SIGKILL to the group after ``timeout_s``, and whatever of its process tree is
    still alive after that.

    Where the output goes, one of three:

    * ``log_path``: into that file (``append=True``: a restarted child continues its file);
    * ``forward_to`` (a text stream such as ``sys.stderr``): through a pipe, line by line, by a
      reader thread that also keeps the last lines for :meth:`tail` (what ``qball-stack``
      shows of a child that failed);
    * neither: this process's own stdout and stderr.

    ``pass_fds``: file descriptors the child inherits (the pipes of a campaign's flight
    process). ``new_session=False`` keeps the child in this process's group (Ctrl-C in a
    terminal reaches it as it reaches us): signals then go to the child alone, not a group.
    A child can be started again after it exited (:meth:`start` once more). On Linux every
    child is tied to this process (:func:`popen_tied`): it gets SIGTERM when this process dies,
    even by SIGKILL, so a launcher killed outright (``qball-stack`` under a CI runner's
    ``timeout -s KILL``) leaves no simulator or autopilot flying."""

    def __init__(self, name: str, argv: Sequence[str], log_path: Path | str | None = None, *,
                 env: Mapping[str, str] | None = None, cwd: Path | str | None = None,
                 forward_to: TextIO | None = None, append: bool = False,
                 pass_fds: Sequence[int] = (), new_session: bool = True):
        if log_path is not None and forward_to is not None:
            raise ValueError("a child's output goes to a log file or is forwarded, not both")
        self.name = name
        self.argv = list(argv)
        self.log_path = None if log_path is None else Path(log_path)
        self.env = dict(env) if env is not None else None
        self.cwd = cwd
        self.forward_to = forward_to
        self.append = append
        self.pass_fds = tuple(pass_fds)
        self.new_session = new_session
        self.proc: subprocess.Popen | None = None
        self._log = None
        self._reader: threading.Thread | None = None
        self._last_lines: deque[str] = deque(maxlen=_KEPT_LINES)
        self._asked = False  # SIGTERM sent by terminate(), not to be repeated by stop()

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    @property
    def returncode(self) -> int | None:
        """The exit code once it exited (None while it runs or before it started)."""
        return self.proc.poll() if self.proc is not None else None

    def start(self) -> "ChildProcess":
        self._asked = False
        env = None if self.env is None else {**os.environ, **self.env}
        cwd = None if self.cwd is None else str(self.cwd)
        if self.forward_to is not None:
            self.proc = popen_tied(args=self.argv, stdin=subprocess.DEVNULL,
                                   stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                   text=True, errors="replace", bufsize=1,
                                   start_new_session=self.new_session, env=env, cwd=cwd,
                                   pass_fds=self.pass_fds)
            self._reader = threading.Thread(target=self._forward, args=(self.proc,),
                                            daemon=True, name=f"{self.name} output")
            self._reader.start()
            return self
        if self.log_path is not None:
            self._close_log()
            self._log = open(self.log_path, "a" if self.append else "w", encoding="utf-8")
        out = self._log  # None: this process's stdout and stderr
        self.proc = popen_tied(args=self.argv, stdin=subprocess.DEVNULL, stdout=out,
                               stderr=None if out is None else subprocess.STDOUT,
                               start_new_session=self.new_session, env=env, cwd=cwd,
                               pass_fds=self.pass_fds)
        return self

    def _forward(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:  # ends at EOF, when the child exits
            if line.strip():
                self._last_lines.append(line.rstrip())
            try:
                self.forward_to.write(line)
                self.forward_to.flush()
            except (OSError, ValueError):  # the stream is gone: keep draining the pipe
                pass

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def wait(self, timeout_s: float | None = None) -> int:
        """Wait for it to exit (TimeoutExpired after ``timeout_s``); the exit code."""
        return self.proc.wait(timeout_s)

    def signal(self, sig: int) -> None:
        """Send ``sig`` (to its process group when it has a session of its own), if it runs."""
        if self.alive():
            self._signal(sig)

    def terminate(self) -> None:
        """SIGTERM without waiting (:meth:`stop` afterwards waits, and kills after a timeout):
        to ask several children at once."""
        if self.alive():
            self._signal(signal.SIGTERM)
            self._asked = True

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGTERM, SIGKILL after ``timeout_s``; the exit code (None if never started)."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            tree = descendants(self.proc.pid)
            if not self._asked:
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
        self._finish()
        return self.proc.returncode

    def kill(self) -> int | None:
        """SIGKILL (to the process group) at once (no clean stop); the exit code."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self._signal(signal.SIGKILL)
            try:
                self.proc.wait(10.0)
            except subprocess.TimeoutExpired:  # pragma: no cover - SIGKILL is not refused
                pass
        self._finish()
        return self.proc.returncode

    def _finish(self) -> None:
        self._close_log()
        if self._reader is not None:
            self._reader.join(5.0)  # the rest of its output after it exited (a loaded machine
            # may run the reader late; only a grandchild holding the pipe open makes it wait)

    def _close_log(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None

    def _signal(self, sig: int) -> None:
        if self.new_session:
            try:
                os.killpg(self.proc.pid, sig)  # its own session: the group id is its pid
                return
            except (ProcessLookupError, PermissionError):
                pass
        try:
            self.proc.send_signal(sig)
        except ProcessLookupError:
            pass

    def tail(self, n: int = 5) -> str:
        """The last ``n`` lines of its output, joined by " | " ("" when there is none): of the
        log file, or the lines kept of forwarded output."""
        if self.forward_to is not None:
            if self._reader is not None and not self.alive():
                self._reader.join(1.0)
            lines = list(self._last_lines)
        else:
            try:
                lines = self.log_path.read_text(encoding="utf-8",
                                                errors="replace").splitlines()
            except (OSError, AttributeError):
                return ""
        return " | ".join(line.strip() for line in lines[-n:])

    def __enter__(self) -> "ChildProcess":
        return self.start() if self.proc is None else self

    def __exit__(self, *exc) -> None:
        self.stop()
