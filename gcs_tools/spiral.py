"""Reference missions: the paper's helix, a hover test and a square.

The paper's reference trajectory (world frame ENU, m; t in s) is a take-off to
0.5 m by t = 5 s followed by the helix

    [x, y, z] = [2 cos(pi t / 10), -2 sin(pi t / 10) + 2, 0.1 t],  t in [5, 35] s

centred on (0, 2), radius 2 m, clockwise seen from above (angular rate
-pi/10 rad/s), climbing 0.1 m/s (2 m per turn), 1.5 turns, from (0, 0, 0.5) to
(0, 4, 3.5). Its speed is constant, sqrt((0.2 pi)^2 + 0.1^2) = 0.6362 m/s, so
waypoints equally spaced along it are equally spaced in time, and a mission
flown at that speed through them with a smooth time-parameterised trajectory
reproduces the reference. :func:`spiral_mission` with its defaults builds that
mission; :func:`helix_point` is the analytic reference for comparisons.

``python -m gcs_tools.spiral --out-dir missions`` regenerates the shipped
mission files (``--check`` only compares them).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from qball_common.mavwire import mavlink  # the MAVLink 2 dialect, set up once

from qball_common import cliargs as ca
from qball_common.geodesy import DEFAULT_ORIGIN, GeoOrigin
from qball_common import mission_limits as limits
from gcs_tools.missionfile import (
    Mission,
    MissionItem,
    format_plan,
    format_waypoints,
    item_at_enu_m,
)

__all__ = [
    "PAPER_T_START_S",
    "PAPER_T_END_S",
    "PAPER_SPEED_M_S",
    "helix_point",
    "spiral_points",
    "spiral_mission",
    "square_mission",
    "hover_mission",
    "shipped_missions",
    "main",
]

#: The paper's helix runs from t = 5 s to t = 35 s (after a take-off to 0.5 m).
PAPER_T_START_S = 5.0
PAPER_T_END_S = 35.0
#: Its constant speed: horizontal 2 m * pi/10 rad/s, vertical 0.1 m/s.
PAPER_SPEED_M_S = math.hypot(2.0 * math.pi / 10.0, 0.1)

#: Acceptance radius of the helix waypoints (MAVLink NAV_WAYPOINT param2), m.
WAYPOINT_ACCEPT_RADIUS_M = 0.1
#: DO_CHANGE_SPEED param1: speed type ground speed (what QGC writes for multirotors).
_SPEED_TYPE_GROUND = 1.0
#: DO_CHANGE_SPEED param3: -1 = leave throttle unchanged (QGC's value).
_THROTTLE_NO_CHANGE = -1.0

#: Generated coordinates are rounded to these decimals: 1e-12 deg is < 0.1 um, 1e-9 m
#: is 1 nm; this removes the conversion's last-bit noise (47.39774200000001) from the
#: shipped files without moving any point measurably.
_LATLON_DECIMALS = 12
_ALT_DECIMALS = 9

_Frame = int


def _at_enu_m(command: int, pos_enu_m: tuple[float, float, float], origin: GeoOrigin,
              frame: _Frame, **params: float) -> MissionItem:
    item = item_at_enu_m(command, pos_enu_m, origin, frame=frame, **params)
    return MissionItem(item.command, item.frame, item.param1, item.param2, item.param3,
                       item.param4, round(item.lat_deg, _LATLON_DECIMALS) + 0.0,
                       round(item.lon_deg, _LATLON_DECIMALS) + 0.0,
                       round(item.alt_m, _ALT_DECIMALS) + 0.0, item.autocontinue)


def helix_point(t_s: float) -> tuple[float, float, float]:
    """The paper's reference helix at time t_s (world ENU m); meant for t_s in [5, 35]."""
    angle_rad = math.pi * t_s / 10.0
    return (2.0 * math.cos(angle_rad), -2.0 * math.sin(angle_rad) + 2.0, 0.1 * t_s)


def _check_positive(func: str, **values: float) -> None:
    for name, value in values.items():
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f"{func}: {name} must be a finite number > 0, got {value!r}")


def _check_finite(func: str, **values: float) -> None:
    for name, value in values.items():
        if not (isinstance(value, (int, float)) and math.isfinite(value)):
            raise ValueError(f"{func}: {name} must be a finite number, got {value!r}")


def spiral_points(
    center_enu_m: tuple[float, float] = (0.0, 2.0),
    radius_m: float = 2.0,
    climb_per_turn_m: float = 2.0,
    turns: float = 1.5,
    start_alt_m: float = 0.5,
    points_per_turn: int = 24,
    speed_m_s: float = PAPER_SPEED_M_S,
    start_angle_rad: float = -math.pi / 2.0,
    clockwise: bool = True,
) -> list[tuple[float, tuple[float, float, float]]]:
    """Points equally spaced along a helix, as (t_s since the first point, pos_enu_m).

    The helix has constant speed ``speed_m_s``; there are
    ceil(turns * points_per_turn) segments, both ends included. More waypoints than a
    mission may hold (:data:`qball_common.mission_limits.MAX_ITEMS`) are refused
    (ValueError) before anything is computed.
    """
    _check_positive("spiral_points", radius_m=radius_m, turns=turns, speed_m_s=speed_m_s)
    _check_finite("spiral_points", climb_per_turn_m=climb_per_turn_m,
                  start_alt_m=start_alt_m, start_angle_rad=start_angle_rad,
                  center_east_m=center_enu_m[0], center_north_m=center_enu_m[1])
    if isinstance(points_per_turn, bool) or not isinstance(points_per_turn, int) \
            or points_per_turn < 1:
        raise ValueError(f"spiral_points: points_per_turn must be an integer >= 1, "
                         f"got {points_per_turn!r}")
    waypoints = turns * points_per_turn + 1
    if waypoints > limits.MAX_ITEMS:  # refused before any point is computed
        raise ValueError(f"spiral_points: {turns:g} turns x {points_per_turn} points per turn "
                         f"make {waypoints:.0f} waypoints, more than the "
                         f"{limits.MAX_ITEMS} items a mission may have; use fewer turns or "
                         f"points per turn")
    segments = max(1, math.ceil(turns * points_per_turn - 1e-9))
    turn_length_m = math.hypot(2.0 * math.pi * radius_m, climb_per_turn_m)
    turn_time_s = turn_length_m / speed_m_s
    direction = -1.0 if clockwise else 1.0
    cx_m, cy_m = float(center_enu_m[0]), float(center_enu_m[1])
    points = []
    for k in range(segments + 1):
        turn_fraction = turns * k / segments
        angle_rad = start_angle_rad + direction * 2.0 * math.pi * turn_fraction
        pos_enu_m = (cx_m + radius_m * math.cos(angle_rad),
                     cy_m + radius_m * math.sin(angle_rad),
                     start_alt_m + climb_per_turn_m * turn_fraction)
        points.append((turn_fraction * turn_time_s, pos_enu_m))
    return points


def _takeoff(pos_enu_m: tuple[float, float, float], origin: GeoOrigin, frame: _Frame) -> MissionItem:
    # param1 pitch 0, param4 yaw NaN = keep the current heading
    return _at_enu_m(mavlink.MAV_CMD_NAV_TAKEOFF, pos_enu_m, origin, frame,
                     param4=math.nan)


def _land(pos_enu_m: tuple[float, float, float], origin: GeoOrigin, frame: _Frame) -> MissionItem:
    # param1 abort altitude 0 (default), param2 precision landing off, param4 yaw NaN
    return _at_enu_m(mavlink.MAV_CMD_NAV_LAND, pos_enu_m, origin, frame,
                     param4=math.nan)


def _waypoint(pos_enu_m: tuple[float, float, float], origin: GeoOrigin, frame: _Frame,
              spline: bool = False) -> MissionItem:
    if spline:  # param1 hold 0 s, params 2-4 unused
        return _at_enu_m(mavlink.MAV_CMD_NAV_SPLINE_WAYPOINT, pos_enu_m, origin, frame)
    # param1 hold 0 s, param2 acceptance radius, param3 pass through, param4 yaw unchanged
    return _at_enu_m(mavlink.MAV_CMD_NAV_WAYPOINT, pos_enu_m, origin, frame,
                     param2=WAYPOINT_ACCEPT_RADIUS_M, param4=math.nan)


def _change_speed(speed_m_s: float) -> MissionItem:
    # The exact form QGC writes (and recognises as its "flight speed" setting).
    return MissionItem(mavlink.MAV_CMD_DO_CHANGE_SPEED, mavlink.MAV_FRAME_MISSION,
                       _SPEED_TYPE_GROUND, float(speed_m_s), _THROTTLE_NO_CHANGE, 0.0,
                       0.0, 0.0, 0.0)


def spiral_mission(
    center_enu_m: tuple[float, float] = (0.0, 2.0),
    radius_m: float = 2.0,
    climb_per_turn_m: float = 2.0,
    turns: float = 1.5,
    start_alt_m: float = 0.5,
    points_per_turn: int = 24,
    speed_m_s: float = PAPER_SPEED_M_S,
    start_angle_rad: float = -math.pi / 2.0,
    clockwise: bool = True,
    origin: GeoOrigin = DEFAULT_ORIGIN,
    takeoff: bool = True,
    land: bool = True,
    spline: bool = False,
    frame: _Frame = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
) -> Mission:
    """A helix mission; the defaults reproduce the paper's reference (see module doc).

    Items: NAV_TAKEOFF to start_alt_m at the first point (if ``takeoff``),
    DO_CHANGE_SPEED to ``speed_m_s`` (ground speed), the helix points as
    NAV_WAYPOINT (or NAV_SPLINE_WAYPOINT if ``spline``), NAV_LAND below the
    last point (if ``land``). Home is ``origin``; positions are ENU about it.
    """
    points = spiral_points(center_enu_m, radius_m, climb_per_turn_m, turns, start_alt_m,
                           points_per_turn, speed_m_s, start_angle_rad, clockwise)
    items: list[MissionItem] = []
    first_enu_m, last_enu_m = points[0][1], points[-1][1]
    if takeoff:
        items.append(_takeoff(first_enu_m, origin, frame))
    items.append(_change_speed(speed_m_s))
    items.extend(_waypoint(pos_enu_m, origin, frame, spline) for _, pos_enu_m in points)
    if land:
        items.append(_land((last_enu_m[0], last_enu_m[1], 0.0), origin, frame))
    return Mission(items=items, home=origin)


def square_mission(
    side_m: float = 2.0,
    alt_m: float = 1.0,
    corner_enu_m: tuple[float, float] = (0.0, 0.0),
    speed_m_s: float = 0.5,
    clockwise: bool = False,
    origin: GeoOrigin = DEFAULT_ORIGIN,
    frame: _Frame = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
) -> Mission:
    """Take off at a corner, fly a square (east first, counter-clockwise by default), land.

    The square spans ``side_m`` east and north of ``corner_enu_m`` (west and
    north if ``clockwise``) at ``alt_m`` above home.
    """
    _check_positive("square_mission", side_m=side_m, alt_m=alt_m, speed_m_s=speed_m_s)
    _check_finite("square_mission", corner_east_m=corner_enu_m[0],
                  corner_north_m=corner_enu_m[1])
    x0_m, y0_m = float(corner_enu_m[0]), float(corner_enu_m[1])
    dx_m = -side_m if clockwise else side_m
    corners = [(x0_m + dx_m, y0_m), (x0_m + dx_m, y0_m + side_m), (x0_m, y0_m + side_m),
               (x0_m, y0_m)]
    items = [_takeoff((x0_m, y0_m, alt_m), origin, frame), _change_speed(speed_m_s)]
    items.extend(_waypoint((x_m, y_m, alt_m), origin, frame) for x_m, y_m in corners)
    items.append(_land((x0_m, y0_m, 0.0), origin, frame))
    return Mission(items=items, home=origin)


def hover_mission(
    position_enu_m: tuple[float, float] = (0.0, 0.0),
    alt_m: float = 1.0,
    hold_s: float = 10.0,
    origin: GeoOrigin = DEFAULT_ORIGIN,
    frame: _Frame = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
) -> Mission:
    """Take off to ``alt_m``, hold position for ``hold_s`` (NAV_LOITER_TIME), land."""
    _check_positive("hover_mission", alt_m=alt_m, hold_s=hold_s)
    _check_finite("hover_mission", east_m=position_enu_m[0], north_m=position_enu_m[1])
    x_m, y_m = float(position_enu_m[0]), float(position_enu_m[1])
    # NAV_LOITER_TIME: param1 time s, param2 heading not required, param3 radius 0, param4 xtrack 0
    loiter = _at_enu_m(mavlink.MAV_CMD_NAV_LOITER_TIME, (x_m, y_m, alt_m), origin, frame,
                       param1=float(hold_s))
    items = [_takeoff((x_m, y_m, alt_m), origin, frame), loiter,
             _land((x_m, y_m, 0.0), origin, frame)]
    return Mission(items=items, home=origin)


def shipped_missions() -> dict[str, Mission]:
    """The missions shipped in ``missions/``, by file stem, from the default generators."""
    return {
        "paper_spiral": spiral_mission(),
        "hover_test": hover_mission(),
        "square": square_mission(),
    }


def shipped_files() -> dict[str, str]:
    """File name -> exact text of every shipped mission file."""
    files = {}
    for stem, mission in shipped_missions().items():
        files[f"{stem}.plan"] = format_plan(mission, name=f"{stem}.plan")
        files[f"{stem}.waypoints"] = format_waypoints(mission)
    return files


def main(argv: list[str] | None = None) -> int:
    parser = ca.OneLineParser(
        prog="python -m gcs_tools.spiral",
        description="Write the reference missions (paper spiral, hover test, square) as "
                    "QGC .plan and QGC WPL 110 .waypoints files, or check existing ones.")
    parser.add_argument("--out-dir", default="missions",
                        help="directory of the mission files (default: %(default)s)")
    parser.add_argument("--check", action="store_true",
                        help="do not write; exit 1 if any file is missing or differs")
    args = parser.parse_args(argv)
    out_dir = Path(args.out_dir)
    if not args.check and not out_dir.is_dir():
        print(f"error: --out-dir {out_dir} is not a directory", file=sys.stderr)
        return 2
    stale = []
    for file_name, text in shipped_files().items():
        path = out_dir / file_name
        if args.check:
            if not path.is_file() or path.read_text(encoding="utf-8") != text:
                stale.append(str(path))
            continue
        with open(path, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
        print(f"wrote {path}")
    if stale:
        print("out of date: " + ", ".join(stale), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
