"""The sim-control logic: the SIM_* parameters (:mod:`sitl.simparams`) and the gust command,
applied to a simulator through its flight clock (:mod:`sitl.flightclock`). No sockets and no
MAVLink: :mod:`sitl.simcontrol_link` serves it on the sim-control endpoint, and in-process
flights call it directly. Directions are compass "from" degrees here, as MAVLink ground
stations give them; the simulator takes the direction the wind blows to.
"""
from __future__ import annotations

import math

from qball_common import frames
from qball_common.wind import GUST_TIME_MAX_S, check_setting
from .flightclock import FlightClock
from .params import GustParams
from .simparams import PARAM_INDEX, SIM_PARAMS
from .simulation import Simulator

__all__ = ["SimControl", "GUST_FROM_NOW", "GUST_FLIGHT_TIME"]

#: the gust command's time reference (param6): what its time (param5) counts
GUST_FROM_NOW = 0  # sim seconds from now
GUST_FLIGHT_TIME = 1  # flight time since arming (waits for the arming while disarmed)


class SimControl:
    """The sim-control logic: SIM_* parameters and the gust command, applied to a simulator.
    No sockets: :class:`sitl.simcontrol_link.SimControlLink` feeds it decoded messages and
    sends what it returns."""

    def __init__(self, sim: Simulator):
        self.sim = sim
        self.clock = FlightClock(sim)  # arming, flight time, wind onset, gusts, clock hold
        g = sim.cfg.wind.gusts[0] if sim.cfg.wind.gusts else GustParams()
        self._gust = {"SIM_GUST_PEAK": g.peak_m_s,
                      "SIM_GUST_DIR": frames.compass_from_deg_from_direction_to(g.direction_to_deg),
                      "SIM_GUST_RISE": g.rise_s, "SIM_GUST_HOLD": g.hold_s}
        self._gust_now_until_s = -1.0
        self.mocap_drop = False  # SIM_MOCAP_DROP: motion-capture samples are not delivered

    def get(self, name: str) -> float:
        w = self.sim.wind_settings
        if name == "SIM_WIND_SPD":
            return w["mean_speed_m_s"]
        if name == "SIM_WIND_DIR":
            return frames.compass_from_deg_from_direction_to(w["direction_to_deg"])
        if name == "SIM_WIND_TURB":
            return w["turbulence_scale"]
        if name == "SIM_WIND_T0":
            return self.clock.wind_onset_flight_s
        if name == "SIM_HOLD":
            return 1.0 if self.clock.held else 0.0
        if name == "SIM_HOLD_AT":
            return -1.0 if self.clock.hold_at_s is None else self.clock.hold_at_s
        if name == "SIM_HOLD_DISARM":
            return 1.0 if self.clock.hold_on_disarm else 0.0
        if name == "SIM_GUST_NOW":
            # reads 1 while the gust it started blows, so a client that re-sends the set
            # (MAVProxy does until the echo matches) neither retries nor starts more gusts
            return 1.0 if self.sim.t_s < self._gust_now_until_s else 0.0
        if name == "SIM_MOCAP_DROP":
            return 1.0 if self.mocap_drop else 0.0
        return self._gust[name]

    def set(self, name: str, value: float) -> tuple[bool, str]:
        """Apply a parameter; returns (accepted, reason). The caller answers with
        :meth:`get` (the new value, or the old one when rejected)."""
        p = SIM_PARAMS[PARAM_INDEX[name]]
        if not math.isfinite(value) or not p.min <= value <= p.max:
            return False, f"{name} must be in [{p.min:g}, {p.max:g}] {p.unit}, got {value!r}"
        try:
            if name == "SIM_WIND_SPD":
                self.sim.set_wind(mean_speed_m_s=value)
            elif name == "SIM_WIND_DIR":
                self.sim.set_wind(direction_to_deg=frames.direction_to_deg_from_compass_from(value))
            elif name == "SIM_WIND_TURB":
                self.sim.set_wind(turbulence_scale=value)
            elif name == "SIM_WIND_T0":
                self.clock.set_wind_onset(value)
            elif name in ("SIM_MOCAP_DROP", "SIM_HOLD", "SIM_HOLD_DISARM"):
                if value not in (0.0, 1.0):
                    return False, f"{name} takes 0 or 1, got {value!r}"
                on = value == 1.0
                if name == "SIM_MOCAP_DROP":
                    self.mocap_drop = on
                elif name == "SIM_HOLD_DISARM":
                    self.clock.hold_on_disarm = on
                elif on:
                    self.clock.held = True
                else:
                    self.clock.release()
            elif name == "SIM_HOLD_AT":
                if value < 0.0 and value != -1.0:
                    return False, f"SIM_HOLD_AT takes a sim time >= 0 s or -1 (none), got {value!r}"
                self.clock.hold_at_s = None if value < 0.0 else value
            elif name == "SIM_GUST_NOW":
                if value not in (0.0, 1.0):
                    return False, f"SIM_GUST_NOW takes 0 or 1, got {value!r}"
                if value == 0.0:
                    self._gust_now_until_s = -1.0  # release the latch (the gust blows on)
                elif self.sim.t_s >= self._gust_now_until_s:
                    g = self._gust
                    self.gust(g["SIM_GUST_PEAK"], g["SIM_GUST_DIR"], g["SIM_GUST_RISE"],
                              g["SIM_GUST_HOLD"], 0.0)
                    self._gust_now_until_s = (self.sim.t_s + 2.0 * g["SIM_GUST_RISE"]
                                              + g["SIM_GUST_HOLD"])
            else:
                self._gust[name] = value
        except ValueError as exc:
            return False, str(exc)
        return True, ""

    def gust(self, peak_m_s: float, compass_from_deg: float, rise_s: float, hold_s: float,
             at_s: float, reference: int = GUST_FROM_NOW) -> float | None:
        """A 1-cos gust at ``at_s``: sim seconds from now (``reference`` GUST_FROM_NOW) or
        flight time since arming (GUST_FLIGHT_TIME; waits for the next arming while disarmed).
        Returns its sim start time, or None while it waits for an arming. Raises ValueError on
        invalid arguments (a setting outside its range of :data:`qball_common.wind.
        GUST_SETTINGS`, the SIM_GUST_* ranges; a time outside [0, GUST_TIME_MAX_S]; a flight
        time already past), naming it."""
        for name, v in (("peak_m_s", peak_m_s), ("direction_from_deg", compass_from_deg),
                        ("rise_s", rise_s), ("hold_s", hold_s)):
            check_setting("gust", name, v, "gust ")
        if not (math.isfinite(at_s) and 0.0 <= at_s <= GUST_TIME_MAX_S):
            raise ValueError(f"gust time must be a finite number in [0, {GUST_TIME_MAX_S:g}] "
                             f"s, got {at_s!r}")
        shape = {"peak_m_s": float(peak_m_s), "rise_s": float(rise_s), "hold_s": float(hold_s),
                 "direction_to_deg": frames.direction_to_deg_from_compass_from(compass_from_deg)}
        if reference == GUST_FLIGHT_TIME:
            return self.clock.gust_at_flight_time(at_s, **shape)
        if reference != GUST_FROM_NOW:
            raise ValueError(f"gust time reference must be {GUST_FROM_NOW} (from now) or "
                             f"{GUST_FLIGHT_TIME} (flight time), got {reference!r}")
        return self.clock.gust_in(at_s, **shape)

