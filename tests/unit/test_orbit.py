"""The orbit (``autopilot.orbit``, the commander's ORBIT mode; MAVLink DO_ORBIT) in sim time.

The commander is stepped at 250 Hz with an estimate that follows its reference exactly (a
perfect vehicle), so what is checked is the reference it flies: on the circle, at the speed,
in the direction MAVLink's radius sign gives, with the centripetal acceleration fed forward
and a tangential acceleration that never jumps; the refusals; the yaw behaviours; the end of
a sweep; a change of speed that keeps the phase; ORBIT selected as a mode.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot import orbit as orb
from autopilot.commander import (RESULT_ACCEPTED, RESULT_DENIED, Commander, LandedState,
                                 Mode)
from autopilot.control import layout as cl

DT_S = 0.004


def _hovering(alt_m: float = 1.0, yaw_rad: float = 0.0) -> tuple[Commander, np.ndarray]:
    c = Commander()
    E = np.zeros(cl.N_EST)
    E[cl.E_POS + 2] = alt_m
    E[cl.E_EUL + 2] = yaw_rad
    c.update(0.0, DT_S, E, True)
    c.take_over_in_flight(E)  # armed, holding at alt_m
    assert c.armed and c.mode == Mode.HOLD and c.landed == LandedState.IN_AIR
    return c, E


def fly_perfectly(c: Commander, E: np.ndarray, t0: float, seconds: float,
                  before_step=None) -> tuple[float, np.ndarray]:
    """Step ``seconds`` (``before_step()`` first in each step, when given) with the estimate
    following the reference exactly (a perfect vehicle). Returns the time and the
    references, one row per step."""
    t, rows = t0, []
    for _ in range(int(round(seconds / DT_S))):
        if before_step is not None:
            before_step()
        t += DT_S
        R = c.update(t, DT_S, E, True)
        E[cl.E_POS:cl.E_POS + 3] = R[cl.R_POS:cl.R_POS + 3]
        E[cl.E_VEL:cl.E_VEL + 3] = R[cl.R_VEL:cl.R_VEL + 3]
        E[cl.E_EUL + 2] = R[cl.R_YAW]
        rows.append(R.copy())
    return t, np.array(rows)


def _about(rows: np.ndarray, centre) -> tuple[np.ndarray, np.ndarray]:
    """Distance from ``centre`` (x, y) and the z component of r x v (> 0 counter-clockwise)."""
    d = rows[:, cl.R_POS:cl.R_POS + 2] - np.asarray(centre)[0:2]
    v = rows[:, cl.R_VEL:cl.R_VEL + 2]
    return np.hypot(d[:, 0], d[:, 1]), d[:, 0] * v[:, 1] - d[:, 1] * v[:, 0]


@pytest.mark.parametrize("radius_m", [1.0, -1.5])
def test_the_reference_flies_the_circle_at_the_speed_in_the_direction_of_the_sign(radius_m):
    c, E = _hovering()
    centre = np.array([2.0, 1.0])
    result, said = c.request_orbit(centre, 1.5, radius_m, 0.6)
    assert result == RESULT_ACCEPTED and c.mode == Mode.ORBIT, said
    assert "clockwise" in said
    # the approach: the shaper flies to the circle's nearest point and comes to rest there
    t, rows = fly_perfectly(c, E, 0.0, 16.0)
    assert c.orbit.on_circle
    on = rows[-1500:]  # the last 6 s (the approach and what it left have ended)
    r, h = _about(on, centre)
    # Then it stays on the circle at the orbit's height
    assert np.max(np.abs(r - abs(radius_m))) < 1e-4
    assert np.max(np.abs(on[:, cl.R_POS + 2] - 1.5)) < 1e-3
    # and turns the way MAVLink's sign says: positive clockwise seen from above (r x v < 0)
    assert np.all(np.sign(h) == (-1.0 if radius_m > 0 else 1.0))
    # at the speed, with the centripetal acceleration fed forward
    t, steady = fly_perfectly(c, E, t, 8.0)
    speed = np.hypot(steady[:, cl.R_VEL], steady[:, cl.R_VEL + 1])
    assert speed[-1] == pytest.approx(0.6, rel=1e-3)
    d = steady[-1, 0:2] - centre
    acc = steady[-1, cl.R_ACC:cl.R_ACC + 2]
    assert acc @ d / np.linalg.norm(d) == pytest.approx(-0.6 ** 2 / abs(radius_m), rel=1e-2)


def test_the_speed_ramps_without_a_jump_in_acceleration():
    # the phase rate's filter: a start, and a reversal, ask for a small tangential
    # acceleration (about 0.37 v w at most) that changes step by step, never at once
    c, E = _hovering()
    c.request_orbit(np.array([1.0, 0.0]), None, 1.0, 0.5)  # the vehicle is on the circle
    t, rows = fly_perfectly(c, E, 0.0, 10.0)
    c.request_orbit(None, None, -1.0, None)  # the same circle, the other way
    t, more = fly_perfectly(c, E, t, 12.0)
    every = np.vstack([rows, more])
    on = every[np.argmax(np.abs(np.hypot(every[:, 0] - 1.0, every[:, 1]) - 1.0) < 1e-9):]
    acc = on[:, cl.R_ACC:cl.R_ACC + 2]
    assert np.max(np.linalg.norm(np.diff(acc, axis=0), axis=1)) < 0.01  # m/s^2 per step
    # the tangential part: r theta''
    d = on[:, 0:2] - np.array([1.0, 0.0])
    tangent = np.stack([-d[:, 1], d[:, 0]], axis=1)
    a_t = np.abs(np.sum(acc * tangent, axis=1))
    assert np.max(a_t[: len(rows) // 2]) < 0.37 * 0.5 * orb.RAMP_W_RAD_S * 1.02
    # and the reversal turned it the other way at the same speed
    _, h = _about(more[-100:], (1.0, 0.0))
    assert np.all(h > 0.0)
    assert np.hypot(*more[-1, cl.R_VEL:cl.R_VEL + 2]) == pytest.approx(0.5, rel=1e-3)


def test_a_speed_beyond_the_limits_is_flown_at_the_limit_and_said():
    c, E = _hovering()
    result, said = c.request_orbit(np.array([0.5, 0.0]), None, 0.5, 3.0)
    v_max = math.sqrt(orb.ACC_MAX_M_S2 * 0.5)  # the centripetal limit (< MPC_XY_VEL_MAX 1)
    assert result == RESULT_ACCEPTED and c.orbit.speed_m_s == pytest.approx(v_max)
    assert "asked 3" in said
    c.change_speed("xy", 0.2)  # DO_CHANGE_SPEED's speed bounds it too
    assert c.request_orbit(None, None, None, 3.0)[0] == RESULT_ACCEPTED
    assert c.orbit.speed_m_s == pytest.approx(0.2)
    # and one sent while it orbits changes the speed flown from the next step
    c.change_speed("xy", 0.4)
    fly_perfectly(c, E, 0.0, 0.1)
    assert c.orbit.speed_m_s == pytest.approx(0.4)


@pytest.mark.parametrize("args, reason", [
    ((None, None, 0.2, None), "radius 0.2 m, not within 0.5-100 m"),
    ((None, None, math.inf, None), "radius inf m"),
    ((None, None, 1.0, math.inf), "velocity inf m/s, not finite and not 0"),
    ((None, None, 1.0, 0.0), "velocity 0 m/s"),
    ((None, 0.3, 1.0, None), "0.30 m above home, below 0.5 m"),
    ((np.array([5.5, 0.0]), None, 1.0, None), "GF_MAX_HOR_DIST"),  # 6.5 m from home
    ((None, 7.0, 1.0, None), "GF_MAX_VER_DIST"),
    ((np.array([math.nan, 0.0]), None, 1.0, None), "centre not finite"),
])
def test_an_orbit_that_cannot_be_flown_is_refused_and_nothing_changes(args, reason):
    c, E = _hovering()
    result, said = c.request_orbit(*args)
    assert result == RESULT_DENIED and reason in said, said
    assert c.mode == Mode.HOLD and c.orbit is None
    assert c.request_orbit(None, None, 1.0, 0.5, yaw_behaviour=7)[0] == RESULT_DENIED
    assert c.request_orbit(None, None, 1.0, 0.5, sweep_rad=-1.0)[0] == RESULT_DENIED


def test_an_orbit_needs_a_flying_vehicle_with_a_position():
    c = Commander()
    E = np.zeros(cl.N_EST)
    c.update(0.0, DT_S, E, True)
    assert c.request_orbit(None, None, 1.0, 0.5) == (RESULT_DENIED, "orbit: not flying")
    assert c.request_mode(Mode.ORBIT)[0] == RESULT_DENIED
    c, E = _hovering()
    c.update(0.004, DT_S, E, False)  # (no estimate)
    assert c.request_orbit(None, None, 1.0, 0.5)[0] != RESULT_ACCEPTED


def test_yaw_front_to_the_centre_and_along_the_circle():
    c, E = _hovering()
    centre = np.array([1.0, 0.0])
    c.request_orbit(centre, None, 1.0, 0.5, orb.YAW_FRONT_TO_CENTER)
    t, rows = fly_perfectly(c, E, 0.0, 15.0)
    d = centre - rows[-1, 0:2]
    assert rows[-1, cl.R_YAW] == pytest.approx(math.atan2(d[1], d[0]), abs=1e-9)
    c.request_orbit(None, None, None, None, orb.YAW_FRONT_TANGENT)
    t, rows = fly_perfectly(c, E, t, 3.0)  # (a quarter turn at 45 deg/s at most: 2 s)
    yaw_rates = np.abs(np.angle(np.exp(1j * np.diff(rows[:, cl.R_YAW])))) / DT_S
    assert np.max(yaw_rates) <= max(orb.YAW_RATE_MAX_RAD_S, 1.5 * 0.5 / 1.0) + 1e-9
    v = rows[-1, cl.R_VEL:cl.R_VEL + 2]
    assert rows[-1, cl.R_YAW] == pytest.approx(math.atan2(v[1], v[0]), abs=1e-6)
    yaw = rows[-1, cl.R_YAW]
    c.request_orbit(None, None, None, None, orb.YAW_UNCHANGED)  # 5: keeps the behaviour
    assert c.orbit.yaw_behaviour == orb.YAW_FRONT_TANGENT
    c2, E2 = _hovering(yaw_rad=0.7)
    c2.request_orbit(np.array([1.0, 0.0]), None, 1.0, 0.5, orb.YAW_INITIAL_HEADING)
    _, rows2 = fly_perfectly(c2, E2, 0.0, 10.0)
    assert np.allclose(rows2[:, cl.R_YAW], 0.7)
    assert yaw != pytest.approx(0.7)


def test_a_sweep_ends_in_hold_at_the_stop_point_and_the_reference_stays_continuous():
    c, E = _hovering()
    centre = np.array([1.0, 0.0])
    c.request_orbit(centre, None, 1.0, 0.5, sweep_rad=math.pi)  # half a turn
    t, rows = fly_perfectly(c, E, 0.0, 20.0)
    assert c.mode == Mode.HOLD and c.orbit is None
    assert any(text == "orbit: done, holding" for _, text in c.messages)
    # it braked on the circle: at rest half a turn on, on the circle (not off along a tangent)
    assert rows[-1, 0:2] == pytest.approx([2.0, 0.0], abs=0.01)
    jumps = np.linalg.norm(np.diff(rows[:, cl.R_POS:cl.R_POS + 3], axis=0), axis=1)
    assert np.max(jumps) < 0.5 * DT_S * 1.01  # never faster than the orbit's speed
    vjumps = np.linalg.norm(np.diff(rows[:, cl.R_VEL:cl.R_VEL + 3], axis=0), axis=1)
    assert np.max(vjumps) < 0.01
    assert np.hypot(*rows[-1, cl.R_VEL:cl.R_VEL + 2]) < 1e-3


def test_a_new_speed_on_the_same_circle_keeps_the_phase_and_another_centre_approaches():
    c, E = _hovering()
    c.request_orbit(np.array([1.0, 0.0]), None, 1.0, 0.3)
    t, rows = fly_perfectly(c, E, 0.0, 8.0)
    theta = c.orbit.theta_rad
    c.request_orbit(None, None, None, 0.6)
    assert c.orbit.on_circle and c.orbit.theta_rad == theta
    t, rows = fly_perfectly(c, E, t, 8.0)
    assert np.hypot(*rows[-1, cl.R_VEL:cl.R_VEL + 2]) == pytest.approx(0.6, rel=1e-2)
    c.request_orbit(np.array([-1.0, 0.0]), None, None, None)  # another centre
    assert not c.orbit.on_circle and c.orbit.speed_m_s == pytest.approx(0.6)
    t, rows = fly_perfectly(c, E, t, 20.0)
    r, _ = _about(rows[-100:], (-1.0, 0.0))
    assert np.max(np.abs(r - 1.0)) < 1e-6


def test_orbit_selected_as_a_mode_circles_a_centre_one_default_radius_ahead():
    # as ArduCopter's CIRCLE (MAVProxy "mode circle", the generic identity's 7) and PX4's
    # POSCTL.ORBIT (3, 1): the vehicle is on the circle at once
    c, E = _hovering(yaw_rad=math.pi / 2)  # facing north
    assert Mode.from_px4(3, 1) == Mode.ORBIT and Mode.from_ardupilot(7) == Mode.ORBIT
    assert c.request_mode(Mode.ORBIT)[0] == RESULT_ACCEPTED
    assert c.orbit.center_enu_m[0:2] == pytest.approx([0.0, orb.RADIUS_DEFAULT_M])
    assert c.orbit.speed_m_s == pytest.approx(orb.SPEED_DEFAULT_M_S) and c.orbit.clockwise
    t, rows = fly_perfectly(c, E, 0.0, 1.0)
    assert c.orbit.on_circle
    # another mode ends it; the reference goes on from where it was
    fly_perfectly(c, E, t, 5.0)
    assert c.request_mode(Mode.HOLD)[0] == RESULT_ACCEPTED and c.orbit is None
    assert Mode.ORBIT.custom_mode == (3 << 16) | (1 << 24)


def test_the_ground_station_names_and_selects_posctl_orbit():
    from gcs_tools.fly import PX4_MODES, mode_from_name
    from gcs_tools.mavclient import px4_mode_name

    assert mode_from_name("orbit") == "POSCTL.ORBIT" == mode_from_name("posctl.orbit")
    assert PX4_MODES["POSCTL.ORBIT"] == Mode.ORBIT.value
    assert px4_mode_name(Mode.ORBIT.custom_mode) == "POSCTL.ORBIT"
    assert px4_mode_name((3 << 16) | (7 << 24)) == "POSCTL.7"  # (not PX4's)


def test_a_new_home_that_leaves_part_of_the_circle_outside_its_geofence_is_refused():
    # the vehicle orbits 2 m about (3, 0): its far side is 5 m from home, inside the 6 m
    # fence; a home 2 m west would put that side 7 m away
    c, E = _hovering()
    assert c.request_orbit(np.array([3.0, 0.0]), None, 2.0, 0.5)[0] == RESULT_ACCEPTED
    fly_perfectly(c, E, 0.0, 3.0)
    result, why = c.request_set_home([-2.0, 0.0, 0.0])
    assert result == RESULT_DENIED and "orbit outside its geofence" in why, why
    assert c.request_set_home([0.5, 0.0, 0.0])[0] == RESULT_ACCEPTED


def test_an_orbit_about_the_vehicle_itself_facing_the_centre_backs_out_without_turning():
    # (found by review: the entry ahead, then the turn to face the centre, kicked the payload
    # to 45 deg) the vehicle backs out to the circle already facing its centre, and the yaw
    # setpoint never turns faster than the limit
    c, E = _hovering(yaw_rad=0.3)
    c.yaw_sp_rad = 0.3
    assert c.request_orbit(None, None, 1.0, 0.5)[0] == RESULT_ACCEPTED
    t, rows = fly_perfectly(c, E, 0.0, 2.5)  # (the approach)
    back = -rows[-1, 0:2] @ np.array([math.cos(0.3), math.sin(0.3)])
    assert back > 0.8 and not c.orbit.on_circle
    t, more = fly_perfectly(c, E, t, 6.0)
    assert c.orbit.on_circle
    # facing the centre all along: the yaw follows the bearing, no flip
    assert np.max(np.abs(rows[:, cl.R_YAW] - 0.3)) < math.radians(1.0)
    yaw_rates = np.abs(np.angle(np.exp(1j * np.diff(more[:, cl.R_YAW])))) / DT_S
    assert np.max(yaw_rates) <= orb.YAW_RATE_MAX_RAD_S + 1e-9


def test_hold_initial_heading_is_the_heading_when_the_command_arrives():
    c, E = _hovering()
    c.request_orbit(np.array([1.0, 0.0]), None, 1.0, 0.5, orb.YAW_FRONT_TO_CENTER)
    t, _ = fly_perfectly(c, E, 0.0, 12.0)
    yaw_now = c.yaw_sp_rad
    assert abs(yaw_now) > 0.3  # (it has turned with the orbit)
    c.request_orbit(None, None, None, None, orb.YAW_INITIAL_HEADING)
    _, rows = fly_perfectly(c, E, t, 3.0)
    assert np.allclose(rows[:, cl.R_YAW], yaw_now)


def test_a_negative_speed_turns_the_other_way_as_px4():
    c, E = _hovering()
    assert c.request_orbit(np.array([1.0, 0.0]), None, 1.0, -0.5)[0] == RESULT_ACCEPTED
    assert not c.orbit.clockwise and c.orbit.speed_m_s == pytest.approx(0.5)


def test_a_disarm_ends_the_orbit_and_its_status():
    c, E = _hovering()
    c.request_orbit(np.array([1.0, 0.0]), None, 1.0, 0.5)
    assert c.request_arm(False, force=True)[0] == RESULT_ACCEPTED
    assert c.orbit is None and c.mode == Mode.POSITION


def test_hold_selected_in_an_orbit_brakes_to_the_stop_point_without_coming_back():
    c, E = _hovering()
    c.request_orbit(np.array([1.0, 0.0]), None, 1.0, 0.8)
    t, rows = fly_perfectly(c, E, 0.0, 15.0)
    v0 = rows[-1, cl.R_VEL:cl.R_VEL + 2].copy()
    assert np.linalg.norm(v0) > 0.7
    assert c.request_mode(Mode.HOLD)[0] == RESULT_ACCEPTED
    _, rows = fly_perfectly(c, E, t, 8.0)
    along = rows[:, cl.R_VEL:cl.R_VEL + 2] @ v0
    assert np.min(along) > -1e-6  # never back toward where HOLD was selected
    assert np.linalg.norm(rows[-1, cl.R_VEL:cl.R_VEL + 2]) < 1e-3
