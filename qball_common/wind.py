"""The wind settings: one table of names, units, ranges, descriptions and direction
conventions, for every place that takes a wind or a gust.

Who reads it: the simulator's configuration (``sitl.params``: the TOML ``[wind]`` and
``[[gusts]]`` tables), :meth:`Simulator.set_wind`, the sim-control endpoint's ``SIM_WIND_*`` /
``SIM_GUST_*`` parameters (``sitl.simparams``) and gust command (``sitl.simcontrol``), the
``--help`` of every command line that takes a wind or a gust (:func:`setting_help`:
``qball-gcs wind``, the bus wind and gust commands of ``gcs_tools.bus_common``,
``qball-paper-flight``), and the docs.

Directions (the conversions are :mod:`qball_common.frames`):

* ``direction_to_deg``: the direction the air moves TOWARD, degrees from +x (east) toward +y
  (north), as the simulator computes with it; the TOML field ``direction_to_deg`` and the
  ``direction_to_deg`` field of the bus commands' JSON payload.
* ``direction_from_deg``: the compass direction the wind comes FROM (0 = from north, 90 = from
  east), as ArduPilot's SIM_WIND_DIR and every weather report: what a person types. The TOML
  takes it as ``direction_from_deg``, ``qball-gcs wind set|gust`` and the bus wind / gust
  commands as ``--dir``.

=====================  =====  ============  ==================================================
setting                unit   range         meaning
=====================  =====  ============  ==================================================
mean_speed_m_s         m/s    [0, 40]       mean wind speed (SIM_WIND_SPD)
direction_to_deg       deg    [-360, 360]   mean wind toward, from +x toward +y
direction_from_deg     deg    [-360, 360]   mean wind from, compass (SIM_WIND_DIR: [0, 360])
turbulence_scale       -      [0, 10]       Dryden intensity, 1 = MIL-F-8785C with W20 = mean
onset_s                s      [0, 1e9]      flight time at which the mean wind starts
gust peak_m_s          m/s    [0, 40]       peak speed of a 1-cos gust
gust rise_s            s      [0.01, 60]    1-cos rise time (SIM_GUST_RISE)
gust hold_s            s      [0, 600]      time at the peak (SIM_GUST_HOLD)
=====================  =====  ============  ==================================================

40 m/s is a storm (Beaufort 12 begins at 32.7 m/s): far above anything a 3 kg quadrotor
flies in, and low enough to catch a unit mistake (km/h, knots) before it reaches the physics.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["MEAN_SPEED_MAX_M_S", "GUST_PEAK_MAX_M_S", "GUST_RISE_MIN_S", "GUST_RISE_MAX_S",
           "GUST_HOLD_MAX_S", "DIRECTION_LIMIT_DEG",
           "TURBULENCE_SCALE_MAX", "ONSET_MAX_S", "WindSetting", "WIND_SETTINGS",
           "GUST_SETTINGS", "check_setting", "setting_help"]

#: the largest mean wind speed any input accepts, m/s
MEAN_SPEED_MAX_M_S = 40.0
#: the largest gust peak any input accepts, m/s
GUST_PEAK_MAX_M_S = 40.0
#: the latest time of a gust, s (flight time since arming, or sim seconds from now), as the
#: sim-control times SIM_WIND_T0 and SIM_HOLD_AT (at most 1e6 s); it travels as a float32
#: (the gust command's param5), 1/16 s apart at this magnitude
GUST_TIME_MAX_S = 1.0e6
#: the 1-cos rise time of a gust, s: at least 10 ms (10 physics steps; a shorter one is a
#: step the rotor drag cannot resolve), at most a minute
GUST_RISE_MIN_S = 0.01
GUST_RISE_MAX_S = 60.0
#: the longest time a gust holds its peak, s (a longer one is a change of the mean wind)
GUST_HOLD_MAX_S = 600.0
#: directions (either convention) are accepted in [-DIRECTION_LIMIT_DEG, DIRECTION_LIMIT_DEG]
DIRECTION_LIMIT_DEG = 360.0
TURBULENCE_SCALE_MAX = 10.0
ONSET_MAX_S = 1.0e9


@dataclass(frozen=True)
class WindSetting:
    """One wind or gust setting: ``lo <= value <= hi`` (``lo`` excluded when ``lo_open``)."""
    name: str
    unit: str
    lo: float
    hi: float
    doc: str
    lo_open: bool = False
    #: the range in ``--help`` (a direction is normalised, the onset's 1e9 s bound is no
    #: guide: they show only their unit)
    range_in_help: bool = True

    def check(self, value: float, where: str = "") -> float:
        """``value`` as a float if it is a finite number in range; ValueError naming the
        setting (prefixed by ``where``) otherwise."""
        label = f"{where}{self.name}"
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(
                value):
            raise ValueError(f"{label} must be a finite number, got {value!r}")
        low_ok = value > self.lo if self.lo_open else value >= self.lo
        if not (low_ok and value <= self.hi):
            lo = "(" if self.lo_open else "["
            unit = f" {self.unit}" if self.unit else ""
            raise ValueError(f"{label} must be in {lo}{self.lo:g}, {self.hi:g}]{unit}, "
                             f"got {value!r}")
        return float(value)

    def help(self, extra: str = "") -> str:
        """The ``--help`` text of an option that takes this setting: the description, then the
        unit and the range (the limits that catch a unit mistake), then ``extra`` (the
        parameter it sets, the default). Directions and the wind's onset show only their unit
        (``range_in_help``)."""
        text = self.doc
        if self.range_in_help:
            unit = f"{self.unit}, " if self.unit else ""
            text += f" [{unit}{self.lo:g} to {self.hi:g}]"
        elif self.unit != "deg":  # the direction descriptions name their unit
            text += f" [{self.unit}]"
        return f"{text} ({extra})" if extra else text


WIND_SETTINGS: dict[str, WindSetting] = {s.name: s for s in (
    WindSetting("mean_speed_m_s", "m/s", 0.0, MEAN_SPEED_MAX_M_S, "mean wind speed"),
    WindSetting("direction_to_deg", "deg", -DIRECTION_LIMIT_DEG, DIRECTION_LIMIT_DEG,
                "direction the air moves TOWARD, deg from +x (east) toward +y (north)",
                range_in_help=False),
    WindSetting("direction_from_deg", "deg", -DIRECTION_LIMIT_DEG, DIRECTION_LIMIT_DEG,
                "compass direction the wind comes FROM, deg (0 = from north, 90 = from east)",
                range_in_help=False),
    WindSetting("turbulence_scale", "", 0.0, TURBULENCE_SCALE_MAX,
                "turbulence intensity scale, 1 = MIL-F-8785C with W20 = mean speed"),
    WindSetting("onset_s", "s", 0.0, ONSET_MAX_S,
                "flight time (since arming) at which the mean wind starts; calm before",
                range_in_help=False),
)}

GUST_SETTINGS: dict[str, WindSetting] = {s.name: s for s in (
    WindSetting("peak_m_s", "m/s", 0.0, GUST_PEAK_MAX_M_S, "peak speed of the gust"),
    WindSetting("direction_to_deg", "deg", -DIRECTION_LIMIT_DEG, DIRECTION_LIMIT_DEG,
                "direction the gust blows TOWARD, deg from +x (east) toward +y (north)",
                range_in_help=False),
    WindSetting("direction_from_deg", "deg", -DIRECTION_LIMIT_DEG, DIRECTION_LIMIT_DEG,
                "compass direction the gust comes FROM, deg (0 = from north)",
                range_in_help=False),
    WindSetting("rise_s", "s", GUST_RISE_MIN_S, GUST_RISE_MAX_S, "rise time of the 1-cos"),
    WindSetting("hold_s", "s", 0.0, GUST_HOLD_MAX_S, "time the gust holds its peak"),
)}


def _setting(kind: str, name: str, where: str = "") -> WindSetting:
    table = {"wind": WIND_SETTINGS, "gust": GUST_SETTINGS}[kind]
    if name not in table:
        raise ValueError(f"{where}{name}: unknown {kind} setting (known: {', '.join(table)})")
    return table[name]


def check_setting(kind: str, name: str, value: float, where: str = "") -> float:
    """Check ``value`` of the ``kind`` ("wind" or "gust") setting ``name`` (the tables)."""
    return _setting(kind, name, where).check(value, where)


def setting_help(kind: str, name: str, extra: str = "") -> str:
    """The ``--help`` text of the ``kind`` ("wind" or "gust") setting ``name``
    (:meth:`WindSetting.help`): every command line describes a wind setting with this."""
    return _setting(kind, name).help(extra)
