"""A home set by a ground station (MAV_CMD_DO_SET_HOME, ``Commander.request_set_home``) never
leaves the vehicle, or what it is flying to, outside the geofence about it (GF_MAX_HOR_DIST
6 m by default), and an arm is refused while the vehicle is outside the geofence about such a
home, as PX4's pre-arm check does (found by review: a home set while disarmed was taken
anywhere within 100 m of the origin, and the vehicle then armed, took off and flew RTL across
the whole distance).

The commander is stepped at 250 Hz with an estimate that follows its reference exactly.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from autopilot.commander import (RESULT_ACCEPTED, RESULT_DENIED, RESULT_TEMPORARILY_REJECTED,
                                 Commander, Mode)
from autopilot.control import layout as cl
from autopilot.mission.executor import MissionExecutor
from autopilot.mission.items import MissionStore, StoredItem
from gcs_tools.missionfile import load_mission
from pymavlink.dialects.v20 import common as M
from qball_common.geodesy import DEFAULT_ORIGIN

DT_S = 0.004
ORIGIN = DEFAULT_ORIGIN.as_tuple()
SQUARE = Path(__file__).resolve().parents[2] / "missions" / "square.plan"


def _square_items() -> list[StoredItem]:
    items = load_mission(SQUARE).items
    return [StoredItem.from_msg(M.MAVLink_mission_item_int_message(
        1, 1, k, it.frame, it.command, 0, int(it.autocontinue), it.param1, it.param2,
        it.param3, it.param4, int(round(it.lat_deg * 1e7)), int(round(it.lon_deg * 1e7)),
        it.alt_m, M.MAV_MISSION_TYPE_MISSION)) for k, it in enumerate(items)]


class Vehicle:
    def __init__(self, items=()):
        self.c = Commander()
        self.c.mission_executor = MissionExecutor(ORIGIN, self.c, MissionStore(list(items)))
        self.E = np.zeros(cl.N_EST)
        self.t = 0.0
        self.c.update(self.t, DT_S, self.E, True)

    def place(self, east_m: float, north_m: float) -> None:
        self.E[cl.E_POS:cl.E_POS + 2] = (east_m, north_m)
        self.fly(DT_S)

    def fly(self, seconds: float) -> None:
        for _ in range(int(round(seconds / DT_S))):
            self.t += DT_S
            R = self.c.update(self.t, DT_S, self.E, True)
            if self.c.armed:
                self.E[cl.E_POS:cl.E_POS + 3] = R[cl.R_POS:cl.R_POS + 3]
                self.E[cl.E_POS + 2] = max(self.E[cl.E_POS + 2], 0.0)

    @property
    def pos(self) -> np.ndarray:
        return self.E[cl.E_POS:cl.E_POS + 3].copy()


def test_a_home_that_would_leave_the_vehicle_on_the_ground_outside_its_geofence_is_refused():
    v = Vehicle()
    home_before = v.c.home_enu_m.copy()
    result, why = v.c.request_set_home([10.0, 0.0, 0.0])
    assert result == RESULT_DENIED
    assert why == "set home refused: vehicle outside its geofence (10 m > GF_MAX_HOR_DIST 6 m)"
    assert v.c.home_enu_m == pytest.approx(home_before)
    # one inside is taken
    assert v.c.request_set_home([5.0, 0.0, 0.0])[0] == RESULT_ACCEPTED


def test_an_arm_is_refused_while_the_vehicle_is_outside_the_geofence_about_a_home_set_so():
    # Given a home set 2 m east, then the vehicle carried 9 m east of the origin (7 m from it)
    v = Vehicle()
    v.E[cl.E_POS + 2] = -0.02  # (an estimate a little below the ground, as its noise has it)
    assert v.c.request_set_home([2.0, 0.0, 0.0])[0] == RESULT_ACCEPTED
    v.place(9.0, 0.0)
    # Then it cannot arm, and the pre-arm check (SYS_STATUS' bit) says why
    ok, why = v.c.preflight_ok()
    assert not ok and "outside its geofence about home (7 m > GF_MAX_HOR_DIST 6 m)" in why
    result, why = v.c.request_arm(True)
    assert result == RESULT_TEMPORARILY_REJECTED and "outside its geofence" in why
    assert not v.c.armed
    # and back inside it arms, with that home
    v.place(3.0, 0.0)
    assert v.c.request_arm(True)[0] == RESULT_ACCEPTED
    assert v.c.home_enu_m == pytest.approx([2.0, 0.0, 0.0])


def test_a_home_set_in_flight_must_keep_the_mission_inside_the_geofence():
    # Given the 2 m square flown from home at the origin, the vehicle on its first leg
    v = Vehicle(_square_items())
    assert v.c.request_arm(True)[0] == RESULT_ACCEPTED
    assert v.c.request_mode(Mode.MISSION)[0] == RESULT_ACCEPTED
    v.fly(8.0)
    assert v.c.mode == Mode.MISSION and v.pos[2] > 0.5
    assert abs(v.pos[0] + 4.0) < 6.0  # the vehicle itself is inside about (-4, 0)
    # When home is moved 4 m west: an item of the mission (2 m east) would be 6 m+ away
    result, why = v.c.request_set_home([-4.0, 0.0, 0.0])
    assert result == RESULT_DENIED
    assert why.startswith("set home refused: mission outside its geofence (mission item "), why
    assert v.c.home_enu_m == pytest.approx([0.0, 0.0, 0.0])
    # a smaller move keeps the whole mission inside and is taken
    assert v.c.request_set_home([-1.0, 0.0, 0.0])[0] == RESULT_ACCEPTED


def test_a_home_set_in_flight_must_keep_the_hold_target_inside_the_geofence():
    # Given the vehicle in the air at the origin, sent 5 m east (DO_REPOSITION), just started
    v = Vehicle()
    assert v.c.request_arm(True)[0] == RESULT_ACCEPTED
    assert v.c.request_takeoff(1.0)[0] == RESULT_ACCEPTED
    v.fly(6.0)
    assert v.pos[2] > 0.9
    assert v.c.request_reposition(np.array([5.0, 0.0, 1.0]))[0] == RESULT_ACCEPTED
    v.fly(0.1)
    assert v.pos[0] < 1.0 and v.c.mode == Mode.HOLD
    # Then a home 2 m west, 7 m from that target (the vehicle 2-3 m from it), is refused
    result, why = v.c.request_set_home([-2.0, 0.0, 0.0])
    assert result == RESULT_DENIED and why.startswith(
        "set home refused: target outside its geofence (7 m > GF_MAX_HOR_DIST 6 m)"), why
    # and one 1 m west (6 m from it: on the fence) is taken
    assert v.c.request_set_home([-1.0, 0.0, 0.0])[0] == RESULT_ACCEPTED


def test_home_here_is_taken_armed_on_the_ground_with_an_estimate_a_little_below_it():
    """(found by review: the hold target, the estimate at the arm, read as "below home")"""
    v = Vehicle()
    v.E[cl.E_POS + 2] = -0.02
    v.fly(DT_S)
    assert v.c.request_arm(True)[0] == RESULT_ACCEPTED
    assert v.c.mode == Mode.POSITION and v.c.target[2] < 0.0
    assert v.c.request_set_home(None) == (
        RESULT_ACCEPTED, "home set: 0.00 m east, 0.00 m north of the origin, on the ground")
    assert v.c.request_set_home([1.0, 0.0, 0.0])[0] == RESULT_ACCEPTED


def test_a_distance_just_beyond_the_fence_reads_as_beyond_it():
    """(found by review: 6.04 m was said as "6 m > GF_MAX_HOR_DIST 6 m")"""
    c = Commander()
    assert c.fence_violation([6.04, 0.0, 1.0], np.zeros(3)) == "6.04 m > GF_MAX_HOR_DIST 6 m"
    assert c.fence_violation([6.0004, 0.0, 1.0], np.zeros(3)) == \
        "6.0004 m > GF_MAX_HOR_DIST 6 m"
    assert c.fence_violation([0.0, 10.0, 1.0], np.zeros(3)) == "10 m > GF_MAX_HOR_DIST 6 m"
    assert c.fence_violation([0.0, 0.0, 6.01], np.zeros(3)) == "6.01 m up > GF_MAX_VER_DIST 6 m"
