"""Mission storage and the MAVLink mission protocol server (the vehicle side).

The GCS link (:mod:`autopilot.gcs_link`) hands every mission message to a
:class:`MissionServer`; the server keeps the accepted mission in a :class:`MissionStore`, which
the mission executor (:mod:`autopilot.mission_executor`) flies. Frames and units: README
"Conventions"; items are global (lat/lon about the configured origin, altitude above home or
AMSL, home altitude = origin altitude) and are converted to the world ENU frame with pymap3d
(:func:`positions_enu_m`).

Protocol (MAVLink mission protocol, ``mission_type`` MISSION only; FENCE, RALLY and ALL
uploads/downloads are answered with MISSION_ACK ``MAV_MISSION_UNSUPPORTED``):

* Upload: MISSION_COUNT -> MISSION_REQUEST_INT for every item in order (also when the client
  sends legacy MISSION_ITEM: MAVSDK times out on legacy MISSION_REQUEST) -> MISSION_ACK
  ACCEPTED after the last one. Both MISSION_ITEM_INT and MISSION_ITEM are accepted. The vehicle
  re-requests an item when it has not arrived ``item_timeout_s`` (0.25 s wall) after the
  request, and cancels the transfer with MISSION_ACK ``MAV_MISSION_OPERATION_CANCELLED`` when
  the upload has made no progress (no new item) through ``retries`` (20) re-requests, i.e. for
  (``retries`` + 1) x ``item_timeout_s`` (5.25 s: PX4's 5 s mission protocol timeout at its
  250 ms retry) -- also when the client keeps repeating an old item meanwhile. Robust on lossy
  links: at 30 % loss each way one exchange fails with probability 0.51, 21 failures in a row
  with 7e-7. A repeated item (the client re-sent it because our request got
  lost) is answered with the current request again, a repeat of the last item after the end
  with the final MISSION_ACK again (ours was lost). A MISSION_COUNT from the same client
  restarts the transfer; one from another client while a transfer runs gets
  ``MAV_MISSION_DENIED``. ``count`` 0 clears the mission (ACCEPTED), ``count`` above
  ``max_items`` (1000) gets ``MAV_MISSION_NO_SPACE``. The limits (items, altitude, horizontal
  distance from home, speeds) are the table :mod:`qball_common.mission_limits`, which the
  ground station's ``mission validate`` checks too.
* Every item is validated when it arrives (:func:`validate_item`); the first invalid one ends
  the transfer with the exact MAV_MISSION_RESULT (and a STATUSTEXT saying why); a few checks
  that need the whole mission (a DO_JUMP loop without any navigation item) run after the last
  item (:func:`validate_mission`). An item whose ``seq`` is ahead of the one requested ends the
  transfer with ``MAV_MISSION_INVALID_SEQUENCE``.
* Atomic replacement: the items of a transfer are kept aside; the stored mission (and so a
  mission being flown) changes only when the whole upload is accepted. Then the executor
  brakes smoothly and flies the new mission from item 0.
* Download: MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT -> MISSION_ITEM_INT,
  legacy MISSION_REQUEST -> MISSION_ITEM, for any ``seq`` < count in any order (the client
  drives; its final MISSION_ACK needs no answer, and an ACCEPTED one never cancels an upload
  -- only a MISSION_ACK with an error result from the uploading client does); ``seq`` >=
  count -> MISSION_ACK ``MAV_MISSION_INVALID_SEQUENCE``.
* ArduPilot's home row (item 0 a NAV_WAYPOINT in MAV_FRAME_GLOBAL, ``current`` 1, at ground
  level at home: what MAVProxy's ``wp load`` sends first) is stored but not flown
  (:func:`is_home_item`).
* Items are stored as received (:class:`StoredItem`, ``encoding`` "int" or "float32"), so a
  download with the message kind of the upload returns the same bytes (int32 degE7 stay int32,
  float32 params stay float32, NaN stays NaN). Across kinds the values are converted
  (degE7 <-> float32 degrees).
* MISSION_CLEAR_ALL (MISSION or ALL) -> MISSION_ACK ACCEPTED. MISSION_SET_CURRENT -> the
  executor continues at that item (braking first when flying) and MISSION_CURRENT is sent at
  once; an out-of-range ``seq`` changes nothing and is reported by STATUSTEXT (and the unchanged
  MISSION_CURRENT).
* MISSION_CURRENT (streamed by the link, 1 Hz, and at once whenever the current item changes):
  ``seq``, ``total`` (UINT16_MAX without a mission), ``mission_state`` and ``mission_mode``
  (1 while the commander is in MISSION mode, 2 otherwise). MISSION_ITEM_REACHED for every
  navigation item the executor reports reached.

Sequence numbers: item ``k`` is ``seq`` k (no home item, the PX4 / MAVSDK convention); a
DO_JUMP's ``param1`` is a ``seq``.

Clocks: protocol timeouts use the wall clock handed to :meth:`MissionServer.update` (the
client is a program on the wall clock, as for the GCS link).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

import numpy as np
import pymap3d
from qball_common import mission_limits as limits
from qball_common.geodesy import WGS84_A_M as _WGS84_A_M, WGS84_E2 as _WGS84_E2
from qball_common.mavwire import f32 as _f32, mavlink

__all__ = [
    "MAX_ITEMS", "ITEM_TIMEOUT_S", "MAX_RETRIES", "ALT_MIN_M", "ALT_MAX_M", "MAX_DISTANCE_M",
    "NAV_COMMANDS", "POSITIONAL_COMMANDS", "NON_POSITIONAL_COMMANDS", "SUPPORTED_COMMANDS",
    "GLOBAL_FRAMES", "RELATIVE_ALT_FRAMES", "AMSL_FRAMES",
    "StoredItem", "MissionStore", "MissionServer",
    "validate_item", "validate_mission", "positions_enu_m", "position_sigmas_m",
    "result_name", "is_home_item",
]

log = logging.getLogger(__name__)

# the mission limits (items, altitude, distance from home, speeds) are the table shared with
# the ground station's validation: qball_common.mission_limits
MAX_ITEMS = limits.MAX_ITEMS  # NO_SPACE above this
ITEM_TIMEOUT_S = 0.25  # wall s: re-request an item that has not arrived
MAX_RETRIES = 20  # re-requests without progress before the upload is cancelled (PX4: 5 s)
ALT_MIN_M = limits.ALT_MIN_M  # altitude limits of positional items, m above home
ALT_MAX_M = limits.ALT_MAX_M
MAX_DISTANCE_M = limits.MAX_DISTANCE_M  # horizontal distance from home (the origin)
SPEED_MAX_M_S = limits.SPEED_MAX_M_S  # DO_CHANGE_SPEED limit (the range of MPC_XY_VEL_MAX)
CLIMB_SPEED_MAX_M_S = limits.CLIMB_SPEED_MAX_M_S  # DO_CHANGE_SPEED climb / descent limit
_UINT16_MAX = 0xFFFF
_INT32_MAX = 0x7FFFFFFF

C = mavlink  # short alias for the enum constants below

#: Commands that carry a position in x, y, z (lat, lon, alt).
POSITIONAL_COMMANDS = frozenset({
    C.MAV_CMD_NAV_WAYPOINT, C.MAV_CMD_NAV_SPLINE_WAYPOINT, C.MAV_CMD_NAV_LOITER_TIME,
    C.MAV_CMD_NAV_LAND, C.MAV_CMD_NAV_TAKEOFF,
})
#: Commands without a position (x, y, z unused).
NON_POSITIONAL_COMMANDS = frozenset({
    C.MAV_CMD_NAV_RETURN_TO_LAUNCH, C.MAV_CMD_DO_CHANGE_SPEED, C.MAV_CMD_DO_JUMP,
})
SUPPORTED_COMMANDS = POSITIONAL_COMMANDS | NON_POSITIONAL_COMMANDS
#: Navigation items: MISSION_ITEM_REACHED is sent for these.
NAV_COMMANDS = POSITIONAL_COMMANDS | {C.MAV_CMD_NAV_RETURN_TO_LAUNCH}

RELATIVE_ALT_FRAMES = frozenset({C.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                 C.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
AMSL_FRAMES = frozenset({C.MAV_FRAME_GLOBAL, C.MAV_FRAME_GLOBAL_INT})
GLOBAL_FRAMES = RELATIVE_ALT_FRAMES | AMSL_FRAMES
#: Non-positional commands may also use MAV_FRAME_MISSION (QGC writes it for them).
_NON_POSITIONAL_FRAMES = GLOBAL_FRAMES | {C.MAV_FRAME_MISSION}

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
               target_component: int, as_int: bool = True):
        """MISSION_ITEM_INT (``as_int``) or legacy MISSION_ITEM for download."""
        x, y = self._wire_xy(as_int)
        fn = mav.mission_item_int_encode if as_int else mav.mission_item_encode
        return fn(target_system, target_component, seq, self.frame, self.command, self.current,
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
    param1..4 not infinite and meaningful for the command (INVALID_PARAMn: negative hold or
    acceptance radius, negative loiter time, speed type / speed out of range, relative speed,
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
        if p[0] < 0.0:
            return bad(1, f"hold time {p[0]:g} s must be >= 0")
        if cmd == C.MAV_CMD_NAV_WAYPOINT and p[1] < 0.0:
            return bad(2, f"acceptance radius {p[1]:g} m must be >= 0")
    elif cmd == C.MAV_CMD_NAV_LOITER_TIME:
        if not p[0] >= 0.0:  # NaN too: the loiter time is required
            return bad(1, f"loiter time {p[0]:g} s must be >= 0")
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


# ------------------------------------------------------------------------------- server
class _Upload:
    __slots__ = ("partner", "count", "items", "next_seq", "sent_wall", "retries",
                 "progress_wall")

    def __init__(self, partner: tuple[int, int], count: int, wall_s: float):
        self.partner = partner
        self.count = count
        self.items: list[StoredItem] = []
        self.next_seq = 0
        self.sent_wall = wall_s
        self.retries = 0  # re-requests since the last progress
        self.progress_wall = wall_s  # wall time of the count or of the newest item


class MissionServer:
    """The vehicle side of the mission protocol (see the module doc).

    ``mav``: the link's ``MAVLink`` encoder; ``send``: sends one message to the link's
    destinations; ``commander``: its ``mission_executor`` flies the store (one is created and
    attached when it has none); ``origin``: (lat_deg, lon_deg, alt_m AMSL) of the world frame;
    ``wall_clock``: the link's current wall time in s (read when a message is handled);
    ``statustext(severity, text)``: tells the operator why something was refused.
    """

    def __init__(self, mav: mavlink.MAVLink, send: Callable, commander,
                 origin: tuple[float, float, float], *, wall_clock: Callable[[], float],
                 statustext: Callable[[int, str], None] | None = None,
                 max_items: int = MAX_ITEMS, item_timeout_s: float = ITEM_TIMEOUT_S,
                 retries: int = MAX_RETRIES):
        self._mav = mav
        self._send = send
        self.commander = commander
        self.origin = tuple(float(v) for v in origin)
        self._wall = wall_clock
        self._say = statustext or (lambda severity, text: None)
        self.max_items = max_items
        self.item_timeout_s = item_timeout_s
        self.retries = retries
        if commander.mission_executor is None:
            from .mission_executor import MissionExecutor
            commander.mission_executor = MissionExecutor(self.origin, commander)
        self.executor = commander.mission_executor
        self._upload: _Upload | None = None
        self._done: tuple[tuple[int, int], int, int] | None = None  # last upload: (client,
        # count, result), to answer a repeat of its last item with the same MISSION_ACK
        self._last_current: tuple[int, int] | None = None
        self.stats = dict.fromkeys(("uploads_accepted", "uploads_rejected", "uploads_cancelled",
                                    "rerequests", "items_sent", "duplicates"), 0)
        self.handlers: dict[str, Callable] = {
            "MISSION_COUNT": self._on_count,
            "MISSION_ITEM_INT": self._on_item,
            "MISSION_ITEM": self._on_item,
            "MISSION_REQUEST_LIST": self._on_request_list,
            "MISSION_REQUEST_INT": self._on_request,
            "MISSION_REQUEST": self._on_request,
            "MISSION_ACK": self._on_ack,
            "MISSION_CLEAR_ALL": self._on_clear_all,
            "MISSION_SET_CURRENT": self._on_set_current,
        }

    @property
    def store(self) -> MissionStore:
        return self.executor.store

    @property
    def uploading(self) -> bool:
        return self._upload is not None

    # ------------------------------------------------------------------------ helpers
    def _ack(self, partner: tuple[int, int], result: int,
             mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION) -> None:
        self._send(self._mav.mission_ack_encode(partner[0], partner[1], result, mission_type))

    def _refuse(self, partner, result: int, reason: str, mission_type: int) -> None:
        log.warning("mission: %s (%s)", reason, result_name(result))
        self._ack(partner, result, mission_type)
        self._say(mavlink.MAV_SEVERITY_WARNING, reason)

    @staticmethod
    def _partner(m) -> tuple[int, int]:
        return m.get_srcSystem(), m.get_srcComponent()

    def _unsupported_type(self, m) -> bool:
        mt = getattr(m, "mission_type", mavlink.MAV_MISSION_TYPE_MISSION)
        if mt == mavlink.MAV_MISSION_TYPE_MISSION:
            return False
        self._refuse(self._partner(m), mavlink.MAV_MISSION_UNSUPPORTED,
                     f"mission type {mt} not supported (missions only)", mt)
        return True

    def _request(self, up: _Upload) -> None:
        up.sent_wall = self._wall()
        self._send(self._mav.mission_request_int_encode(up.partner[0], up.partner[1],
                                                        up.next_seq,
                                                        mavlink.MAV_MISSION_TYPE_MISSION))

    # ------------------------------------------------------------------------- upload
    def _on_count(self, m) -> None:
        if self._unsupported_type(m):
            return
        partner = self._partner(m)
        up = self._upload
        if up is not None and up.partner != partner:
            self._refuse(partner, mavlink.MAV_MISSION_DENIED,
                         "mission upload refused: another upload is in progress",
                         mavlink.MAV_MISSION_TYPE_MISSION)
            return
        self._upload = None  # the same client starting again: restart
        self._done = None
        if m.count > self.max_items:
            self.stats["uploads_rejected"] += 1
            self._refuse(partner, mavlink.MAV_MISSION_NO_SPACE,
                         f"mission of {m.count} items refused: at most {self.max_items}",
                         mavlink.MAV_MISSION_TYPE_MISSION)
            return
        if m.count == 0:
            self.store.clear()
            self.stats["uploads_accepted"] += 1
            self._ack(partner, mavlink.MAV_MISSION_ACCEPTED)
            log.info("mission cleared by an empty upload")
            return
        self._upload = _Upload(partner, int(m.count), self._wall())
        self._request(self._upload)

    def _on_item(self, m) -> None:
        up = self._upload
        partner = self._partner(m)
        mt = getattr(m, "mission_type", mavlink.MAV_MISSION_TYPE_MISSION)
        if up is None or up.partner != partner or mt != mavlink.MAV_MISSION_TYPE_MISSION:
            done = self._done
            if mt != mavlink.MAV_MISSION_TYPE_MISSION:
                self._refuse(partner, mavlink.MAV_MISSION_UNSUPPORTED,
                             f"mission type {mt} not supported (missions only)", mt)
            elif up is None and done is not None and done[0] == partner and \
                    m.seq == done[1] - 1:
                self.stats["duplicates"] += 1
                self._ack(partner, done[2])  # our final ACK was lost: the same answer again
            else:
                log.debug("mission item %d from %s outside an upload: ignored", m.seq, partner)
            return
        if m.seq < up.next_seq:  # a repeat: our request for next_seq was lost
            self.stats["duplicates"] += 1
            self._request(up)
            return
        if m.seq > up.next_seq:
            self._upload = None
            self.stats["uploads_rejected"] += 1
            self._refuse(partner, mavlink.MAV_MISSION_INVALID_SEQUENCE,
                         f"mission upload: item {m.seq} received, {up.next_seq} expected",
                         mavlink.MAV_MISSION_TYPE_MISSION)
            return
        item = StoredItem.from_msg(m)
        result, reason = validate_item(item, m.seq, up.count, self.origin[2],
                                       self.origin[:2])
        if result != mavlink.MAV_MISSION_ACCEPTED:
            self._upload = None
            self.stats["uploads_rejected"] += 1
            self._refuse(partner, result, f"mission rejected: {reason}",
                         mavlink.MAV_MISSION_TYPE_MISSION)
            return
        up.items.append(item)
        up.next_seq += 1
        up.retries = 0
        up.progress_wall = self._wall()
        if up.next_seq < up.count:
            self._request(up)
            return
        self._upload = None
        result, reason = validate_mission(up.items)
        self._done = (partner, up.count, result)
        if result != mavlink.MAV_MISSION_ACCEPTED:
            self.stats["uploads_rejected"] += 1
            self._refuse(partner, result, f"mission rejected: {reason}",
                         mavlink.MAV_MISSION_TYPE_MISSION)
            return
        self.store.replace(up.items)  # atomic: the executor sees the whole new mission
        self.stats["uploads_accepted"] += 1
        self._ack(partner, mavlink.MAV_MISSION_ACCEPTED)
        log.info("mission of %d items accepted", len(up.items))

    def _on_ack(self, m) -> None:
        up = self._upload
        # ACCEPTED is how a client ends a download; only an error result gives an upload up
        # (a late download ACK arriving after the next MISSION_COUNT must not cancel it)
        if up is not None and up.partner == self._partner(m) and \
                m.type != mavlink.MAV_MISSION_ACCEPTED:
            self._upload = None  # the client gave up the upload
            self.stats["uploads_cancelled"] += 1
            log.info("mission upload cancelled by the client (%s)", result_name(m.type))
        # otherwise: the end of a download, nothing to do

    def update(self, wall_now_s: float) -> None:
        """Re-request a missing item / cancel a stalled upload; report reached items and a
        change of the current item."""
        up = self._upload
        # no progress for this long: cancel, even if the client keeps repeating an old item
        # (each repeat is answered with the request again, which postpones the re-request)
        stalled = up is not None and \
            wall_now_s - up.progress_wall >= (self.retries + 1) * self.item_timeout_s
        if up is not None and (stalled or wall_now_s - up.sent_wall >= self.item_timeout_s):
            if up.retries >= self.retries or stalled:
                self._upload = None
                self.stats["uploads_cancelled"] += 1
                self._refuse(up.partner, mavlink.MAV_MISSION_OPERATION_CANCELLED,
                             f"mission upload cancelled: item {up.next_seq} not received "
                             f"in {wall_now_s - up.progress_wall:.1f} s ({up.retries} "
                             f"re-requests)", mavlink.MAV_MISSION_TYPE_MISSION)
            else:
                up.retries += 1
                self.stats["rerequests"] += 1
                self._request(up)
        for seq in self.executor.pop_reached():
            self._send(self._mav.mission_item_reached_encode(seq))
        key = (self.executor.current_seq, self.store.version)
        if key != self._last_current:
            if self._last_current is not None:
                self._send(self.mission_current_msg())
            self._last_current = key

    # ------------------------------------------------------------------------ download
    def _on_request_list(self, m) -> None:
        if self._unsupported_type(m):
            return
        p = self._partner(m)
        self._send(self._mav.mission_count_encode(p[0], p[1], len(self.store),
                                                  mavlink.MAV_MISSION_TYPE_MISSION))

    def _on_request(self, m) -> None:
        if self._unsupported_type(m):
            return
        p = self._partner(m)
        items = self.store.items
        if m.seq >= len(items):
            self._refuse(p, mavlink.MAV_MISSION_INVALID_SEQUENCE,
                         f"mission download: item {m.seq} requested, the mission has "
                         f"{len(items)}", mavlink.MAV_MISSION_TYPE_MISSION)
            return
        as_int = m.get_type() == "MISSION_REQUEST_INT"
        self.stats["items_sent"] += 1
        self._send(items[m.seq].encode(self._mav, m.seq, p[0], p[1], as_int))

    # ------------------------------------------------------------------- clear / current
    def _on_clear_all(self, m) -> None:
        mt = getattr(m, "mission_type", mavlink.MAV_MISSION_TYPE_MISSION)
        p = self._partner(m)
        if mt not in (mavlink.MAV_MISSION_TYPE_MISSION, mavlink.MAV_MISSION_TYPE_ALL):
            self._refuse(p, mavlink.MAV_MISSION_UNSUPPORTED,
                         f"mission type {mt} not supported (missions only)", mt)
            return
        self.store.clear()
        self._ack(p, mavlink.MAV_MISSION_ACCEPTED, mt)
        log.info("mission cleared")

    def _on_set_current(self, m) -> None:
        if not self.executor.set_current(int(m.seq)):
            reason = f"set current: item {m.seq} is not in the mission of {len(self.store)}"
            log.warning("mission: %s", reason)
            self._say(mavlink.MAV_SEVERITY_WARNING, reason)
        self._send(self.mission_current_msg())
        self._last_current = (self.executor.current_seq, self.store.version)

    def mission_current_msg(self):
        """MISSION_CURRENT now (the link streams it at 1 Hz)."""
        ex = self.executor
        n = len(self.store)
        state = ex.mission_state
        if state == mavlink.MISSION_STATE_ACTIVE and not self._in_mission_mode():
            state = mavlink.MISSION_STATE_PAUSED
        mode = 1 if self._in_mission_mode() else 2
        return self._mav.mission_current_encode(ex.current_seq if n else 0,
                                                n if n else _UINT16_MAX, state, mode)

    def _in_mission_mode(self) -> bool:
        mode = getattr(self.commander, "mode", None)
        return mode is not None and mode.name == "MISSION"
