"""Mission files: QGC WPL 110 (``.waypoints``) and QGroundControl ``.plan`` JSON.

The in-memory model is small and frame-explicit:

* :class:`MissionItem` is one MAVLink mission item with float64 fields
  (``param1..param4``, ``lat_deg``, ``lon_deg``, ``alt_m`` are MAVLink's
  param1..param7). ``alt_m`` is relative to home in
  MAV_FRAME_GLOBAL_RELATIVE_ALT(_INT) (3, 6) and AMSL in MAV_FRAME_GLOBAL(_INT)
  (0, 5). Non-positional commands (DO_CHANGE_SPEED, DO_JUMP, RETURN_TO_LAUNCH)
  carry 0 there.
* :class:`Mission` is the items to fly plus the home position. Home is *not* an
  item: ``Mission.items[k]`` is uploaded as mission sequence number ``k`` (the
  PX4 / MAVSDK convention), and a DO_JUMP's ``param1`` is the index into
  ``Mission.items`` of its target. The files store home as row/sequence 0, so
  they number items from 1; the readers and writers convert.

Both formats round-trip float64 values exactly: ``.waypoints`` writes every
number with the fewest decimals (at least 8) that read back to the same
double, ``.plan`` writes Python's shortest round-trip repr. NaN parameters mean
"unset" in MAVLink (e.g. yaw); ``.plan`` stores them as ``null`` like QGC does,
``.waypoints`` as ``NaN``. Items compare equal when NaN meets NaN.

Reading errors are :class:`MissionFileError` with one line that names the file,
the line (``.waypoints``) or item index (``.plan``) and the field.
:func:`validate_mission` checks a parsed mission against what the autopilot
supports and returns readable problems instead of raising.
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Union

from qball_common.mavwire import mavlink  # the MAVLink 2 dialect, set up once

from qball_common.geodesy import GeoOrigin, enu_to_geodetic, geodetic_to_enu
from qball_common import mission_limits as limits

__all__ = [
    "mission_file_suffix",
    "MissionItem",
    "Mission",
    "MissionFileError",
    "SUPPORTED_COMMANDS",
    "POSITIONAL_COMMANDS",
    "SUPPORTED_FRAMES",
    "RELATIVE_ALT_FRAMES",
    "AMSL_FRAMES",
    "NON_POSITIONAL_COMMANDS",
    "NON_POSITIONAL_FRAMES",
    "WPL_HEADER",
    "format_waypoints",
    "format_plan",
    "read_waypoints",
    "write_waypoints",
    "read_plan",
    "write_plan",
    "load_mission",
    "save_mission",
    "validate_mission",
    "command_name",
    "item_at_enu_m",
    "item_position_enu_m",
]

logger = logging.getLogger(__name__)

PathLike = Union[str, "os.PathLike[str]"]

# the commands and frames: one table for the vehicle and the ground station
POSITIONAL_COMMANDS = limits.POSITIONAL_COMMANDS
NON_POSITIONAL_COMMANDS = limits.NON_POSITIONAL_COMMANDS
SUPPORTED_COMMANDS = limits.SUPPORTED_COMMANDS
RELATIVE_ALT_FRAMES = limits.RELATIVE_ALT_FRAMES
AMSL_FRAMES = limits.AMSL_FRAMES
#: Frames accepted for positional commands.
SUPPORTED_FRAMES = limits.GLOBAL_FRAMES
NON_POSITIONAL_FRAMES = limits.NON_POSITIONAL_FRAMES

WPL_HEADER = "QGC WPL 110"
_WPL_COLUMNS = (
    "INDEX", "CURRENT_WP", "COORD_FRAME", "COMMAND", "PARAM1", "PARAM2", "PARAM3",
    "PARAM4", "LAT", "LON", "ALT", "AUTOCONTINUE",
)
_PLAN_PARAM_NAMES = (
    "param1", "param2", "param3", "param4", "latitude", "longitude", "altitude",
)
#: QGroundControlQmlGlobal::AltitudeFrame values written next to positional items.
_QGC_ALTITUDE_MODE_RELATIVE = 1
_QGC_ALTITUDE_MODE_ABSOLUTE = 2
#: QGC's defaults for a multirotor (m/s); hoverSpeed is replaced by the mission's speed.
_QGC_DEFAULT_CRUISE_SPEED_M_S = 15.0
_QGC_DEFAULT_HOVER_SPEED_M_S = 5.0


class MissionFileError(ValueError):
    """A mission file could not be read or written.

    The message is one line: ``<file>:<line>: column <NAME>: <problem>`` for
    ``.waypoints`` and ``<file>: mission.items[<i>].<field>: <problem>`` for
    ``.plan``. The parts are also available as attributes.
    """

    def __init__(
        self,
        message: str,
        *,
        path: str | None = None,
        line: int | None = None,
        item_index: int | None = None,
        field: str | None = None,
    ) -> None:
        super().__init__(message)
        self.path = path
        self.line = line
        self.item_index = item_index
        self.field = field


def _same_float(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


@dataclass(frozen=True, eq=False)
class MissionItem:
    """One mission item (MAVLink MISSION_ITEM_INT semantics, float64 storage).

    command:      MAV_CMD number
    frame:        MAV_FRAME number (3/6: alt_m above home, 0/5: alt_m AMSL)
    param1..4:    MAVLink param1..param4 (meaning per command; NaN = unset)
    lat_deg:      MAVLink param5 / x, degrees
    lon_deg:      MAVLink param6 / y, degrees
    alt_m:        MAVLink param7 / z, metres
    autocontinue: continue to the next item when this one completes
    """

    command: int
    frame: int
    param1: float
    param2: float
    param3: float
    param4: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    autocontinue: bool = True

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MissionItem):
            return NotImplemented
        return (
            self.command == other.command
            and self.frame == other.frame
            and self.autocontinue == other.autocontinue
            and all(_same_float(a, b) for a, b in zip(self.params7, other.params7))
        )

    def __hash__(self) -> int:
        return hash((self.command, self.frame, self.autocontinue,
                     tuple("nan" if math.isnan(v) else v for v in self.params7)))

    @property
    def params7(self) -> tuple[float, float, float, float, float, float, float]:
        """MAVLink param1..param7 in order (param5..7 = lat, lon, alt)."""
        return (self.param1, self.param2, self.param3, self.param4,
                self.lat_deg, self.lon_deg, self.alt_m)

    @property
    def is_positional(self) -> bool:
        """True for commands whose lat/lon/alt are a position to fly to."""
        return self.command in POSITIONAL_COMMANDS


@dataclass
class Mission:
    """Mission items (home excluded) and the home position (AMSL)."""

    items: list[MissionItem]
    home: GeoOrigin


def command_name(command: int) -> str:
    """'NAV_WAYPOINT' for 16, 'command 12345' for an unknown number."""
    entry = mavlink.enums["MAV_CMD"].get(command)
    if entry is None or not entry.name.startswith("MAV_CMD_"):
        return f"command {command}"
    return entry.name[len("MAV_CMD_"):]


def _frame_name(frame: int) -> str:
    entry = mavlink.enums["MAV_FRAME"].get(frame)
    return entry.name if entry is not None else f"frame {frame}"


# ---------------------------------------------------------------------------
# ENU helpers


def item_at_enu_m(
    command: int,
    pos_enu_m: tuple[float, float, float],
    home: GeoOrigin,
    *,
    frame: int = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    param1: float = 0.0,
    param2: float = 0.0,
    param3: float = 0.0,
    param4: float = 0.0,
    autocontinue: bool = True,
) -> MissionItem:
    """A positional item at a world-frame point (ENU m about ``home``)."""
    lat_deg, lon_deg, alt_amsl_m = enu_to_geodetic(pos_enu_m, home)
    if frame in RELATIVE_ALT_FRAMES:
        alt_m = alt_amsl_m - home.alt_m
    elif frame in AMSL_FRAMES:
        alt_m = alt_amsl_m
    else:
        raise ValueError(f"item_at_enu_m: frame must be one of {sorted(SUPPORTED_FRAMES)}, "
                         f"got {frame}")
    return MissionItem(command, frame, float(param1), float(param2), float(param3),
                       float(param4), lat_deg, lon_deg, alt_m, bool(autocontinue))


def item_position_enu_m(
    item: MissionItem, home: GeoOrigin, origin: GeoOrigin | None = None
) -> tuple[float, float, float]:
    """World-frame position (ENU m about ``origin``, default ``home``) of a positional item."""
    if item.frame in RELATIVE_ALT_FRAMES:
        alt_amsl_m = item.alt_m + home.alt_m
    elif item.frame in AMSL_FRAMES:
        alt_amsl_m = item.alt_m
    else:
        raise ValueError(f"item_position_enu_m: {_frame_name(item.frame)} ({item.frame}) "
                         f"is not a global frame")
    return geodetic_to_enu(item.lat_deg, item.lon_deg, alt_amsl_m,
                           home if origin is None else origin)


# ---------------------------------------------------------------------------
# QGC WPL 110 (.waypoints)


def _format_float(value: float) -> str:
    """Fixed-point text with >= 8 decimals that parses back to the same double."""
    value = float(value)
    if math.isnan(value):
        return "NaN"
    if math.isinf(value):
        return "inf" if value > 0 else "-inf"
    for decimals in range(8, 400):
        text = f"{value:.{decimals}f}"
        if float(text) == value:
            return text
    return repr(value)  # not reached for finite doubles


def _parse_int(text: str, where: str, column: str, path: str, line: int) -> int:
    try:
        return int(text)
    except ValueError:
        raise MissionFileError(f"{where}: column {column}: {text!r} is not an integer",
                               path=path, line=line, field=column) from None


def _parse_float(text: str, where: str, column: str, path: str, line: int) -> float:
    try:
        return float(text)
    except ValueError:
        raise MissionFileError(f"{where}: column {column}: {text!r} is not a number",
                               path=path, line=line, field=column) from None


def _parse_flag(text: str, where: str, column: str, path: str, line: int) -> bool:
    value = _parse_int(text, where, column, path, line)
    if value not in (0, 1):
        raise MissionFileError(f"{where}: column {column}: must be 0 or 1, got {text!r}",
                               path=path, line=line, field=column)
    return value == 1


def read_waypoints(path: PathLike) -> Mission:
    """Read a QGC WPL 110 file; row 0 is home, the remaining rows are the items.

    Accepts what QGC, Mission Planner and MAVProxy write: tab-separated
    columns (MAVProxy's whitespace separation is accepted too), blank lines and
    ``#`` comment lines, CRLF line ends.
    """
    name = os.fspath(path)
    text = Path(path).read_text(encoding="utf-8-sig")
    lines = text.splitlines()
    if not lines or not lines[0].strip():
        raise MissionFileError(f"{name}:1: empty header, expected {WPL_HEADER!r}",
                               path=name, line=1, field="header")
    header = lines[0].strip()
    if header != WPL_HEADER:
        raise MissionFileError(f"{name}:1: header {header[:40]!r} is not {WPL_HEADER!r}",
                               path=name, line=1, field="header")

    home: GeoOrigin | None = None
    items: list[MissionItem] = []
    for line_no, raw in enumerate(lines[1:], start=2):
        stripped = raw.strip()
        if not stripped or stripped.startswith("#"):
            continue
        where = f"{name}:{line_no}"
        cols = [c.strip() for c in stripped.split("\t")]
        if len(cols) != len(_WPL_COLUMNS):
            cols = stripped.split()
        if len(cols) != len(_WPL_COLUMNS):
            raise MissionFileError(
                f"{where}: expected {len(_WPL_COLUMNS)} tab-separated columns "
                f"({' '.join(_WPL_COLUMNS)}), got {len(stripped.split(chr(9)))}",
                path=name, line=line_no, field="columns")

        seq = 0 if home is None else len(items) + 1
        index = _parse_int(cols[0], where, "INDEX", name, line_no)
        if index != seq:
            raise MissionFileError(f"{where}: column INDEX: expected {seq}, got {index}",
                                   path=name, line=line_no, field="INDEX")
        _parse_flag(cols[1], where, "CURRENT_WP", name, line_no)
        frame = _parse_int(cols[2], where, "COORD_FRAME", name, line_no)
        command = _parse_int(cols[3], where, "COMMAND", name, line_no)
        values = [_parse_float(cols[i], where, _WPL_COLUMNS[i], name, line_no)
                  for i in range(4, 11)]
        autocontinue = _parse_flag(cols[11], where, "AUTOCONTINUE", name, line_no)
        for column, value in zip(("LAT", "LON", "ALT"), values[4:]):
            if not math.isfinite(value):
                raise MissionFileError(f"{where}: column {column}: {value!r} is not finite",
                                       path=name, line=line_no, field=column)

        if home is None:
            if command != mavlink.MAV_CMD_NAV_WAYPOINT:
                # QGC, Mission Planner and MAVProxy write home as a NAV_WAYPOINT; MAVProxy's
                # 'wp load' sends the row to the vehicle, which checks it as an item
                raise MissionFileError(
                    f"{where}: home row: column COMMAND: expected "
                    f"{mavlink.MAV_CMD_NAV_WAYPOINT} (NAV_WAYPOINT), got {command} "
                    f"({command_name(command)}); is the first row an item rather than home?",
                    path=name, line=line_no, field="COMMAND")
            try:
                home = GeoOrigin(values[4], values[5], values[6])
            except ValueError as exc:
                raise MissionFileError(f"{where}: home row: {exc}", path=name,
                                       line=line_no, field="home") from None
            continue
        if command == mavlink.MAV_CMD_DO_JUMP:
            values[0] -= 1.0  # file sequence (home = 0) -> index into Mission.items
        items.append(MissionItem(command, frame, *values, autocontinue=autocontinue))

    if home is None:
        raise MissionFileError(f"{name}: no home row (INDEX 0) after the header",
                               path=name, field="home")
    return Mission(items=items, home=home)


def _check_finite_coordinates(mission: Mission, name: str) -> None:
    """A positional item's coordinates must be finite to be written (a command without a
    position writes its unused NaN coordinates as 0, as QGC does: :func:`_file_params7`)."""
    for i, item in enumerate(mission.items):
        if not item.is_positional:
            continue
        for field_name in ("lat_deg", "lon_deg", "alt_m"):
            value = getattr(item, field_name)
            if not math.isfinite(value):
                raise MissionFileError(
                    f"{name}: item {i}: {field_name} is {value!r}; cannot write a "
                    f"non-finite coordinate", path=name, item_index=i, field=field_name)


def _file_params7(item: MissionItem) -> list[float]:
    params = list(item.params7)
    if not item.is_positional:  # unused coordinates (MAVSDK sends NaN): 0 in the file
        params[4:7] = [v if math.isfinite(v) else 0.0 for v in params[4:7]]
    if item.command == mavlink.MAV_CMD_DO_JUMP:
        params[0] += 1.0  # index into Mission.items -> file sequence (home = 0)
    return params


def format_waypoints(mission: Mission) -> str:
    """The QGC WPL 110 text of a mission (what :func:`write_waypoints` writes)."""
    home = mission.home
    rows = [WPL_HEADER]
    home_values = [0.0, 0.0, 0.0, 0.0, home.lat_deg, home.lon_deg, home.alt_m]
    rows.append("\t".join(
        ["0", "1", str(mavlink.MAV_FRAME_GLOBAL), str(mavlink.MAV_CMD_NAV_WAYPOINT)]
        + [_format_float(v) for v in home_values] + ["1"]))
    for i, item in enumerate(mission.items):
        rows.append("\t".join(
            [str(i + 1), "0", str(int(item.frame)), str(int(item.command))]
            + [_format_float(v) for v in _file_params7(item)]
            + ["1" if item.autocontinue else "0"]))
    return "\n".join(rows) + "\n"


def write_waypoints(mission: Mission, path: PathLike) -> None:
    """Write a QGC WPL 110 file: home as row 0 (frame 0, NAV_WAYPOINT, AMSL), then the items."""
    name = os.fspath(path)
    _check_finite_coordinates(mission, name)
    _write_text(path, format_waypoints(mission))


def _write_text(path: PathLike, text: str) -> None:
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(text)


# ---------------------------------------------------------------------------
# QGroundControl .plan (JSON)


def _plan_error(name: str, where: str, problem: str, *, item_index: int | None = None,
                field: str | None = None) -> MissionFileError:
    return MissionFileError(f"{name}: {where}: {problem}", path=name,
                            item_index=item_index, field=field or where)


def _require(obj: dict, key: str, kinds: tuple[type, ...], name: str, where: str,
             *, item_index: int | None = None) -> Any:
    field_where = f"{where}.{key}" if where else key
    if key not in obj:
        raise _plan_error(name, field_where, "missing key", item_index=item_index,
                          field=key)
    value = obj[key]
    ok = isinstance(value, kinds) and not (isinstance(value, bool) and bool not in kinds)
    if not ok:
        expected = " or ".join(k.__name__ for k in kinds)
        raise _plan_error(name, field_where, f"expected {expected}, got {value!r}"[:120],
                          item_index=item_index, field=key)
    return value


def _json_int(value: Any, name: str, where: str, item_index: int | None,
              field: str) -> int:
    if (isinstance(value, bool) or not isinstance(value, (int, float))
            or not math.isfinite(value) or value != int(value)):
        raise _plan_error(name, where, f"expected an integer, got {value!r}",
                          item_index=item_index, field=field)
    return int(value)


def read_plan(path: PathLike) -> Mission:
    """Read a QGroundControl .plan file (mission part; geofence and rally points are ignored)."""
    name = os.fspath(path)
    text = Path(path).read_text(encoding="utf-8-sig")
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MissionFileError(f"{name}:{exc.lineno}: not valid JSON: {exc.msg}",
                               path=name, line=exc.lineno, field="json") from None
    except RecursionError:
        raise MissionFileError(f"{name}: not valid JSON: nested too deeply", path=name,
                               field="json") from None
    if not isinstance(doc, dict):
        raise _plan_error(name, "top level", "expected a JSON object")
    file_type = _require(doc, "fileType", (str,), name, "")
    if file_type != "Plan":
        raise _plan_error(name, "fileType", f"expected 'Plan', got {file_type!r}")
    version = _require(doc, "version", (int,), name, "")
    if version != 1:
        raise _plan_error(name, "version", f"only version 1 is supported, got {version!r}")
    mission = _require(doc, "mission", (dict,), name, "")
    mission_version = _require(mission, "version", (int,), name, "mission")
    if mission_version != 2:
        raise _plan_error(name, "mission.version",
                          f"only version 2 is supported, got {mission_version!r}")
    home_json = _require(mission, "plannedHomePosition", (list,), name, "mission")
    if len(home_json) != 3 or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in home_json):
        raise _plan_error(name, "mission.plannedHomePosition",
                          f"expected [lat, lon, alt], got {home_json!r}"[:120])
    try:
        home = GeoOrigin(float(home_json[0]), float(home_json[1]), float(home_json[2]))
    except ValueError as exc:
        raise _plan_error(name, "mission.plannedHomePosition", str(exc)) from None
    items_json = _require(mission, "items", (list,), name, "mission")
    _warn_ignored_plan_parts(doc, name)

    items: list[MissionItem] = []
    jump_ids: list[int | None] = []
    for i, item_json in enumerate(items_json):
        where = f"mission.items[{i}]"
        if not isinstance(item_json, dict):
            raise _plan_error(name, where, "expected a JSON object", item_index=i)
        item_type = _require(item_json, "type", (str,), name, where, item_index=i)
        if item_type == "ComplexItem":
            complex_type = item_json.get("complexItemType", "?")
            raise _plan_error(
                name, f"{where}.type",
                f"ComplexItem {complex_type!r} is not supported; only SimpleItem "
                f"(replace the pattern by waypoints)", item_index=i, field="type")
        if item_type != "SimpleItem":
            raise _plan_error(name, f"{where}.type",
                              f"unknown item type {item_type!r}, expected 'SimpleItem'",
                              item_index=i, field="type")
        command = _json_int(_require(item_json, "command", (int, float), name, where,
                                     item_index=i), name, f"{where}.command", i, "command")
        frame = _json_int(_require(item_json, "frame", (int, float), name, where,
                                   item_index=i), name, f"{where}.frame", i, "frame")
        autocontinue = _require(item_json, "autoContinue", (bool,), name, where, item_index=i)
        params_json = _require(item_json, "params", (list,), name, where, item_index=i)
        if len(params_json) != 7:
            raise _plan_error(name, f"{where}.params",
                              f"expected 7 values, got {len(params_json)}",
                              item_index=i, field="params")
        values: list[float] = []
        for k, v in enumerate(params_json):
            if v is None:
                v = math.nan  # QGC writes NaN ("unset") as null
            elif isinstance(v, bool) or not isinstance(v, (int, float)):
                raise _plan_error(name, f"{where}.params[{k}]",
                                  f"{_PLAN_PARAM_NAMES[k]}: {v!r} is not a number",
                                  item_index=i, field=f"params[{k}]")
            if k >= 4 and not math.isfinite(v):
                shown = "null" if params_json[k] is None else repr(v)
                raise _plan_error(name, f"{where}.params[{k}]",
                                  f"{_PLAN_PARAM_NAMES[k]}: {shown} is not finite",
                                  item_index=i, field=f"params[{k}]")
            values.append(float(v))
        jump_id = item_json.get("doJumpId")
        jump_ids.append(None if jump_id is None else
                        _json_int(jump_id, name, f"{where}.doJumpId", i, "doJumpId"))
        items.append(MissionItem(command, frame, *values, autocontinue=autocontinue))

    # DO_JUMP param1 holds the target's doJumpId (QGC): map it to an index into items.
    index_of_jump_id = {jid: k for k, jid in enumerate(jump_ids) if jid is not None}
    for i, item in enumerate(items):
        if item.command != mavlink.MAV_CMD_DO_JUMP:
            continue
        target = item.param1
        if not (math.isfinite(target) and target == int(target)
                and int(target) in index_of_jump_id):
            raise _plan_error(name, f"mission.items[{i}].params[0]",
                              f"DO_JUMP target doJumpId {target!r} matches no item",
                              item_index=i, field="params[0]")
        items[i] = _replace(item, param1=float(index_of_jump_id[int(target)]))
    return Mission(items=items, home=home)


def _replace(item: MissionItem, **changes: Any) -> MissionItem:
    values = {f.name: getattr(item, f.name) for f in fields(item)}
    values.update(changes)
    return MissionItem(**values)


def _warn_ignored_plan_parts(doc: dict, name: str) -> None:
    fence = doc.get("geoFence")
    if isinstance(fence, dict) and (fence.get("polygons") or fence.get("circles")):
        logger.warning("%s: geoFence is not supported and was ignored", name)
    rally = doc.get("rallyPoints")
    if isinstance(rally, dict) and rally.get("points"):
        logger.warning("%s: rallyPoints are not supported and were ignored", name)


def _json_number(value: float, name: str, i: int, k: int) -> float | None:
    if math.isnan(value):
        return None
    if math.isinf(value):
        raise MissionFileError(
            f"{name}: mission.items[{i}].params[{k}]: {_PLAN_PARAM_NAMES[k]} is "
            f"{value!r}; JSON cannot store it", path=name, item_index=i,
            field=f"params[{k}]")
    return value


def format_plan(mission: Mission, *, name: str = "<plan>") -> str:
    """The .plan JSON text of a mission (what :func:`write_plan` writes)."""
    items_json = []
    # QGC's planned hover speed (used for its time estimates): the first speed change.
    hover_speed_m_s = next(
        (item.param2 for item in mission.items
         if item.command == mavlink.MAV_CMD_DO_CHANGE_SPEED
         and math.isfinite(item.param2) and item.param2 > 0),
        _QGC_DEFAULT_HOVER_SPEED_M_S)
    for i, item in enumerate(mission.items):
        params = [_json_number(v, name, i, k) for k, v in enumerate(_file_params7(item))]
        entry: dict[str, Any] = {
            "autoContinue": bool(item.autocontinue),
            "command": int(item.command),
            "doJumpId": i + 1,  # QGC: the item's sequence number with home = 0
            "frame": int(item.frame),
            "params": params,
            "type": "SimpleItem",
        }
        if item.is_positional and item.frame in SUPPORTED_FRAMES:
            # QGC derives its altitude mode from these (frame 6 alone would read as AMSL).
            entry["AltitudeMode"] = (_QGC_ALTITUDE_MODE_RELATIVE
                                     if item.frame in RELATIVE_ALT_FRAMES
                                     else _QGC_ALTITUDE_MODE_ABSOLUTE)
            entry["Altitude"] = item.alt_m
            entry["AMSLAltAboveTerrain"] = None
        items_json.append(entry)
    home = mission.home
    doc = {
        "fileType": "Plan",
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "groundStation": "QGroundControl",
        "mission": {
            "cruiseSpeed": _QGC_DEFAULT_CRUISE_SPEED_M_S,
            "firmwareType": mavlink.MAV_AUTOPILOT_GENERIC,
            "hoverSpeed": hover_speed_m_s,
            "items": items_json,
            "plannedHomePosition": [home.lat_deg, home.lon_deg, home.alt_m],
            "vehicleType": mavlink.MAV_TYPE_QUADROTOR,
            "version": 2,
        },
        "rallyPoints": {"points": [], "version": 2},
        "version": 1,
    }
    return json.dumps(doc, indent=4, sort_keys=True, allow_nan=False) + "\n"


def write_plan(mission: Mission, path: PathLike) -> None:
    """Write a QGroundControl .plan file (mission only; empty geofence and rally points)."""
    name = os.fspath(path)
    _check_finite_coordinates(mission, name)
    _write_text(path, format_plan(mission, name=name))


# ---------------------------------------------------------------------------
# Dispatch on extension

_READERS = {".waypoints": read_waypoints, ".txt": read_waypoints, ".plan": read_plan}
_WRITERS = {".waypoints": write_waypoints, ".txt": write_waypoints, ".plan": write_plan}


def mission_file_suffix(path: PathLike) -> str:
    """The mission-file extension of ``path`` (.waypoints, .txt, .plan), lower case;
    MissionFileError naming the file for any other (checked before anything is read or
    written)."""
    return _suffix(path)


def _suffix(path: PathLike) -> str:
    suffix = Path(path).suffix.lower()
    if suffix not in _READERS:
        raise MissionFileError(
            f"{os.fspath(path)}: unknown mission file extension {suffix or '(none)'!r}; "
            f"use .waypoints (or .txt) for QGC WPL 110 or .plan for QGroundControl",
            path=os.fspath(path), field="extension")
    return suffix


def load_mission(path: PathLike) -> Mission:
    """Read a .waypoints / .txt (QGC WPL 110) or .plan file, chosen by extension."""
    return _READERS[_suffix(path)](path)


def save_mission(mission: Mission, path: PathLike) -> None:
    """Write a .waypoints / .txt (QGC WPL 110) or .plan file, chosen by extension."""
    _WRITERS[_suffix(path)](mission, path)


# ---------------------------------------------------------------------------
# Validation


def validate_mission(
    mission: Mission,
    max_items: int = limits.MAX_ITEMS,
    alt_min_m: float = limits.ALT_MIN_M,
    alt_max_m: float = limits.ALT_MAX_M,
    max_distance_m: float = limits.MAX_DISTANCE_M,
) -> list[str]:
    """Problems that would make the autopilot reject or misfly the mission ([] if none).

    The default limits are the vehicle's own (:mod:`qball_common.mission_limits`, the table
    qball-autopilot's mission server checks uploads against), so a mission valid here is
    accepted there; tighter limits may be passed. Altitude limits are metres above home,
    whatever the item's frame; the distance limit is horizontal, from home.
    """
    problems: list[str] = []
    n = len(mission.items)
    if n > max_items:
        problems.append(f"mission has {n} items, more than max_items={max_items}")
    for i, item in enumerate(mission.items):
        label = f"item {i} ({command_name(item.command)})"
        if item.command not in SUPPORTED_COMMANDS:
            supported = ", ".join(command_name(c) for c in sorted(SUPPORTED_COMMANDS))
            problems.append(f"{label}: command {item.command} is not supported "
                            f"(supported: {supported})")
            continue
        allowed_frames = SUPPORTED_FRAMES if item.is_positional else NON_POSITIONAL_FRAMES
        if item.frame not in allowed_frames:
            problems.append(f"{label}: frame {item.frame} ({_frame_name(item.frame)}) is not "
                            f"supported (supported: {sorted(allowed_frames)})")
        for k, value in enumerate(item.params7[:4], start=1):
            if math.isinf(value):
                problems.append(f"{label}: param{k} is {value!r}")
        coords_finite = True
        for field_name in ("lat_deg", "lon_deg", "alt_m"):
            value = getattr(item, field_name)
            if not math.isfinite(value):
                problems.append(f"{label}: {field_name} is {value!r}")
                coords_finite = False
        if item.is_positional and coords_finite:
            if abs(item.lat_deg) > 90.0:
                problems.append(f"{label}: lat_deg {item.lat_deg!r} is outside [-90, 90]")
            if abs(item.lon_deg) > 180.0:
                problems.append(f"{label}: lon_deg {item.lon_deg!r} is outside [-180, 180]")
            elif abs(item.lat_deg) <= 90.0:
                dist_m = limits.horizontal_distance_m(mission.home.lat_deg,
                                                      mission.home.lon_deg,
                                                      item.lat_deg, item.lon_deg)
                if dist_m > max_distance_m:
                    problems.append(f"{label}: {dist_m:.0f} m from home, more than "
                                    f"{max_distance_m:g} m")
            if item.frame in SUPPORTED_FRAMES:
                above_home_m = (item.alt_m - mission.home.alt_m
                                if item.frame in AMSL_FRAMES else item.alt_m)
                if not alt_min_m <= above_home_m <= alt_max_m:
                    lo_m = 0.0 if -0.05 < alt_min_m < 0.0 else alt_min_m  # rounding slack
                    problems.append(f"{label}: altitude {above_home_m:g} m above home is "
                                    f"outside [{lo_m:g}, {alt_max_m:g}] m")
        if item.command == mavlink.MAV_CMD_DO_JUMP:
            target, repeat = item.param1, item.param2
            if not (math.isfinite(target) and target == int(target) and 0 <= target < n):
                problems.append(f"{label}: jump target {target!r} is not an item index "
                                f"in [0, {n - 1}]")
            elif int(target) == i:
                problems.append(f"{label}: jumps to itself")
            if not (math.isfinite(repeat) and repeat == int(repeat) and repeat >= -1):
                problems.append(f"{label}: repeat count {repeat!r} must be an integer >= -1")
        elif item.command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            speed = item.param2
            vmax = (limits.SPEED_MAX_M_S if item.param1 in (0.0, 1.0)
                    else limits.CLIMB_SPEED_MAX_M_S)
            if item.param1 not in (0.0, 1.0, 2.0, 3.0):
                problems.append(f"{label}: speed type {item.param1!r} must be 0 (air), 1 "
                                f"(ground), 2 (climb) or 3 (descent)")
            elif not (0 < speed <= vmax or speed in (-1.0, -2.0)):
                problems.append(f"{label}: speed {speed!r} m/s must be in (0, {vmax:g}] "
                                f"(or -1 no change, -2 default)")
        elif item.command in _TIMED_COMMANDS:
            what, nan_ok = _TIMED_COMMANDS[item.command]
            t_s = item.param1
            ok = 0.0 <= t_s <= limits.HOLD_MAX_S or (nan_ok and math.isnan(t_s))
            if not ok and not math.isinf(t_s):  # an infinite param is reported above
                problems.append(f"{label}: {what} {t_s!r} s must be in "
                                f"[0, {limits.HOLD_MAX_S:g}] s")
        if item.command == mavlink.MAV_CMD_NAV_WAYPOINT and item.param2 < 0.0:
            problems.append(f"{label}: acceptance radius {item.param2!r} m must be >= 0")
    return problems


#: commands whose param1 is a time, s: (what it is, whether NaN (unset: none) is allowed)
_TIMED_COMMANDS = {
    mavlink.MAV_CMD_NAV_WAYPOINT: ("hold time", True),
    mavlink.MAV_CMD_NAV_SPLINE_WAYPOINT: ("hold time", True),
    mavlink.MAV_CMD_NAV_LOITER_TIME: ("loiter time", False),
    mavlink.MAV_CMD_NAV_DELAY: ("delay", False),
}
