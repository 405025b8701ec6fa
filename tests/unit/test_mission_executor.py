"""The mission executor: stored items -> a smooth, time-parameterised reference.

The executor is stepped at 250 Hz in sim time with no vehicle (the reference is open loop:
position, velocity and acceleration along the planned trajectory). Frames: README
"Conventions" (world ENU, z up). The paper's spiral is taken from ``missions/`` and sent
through the MAVLink encoding of MISSION_ITEM_INT (int32 degE7, float32 params and altitude),
exactly as a ground station uploads it.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from scipy.optimize import minimize_scalar
from scipy.spatial import cKDTree

from autopilot.commander import Commander, CommanderParams, Mode
from autopilot.mission.actions import STATE_ACTIVE
from autopilot.control import layout as cl
from autopilot.mission.curve import fit_curve
from autopilot.mission.executor import LAT_ACC_MAX_M_S2, MissionExecutor
from autopilot.mission.items import MissionStore, StoredItem
from autopilot.mission.timing import ACC_MAX_M_S2, JERK_MAX_M_S3, SpeedProfile, ramp_time
from gcs_tools.missionfile import load_mission
from gcs_tools.spiral import PAPER_SPEED_M_S, PAPER_T_END_S, PAPER_T_START_S, helix_point

MISSIONS = Path(__file__).resolve().parents[2] / "missions"
DT_S = 0.004
ORIGIN = (47.397742, 8.545594, 488.0)
C = mavlink
REL = C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT

_wire = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
_parser = mavlink.MAVLink(None)


def over_the_wire(item, seq: int = 0, legacy: bool = False) -> StoredItem:
    """A gcs_tools MissionItem as the vehicle receives it: encoded by a ground station
    (lat/lon rounded to degE7 for MISSION_ITEM_INT, float32 everything else), packed, parsed."""
    args = (1, 1, seq, int(item.frame), int(item.command), 0, int(item.autocontinue),
            item.param1, item.param2, item.param3, item.param4)
    if legacy:
        msg = _wire.mission_item_encode(*args, item.lat_deg, item.lon_deg, item.alt_m, 0)
    else:
        msg = _wire.mission_item_int_encode(*args, int(round(item.lat_deg * 1e7)),
                                            int(round(item.lon_deg * 1e7)), item.alt_m, 0)
    decoded = _parser.parse_buffer(msg.pack(_wire))
    assert decoded and decoded[0].get_type() == msg.get_type()
    return StoredItem.from_msg(decoded[0])


def full_precision(item) -> StoredItem:
    return StoredItem.from_global(item.command, item.frame, item.lat_deg, item.lon_deg,
                                  item.alt_m, item.params7[:4],
                                  autocontinue=int(item.autocontinue), encoding="float64")


def enu_item(command: int, pos_enu_m=(0.0, 0.0, 0.0), params=(0.0, 0.0, 0.0, math.nan),
             autocontinue: int = 1) -> StoredItem:
    """An item at a world-frame point (ENU m about ORIGIN), full precision."""
    import pymap3d
    lat, lon, h = pymap3d.enu2geodetic(*pos_enu_m, *ORIGIN, deg=True)
    return StoredItem.from_global(command, REL, float(lat), float(lon), float(h) - ORIGIN[2],
                                  params, autocontinue=autocontinue, encoding="float64")


def do_item(command: int, params) -> StoredItem:
    return StoredItem(C.MAV_FRAME_MISSION, command, *[float(p) for p in params], 0, 0, 0.0,
                      encoding="int")


class Flight:
    """An executor stepped from rest at ``start`` until it hands over (bounded). A LAND
    hand-over touches down at once (``touch_down``), as if the commander had landed there."""

    def __init__(self, items, start=(0.0, 0.0, 0.0), params: CommanderParams | None = None,
                 touch_down: bool = True):
        self.touch_down = touch_down
        self.store = MissionStore(items)
        self.ex = MissionExecutor(ORIGIN, params or CommanderParams(), self.store)
        self.R = np.zeros(cl.N_REF)
        self.R[cl.R_POS:cl.R_POS + 3] = start
        self.t_s = 0.0
        self.rows: list[np.ndarray] = []
        self.reached: list[tuple[float, int]] = []
        self.result = False
        self.ex.start(0.0, np.array(start, dtype=float))

    def step(self):
        self.result = self.ex.reference(self.t_s, self.R)
        if self.result == Mode.LAND and self.touch_down:
            self.ex.touched_down()
        self.rows.append(np.r_[self.t_s, self.R])
        self.reached += [(self.t_s, s) for s in self.ex.pop_reached()]
        self.t_s += DT_S
        return self.result

    def come_back(self, after_s: float = 5.0) -> None:
        """The commander left MISSION mode (HOLD where the reference is, at rest) and selects
        it again ``after_s`` later."""
        here = self.R[cl.R_POS:cl.R_POS + 3].copy()
        self.R[cl.R_VEL:cl.R_ACC + 3] = 0.0
        self.t_s += after_s
        self.ex.start(self.t_s, here)

    def run(self, max_s: float = 120.0, until=None):
        for _ in range(int(max_s / DT_S)):
            if self.step() is not False:
                return self.result
            if until is not None and until(self):
                return self.result
        return self.result

    @property
    def T(self) -> np.ndarray:
        return np.array(self.rows)

    def pos(self):
        return self.T[:, 1 + cl.R_POS:4 + cl.R_POS]

    def vel(self):
        return self.T[:, 1 + cl.R_VEL:4 + cl.R_VEL]

    def acc(self):
        return self.T[:, 1 + cl.R_ACC:4 + cl.R_ACC]


def helix_distances_m(P: np.ndarray) -> np.ndarray:
    """Distance of each point to the paper's helix (nearest point of the curve, t in
    [PAPER_T_START_S, PAPER_T_END_S] with a margin), refined by a 1-D minimisation."""
    def helix(t):
        return np.array(helix_point(t))
    ts = np.linspace(PAPER_T_START_S - 0.5, PAPER_T_END_S + 0.5, 300_001)
    H = np.stack([2.0 * np.cos(np.pi * ts / 10), -2.0 * np.sin(np.pi * ts / 10) + 2.0,
                  0.1 * ts], -1)
    d, idx = cKDTree(H).query(P)
    for j in np.argsort(d)[-40:]:  # refine the largest
        lo, hi = ts[max(idx[j] - 3, 0)], ts[min(idx[j] + 3, len(ts) - 1)]
        r = minimize_scalar(lambda t: float(np.sum((helix(t) - P[j]) ** 2)), bounds=(lo, hi),
                            method="bounded", options={"xatol": 1e-12})
        d[j] = math.sqrt(r.fun)
    return d


def fly_paper_spiral(convert) -> Flight:
    mission = load_mission(MISSIONS / "paper_spiral.plan")
    assert (mission.home.lat_deg, mission.home.lon_deg, mission.home.alt_m) == ORIGIN
    items = [convert(it) if convert is full_precision else convert(it, k)
             for k, it in enumerate(mission.items)]
    f = Flight(items)
    assert f.run(60.0) == Mode.LAND
    return f


def helix_part(f: Flight):
    """Rows of the helix run: from the reference leaving the first helix point (after the
    takeoff) to the hand-over."""
    first_wp = next(t for t, s in f.reached if s == 2)  # item 2: the first helix waypoint
    T = f.T
    sel = T[:, 0] >= first_wp
    return T[sel]


# ---------------------------------------------------------------------- acceptance
@pytest.mark.parametrize("convert, tol_m", [(over_the_wire, 5e-3), (full_precision, 1e-4)],
                         ids=["MISSION_ITEM_INT", "full precision"])
def test_paper_spiral_reproduces_the_papers_helix(convert, tol_m):
    # Given the paper's spiral mission (takeoff to 0.5 m, 0.636 m/s, 37 helix waypoints, land)
    f = fly_paper_spiral(convert)
    H = helix_part(f)
    P = H[:, 1 + cl.R_POS:4 + cl.R_POS]
    # Then the reference path stays within tol of the analytic helix over the helix part
    d = helix_distances_m(P)
    print(f"\nmax distance to the paper's helix ({convert.__name__}): {d.max() * 1e3:.3f} mm")
    assert d.max() < tol_m
    # and it covers the whole helix: from (0, 0, 0.5) to (0, 4, 3.5)
    assert np.linalg.norm(P[0] - helix_point(PAPER_T_START_S)) < 1e-3
    assert np.linalg.norm(P[-1] - helix_point(PAPER_T_END_S)) < tol_m
    # and away from the ends the speed is the commanded 0.636 m/s
    speed = np.linalg.norm(H[:, 1 + cl.R_VEL:4 + cl.R_VEL], axis=1)
    t = H[:, 0]
    cruise = (t > t[0] + 2.5) & (t < t[-1] - 2.5)
    assert cruise.sum() > 6000  # ~27 s of cruise
    assert np.max(np.abs(speed[cruise] - PAPER_SPEED_M_S)) < 1e-3
    # and the helix part lasts the paper's 30 s plus the speed-up and slow-down
    assert 30.0 < t[-1] - t[0] < 33.0


def test_paper_spiral_reference_is_smooth_and_self_consistent():
    f = fly_paper_spiral(over_the_wire)
    P, V, A = f.pos(), f.vel(), f.acc()
    # velocity and acceleration are the derivatives of position (central differences)
    v_fd = (P[2:] - P[:-2]) / (2 * DT_S)
    a_fd = (V[2:] - V[:-2]) / (2 * DT_S)
    assert np.max(np.abs(v_fd - V[1:-1])) < 1e-4  # m/s
    assert np.max(np.abs(a_fd - A[1:-1])) < 2e-3  # m/s^2 (jerk steps of <= 1 m/s^3)
    # no jumps anywhere, the junctions takeoff -> helix -> land included
    assert np.max(np.abs(np.diff(P, axis=0))) < 1.0 * DT_S
    assert np.max(np.abs(np.diff(V, axis=0))) < ACC_MAX_M_S2 * 1.2 * DT_S
    assert np.max(np.abs(np.diff(A, axis=0))) < 1.2 * JERK_MAX_M_S3 * DT_S + 1e-6 + \
        2.0 * np.max(np.linalg.norm(A, axis=1)) * DT_S  # jerk-limited (+ centripetal turn)
    # starts and ends at rest
    assert np.all(V[0] == 0.0) and np.linalg.norm(V[-1]) < 1e-9
    assert np.linalg.norm(A[-1]) < 1e-9


def test_paper_spiral_reports_every_navigation_item_in_order():
    f = fly_paper_spiral(over_the_wire)
    seqs = [s for _, s in f.reached]
    # takeoff (0), the 37 waypoints (2..38), land (39); DO_CHANGE_SPEED (1) is not a nav item
    assert seqs == [0] + list(range(2, 39)) + [39]
    times = [t for t, _ in f.reached]
    assert times == sorted(times)
    # each waypoint is reported when the reference passes it (within the rounding of degE7)
    P, t = f.pos(), f.T[:, 0]
    mission = load_mission(MISSIONS / "paper_spiral.plan")
    import pymap3d
    for t_r, seq in f.reached[1:-1]:
        it = mission.items[seq]
        wp = np.array(pymap3d.geodetic2enu(it.lat_deg, it.lon_deg, it.alt_m + ORIGIN[2],
                                           *ORIGIN, deg=True))
        k = int(np.argmin(np.abs(t - t_r)))
        assert np.linalg.norm(P[k] - wp) < 0.01, seq


# ------------------------------------------------------------------------ the curve
def test_smoothing_removes_rounding_noise_without_shrinking_a_circle():
    # Given 40 points on a 2 m circle with a uniform +-5 mm rounding error (seeded)
    rng = np.random.default_rng(7)
    th = np.linspace(0.0, 1.5 * 2 * np.pi, 40)
    true = np.stack([2 * np.cos(th), 2 * np.sin(th), 1.0 + 0.1 * th], -1)
    noisy = true + np.c_[rng.uniform(-5e-3, 5e-3, (40, 2)), np.zeros(40)]
    noisy[0] = true[0]  # the start (where the vehicle is) is exact
    sig = np.tile([1e-2 / math.sqrt(12), 1e-2 / math.sqrt(12), 1e-6], (40, 1))
    spline, u = fit_curve(noisy, sig)
    uu = np.linspace(0.0, u[-1], 4000)
    p = spline(uu)
    # Then the radius is kept (no shrinking: a plain smoothing spline loses millimetres here)
    r = np.hypot(p[:, 0], p[:, 1])
    assert abs(np.mean(r) - 2.0) < 5e-4
    # and the curve is closer to the circle than the noisy points are
    assert np.max(np.abs(r - 2.0)) < np.max(np.abs(np.hypot(noisy[:, 0], noisy[:, 1]) - 2.0))
    # and the start is held exactly
    assert np.allclose(spline(0.0), true[0], atol=1e-12)


def test_exact_points_are_interpolated():
    th = np.linspace(0.0, np.pi, 12)
    P = np.stack([np.cos(th), np.sin(th), np.zeros(12)], -1)
    spline, u = fit_curve(P, np.full((12, 3), 1e-6))
    assert np.max(np.abs(spline(u) - P)) < 1e-5


# ----------------------------------------------------------------- speed profiles
@pytest.mark.parametrize("length_m, speed", [(19.0, 0.636), (0.3, 1.0), (5.0, 2.0), (1e-3, 1.0)])
def test_rest_to_rest_profile_ends_at_the_length_within_its_limits(length_m, speed):
    prof = SpeedProfile.rest_to_rest(length_m, [(0.0, speed)])
    ts = np.arange(0.0, prof.duration_s + 0.01, 1e-3)
    s, v, a = np.array([prof.eval(t) for t in ts]).T
    assert s[-1] == pytest.approx(length_m, abs=1e-6)
    assert np.all(np.diff(s) >= -1e-12)  # never backwards
    assert v.max() <= speed + 1e-9 and v.min() >= -1e-12
    assert np.abs(a).max() <= ACC_MAX_M_S2 * (1 + 1e-6)
    jerk = np.diff(a) / 1e-3
    assert np.abs(jerk).max() <= JERK_MAX_M_S3 * 1.01
    assert v[0] == 0.0 and abs(v[-1]) < 1e-9


def test_braking_continues_speed_and_acceleration_then_stops_early():
    prof = SpeedProfile.rest_to_rest(10.0, [(0.0, 1.0)])
    for tau in (0.5, 1.2, 5.0):  # while speeding up, at the end of the ramp, cruising
        b = prof.braked(tau)
        before, after = prof.eval(tau - 1e-6), b.eval(tau + 1e-6)
        assert after[1] == pytest.approx(before[1], abs=1e-5)
        assert after[2] == pytest.approx(before[2], abs=1e-4)
        assert b.length_m < 10.0 and b.eval(b.duration_s)[1] == 0.0
    assert ramp_time(0.0, 0.0, 0.0) == 0.0


# ------------------------------------------------------------------- the items
def test_takeoff_loiter_land_hovers_in_place_for_the_loiter_time():
    mission = load_mission(MISSIONS / "hover_test.plan")
    f = Flight([over_the_wire(it, k) for k, it in enumerate(mission.items)], touch_down=False)
    assert f.run(60.0) == Mode.LAND
    T, P = f.T, f.pos()
    t_takeoff = next(t for t, s in f.reached if s == 0)
    t_loiter = next(t for t, s in f.reached if s == 1)
    # climbs vertically to 1 m, then holds for the loiter's 10 s, then hands LAND over
    assert P[T[:, 0] <= t_takeoff][:, :2] == pytest.approx(0.0, abs=1e-9)
    assert P[-1] == pytest.approx([0.0, 0.0, 1.0], abs=1e-6)
    hold = (T[:, 0] >= t_loiter) & (T[:, 0] <= T[-1, 0])
    assert np.ptp(P[hold], axis=0).max() < 1e-9
    assert T[-1, 0] - t_loiter == pytest.approx(10.0, abs=2 * DT_S)
    # and the NAV_LAND (item 2) is not reached at the hand-over but at the touchdown
    assert [s for _, s in f.reached] == [0, 1]
    assert f.ex.landing and f.ex.mission_state == mavlink.MISSION_STATE_ACTIVE
    assert f.ex.current_seq == 2
    f.ex.touched_down()
    assert f.ex.pop_reached() == [2] and not f.ex.landing
    assert f.ex.mission_state == mavlink.MISSION_STATE_COMPLETE


def test_taking_off_ends_at_the_step_its_nav_takeoff_is_reached():
    """The landed state TAKEOFF comes from ``taking_off``: it must end no later than the step
    that reports the NAV_TAKEOFF reached (a MISSION_ITEM_REACHED 0 followed by a TAKEOFF sample
    was seen in a flight through the processes: the item is reached where the climb's speed
    profile settles, a few steps before the action ends), and be on until then."""
    items = [enu_item(C.MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 1.0)),
             enu_item(C.MAV_CMD_NAV_WAYPOINT, (1.0, 0.0, 1.0))]
    f = Flight(items)
    states = []
    for _ in range(int(30.0 / DT_S)):
        f.step()
        states.append((f.ex.taking_off, [s for t, s in f.reached if t == f.t_s - DT_S]))
        if any(s == 1 for _, s in f.reached):
            break
    k0 = next(k for k, (_, r) in enumerate(states) if 0 in r)
    assert all(on for on, _ in states[1:k0]), "TAKEOFF before the item is reached"
    assert not any(on for on, _ in states[k0:]), "TAKEOFF after MISSION_ITEM_REACHED 0"


def test_square_flies_straight_legs_stopping_at_each_corner():
    mission = load_mission(MISSIONS / "square.plan")
    f = Flight([over_the_wire(it, k) for k, it in enumerate(mission.items)])
    assert f.run(90.0) == Mode.LAND
    assert [s for _, s in f.reached] == [0, 2, 3, 4, 5, 6]
    P, speed, t = f.pos(), np.linalg.norm(f.vel(), axis=1), f.T[:, 0]
    assert speed.max() == pytest.approx(0.5, abs=1e-3)  # DO_CHANGE_SPEED 0.5 m/s
    # a 90 degree corner is a stop (one spline through the corners would bulge 0.67 m out)
    for t_r, seq in f.reached[1:5]:
        k = int(round(t_r / DT_S))
        assert speed[k] < 1e-3, seq
    # the legs are the square's sides: never more than the degE7 rounding outside them
    side = 2.0
    assert P[:, 0].min() > -0.01 and P[:, 0].max() < side + 0.01
    assert P[:, 1].min() > -0.01 and P[:, 1].max() < side + 0.01
    on_edge = np.minimum.reduce([np.abs(P[:, 0]), np.abs(P[:, 0] - side), np.abs(P[:, 1]),
                                 np.abs(P[:, 1] - side)])
    assert on_edge[t > f.reached[1][0]].max() < 0.01
    assert P[-1] == pytest.approx([0.0, 0.0, 1.0], abs=0.01)  # above the landing point


def test_waypoint_hold_keeps_the_position_for_its_time():
    items = [enu_item(C.MAV_CMD_NAV_WAYPOINT, (1.0, 0.0, 0.0), (2.0, 0.0, 0.0, math.nan)),
             enu_item(C.MAV_CMD_NAV_WAYPOINT, (1.0, 1.0, 0.0))]
    f = Flight(items, start=(0.0, 0.0, 0.0))
    assert f.run(30.0) is True
    t_hold = next(t for t, s in f.reached if s == 0)
    T, P = f.T, f.pos()
    sel = (T[:, 0] >= t_hold) & (T[:, 0] <= t_hold + 2.0)
    assert np.ptp(P[sel], axis=0).max() < 1e-9
    assert P[sel][0] == pytest.approx([1.0, 0.0, 0.0], abs=1e-6)
    assert P[-1] == pytest.approx([1.0, 1.0, 0.0], abs=1e-6)


def test_do_jump_repeats_its_loop_then_continues():
    # an octagon circuit (items 0..7, 45 degree turns: one smooth run) flown twice (DO_JUMP to
    # 0, repeat 1), then item 9
    corners = [(2.0 * math.cos(a), 2.0 + 2.0 * math.sin(a), 1.0)
               for a in (-math.pi / 2 + k * math.pi / 4 for k in range(1, 9))]
    items = [enu_item(C.MAV_CMD_NAV_WAYPOINT, p) for p in corners]
    items += [do_item(C.MAV_CMD_DO_JUMP, (0, 1, 0, 0)), enu_item(C.MAV_CMD_NAV_WAYPOINT,
                                                               corners[0])]
    f = Flight(items, start=(0.0, 0.0, 1.0))
    assert f.run(120.0) is True
    assert [s for _, s in f.reached] == list(range(8)) * 2 + [9]
    # no stop at the jump: the circuit is flown twice without slowing down
    speed = np.linalg.norm(f.vel(), axis=1)
    t = f.T[:, 0]
    inner = (t > 3.0) & (t < t[-1] - 3.0)
    assert speed[inner].min() > 0.5
    assert f.ex.mission_state == 5  # COMPLETE
    assert f.pos()[-1] == pytest.approx(corners[0], abs=1e-6)


def test_a_waypoint_where_the_path_turns_back_ends_the_run_there():
    items = [enu_item(C.MAV_CMD_NAV_WAYPOINT, (2.0, 0.0, 1.0)),
             enu_item(C.MAV_CMD_NAV_WAYPOINT, (0.5, 0.2, 1.0))]  # back: a 172 deg turn
    f = Flight(items, start=(0.0, 0.0, 1.0))
    assert f.run(60.0) is True
    P, speed = f.pos(), np.linalg.norm(f.vel(), axis=1)
    t_turn = next(t for t, s in f.reached if s == 0)
    k = int(round(t_turn / DT_S))
    assert speed[k] < 1e-4 and P[k] == pytest.approx([2.0, 0.0, 1.0], abs=1e-6)
    assert P[:, 0].max() <= 2.0 + 1e-9  # no overshoot beyond the turning point
    _assert_smooth(f)


def test_speed_is_lowered_where_the_curve_is_tight_only():
    # 5 m straight, a quarter circle of 0.3 m radius, 5 m straight: points 0.157 m apart (30
    # degree turns in the bend: one run), commanded 1.2 m/s
    h = 2 * math.pi * 0.3 / 12
    straight1 = [(x, 0.0, 1.0) for x in np.arange(h, 5.0, h)]
    x0 = straight1[-1][0]
    bend = [(x0 + 0.3 * math.sin(a), 0.3 - 0.3 * math.cos(a), 1.0)
            for a in np.arange(1, 4) * math.pi / 6]
    straight2 = [(bend[-1][0], bend[-1][1] + y, 1.0) for y in np.arange(h, 5.0, h)]
    items = [do_item(C.MAV_CMD_DO_CHANGE_SPEED, (1, 1.2, -1, 0))]
    items += [enu_item(C.MAV_CMD_NAV_WAYPOINT, p) for p in straight1 + bend + straight2]
    f = Flight(items, start=(0.0, 0.0, 1.0))
    assert f.run(60.0) is True
    assert f.ex.last_plan_info["points"] == len(items)  # one run (the start + the waypoints)
    P, V, A = f.pos(), f.vel(), f.acc()
    speed = np.linalg.norm(V, axis=1)
    lateral = np.linalg.norm(np.cross(V, A), axis=1) / np.maximum(speed, 1e-9)
    assert lateral.max() < 1.05  # the centripetal limit (1 m/s^2) holds in the bend
    in_bend = (P[:, 0] > x0 + 0.05) & (P[:, 1] < 0.25)
    assert speed[in_bend].max() < 0.7  # ~ sqrt(1 m/s^2 * 0.3 m)
    assert speed[P[:, 0] < x0 - 2.0].max() == pytest.approx(1.2, abs=1e-6)  # full speed before
    assert speed[P[:, 1] > 2.5].max() == pytest.approx(1.2, abs=1e-6)  # and after the bend
    _assert_smooth(f)


def test_change_speed_inside_a_run_changes_the_speed_there():
    items = [do_item(C.MAV_CMD_DO_CHANGE_SPEED, (1, 0.5, -1, 0)),
             enu_item(C.MAV_CMD_NAV_WAYPOINT, (4.0, 0.0, 1.0)),
             do_item(C.MAV_CMD_DO_CHANGE_SPEED, (1, 1.0, -1, 0)),
             enu_item(C.MAV_CMD_NAV_WAYPOINT, (8.0, 0.0, 1.0)),
             enu_item(C.MAV_CMD_NAV_WAYPOINT, (14.0, 0.0, 1.0))]
    f = Flight(items, start=(0.0, 0.0, 1.0))
    assert f.run(60.0) is True
    P, speed = f.pos(), np.linalg.norm(f.vel(), axis=1)
    assert speed[(P[:, 0] > 1.5) & (P[:, 0] < 3.9)] == pytest.approx(0.5, abs=1e-6)
    assert speed[(P[:, 0] > 7.0) & (P[:, 0] < 11.0)] == pytest.approx(1.0, abs=1e-6)


def test_waypoint_yaw_is_reached_smoothly():
    items = [enu_item(C.MAV_CMD_NAV_WAYPOINT, (2.0, 0.0, 1.0), (0.0, 0.0, 0.0, 0.0)),  # north
             enu_item(C.MAV_CMD_NAV_WAYPOINT, (4.0, 0.0, 1.0), (0.0, 0.0, 0.0, 90.0))]  # east
    f = Flight(items, start=(0.0, 0.0, 1.0))
    assert f.run(60.0) is True
    yaw = f.T[:, 1 + cl.R_YAW]
    assert yaw[0] == 0.0 and yaw[-1] == pytest.approx(0.0, abs=1e-9)  # east = 0 in ENU
    t_wp0 = next(t for t, s in f.reached if s == 0)
    k = int(round(t_wp0 / DT_S))
    assert yaw[k] == pytest.approx(math.pi / 2, abs=1e-3)  # heading north at item 0
    assert np.max(np.abs(np.diff(yaw))) < 0.01


def test_rtl_item_hands_over_and_autocontinue_0_pauses_then_resumes():
    items = [enu_item(C.MAV_CMD_NAV_WAYPOINT, (1.0, 0.0, 1.0), autocontinue=0),
             enu_item(C.MAV_CMD_NAV_WAYPOINT, (1.0, 1.0, 1.0)),
             do_item(C.MAV_CMD_NAV_RETURN_TO_LAUNCH, (0, 0, 0, 0))]
    f = Flight(items, start=(0.0, 0.0, 1.0))
    assert f.run(30.0) is True  # paused at item 0: HOLD
    assert f.ex.mission_state == 4 and f.ex.current_seq == 1  # PAUSED, next is item 1
    f.ex.start(f.t_s)
    assert f.run(30.0) == Mode.RTL
    assert [s for _, s in f.reached] == [0, 1, 2]
    assert f.pos()[-1] == pytest.approx([1.0, 1.0, 1.0], abs=1e-6)


# ------------------------------------------------------------- changes in flight
def _assert_smooth(f: Flight):
    """No jumps: position moves by at most the speed, velocity by at most the acceleration
    (tangential + centripetal limits), acceleration by a few jerk steps."""
    V, A = f.vel(), f.acc()
    assert np.max(np.abs(np.diff(f.pos(), axis=0))) < 2.5 * DT_S
    assert np.max(np.abs(np.diff(V, axis=0))) < 1.1 * (ACC_MAX_M_S2 + LAT_ACC_MAX_M_S2) * DT_S
    assert np.max(np.abs(np.diff(A, axis=0))) < 0.05


def test_new_mission_in_flight_brakes_smoothly_then_flies_it_from_item_0():
    old = [enu_item(C.MAV_CMD_NAV_WAYPOINT, (5.0, 0.0, 1.0))]
    f = Flight(old, start=(0.0, 0.0, 1.0))
    f.run(until=lambda fl: fl.t_s > 4.0)
    assert f.ex.current_seq == 0 and np.linalg.norm(f.vel()[-1]) > 0.5
    x_at_change = f.pos()[-1][0]
    # When a new mission is accepted (the store replaced in one step)
    f.store.replace([enu_item(C.MAV_CMD_NAV_WAYPOINT, (x_at_change + 0.5, 3.0, 1.0)),
                     enu_item(C.MAV_CMD_NAV_WAYPOINT, (0.0, 3.0, 1.0))])
    assert f.run(60.0) is True
    # Then the reference stays smooth, stops before the old target, and ends at the new one
    _assert_smooth(f)
    assert f.pos()[:, 0].max() < 5.0
    assert f.pos()[-1] == pytest.approx([0.0, 3.0, 1.0], abs=1e-6)
    assert [s for _, s in f.reached] == [0, 1]  # only the new mission's items


def test_set_current_in_flight_skips_to_that_item():
    items = [enu_item(C.MAV_CMD_NAV_WAYPOINT, (5.0, 0.0, 1.0)),
             enu_item(C.MAV_CMD_NAV_WAYPOINT, (5.0, 5.0, 1.0)),
             enu_item(C.MAV_CMD_NAV_WAYPOINT, (0.0, 5.0, 1.0))]
    f = Flight(items, start=(0.0, 0.0, 1.0))
    f.run(until=lambda fl: fl.t_s > 3.0)
    assert f.ex.set_current(2) and not f.ex.set_current(3)
    assert f.ex.current_seq == 2
    assert f.run(60.0) is True
    _assert_smooth(f)
    assert [s for _, s in f.reached] == [2]
    assert f.pos()[-1] == pytest.approx([0.0, 5.0, 1.0], abs=1e-6)


def test_set_current_for_a_mission_uploaded_in_flight_flies_it_from_there_and_it_is_active():
    """Given a mission being flown, When another is uploaded and MISSION_SET_CURRENT 1 is sent
    for it (what a GCS does to skip its first item), Then the new mission is flown from item
    1, smoothly, and MISSION_CURRENT says ACTIVE throughout (it said NOT_STARTED while the
    vehicle flew it: found by review)."""
    f = Flight([enu_item(C.MAV_CMD_NAV_WAYPOINT, (5.0, 0.0, 1.0))], start=(0.0, 0.0, 1.0))
    f.run(until=lambda fl: fl.t_s > 3.0)
    f.store.replace([enu_item(C.MAV_CMD_NAV_WAYPOINT, (9.0, 9.0, 1.0)),
                     enu_item(C.MAV_CMD_NAV_WAYPOINT, (2.0, 2.0, 1.0)),
                     enu_item(C.MAV_CMD_NAV_WAYPOINT, (0.0, 2.0, 1.0))])
    assert f.ex.set_current(1) and f.ex.current_seq == 1
    assert f.ex.mission_state == STATE_ACTIVE
    states = []
    assert f.run(60.0, until=lambda fl: states.append(fl.ex.mission_state) or False) is True
    _assert_smooth(f)
    assert set(states[:-1]) == {STATE_ACTIVE}
    assert [s for _, s in f.reached][-2:] == [1, 2]
    assert f.pos()[:, 0].max() < 5.0  # braked, never went to the skipped item 0
    assert f.pos()[-1] == pytest.approx([0.0, 2.0, 1.0], abs=1e-6)


def test_a_set_current_before_a_new_upload_does_not_carry_over_into_it():
    """Given a mission left mid-way (the commander in another mode) and MISSION_SET_CURRENT 2
    sent for it, When another mission is uploaded and started, Then it starts at item 0 (as
    PX4: a new mission starts at its beginning), and until it starts it is not started."""
    items = [enu_item(C.MAV_CMD_NAV_WAYPOINT, (2.0, 0.0, 1.0)),
             enu_item(C.MAV_CMD_NAV_WAYPOINT, (2.0, 2.0, 1.0)),
             enu_item(C.MAV_CMD_NAV_WAYPOINT, (0.0, 2.0, 1.0)),
             enu_item(C.MAV_CMD_NAV_WAYPOINT, (0.0, 0.0, 1.0))]
    f = Flight(items, start=(0.0, 0.0, 1.0))
    f.run(until=lambda fl: fl.t_s > 2.0)  # left MISSION here: nothing steps the executor
    assert f.ex.set_current(2) and f.ex.current_seq == 2
    new = [enu_item(C.MAV_CMD_NAV_WAYPOINT, (1.0, 0.0, 1.0)),
           enu_item(C.MAV_CMD_NAV_WAYPOINT, (1.0, 1.0, 1.0)),
           enu_item(C.MAV_CMD_NAV_WAYPOINT, (0.0, 1.0, 1.0))]
    f.store.replace(new)
    assert f.ex.current_seq == 0 and f.ex.new_mission_pending
    f.reached.clear()
    f.come_back()
    assert f.run(60.0) is True
    assert [s for _, s in f.reached] == [0, 1, 2]


def test_resume_after_leaving_mission_mode_continues_at_the_next_item():
    items = [enu_item(C.MAV_CMD_NAV_WAYPOINT, (2.0, 0.0, 1.0)),
             enu_item(C.MAV_CMD_NAV_WAYPOINT, (2.0, 2.0, 1.0), (1.0, 0.0, 0.0, math.nan)),
             enu_item(C.MAV_CMD_NAV_WAYPOINT, (0.0, 2.0, 1.0))]
    f = Flight(items, start=(0.0, 0.0, 1.0))
    f.run(until=lambda fl: any(s == 0 for _, s in fl.reached))
    f.come_back()  # the commander left MISSION mode and came back
    assert f.run(60.0) is True
    assert [s for _, s in f.reached] == [0, 1, 2]


def test_a_completed_mission_starts_again_from_item_0():
    items = [enu_item(C.MAV_CMD_NAV_WAYPOINT, (1.0, 0.0, 1.0))]
    f = Flight(items, start=(0.0, 0.0, 1.0))
    assert f.run(30.0) is True and f.ex.mission_state == 5
    f.R[cl.R_POS:cl.R_POS + 3] = (0.0, 0.0, 1.0)  # moved elsewhere in another mode
    f.ex.start(f.t_s)
    assert f.run(30.0) is True
    assert [s for _, s in f.reached] == [0, 0]


# --------------------------------------------------------------- with the commander
def test_commander_flies_the_mission_and_takes_over_landing_where_it_ended():
    mission = load_mission(MISSIONS / "square.plan")
    c = Commander()
    ex = MissionExecutor(ORIGIN, c, MissionStore(
        [over_the_wire(it, k) for k, it in enumerate(mission.items)]))
    c.mission_executor = ex
    E = np.zeros(cl.N_EST)
    c.update(0.0, DT_S, E, True)
    assert c.request_arm(True)[0] == 0
    assert c.request_mode(Mode.MISSION)[0] == 0
    t = 0.0
    for _ in range(int(90.0 / DT_S)):  # perfect tracking: the estimate is the reference
        t += DT_S
        R = c.update(t, DT_S, E, True)
        E[cl.E_POS:cl.E_POS + 3] = R[cl.R_POS:cl.R_POS + 3]
        E[cl.E_VEL:cl.E_VEL + 3] = R[cl.R_VEL:cl.R_VEL + 3]
        if c.landing:
            break
    assert c.landing and c.mode == Mode.MISSION  # the NAV_LAND is landed in MISSION (PX4)
    assert c.target[:2] == pytest.approx([0.0, 0.0], abs=0.01)  # lands at the landing point
    # the land item is being flown (ACTIVE) until the touchdown, then the mission is COMPLETE
    assert ex.mission_state == 3 and ex.current_seq == 6
    # and the landing continues smoothly from the mission's last reference
    z0 = E[cl.E_POS + 2]
    for _ in range(int(20.0 / DT_S)):
        t += DT_S
        R = c.update(t, DT_S, E, True)
        E[cl.E_POS:cl.E_POS + 3] = R[cl.R_POS:cl.R_POS + 3]
        E[cl.E_VEL:cl.E_VEL + 3] = R[cl.R_VEL:cl.R_VEL + 3]
        if E[cl.E_POS + 2] <= 0.0:  # the ground
            E[cl.E_POS + 2] = 0.0
            E[cl.E_VEL + 2] = 0.0
        if not c.armed:
            break
    assert z0 == pytest.approx(1.0, abs=0.01) and not c.armed  # landed and disarmed
    assert ex.mission_state == 5 and ex.current_seq == 6


def test_an_ardupilot_home_row_as_item_0_is_not_flown():
    # Given what MAVProxy's 'wp load' sends for a QGC WPL file: its home row first (item 0,
    # NAV_WAYPOINT, MAV_FRAME_GLOBAL, current = 1, at the home's ground altitude), then the items
    mission = load_mission(MISSIONS / "hover_test.plan")
    home = StoredItem(C.MAV_FRAME_GLOBAL, C.MAV_CMD_NAV_WAYPOINT, 0.0, 0.0, 0.0, 0.0,
                      int(round(ORIGIN[0] * 1e7)), int(round(ORIGIN[1] * 1e7)), ORIGIN[2],
                      autocontinue=1, current=1)
    items = [home] + [over_the_wire(it, k + 1) for k, it in enumerate(mission.items)]
    # When flown from a hover at 1 m
    f = Flight(items, start=(0.0, 0.0, 1.0))
    assert f.run(60.0) == Mode.LAND
    # Then the vehicle never goes down to the home row: the takeoff (item 1) comes first
    assert f.pos()[:, 2].min() > 1.0 - 1e-6
    assert [s for _, s in f.reached] == [1, 2, 3]
    # while the same item with current = 0 (a PX4-convention client's first waypoint) is flown
    first = StoredItem(C.MAV_FRAME_GLOBAL, C.MAV_CMD_NAV_WAYPOINT, 0.0, 0.0, 0.0, 0.0,
                       home.x, home.y, ORIGIN[2] + 0.5)
    f = Flight([first], start=(0.0, 0.0, 1.0))
    assert f.run(30.0) is True and f.pos()[-1][2] == pytest.approx(0.5, abs=1e-6)


def test_mission_requested_again_while_flying_it_goes_on_and_after_hold_it_resumes():
    items = [enu_item(C.MAV_CMD_NAV_WAYPOINT, (4.0, 0.0, 1.0)),
             enu_item(C.MAV_CMD_NAV_WAYPOINT, (4.0, 4.0, 1.0))]
    c = Commander()
    c.mission_executor = MissionExecutor(ORIGIN, c, MissionStore(items))
    E = np.zeros(cl.N_EST)
    E[cl.E_POS + 2] = 1.0  # hovering at 1 m

    c.update(0.0, DT_S, E, True)
    c.take_over_in_flight(E)
    rows, t = [], 0.0

    def fly(seconds):
        nonlocal t
        for _ in range(int(seconds / DT_S)):
            t += DT_S
            R = c.update(t, DT_S, E, True)
            E[cl.E_POS:cl.E_POS + 3] = R[cl.R_POS:cl.R_POS + 3]
            E[cl.E_VEL:cl.E_VEL + 3] = R[cl.R_VEL:cl.R_VEL + 3]
            rows.append(R.copy())
    assert c.request_mode(Mode.MISSION)[0] == 0
    fly(4.0)
    # MISSION_START again in flight (MAVSDK's start_mission twice): nothing changes
    assert c.request_mode(Mode.MISSION)[0] == 0
    fly(0.5)
    P = np.array(rows)[:, cl.R_POS:cl.R_POS + 3]
    V = np.array(rows)[:, cl.R_VEL:cl.R_VEL + 3]
    assert np.max(np.abs(np.diff(V, axis=0))) < (ACC_MAX_M_S2 * 1.1) * DT_S
    assert np.linalg.norm(V[-1]) > 0.9  # still cruising at 1 m/s toward item 0
    # HOLD for a moment, then MISSION: it resumes from where the hold took the reference
    c.request_mode(Mode.HOLD)
    fly(3.0)
    assert c.request_mode(Mode.MISSION)[0] == 0
    fly(30.0)
    assert c.mode == Mode.HOLD  # the mission ended
    P = np.array(rows)[:, cl.R_POS:cl.R_POS + 3]
    assert P[-1] == pytest.approx([4.0, 4.0, 1.0], abs=1e-6)
    assert np.max(np.abs(np.diff(P, axis=0))) < 1.1 * DT_S


# ------------------------------------------------------- NAV_LAND through the commander
class _CommanderFlight:
    """A commander with its executor, its estimate following the reference exactly (the
    estimate's height clipped at the ground), stepped at DT_S; records MISSION_ITEM_REACHED
    with the sim time and the commander's mode and armed state at that step."""

    def __init__(self, items):
        self.c = Commander()
        self.ex = self.c.mission_executor = MissionExecutor(ORIGIN, self.c, MissionStore(items))
        self.E = np.zeros(cl.N_EST)
        self.t = 0.0
        self.reached: list[tuple[float, int, Mode, bool]] = []
        self.c.update(0.0, DT_S, self.E, True)
        assert self.c.request_arm(True)[0] == 0

    def fly(self, seconds: float, until=None) -> None:
        for _ in range(int(round(seconds / DT_S))):
            self.t += DT_S
            R = self.c.update(self.t, DT_S, self.E, True)
            if self.c.armed:
                self.E[cl.E_POS:cl.E_POS + 3] = R[cl.R_POS:cl.R_POS + 3]
                self.E[cl.E_VEL:cl.E_VEL + 3] = R[cl.R_VEL:cl.R_VEL + 3]
                if self.E[cl.E_POS + 2] <= 0.0:  # on the ground
                    self.E[cl.E_POS + 2] = 0.0
                    self.E[cl.E_VEL:cl.E_VEL + 3] = 0.0
            self.reached += [(self.t, s, self.c.mode, self.c.armed)
                             for s in self.ex.pop_reached()]
            if until is not None and until(self):
                return


def _hover_test_items():
    mission = load_mission(MISSIONS / "hover_test.plan")
    return [over_the_wire(it, k) for k, it in enumerate(mission.items)]


def test_nav_land_is_reached_at_touchdown_then_the_vehicle_disarms():
    # Given the hover test (takeoff to 1 m, loiter 10 s, NAV_LAND) flown through the commander
    f = _CommanderFlight(_hover_test_items())
    assert f.c.request_mode(Mode.MISSION)[0] == 0
    f.fly(60.0, until=lambda f: f.c.landing)
    t_handover = f.t
    # When the mission's landing begins (still in MISSION, as PX4), the land item is still to
    # come: ACTIVE at it
    assert f.c.mode == Mode.MISSION and [s for _, s, _, _ in f.reached] == [0, 1]
    assert f.ex.mission_state == mavlink.MISSION_STATE_ACTIVE and f.ex.current_seq == 2
    f.fly(30.0, until=lambda f: not f.c.armed)
    # Then it is reached when the vehicle touches down (on the ground, still armed, in MISSION),
    # about 1 m / the landing speed after the hand-over, and the mission is complete
    t_land, seq, mode, armed = f.reached[-1]
    assert seq == 2 and mode == Mode.MISSION and armed
    assert f.E[cl.E_POS + 2] == 0.0
    assert t_land - t_handover > 0.8 / f.c.params.land_speed_m_s
    assert not f.c.armed  # and it disarmed after that, on the ground
    assert f.ex.mission_state == mavlink.MISSION_STATE_COMPLETE and not f.ex.landing
    assert [s for _, s, _, _ in f.reached] == [0, 1, 2]


def test_a_mission_landing_left_before_touchdown_resumes_at_the_land_item():
    f = _CommanderFlight(_hover_test_items())
    assert f.c.request_mode(Mode.MISSION)[0] == 0
    f.fly(60.0, until=lambda f: f.c.landing)
    f.fly(0.5)
    z_left = f.E[cl.E_POS + 2]
    assert 0.3 < z_left < 1.0  # descending
    # When the operator takes over (HOLD) before the touchdown
    assert f.c.request_mode(Mode.HOLD)[0] == 0
    f.fly(2.0)
    # Then the land item is not reached and the mission is paused at it
    assert [s for _, s, _, _ in f.reached] == [0, 1]
    assert not f.ex.landing
    assert f.ex.mission_state == mavlink.MISSION_STATE_PAUSED and f.ex.current_seq == 2
    # and MISSION again lands there and reaches it at the touchdown
    assert f.c.request_mode(Mode.MISSION)[0] == 0
    f.fly(30.0, until=lambda f: not f.c.armed)
    assert [s for _, s, _, _ in f.reached] == [0, 1, 2]
    assert f.reached[-1][2] == Mode.MISSION and f.reached[-1][3]
    assert f.ex.mission_state == mavlink.MISSION_STATE_COMPLETE


def test_nav_delay_holds_where_the_vehicle_is_then_goes_on():
    """MAVSDK's loiter_time_s: a NAV_DELAY after a waypoint holds there for param1 s (reached
    as it begins), then the mission continues."""
    items = [enu_item(C.MAV_CMD_NAV_WAYPOINT, (2.0, 0.0, 1.0)),
             do_item(C.MAV_CMD_NAV_DELAY, (3.0, -1.0, -1.0, -1.0)),
             enu_item(C.MAV_CMD_NAV_WAYPOINT, (2.0, 2.0, 1.0))]
    f = Flight(items, start=(0.0, 0.0, 1.0))
    assert f.run(60.0) is True
    times = dict((s, t) for t, s in f.reached)
    assert sorted(times) == [0, 1, 2]
    t, P = f.T[:, 0], f.pos()
    still = (t >= times[1]) & (t <= times[1] + 3.0 - 1e-9)
    assert np.abs(P[still] - [2.0, 0.0, 1.0]).max() < 1e-6  # held there for 3 s
    left = t[(t > times[1]) & (np.linalg.norm(P - [2.0, 0.0, 1.0], axis=1) > 1e-3)]
    assert left[0] >= times[1] + 3.0 - 1e-9  # and only then went on
    assert P[-1] == pytest.approx([2.0, 2.0, 1.0], abs=1e-6)


def test_loiter_unlimited_holds_at_its_position_until_set_current_moves_it_on():
    """NAV_LOITER_UNLIM (QGC's "Loiter", PX4's unlimited loiter): reached on arrival, then
    held there, the mission active at that item, for as long as nothing else is asked; a
    MISSION_SET_CURRENT to the next item flies on (it was refused as unsupported)."""
    items = [enu_item(C.MAV_CMD_NAV_WAYPOINT, (1.0, 0.0, 1.0)),
             enu_item(C.MAV_CMD_NAV_LOITER_UNLIM, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0, 90.0)),
             enu_item(C.MAV_CMD_NAV_WAYPOINT, (0.0, 1.0, 1.0))]
    f = Flight(items, start=(0.0, 0.0, 1.0))
    assert f.run(120.0) is False  # still loitering after 120 s of sim time
    assert [s for _, s in f.reached] == [0, 1]
    assert f.ex.current_seq == 1 and f.ex.mission_state == STATE_ACTIVE
    assert f.pos()[-1] == pytest.approx([1.0, 1.0, 1.0], abs=1e-6)
    assert np.allclose(f.vel()[-500:], 0.0)
    assert f.T[-1, 1 + cl.R_YAW] == pytest.approx(0.0, abs=1e-6)  # param4 90 deg: east
    assert f.ex.set_current(2)
    assert f.run(60.0) is True
    assert [s for _, s in f.reached] == [0, 1, 2]
    assert f.pos()[-1] == pytest.approx([0.0, 1.0, 1.0], abs=1e-6)


def test_camera_and_gimbal_items_are_skipped_in_flight():
    """PX4 skips what it has no hardware for: a QBall2 carries no camera or gimbal."""
    cam = [do_item(C.MAV_CMD_DO_MOUNT_CONTROL, (-30.0, 0.0, 0.0, 0.0)),
           do_item(C.MAV_CMD_IMAGE_START_CAPTURE, (0.0, 0.0, 1.0, 0.0))]
    items = [enu_item(C.MAV_CMD_NAV_WAYPOINT, (2.0, 0.0, 1.0)), *cam,
             enu_item(C.MAV_CMD_NAV_WAYPOINT, (2.0, 2.0, 1.0))]
    plain = Flight([items[0], items[3]], start=(0.0, 0.0, 1.0))
    f = Flight(items, start=(0.0, 0.0, 1.0))
    assert f.run(60.0) is True and plain.run(60.0) is True
    assert [s for _, s in f.reached] == [0, 3]  # only the navigation items are reached
    assert np.array_equal(f.pos(), plain.pos())  # the same flight as without them
