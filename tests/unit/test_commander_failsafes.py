"""Commander failsafes in sim time: motion-capture (estimate) loss and its documented action.

README "Reliability": motion-capture loss -> after ``COM_POS_LOSS_T`` (0.5 s) land on dead
reckoning; after ``COM_POS_CUT_T`` (5 s) without an estimate the motors are cut; an estimate
that comes back ends the failsafe. The commander is pure logic on the sim
clock, stepped here at 250 Hz with an estimate ``E`` of a vehicle hovering at 1 m.
"""
from __future__ import annotations

import warnings

import numpy as np

from autopilot.commander import RESULT_TEMPORARILY_REJECTED, Commander, LandedState, Mode
from autopilot.control import layout as cl

DT_S = 0.004


def _hovering() -> tuple[Commander, np.ndarray]:
    c = Commander()
    E = np.zeros(cl.N_EST)
    E[cl.E_POS + 2] = 1.0
    c.update(0.0, DT_S, E, True)
    c.take_over_in_flight(E)  # armed, holding at 1 m
    assert c.armed and c.mode == Mode.HOLD
    return c, E


def _run(c: Commander, E: np.ndarray, t0: float, seconds: float, ok: bool) -> float:
    t = t0
    for _ in range(int(round(seconds / DT_S))):
        t += DT_S
        c.update(t, DT_S, E, ok)
    return t


def test_estimate_loss_lands_then_recovers():
    c, E = _hovering()
    p = c.params
    t = _run(c, E, 0.0, 1.0, True)
    # a loss shorter than the timeout does nothing
    t = _run(c, E, t, p.sensor_loss_timeout_s - 0.1, False)
    assert c.failsafe == "" and c.mode == Mode.HOLD
    t = _run(c, E, t, 0.2, True)
    # a longer one: failsafe, LAND (dead reckoning), said on the link
    t = _run(c, E, t, p.sensor_loss_timeout_s + 0.1, False)
    assert c.failsafe == "sensor loss" and c.mode == Mode.LAND and c.armed
    assert any("motion capture lost" in text for _, text in c.messages)
    assert not c.preflight_ok()[0]
    # the estimate returns: the failsafe ends (the vehicle keeps landing, as commanded)
    t = _run(c, E, t, 0.1, True)
    assert c.failsafe == "" and c.mode == Mode.LAND
    assert any("restored" in text for _, text in c.messages)


def test_estimate_lost_for_too_long_cuts_the_motors():
    c, E = _hovering()
    t = _run(c, E, 0.0, c.params.sensor_loss_cut_s - 0.1, False)
    assert c.armed and c.mode == Mode.LAND
    _run(c, E, t, 0.2, False)
    assert not c.armed
    assert any("motors cut" in text for _, text in c.messages)


def test_estimate_loss_on_the_ground_disarms():
    c = Commander()
    E = np.zeros(cl.N_EST)
    c.update(0.0, DT_S, E, True)
    assert c.request_arm(True)[0] == 0
    assert c.armed and c.landed == LandedState.ON_GROUND
    _run(c, E, 0.0, c.params.sensor_loss_timeout_s + 0.1, False)
    assert not c.armed and c.failsafe == "sensor loss"


def test_do_change_speed_is_the_flights_speed_not_the_parameter():
    # as PX4's cruise speed: the reference moves at the commanded speed, at most the
    # parameter; the parameter is untouched, and the next flight flies at it again
    c, E = _hovering()
    limit = c.params.xy_speed_m_s
    assert c.change_speed("xy", 0.4) == 0.4 and c.params.xy_speed_m_s == limit
    assert c.request_reposition((6.0, 0.0, 1.0))[0] == 0  # MAV_RESULT_ACCEPTED
    speeds = []
    t = 0.0
    for _ in range(int(4.0 / DT_S)):
        t += DT_S
        R = c.update(t, DT_S, E, True)
        speeds.append(float(np.hypot(R[cl.R_VEL], R[cl.R_VEL + 1])))
    assert 0.39 < max(speeds) <= 0.4 + 1e-9
    assert c.change_speed("xy", 50.0) == limit  # above the limit: the limit
    assert c.speed_limits()[0] == limit
    assert c.change_speed("xy", None) == limit and c.speed_cmd == {}
    c.change_speed("land", 0.1)
    c._disarm("test")
    assert c.speed_cmd == {} and c.speed_limits() == (limit, c.params.climb_speed_m_s,
                                                      c.params.land_speed_m_s)


def test_rtl_and_land_are_selectable_on_the_ground_but_not_armable():
    # as PX4 (MAVSDK's return_to_launch() sends DO_SET_MODE RTL): the mode is taken, the arm
    # in it is refused with what to select (it armed, said "landing" and disarmed at once)
    c = Commander()
    E = np.zeros(cl.N_EST)
    c.update(0.0, DT_S, E, True)
    for mode in (Mode.RTL, Mode.LAND):
        assert c.request_mode(mode)[0] == 0 and c.mode == mode
        result, why = c.request_arm(True)
        assert result == RESULT_TEMPORARILY_REJECTED and not c.armed
        assert f"mode {mode.name} is not armable" in why
    assert c.request_mode(Mode.HOLD)[0] == 0
    assert c.request_arm(True)[0] == 0 and c.armed


def test_a_disarm_in_flight_is_refused_for_now_and_forced_with_21196():
    """A disarm while the vehicle is not on the ground is TEMPORARILY_REJECTED (it will pass
    once landed, as PX4 answers it), with the way to force it; forced, it disarms."""
    c = Commander()
    E = np.zeros(cl.N_EST)
    c.update(0.0, DT_S, E, True)
    assert c.request_arm(True)[0] == 0 and c.armed
    c.landed = LandedState.IN_AIR
    result, why = c.request_arm(False)
    assert result == RESULT_TEMPORARILY_REJECTED and c.armed and "21196" in why
    assert c.request_arm(False, force=True)[0] == 0 and not c.armed


def test_no_takeoff_mission_or_offboard_without_a_position_estimate():
    """Armed on the ground and the estimate lost: a take-off, MISSION, OFFBOARD or TAKEOFF is
    refused for now (it would climb on dead reckoning; as PX4), LAND is not."""
    c = Commander()
    E = np.zeros(cl.N_EST)
    c.update(0.0, DT_S, E, True)
    assert c.request_arm(True)[0] == 0 and c.armed
    c.update(DT_S, DT_S, E, False)
    result, why = c.request_takeoff(1.0)
    assert result == RESULT_TEMPORARILY_REJECTED and "no position estimate" in why
    for mode in (Mode.MISSION, Mode.OFFBOARD, Mode.TAKEOFF):
        result, why = c.request_mode(mode)
        assert result == RESULT_TEMPORARILY_REJECTED and "no position estimate" in why, mode
        assert c.mode != mode
    assert c.request_mode(Mode.LAND)[0] == 0
    c.update(2 * DT_S, DT_S, E, True)  # back: the take-off is taken again
    assert c.request_mode(Mode.POSITION)[0] == 0
    assert c.request_takeoff(1.0)[0] == 0


def _tilted(E: np.ndarray, roll_deg: float = 0.0, pitch_deg: float = 0.0) -> np.ndarray:
    T = E.copy()
    T[cl.E_EUL] = np.radians(roll_deg)
    T[cl.E_EUL + 1] = np.radians(pitch_deg)
    return T


def test_attitude_failure_cuts_the_motors_after_its_trigger_time():
    # PX4's failure detector: a roll or pitch beyond FD_FAIL_R / FD_FAIL_P (60 deg) held for
    # FD_FAIL_*_TTRI (0.3 s) cuts the motors, in the air too
    for roll, pitch, name in ((75.0, 0.0, "roll"), (0.0, -70.0, "pitch"),
                              (-170.0, 10.0, "roll")):  # upside down: roll near 180 deg
        c, E = _hovering()
        t = _run(c, E, 0.0, 0.5, True)
        trigger = c.params.fail_roll_trigger_s if name == "roll" else \
            c.params.fail_pitch_trigger_s
        t = _run(c, _tilted(E, roll, pitch), t, trigger - 0.02, True)
        assert c.armed, "cut before the trigger time"
        _run(c, _tilted(E, roll, pitch), t, 0.04, True)
        assert not c.armed
        texts = [text for sev, text in c.messages if sev == 2]
        limit = "FD_FAIL_R 60 deg" if name == "roll" else "FD_FAIL_P 60 deg"
        assert any(text.startswith("failsafe: attitude failure (roll ") and f"beyond {limit}"
                   in text and text.endswith("motors cut") for text in texts), texts
        # the arming is refused until the vehicle is level again
        result, why = c.request_arm(True)
        assert result != 0 and "not level" in why, why


def test_attitude_within_its_limit_or_not_for_long_keeps_flying():
    c, E = _hovering()
    t = _run(c, E, 0.0, 0.5, True)
    t = _run(c, _tilted(E, 55.0, -55.0), t, 2.0, True)  # steep but within 60 deg
    # beyond the limit, each time for less than the trigger time and then back within it for
    # longer than that (a recovered excursion ends the episode)
    for _ in range(5):
        t = _run(c, _tilted(E, 80.0), t, c.params.fail_roll_trigger_s - 0.05, True)
        t = _run(c, E, t, c.params.fail_roll_trigger_s + 0.05, True)
    assert c.armed and c.failsafe == ""
    # 180 deg turns the check off (a roll is never beyond it)
    c.params.fail_roll_deg = 180.0
    _run(c, _tilted(E, 120.0), t, 2.0, True)
    assert c.armed


def _tumbling(E: np.ndarray, axis: str, angle_deg: float) -> np.ndarray:
    """E of a vehicle turned by ``angle_deg`` about its body ``axis`` ("x" roll, "y" pitch),
    as the estimator gives it: Z-Y-X Euler angles (roll in [-180, 180], pitch in [-90, 90])."""
    from scipy.spatial.transform import Rotation

    with warnings.catch_warnings():  # (at exactly +-90 deg of pitch: "gimbal lock")
        warnings.simplefilter("ignore", UserWarning)
        yaw, pitch, roll = Rotation.from_euler(axis, angle_deg, degrees=True).as_euler("ZYX")
    T = E.copy()
    T[cl.E_EUL:cl.E_EUL + 3] = (roll, pitch, yaw)
    return T


def test_a_vehicle_tumbling_at_any_rate_has_its_motors_cut():
    # a fast tumble passes the limits again and again, each time for less than the trigger
    # time, and one pitch flip reads partly as roll (180 deg upside down) and partly as pitch:
    # the time beyond is summed over the tumble, so every rate is caught within about
    # 1.5 x the trigger time (before: rolls above ~800 deg/s and pitches above ~600 deg/s
    # were never caught)
    for axis in ("x", "y"):
        for rate_deg_s in (360.0, 720.0, 900.0, 1200.0, 2000.0, 5000.0):
            c, E = _hovering()
            t = _run(c, E, 0.0, 0.5, True)
            t_start, angle = t, 0.0
            while c.armed and t - t_start < 2.0:
                t += DT_S
                angle += rate_deg_s * DT_S
                c.update(t, DT_S, _tumbling(E, axis, angle), True)
            assert not c.armed, (axis, rate_deg_s)
            assert t - t_start <= 1.5 * c.params.fail_roll_trigger_s + 0.3, \
                (axis, rate_deg_s, t - t_start)
            assert any("failsafe: attitude failure (roll " in text for _, text in c.messages)


def test_a_vehicle_armed_while_its_ground_station_is_lost_lands_once_it_lifts():
    # before: the GCS-loss failsafe was taken at the arming on the ground (no action there)
    # and then never acted: the vehicle took off and flew on with no ground station
    c = Commander()
    E = np.zeros(cl.N_EST)
    c.update(0.0, DT_S, E, True)
    c.gcs_lost = True  # a ground station was heard, then went silent
    # as PX4 with its data-link action set: no arming without a ground station ...
    result, why = c.request_arm(True)
    assert result != 0 and why.startswith("preflight: no ground station"), why
    # ... unless forced (21196, no checks): then the failsafe waits for the lift-off
    assert c.request_arm(True, force=True)[0] == 0
    t = _run(c, E, 0.0, 0.5, True)
    # on the ground the failsafe is in force (it shows in the heartbeat) and says when it acts
    assert c.armed and c.failsafe == "gcs loss" and c.landed == LandedState.ON_GROUND
    assert c.mode != Mode.LAND
    assert any(text == "failsafe: GCS lost, LAND (on the ground: when it lifts off)"
               for _, text in c.messages), c.messages
    assert c.request_takeoff(1.5)[0] == 0
    lifted = E.copy()
    lifted[cl.E_POS + 2] = 0.3
    lifted[cl.E_VEL + 2] = 0.5
    _run(c, lifted, t, 0.1, True)
    assert c.failsafe == "gcs loss" and c.mode == Mode.LAND  # NAV_GCS_ACT 3, the default
    # and so does the next flight, armed again with the ground station still lost
    t = _run(c, E, t + 0.1, 2.0, True)  # touchdown, disarm
    assert not c.armed
    assert c.request_arm(True)[0] != 0  # the failsafe is in force: refused
    assert c.request_arm(True, force=True)[0] == 0 and c.request_takeoff(1.5)[0] == 0
    t = _run(c, E, t, 0.2, True)
    assert c.mode != Mode.LAND
    _run(c, lifted, t, 0.1, True)
    assert c.armed and c.mode == Mode.LAND
