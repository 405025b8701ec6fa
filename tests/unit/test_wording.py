"""The ground station counts in its messages with the right number of the noun, and says how a
child process ended."""
from qball_common.wording import counted


def test_counted_singular_and_plural():
    assert counted(1, "item") == "1 item"
    assert counted(0, "item") == "0 items"
    assert counted(2, "parameter") == "2 parameters"
    assert counted(1, "entry", "entries") == "1 entry"
    assert counted(5, "entry", "entries") == "5 entries"


def test_exited_names_the_signal_that_ended_a_process():
    import subprocess
    import sys

    from qball_common.wording import exited
    p = subprocess.run([sys.executable, "-c",
                        "import os, signal; os.kill(os.getpid(), signal.SIGKILL)"])
    assert exited(p.returncode) == "was killed by SIGKILL (exit code -9)"
    p = subprocess.run([sys.executable, "-c", "raise SystemExit(3)"])
    assert exited(p.returncode) == "exited with code 3"
    assert exited(0) == "exited with code 0"
    assert exited(None) == "is still running"
    assert exited(-200) == "was killed by signal 200 (exit code -200)"
