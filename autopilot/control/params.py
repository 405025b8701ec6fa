"""Controller parameters: every gain, limit and network setting with unit, default and range.

``CONTROL_PARAMS`` is the single table; :class:`Gains` packs it into the flat float64 array the
compiled control laws read (index ``G[name]`` via ``GI``). The same table is exposed as MAVLink
parameters by the autopilot's GCS link (names are <= 16 characters, MAVLink style).

Defaults follow MODEL.md section 3: position IBS gains (k1, k2, mu) = (1.29, 3.91, 0.85), i.e.
Kp = 1 + mu + k1 k2 = 6.90, Kd = k1 + k2 = 5.20, Ki = k2 mu = 3.30; swing feedback
c_pos = +7.64 m/s^2/rad, c_vel = +1.47 m/s^2/(rad/s) (quad moves toward the swung payload);
vertical (k1, k2, mu) = (4, 10, 3) with a disturbance observer on the measured vertical
acceleration at 15 rad/s (docs/VERTICAL_CHANNEL.md);
motor-lag pre-compensation to 60 rad/s; tilt limit 30 deg.
"""
from __future__ import annotations

import difflib
import math
from dataclasses import dataclass

import numpy as np

from qball_common.controllers import CONTROLLER_IDS
from qball_common.layouts import Field, Layout


@dataclass(frozen=True)
class ParamSpec:
    name: str  # MAVLink parameter id (<= 16 chars)
    default: float
    min: float
    max: float
    unit: str
    doc: str
    integer: bool = False


CONTROL_PARAMS: tuple[ParamSpec, ...] = (
    # controller variant: 0 = bks, 1 = adp, 2 = rbf
    ParamSpec("CTL_VARIANT", 2, 0, 2, "", "0 bks (backstepping), 1 adp (adaptive IBS), 2 rbf (RBF-IBKS)", True),
    # position loop, integral backstepping per axis
    ParamSpec("POS_XY_K1", 1.29, 0.05, 20.0, "1/s", "x/y backstepping gain k1"),
    ParamSpec("POS_XY_K2", 3.91, 0.05, 30.0, "1/s", "x/y backstepping gain k2"),
    ParamSpec("POS_XY_MU", 0.85, 0.0, 20.0, "1/s", "x/y integral gain mu (0 for bks)"),
    ParamSpec("POS_Z_K1", 4.0, 0.05, 20.0, "1/s", "z backstepping gain k1"),
    ParamSpec("POS_Z_K2", 10.0, 0.05, 30.0, "1/s", "z backstepping gain k2"),
    ParamSpec("POS_Z_MU", 3.0, 0.0, 20.0, "1/s", "z integral gain mu"),
    ParamSpec("POS_Z_DOB_WN", 15.0, 0.0, 100.0, "rad/s", "z disturbance observer on the measured vertical acceleration: low-pass bandwidth (0: off; off for bks)"),
    ParamSpec("POS_Z_DOB_MAX", 2.0, 0.0, 20.0, "m/s^2", "clamp of the z disturbance-observer estimate"),
    ParamSpec("POS_I_LIM", 2.0, 0.0, 20.0, "m s", "clamp of each position error integral"),
    ParamSpec("POS_I_SEP", 0.2, 0.0, 10.0, "m", "integral separation: position integrals and disturbance adaptation pause while |e1| exceeds this (0: off)"),
    ParamSpec("POS_ACC_LIM", 6.0, 0.5, 20.0, "m/s^2", "horizontal acceleration command limit"),
    ParamSpec("REF_HO_WN", 0.0, 0.0, 50.0, "rad/s", "reference hand-off: a horizontal reference velocity jump is absorbed into an offset that returns to zero through (s + wn)^3, split in two halves half a pendulum period apart (0: off, the jump goes to the position loop)"),
    ParamSpec("REF_JUMP_MIN", 0.05, 0.001, 10.0, "m/s", "reference hand-off: a change of the horizontal reference velocity in one step by more than this (beyond the reference's own acceleration) is a jump"),
    # swing suppression
    ParamSpec("SWG_ENABLE", 1, 0, 1, "", "1: payload swing feedback on", True),
    ParamSpec("SWG_C_POS", 7.64, -50.0, 50.0, "m/s^2/rad", "swing angle feedback"),
    ParamSpec("SWG_C_VEL", 1.47, -50.0, 50.0, "m/s^2/(rad/s)", "swing rate feedback"),
    ParamSpec("SWG_WASHOUT", 2.0, 0.05, 100.0, "s", "washout time constant of the swing angle term"),
    ParamSpec("SWG_ANG_LIM", 0.5, 0.01, 1.5, "rad", "swing angle used by the feedback is clipped to this"),
    ParamSpec("SWG_FADE_ANG", 0.4, 0.0, 1.5, "rad", "swing fade: the swing feedback fades out while the swing from its quasi-static angle exceeds this (beyond the small angles its pole placement assumes) and back in once it is below half of it (0: never on the angle)"),
    ParamSpec("SWG_FADE_SAT", 0.3, 0.0, 1.0, "", "swing fade: the feedback also fades out while the share of control steps with a limit active (low-passed over SWG_FADE_TAU) exceeds this, back in below half of it (0: never on saturation)"),
    ParamSpec("SWG_FADE_TAU", 0.5, 0.01, 100.0, "s", "swing fade: time constant of the saturated share"),
    ParamSpec("SWG_FADE_OUT", 0.1, 0.001, 100.0, "s", "swing fade: time the feedback takes to fade out completely"),
    ParamSpec("SWG_FADE_IN", 1.0, 0.001, 100.0, "s", "swing fade: time the feedback takes to fade back in completely"),
    # attitude loop, integral backstepping on Euler angles with exact rigid-body inversion
    ParamSpec("ATT_K1", 6.0, 0.1, 50.0, "1/s", "roll/pitch backstepping gain k1"),
    ParamSpec("ATT_K2", 10.0, 0.1, 80.0, "1/s", "roll/pitch backstepping gain k2"),
    ParamSpec("ATT_MU", 2.0, 0.0, 50.0, "1/s", "roll/pitch integral gain"),
    ParamSpec("YAW_K1", 3.0, 0.1, 50.0, "1/s", "yaw backstepping gain k1"),
    ParamSpec("YAW_K2", 5.0, 0.1, 80.0, "1/s", "yaw backstepping gain k2"),
    ParamSpec("YAW_MU", 0.5, 0.0, 50.0, "1/s", "yaw integral gain"),
    ParamSpec("ATT_I_LIM", 0.3, 0.0, 5.0, "rad s", "clamp of each attitude error integral"),
    ParamSpec("ATT_TILT_MAX", math.radians(30.0), 0.05, 1.2, "rad", "tilt limit"),
    ParamSpec("ATT_CMD_WN", 30.0, 2.0, 200.0, "rad/s", "command filter natural frequency (attitude setpoint derivatives)"),
    ParamSpec("ATT_SLEW", 3.0, 0.1, 50.0, "rad/s", "slew limit of the roll/pitch setpoint"),
    # motors / mixer (nominal model of the vehicle)
    ParamSpec("MOT_LAG_COMP", 1, 0, 1, "", "1: motor-lag pre-compensation on", True),
    ParamSpec("MOT_W_MODEL", 15.0, 1.0, 200.0, "rad/s", "motor bandwidth of the internal model"),
    ParamSpec("MOT_W_EFF", 40.0, 1.0, 400.0, "rad/s", "bandwidth the pre-compensation aims for"),
    ParamSpec("VEH_MASS", 1.8, 0.1, 20.0, "kg", "nominal vehicle mass M"),
    ParamSpec("PAY_MASS", 0.2, 0.0, 5.0, "kg", "nominal payload mass m"),
    ParamSpec("PAY_ROPE_LEN", 0.4, 0.05, 5.0, "m", "nominal rope length L"),
    ParamSpec("PAY_EST", 1, 0, 1, "", "1: identify payload mass and rope length in flight (PAY_MASS / PAY_ROPE_LEN are the start values); 0: use PAY_MASS / PAY_ROPE_LEN as given", True),
    ParamSpec("PAY_EST_TAU", 4.0, 0.1, 100.0, "s", "forgetting time constant of the payload identification"),
    ParamSpec("PAY_EST_WIN", 6.0, 0.0, 1000.0, "s", "the payload is identified over this long after each lift-off, then held (0: never held)"),
    ParamSpec("VEH_ARM", 0.2, 0.01, 2.0, "m", "arm length l"),
    ParamSpec("VEH_IXX", 0.03, 1e-4, 10.0, "kg m^2", "inertia"),
    ParamSpec("VEH_IYY", 0.03, 1e-4, 10.0, "kg m^2", "inertia"),
    ParamSpec("VEH_IZZ", 0.04, 1e-4, 10.0, "kg m^2", "inertia"),
    ParamSpec("MOT_MT", 8.8, 0.1, 100.0, "N", "thrust of one rotor at u = 1"),
    ParamSpec("MOT_MY", 0.4, 0.0, 10.0, "N m", "reaction torque of one rotor at u = 1"),
    ParamSpec("GRAVITY", 9.81, 9.0, 10.5, "m/s^2", "gravity"),
    # adaptive disturbance estimation (adp) and RBF networks (rbf)
    ParamSpec("ADP_LAMBDA", 2.0, 0.0, 100.0, "", "adp adaptation gain of the constant estimate (position)"),
    ParamSpec("ADP_LAMBDA_ATT", 5.0, 0.0, 500.0, "", "adp adaptation gain (attitude channels)"),
    ParamSpec("ADP_D_MAX", 5.0, 0.0, 50.0, "m/s^2", "projection bound of each position disturbance estimate"),
    ParamSpec("ADP_DA_MAX", 20.0, 0.0, 200.0, "rad/s^2", "projection bound of each attitude disturbance estimate"),
    ParamSpec("RBF_LAMBDA", 2.0, 0.0, 500.0, "", "rbf weight adaptation gain (position)"),
    ParamSpec("RBF_LAMBDA_ATT", 0.3, 0.0, 5000.0, "", "rbf weight adaptation gain (attitude)"),
    ParamSpec("RBF_SIGMA", 0.02, 0.0, 10.0, "1/s", "sigma-modification leakage"),
    ParamSpec("RBF_W_MAX", 1.5, 0.0, 1000.0, "", "norm bound of each weight vector (above the nominal weak-wind flights' weights, reached by some strong-wind ones; it stops the weights drifting into a saturating limit cycle against motors slower than the model)"),
    ParamSpec("RBF_CENTER", 0.2, 1e-3, 100.0, "", "node centres on a 3x3 grid at {-c, 0, c} of the inputs (k1 e1, e2)"),
    ParamSpec("RBF_WIDTH", 0.3, 1e-3, 100.0, "", "Gaussian width b: h = exp(-|x - c|^2 / (2 b^2))"),
    ParamSpec("RBF_ATT_SCALE", 5.0, 1e-3, 1000.0, "", "input scale of the attitude networks (inputs divided by it)"),
)

N_RBF_NODES = 9  # 3 x 3 grid over the two network inputs

#: the gain array ``G``: one entry per parameter, in table order
GAINS = Layout("G", "G_", "N_GAINS", "Controller gains", tuple(
    Field(p.name, 1, p.unit, "", p.doc) for p in CONTROL_PARAMS))
GI: dict[str, int] = {p.name: GAINS.offsets["G_" + p.name] for p in CONTROL_PARAMS}
N_GAINS = GAINS.size
SPECS: dict[str, ParamSpec] = {p.name: p for p in CONTROL_PARAMS}


class UnknownParameter(KeyError):
    """A controller parameter name that is not in :data:`CONTROL_PARAMS` (a KeyError, as a
    mapping lookup would raise; its message is one readable line, with the closest names)."""

    def __init__(self, name: str):
        super().__init__(name)
        self.name = name

    def __str__(self) -> str:
        close = difflib.get_close_matches(str(self.name).upper(), SPECS, n=3, cutoff=0.6)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        return f"unknown controller parameter {self.name!r}{hint}"


class Gains:
    """The controller parameter values, validated, with a packed float64 array ``.array``."""

    def __init__(self, **overrides: float):
        self.array = np.array([p.default for p in CONTROL_PARAMS], dtype=np.float64)
        for name, value in overrides.items():
            self.set(name, value)

    def set(self, name: str, value: float) -> None:
        spec = SPECS.get(name)
        if spec is None:
            raise UnknownParameter(name)
        v = float(value)
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {value!r}")
        if not (spec.min <= v <= spec.max):
            raise ValueError(f"{name} must be in [{spec.min}, {spec.max}] {spec.unit}, got {v}")
        if spec.integer and v != int(v):
            raise ValueError(f"{name} must be an integer, got {v}")
        self.array[GI[name]] = v

    def get(self, name: str) -> float:
        return float(self.array[GI[name]])

    def copy(self) -> "Gains":
        g = Gains()
        g.array[:] = self.array
        return g


VARIANTS = CONTROLLER_IDS  # {"bks": 0, "adp": 1, "rbf": 2}: qball_common.controllers


def variant_gains(variant: str, **overrides: float) -> Gains:
    """Defaults for a controller variant. ``bks`` is plain backstepping: no integral, no
    adaptation, no disturbance observer (POS_*_MU = ATT_MU = YAW_MU = POS_Z_DOB_WN = 0)."""
    if variant not in VARIANTS:
        raise ValueError(f"controller must be one of {', '.join(VARIANTS)}, got {variant!r}")
    g = Gains(CTL_VARIANT=VARIANTS[variant])
    if variant == "bks":
        for n in ("POS_XY_MU", "POS_Z_MU", "ATT_MU", "YAW_MU", "POS_Z_DOB_WN"):
            g.set(n, 0.0)
    for k, v in overrides.items():
        g.set(k, v)
    return g
