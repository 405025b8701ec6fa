"""A signal while a long-running process starts (``qball_common.cliargs.StartupSignals``):
it interrupts the start, and one that C code swallows is still remembered.

The swallowed case is what happens when SIGINT lands while numba's LLVM calls back into
Python (its object cache): ctypes drops the exception of a callback. The test makes that
happen for real, with a ctypes callback that receives the signal."""
from __future__ import annotations

import ctypes
import os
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

    # When C code calls it (ctypes drops the callback's exception)
    ctypes.cast(callback, ctypes.CFUNCTYPE(None))()
    # Then the start went on, but the signal is pending, and nothing was printed for it
    assert seen == [] and early.pending
    assert "KeyboardInterrupt" not in capsys.readouterr().err


def _start_and_signal(script: str, sig: int, after_s: float, tmp_path: Path):
    code = f"import sys; sys.argv[0] = {script!r}; from {script.replace('qball-', '')}.cli " \
           f"import main; sys.exit(main(['--instance', '47']))"
    p = subprocess.Popen([sys.executable, "-c", code], cwd=tmp_path, stdin=subprocess.DEVNULL,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        time.sleep(after_s)
        p.send_signal(sig)
        out, _ = p.communicate(timeout=30.0)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    return p.returncode, out


@pytest.mark.parametrize("script", ["qball-autopilot", "qball-sitl"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_at_any_moment_of_the_start_stops_the_process(script, sig, tmp_path):
    """However early the signal comes, the process ends (it once kept running after a Ctrl-C
    its JIT swallowed), and once its own code runs, without a traceback and with exit 0."""
    in_main = 0
    for after_s in (0.05, 0.8, 1.6, 3.0, 5.0):
        rc, out = _start_and_signal(script, sig, after_s, tmp_path)
        if rc != 0 and ", in main\n" not in out:
            # still importing the packages, before main: the interpreter's default action (a
            # KeyboardInterrupt there may surface as numpy's ImportError)
            continue
        in_main += 1
        assert rc == 0, (after_s, rc, out[-2000:])
        assert "Traceback" not in out and "Exception ignored" not in out, (after_s, out[-2000:])
    assert in_main >= 2  # the later signals came while main started (or ran)
