"""The SIM_* parameter table of the sim-control endpoint: name, unit, range and meaning of every
parameter (sent as MAV_PARAM_TYPE_REAL32). :class:`sitl.simcontrol.SimControl` applies them,
:mod:`sitl.simcontrol_link` serves them over MAVLink."""
from __future__ import annotations

from dataclasses import dataclass

from qball_common.mavwire import f32  # the float32 of a MAVLink float field (re-exported)
from qball_common.wind import (GUST_HOLD_MAX_S, GUST_PEAK_MAX_M_S, GUST_RISE_MAX_S,
                               GUST_RISE_MIN_S, GUST_SETTINGS, MEAN_SPEED_MAX_M_S,
                               TURBULENCE_SCALE_MAX, WIND_SETTINGS)

__all__ = ["SimParam", "SIM_PARAMS", "PARAM_INDEX", "f32"]


@dataclass(frozen=True)
class SimParam:
    """One SIM_* parameter of the sim-control endpoint (sent as MAV_PARAM_TYPE_REAL32)."""
    name: str
    unit: str
    min: float
    max: float
    doc: str


SIM_PARAMS: tuple[SimParam, ...] = (
    SimParam("SIM_WIND_SPD", "m/s", 0.0, MEAN_SPEED_MAX_M_S,
             WIND_SETTINGS["mean_speed_m_s"].doc + " (as ArduPilot's)"),
    SimParam("SIM_WIND_DIR", "deg", 0.0, 360.0,
             WIND_SETTINGS["direction_from_deg"].doc + " (as ArduPilot's)"),
    SimParam("SIM_WIND_TURB", "", 0.0, TURBULENCE_SCALE_MAX,
             WIND_SETTINGS["turbulence_scale"].doc),
    SimParam("SIM_WIND_T0", "s", 0.0, 1.0e6, WIND_SETTINGS["onset_s"].doc),
    SimParam("SIM_GUST_PEAK", "m/s", 0.0, GUST_PEAK_MAX_M_S,
             GUST_SETTINGS["peak_m_s"].doc + " (the next one)"),
    SimParam("SIM_GUST_DIR", "deg", 0.0, 360.0,
             GUST_SETTINGS["direction_from_deg"].doc + " (the next one)"),
    SimParam("SIM_GUST_RISE", "s", GUST_RISE_MIN_S, GUST_RISE_MAX_S,
             GUST_SETTINGS["rise_s"].doc + " (the next gust)"),
    SimParam("SIM_GUST_HOLD", "s", 0.0, GUST_HOLD_MAX_S,
             GUST_SETTINGS["hold_s"].doc + " (the next one)"),
    SimParam("SIM_GUST_NOW", "", 0.0, 1.0,
             "set to 1: start a gust with SIM_GUST_* now (reads 1 while it blows)"),
    SimParam("SIM_HOLD", "", 0.0, 1.0,
             "reads 1 while the clock is held (sim time frozen); set 0 to release, 1 to hold"),
    SimParam("SIM_HOLD_AT", "s", -1.0, 1.0e6,
             "hold the clock when sim time reaches this (-1: no hold pending)"),
    SimParam("SIM_HOLD_DISARM", "", 0.0, 1.0,
             "1: hold the clock when the vehicle disarms after a flight"),
    SimParam("SIM_MOCAP_DROP", "", 0.0, 1.0,
             "1: the motion-capture system loses the vehicle (no ATT_POS_MOCAP / payload "
             "DEBUG_VECT is sent) until set to 0; for failsafe tests"),
)
#: parameter name -> its index in SIM_PARAMS (the PARAM_VALUE param_index)
PARAM_INDEX = {p.name: i for i, p in enumerate(SIM_PARAMS)}
