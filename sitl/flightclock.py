"""Flight time, and the sim-time schedule of what changes the simulated world.

The simulator's clock is sim time ``t`` (``step_count * dt``, from 0 at start-up). A person or a
script driving a vehicle thinks in *flight time*: seconds since the vehicle armed. Everything
the sim-control endpoint schedules is therefore placed in one of two ways:

* **flight time** ``T``: at sim time ``t_arm + T``, where ``t_arm`` is the sim time of the
  arming. Given while the vehicle is disarmed, the event waits for the next arming; given while
  it is armed, it is placed on the current flight (and refused when ``T`` has passed);
* **from now** ``+S``: at sim time ``t_now + S``.

The mean wind's onset (``wind.onset_s`` of the configuration, ``SIM_WIND_T0``) is a flight time:
before the first arming the mean wind (and the turbulence that scales with it) is calm, so a
vehicle waits on the ground in still air, and the paper's "wind from t = 15 s" means 15 s after
take-off however long the ground station took to arm. Gusts take either form.

The simulator learns the arming from the autopilot's own answers: the armed flag
(``MAV_MODE_FLAG_SAFETY_ARMED``) of HIL_ACTUATOR_CONTROLS. ``t_arm`` is the sim time of the first
frame answered armed, so it is the same however fast the simulation runs.

The clock can also be **held** (no frame sent, sim time frozen) at a given sim time, on request,
or when the vehicle disarms after a flight. A ground station uses it to make a whole flight
reproducible: the simulator holds at a fixed sim time, the ground station uploads, arms and
starts the mission while the clock stands still, then releases it; with hold-on-disarm the run
ends at the disarm. No wall-clock time then enters the flight.

No sockets here: :class:`sitl.simcontrol.SimControl` exposes this through SIM_* parameters and the
gust command, and in-process flights use it directly.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from .params import GustParams, build_section
from .simulation import Simulator

log = logging.getLogger(__name__)

__all__ = ["FlightClock", "PendingGust", "CALM_UNTIL_S"]

#: the mean-wind onset (sim time) while it waits for an arming: later than any flight
CALM_UNTIL_S = 1.0e9
#: at most this many gusts wait for an arming at once (each is a small dict)
MAX_PENDING_GUSTS = 16


@dataclass(frozen=True)
class PendingGust:
    """A gust placed at flight time ``flight_time_s`` of the next flight."""
    flight_time_s: float
    peak_m_s: float
    direction_to_deg: float
    rise_s: float
    hold_s: float


class FlightClock:
    """Arming, flight time, flight-time scheduling of wind and gusts, and the clock hold."""

    def __init__(self, sim: Simulator, *, wind_onset_flight_s: float | None = None):
        self.sim = sim
        self.armed = False
        self.t_arm_s: float | None = None  # sim time of the latest arming
        self.flights = 0  # armings seen
        onset = sim.cfg.wind.onset_s if wind_onset_flight_s is None else wind_onset_flight_s
        self.wind_onset_flight_s = float(onset)
        self._wind_anchored = False
        self._pending: list[PendingGust] = []
        self.hold_at_s: float | None = None  # hold the clock once sim time reaches this
        self.hold_on_disarm = False
        self.held = False
        sim.set_wind(onset_s=CALM_UNTIL_S)  # calm until the first arming

    # --- arming ---------------------------------------------------------------------------
    def flight_time_s(self) -> float | None:
        """Sim seconds since the latest arming (None before the first one)."""
        return None if self.t_arm_s is None else self.sim.t_s - self.t_arm_s

    def set_armed(self, armed: bool, t_s: float) -> None:
        """The autopilot's armed flag, as it answered the frame of sim time ``t_s``."""
        if armed == self.armed:
            return
        self.armed = armed
        if armed:
            self.t_arm_s = t_s
            self.flights += 1
            if not self._wind_anchored:
                self._anchor_wind()
            pending, self._pending = self._pending, []
            for g in pending:
                self._start_gust(g, t_s + g.flight_time_s)
            log.info("t=%.3f s: armed (flight time 0)", t_s)
        else:
            log.info("t=%.3f s: disarmed after %.3f s of flight", t_s, t_s - (self.t_arm_s or 0.0))
            if self.hold_on_disarm:
                self.held = True
                log.info("t=%.3f s: clock held (hold on disarm)", t_s)

    # --- wind onset --------------------------------------------------------------------------
    def set_wind_onset(self, flight_time_s: float) -> None:
        """The mean wind starts ``flight_time_s`` after the arming: of the current flight when
        armed, else of the next one (the air is calm until then)."""
        if not (math.isfinite(flight_time_s) and flight_time_s >= 0.0):
            raise ValueError(f"wind onset must be a flight time >= 0 s, got {flight_time_s!r}")
        self.wind_onset_flight_s = float(flight_time_s)
        if self.armed:
            self._anchor_wind()
        else:
            self._wind_anchored = False
            self.sim.set_wind(onset_s=CALM_UNTIL_S)

    def _anchor_wind(self) -> None:
        self.sim.set_wind(onset_s=self.t_arm_s + self.wind_onset_flight_s)
        self._wind_anchored = True

    def wind_onset_sim_s(self) -> float | None:
        """Sim time of the mean wind's onset, None while it waits for an arming."""
        return float(self.sim.wind_settings["onset_s"]) if self._wind_anchored else None

    # --- gusts -------------------------------------------------------------------------------
    def gust_at_flight_time(self, flight_time_s: float, **gust) -> float | None:
        """A gust at flight time ``flight_time_s``: returns its sim start time, or None when it
        waits for the next arming. ValueError when the current flight is past that time."""
        if not (math.isfinite(flight_time_s) and flight_time_s >= 0.0):
            raise ValueError(f"gust flight time must be >= 0 s, got {flight_time_s!r}")
        # a gust that waits for the arming is checked now, not when it is due
        build_section(GustParams, {"start_s": 0.0, **{k: float(v) for k, v in gust.items()}},
                      "gust.")
        g = PendingGust(float(flight_time_s), **gust)
        if self.armed:
            start = self.t_arm_s + g.flight_time_s
            if start < self.sim.t_s - 1e-9:
                raise ValueError(f"gust at flight time {flight_time_s:g} s is in the past: the "
                                 f"flight is at {self.sim.t_s - self.t_arm_s:.3f} s")
            return self._start_gust(g, start)
        if len(self._pending) >= MAX_PENDING_GUSTS:
            raise ValueError(f"{MAX_PENDING_GUSTS} gusts already wait for the arming")
        self._pending.append(g)
        return None

    def gust_in(self, delay_s: float, **gust) -> float:
        """A gust ``delay_s`` sim seconds from now; returns its sim start time."""
        if not (math.isfinite(delay_s) and delay_s >= 0.0):
            raise ValueError(f"gust delay must be >= 0 s, got {delay_s!r}")
        return self._start_gust(PendingGust(0.0, **gust), self.sim.t_s + delay_s)

    @property
    def pending_gusts(self) -> tuple[PendingGust, ...]:
        return tuple(self._pending)

    def _start_gust(self, g: PendingGust, start_s: float) -> float:
        return self.sim.trigger_gust(peak_m_s=g.peak_m_s, direction_to_deg=g.direction_to_deg,
                                     rise_s=g.rise_s, hold_s=g.hold_s, start_s=start_s)

    # --- the clock hold ----------------------------------------------------------------------
    def hold_due(self, t_s: float) -> bool:
        """True when the clock is held at sim time ``t_s`` (the frame of ``t_s`` is not sent)."""
        if self.held:
            return True
        h = self.hold_at_s
        if h is not None and t_s >= h - 1e-9:
            self.held = True
            self.hold_at_s = None
            log.info("t=%.3f s: clock held (hold at %.3f s)", t_s, h)
            return True
        return False

    def release(self) -> None:
        if self.held:
            log.info("t=%.3f s: clock released", self.sim.t_s)
        self.held = False
