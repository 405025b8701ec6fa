"""The autopilot's simulator-link watch while the simulator holds its clock: HEARTBEATs every
0.1 s keep the link alive, and a late one (a busy machine) is not a lost link until
HIL_HELD_LOST_WALL_S; a streaming link keeps its short timeout."""
from __future__ import annotations

import logging
import time

import pytest

from autopilot.app import HIL_HELD_LOST_WALL_S, Autopilot, AutopilotOptions

UNPACED_TIMEOUT_S = 0.2  # hil_timeout_for(inf)


@pytest.fixture
def ap():
    a = Autopilot(AutopilotOptions(gcs_port=0, gcs_outputs=[]))
    a.hil.stats["frames"] = 1  # frames have streamed before
    yield a
    a.finish()


def _lost(caplog) -> bool:
    return any("HIL link lost" in r.getMessage() for r in caplog.records)


def test_a_held_simulator_is_not_lost_for_a_late_heartbeat(ap, caplog):
    caplog.set_level(logging.WARNING, logger="autopilot.app")
    w0 = time.monotonic()
    ap.hil.stats["heartbeats"] += 1  # the held simulator's HEARTBEAT
    ap.on_idle(w0, UNPACED_TIMEOUT_S)
    ap.on_idle(w0 + 0.5, UNPACED_TIMEOUT_S)  # 0.5 s without one: late, not lost
    assert not _lost(caplog)
    ap.on_idle(w0 + HIL_HELD_LOST_WALL_S + 0.05, UNPACED_TIMEOUT_S)
    assert _lost(caplog)
    assert "HEARTBEAT of the held simulator" in caplog.text


def test_a_streaming_simulator_keeps_the_short_timeout(ap, caplog):
    caplog.set_level(logging.WARNING, logger="autopilot.app")
    ap.on_idle(time.monotonic() + 0.3, UNPACED_TIMEOUT_S)  # no frame, no HEARTBEAT for 0.3 s
    assert _lost(caplog)
    assert "no sensor frame for 0.2 s" in caplog.text
