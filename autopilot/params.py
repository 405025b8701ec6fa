"""The autopilot's MAVLink parameters: one table, one store.

Every parameter a user can tune live is here, in a deterministic order (the MAVLink
``param_index`` is the position in :attr:`ParamStore.names`):

1. every controller parameter of :data:`autopilot.control.params.CONTROL_PARAMS` (its order);
   writes go to the flight core's :class:`~autopilot.control.params.Gains`, and a change of the
   nominal model (``VEH_*``, ``PAY_*``, ``GRAVITY``) also calls ``FlightCore.sync_model()``;
2. the commander and failsafe parameters of :data:`COMMANDER_PARAMS` (PX4-like names), mapped
   onto the fields of :class:`~autopilot.commander.CommanderParams`;
3. the link parameters of :data:`LINK_PARAMS`, held by the store itself (read by the GCS link).

The store holds no copy of bound values: :meth:`ParamStore.get` reads the live gains /
commander fields, so there is one source of truth. Each parameter has a MAVLink type
(``MAV_PARAM_TYPE_INT32`` for integer parameters, ``MAV_PARAM_TYPE_REAL32`` otherwise), a
default, a range and a unit (SI, README "Conventions"). :meth:`ParamStore.set` refuses NaN, inf,
out-of-range, non-integer values of integer parameters and unknown names, leaving the value
unchanged. No MAVLink here: the wire encoding lives in :mod:`autopilot.gcs.parameters`.

Files (``--params FILE``): ``.toml`` files hold ``NAME = value`` pairs (top level or in a
``[params]`` table); any other file is plain text, one ``NAME value`` per line (``#`` comments,
blank lines; MAVProxy's ``.parm`` files are of this kind; QGC's 5-column ``.params`` lines
``sysid compid NAME value type`` are read too). A file is checked completely before anything
is applied; errors name the file, the line and the parameter.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

from qball_common.paramfile import read_param_file, write_param_file

from .commander import CommanderParams
from .control.params import CONTROL_PARAMS, Gains, ParamSpec

__all__ = [
    "MAV_PARAM_TYPE_INT32", "MAV_PARAM_TYPE_REAL32", "COMMANDER_PARAMS", "LINK_PARAMS",
    "ParamStore",
]

# MAV_PARAM_TYPE values (kept here so that this module has no MAVLink dependency)
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9

_CP = CommanderParams()  # the defaults of the commander parameters come from the dataclass

#: (spec, CommanderParams field) for every commander / failsafe parameter.
COMMANDER_PARAMS: tuple[tuple[ParamSpec, str], ...] = (
    (ParamSpec("MIS_TAKEOFF_ALT", _CP.takeoff_alt_m, 0.1, 50.0, "m",
               "takeoff altitude above home (NAV_TAKEOFF without altitude, TAKEOFF mode)"),
     "takeoff_alt_m"),
    (ParamSpec("RTL_RETURN_ALT", _CP.rtl_alt_m, 0.2, 50.0, "m",
               "RTL: climb to at least this height above home before flying home"),
     "rtl_alt_m"),
    (ParamSpec("MPC_XY_VEL_MAX", _CP.xy_speed_m_s, 0.05, 10.0, "m/s",
               "horizontal speed limit of the setpoint shaper (and of DO_CHANGE_SPEED ground speeds)"),
     "xy_speed_m_s"),
    (ParamSpec("MPC_Z_VEL_MAX_UP", _CP.climb_speed_m_s, 0.05, 5.0, "m/s",
               "vertical speed limit of the setpoint shaper (climb; also descents outside LAND)"),
     "climb_speed_m_s"),
    (ParamSpec("MPC_LAND_SPEED", _CP.land_speed_m_s, 0.05, 3.0, "m/s",
               "descent speed in LAND (and the limit of DO_CHANGE_SPEED descent speeds)"),
     "land_speed_m_s"),
    (ParamSpec("MPC_SHAPER_BW", _CP.shaper_bandwidth_rad_s, 0.2, 20.0, "rad/s",
               "bandwidth of the third-order setpoint shaper (triple pole)"),
     "shaper_bandwidth_rad_s"),
    (ParamSpec("COM_ARM_TILT", _CP.max_tilt_arm_rad, 0.0, 1.0, "rad",
               "preflight check: arming refused above this roll/pitch"),
     "max_tilt_arm_rad"),
    (ParamSpec("NAV_GCS_ACT", _CP.gcs_loss_action, 0, 3, "",
               "GCS loss failsafe action: 0 none, 1 hold, 2 RTL, 3 land (default); only after "
               "a ground station was heard", True),
     "gcs_loss_action"),
    (ParamSpec("GF_MAX_HOR_DIST", _CP.fence_radius_m, 0.5, 1000.0, "m",
               "geofence: horizontal distance from home (offboard, reposition, missions)"),
     "fence_radius_m"),
    (ParamSpec("GF_MAX_VER_DIST", _CP.fence_alt_m, 0.5, 50.0, "m",
               "geofence: height above home (offboard, reposition, takeoff, missions)"),
     "fence_alt_m"),
    (ParamSpec("COM_POS_LOSS_T", _CP.sensor_loss_timeout_s, 0.05, 10.0, "s",
               "position estimate (motion capture) loss: land on dead reckoning after this"),
     "sensor_loss_timeout_s"),
    (ParamSpec("COM_POS_CUT_T", _CP.sensor_loss_cut_s, 0.1, 60.0, "s",
               "position estimate loss: motors cut after this"),
     "sensor_loss_cut_s"),
    (ParamSpec("COM_DISARM_LAND", _CP.landed_disarm_s, 0.1, 30.0, "s",
               "disarm this long after touchdown (a landing, or sent to the ground)"),
     "landed_disarm_s"),
    (ParamSpec("COM_DISARM_PRFLT", _CP.preflight_disarm_s, 0.0, 300.0, "s",
               "disarm when armed this long without taking off; 0 = never (PX4: 10)"),
     "preflight_disarm_s"),
    (ParamSpec("FD_FAIL_R", _CP.fail_roll_deg, 60, 180, "deg",
               "attitude failure: roll beyond this for FD_FAIL_R_TTRI cuts the motors, in the "
               "air too; 180 = off", True),
     "fail_roll_deg"),
    (ParamSpec("FD_FAIL_P", _CP.fail_pitch_deg, 60, 180, "deg",
               "attitude failure: pitch beyond this for FD_FAIL_P_TTRI cuts the motors, in the "
               "air too; 180 = off (a pitch is at most 90)", True),
     "fail_pitch_deg"),
    (ParamSpec("FD_FAIL_R_TTRI", _CP.fail_roll_trigger_s, 0.02, 5.0, "s",
               "attitude failure: how long the roll must stay beyond FD_FAIL_R"),
     "fail_roll_trigger_s"),
    (ParamSpec("FD_FAIL_P_TTRI", _CP.fail_pitch_trigger_s, 0.02, 5.0, "s",
               "attitude failure: how long the pitch must stay beyond FD_FAIL_P"),
     "fail_pitch_trigger_s"),
)

#: Parameters held by the store itself (the GCS link reads them).
LINK_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("COM_GCS_TIMEOUT", 5.0, 0.5, 600.0, "s",
              "GCS loss: no HEARTBEAT from a ground station for this long (wall clock)"),
    ParamSpec("SIM_BAT_DRAIN", 60.0, 0.0, 86400.0, "s",
              "simulated battery (autopilot/battery.py): sim time armed from full to empty; "
              "0 = never drains; full again when disarmed"),
    ParamSpec("SIM_BAT_MIN_PCT", 50.0, 0.0, 100.0, "%",
              "simulated battery: the charge stops falling at this"),
    ParamSpec("BAT1_N_CELLS", 3, 1, 14, "", "simulated battery: LiPo cells in series", True),
)

_GAIN, _COMMANDER, _LOCAL = 0, 1, 2
_MODEL_PREFIXES = ("VEH_", "PAY_")


@dataclass(frozen=True)
class _Entry:
    spec: ParamSpec
    kind: int
    field: str = ""


Listener = Callable[[str, float], None]


class ParamStore:
    """All MAVLink parameters of one autopilot, bound to its flight core and commander.

    ``core`` is the :class:`~autopilot.core.FlightCore` (its ``gains`` receive the controller
    parameters; ``None``: a private :class:`Gains`). ``commander`` is the
    :class:`~autopilot.commander.Commander` (its current ``params`` are used, so replacing
    ``commander.params`` keeps the binding) or a :class:`CommanderParams` instance
    (``None``: a private one).
    """

    def __init__(self, core=None, commander=None):
        self._core = core
        self._gains: Gains = core.gains if core is not None else Gains()
        if commander is None:
            commander = CommanderParams()
        if not isinstance(commander, CommanderParams) and \
                not isinstance(getattr(commander, "params", None), CommanderParams):
            raise TypeError(f"commander must be a Commander or CommanderParams, got {commander!r}")
        self._commander = commander
        entries = [_Entry(s, _GAIN) for s in CONTROL_PARAMS]
        entries += [_Entry(s, _COMMANDER, f) for s, f in COMMANDER_PARAMS]
        entries += [_Entry(s, _LOCAL) for s in LINK_PARAMS]
        self._entries: tuple[_Entry, ...] = tuple(entries)
        self._index: dict[str, int] = {}
        for i, e in enumerate(self._entries):
            name = e.spec.name
            if len(name) > 16 or name in self._index:
                raise ValueError(f"parameter table: bad or duplicate name {name!r}")
            self._index[name] = i
        self._local: dict[str, float] = {s.name: float(s.default) for s in LINK_PARAMS}
        self._listeners: list[Listener] = []

    @property
    def _cp(self) -> CommanderParams:
        c = self._commander
        return c if isinstance(c, CommanderParams) else c.params

    # ------------------------------------------------------------------------- table
    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def __iter__(self) -> Iterator[str]:
        return iter(self.names)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(e.spec.name for e in self._entries)

    def index(self, name: str) -> int:
        """MAVLink ``param_index`` of ``name`` (KeyError if unknown)."""
        return self._index[name]

    def name_at(self, index: int) -> str:
        return self._entries[index].spec.name

    def spec(self, name: str) -> ParamSpec:
        return self._entries[self._index[name]].spec

    def param_type(self, name: str) -> int:
        """``MAV_PARAM_TYPE_INT32`` for integer parameters, else ``MAV_PARAM_TYPE_REAL32``."""
        return MAV_PARAM_TYPE_INT32 if self.spec(name).integer else MAV_PARAM_TYPE_REAL32

    # ------------------------------------------------------------------------ values
    def get(self, name: str) -> float:
        e = self._entries[self._index[name]]
        if e.kind == _GAIN:
            return self._gains.get(name)
        if e.kind == _COMMANDER:
            return float(getattr(self._cp, e.field))
        return self._local[name]

    def values(self) -> dict[str, float]:
        return {e.spec.name: self.get(e.spec.name) for e in self._entries}

    def check(self, name: str, value) -> tuple[bool, str, float]:
        """Validate without applying: ``(ok, message, value as float)``."""
        i = self._index.get(name)
        if i is None:
            return False, f"unknown parameter {name!r}", math.nan
        spec = self._entries[i].spec
        if isinstance(value, str):
            return False, f"{name} must be a number, got {value!r}", math.nan
        try:
            v = float(value)
        except (TypeError, ValueError):
            return False, f"{name} must be a number, got {value!r}", math.nan
        if not math.isfinite(v):
            return False, f"{name} must be finite, got {v}", v
        if not spec.min <= v <= spec.max:
            unit = f" {spec.unit}" if spec.unit else ""
            return False, f"{name} must be in [{spec.min:g}, {spec.max:g}]{unit}, got {v:g}", v
        if spec.integer and v != int(v):
            return False, f"{name} must be an integer, got {v:g}", v
        return True, "", v

    def set(self, name: str, value) -> tuple[bool, str]:
        """Set one parameter. Returns ``(ok, message)``; when refused the value is unchanged."""
        ok, msg, v = self.check(name, value)
        if not ok:
            return False, msg
        e = self._entries[self._index[name]]
        if e.kind == _GAIN:
            self._gains.set(name, v)
            if self._core is not None and (name.startswith(_MODEL_PREFIXES) or name == "GRAVITY"):
                self._core.sync_model()
        elif e.kind == _COMMANDER:
            setattr(self._cp, e.field, int(v) if e.spec.integer else v)
        else:
            self._local[name] = v
        for fn in list(self._listeners):
            fn(name, v)
        return True, f"{name} = {_format(v, e.spec.integer)}"

    def reset(self, name: str) -> tuple[bool, str]:
        """Back to the table default."""
        if name not in self._index:
            return False, f"unknown parameter {name!r}"
        return self.set(name, self.spec(name).default)

    def subscribe(self, fn: Listener) -> None:
        """``fn(name, value)`` after every successful :meth:`set` (also from files)."""
        self._listeners.append(fn)

    def unsubscribe(self, fn: Listener) -> None:
        if fn in self._listeners:
            self._listeners.remove(fn)

    # ------------------------------------------------------------------------- files
    def load(self, path: str | Path) -> list[str]:
        """Apply a parameter file (TOML or plain ``NAME value``); returns the names set.
        Raises ValueError naming the file, line and parameter; nothing is applied then."""
        path = Path(path)
        pairs = read_param_file(path)
        checked = []
        for where, name, value in pairs:
            ok, msg, v = self.check(name, value)
            if not ok:
                raise ValueError(f"{where}: {msg}")
            checked.append((name, v))
        for name, v in checked:
            ok, msg = self.set(name, v)
            assert ok, msg
        return [name for name, _ in checked]

    def save(self, path: str | Path) -> None:
        """Write every parameter: TOML for ``.toml`` files, plain ``NAME value`` otherwise."""
        write_param_file(path, [(e.spec.name, _format(self.get(e.spec.name), e.spec.integer),
                                 e.spec.unit) for e in self._entries],
                         "qball autopilot parameters (MAVLink names, SI units)")


def _format(v: float, integer: bool) -> str:
    return str(int(v)) if integer else repr(float(v))
