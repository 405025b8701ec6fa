"""A signal while a long-running process starts (``qball_common.cliargs.StartupSignals``):
it interrupts the start, and one that C code swallows is still remembered.

The swallowed case is what happens when SIGINT lands while numba's LLVM calls back into
Python (its object cache): ctypes drops the exception of a callback. The test makes that
happen for real, with a ctypes callback that receives the signal."""
from __future__ import annotations

import ctypes
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from qball_common.cliargs import StartupSignals



@pytest.fixture
def restore_handlers():
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    hook = sys.unraisablehook
    yield
    for s, h in saved.items():
        signal.signal(s, h)
    sys.unraisablehook = hook


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_while_starting_interrupts_the_start(sig, restore_handlers):
    early = StartupSignals()
    with pytest.raises(KeyboardInterrupt):
        os.kill(os.getpid(), sig)
        time.sleep(5.0)  # (the handler runs at once; this never ends by itself)
    assert early.pending and early.signum == sig


def test_a_signal_swallowed_by_a_c_callback_is_still_pending_and_not_printed(
        restore_handlers, capsys):
    early = StartupSignals()
    seen = []

    @ctypes.CFUNCTYPE(None)
    def callback():  # as LLVM's object-cache notification into numba
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(1000):  # the handler runs here and raises inside the callback
            time.sleep(0.001)
        seen.append("not interrupted")

    assert not early.cut_short(RuntimeError("an error of its own"))
    # When C code calls it (ctypes drops the callback's exception)
    ctypes.cast(callback, ctypes.CFUNCTYPE(None))()
    # Then the start went on, but the signal is pending, and nothing was printed for it
    assert seen == [] and early.pending
    assert "KeyboardInterrupt" not in capsys.readouterr().err
    # and the error the unfinished compile raises next is the start cut short by it (seen in
    # CI: numba's RuntimeError "no compiled object yet for <Library ...>" when its object-code
    # callback was the one interrupted)
    assert early.cut_short(RuntimeError("no compiled object yet"))
    assert not early.cut_short(SystemExit(3))


def test_the_stop_handlers_take_over_until_the_end_and_the_old_ones_come_back(
        restore_handlers):
    """(found by review: the run phase put back the start's handlers while it shut down, so a
    signal then said "while starting: stopped" and exit 0 whatever the run returned, and the
    start's handlers and unraisable hook were never taken away)"""
    def before(_signum, _frame):
        raise AssertionError("the handler from before ran")
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, before)
    hook = sys.unraisablehook
    stops = []
    with StartupSignals() as early:
        assert sys.unraisablehook is not hook
        early.on_stop(stops.append)
        # a signal in the run, and another during the shutdown: each a stop, no interrupt
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
        assert stops == [signal.SIGTERM, signal.SIGINT] and not early.pending
    # and once the process is done, the handlers and the hook from before are back
    assert all(signal.getsignal(s) is before for s in (signal.SIGINT, signal.SIGTERM))
    assert sys.unraisablehook is hook


def test_a_signal_the_start_did_not_see_cuts_it_short_once_it_is_done(restore_handlers):
    """A signal whose KeyboardInterrupt C code swallowed: the start goes on, and ends as if
    interrupted when the process would begin its run (seen in CI: the run began, stopped at
    once, and the process exited without the line that says why)."""
    with StartupSignals() as early:
        early.signum = signal.SIGTERM  # (as :meth:`_on_signal` leaves it when swallowed)
        with pytest.raises(KeyboardInterrupt):
            early.stop_event()
        assert early.cut_short(KeyboardInterrupt())


def _start_and_signal(script: str, sig: int, tmp_path: Path) -> tuple[int, str]:
    """Start ``script`` on an empty kernel cache, and signal it 1 s after it said it compiles
    (so the signal lands in its main, while it starts)."""
    code = f"import sys; sys.argv[0] = {script!r}; from {script.replace('qball-', '')}.cli " \
           f"import main; sys.exit(main(['--instance', '47']))"
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "empty_cache"), PYTHONUNBUFFERED="1")
    p = subprocess.Popen([sys.executable, "-c", code], cwd=tmp_path, stdin=subprocess.DEVNULL,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    lines = []
    try:
        deadline = time.monotonic() + 120.0
        for line in p.stdout:  # (ends when the process does)
            lines.append(line)
            if "compiling" in line or time.monotonic() > deadline:
                break
        time.sleep(1.0)
        p.send_signal(sig)
        out, _ = p.communicate(timeout=60.0)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    return p.returncode, "".join(lines) + out


@pytest.mark.parametrize("script", ["qball-autopilot", "qball-sitl"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_while_the_kernels_compile_stops_the_process_with_one_line(script, sig,
                                                                           tmp_path):
    """Ctrl-C (or a CI job's SIGTERM) while a first run compiles: the process stops at once,
    says so on one line and exits 0 (a traceback and exit -2 or -15 before)."""
    rc, out = _start_and_signal(script, sig, tmp_path)
    assert "compiling" in out, out[-2000:]
    assert rc == 0, (rc, out[-2000:])
    assert f"{script}: {signal.Signals(sig).name} while starting: stopped" in out, out[-2000:]
    assert "Traceback" not in out and "Exception ignored" not in out, out[-2000:]
