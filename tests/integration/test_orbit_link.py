"""MAV_CMD_DO_ORBIT over real UDP with a raw pymavlink client, at two levels:

* the GCS link with a real Commander (test_gcs_link's bench, the vehicle put "in the air" by
  its estimate): the COMMAND_ACK and its reasons, the mode in the HEARTBEAT (PX4's
  POSCTL.ORBIT), ORBIT_EXECUTION_STATUS (radius signed as MAVLink's, the centre in the GLOBAL
  frame) while orbiting only, COMMAND_INT frames, the geofence;
* the real processes (qball-sitl + qball-autopilot): the vehicle with its payload flies the
  circle, clockwise for a positive radius, at the radius and the speed, then lands.

Frames: ENU inside, NED on the wire (LOCAL_POSITION_NED x north, y east).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.commander import RESULT_ACCEPTED, RESULT_DENIED, Mode
from qball_common.geodesy import DEFAULT_ORIGIN, enu_to_geodetic, geodetic_to_enu
from test_gcs_link import ORIGIN, of_type, texts
from test_offboard_safety import Airborne
from test_stack import (  # noqa: F401  (stack, ground_station, start: fixtures used here)
    ACCEPTED, ARMED, ground_station, px4_mode, stack, start, take_off)

NAN = math.nan
M = mavlink


@pytest.fixture
def air():
    b = Airborne()
    yield b
    b.close()


def _geo(east_m: float, north_m: float, up_m: float = 0.0) -> tuple[float, float, float]:
    """(lat, lon, alt) of an ENU point about the origin (the bench's and the stack's)."""
    assert DEFAULT_ORIGIN.as_tuple() == pytest.approx(ORIGIN)
    lat, lon, alt = enu_to_geodetic((east_m, north_m, up_m), DEFAULT_ORIGIN)
    return float(lat), float(lon), float(alt)


def test_do_orbit_is_accepted_flown_in_posctl_orbit_and_reported(air):
    # Given the vehicle holding at 1 m, When DO_ORBIT (COMMAND_LONG) asks for a circle of
    # 1.2 m, counter-clockwise (negative radius), 0.4 m/s, about a point 1 m east, AMSL 1.5 m
    lat, lon, _ = _geo(1.0, 0.0)
    result, got = air.command(M.MAV_CMD_DO_ORBIT, -1.2, 0.4, NAN, NAN, lat, lon,
                              ORIGIN[2] + 1.5)
    # Then it is accepted, the mode is ORBIT (PX4 POSCTL.ORBIT in the HEARTBEAT)
    assert result == RESULT_ACCEPTED, texts(got)
    assert air.commander.mode == Mode.ORBIT
    got += air.step(300)  # 1.2 s of sim time
    hb = of_type(got, "HEARTBEAT")[-1]
    assert px4_mode(hb.custom_mode) == "POSCTL.ORBIT"
    o = air.commander.orbit
    # (COMMAND_LONG's float32 parameters hold a latitude to about 0.5 m: the centre is where
    # those float32 degrees are)
    lat, lon = float(np.float32(lat)), float(np.float32(lon))
    east, north, _ = geodetic_to_enu(lat, lon, ORIGIN[2], DEFAULT_ORIGIN)
    assert o.center_enu_m == pytest.approx([east, north, 1.5], abs=1e-3)
    assert o.center_enu_m[0:2] == pytest.approx([1.0, 0.0], abs=0.5)
    assert (o.radius_m, o.clockwise, o.speed_m_s) == (pytest.approx(1.2), False,
                                                      pytest.approx(0.4))
    # and ORBIT_EXECUTION_STATUS says so at 2 Hz: radius signed as MAVLink's, centre GLOBAL
    st = of_type(got, "ORBIT_EXECUTION_STATUS")
    assert len(st) in (2, 3)
    assert st[-1].radius == pytest.approx(-1.2)
    assert st[-1].frame == M.MAV_FRAME_GLOBAL
    assert (st[-1].x, st[-1].y) == (int(round(lat * 1e7)), int(round(lon * 1e7)))
    assert st[-1].z == pytest.approx(ORIGIN[2] + 1.5, abs=1e-3)
    # When another mode is selected, the orbit ends and so do its status messages
    assert air.commander.request_mode(Mode.HOLD)[0] == RESULT_ACCEPTED
    got = air.step(300)
    assert not of_type(got, "ORBIT_EXECUTION_STATUS")
    assert px4_mode(of_type(got, "HEARTBEAT")[-1].custom_mode) == "AUTO.LOITER"


@pytest.mark.parametrize("identity", ["px4", "generic"])
def test_do_orbit_as_command_int_and_its_defaults(identity):
    """COMMAND_INT as QGC and MAVSDK send it: x, y degE7. Under the px4 identity z is AMSL
    whatever the frame (as PX4 reads DO_ORBIT; MAVSDK's ``do_orbit`` sends its absolute
    altitude in GLOBAL_RELATIVE_ALT), under the generic one the frame is read. NaN speed and
    yaw behaviour: the defaults."""
    air = Airborne(identity=identity)
    try:
        lat, lon, _ = _geo(0.0, -1.0)
        z = ORIGIN[2] + 1.2 if identity == "px4" else 1.2
        result, got = air.command(M.MAV_CMD_DO_ORBIT, 1.0, NAN, NAN, NAN, round(lat * 1e7),
                                  round(lon * 1e7), z, is_int=True,
                                  frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
        assert result == RESULT_ACCEPTED, texts(got)
        o = air.commander.orbit
        assert o.center_enu_m == pytest.approx([0.0, -1.0, 1.2], abs=1e-3) and o.clockwise
        assert o.speed_m_s == pytest.approx(0.5) and o.yaw_behaviour == 0
        # INT32_MAX x, y and NaN everything else: the current orbit (centre, radius, speed)
        result, _ = air.command(M.MAV_CMD_DO_ORBIT, NAN, 0.3, NAN, NAN, 0x7FFFFFFF,
                                0x7FFFFFFF, NAN, is_int=True, frame=M.MAV_FRAME_GLOBAL)
        assert result == RESULT_ACCEPTED
        assert air.commander.orbit.center_enu_m == pytest.approx([0.0, -1.0, 1.2], abs=1e-3)
        assert air.commander.orbit.speed_m_s == pytest.approx(0.3)
        if identity == "px4":
            # DO_SET_MODE to PX4's (3, 1) in ORBIT: nothing changes
            result, _ = air.command(M.MAV_CMD_DO_SET_MODE,
                                    M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3, 1)
            assert result == RESULT_ACCEPTED
            assert air.commander.orbit.speed_m_s == pytest.approx(0.3)
        else:
            # ArduCopter's CIRCLE (7), as MAVProxy's "mode circle" sends it, from HOLD: about a
            # centre one default radius ahead
            assert air.commander.request_mode(Mode.HOLD)[0] == RESULT_ACCEPTED
            air.step(1500)  # (the bench's reference climbs to its estimate's 1 m first)
            result, _ = air.command(M.MAV_CMD_DO_SET_MODE,
                                    M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 7)
            assert result == RESULT_ACCEPTED and air.commander.mode == Mode.ORBIT
            assert air.commander.orbit.radius_m == pytest.approx(1.0)
    finally:
        air.close()


@pytest.mark.parametrize("params, reason", [
    ((1.0, 0.5, NAN, NAN, *_geo(5.5, 0.0)[0:2], ORIGIN[2] + 1.0), "GF_MAX_HOR_DIST"),
    ((0.1, 0.5, NAN, NAN, NAN, NAN, NAN), "radius 0.1 m"),
    ((1.0, 0.0, NAN, NAN, NAN, NAN, NAN), "velocity 0 m/s"),
    ((1.0, 0.5, 9.0, NAN, NAN, NAN, NAN), "yaw behaviour 9 unknown"),
    ((1.0, 0.5, 1.5, NAN, NAN, NAN, NAN), "yaw behaviour (param3) must be 0-5 or NaN"),
    ((1.0, 0.5, NAN, NAN, NAN, 8.5, NAN), "latitude and longitude both given"),
])
def test_an_orbit_that_cannot_be_flown_is_denied_with_the_reason(air, params, reason):
    result, got = air.command(M.MAV_CMD_DO_ORBIT, *params)
    assert result == RESULT_DENIED
    assert any(reason in t for t in texts(got)), texts(got)
    assert air.commander.mode == Mode.HOLD


def test_do_orbit_on_the_ground_is_denied(air):
    air.commander.request_arm(False, force=True)
    air.step(2)
    result, got = air.command(M.MAV_CMD_DO_ORBIT, 1.0, 0.5, NAN, NAN, NAN, NAN, NAN)
    assert result == RESULT_DENIED and "orbit: not flying" in texts(got)


@pytest.mark.slow
def test_the_vehicle_flies_the_circle_through_the_processes(stack, ground_station):
    """Given qball-sitl (--speed 4, paced so the ground station stays connected) and
    qball-autopilot with the payload, the vehicle hovering at 1 m
    When DO_ORBIT asks for 1 m clockwise at 0.5 m/s about a point 1 m north of it
    Then, after the approach, the vehicle (LOCAL_POSITION_NED) stays within 8 cm of the
    circle and of 1 m up, turns clockwise seen from above at 0.5 m/s (within 10 %), and
    lands when told."""
    stack.start_sitl("--speed", "4")
    stack.start_autopilot()
    gcs = ground_station(stack)
    gcs.wait_sim_running()
    hover = take_off(gcs, 1.0, timeout=20.0)
    # NED: x north, y east; the centre 1 m north of where it hovers
    cn, ce = hover.x + 1.0, hover.y
    lat, lon, _ = _geo(ce, cn)
    assert gcs.command(M.MAV_CMD_DO_ORBIT, 1.0, 0.5, NAN, NAN, lat, lon, NAN) == ACCEPTED
    list(gcs.run_for_sim(12.0, wall_timeout=30.0))  # the approach and the ramp to speed
    r_err = z_err = 0.0
    turn = []
    for m in gcs.run_for_sim(12.0, wall_timeout=30.0):
        if m.get_type() == "LOCAL_POSITION_NED":
            dn, de = m.x - cn, m.y - ce
            r_err = max(r_err, abs(math.hypot(dn, de) - 1.0))
            z_err = max(z_err, abs(m.z + 1.0))
            # ENU (east, north) r x v: > 0 counter-clockwise seen from above
            turn.append((de * m.vx - dn * m.vy, math.hypot(m.vx, m.vy)))
        elif m.get_type() == "HEARTBEAT":
            assert m.base_mode & ARMED and px4_mode(m.custom_mode) == "POSCTL.ORBIT"
    turn = np.array(turn)
    print(f"orbit: max radius error {r_err * 100:.1f} cm, max height error "
          f"{z_err * 100:.1f} cm, speed {np.median(turn[:, 1]):.3f} m/s")
    assert len(turn) > 100
    assert r_err < 0.08 and z_err < 0.08
    assert np.all(turn[:, 0] < 0.0)  # clockwise
    assert np.median(turn[:, 1]) == pytest.approx(0.5, rel=0.1)
    assert gcs.command(M.MAV_CMD_NAV_LAND) == ACCEPTED
    gcs.wait_type("HEARTBEAT", 40.0, lambda m: not m.base_mode & ARMED)
