"""Simulator configuration: typed, validated, loaded from TOML.

Every physical parameter of the simulator lives here as a field of a frozen dataclass with its
unit in the name and its valid range in the field metadata. Defaults are the QBall2 of the
paper's Table 1 and the wind/drag/sensor defaults of docs/MODEL.md §2.4-2.6.

A TOML file mirrors the dataclass tree (``[vehicle]``, ``[payload]``, ``[wind]``,
``[[wind.gusts]]``, ``[sensors]``, ``[sim]``, ``[initial]``); any key that is left out keeps its
default. Unknown keys, wrong types, NaN/inf and out-of-range values stop with a
:class:`ConfigError` that names the field, e.g. ``payload.rope_length_m must be > 0, got -1.0``.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_type_hints

from qball_common import shipped
from qball_common.wind import (DIRECTION_LIMIT_DEG, GUST_HOLD_MAX_S, GUST_PEAK_MAX_M_S,
                               GUST_RISE_MAX_S, GUST_RISE_MIN_S, MEAN_SPEED_MAX_M_S)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


class ConfigError(ValueError):
    """An invalid configuration value; the message names the field."""


def _f(default, *, gt=None, ge=None, le=None, lt=None, doc=""):
    return field(default=default, metadata={"gt": gt, "ge": ge, "le": le, "lt": lt, "doc": doc})


@dataclass(frozen=True)
class VehicleParams:
    """QBall2 airframe and motors (paper Table 1, eq. 19/21)."""
    mass_kg: float = _f(1.80, gt=0.0, doc="vehicle mass M")
    arm_length_m: float = _f(0.20, gt=0.0, doc="rotor arm length l")
    inertia_xx_kg_m2: float = _f(0.03, gt=0.0)
    inertia_yy_kg_m2: float = _f(0.03, gt=0.0)
    inertia_zz_kg_m2: float = _f(0.04, gt=0.0)
    max_thrust_n: float = _f(8.80, gt=0.0, doc="Mt: thrust of one rotor at u = 1")
    max_yaw_torque_n_m: float = _f(0.40, ge=0.0, doc="My: reaction torque of one rotor at u = 1")
    motor_bandwidth_rad_s: float = _f(15.0, gt=0.0, doc="w of eq. (19)")
    drag_area_horizontal_m2: float = _f(0.08, ge=0.0, doc="CdA along body x/y")
    drag_area_vertical_m2: float = _f(0.12, ge=0.0, doc="CdA along body z (rotor discs)")


@dataclass(frozen=True)
class PayloadParams:
    """Point-mass payload on a rigid rope that can go slack."""
    attached: bool = True
    mass_kg: float = _f(0.20, gt=0.0, doc="payload mass m")
    rope_length_m: float = _f(0.40, gt=0.0, doc="rope length L")
    drag_area_m2: float = _f(0.005, ge=0.0)


@dataclass(frozen=True)
class EnvironmentParams:
    gravity_m_s2: float = _f(9.81, gt=0.0)
    air_density_kg_m3: float = _f(1.225, ge=0.0)
    ground: bool = True
    # Coulomb friction of the ground on the vehicle and the payload (dimensionless). A resting
    # body stays exactly where it is while the horizontal force on it is at most
    # static * N (N: its normal force; 0.5 holds the 1.8 kg QBall2 against 8.8 N, the drag of
    # a 13.4 m/s wind); beyond that it slides against kinetic * N. Dry contacts have kinetic
    # friction below static, typically 0.7-0.9 of it.
    ground_friction_static: float = _f(0.5, ge=0.0, le=2.0,
                                       doc="static friction coefficient mu_s")
    ground_friction_kinetic: float = _f(0.4, ge=0.0, le=2.0,
                                        doc="kinetic (sliding) friction coefficient mu_k <= mu_s")
    ground_level_stiffness_n_m_rad: float = _f(20.0, ge=0.0)
    ground_level_damping_n_m_s_rad: float = _f(1.5, ge=0.0)
    # magnetic field, world ENU, gauss (default: mid-latitude Europe, inclination ~63 deg)
    mag_east_gauss: float = _f(0.0)
    mag_north_gauss: float = _f(0.21)
    mag_up_gauss: float = _f(-0.43)
    sea_level_pressure_hpa: float = _f(1013.25, gt=0.0)
    ground_altitude_amsl_m: float = _f(488.0, ge=-500.0, le=9000.0)
    temperature_c: float = _f(15.0, ge=-60.0, le=60.0)


@dataclass(frozen=True)
class GustParams:
    """A discrete 1-cos gust scheduled in sim time."""
    start_s: float = _f(20.0, ge=0.0)
    peak_m_s: float = _f(3.0, ge=0.0, le=GUST_PEAK_MAX_M_S)
    direction_to_deg: float = _f(90.0, ge=-360.0, le=360.0,
                                 doc="direction the gust blows toward, from +x toward +y")
    rise_s: float = _f(0.5, ge=GUST_RISE_MIN_S, le=GUST_RISE_MAX_S)
    hold_s: float = _f(1.0, ge=0.0, le=GUST_HOLD_MAX_S)


@dataclass(frozen=True)
class WindParams:
    """Mean wind with slow speed/direction variation + Dryden turbulence + gusts (MODEL 2.5)."""
    mean_speed_m_s: float = _f(0.0, ge=0.0, le=MEAN_SPEED_MAX_M_S)
    direction_to_deg: float = _f(30.0, ge=-360.0, le=360.0,
                                 doc="direction the wind blows toward, from +x toward +y")
    speed_variation: float = _f(0.1, ge=0.0, le=1.0, doc="relative amplitude")
    speed_period_s: float = _f(12.0, ge=0.0)
    direction_variation_deg: float = _f(20.0, ge=0.0, le=180.0)
    direction_period_s: float = _f(30.0, ge=0.0)
    onset_s: float = _f(15.0, ge=0.0,
                        doc="start of the mean wind: flight time (s since arming) in qball-sitl, "
                            "which keeps the air calm until the first arming; sim time for a "
                            "headless Simulator (whose flights start at t = 0)")
    ramp_s: float = _f(0.5, ge=0.0)
    turbulence: bool = True
    turbulence_scale: float = _f(1.0, ge=0.0, le=10.0,
                                 doc="1 = MIL-F-8785C intensity with W20 = mean speed")
    turbulence_altitude_m: float = _f(0.5, gt=0.0,
                                      doc="altitude for the MIL scales (clamped to >= 10 ft)")
    gusts: tuple[GustParams, ...] = ()


@dataclass(frozen=True)
class SensorParams:
    """IMU, magnetometer, barometer and motion capture (OptiTrack-like) noise models."""
    accel_noise_m_s2: float = _f(0.03, ge=0.0, doc="white noise per sample, 1 sigma")
    accel_bias_m_s2: float = _f(0.02, ge=0.0, doc="initial bias, 1 sigma")
    accel_bias_walk_m_s2_sqrt_s: float = _f(1e-4, ge=0.0)
    gyro_noise_rad_s: float = _f(0.003, ge=0.0)
    gyro_bias_rad_s: float = _f(0.002, ge=0.0)
    gyro_bias_walk_rad_s_sqrt_s: float = _f(2e-5, ge=0.0)
    mag_noise_gauss: float = _f(0.003, ge=0.0)
    baro_noise_hpa: float = _f(0.01, ge=0.0)
    mocap_rate_hz: float = _f(100.0, gt=0.0, le=1000.0)
    mocap_latency_s: float = _f(0.005, ge=0.0, le=0.1)
    mocap_pos_noise_m: float = _f(0.0003, ge=0.0)
    mocap_att_noise_rad: float = _f(0.001, ge=0.0)
    payload_pos_noise_m: float = _f(0.0005, ge=0.0, doc="payload marker position noise")


@dataclass(frozen=True)
class SimParams:
    physics_rate_hz: float = _f(1000.0, ge=50.0, le=100000.0)
    seed: int = _f(0, ge=0, le=2 ** 63 - 1, doc="turbulence and noise seed (as --seed)")
    vehicle_fixed: bool = False  # test stand: vehicle pose held, payload free


@dataclass(frozen=True)
class InitialParams:
    #: where the vehicle starts, m ENU about the world origin: |x|, |y| at most
    #: INITIAL_HORIZONTAL_MAX_M, z in [0, INITIAL_ALT_MAX_M] (0: on the ground)
    position_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = _f(0.0)
    payload: str = _f("ground", doc="'ground' (resting below the vehicle) or 'hanging'")


@dataclass(frozen=True)
class SimConfig:
    vehicle: VehicleParams = VehicleParams()
    payload: PayloadParams = PayloadParams()
    environment: EnvironmentParams = EnvironmentParams()
    wind: WindParams = WindParams()
    sensors: SensorParams = SensorParams()
    sim: SimParams = SimParams()
    initial: InitialParams = InitialParams()

    @property
    def dt_s(self) -> float:
        return 1.0 / self.sim.physics_rate_hz

    def replace(self, **sections: dict[str, Any]) -> "SimConfig":
        """A copy with some fields changed: ``cfg.replace(wind={"mean_speed_m_s": 6.7})``.
        Values are validated like a TOML file (a direction as ``direction_to_deg`` or as the
        compass ``direction_from_deg``, which replaces the copied ``direction_to_deg``)."""
        data = to_dict(self)
        for sec, values in sections.items():
            if sec not in data:
                raise ConfigError(f"unknown section {sec!r}")
            if isinstance(values, dict):
                if "direction_from_deg" in values and "direction_to_deg" not in values:
                    data[sec].pop("direction_to_deg", None)  # the new direction, either way
                data[sec].update(values)
            else:
                data[sec] = values
        return from_dict(data)


# --- generic validated construction --------------------------------------------------------


def _check_number(name: str, value: Any, meta: dict, want_int: bool) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        kind = "an integer" if want_int else "a number"
        raise ConfigError(f"{name} must be {kind}, got {value!r}")
    if want_int and not isinstance(value, int):
        raise ConfigError(f"{name} must be an integer, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{name} must be finite, got {value!r}")
    for key, op, text in (("gt", float.__gt__, ">"), ("ge", float.__ge__, ">="),
                          ("lt", float.__lt__, "<"), ("le", float.__le__, "<=")):
        bound = meta.get(key)
        if bound is not None and not op(float(value), float(bound)):
            raise ConfigError(f"{name} must be {text} {bound}, got {value!r}")
    return int(value) if want_int else float(value)


@functools.lru_cache(maxsize=None)
def _fields_and_hints(cls) -> tuple[dict, dict]:
    """The fields of a config dataclass by name, and their resolved types: resolving the
    (string) annotations compiles each one, three quarters of a config's construction, and
    they never change."""
    return {f.name: f for f in dataclasses.fields(cls)}, get_type_hints(cls)


def _build(cls, data: Any, prefix: str):
    if not isinstance(data, dict):
        where = prefix.rstrip(".")
        raise ConfigError(f"{where} must be a table ([{where}]), got {data!r}" if where else
                          f"config must be a table, got {data!r}")
    known, hints = _fields_and_hints(cls)
    for key in data:
        if key not in known:
            names = list(known)
            if "direction_to_deg" in names:  # its compass form is taken too (_compass_directions)
                names.insert(names.index("direction_to_deg") + 1, "direction_from_deg")
            raise ConfigError(f"{prefix}{key}: unknown key (known: {', '.join(names)})")
    kwargs = {}
    for name, f in known.items():
        if name not in data:
            continue
        value = data[name]
        full = prefix + name
        tp = hints[name]
        if dataclasses.is_dataclass(tp):
            kwargs[name] = _build(tp, value, full + ".")
        elif tp is bool:
            if not isinstance(value, bool):
                raise ConfigError(f"{full} must be true or false, got {value!r}")
            kwargs[name] = value
        elif tp is str:
            if not isinstance(value, str):
                raise ConfigError(f"{full} must be a string, got {value!r}")
            kwargs[name] = value
        elif tp in (float, int):
            kwargs[name] = _check_number(full, value, f.metadata, tp is int)
        elif getattr(tp, "__origin__", None) is tuple:
            args = tp.__args__
            if not isinstance(value, (list, tuple)):
                raise ConfigError(f"{full} must be an array, got {value!r}")
            if len(args) == 2 and args[1] is Ellipsis:
                item_tp = args[0]
                items = []
                for i, v in enumerate(value):
                    if dataclasses.is_dataclass(item_tp):
                        items.append(_build(item_tp, v, f"{full}[{i}]."))
                    else:
                        items.append(_check_number(f"{full}[{i}]", v, {}, item_tp is int))
                kwargs[name] = tuple(items)
            else:
                if len(value) != len(args):
                    raise ConfigError(f"{full} must have {len(args)} entries, got {len(value)}")
                kwargs[name] = tuple(_check_number(f"{full}[{i}]", v, {}, a is int)
                                     for i, (v, a) in enumerate(zip(value, args)))
        else:  # pragma: no cover - a field type this loader does not know
            raise TypeError(f"unsupported config field type {tp} for {full}")
    obj = cls(**kwargs)
    _validate_cross(obj, prefix)
    return obj


#: the start position's bounds, m: the world the motion capture and the HIL frames describe
#: (positions travel as float32 and int32 mm), and no start below the ground (z = 0)
INITIAL_HORIZONTAL_MAX_M = 10_000.0
INITIAL_ALT_MAX_M = 1_000.0


def _validate_cross(obj, prefix: str) -> None:
    if isinstance(obj, InitialParams):
        if obj.payload not in ("ground", "hanging"):
            raise ConfigError(f"{prefix}payload must be 'ground' or 'hanging', got {obj.payload!r}")
        x, y, z = obj.position_enu_m
        if max(abs(x), abs(y)) > INITIAL_HORIZONTAL_MAX_M or not 0.0 <= z <= INITIAL_ALT_MAX_M:
            raise ConfigError(
                f"{prefix}position_enu_m must have |x|, |y| <= {INITIAL_HORIZONTAL_MAX_M:g} m "
                f"and 0 <= z <= {INITIAL_ALT_MAX_M:g} m (z = 0: on the ground), got "
                f"{list(obj.position_enu_m)!r}")
    if (isinstance(obj, EnvironmentParams)
            and obj.ground_friction_kinetic > obj.ground_friction_static):
        raise ConfigError(
            f"{prefix}ground_friction_kinetic must be <= ground_friction_static = "
            f"{obj.ground_friction_static}, got {obj.ground_friction_kinetic!r}")
    if isinstance(obj, WindParams) and len(obj.gusts) > 16:
        raise ConfigError(f"{prefix}gusts: at most 16 gusts, got {len(obj.gusts)}")


def build_section(cls, data: dict, prefix: str):
    """Validate ``data`` into the config dataclass ``cls`` (``prefix`` names it in errors)."""
    return _build(cls, data, prefix)


def _compass_directions(data: dict) -> dict:
    """Accept ``direction_from_deg`` (the compass direction the wind comes FROM, as MAVLink's
    SIM_WIND_DIR and ``qball-gcs wind --dir``) wherever ``direction_to_deg`` is a field: in
    ``[wind]`` and in each ``[[wind.gusts]]``."""
    from qball_common.frames import direction_to_deg_from_compass_from

    def convert(section: dict, where: str) -> dict:
        if not isinstance(section, dict) or "direction_from_deg" not in section:
            return section
        out = dict(section)
        v = out.pop("direction_from_deg")
        if "direction_to_deg" in out:
            raise ConfigError(f"{where}direction_from_deg: give direction_from_deg (compass, "
                              f"where the wind comes from) or direction_to_deg, not both")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                math.isfinite(v) and -DIRECTION_LIMIT_DEG <= v <= DIRECTION_LIMIT_DEG):
            raise ConfigError(f"{where}direction_from_deg: expected a number in [-360, 360] "
                              f"deg (compass, 0 = from north, 90 = from east), got {v!r}")
        out["direction_to_deg"] = direction_to_deg_from_compass_from(float(v))
        return out

    wind = data.get("wind")
    if not isinstance(wind, dict):
        return data
    wind = convert(wind, "wind.")
    gusts = wind.get("gusts")
    if isinstance(gusts, list):
        wind = dict(wind, gusts=[convert(g, f"wind.gusts[{i}].") for i, g in enumerate(gusts)])
    return dict(data, wind=wind)


def from_dict(data: dict) -> SimConfig:
    """Build a validated :class:`SimConfig` from nested dicts (e.g. parsed TOML; directions as
    ``direction_to_deg`` or as the compass ``direction_from_deg``)."""
    return _build(SimConfig, _compass_directions(data), "")


def to_dict(cfg) -> dict:
    """Nested plain dicts (tuples of dataclasses become lists of dicts)."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif isinstance(v, tuple) and v and dataclasses.is_dataclass(v[0]):
            out[f.name] = [to_dict(x) for x in v]
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out


def load_config(path: str | Path | None) -> SimConfig:
    """Load a TOML file (``None``: all defaults), or a shipped configuration by name
    (``"paper_strong"``, :mod:`qball_common.shipped`) when no file has that name. Raises
    :class:`ConfigError` naming the file and the field on any problem."""
    if path is None:
        return SimConfig()
    try:
        p = shipped.resolve(path, "configs")
    except FileNotFoundError as exc:
        raise ConfigError(f"cannot read {exc}") from None
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: not UTF-8 text ({exc.reason} at byte "
                          f"{exc.start})") from None
    except RecursionError:
        raise ConfigError(f"{p}: not valid TOML: nested too deeply") from None
    try:
        return from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from None
