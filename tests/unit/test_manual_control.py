"""MANUAL_CONTROL sticks in POSITION (PX4's POSCTL), the commander alone in sim time.

The estimate follows the reference exactly (a perfect vehicle), so what is checked is the
reference the sticks make: velocities in the heading's frame at the speed limits, the
deadzone, a yaw rate, a stop and a hold when the sticks centre or go stale, the geofence and
the ground as limits, and nothing at all in other modes.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.commander import (MANUAL_TIMEOUT_S, MANUAL_YAW_RATE, RESULT_ACCEPTED,
                                 Commander, Mode)
from autopilot.control import layout as cl
from tests.unit.test_orbit import fly_perfectly

DT_S = 0.004


def _position_mode(yaw_rad: float = 0.0) -> tuple[Commander, np.ndarray]:
    c = Commander()
    E = np.zeros(cl.N_EST)
    E[cl.E_POS + 2] = 1.0
    E[cl.E_EUL + 2] = yaw_rad
    c.update(0.0, DT_S, E, True)
    c.take_over_in_flight(E)
    assert c.request_mode(Mode.POSITION)[0] == RESULT_ACCEPTED
    return c, E


def _fly(c, E, t, seconds, sticks=None):
    """Step ``seconds`` (sticks re-sent every step when given, as a 250 Hz joystick would be
    at worst); the estimate follows the reference. Returns the time and the references."""
    send = None if sticks is None else (lambda: c.manual_input(*sticks))
    return fly_perfectly(c, E, t, seconds, send)


def test_full_forward_stick_flies_along_the_heading_at_the_ground_speed_limit():
    c, E = _position_mode(yaw_rad=math.pi / 2)  # facing north
    t, rows = _fly(c, E, 0.0, 5.0, (1.0, 0.0, 0.0, 0.0))
    v = rows[-1, cl.R_VEL:cl.R_VEL + 3]
    assert v == pytest.approx([0.0, c.params.xy_speed_m_s, 0.0], abs=1e-3)
    # right stick: east when facing north; half stick beyond the deadzone: about half speed
    t, rows = _fly(c, E, t, 5.0, (0.0, 0.5, 0.0, 0.0))
    v = rows[-1, cl.R_VEL:cl.R_VEL + 3]
    assert v[1] == pytest.approx(0.0, abs=1e-3)
    assert v[0] == pytest.approx(c.params.xy_speed_m_s * (0.5 - 0.05) / 0.95, rel=1e-3)


def test_throttle_climbs_and_descends_at_the_vertical_limits_and_not_below_home():
    c, E = _position_mode()
    t, rows = _fly(c, E, 0.0, 3.0, (0.0, 0.0, 1.0, 0.0))
    assert rows[-1, cl.R_VEL + 2] == pytest.approx(c.params.climb_speed_m_s, rel=1e-3)
    t, rows = _fly(c, E, t, 15.0, (0.0, 0.0, -1.0, 0.0))
    assert np.min(rows[:, cl.R_VEL + 2]) == pytest.approx(-c.params.land_speed_m_s, rel=2e-2)
    assert rows[-1, cl.R_POS + 2] >= c.home_enu_m[2] - 1e-6  # the ground stops it


def test_centred_or_stale_sticks_brake_and_hold_where_the_vehicle_stops():
    c, E = _position_mode()
    t, _ = _fly(c, E, 0.0, 3.0, (1.0, 0.0, 0.0, 0.0))
    t, rows = _fly(c, E, t, 6.0, (0.03, -0.04, 0.02, 0.0))  # within the deadzone: centred
    assert np.hypot(*rows[-1, cl.R_VEL:cl.R_VEL + 2]) < 1e-3
    here = rows[-1, cl.R_POS:cl.R_POS + 3].copy()
    t, rows = _fly(c, E, t, 2.0, (0.0, 0.0, 0.0, 0.0))
    assert rows[-1, cl.R_POS:cl.R_POS + 3] == pytest.approx(here, abs=1e-3)
    # a stick held (back: away from the fence ahead), then the joystick goes silent: it flies
    # on for MANUAL_TIMEOUT_S, then brakes to a stop
    t, _ = _fly(c, E, t, 3.0, (-1.0, 0.0, 0.0, 0.0))
    t, rows = _fly(c, E, t, MANUAL_TIMEOUT_S, None)
    still_on = rows[int(0.9 * MANUAL_TIMEOUT_S / DT_S), cl.R_VEL]  # (the last sticks fly on)
    assert still_on == pytest.approx(-c.params.xy_speed_m_s, rel=1e-2)
    t, rows = _fly(c, E, t, 6.0, None)
    assert np.hypot(*rows[-1, cl.R_VEL:cl.R_VEL + 2]) < 1e-3


def test_yaw_stick_turns_at_the_manual_yaw_rate_clockwise_for_right():
    c, E = _position_mode()
    t, rows = _fly(c, E, 0.0, 1.0, (0.0, 0.0, 0.0, 1.0))
    assert rows[-1, cl.R_YAW] == pytest.approx(-MANUAL_YAW_RATE * 1.0, rel=1e-2)


def test_the_fence_stops_a_stick_flight():
    c, E = _position_mode()
    _, rows = _fly(c, E, 0.0, 20.0, (1.0, 0.0, 0.0, 0.0))
    assert np.max(rows[:, cl.R_POS]) <= c.params.fence_radius_m + 1e-6
    assert abs(rows[-1, cl.R_VEL]) < 1e-3


@pytest.mark.parametrize("mode", [Mode.HOLD, Mode.LAND, Mode.RTL])
def test_sticks_change_nothing_in_other_modes(mode):
    c, E = _position_mode()
    assert c.request_mode(mode)[0] == RESULT_ACCEPTED
    ref = Commander()
    E2 = E.copy()
    ref.update(0.0, DT_S, E2, True)
    ref.take_over_in_flight(E2)
    assert ref.request_mode(Mode.POSITION)[0] == RESULT_ACCEPTED
    assert ref.request_mode(mode)[0] == RESULT_ACCEPTED
    _, with_sticks = _fly(c, E, 0.0, 3.0, (1.0, 1.0, 1.0, 1.0))
    _, without = _fly(ref, E2, 0.0, 3.0, None)
    assert np.array_equal(with_sticks, without)


def test_on_the_ground_only_the_throttle_acts_and_it_takes_off():
    # (found by review: armed on the ground, forward and yaw sticks slid and spun the vehicle
    # along the ground) as PX4: nothing but a climb until it is off the ground
    c = Commander()
    E = np.zeros(cl.N_EST)
    c.update(0.0, DT_S, E, True)
    assert c.request_arm(True)[0] == RESULT_ACCEPTED and c.mode == Mode.POSITION
    t, rows = _fly(c, E, 0.0, 3.0, (1.0, 1.0, 0.0, 1.0))
    assert np.max(np.abs(rows[:, cl.R_POS:cl.R_POS + 3])) < 1e-9
    assert np.max(np.abs(rows[:, cl.R_YAW])) < 1e-9
    t, rows = _fly(c, E, t, 3.0, (0.0, 0.0, -1.0, 0.0))  # throttle down: nothing either
    assert np.max(np.abs(rows[:, cl.R_POS:cl.R_POS + 3])) < 1e-9
    t, rows = _fly(c, E, t, 3.0, (0.0, 0.0, 1.0, 0.0))  # throttle up: it climbs
    assert rows[-1, cl.R_POS + 2] > 0.5


@pytest.mark.parametrize("how", ["released", "selected"])
def test_a_stop_brakes_to_the_stop_point_and_never_comes_back(how):
    # released sticks, or POSCTL selected at speed while centred sticks stream (QGC's idle
    # joystick; found by review: the velocity loop then replaced the stop point)
    c, E = _position_mode()
    if how == "released":
        t, rows = _fly(c, E, 0.0, 4.0, (-1.0, 0.0, 0.0, 0.0))
    else:
        assert c.request_reposition(np.array([-5.0, 0.0, 1.0]))[0] == RESULT_ACCEPTED
        t, rows = _fly(c, E, 0.0, 3.0, (0.0, 0.0, 0.0, 0.0))
        assert c.request_mode(Mode.POSITION)[0] == RESULT_ACCEPTED
    v0 = rows[-1, cl.R_VEL:cl.R_VEL + 3].copy()
    p0 = rows[-1, cl.R_POS:cl.R_POS + 3].copy()
    assert np.linalg.norm(v0) > 0.5
    _, rows = _fly(c, E, t, 8.0, (0.0, 0.0, 0.0, 0.0))
    along = rows[:, cl.R_VEL:cl.R_VEL + 3] @ v0
    assert np.min(along) > -1e-6  # never back
    w = c.params.shaper_bandwidth_rad_s
    assert rows[-1, cl.R_POS:cl.R_POS + 3] == pytest.approx(p0 + 2.0 * v0 / w, abs=0.02)
