"""A stack's children die with the process that started them (qball_flights.processes), from
whichever thread they were started, and only then: real processes, killed outright."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="PR_SET_PDEATHSIG is Linux's")

#: a parent that starts one sleeping child with qball_flights.processes.Child, from the main
#: thread or from a thread that then ends, prints the child's pid and waits to be killed
PARENT = r"""
import sys, threading, time
from pathlib import Path
from qball_flights.processes import Child
c = Child("sleeper", [sys.executable, "-c", "import time; time.sleep(60)"],
          Path(sys.argv[2]))
if sys.argv[1] == "thread":
    t = threading.Thread(target=c.start, args=(None,))
    t.start()
    t.join()  # the thread that asked for the child is gone from here on
else:
    c.start(None)
print(c.proc.pid, flush=True)
time.sleep(60)
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _start_parent(tmp_path, where: str) -> tuple[subprocess.Popen, int]:
    parent = subprocess.Popen([sys.executable, "-c", PARENT, where, str(tmp_path / "c.log")],
                              cwd=REPO, stdout=subprocess.PIPE, text=True,
                              env=dict(os.environ, PYTHONPATH=str(REPO)))
    line = parent.stdout.readline()
    assert line.strip().isdigit(), line
    return parent, int(line)


def _wait_gone(pid: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not _alive(pid):
            return True
        time.sleep(0.02)
    return False


@pytest.mark.parametrize("where", ["main", "thread"])
def test_the_child_dies_with_its_parent_process(tmp_path, where):
    parent, child = _start_parent(tmp_path, where)
    try:
        time.sleep(0.3)
        assert _alive(child), "the child ended although its parent lives"
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        assert _wait_gone(child, 10.0), f"child {child} outlived its parent (started from {where})"
    finally:
        parent.kill()
        parent.wait(10)
        if _alive(child):
            os.kill(child, signal.SIGKILL)


def test_a_child_outlives_the_thread_that_started_it(tmp_path):
    """The kernel's death signal follows the forking thread: the child of a thread that ended
    must still run while its process does."""
    parent, child = _start_parent(tmp_path, "thread")
    try:
        time.sleep(1.0)  # the starting thread ended before the pid was printed
        assert _alive(child)
    finally:
        parent.kill()
        parent.wait(10)
        _wait_gone(child, 10.0)
        if _alive(child):
            os.kill(child, signal.SIGKILL)
