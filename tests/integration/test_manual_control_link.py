"""MANUAL_CONTROL over real UDP with a raw pymavlink client, on the GCS link with a real
Commander (test_gcs_link's bench; the vehicle put "in the air" by its estimate): read as PX4
reads it (x forward, y right in [-1000, 1000], z throttle in [0, 1000] with 500 hover, r yaw;
INT16_MAX an axis not given), flown in POSCTL only, and only when addressed to us."""
from __future__ import annotations

import numpy as np
import pytest

from autopilot.commander import RESULT_ACCEPTED, Mode
from autopilot.control import layout as cl
from test_offboard_safety import Airborne

INT16_MAX = 0x7FFF


@pytest.fixture
def air():
    b = Airborne()
    yield b
    b.close()


def _sticks(air, x, y, z, r, n=250, target=1):
    """Send MANUAL_CONTROL every 5 control steps (50 Hz), ``n`` times."""
    for _ in range(n):
        air.send(air.client.mav.manual_control_encode(target, x, y, z, r, 0))
        air.step(5)


def test_full_forward_stick_in_posctl_flies_along_the_heading(air):
    assert air.commander.request_mode(Mode.POSITION)[0] == RESULT_ACCEPTED
    _sticks(air, 1000, 0, 500, 0)  # 5 s: heading east (yaw 0 in ENU)
    v = air.commander.R[cl.R_VEL:cl.R_VEL + 3]
    assert v == pytest.approx([air.commander.params.xy_speed_m_s, 0.0, 0.0], abs=1e-3)
    # INT16_MAX on every axis: none given, centred (z too: hover): it brakes and holds
    _sticks(air, INT16_MAX, INT16_MAX, INT16_MAX, INT16_MAX)
    assert np.linalg.norm(air.commander.R[cl.R_VEL:cl.R_VEL + 3]) < 1e-3
    # throttle up: z 1000
    _sticks(air, 0, 0, 1000, 0, n=100)
    assert air.commander.R[cl.R_VEL + 2] == pytest.approx(
        air.commander.params.climb_speed_m_s, rel=1e-2)


def test_sticks_for_another_system_or_in_hold_change_nothing(air):
    assert air.commander.request_mode(Mode.POSITION)[0] == RESULT_ACCEPTED
    before = air.link.stats["rx_ignored"]
    _sticks(air, 1000, 0, 500, 0, n=50, target=2)
    assert air.link.stats["rx_ignored"] == before + 50
    # (the bench's reference still climbs to the estimate's 1 m: only x, y tell)
    assert np.linalg.norm(air.commander.R[cl.R_VEL:cl.R_VEL + 2]) < 1e-9
    assert air.commander.request_mode(Mode.HOLD)[0] == RESULT_ACCEPTED
    target, yaw = air.commander.target.copy(), air.commander.yaw_sp_rad
    _sticks(air, 1000, 1000, 1000, 1000, n=50)
    assert np.array_equal(air.commander.target, target) and air.commander.yaw_sp_rad == yaw
