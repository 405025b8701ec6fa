"""Wind and gusts of qball-sitl, through its sim-control endpoint (MAVLink, UDP 14560+i).

The same effect as MAVProxy connected to the endpoint (``param set SIM_WIND_SPD 6.7``): the
mean wind is set with the ArduPilot-compatible parameters SIM_WIND_SPD (m/s), SIM_WIND_DIR
(compass direction the wind comes FROM, deg), SIM_WIND_TURB (turbulence intensity, 1 =
MIL-F-8785C with W20 = the mean speed) and SIM_WIND_T0 (flight time since arming at which the
mean wind starts, s; calm before the first arming); each PARAM_SET is confirmed by its
PARAM_VALUE echo (the old value when the simulator refuses it). A discrete 1-cos gust is
COMMAND_LONG MAV_CMD_USER_1 (param1 peak m/s, param2 compass direction FROM deg, param3 rise s,
param4 hold s, param5 time s, param6 0 = param5 sim seconds from now, 1 = param5 flight time
since arming), confirmed by COMMAND_ACK ACCEPTED (DENIED for invalid values, or a flight time
the current flight has passed).

Every time a user gives is one of two kinds (:func:`parse_when`): ``T`` is flight time since
arming (a gust given before the arming waits for it), ``+S`` is S sim seconds from now, both
at most :data:`GUST_TIME_MAX_S`. The simulator places both on its own clock, so nothing
depends on when the command arrives. A compass direction outside [0, 360) is sent wrapped
into it, and :func:`direction_note` says so.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from qball_common.mavwire import mavlink  # the MAVLink 2 dialect, set up once

from qball_common.ports import SIM_BASE_PORT
from qball_common.wind import (GUST_HOLD_MAX_S, GUST_PEAK_MAX_M_S, GUST_RISE_MAX_S,
                               GUST_RISE_MIN_S, GUST_TIME_MAX_S)

from gcs_tools.mavclient import (CommandRejected, Connection, Endpoint, GcsError, command_long,
                                 param_list, param_read, param_set, result_name)

__all__ = ["WIND_PARAMS", "GUST_COMMAND", "GUST_TIME_MAX_S", "WindSetting", "When",
           "parse_when", "direction_note", "open_sim", "set_wind", "read_wind", "gust",
           "sim_params"]

#: SIM_* parameter per keyword of :func:`set_wind`.
WIND_PARAMS = {"speed_m_s": "SIM_WIND_SPD", "dir_from_deg": "SIM_WIND_DIR",
               "turbulence": "SIM_WIND_TURB", "t0_s": "SIM_WIND_T0"}
GUST_COMMAND = mavlink.MAV_CMD_USER_1
_GUST_FROM_NOW, _GUST_FLIGHT_TIME = 0.0, 1.0  # param6 of the gust command
#: the compass points of the multiples of 45 deg, from 0 (north)
_COMPASS_POINTS = ("north", "north-east", "east", "south-east", "south", "south-west", "west",
                   "north-west")


@dataclass(frozen=True)
class When:
    """A user-facing time: ``t_s`` of flight time since arming, or ``t_s`` from now."""
    t_s: float
    from_now: bool = False

    def describe(self) -> str:
        return f"+{self.t_s:g} s from now" if self.from_now else f"flight time {self.t_s:g} s"


def parse_when(text: str) -> When:
    """``T`` (flight time since arming, s) or ``+S`` (sim seconds from now). ValueError with
    the reason otherwise."""
    raw = text.strip()
    from_now = raw.startswith("+")
    try:
        v = float(raw[1:] if from_now else raw)
    except ValueError:
        raise ValueError(f"expected T (flight time since arming, s) or +S (seconds from now), "
                         f"got {text!r}") from None
    if not (math.isfinite(v) and 0.0 <= v <= GUST_TIME_MAX_S):
        raise ValueError(f"expected a time in [0, {GUST_TIME_MAX_S:g}] s (T, or +S from now), "
                         f"got {text!r}")
    return When(v, from_now)


def direction_note(dir_from_deg: float) -> str:
    """What a compass direction outside [0, 360) is sent as, e.g. "720 deg is 0 deg, from the
    north"; "" for one inside."""
    if 0.0 <= dir_from_deg < 360.0:
        return ""
    wrapped = dir_from_deg % 360.0
    if wrapped >= 360.0:  # a tiny negative direction: -1e-20 % 360 is 360.0 in floats
        wrapped = 0.0
    note = f"{dir_from_deg:.10g} deg is {wrapped:.10g} deg"
    if wrapped % 45.0 == 0.0:
        note += f", from the {_COMPASS_POINTS[int(wrapped // 45.0)]}"
    return note


@dataclass(frozen=True)
class WindSetting:
    """The simulator's mean-wind settings as it reports them."""
    speed_m_s: float
    dir_from_deg: float  # compass direction the wind comes from
    turbulence: float
    t0_s: float  # flight time (since arming) of the onset

    def describe(self) -> str:
        return (f"{self.speed_m_s:.2f} m/s from {self.dir_from_deg:.0f} deg, turbulence "
                f"{self.turbulence:g}, from flight time {self.t0_s:g} s")


def open_sim(endpoint: Endpoint, *, timeout_s: float = 3.0, signing=None) -> Connection:
    """Connect to a sim-control endpoint (waits for its HEARTBEAT); ``signing``: a
    :class:`qball_common.signing.SigningConfig` when the endpoint requires signed commands."""
    conn = Connection(endpoint, name="simulator (qball-sitl sim-control endpoint)",
                      signing=signing)
    try:
        st = conn.connect(timeout_s)
        # a simulator's sim-control endpoint is component MAV_COMP_ID_USER1 (25); an autopilot
        # (component 1) would answer its own parameters as if they were the wind
        if st.compid != mavlink.MAV_COMP_ID_USER1:
            raise GcsError(f"{endpoint} is not a qball-sitl sim-control endpoint: its HEARTBEAT "
                           f"comes from system {st.sysid} component {st.compid} (a vehicle?), "
                           f"a simulator's from component {mavlink.MAV_COMP_ID_USER1}; the "
                           f"sim-control port of instance i is {SIM_BASE_PORT}+i")
    except GcsError:
        conn.close()
        raise
    return conn


def set_wind(conn: Connection, *, speed_m_s: float | None = None,
             dir_from_deg: float | None = None, turbulence: float | None = None,
             t0_s: float | None = None) -> dict[str, float]:
    """Set the given SIM_WIND_* parameters; returns name -> echoed value. The onset and
    turbulence are set before the speed, so a wind never starts with stale settings."""
    values = {"t0_s": t0_s, "turbulence": turbulence, "dir_from_deg": dir_from_deg,
              "speed_m_s": speed_m_s}
    echoed: dict[str, float] = {}
    for key, value in values.items():
        if value is None:
            continue
        name = WIND_PARAMS[key]
        if key == "dir_from_deg":  # a compass direction: 360 reads back as 0
            value = value % 360.0
            echoed[name] = param_set(conn, name, value, same=_same_direction)
        else:
            echoed[name] = param_set(conn, name, value)
    return echoed


def _same_direction(a_deg: float, b_deg: float) -> bool:
    return abs((a_deg - b_deg + 180.0) % 360.0 - 180.0) < 1e-3


def read_wind(conn: Connection) -> WindSetting:
    values = {key: param_read(conn, name) for key, name in WIND_PARAMS.items()}
    return WindSetting(**values)


def sim_params(conn: Connection) -> dict[str, float]:
    """Every SIM_* parameter of the endpoint."""
    return param_list(conn)


def gust(conn: Connection, *, peak_m_s: float, dir_from_deg: float, rise_s: float,
         hold_s: float, when: When = When(0.0, from_now=True)) -> None:
    """A 1-cos gust at ``when`` (CommandRejected unless ACCEPTED)."""
    for name, v in (("peak", peak_m_s), ("direction", dir_from_deg), ("rise", rise_s),
                    ("hold", hold_s), ("time", when.t_s)):
        if not math.isfinite(v):
            raise GcsError(f"gust {name} must be a finite number, got {v!r}")
    dir_from_deg %= 360.0
    ref = _GUST_FROM_NOW if when.from_now else _GUST_FLIGHT_TIME
    result = command_long(conn, GUST_COMMAND,
                          (peak_m_s, dir_from_deg, rise_s, hold_s, when.t_s, ref))
    if result != mavlink.MAV_RESULT_ACCEPTED:
        raise CommandRejected(
            f"the simulator answered {result_name(result)} to the gust (peak {peak_m_s:g} m/s, "
            f"from {dir_from_deg:g} deg, rise {rise_s:g} s, hold {hold_s:g} s, "
            f"{when.describe()}; it needs 0 <= peak <= {GUST_PEAK_MAX_M_S:g} m/s, "
            f"{GUST_RISE_MIN_S:g} <= rise <= {GUST_RISE_MAX_S:g} s, "
            f"0 <= hold <= {GUST_HOLD_MAX_S:g} s, and a flight "
            f"time the current flight has not passed)", result)
