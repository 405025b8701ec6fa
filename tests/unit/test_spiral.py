"""The paper's spiral mission and the other reference missions."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from qball_common.geodesy import DEFAULT_ORIGIN, GeoOrigin
from gcs_tools.missionfile import (
    format_plan,
    format_waypoints,
    item_position_enu_m,
    load_mission,
    save_mission,
    validate_mission,
)
from gcs_tools.spiral import (
    PAPER_SPEED_M_S,
    PAPER_T_END_S,
    PAPER_T_START_S,
    helix_point,
    hover_mission,
    main,
    shipped_files,
    shipped_missions,
    spiral_mission,
    spiral_points,
    square_mission,
)

MISSIONS_DIR = Path(__file__).resolve().parents[2] / "missions"
NAV_POINTS = (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_SPLINE_WAYPOINT)


def helix_items(mission):
    return [it for it in mission.items if it.command in NAV_POINTS]


def enu(item, home=DEFAULT_ORIGIN):
    return item_position_enu_m(item, home)


def dist(a, b):
    return math.dist(a, b)


def test_paper_speed_is_the_helix_speed():
    """Given the analytic helix
    When differentiated numerically at several times
    Then its speed is constant and equal to PAPER_SPEED_M_S = 0.6362 m/s."""
    assert PAPER_SPEED_M_S == pytest.approx(0.6362, abs=1e-4)
    h = 1e-6
    for t_s in (5.0, 12.3, 20.0, 34.9):
        speed = dist(helix_point(t_s + h), helix_point(t_s - h)) / (2 * h)
        assert speed == pytest.approx(PAPER_SPEED_M_S, rel=1e-8)


def test_default_spiral_has_takeoff_speed_points_land():
    """Given the default spiral mission
    When its items are listed
    Then it is NAV_TAKEOFF to 0.5 m, DO_CHANGE_SPEED (ground, 0.636 m/s), 37 waypoints
    in frame GLOBAL_RELATIVE_ALT_INT with hold 0 and a 0.1 m acceptance radius,
    then NAV_LAND below the last point, with home at the default origin."""
    mission = spiral_mission()
    commands = [it.command for it in mission.items]
    assert commands == ([mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_DO_CHANGE_SPEED]
                        + [mavlink.MAV_CMD_NAV_WAYPOINT] * 37 + [mavlink.MAV_CMD_NAV_LAND])
    assert mission.home == DEFAULT_ORIGIN
    takeoff, speed, land = mission.items[0], mission.items[1], mission.items[-1]
    assert enu(takeoff) == pytest.approx((0.0, 0.0, 0.5), abs=1e-6)
    assert (speed.param1, speed.param2, speed.lat_deg, speed.lon_deg, speed.alt_m) == \
        (1.0, PAPER_SPEED_M_S, 0.0, 0.0, 0.0)
    for it in helix_items(mission):
        assert it.frame == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        assert (it.param1, it.param2) == (0.0, 0.1)
    assert enu(land) == pytest.approx((0.0, 4.0, 0.0), abs=1e-6)
    assert validate_mission(mission) == []


def test_spiral_points_lie_on_the_paper_helix_at_equal_times():
    """Given the default spiral mission
    When its waypoints are converted back to ENU
    Then waypoint k is the analytic helix at t = 5 + k * 30/36 s within 1e-6 m."""
    points = [enu(it) for it in helix_items(spiral_mission())]
    dt_s = (PAPER_T_END_S - PAPER_T_START_S) / (len(points) - 1)
    assert dt_s == pytest.approx(30.0 / 36.0)
    worst_m = max(dist(p, helix_point(PAPER_T_START_S + k * dt_s))
                  for k, p in enumerate(points))
    assert worst_m < 1e-6


def test_spiral_starts_and_ends_where_the_paper_does():
    """Given the default spiral
    When its first and last waypoints are converted back to ENU
    Then they are (0, 0, 0.5) and (0, 4, 3.5) within 1e-6 m."""
    points = [enu(it) for it in helix_items(spiral_mission())]
    assert dist(points[0], (0.0, 0.0, 0.5)) < 1e-6
    assert dist(points[-1], (0.0, 4.0, 3.5)) < 1e-6


@pytest.mark.parametrize("speed_m_s", [PAPER_SPEED_M_S, 0.3, 1.7])
def test_points_are_equally_spaced_in_time_at_the_given_speed(speed_m_s):
    """Given a spiral at some speed
    When the waypoint times and positions are compared
    Then times are equally spaced, each arc (length from the helix geometry) takes
    arc / speed, and the mission's chords between waypoints are all equal."""
    samples = spiral_points(speed_m_s=speed_m_s)
    times = [t for t, _ in samples]
    arc_m = math.hypot(2 * math.pi * 2.0, 2.0) / 24  # one of 24 steps per turn
    for a, b in zip(times, times[1:]):
        assert b - a == pytest.approx(arc_m / speed_m_s, rel=1e-12)
    assert times[-1] == pytest.approx(1.5 * 24 * arc_m / speed_m_s)
    mission_points = [enu(it) for it in helix_items(spiral_mission(speed_m_s=speed_m_s))]
    chords = [dist(a, b) for a, b in zip(mission_points, mission_points[1:])]
    assert max(chords) - min(chords) < 1e-6
    assert mission_points[1] == pytest.approx(samples[1][1], abs=1e-6)


def test_paper_spiral_timing_matches_the_paper():
    """Given the default spiral
    When its sample times are read
    Then it lasts the paper's 30 s."""
    times = [t for t, _ in spiral_points()]
    assert times[0] == 0.0
    assert times[-1] == pytest.approx(PAPER_T_END_S - PAPER_T_START_S, rel=1e-12)


@pytest.mark.parametrize(("clockwise", "sign"), [(True, -1.0), (False, 1.0)])
def test_spiral_turns_in_the_requested_direction(clockwise, sign):
    """Given a spiral clockwise (paper) or counter-clockwise
    When consecutive radius vectors from the centre are crossed
    Then the turn is negative about +z for clockwise seen from above, positive otherwise."""
    pts = [p for _, p in spiral_points(clockwise=clockwise)]
    cx, cy = 0.0, 2.0
    for a, b in zip(pts, pts[1:]):
        cross_z = (a[0] - cx) * (b[1] - cy) - (a[1] - cy) * (b[0] - cx)
        assert math.copysign(1.0, cross_z) == sign


def test_spiral_parameters_shape_the_helix():
    """Given a spiral with another centre, radius, climb and turns
    When its points are examined
    Then they stay at the radius from the centre, climb climb_per_turn per turn,
    and there are turns * points_per_turn + 1 of them."""
    pts = [p for _, p in spiral_points(center_enu_m=(5.0, -3.0), radius_m=1.5,
                                       climb_per_turn_m=0.5, turns=2.0, start_alt_m=1.0,
                                       points_per_turn=12, start_angle_rad=0.0)]
    assert len(pts) == 25
    for p in pts:
        assert math.hypot(p[0] - 5.0, p[1] + 3.0) == pytest.approx(1.5, abs=1e-12)
    assert pts[0] == pytest.approx((6.5, -3.0, 1.0))
    assert pts[12][2] == pytest.approx(1.5) and pts[-1][2] == pytest.approx(2.0)


def test_spiral_options_change_the_items():
    """Given spiral options spline, no takeoff, no land
    When the mission is built
    Then spline waypoints are used and the takeoff / land items are left out."""
    spline = spiral_mission(spline=True, takeoff=False, land=False)
    assert spline.items[0].command == mavlink.MAV_CMD_DO_CHANGE_SPEED
    assert {it.command for it in spline.items[1:]} == {mavlink.MAV_CMD_NAV_SPLINE_WAYPOINT}
    assert len(spline.items) == 38
    other_home = GeoOrigin(-35.363262, 149.165237, 584.0)
    moved = spiral_mission(origin=other_home)
    assert moved.home == other_home
    assert enu(helix_items(moved)[-1], other_home) == pytest.approx((0.0, 4.0, 3.5), abs=1e-6)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"radius_m": 0.0}, "radius_m must be a finite number > 0, got 0.0"),
        ({"turns": -1.0}, "turns must be a finite number > 0"),
        ({"speed_m_s": math.nan}, "speed_m_s must be a finite number > 0"),
        ({"points_per_turn": 0}, "points_per_turn must be an integer >= 1, got 0"),
        ({"start_alt_m": math.inf}, "start_alt_m must be a finite number"),
    ],
)
def test_bad_spiral_parameters_are_rejected(kwargs, message):
    """Given an invalid spiral parameter
    When the mission is built
    Then ValueError names the parameter and its value."""
    with pytest.raises(ValueError) as info:
        spiral_mission(**kwargs)
    assert message in str(info.value)


def test_hover_mission_takes_off_loiters_10_s_and_lands():
    """Given the default hover mission
    When its items are listed
    Then it takes off to 1 m, loiters 10 s at 1 m above the origin, and lands there."""
    mission = hover_mission()
    assert [it.command for it in mission.items] == [
        mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_LOITER_TIME, mavlink.MAV_CMD_NAV_LAND]
    takeoff, loiter, land = mission.items
    assert loiter.param1 == 10.0
    assert enu(takeoff) == pytest.approx((0.0, 0.0, 1.0), abs=1e-6)
    assert enu(loiter) == pytest.approx((0.0, 0.0, 1.0), abs=1e-6)
    assert enu(land) == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
    assert validate_mission(mission) == []


def test_square_mission_flies_a_2_m_square_at_1_m():
    """Given the default square mission
    When its waypoints are converted back to ENU
    Then they visit the corners of a 2 m square at 1 m counter-clockwise from the
    start corner and return to it before landing."""
    mission = square_mission()
    commands = [it.command for it in mission.items]
    assert commands[0] == mavlink.MAV_CMD_NAV_TAKEOFF
    assert commands[-1] == mavlink.MAV_CMD_NAV_LAND
    corners = [enu(it) for it in helix_items(mission)]
    expected = [(2.0, 0.0, 1.0), (2.0, 2.0, 1.0), (0.0, 2.0, 1.0), (0.0, 0.0, 1.0)]
    for got, want in zip(corners, expected, strict=True):
        assert dist(got, want) < 1e-6
    assert validate_mission(mission) == []


def test_shipped_files_equal_freshly_generated_ones(tmp_path):
    """Given the mission files shipped in missions/
    When the missions are generated again and saved
    Then every file is byte-identical to the shipped one."""
    names = sorted(shipped_files())
    assert names == sorted(p.name for p in MISSIONS_DIR.iterdir()
                           if p.suffix in (".plan", ".waypoints"))
    for stem, mission in shipped_missions().items():
        for suffix in (".plan", ".waypoints"):
            fresh = tmp_path / f"{stem}{suffix}"
            save_mission(mission, fresh)
            shipped = MISSIONS_DIR / f"{stem}{suffix}"
            assert fresh.read_bytes() == shipped.read_bytes(), shipped.name


def test_shipped_files_load_back_as_the_generated_missions():
    """Given the shipped files
    When each is loaded
    Then it equals the generated mission, in both formats."""
    for stem, mission in shipped_missions().items():
        for suffix in (".plan", ".waypoints"):
            assert load_mission(MISSIONS_DIR / f"{stem}{suffix}") == mission


def test_cli_writes_and_checks_the_files(tmp_path):
    """Given an empty directory
    When the CLI checks it, writes it, then checks it again
    Then the first check fails (1), the write succeeds (0) and the second check passes (0);
    a missing output directory is a usage error (2)."""
    assert main(["--check", "--out-dir", str(tmp_path)]) == 1
    assert main(["--out-dir", str(tmp_path)]) == 0
    assert main(["--check", "--out-dir", str(tmp_path)]) == 0
    assert main(["--out-dir", str(tmp_path / "missing")]) == 2
    (tmp_path / "square.plan").write_text("{}")
    assert main(["--check", "--out-dir", str(tmp_path)]) == 1
    text = format_waypoints(shipped_missions()["square"])
    assert (tmp_path / "square.waypoints").read_text() == text
    assert format_plan(shipped_missions()["square"]).startswith("{\n")
