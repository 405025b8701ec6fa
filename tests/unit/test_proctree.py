"""qball_common.proctree: a child with its log, stopped by SIGTERM or, when it ignores that,
by SIGKILL; its grandchildren stopped with it."""
from __future__ import annotations

import os
import signal
import sys
import time

import pytest

from qball_common.proctree import ChildProcess, children, descendants


def _wait_for(cond, timeout_s=20.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return False


def test_a_child_logs_and_exits_on_sigterm(tmp_path):
    c = ChildProcess("echo", [sys.executable, "-u", "-c",
                              "import os, time; print('hello', os.environ['QB_X']); "
                              "time.sleep(60)"], tmp_path / "c.log", env={"QB_X": "42"})
    c.start()
    assert c.alive()
    assert _wait_for(lambda: "hello 42" in c.tail())
    assert c.stop(timeout_s=10.0) == -signal.SIGTERM
    assert not c.alive()
    assert c.tail(1) == "hello 42"


def test_a_child_that_ignores_sigterm_is_killed_with_its_children(tmp_path):
    code = ("import signal, subprocess, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN);"
            "subprocess.Popen([sys.executable, '-c', 'import signal, time; "
            "signal.signal(signal.SIGTERM, signal.SIG_IGN); time.sleep(60)']);"
            "print('up', flush=True); time.sleep(60)")
    with ChildProcess("stubborn", [sys.executable, "-c", code], tmp_path / "s.log") as c:
        assert _wait_for(lambda: "up" in c.tail() and children(c.pid))
        grandchild = descendants(c.pid)[0]
        assert c.stop(timeout_s=0.5) == -signal.SIGKILL
    assert _wait_for(lambda: not _exists(grandchild))


def _exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (not reaped by its parent yet) is gone for our purpose
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def test_kill_stops_at_once_without_a_clean_stop(tmp_path):
    code = ("import signal, time; signal.signal(signal.SIGTERM, lambda *a: print('term', "
            "flush=True)); print('up', flush=True); time.sleep(60)")
    c = ChildProcess("k", [sys.executable, "-c", code], tmp_path / "k.log").start()
    assert _wait_for(lambda: "up" in c.tail())
    assert c.kill() == -signal.SIGKILL
    assert "term" not in c.tail(5)
    assert ChildProcess("never", ["true"], tmp_path / "n.log").kill() is None


def test_forwarded_output_reaches_the_stream_and_the_last_lines_are_kept(tmp_path):
    import io

    out = io.StringIO()
    c = ChildProcess("fwd", [sys.executable, "-u", "-c", "print('one'); print(); print('two')"],
                     forward_to=out).start()
    assert c.wait(20.0) == 0
    assert c.tail(5) == "one | two"  # blank lines are not kept
    assert out.getvalue() == "one\n\ntwo\n"


def test_an_appended_log_continues_over_a_restart_and_passed_fds_reach_the_child(tmp_path):
    r, w = os.pipe()
    code = (f"import os, sys; os.write({w}, b'x'); "
            f"print('run', sys.argv[1], os.getpgrp() == {os.getpgrp()})")
    c = ChildProcess("again", [sys.executable, "-c", code, "1"], tmp_path / "a.log",
                     append=True, pass_fds=(w,), new_session=False)
    try:
        c.start().wait(20.0)
        c.stop()
        c.argv[-1] = "2"
        c.start().wait(20.0)
        c.stop()
        assert os.read(r, 2) == b"xx"
    finally:
        os.close(r)
        os.close(w)
    assert c.tail(2) == "run 1 True | run 2 True"  # in our process group, both runs logged


def test_terminate_asks_several_children_at_once_and_stop_then_waits(tmp_path):
    code = "import time; print('up', flush=True); time.sleep(60)"
    kids = [ChildProcess(f"k{i}", [sys.executable, "-c", code], tmp_path / f"k{i}.log").start()
            for i in range(2)]
    assert _wait_for(lambda: all("up" in k.tail() for k in kids))
    for k in kids:
        k.terminate()
    assert [k.stop(timeout_s=10.0) for k in kids] == [-signal.SIGTERM] * 2
    with pytest.raises(ValueError, match="not both"):
        ChildProcess("x", ["true"], tmp_path / "x.log", forward_to=sys.stderr)
