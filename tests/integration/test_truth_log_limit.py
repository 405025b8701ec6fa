"""qball-sitl --truth-log with --truth-log-max-mb: the log stops at its size limit with a
message, the flight goes on, and the file reads back (a real qball-sitl process, stepped in
lockstep by the raw-pymavlink test autopilot of test_sitl_bridge over UDP on 127.0.0.1)."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from sitl import layout as ly
from qball_common.truthlog import HEADER_BYTES, ROW_BYTES, read_truth_log
from test_sitl_bridge import REPO, autopilots, start_sitl  # noqa: F401  (fixtures)


def test_truth_log_stops_at_its_size_limit_and_the_flight_goes_on(start_sitl, autopilots,
                                                                   tmp_path):
    """Given qball-sitl with --truth-log-max-mb 0.01 (10 000 bytes: the header and 29 rows),
    when the test autopilot flies 100 HIL steps (motors off, on the ground),
    then all 100 steps are answered in exact lockstep (the flight goes on), the SITL says
    once that the truth log reached its size limit, the file is 16 + 29 x 336 bytes and
    reads back as the first 29 steps (step counters 4, 8, ..., 116, the vehicle at rest),
    and the SITL exits 0 on SIGTERM."""
    truth = tmp_path / "truth.bin"
    sitl = start_sitl("--speed", "max", "--truth-log", str(truth), "--truth-log-max-mb", "0.01")
    ap = autopilots(sitl.hil_port)
    ap.connect()
    ap.fly(100)  # asserts the lockstep of every step
    line = sitl.wait_log("reached its size limit", timeout=5.0)
    assert "after 29 rows" in line and "WARNING" in line
    code = sitl.stop()
    assert code == 0
    assert sum("reached its size limit" in ln for ln in sitl.lines) == 1
    n_rows = (10_000 - HEADER_BYTES) // ROW_BYTES
    assert n_rows == 29
    assert truth.stat().st_size == HEADER_BYTES + n_rows * ROW_BYTES
    lg = read_truth_log(truth)
    np.testing.assert_array_equal(lg.state[:, ly.X_STEP], 4.0 * np.arange(1, n_rows + 1))
    assert np.all(lg.state[:, ly.X_POS:ly.X_POS + 3] == 0.0)


@pytest.mark.parametrize("value", ["0", "-5", "nan", "lots"])
def test_bad_truth_log_limit_exits_2_with_a_one_line_error(value):
    r = subprocess.run([sys.executable, "-m", "sitl.cli", "--truth-log-max-mb", value],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "--truth-log-max-mb" in r.stderr and "Traceback" not in r.stderr
