"""Wind and gusts of qball-sitl, through its sim-control endpoint (MAVLink, UDP 14560+i).

The same effect as MAVProxy connected to the endpoint (``param set SIM_WIND_SPD 6.7``): the
mean wind is set with the ArduPilot-compatible parameters SIM_WIND_SPD (m/s), SIM_WIND_DIR
(compass direction the wind comes FROM, deg), SIM_WIND_TURB (turbulence intensity, 1 =
MIL-F-8785C with W20 = the mean speed) and SIM_WIND_T0 (sim time at which the mean wind
starts, s); each PARAM_SET is confirmed by its PARAM_VALUE echo (the old value when the
simulator refuses it). A discrete 1-cos gust is COMMAND_LONG MAV_CMD_USER_1 (param1 peak m/s,
param2 compass direction FROM deg, param3 rise s, param4 hold s, param5 delay s of sim time),
confirmed by COMMAND_ACK ACCEPTED (DENIED for invalid values).

A gust "at sim time T" needs the simulation's clock, which the sim endpoint does not send: it
is read from the vehicle's telemetry (``time_boot_ms`` of qball-autopilot is sim time) and
the gust is scheduled with delay T - now.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from gcs_tools.mavclient import (CommandRejected, Connection, Endpoint, GcsError, command_long,
                                 param_list, param_read, param_set, result_name)

__all__ = ["WIND_PARAMS", "GUST_COMMAND", "WindSetting", "open_sim", "set_wind", "read_wind",
           "gust", "gust_at", "sim_params"]

#: SIM_* parameter per keyword of :func:`set_wind`.
WIND_PARAMS = {"speed_m_s": "SIM_WIND_SPD", "dir_from_deg": "SIM_WIND_DIR",
               "turbulence": "SIM_WIND_TURB", "t0_s": "SIM_WIND_T0"}
GUST_COMMAND = mavlink.MAV_CMD_USER_1


@dataclass(frozen=True)
class WindSetting:
    """The simulator's mean-wind settings as it reports them."""
    speed_m_s: float
    dir_from_deg: float  # compass direction the wind comes from
    turbulence: float
    t0_s: float  # sim time of the onset

    def describe(self) -> str:
        return (f"{self.speed_m_s:.2f} m/s from {self.dir_from_deg:.0f} deg, turbulence "
                f"{self.turbulence:g}, from t = {self.t0_s:g} s")


def open_sim(endpoint: Endpoint, *, timeout_s: float = 3.0, signing=None) -> Connection:
    """Connect to a sim-control endpoint (waits for its HEARTBEAT); ``signing``: a
    :class:`qball_common.signing.SigningConfig` when the endpoint requires signed commands."""
    conn = Connection(endpoint, name="simulator (qball-sitl sim-control endpoint)",
                      signing=signing)
    try:
        conn.connect(timeout_s)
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
         hold_s: float, delay_s: float = 0.0) -> None:
    """Start a 1-cos gust after ``delay_s`` of sim time (CommandRejected unless ACCEPTED)."""
    for name, v in (("peak", peak_m_s), ("direction", dir_from_deg), ("rise", rise_s),
                    ("hold", hold_s), ("delay", delay_s)):
        if not math.isfinite(v):
            raise GcsError(f"gust {name} must be a finite number, got {v!r}")
    dir_from_deg %= 360.0
    result = command_long(conn, GUST_COMMAND,
                          (peak_m_s, dir_from_deg, rise_s, hold_s, delay_s))
    if result != mavlink.MAV_RESULT_ACCEPTED:
        raise CommandRejected(
            f"the simulator answered {result_name(result)} to the gust (peak {peak_m_s:g} m/s, "
            f"from {dir_from_deg:g} deg, rise {rise_s:g} s, hold {hold_s:g} s, delay {delay_s:g} s; "
            f"it needs 0 <= peak <= 40, rise > 0, hold >= 0, delay >= 0)", result)


def gust_at(conn: Connection, at_s: float, now_s: float, **kw: float) -> float:
    """Schedule a gust at sim time ``at_s`` given the current sim time ``now_s``; returns the
    delay used. GcsError when ``at_s`` has passed."""
    delay = at_s - now_s
    if delay < 0.0:
        raise GcsError(f"gust at t = {at_s:g} s is in the past: the simulation is at "
                       f"t = {now_s:.3f} s")
    gust(conn, delay_s=delay, **kw)
    return delay
