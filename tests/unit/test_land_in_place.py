"""LAND lands where the vehicle is, whatever mode it came from (PX4's Land): at the stop
point of its motion (braking from the reference's velocity v, 2 v / w ahead with the shaper's
bandwidth w, without coming back), never at an earlier target. A mission's NAV_LAND and an
RTL land in their own mode (AUTO.MISSION, AUTO.RTL), as PX4 does.

The commander is stepped at 250 Hz with an estimate that follows its reference exactly (the
height clipped at the ground), so the touchdown point is the reference's.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from autopilot.commander import Commander, Mode
from autopilot.control import layout as cl
from autopilot.mission.executor import MissionExecutor
from autopilot.mission.items import MissionStore, StoredItem
from gcs_tools.missionfile import load_mission
from qball_common.geodesy import DEFAULT_ORIGIN

DT_S = 0.004
MISSIONS = Path(__file__).resolve().parents[2] / "missions"
ORIGIN = DEFAULT_ORIGIN.as_tuple()


class Flight:
    def __init__(self, items=()):
        self.c = Commander()
        self.c.mission_executor = MissionExecutor(ORIGIN, self.c, MissionStore(list(items)))
        self.E = np.zeros(cl.N_EST)
        self.t = 0.0
        self.c.update(0.0, DT_S, self.E, True)
        assert self.c.request_arm(True)[0] == 0
        self.modes: set[Mode] = set()
        self.touchdown_xy: np.ndarray | None = None

    def fly(self, seconds: float, until=None) -> None:
        for _ in range(int(round(seconds / DT_S))):
            self.t += DT_S
            R = self.c.update(self.t, DT_S, self.E, True)
            self.modes.add(self.c.mode)
            if self.c.armed:
                self.E[cl.E_POS:cl.E_POS + 3] = R[cl.R_POS:cl.R_POS + 3]
                self.E[cl.E_VEL:cl.E_VEL + 3] = R[cl.R_VEL:cl.R_VEL + 3]
                if self.E[cl.E_POS + 2] <= 0.0:
                    self.E[cl.E_POS + 2] = 0.0
                    self.E[cl.E_VEL:cl.E_VEL + 3] = 0.0
                    if self.touchdown_xy is None and self.c.landing:
                        self.touchdown_xy = self.E[cl.E_POS:cl.E_POS + 2].copy()
            if until is not None and until(self):
                return

    @property
    def xy(self) -> np.ndarray:
        return self.E[cl.E_POS:cl.E_POS + 2].copy()

    def stop_point(self) -> tuple[np.ndarray, np.ndarray]:
        """(the stop point of the reference's motion now, the unit direction of that motion)."""
        R = self.c.R
        v = R[cl.R_VEL:cl.R_VEL + 2].copy()
        stop = R[cl.R_POS:cl.R_POS + 2] + 2.0 * v / self.c.params.shaper_bandwidth_rad_s
        return stop, v / max(np.linalg.norm(v), 1e-9)

    def land_and_track(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fly to the disarm; (stop point at the start, direction, along-track positions)."""
        stop, u = self.stop_point()
        along = []
        for _ in range(int(30.0 / DT_S)):
            self.fly(DT_S)
            along.append(float(self.xy @ u))
            if not self.c.armed:
                break
        return stop, u, np.array(along)


def _square():
    mission = load_mission(MISSIONS / "square.plan")
    return [StoredItem.from_msg(_wire(it, k)) for k, it in enumerate(mission.items)]


def _wire(it, seq):
    from pymavlink.dialects.v20 import common as M
    return M.MAVLink_mission_item_int_message(
        1, 1, seq, it.frame, it.command, 0, int(it.autocontinue), it.param1, it.param2,
        it.param3, it.param4, int(round(it.lat_deg * 1e7)), int(round(it.lon_deg * 1e7)),
        it.alt_m, M.MAV_MISSION_TYPE_MISSION)


def test_land_during_a_mission_lands_where_the_vehicle_is():
    # Given the 2 m square, flown until it is on its third leg, 2.5 m from home
    f = Flight(_square())
    assert f.c.request_mode(Mode.MISSION)[0] == 0
    f.fly(60.0, until=lambda f: f.c.mission_executor.current_seq == 4
          and f.xy[0] < 1.5)  # on the leg (2, 2) -> (0, 2)
    speed = np.linalg.norm(f.c.R[cl.R_VEL:cl.R_VEL + 2])
    assert speed > 0.3  # cruising
    # When LAND is commanded there
    assert f.c.request_land()[0] == 0
    stop, u, along = f.land_and_track()
    # Then it brakes to the stop point without coming back, and touches down there, not at
    # home or any earlier target (>= 2 m away)
    assert not f.c.armed and f.touchdown_xy is not None
    assert np.linalg.norm(f.touchdown_xy - stop) < 0.01
    assert np.all(np.diff(along) > -1e-6) and along.max() <= float(stop @ u) + 0.01
    assert np.linalg.norm(f.touchdown_xy) > 2.0


def test_a_gcs_loss_land_during_a_mission_lands_in_place():
    # Given a vehicle that held at 1 m over home (its last target) and then flew the square
    f = Flight(_square())
    assert f.c.request_takeoff(1.0)[0] == 0
    f.fly(8.0)
    assert f.c.request_mode(Mode.HOLD)[0] == 0
    f.fly(1.0)
    assert f.c.request_mode(Mode.MISSION)[0] == 0
    f.fly(60.0, until=lambda f: f.c.mission_executor.current_seq == 4
          and f.xy[0] < 1.2)  # halfway along the leg (2, 2) -> (0, 2)
    # When the ground station is lost there (NAV_GCS_ACT 3: land)
    f.c.gcs_lost = True
    f.fly(DT_S)  # the failsafe's LAND begins at this step
    stop, u, along = f.land_and_track()
    # Then it lands at the stop point of its motion, not back over home where it held
    assert f.touchdown_xy is not None and np.linalg.norm(f.touchdown_xy - stop) < 0.02
    assert np.all(np.diff(along) > -1e-6)
    assert np.linalg.norm(f.touchdown_xy) > 2.0


def test_a_missions_nav_land_and_an_rtl_land_in_their_own_mode():
    f = Flight(_square())
    assert f.c.request_mode(Mode.MISSION)[0] == 0
    f.fly(90.0, until=lambda f: not f.c.armed)
    assert Mode.LAND not in f.modes and f.touchdown_xy == pytest.approx([0.0, 0.0], abs=0.01)
    g = Flight()
    assert g.c.request_takeoff(1.5)[0] == 0
    g.fly(8.0)
    g.c.target = np.array([2.0, 0.0, 1.5])  # (moved 2 m east)
    g.fly(6.0)
    assert g.c.request_rtl()[0] == 0
    g.fly(60.0, until=lambda f: not f.c.armed)
    assert not g.c.armed and Mode.LAND not in g.modes
    assert g.touchdown_xy == pytest.approx([0.0, 0.0], abs=0.1)
    assert math.isfinite(g.t)


def test_selecting_the_mode_again_during_its_landing_changes_nothing():
    # Given the square's NAV_LAND being landed (in MISSION), and an RTL landing over home
    for select_again in (Mode.MISSION, Mode.RTL):
        f = Flight(_square())
        if select_again == Mode.MISSION:
            assert f.c.request_mode(Mode.MISSION)[0] == 0
        else:
            assert f.c.request_takeoff(1.0)[0] == 0
            f.fly(8.0)
            assert f.c.request_rtl()[0] == 0
        f.fly(60.0, until=lambda f: f.c.landing and f.E[cl.E_POS + 2] < 0.7)
        z0, n_said = f.E[cl.E_POS + 2], len(f.c.messages)
        # When the same mode is selected again (MAVSDK's start_mission, a second RTL)
        assert f.c.request_mode(select_again)[0] == 0
        f.fly(1.0)
        # Then the descent goes on at the landing speed, nothing said, no new landing
        assert f.c.landing and f.c.mode == select_again
        assert z0 - f.E[cl.E_POS + 2] == pytest.approx(f.c.params.land_speed_m_s, abs=0.02)
        assert len(f.c.messages) == n_said


def test_a_mission_started_on_the_ground_without_a_takeoff_climbs_vertically_first():
    # Given the square started on the ground at its first waypoint (item 2: (2, 0) at 1 m),
    # skipping its NAV_TAKEOFF (MISSION_START first_item 2, as PX4 allows)
    f = Flight(_square())
    assert f.c.mission_executor.set_current(2)
    assert f.c.request_mode(Mode.MISSION)[0] == 0
    # When it flies, Then it climbs straight up to MIS_TAKEOFF_ALT (1 m) before it moves
    # sideways (a slanted lift-off drags the payload over the ground)
    track = []
    for _ in range(2500):
        f.fly(DT_S)
        track.append(f.E[cl.E_POS:cl.E_POS + 3].copy())
        if f.xy[0] > 1.0:
            break
    track = np.array(track)
    below = track[:, 2] < f.c.params.takeoff_alt_m - 0.02
    assert below.sum() > 100
    assert np.abs(track[below, 0:2]).max() < 1e-6
    # and then flies the mission from item 2 on, the takeoff item never reported
    f.fly(60.0, until=lambda f: not f.c.armed)
    assert not f.c.armed and f.touchdown_xy == pytest.approx([0.0, 0.0], abs=0.01)
