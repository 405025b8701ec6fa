"""The zenoh payload schemas: names, record layouts, and their encoders and decoders, for the
producers (the simulator's and the autopilot's bus edges) and every reader (the ground
station's monitor and bus commands), so that a reader needs neither the simulator nor the
autopilot. Keys, schemas and settings: ``docs/ZENOH.md``.

* the simulator's: ``qball.truth/1`` (binary batch of :data:`TRUTH_FIELDS` records),
  ``qball.wind/1`` (JSON), the commands ``qball.cmd.wind/1`` and ``qball.cmd.gust/1`` (JSON,
  validated by :func:`parse_command`; directions as ``direction_to_deg``, the direction the air
  moves TOWARD, :mod:`qball_common.wind`) and their acks ``qball.ack/1``;
* the autopilot's: ``qball.autopilot.ctrl/3`` (binary batch of :data:`CTRL_FIELDS` records)
  and ``qball.autopilot.status/1`` (JSON).

The binary batch itself is :func:`qball_common.bus.encode_batch` / ``decode_batch``.
"""
from __future__ import annotations

import json
import math

from qball_common.bus import decode_batch
from qball_common.wind import GUST_TIME_MAX_S

# --- the simulator's payloads ----------------------------------------------------------------
SCHEMA_TRUTH = "qball.truth/1"
SCHEMA_WIND = "qball.wind/1"
SCHEMA_CMD_WIND = "qball.cmd.wind/1"
SCHEMA_CMD_GUST = "qball.cmd.gust/1"
SCHEMA_ACK = "qball.ack/1"

#: (name, number of float64 values) of one ``qball.truth/1`` record, in wire order.
TRUTH_FIELDS: tuple[tuple[str, int], ...] = (
    ("t_s", 1),                   # sim time, s
    ("pos_enu_m", 3),             # vehicle reference point, world ENU
    ("vel_enu_m_s", 3),
    ("accel_enu_m_s2", 3),        # kinematic acceleration (gravity not included)
    ("quat_wxyz", 4),             # body FLU -> world ENU, scalar first
    ("omega_flu_rad_s", 3),       # body rates
    ("thrust_n", 4),              # rotors 1..4 (README rotor numbering)
    ("payload_pos_enu_m", 3),
    ("payload_vel_enu_m_s", 3),
    ("alpha_rad", 1),             # swing angles (README "Conventions")
    ("beta_rad", 1),
    ("swing_rad", 1),             # total rope angle from the vertical
    ("rope_tension_n", 1),
    ("wind_enu_m_s", 3),          # air velocity at the vehicle (mean + turbulence + gusts)
    ("mean_wind_enu_m_s", 3),
    ("flags", 1),                 # bit 0 rope taut, 1 vehicle on ground, 2 payload on ground
)
TRUTH_SLICES: dict[str, slice] = {}
_o = 0
for _name, _n in TRUTH_FIELDS:
    TRUTH_SLICES[_name] = slice(_o, _o + _n)
    _o += _n
TRUTH_WIDTH = _o
del _o, _name, _n
FLAG_ROPE_TAUT = 1
FLAG_ON_GROUND = 2
FLAG_PAYLOAD_ON_GROUND = 4

WIND_COMMAND_KEYS = ("mean_speed_m_s", "direction_to_deg", "turbulence_scale", "onset_s")
GUST_COMMAND_KEYS = ("peak_m_s", "direction_to_deg", "rise_s", "hold_s", "delay_s",
                     "flight_time_s", "start_s")
GUST_DEFAULTS = {"rise_s": 0.5, "hold_s": 1.0}
#: the longest command ``id`` accepted (and echoed in an ack)
ID_MAX_CHARS = 64


def decode_truth(payload: bytes) -> list[dict]:
    """The records of a ``qball.truth/1`` payload as dicts (arrays for the vector fields)."""
    rec = decode_batch(payload, SCHEMA_TRUTH)
    if rec.shape[1] < TRUTH_WIDTH:
        raise ValueError(f"{SCHEMA_TRUTH} records need {TRUTH_WIDTH} values, got {rec.shape[1]}")
    out = []
    for row in rec:
        d = {}
        for name, n in TRUTH_FIELDS:
            s = TRUTH_SLICES[name]
            d[name] = float(row[s.start]) if n == 1 else row[s].copy()
        d["flags"] = int(d["flags"])
        out.append(d)
    return out


def parse_command(kind: str, payload: bytes) -> dict:
    """Validate a command payload (``kind`` = "wind" or "gust", the last key chunk). Returns
    ``{"kind", "id", "args"}``; ValueError names what is wrong. Ranges are checked by the
    simulator when the command is applied."""
    try:
        msg = json.loads(bytes(payload).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"command is not JSON: {exc}") from None
    except RecursionError:
        raise ValueError("command is not JSON: nested too deeply") from None
    if not isinstance(msg, dict):
        raise ValueError("command must be a JSON object")
    cid = msg.get("id")
    if cid is not None and (not isinstance(cid, str) or len(cid) > ID_MAX_CHARS):
        raise ValueError(f"id must be a string of at most {ID_MAX_CHARS} characters")
    schemas = {"wind": (SCHEMA_CMD_WIND, WIND_COMMAND_KEYS),
               "gust": (SCHEMA_CMD_GUST, GUST_COMMAND_KEYS)}
    if kind not in schemas:
        raise ValueError(f"unknown command key .../cmd/{kind} (known: wind, gust)")
    schema, keys = schemas[kind]
    if msg.get("schema") != schema:
        raise ValueError(f"schema must be {schema!r}, got {msg.get('schema')!r}")
    args = {}
    for k, v in msg.items():
        if k in ("schema", "id"):
            continue
        if k not in keys:
            raise ValueError(f"{schema}: unknown field {k!r} (known: {', '.join(keys)})")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{schema}: {k} must be a finite number, got {v!r}")
        args[k] = float(v)
    if kind == "wind" and not args:
        raise ValueError(f"{schema}: give at least one of {', '.join(WIND_COMMAND_KEYS)}")
    if kind == "gust":
        for k in ("peak_m_s", "direction_to_deg"):
            if k not in args:
                raise ValueError(f"{schema}: {k} is required")
        when = [k for k in ("delay_s", "flight_time_s", "start_s") if k in args]
        if len(when) > 1:
            raise ValueError(f"{schema}: give one of delay_s, flight_time_s, start_s, not "
                             f"{' and '.join(when)}")
        for k in ("delay_s", "flight_time_s"):
            if not 0.0 <= args.get(k, 0.0) <= GUST_TIME_MAX_S:
                raise ValueError(f"{schema}: {k} must be in [0, {GUST_TIME_MAX_S:g}] s, "
                                 f"got {args[k]}")
        for k, v in GUST_DEFAULTS.items():
            args.setdefault(k, v)
    return {"kind": kind, "id": cid, "args": args}


# --- the autopilot's payloads ----------------------------------------------------------------

SCHEMA_CTRL = "qball.autopilot.ctrl/3"
SCHEMA_STATUS = "qball.autopilot.status/1"

#: (name, number of float64 values) of one ``qball.autopilot.ctrl/3`` record, in wire order.
CTRL_FIELDS: tuple[tuple[str, int], ...] = (
    ("t_s", 1),                       # sim time of the control step, s
    ("pos_err_enu_m", 3),             # D_ERR: r_d - r
    ("dhat_pos_m_s2", 3),             # D_DHAT: disturbance estimates x, y, z
    ("dhat_att_rad_s2", 3),           # D_DHAT: roll, pitch, yaw
    ("rbf_weight_norm", 6),           # D_WNORM: |W| per network (x, y, z, roll, pitch, yaw)
    ("saturated", 1),                 # D_SAT: 1 while a motor / tilt / acceleration limit acts
    ("euler_setpoint_rpy_rad", 3),    # D_EUL_D
    ("thrust_n", 1),                  # D_THRUST: collective thrust command
    ("torque_flu_n_m", 3),            # D_TAU: body torque command
    ("swing_acc_xy_m_s2", 2),         # D_SWING_ACC: swing feedback acceleration x, y
    ("payload_mass_rope_len", 2),     # D_PAY: payload mass (kg) and rope length (m) used
    ("motor_pwm_norm", 4),            # u1..u4 in [0, 1]
    ("est_pos_enu_m", 3),             # E: the estimate the cascade used
    ("est_vel_enu_m_s", 3),
    ("est_euler_rpy_rad", 3),
    ("est_omega_flu_rad_s", 3),
    ("est_alpha_rad", 1),
    ("est_beta_rad", 1),
    ("est_alpha_rate_rad_s", 1),
    ("est_beta_rate_rad_s", 1),
    ("est_rope_taut", 1),
    ("est_acc_enu_m_s2", 3),          # E_ACC: the measured acceleration (z disturbance observer)
    ("est_rope_state", 1),            # E_ROPE: 0 payload on the ground, 1 taut, 2 slack
    ("est_payload_mass_kg", 1),       # E_PAY_M: identified (PAY_EST 1) or the parameter
    ("est_rope_length_m", 1),         # E_PAY_L
    ("flags", 1),                     # bit 0 armed, bit 1 estimate valid
)
CTRL_SLICES: dict[str, slice] = {}
_o = 0
for _name, _n in CTRL_FIELDS:
    CTRL_SLICES[_name] = slice(_o, _o + _n)
    _o += _n
CTRL_WIDTH = _o
del _o, _name, _n
FLAG_ARMED = 1
FLAG_EST_OK = 2


def decode_ctrl(payload: bytes) -> list[dict]:
    """The records of a ``qball.autopilot.ctrl/3`` payload as dicts."""
    rec = decode_batch(payload, SCHEMA_CTRL)
    if rec.shape[1] < CTRL_WIDTH:
        raise ValueError(f"{SCHEMA_CTRL} records need {CTRL_WIDTH} values, got {rec.shape[1]}")
    out = []
    for row in rec:
        d = {}
        for name, n in CTRL_FIELDS:
            s = CTRL_SLICES[name]
            d[name] = float(row[s.start]) if n == 1 else row[s].copy()
        d["flags"] = int(d["flags"])
        out.append(d)
    return out
