"""The orbit: a circle about a centre at a tangential speed (MAVLink's MAV_CMD_DO_ORBIT, PX4's
POSCTL.ORBIT, ArduCopter's CIRCLE), flown by the commander in ``Mode.ORBIT``. Pure math in
sim time, no I/O; world ENU, metres and seconds throughout.

Geometry: the centre ``center_enu_m`` (its z is the orbit's height), the radius ``radius_m``
(> 0) and the direction: ``clockwise`` seen from above, MAVLink's positive radius. The phase
``theta`` is ENU's angle of the vehicle about the centre (from east, counter-clockwise), so a
clockwise orbit is ``theta`` decreasing.

How it is flown (the commander calls :meth:`Orbit.entry_point` and :meth:`Orbit.step`):

1. **Approach.** The commander's setpoint shaper flies to the point of the circle nearest
   the reference, at the orbit's height, and comes to rest there (:meth:`Orbit.arrived`).
2. **On the circle.** The phase rate follows the target rate ``-+ speed / radius`` through a
   critically damped second-order filter of bandwidth :data:`RAMP_W_RAD_S`: the tangential
   acceleration stays continuous and small (at most about ``0.37 speed RAMP_W_RAD_S``), so a
   start, a change of speed or of direction does not kick the payload. The reference is
   position ``c + r (cos theta, sin theta)``, velocity ``r theta' t`` and acceleration
   ``r theta'' t - r theta'^2 n`` (``t`` the tangent, ``n`` the outward normal): the
   centripetal acceleration is fed forward.
3. **Sweep.** With ``sweep_rad`` > 0 (param4: the angle to orbit), the phase rate ramps down
   (the same filter, toward 0) once what is left of the sweep is what that ramp-down turns
   through, so the vehicle comes to rest on the circle that far round; the commander then
   holds there.

A new command with the same centre and radius keeps the phase and ramps to its speed and
direction; another centre or radius starts a new approach from the current reference.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Orbit", "RADIUS_DEFAULT_M", "RADIUS_MIN_M", "RADIUS_MAX_M", "SPEED_DEFAULT_M_S",
           "ACC_MAX_M_S2", "RAMP_W_RAD_S", "MIN_HEIGHT_M", "YAW_RATE_MAX_RAD_S",
           "YAW_FRONT_TO_CENTER", "YAW_INITIAL_HEADING", "YAW_UNCONTROLLED", "YAW_FRONT_TANGENT",
           "YAW_RC_CONTROLLED", "YAW_UNCHANGED", "max_speed_m_s"]

RADIUS_DEFAULT_M = 1.0  # a DO_ORBIT without a radius, or ORBIT selected as a mode
RADIUS_MIN_M = 0.5  # tighter than this the rope's swing and the position loop's lag dominate
RADIUS_MAX_M = 100.0  # (the geofence about home is the tighter bound in practice)
SPEED_DEFAULT_M_S = 0.5  # tangential, a DO_ORBIT without a velocity
ACC_MAX_M_S2 = 1.0  # centripetal: the speed is at most sqrt(ACC_MAX_M_S2 radius)
MIN_HEIGHT_M = 0.5  # above home: lower, the payload (0.4 m rope) drags on the ground
#: the yaw setpoint turns at most this fast (PX4's MPC_YAWRAUTO_MAX), or 1.5 times the
#: orbit's own turn rate when that is faster (facing the centre or along the circle)
YAW_RATE_MAX_RAD_S = math.radians(45.0)
RAMP_W_RAD_S = 1.5  # bandwidth of the phase-rate filter (critically damped)
ARRIVED_M = 0.02  # the approach ends with the shaper this close to the entry point
ARRIVED_M_S = 0.05  # and this slow

# ORBIT_YAW_BEHAVIOUR (MAVLink)
YAW_FRONT_TO_CENTER = 0
YAW_INITIAL_HEADING = 1
YAW_UNCONTROLLED = 2
YAW_FRONT_TANGENT = 3
YAW_RC_CONTROLLED = 4
YAW_UNCHANGED = 5
YAW_NAMES = {0: "front to the centre", 1: "initial heading", 2: "uncontrolled",
             3: "front along the circle", 4: "RC controlled", 5: "unchanged"}


def max_speed_m_s(radius_m: float, ground_speed_limit_m_s: float) -> float:
    """The fastest tangential speed flown on a circle of ``radius_m``: the ground speed limit
    (MPC_XY_VEL_MAX or DO_CHANGE_SPEED), and at most ``sqrt(ACC_MAX_M_S2 radius)``."""
    return min(ground_speed_limit_m_s, math.sqrt(ACC_MAX_M_S2 * radius_m))


def _wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


@dataclass
class Orbit:
    center_enu_m: np.ndarray
    radius_m: float
    clockwise: bool
    speed_m_s: float  # the speed flown (already limited: :func:`max_speed_m_s`)
    yaw_behaviour: int = YAW_FRONT_TO_CENTER
    sweep_rad: float = 0.0  # 0: forever
    #: the speed asked for (a later command without one keeps it; 0: ``speed_m_s``)
    requested_speed_m_s: float = 0.0
    #: the heading held by the behaviours that hold one (ENU rad), set by the commander
    initial_yaw_rad: float = 0.0
    on_circle: bool = False
    theta_rad: float = 0.0
    rate_rad_s: float = 0.0
    rate_dot_rad_s2: float = 0.0
    swept_rad: float = 0.0
    stopping: bool = False  # the sweep's ramp-down has begun
    #: what the reference was off the circle when the approach ended (position, velocity,
    #: x y), decayed from then on (:meth:`step`), and the time since, s
    residue_m: np.ndarray = field(default_factory=lambda: np.zeros(2))
    residue_m_s: np.ndarray = field(default_factory=lambda: np.zeros(2))
    residue_age_s: float = 0.0
    #: a direction out of the centre for an entry from the centre itself (ENU, unit)
    entry_dir: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0]))
    entry_fixed: bool = False

    def __post_init__(self):
        self.center_enu_m = np.array(self.center_enu_m, dtype=float)
        if self.requested_speed_m_s <= 0.0:
            self.requested_speed_m_s = self.speed_m_s

    @property
    def target_rate_rad_s(self) -> float:
        w = self.speed_m_s / self.radius_m
        return -w if self.clockwise else w

    @property
    def signed_radius_m(self) -> float:
        """MAVLink's radius: positive clockwise (ORBIT_EXECUTION_STATUS)."""
        return self.radius_m if self.clockwise else -self.radius_m

    @property
    def done(self) -> bool:
        """A sweep flown: braked to rest on the circle."""
        return self.stopping and abs(self.rate_rad_s) * self.radius_m < 1e-3

    def same_circle(self, other: "Orbit") -> bool:
        return (bool(np.allclose(self.center_enu_m, other.center_enu_m, rtol=0.0, atol=1e-3))
                and abs(self.radius_m - other.radius_m) < 1e-3)

    def continue_from(self, old: "Orbit") -> None:
        """Keep ``old``'s phase and rate (the same circle): ramp to this one's speed."""
        self.on_circle = old.on_circle
        self.theta_rad, self.rate_rad_s = old.theta_rad, old.rate_rad_s
        self.rate_dot_rad_s2 = old.rate_dot_rad_s2
        self.entry_dir, self.entry_fixed = old.entry_dir, old.entry_fixed
        self.residue_m, self.residue_m_s = old.residue_m, old.residue_m_s
        self.residue_age_s = old.residue_age_s

    def entry_point(self, pos_enu_m, heading_enu_rad: float) -> np.ndarray:
        """The point of the circle nearest ``pos_enu_m`` (x, y), at the orbit's height; from
        the centre itself, the point behind along ``heading_enu_rad`` when the vehicle is to
        face the centre (it backs out, already facing it: no turn), else ahead (fixed at the
        first call, so that the target does not turn with the vehicle)."""
        d = np.asarray(pos_enu_m, dtype=float)[0:2] - self.center_enu_m[0:2]
        n = math.hypot(d[0], d[1])
        if n > 1e-3:
            self.entry_dir = d / n
        elif not self.entry_fixed:
            back = -1.0 if self.yaw_behaviour == YAW_FRONT_TO_CENTER else 1.0
            self.entry_dir = back * np.array([math.cos(heading_enu_rad),
                                              math.sin(heading_enu_rad)])
        self.entry_fixed = True
        out = self.center_enu_m.copy()
        out[0:2] += self.radius_m * self.entry_dir
        return out

    def arrived(self, pos_enu_m, vel_enu_m_s, entry_enu_m) -> bool:
        return (float(np.linalg.norm(np.asarray(pos_enu_m) - entry_enu_m)) < ARRIVED_M
                and float(np.linalg.norm(vel_enu_m_s)) < ARRIVED_M_S)

    def start_on_circle(self, pos_enu_m, vel_enu_m_s) -> None:
        """The approach ended at ``pos_enu_m`` moving at ``vel_enu_m_s`` (the shaper's, within
        :data:`ARRIVED_M` and :data:`ARRIVED_M_S` of the entry point at rest): the phase
        starts there, and what is left of the approach decays (the reference stays
        continuous in position and velocity)."""
        d = np.asarray(pos_enu_m, dtype=float)[0:2] - self.center_enu_m[0:2]
        self.theta_rad = math.atan2(d[1], d[0])
        self.rate_rad_s = self.rate_dot_rad_s2 = 0.0
        on = self.center_enu_m[0:2] + self.radius_m * np.array([math.cos(self.theta_rad),
                                                                 math.sin(self.theta_rad)])
        self.residue_m = np.asarray(pos_enu_m, dtype=float)[0:2] - on
        self.residue_m_s = np.asarray(vel_enu_m_s, dtype=float)[0:2].copy()
        self.residue_age_s = 0.0
        self.on_circle = True

    def step(self, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance the phase by ``dt_s`` on the circle: the reference's horizontal position,
        velocity and acceleration (ENU x, y)."""
        w = RAMP_W_RAD_S
        if self.sweep_rad > 0.0 and not self.stopping:
            # what a ramp-down from (rate, rate') to rest turns through: 2 rate / w + rate' / w^2
            to_stop = abs(2.0 * self.rate_rad_s / w + self.rate_dot_rad_s2 / (w * w))
            self.stopping = self.sweep_rad - self.swept_rad <= to_stop
        target = 0.0 if self.stopping else self.target_rate_rad_s
        # the phase rate: critically damped toward the target rate (exact enough at the
        # control rate: w dt = 0.006)
        rate_ddot = w * w * (target - self.rate_rad_s) - 2.0 * w * self.rate_dot_rad_s2
        self.rate_dot_rad_s2 += rate_ddot * dt_s
        rate_new = self.rate_rad_s + self.rate_dot_rad_s2 * dt_s
        dtheta = 0.5 * (self.rate_rad_s + rate_new) * dt_s
        self.theta_rad = _wrap(self.theta_rad + dtheta)
        self.swept_rad += abs(dtheta)
        self.rate_rad_s = rate_new
        r, th = self.radius_m, self.theta_rad
        n = np.array([math.cos(th), math.sin(th)])  # outward
        t = np.array([-n[1], n[0]])  # counter-clockwise tangent
        pos = self.center_enu_m[0:2] + r * n
        vel = r * self.rate_rad_s * t
        acc = r * self.rate_dot_rad_s2 * t - r * self.rate_rad_s ** 2 * n
        # the approach's residue, (a + b s) e^(-w s) per axis: continuous at s = 0
        self.residue_age_s += dt_s
        s_, a, b = self.residue_age_s, self.residue_m, self.residue_m_s + w * self.residue_m
        e = math.exp(-w * s_)
        if e > 1e-12:
            pos = pos + (a + b * s_) * e
            vel = vel + (b - w * (a + b * s_)) * e
            acc = acc + (w * w * (a + b * s_) - 2.0 * w * b) * e
        return pos, vel, acc

    def yaw_step_rad(self, ref_pos_enu_m, yaw_sp_rad: float, dt_s: float) -> float:
        """The next yaw setpoint: toward :meth:`yaw_rad`, at most
        :data:`YAW_RATE_MAX_RAD_S` (or 1.5 times the orbit's turn rate) of turn per second,
        so that a new behaviour or the start of the orbit never steps the heading."""
        want = self.yaw_rad(ref_pos_enu_m, yaw_sp_rad)
        limit = max(YAW_RATE_MAX_RAD_S, 1.5 * abs(self.target_rate_rad_s)) * dt_s
        turn = min(limit, max(-limit, _wrap(want - yaw_sp_rad)))
        return _wrap(yaw_sp_rad + turn)

    def yaw_rad(self, ref_pos_enu_m, current_yaw_rad: float) -> float:
        """The yaw setpoint (ENU) at the reference position for the yaw behaviour."""
        if self.yaw_behaviour == YAW_FRONT_TO_CENTER:
            d = self.center_enu_m[0:2] - np.asarray(ref_pos_enu_m)[0:2]
            if math.hypot(d[0], d[1]) < 1e-3:
                return current_yaw_rad
            return math.atan2(d[1], d[0])
        if self.yaw_behaviour == YAW_FRONT_TANGENT:
            if not self.on_circle:
                return current_yaw_rad
            return _wrap(self.theta_rad + (-0.5 * math.pi if self.clockwise else 0.5 * math.pi))
        return self.initial_yaw_rad
