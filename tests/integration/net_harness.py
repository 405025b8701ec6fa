"""Helpers shared by the integration tests: free loopback ports, bounded waits, and the
subprocesses they start (output in a file, killed at teardown)."""
from __future__ import annotations

import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from qball_common.net import free_tcp_port, free_udp_ports  # noqa: F401 (re-exported)
from qball_common.proctree import ChildProcess

REPO = Path(__file__).resolve().parents[2]


class Proc:
    """A child (:class:`qball_common.proctree.ChildProcess`) with stdout + stderr in a file (no
    pipe to fill up), run from the repo in the test's process group."""

    def __init__(self, name: str, argv: list[str], log_path: Path):
        self.name = name
        self.argv = argv
        self.log_path = log_path
        self.child = ChildProcess(name, argv, log_path, cwd=REPO,
                                  env={"PYTHONUNBUFFERED": "1"}, new_session=False).start()
        self.proc = self.child.proc

    @property
    def pid(self) -> int:
        return self.child.pid

    def alive(self) -> bool:
        return self.child.alive()

    def text(self) -> str:
        return self.log_path.read_text(encoding="utf-8", errors="replace")

    def wait_log(self, pattern: str, timeout: float, start: int = 0) -> re.Match:
        """Wait for ``pattern`` in the output after character ``start``; returns the match.
        Gives up early when the process has exited without printing it."""
        deadline = time.monotonic() + timeout
        rx = re.compile(pattern)
        for _ in range(int(timeout / 0.02) + 2):
            m = rx.search(self.text(), start)
            if m:
                return m
            if time.monotonic() > deadline or not self.alive():
                break
            time.sleep(0.02)
        m = rx.search(self.text(), start)
        if m:
            return m
        raise AssertionError(f"{self.name}: no output matching {pattern!r} within {timeout} s:\n"
                             f"{self.text()[-4000:]}")

    def wait(self, timeout: float) -> int:
        return self.child.wait(timeout)

    def signal(self, sig: int) -> None:
        self.child.signal(sig)

    def kill(self) -> None:
        self.child.kill()


class Procs:
    """Starts :class:`Proc` s with their logs under ``tmp``; :meth:`close` kills them all and
    prints their output (pytest shows it for a failed test)."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.procs: list[Proc] = []

    def start(self, name: str, argv: list[str]) -> Proc:
        safe = re.sub(r"[^A-Za-z0-9_.-]", "_", name)
        p = Proc(name, argv, self.tmp / f"{len(self.procs):02d}-{safe}.log")
        self.procs.append(p)
        return p

    def close(self) -> None:
        for p in self.procs:
            p.kill()
        for p in self.procs:
            print(f"--- {p.name}: exit {p.proc.returncode} ---\n{p.text()[-3000:]}")


def wait_tcp(port: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise AssertionError(f"nothing listens on 127.0.0.1:{port} after {timeout_s} s")


def wait_for(cond, timeout_s: float, what: str, step_s: float = 0.02):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(step_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


class PopenProcs:
    """Children with their output in ``tmp/NAME.log`` (appended: a restarted child of the same
    name continues its file); :meth:`start` returns the child's :class:`subprocess.Popen` for
    tests that poll and signal it; :meth:`kill_all` resumes stopped ones (a test may have
    frozen one with SIGSTOP) and kills them all."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.children: list[ChildProcess] = []
        self.items: list[tuple[subprocess.Popen, Path]] = []  # (Popen, its log) per start

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        child = ChildProcess(name, argv, self.tmp / f"{name}.log", cwd=REPO, append=True,
                             new_session=False).start()
        self.children.append(child)
        self.items.append((child.proc, child.log_path))
        return child.proc

    def log(self, p: subprocess.Popen) -> str:
        return next((path.read_text(errors="replace") for q, path in self.items if q is p), "")

    def kill_all(self) -> None:
        for c in self.children:
            c.signal(signal.SIGCONT)
        for c in self.children:
            c.kill()


def start_router(procs: PopenProcs) -> str:
    """A qball-router on a free loopback port, up and listening; returns its endpoint."""
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    procs.start("router", [sys.executable, "-m", "gcs_tools.router", "--listen", ep,
                           "--log-level", "WARNING"])
    wait_tcp(port, 20.0)
    return ep


class TakenLinkPorts:
    """A stand-in for ``free_udp_ports`` in a harness module (monkeypatched there): the first
    choice's port ``index`` (default 2: a stack's GCS link, after hil and sim-control) is one
    another socket holds (:attr:`busy`), as if another program took it between the choice and
    the process meant for it; every choice is kept in :attr:`chosen`. Close it at the end."""

    def __init__(self, index: int = 2):
        self.index = index
        self._taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._taken.bind(("127.0.0.1", 0))
        self.busy = self._taken.getsockname()[1]
        self.chosen: list[list[int]] = []

    def __call__(self, n: int, host: str = "127.0.0.1") -> list[int]:
        ports = free_udp_ports(n, host)
        if not self.chosen:
            ports[self.index] = self.busy
        self.chosen.append(list(ports))
        return ports

    def close(self) -> None:
        self._taken.close()
