"""A full disk under the logs: the flight goes on without them.

Given ``qball-sitl --truth-log /dev/full`` and ``qball-autopilot --tlog /dev/full
--experiment paper`` (every write fails with ENOSPC, as on a full disk) on free loopback ports,
in lockstep at ``--speed max``, When the SITL flies to ``--stop-at``, Then it steps every HIL
step and exits 0, the autopilot serves all along and exits 0 on SIGTERM, each log says once
that its file stopped (naming the error) and neither holds a traceback. Every wait is bounded;
both processes are killed at teardown.
"""
from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from qball_common import truth_layout as ly
from qball_common.truthlog import TruthLogWriter
from test_stack import stack, start  # noqa: F401  (fixtures used here)

pytestmark = pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full (Linux)")

STOP_AT_S = 6.0
FLIGHT_WALL_S = 120.0  # wall: a 6 s lockstep flight takes about a second; a hang bound


def test_a_full_disk_ends_the_logs_not_the_flight(stack):
    sitl = stack.start_sitl("--speed", "max", "--truth-log", "/dev/full", "--stop-at",
                            str(STOP_AT_S))
    ap = stack.start_autopilot("--tlog", "/dev/full", "--experiment", "paper")
    assert sitl.wait(FLIGHT_WALL_S) == 0, sitl.text()[-3000:]
    assert ap.alive(), ap.text()[-3000:]
    ap.signal(signal.SIGTERM)
    assert ap.wait(30.0) == 0, ap.text()[-3000:]
    s, a = sitl.text(), ap.text()
    assert "Traceback" not in s and "Traceback" not in a, (s[-3000:], a[-3000:])
    assert s.count("truth log /dev/full: [Errno 28]") == 1, s[-3000:]
    assert "the flight goes on" in s
    assert a.count("tlog /dev/full: [Errno 28]") == 1, a[-3000:]
    steps = int(STOP_AT_S * 250)
    assert f"stopped after {steps} HIL steps" in s, s[-2000:]
    assert f"stopped after {steps} control steps" in a, a[-2000:]


def test_a_truth_log_writer_on_a_full_disk_stops_with_the_error():
    w = TruthLogWriter("/dev/full")
    X, aux, u = np.zeros(ly.N_STATE), np.zeros(ly.N_AUX), np.zeros(4)
    written = [w.write(X, aux, u) for _ in range(200)]  # 67 kB: past the file's buffer
    assert w.stopped and w.error is not None and w.error.errno == 28
    assert written[-1] is False and not any(written[written.index(False):])
    w.close()  # no exception: the last buffered rows are lost, said once
