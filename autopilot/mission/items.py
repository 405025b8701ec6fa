"""The mission item model: stored items, their conversion to the world frame, validation and
the store the executor flies (:mod:`autopilot.mission.executor`). No protocol here: the MAVLink
mission protocol is :mod:`autopilot.gcs.missions`.

Frames and units: README "Conventions"; items are global (lat/lon about the configured origin,
altitude above home or AMSL, home altitude = origin altitude) and are converted to the world
ENU frame with pymap3d (:func:`positions_enu_m`). The limits (items, altitude, horizontal
distance from home, speeds) are the table :mod:`qball_common.mission_limits`, which the ground
station's ``mission validate`` checks too. Items are stored as received (:class:`StoredItem`,
``encoding`` "int" or "float32"), so a download with the message kind of the upload returns
the same bytes. ArduPilot's home row is stored but not flown (:func:`is_home_item`).
Sequence numbers: item ``k`` is ``seq`` k (no home item, the PX4 / MAVSDK convention); a
DO_JUMP's ``param1`` is a ``seq``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
import pymap3d
from qball_common import mission_limits as limits
from qball_common.geodesy import WGS84_A_M as _WGS84_A_M, WGS84_E2 as _WGS84_E2
from qball_common.mavwire import f32 as _f32, mavlink

__all__ = [
    "MAX_ITEMS", "ALT_MIN_M", "ALT_MAX_M", "MAX_DISTANCE_M",
    "NAV_COMMANDS", "POSITIONAL_COMMANDS", "NON_POSITIONAL_COMMANDS", "SUPPORTED_COMMANDS",
    "GLOBAL_FRAMES", "RELATIVE_ALT_FRAMES", "AMSL_FRAMES",
    "StoredItem", "MissionStore",
    "validate_item", "validate_mission", "positions_enu_m", "position_sigmas_m",
    "result_name", "is_home_item",
]

# the mission limits (items, altitude, distance from home, speeds) are the table shared with
# the ground station's validation: qball_common.mission_limits
MAX_ITEMS = limits.MAX_ITEMS  # NO_SPACE above this
ALT_MIN_M = limits.ALT_MIN_M  # altitude limits of positional items, m above home
ALT_MAX_M = limits.ALT_MAX_M
MAX_DISTANCE_M = limits.MAX_DISTANCE_M  # horizontal distance from home (the origin)
SPEED_MAX_M_S = limits.SPEED_MAX_M_S  # DO_CHANGE_SPEED limit (the range of MPC_XY_VEL_MAX)
CLIMB_SPEED_MAX_M_S = limits.CLIMB_SPEED_MAX_M_S  # DO_CHANGE_SPEED climb / descent limit
HOLD_MAX_S = limits.HOLD_MAX_S  # longest hold, loiter time or delay

C = mavlink  # short alias for the enum constants below

# the commands and frames: one table for the vehicle and the ground station
POSITIONAL_COMMANDS = limits.POSITIONAL_COMMANDS
NON_POSITIONAL_COMMANDS = limits.NON_POSITIONAL_COMMANDS
IGNORED_COMMANDS = limits.IGNORED_COMMANDS
SUPPORTED_COMMANDS = limits.SUPPORTED_COMMANDS
#: Navigation items: MISSION_ITEM_REACHED is sent for these.
NAV_COMMANDS = POSITIONAL_COMMANDS | {C.MAV_CMD_NAV_RETURN_TO_LAUNCH, C.MAV_CMD_NAV_DELAY}
RELATIVE_ALT_FRAMES = limits.RELATIVE_ALT_FRAMES
AMSL_FRAMES = limits.AMSL_FRAMES
GLOBAL_FRAMES = limits.GLOBAL_FRAMES
_NON_POSITIONAL_FRAMES = limits.NON_POSITIONAL_FRAMES

_INVALID_PARAM = (C.MAV_MISSION_INVALID_PARAM1, C.MAV_MISSION_INVALID_PARAM2,
                  C.MAV_MISSION_INVALID_PARAM3, C.MAV_MISSION_INVALID_PARAM4,
                  C.MAV_MISSION_INVALID_PARAM5_X, C.MAV_MISSION_INVALID_PARAM6_Y,
                  C.MAV_MISSION_INVALID_PARAM7)

def result_name(result: int) -> str:
    """'MAV_MISSION_INVALID_PARAM7' for 12."""
    entry = mavlink.enums["MAV_MISSION_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_MISSION_RESULT {result}"


def _command_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name[len("MAV_CMD_"):] if entry is not None else f"command {command}"


# ---------------------------------------------------------------------------------- items
@dataclass(frozen=True)
class StoredItem:
    """One mission item exactly as received.

    ``encoding`` says how x and y were carried: "int" (MISSION_ITEM_INT: int32 degE7 for the
    global frames, the raw int32 otherwise), "float32" (legacy MISSION_ITEM: float32 degrees) or
    "float64" (given in-process, e.g. by a test or an experiment, full precision). ``param1..4``
    and ``z`` are the float32 values of the message (NaN = unset). ``current`` and
    ``autocontinue`` are the message's flags.
    """

    frame: int
    command: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: float | int
    y: float | int
    z: float
    autocontinue: int = 1
    current: int = 0
    encoding: str = "int"

    def __post_init__(self):
        if self.encoding not in ("int", "float32", "float64"):
            raise ValueError(f"StoredItem.encoding must be 'int', 'float32' or 'float64', "
                             f"got {self.encoding!r}")

    @classmethod
    def from_msg(cls, m) -> "StoredItem":
        """From a decoded MISSION_ITEM_INT or MISSION_ITEM."""
        is_int = m.get_type() == "MISSION_ITEM_INT"
        return cls(int(m.frame), int(m.command), float(m.param1), float(m.param2),
                   float(m.param3), float(m.param4), int(m.x) if is_int else float(m.x),
                   int(m.y) if is_int else float(m.y), float(m.z), int(m.autocontinue),
                   int(m.current), "int" if is_int else "float32")

    @classmethod
    def from_global(cls, command: int, frame: int, lat_deg: float, lon_deg: float, alt_m: float,
                    params: Sequence[float] = (0.0, 0.0, 0.0, 0.0), *, autocontinue: int = 1,
                    encoding: str = "int") -> "StoredItem":
        """An item from degrees, as a client would send it with ``encoding`` ("int": degE7
        rounded as MISSION_ITEM_INT carries them, float32 params and z; "float32": legacy
        MISSION_ITEM; "float64": no rounding at all)."""
        p = [float(v) for v in params]
        if encoding == "int":
            x = int(round(lat_deg * 1e7)) if math.isfinite(lat_deg) else 0
            y = int(round(lon_deg * 1e7)) if math.isfinite(lon_deg) else 0
            return cls(frame, command, *[_f32(v) for v in p], x, y, _f32(alt_m),
                       autocontinue, 0, "int")
        if encoding == "float32":
            return cls(frame, command, *[_f32(v) for v in p], _f32(lat_deg), _f32(lon_deg),
                       _f32(alt_m), autocontinue, 0, "float32")
        return cls(frame, command, *p, float(lat_deg), float(lon_deg), float(alt_m),
                   autocontinue, 0, "float64")

    # --------------------------------------------------------------------------- views
    @property
    def params4(self) -> tuple[float, float, float, float]:
        return (self.param1, self.param2, self.param3, self.param4)

    @property
    def lat_deg(self) -> float:
        """x as degrees (degE7 / 1e7 for "int")."""
        return self.x * 1e-7 if self.encoding == "int" else float(self.x)

    @property
    def lon_deg(self) -> float:
        return self.y * 1e-7 if self.encoding == "int" else float(self.y)

    @property
    def is_positional(self) -> bool:
        return self.command in POSITIONAL_COMMANDS

    def alt_above_home_m(self, origin_alt_m: float) -> float:
        """z as metres above home (home altitude = origin altitude)."""
        return self.z - origin_alt_m if self.frame in AMSL_FRAMES else self.z

    # ------------------------------------------------------------------------ encoding
    def _wire_xy(self, as_int: bool) -> tuple:
        if as_int:
            if self.encoding == "int":
                return self.x, self.y
            if self.frame in GLOBAL_FRAMES:
                return tuple(int(round(v * 1e7)) if math.isfinite(v) else 0
                             for v in (float(self.x), float(self.y)))
            return tuple(int(v) if math.isfinite(v) else 0 for v in (self.x, self.y))
        if self.encoding == "int" and self.frame in GLOBAL_FRAMES:
            return self.x * 1e-7, self.y * 1e-7
        return float(self.x), float(self.y)

    def encode(self, mav: mavlink.MAVLink, seq: int, target_system: int,
               target_component: int, as_int: bool = True, current: int | None = None):
        """MISSION_ITEM_INT (``as_int``) or legacy MISSION_ITEM for download; ``current``: the
        field's value (default: as uploaded)."""
        x, y = self._wire_xy(as_int)
        fn = mav.mission_item_int_encode if as_int else mav.mission_item_encode
        cur = self.current if current is None else current
        return fn(target_system, target_component, seq, self.frame, self.command, cur,
                  self.autocontinue, self.param1, self.param2, self.param3, self.param4, x, y,
                  self.z, mavlink.MAV_MISSION_TYPE_MISSION)


# ------------------------------------------------------------------------------ geodesy
def positions_enu_m(items: Sequence[StoredItem], origin: tuple[float, float, float]) -> np.ndarray:
    """World ENU positions (n, 3) of the items about ``origin`` (lat_deg, lon_deg, alt_m AMSL;
    home altitude = origin altitude); rows of non-positional items are NaN. WGS-84 via
    pymap3d, the convention of :mod:`qball_common.geodesy` (altitudes used as ellipsoidal heights)."""
    out = np.full((len(items), 3), np.nan)
    idx = [i for i, it in enumerate(items) if it.is_positional and it.frame in GLOBAL_FRAMES]
    if not idx:
        return out
    lat0, lon0, alt0 = (float(v) for v in origin)
    lat = np.array([items[i].lat_deg for i in idx])
    lon = np.array([items[i].lon_deg for i in idx])
    h = np.array([items[i].z if items[i].frame in AMSL_FRAMES else items[i].z + alt0
                  for i in idx])
    e, n, u = pymap3d.geodetic2enu(lat, lon, h, lat0, lon0, alt0, deg=True)
    out[idx, 0], out[idx, 1], out[idx, 2] = e, n, u
    return out


def _metres_per_degree(lat_deg: float) -> tuple[float, float]:
    """(north m per degree of latitude, east m per degree of longitude) on WGS-84."""
    phi = math.radians(lat_deg)
    w = 1.0 - _WGS84_E2 * math.sin(phi) ** 2
    m_lat = _WGS84_A_M * (1.0 - _WGS84_E2) / w ** 1.5 * math.pi / 180.0
    m_lon = _WGS84_A_M / math.sqrt(w) * math.cos(phi) * math.pi / 180.0
    return m_lat, m_lon


def position_sigmas_m(items: Sequence[StoredItem], floor_m: float = 1e-6) -> np.ndarray:
    """Standard deviation (n, 3) of the rounding error of each item's ENU position (east,
    north, up), m: a uniform error over one resolution step q has sigma q / sqrt(12). The step
    is 1e-7 degree for "int" items, the float32 spacing of the value for "float32" ones, and
    the float32 spacing of z in altitude (MISSION_ITEM[_INT].z is float32). Never below
    ``floor_m``."""
    out = np.full((len(items), 3), floor_m)
    r12 = math.sqrt(12.0)
    for i, it in enumerate(items):
        if not it.is_positional:
            continue
        lat = it.lat_deg
        m_lat, m_lon = _metres_per_degree(lat if math.isfinite(lat) else 0.0)
        if it.encoding == "int":
            step_lat = step_lon = 1e-7
        elif it.encoding == "float32":
            step_lat = float(np.spacing(np.float32(abs(it.x))))
            step_lon = float(np.spacing(np.float32(abs(it.y))))
        else:
            step_lat = float(np.spacing(abs(float(it.x))))
            step_lon = float(np.spacing(abs(float(it.y))))
        step_z = float(np.spacing(np.float32(abs(it.z)))) if it.encoding != "float64" else \
            float(np.spacing(abs(float(it.z))))
        out[i] = (max(floor_m, step_lon * m_lon / r12), max(floor_m, step_lat * m_lat / r12),
                  max(floor_m, step_z / r12))
    return out


# --------------------------------------------------------------------------- validation
HOME_ROW_TOL_M = 0.1


def is_home_item(item: StoredItem, seq: int, origin_alt_m: float) -> bool:
    """True for the home row of ArduPilot-convention clients: item 0 a NAV_WAYPOINT in
    MAV_FRAME_GLOBAL (AMSL) with ``current`` = 1 at ground level at home (within
    HOME_ROW_TOL_M of the origin altitude). MAVProxy's ``wp load`` sends a QGC WPL file's home
    row so. It is stored and downloaded like any item (MAVProxy reads item 0 back as home) but
    not flown: flying to it would take the vehicle down to the ground at home."""
    return (seq == 0 and item.command == C.MAV_CMD_NAV_WAYPOINT
            and item.frame == C.MAV_FRAME_GLOBAL and item.current == 1
            and math.isfinite(item.z) and abs(item.z - origin_alt_m) <= HOME_ROW_TOL_M)


def validate_item(item: StoredItem, seq: int, count: int,
                  origin_alt_m: float = 0.0,
                  origin_latlon_deg: tuple[float, float] | None = None) -> tuple[int, str]:
    """(MAV_MISSION_RESULT, reason) for one item of a mission of ``count`` items;
    ``MAV_MISSION_ACCEPTED`` and "" when the item can be flown.

    Checks, in this order: command supported (UNSUPPORTED), frame (UNSUPPORTED_FRAME),
    param1..4 not infinite and meaningful for the command (INVALID_PARAMn: hold, loiter time
    or delay outside [0, HOLD_MAX_S], negative acceptance radius, speed type / speed out of
    range, relative speed,
    DO_JUMP target not an item of this mission or the jump itself (param1), repeat count not an
    integer >= -1 (param2)), then for positional items latitude finite and in [-90, 90]
    (INVALID_PARAM5_X), longitude finite and in [-180, 180] (INVALID_PARAM6_Y), with
    ``origin_latlon_deg`` within MAX_DISTANCE_M of home horizontally (INVALID_PARAM5_X),
    altitude finite and within [ALT_MIN_M, ALT_MAX_M] above home (INVALID_PARAM7). The limits
    are :mod:`qball_common.mission_limits`, the ground station's too.
    """
    name = _command_name(item.command)
    where = f"item {seq} ({name})"
    if item.command not in SUPPORTED_COMMANDS:
        return C.MAV_MISSION_UNSUPPORTED, f"{where}: command {item.command} not supported"
    frames = GLOBAL_FRAMES if item.is_positional else _NON_POSITIONAL_FRAMES
    if item.frame not in frames:
        return C.MAV_MISSION_UNSUPPORTED_FRAME, f"{where}: frame {item.frame} not supported " \
                                                f"(use a global frame: 0, 3, 5, 6)"
    p = item.params4
    for k, v in enumerate(p):
        if math.isinf(v):
            return _INVALID_PARAM[k], f"{where}: param{k + 1} is {v}"
    cmd = item.command

    def bad(k: int, why: str) -> tuple[int, str]:
        return _INVALID_PARAM[k - 1], f"{where}: param{k} {why}"

    if cmd in (C.MAV_CMD_NAV_WAYPOINT, C.MAV_CMD_NAV_SPLINE_WAYPOINT):
        if p[0] < 0.0 or p[0] > HOLD_MAX_S:  # NaN: no hold
            return bad(1, f"hold time {p[0]:g} s must be in [0, {HOLD_MAX_S:g}] s")
        if cmd == C.MAV_CMD_NAV_WAYPOINT and p[1] < 0.0:
            return bad(2, f"acceptance radius {p[1]:g} m must be >= 0")
    elif cmd == C.MAV_CMD_NAV_LOITER_TIME:
        if not 0.0 <= p[0] <= HOLD_MAX_S:  # NaN too: the loiter time is required
            return bad(1, f"loiter time {p[0]:g} s must be in [0, {HOLD_MAX_S:g}] s")
    elif cmd == C.MAV_CMD_NAV_DELAY:
        if not 0.0 <= p[0] <= HOLD_MAX_S:  # -1 (a time of day in param2-4) and NaN
            return bad(1, f"delay {p[0]:g} s must be in [0, {HOLD_MAX_S:g}] s (a time of "
                          f"day, -1, is not supported)")
    elif cmd == C.MAV_CMD_DO_CHANGE_SPEED:
        if p[0] not in (0.0, 1.0, 2.0, 3.0):
            return bad(1, f"speed type {p[0]:g} must be 0 (air), 1 (ground), 2 (climb) or "
                          f"3 (descent)")
        vmax = SPEED_MAX_M_S if p[0] in (0.0, 1.0) else CLIMB_SPEED_MAX_M_S
        if not (p[1] in (-1.0, -2.0) or 0.0 < p[1] <= vmax):
            return bad(2, f"speed {p[1]:g} m/s must be in (0, {vmax:g}] or -1 (no change) or "
                          f"-2 (default)")
        if p[3] == 1.0:
            return bad(4, "relative speed (1) not supported, use absolute (0)")
    elif cmd == C.MAV_CMD_DO_JUMP:
        target_ok = math.isfinite(p[0]) and p[0] == int(p[0]) and 0 <= p[0] < count \
            and int(p[0]) != seq
        if not target_ok:
            return bad(1, f"jump target {p[0]:g} is not another item of this mission "
                          f"(0..{count - 1})")
        if not (math.isfinite(p[1]) and p[1] == int(p[1]) and p[1] >= -1):
            return bad(2, f"repeat count {p[1]:g} must be an integer >= -1 (-1: forever)")
    if not item.is_positional:
        return C.MAV_MISSION_ACCEPTED, ""
    lat, lon, z = item.lat_deg, item.lon_deg, item.z
    if not (math.isfinite(lat) and abs(lat) <= 90.0):
        return C.MAV_MISSION_INVALID_PARAM5_X, f"{where}: latitude {lat!r} must be finite, " \
                                                f"in [-90, 90]"
    if not (math.isfinite(lon) and abs(lon) <= 180.0):
        return C.MAV_MISSION_INVALID_PARAM6_Y, f"{where}: longitude {lon!r} must be finite, " \
                                                f"in [-180, 180]"
    if origin_latlon_deg is not None and not is_home_item(item, seq, origin_alt_m):
        dist = limits.horizontal_distance_m(origin_latlon_deg[0], origin_latlon_deg[1], lat, lon)
        if dist > MAX_DISTANCE_M:
            return C.MAV_MISSION_INVALID_PARAM5_X, f"{where}: {dist:.0f} m from home, more " \
                                                    f"than {MAX_DISTANCE_M:g} m"
    if not math.isfinite(z):
        return C.MAV_MISSION_INVALID_PARAM7, f"{where}: altitude {z!r} must be finite"
    above = item.alt_above_home_m(origin_alt_m)
    if not ALT_MIN_M <= above <= ALT_MAX_M and not is_home_item(item, seq, origin_alt_m):
        return C.MAV_MISSION_INVALID_PARAM7, f"{where}: altitude {above:g} m above home " \
                                              f"outside [{max(ALT_MIN_M, 0.0):g}, {ALT_MAX_M:g}] m"
    return C.MAV_MISSION_ACCEPTED, ""


def validate_mission(items: Sequence[StoredItem]) -> tuple[int, str]:
    """Checks that need the whole mission (each item already passed :func:`validate_item`):
    a backward DO_JUMP must enclose a navigation item, otherwise the mission would spin
    without flying (INVALID_PARAM1 of the jump)."""
    for seq, it in enumerate(items):
        if it.command != C.MAV_CMD_DO_JUMP:
            continue
        target = int(it.param1)
        if target < seq and not any(items[k].command in NAV_COMMANDS
                                    for k in range(target, seq)):
            return C.MAV_MISSION_INVALID_PARAM1, \
                f"item {seq} (DO_JUMP): items {target}..{seq - 1} contain no navigation item"
    return C.MAV_MISSION_ACCEPTED, ""


# ---------------------------------------------------------------------------------- store
class MissionStore:
    """The accepted mission: a tuple of :class:`StoredItem` and a version number that changes
    with every replacement (upload accepted, clear), which the executor watches."""

    def __init__(self, items: Iterable[StoredItem] = ()):
        self._items: tuple[StoredItem, ...] = tuple(items)
        self.version = 0

    @property
    def items(self) -> tuple[StoredItem, ...]:
        return self._items

    def __len__(self) -> int:
        return len(self._items)

    def replace(self, items: Iterable[StoredItem]) -> None:
        self._items = tuple(items)
        self.version += 1

    def clear(self) -> None:
        self.replace(())
