"""``qball-experiment`` interrupted: Ctrl-C (SIGINT to the whole process group, as a terminal
sends it) or a CI job's SIGTERM to the main process stops the run with one line and exit code
130, ends every worker process, prints no traceback and writes no table (found by review: the
pool's workers printed KeyboardInterrupt and BrokenPipeError tracebacks, the main process
died by the signal without a word)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.xdist_group("experiment_interrupt")


def _alive_in_group(pgid: int) -> list[int]:
    """Processes of the group still running (zombies waiting to be reaped left out)."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if int(fields[2]) == pgid and fields[0] != "Z":
            out.append(int(entry))
    return out


@pytest.mark.parametrize("how", ["SIGINT to the group", "SIGTERM to the main process"])
def test_an_interrupted_experiment_stops_with_one_line_and_no_worker_left(how, tmp_path):
    out_dir = tmp_path / "out"
    cmd = [sys.executable, "-c", "import sys; sys.argv[0] = 'qball-experiment'; "
           "from qball_experiments.experiment import main; sys.exit(main())",
           "paper", "--seeds", "400", "--wind", "strong", "--jobs", "2", "--out", str(out_dir)]
    err_path = tmp_path / "stderr.txt"
    with open(err_path, "w") as err:
        p = subprocess.Popen(cmd, cwd=REPO, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                             stderr=err, start_new_session=True)
        try:
            # When the flights are under way: both workers up, then a few seconds of flying
            # (1600 flights take about a minute on 2 cores)
            deadline = time.monotonic() + 120.0
            while time.monotonic() < deadline and p.poll() is None:
                if len(_alive_in_group(p.pid)) >= 3:
                    break
                time.sleep(0.2)
            time.sleep(5.0)
            assert p.poll() is None, err_path.read_text()[-2000:]
            if how.startswith("SIGINT"):
                os.killpg(p.pid, signal.SIGINT)
            else:
                p.send_signal(signal.SIGTERM)
            rc = p.wait(timeout=60.0)
        finally:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
    # Then: exit 130, one line that says so, no traceback, no table, no process left
    text = err_path.read_text()
    assert rc == 130, text[-2000:]
    assert "qball-experiment: interrupted (no tables written)" in text
    assert "Traceback" not in text and "leaked" not in text, text[-3000:]
    assert not list(out_dir.glob("*.md")) and not list(out_dir.glob("*.csv"))
    deadline = time.monotonic() + 10.0
    while _alive_in_group(p.pid) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _alive_in_group(p.pid) == []
