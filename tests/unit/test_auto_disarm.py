"""PX4's auto-disarm outside a landing (commander logic on the sim clock, 250 Hz): a vehicle
sent to the ground after a flight disarms COM_DISARM_LAND after touchdown, whatever the mode;
one that never took off disarms after COM_DISARM_PRFLT when that is set (0, the default here,
never); neither happens while the reference is above the ground or in a takeoff."""
from __future__ import annotations

import numpy as np
import pytest

from autopilot.commander import RESULT_ACCEPTED, Commander, Mode
from autopilot.control import layout as cl

DT_S = 0.004


def _run(c: Commander, E: np.ndarray, t0: float, seconds: float, follow: bool = False) -> float:
    """Step ``seconds`` of sim time; ``follow``: the estimate follows the reference (a
    vehicle that flies it exactly, at rest once there)."""
    t = t0
    for _ in range(int(round(seconds / DT_S))):
        t += DT_S
        c.update(t, DT_S, E, True)
        if follow:
            E[cl.E_POS:cl.E_POS + 3] = c.R[cl.R_POS:cl.R_POS + 3]
            E[cl.E_VEL:cl.E_VEL + 3] = c.R[cl.R_VEL:cl.R_VEL + 3]
    return t


def _flying(alt_m: float = 1.0) -> tuple[Commander, np.ndarray, float]:
    c = Commander()
    E = np.zeros(cl.N_EST)
    c.update(0.0, DT_S, E, True)
    assert c.request_arm(True)[0] == RESULT_ACCEPTED
    assert c.request_takeoff(alt_m)[0] == RESULT_ACCEPTED
    t = _run(c, E, 0.0, 8.0, follow=True)
    assert c.armed and c.mode == Mode.HOLD and E[cl.E_POS + 2] == pytest.approx(alt_m, abs=0.02)
    return c, E, t


def test_a_vehicle_sent_to_the_ground_in_hold_disarms_after_touchdown():
    c, E, t = _flying()
    c.request_reposition(np.array([0.0, 0.0, 0.0]))  # DO_REPOSITION to 0 m above home
    t = _run(c, E, t, 6.0, follow=True)  # down at the climb speed, then COM_DISARM_LAND
    assert not c.armed
    assert any("landed: disarmed" in text for _, text in c.messages)


def test_a_vehicle_held_low_or_touching_down_briefly_stays_armed():
    c, E, t = _flying()
    c.request_reposition(np.array([0.0, 0.0, 0.2]))  # 20 cm up: flying, not landed
    t = _run(c, E, t, 6.0, follow=True)
    assert c.armed and c.mode == Mode.HOLD
    # a touch of the ground (a gust) while the reference stays up: still armed
    E[cl.E_POS + 2] = 0.0
    E[cl.E_VEL:cl.E_VEL + 3] = 0.0
    t = _run(c, E, t, 3.0)
    assert c.armed


@pytest.mark.parametrize("prflt_s, armed_after", [(0.0, True), (10.0, False)])
def test_preflight_disarm_follows_com_disarm_prflt(prflt_s, armed_after):
    c = Commander()
    c.params.preflight_disarm_s = prflt_s
    E = np.zeros(cl.N_EST)
    c.update(0.0, DT_S, E, True)
    assert c.request_arm(True)[0] == RESULT_ACCEPTED
    t = _run(c, E, 0.0, 9.0)
    assert c.armed  # not before the time
    _run(c, E, t, 2.0)
    assert c.armed is armed_after
    if not armed_after:
        assert any("COM_DISARM_PRFLT" in text for _, text in c.messages)


def test_a_takeoff_within_the_preflight_time_is_not_disarmed():
    c = Commander()
    c.params.preflight_disarm_s = 2.0
    E = np.zeros(cl.N_EST)
    c.update(0.0, DT_S, E, True)
    assert c.request_arm(True)[0] == RESULT_ACCEPTED
    t = _run(c, E, 0.0, 1.5)
    assert c.request_takeoff(1.0)[0] == RESULT_ACCEPTED
    _run(c, E, t, 8.0, follow=True)
    assert c.armed and E[cl.E_POS + 2] == pytest.approx(1.0, abs=0.02)


def test_skimming_the_ground_along_a_leg_is_not_a_landing():
    """A mission leg through 0 m waypoints: on the ground by height, but moving (and sent
    onward): no disarm; at rest there it disarms."""
    c, E, t = _flying()
    c.request_reposition(np.array([0.0, 0.0, 0.0]))
    t = _run(c, E, t, 2.5, follow=True)  # down to the ground, about 1.5 s there
    E[cl.E_VEL] = 0.5  # but moving east at 0.5 m/s (the estimate; the reference too)
    c.R[cl.R_VEL] = 0.5
    for _ in range(500):  # 2 s
        t += DT_S
        c.update(t, DT_S, E, True)
        c.R[cl.R_VEL] = 0.5
    assert c.armed
    E[cl.E_VEL] = 0.0
    _run(c, E, t, 2.0, follow=True)
    assert not c.armed


@pytest.mark.parametrize("how", ["NAV_TAKEOFF", "TAKEOFF mode"])
def test_a_takeoff_below_the_vehicle_holds_where_it_is_as_px4(how):
    """Given a vehicle hovering at 2.5 m (HOLD)
    When a takeoff to 1 m is asked (NAV_TAKEOFF param7 1 m, or the TAKEOFF mode with
    MIS_TAKEOFF_ALT 1 m)
    Then it is accepted and the vehicle stays at 2.5 m, the mode ending in HOLD at once, and a
    warning says so (as PX4's "Already higher than takeoff altitude"); before, it descended
    to 1 m, reporting the landed state TAKEOFF on the way down (found by review)."""
    c, E, t = _flying(2.5)
    if how == "NAV_TAKEOFF":
        result, why = c.request_takeoff(1.0)
    else:
        assert c.params.takeoff_alt_m == pytest.approx(1.0)
        result, why = c.request_mode(Mode.TAKEOFF)
    assert result == RESULT_ACCEPTED and "2.50 m" in why, why
    assert any("already higher than 1.00 m" in text for _, text in c.messages), c.messages
    low = np.inf
    for _ in range(5):
        t = _run(c, E, t, 0.4, follow=True)
        low = min(low, E[cl.E_POS + 2])
    assert low == pytest.approx(2.5, abs=0.02)
    assert c.mode == Mode.HOLD and not c.taking_off


@pytest.mark.parametrize("how", ["land", "sent to the ground"])
def test_a_re_arm_right_after_a_landing_is_a_new_flight(how):
    """A ground station that arms again at once after the landing's disarm (before the next
    update: a loaded machine, a fast script) starts a new flight: it is not disarmed as
    "sent to the ground" for the last flight's lift-off (it was, on a busy CI runner)."""
    c, E, t = _flying()
    if how == "land":
        assert c.request_mode(Mode.LAND)[0] == RESULT_ACCEPTED
    else:
        c.request_reposition(np.array([0.0, 0.0, 0.0]))
    for _ in range(int(20.0 / DT_S)):
        t += DT_S
        c.update(t, DT_S, E, True)
        E[cl.E_POS:cl.E_POS + 3] = c.R[cl.R_POS:cl.R_POS + 3]
        E[cl.E_POS + 2] = max(E[cl.E_POS + 2], 0.0)  # the ground
        E[cl.E_VEL:cl.E_VEL + 3] = c.R[cl.R_VEL:cl.R_VEL + 3] * (E[cl.E_POS + 2] > 0.0)
        if not c.armed:
            break
    assert not c.armed and E[cl.E_POS + 2] < 0.03
    # When it is armed again before the next update, and waits on the ground (HOLD)
    assert c.request_arm(True)[0] == RESULT_ACCEPTED
    E[cl.E_VEL:cl.E_VEL + 3] = 0.0
    _run(c, E, t, 5.0)
    # Then it stays armed: it has not taken off in this flight (COM_DISARM_PRFLT 0: never)
    assert c.armed, c.messages[-3:]
