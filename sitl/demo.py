"""Headless demonstration of the simulator core: three short experiments, a printed summary and
one PNG figure.

1. Trimmed hover: the vehicle at 1 m with the payload hanging, the motors at steady state for
   u = (M + m) g / (4 Mt), no wind; the position must hold within 1 mm over 5 s.
2. Pendulum: the vehicle held on the test stand, the payload released from 10 deg; the period
   measured from the zero crossings is compared with the small-angle 2 pi sqrt(L/g) and with
   the exact finite-amplitude period 4 sqrt(L/g) K(sin^2(theta0/2)).
3. Gust: a 1-cos gust hits the vehicle hovering under a simple PD hover hold written here
   (position PD -> thrust vector -> attitude PD -> mixer, with the motor lag pre-compensated
   from the modelled rotor thrust); the drift and the payload swing are reported.

The controller of (3) flies on ground truth (no estimator): it is here to show the plant, not to
be a flight controller. Frames: README "Conventions" (world ENU z up, body FLU).

    qball-demo [--out results/demo] [--seed 0] [--gust-m-s 3] [--wind-m-s 0]

Exit code 0 when every experiment shows what it should, 1 when one does not, 2 on bad usage.
matplotlib is optional (the ``plot`` extra): without it the plot is skipped.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import layout as ly
from .params import SimConfig
from .runner import FlightLog, run_closed_loop
from .simulation import Simulator, hover_command

CONTROL_HZ = 250.0
HOVER_HOLD_M = 1e-3
PERIOD_REL_TOL = 1e-3


# --- (1) hover -----------------------------------------------------------------------------


@dataclass(frozen=True)
class HoverResult:
    u_hover: float
    max_dev_m: float
    max_payload_dev_m: float
    log: FlightLog

    @property
    def ok(self) -> bool:
        return self.max_dev_m < HOVER_HOLD_M and self.max_payload_dev_m < HOVER_HOLD_M


def run_hover(seed: int, duration_s: float = 5.0) -> HoverResult:
    cfg = SimConfig().replace(sim={"seed": seed},
                              initial={"position_enu_m": [0.0, 0.0, 1.0], "payload": "hanging"})
    sim = Simulator(cfg)
    u_hover = hover_command(cfg)
    u = np.full(4, u_hover)
    sim.set_state(thrust_n=u * cfg.vehicle.max_thrust_n)
    r0 = sim.X[ly.X_POS:ly.X_POS + 3].copy()
    p0 = sim.X[ly.X_PPOS:ly.X_PPOS + 3].copy()
    log = run_closed_loop(sim, lambda t_s, s: u, duration_s, CONTROL_HZ)
    return HoverResult(
        u_hover=u_hover,
        max_dev_m=float(np.max(np.linalg.norm(log.pos_enu_m - r0, axis=1))),
        max_payload_dev_m=float(np.max(np.linalg.norm(log.payload_pos_enu_m - p0, axis=1))),
        log=log)


# --- (2) pendulum --------------------------------------------------------------------------


@dataclass(frozen=True)
class SwingResult:
    theta0_rad: float
    period_s: float
    small_angle_period_s: float
    exact_period_s: float
    n_periods: float
    t_s: np.ndarray
    swing_rad: np.ndarray

    @property
    def ok(self) -> bool:
        return abs(self.period_s / self.exact_period_s - 1.0) < PERIOD_REL_TOL


def run_swing(seed: int, theta0_deg: float = 10.0, duration_s: float = 13.0) -> SwingResult:
    from scipy.special import ellipk

    cfg = SimConfig().replace(sim={"seed": seed, "vehicle_fixed": True},
                              environment={"air_density_kg_m3": 0.0},
                              initial={"position_enu_m": [0.0, 0.0, 1.0], "payload": "hanging"})
    sim = Simulator(cfg)
    L = cfg.payload.rope_length_m
    g = cfg.environment.gravity_m_s2
    th0 = math.radians(theta0_deg)
    r = sim.X[ly.X_POS:ly.X_POS + 3]
    sim.set_state(payload_pos_enu_m=r + L * np.array([math.sin(th0), 0.0, -math.cos(th0)]),
                  payload_vel_enu_m_s=[0.0, 0.0, 0.0])
    n = int(round(duration_s / sim.dt_s))
    t = np.arange(1, n + 1) * sim.dt_s
    x = np.empty(n)
    zero = np.zeros(4)
    for k in range(n):
        sim.step(zero, 1)
        x[k] = sim.X[ly.X_PPOS] - sim.X[ly.X_POS]
    # zero crossings of the horizontal offset, linearly interpolated
    idx = np.nonzero(np.signbit(x[:-1]) != np.signbit(x[1:]))[0]
    tc = t[idx] - x[idx] * (t[idx + 1] - t[idx]) / (x[idx + 1] - x[idx])
    period = 2.0 * (tc[-1] - tc[0]) / (len(tc) - 1)
    return SwingResult(
        theta0_rad=th0, period_s=period,
        small_angle_period_s=2.0 * math.pi * math.sqrt(L / g),
        exact_period_s=4.0 * math.sqrt(L / g) * float(ellipk(math.sin(th0 / 2.0) ** 2)),
        n_periods=(len(tc) - 1) / 2.0, t_s=t, swing_rad=np.arcsin(np.clip(x / L, -1.0, 1.0)))


# --- (3) gust against a PD hover hold ---------------------------------------------------------


class HoverHoldPD:
    """Hover hold on truth: position PD -> thrust vector U = (M + m)(g e_z + a_d) -> desired
    roll/pitch (MODEL.md section 1, eq. 47 notes) -> attitude PD -> mixer (eq. 21 inverted) ->
    motor commands with the first-order motor lag pre-compensated (MODEL.md section 3).

    Gains: position omega 1.5 rad/s (zeta 0.9), attitude omega 10 rad/s (zeta 0.8), the rotor
    thrust made to follow its set point at 60 rad/s instead of the motors' 15 rad/s. The swing
    is not damped on purpose: the demo shows it."""

    def __init__(self, sim: Simulator, hold_enu_m, pos_omega=1.5, pos_zeta=0.9,
                 att_omega=10.0, att_zeta=0.8, yaw_omega=4.0, thrust_bw_rad_s=60.0,
                 max_tilt_rad=math.radians(25.0)):
        c = sim.cfg
        self.sim = sim
        self.hold = np.asarray(hold_enu_m, dtype=float)
        self.m_tot = c.vehicle.mass_kg + (c.payload.mass_kg if c.payload.attached else 0.0)
        self.g = c.environment.gravity_m_s2
        self.kp, self.kd = pos_omega ** 2, 2.0 * pos_zeta * pos_omega
        self.ka, self.kw = att_omega ** 2, 2.0 * att_zeta * att_omega
        self.ky, self.kr = yaw_omega ** 2, 2.0 * yaw_omega
        self.inertia = np.array([c.vehicle.inertia_xx_kg_m2, c.vehicle.inertia_yy_kg_m2,
                                 c.vehicle.inertia_zz_kg_m2])
        self.arm = c.vehicle.arm_length_m
        self.k_yaw = c.vehicle.max_yaw_torque_n_m / c.vehicle.max_thrust_n
        self.mt = c.vehicle.max_thrust_n
        self.lead = thrust_bw_rad_s / c.vehicle.motor_bandwidth_rad_s
        self.max_tilt = max_tilt_rad

    def __call__(self, t_s: float, sensors: np.ndarray) -> np.ndarray:
        X = self.sim.X
        pos, vel = X[0:3], X[3:6]
        qw, qx, qy, qz = X[6:10]
        roll = math.atan2(2 * (qw * qx + qy * qz), 1 - 2 * (qx * qx + qy * qy))
        pitch = math.asin(max(-1.0, min(1.0, 2 * (qw * qy - qz * qx))))
        yaw = math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
        # position PD -> thrust vector (world ENU)
        a_d = -self.kp * (pos - self.hold) - self.kd * vel
        f = self.m_tot * (a_d + np.array([0.0, 0.0, self.g]))
        f[2] = max(f[2], 0.2 * self.m_tot * self.g)
        fn = f / np.linalg.norm(f)
        sy, cy = math.sin(yaw), math.cos(yaw)
        roll_d = math.asin(max(-1.0, min(1.0, fn[0] * sy - fn[1] * cy)))
        pitch_d = math.atan2(fn[0] * cy + fn[1] * sy, fn[2])
        roll_d = max(-self.max_tilt, min(self.max_tilt, roll_d))
        pitch_d = max(-self.max_tilt, min(self.max_tilt, pitch_d))
        # attitude PD -> body torques (near hover: Euler rates ~ body rates)
        p, q, r = X[10:13]
        tau = self.inertia * np.array([self.ka * (roll_d - roll) - self.kw * p,
                                       self.ka * (pitch_d - pitch) - self.kw * q,
                                       self.ky * (0.0 - yaw) - self.kr * r])
        # collective along the current body z axis
        b3 = np.array([2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx),
                       1 - 2 * (qx * qx + qy * qy)])
        t_tot = max(0.0, float(f @ b3))
        # mixer: roll l(T3 - T4), pitch l(T1 - T2), yaw k(T1 + T2 - T3 - T4)
        s12 = 0.5 * (t_tot + tau[2] / self.k_yaw)
        s34 = 0.5 * (t_tot - tau[2] / self.k_yaw)
        t_des = np.array([0.5 * (s12 + tau[1] / self.arm), 0.5 * (s12 - tau[1] / self.arm),
                          0.5 * (s34 + tau[0] / self.arm), 0.5 * (s34 - tau[0] / self.arm)])
        t_des = np.clip(t_des, 0.0, self.mt)
        # motor-lag pre-compensation from the rotor thrust (here the truth of the motor model)
        t_now = X[13:17]
        return np.clip((t_now + self.lead * (t_des - t_now)) / self.mt, 0.0, 1.0)


@dataclass(frozen=True)
class GustResult:
    peak_m_s: float
    wind_m_s: float
    max_drift_m: float
    max_swing_deg: float
    final_drift_m: float
    log: FlightLog

    @property
    def ok(self) -> bool:
        """The flight stayed finite and bounded; without mean wind the PD hold also brings the
        vehicle back within 5 cm (in a mean wind a PD hold keeps a steady offset)."""
        if self.log.error is not None or not self.max_drift_m < 1.0:
            return False
        return self.wind_m_s > 0.0 or self.final_drift_m < 0.05


def run_gust(seed: int, peak_m_s: float = 3.0, wind_m_s: float = 0.0,
             duration_s: float = 10.0) -> GustResult:
    cfg = SimConfig().replace(
        sim={"seed": seed},
        wind={"mean_speed_m_s": wind_m_s, "onset_s": 0.0, "turbulence": wind_m_s > 0.0},
        initial={"position_enu_m": [0.0, 0.0, 1.0], "payload": "hanging"})
    sim = Simulator(cfg)
    u = np.full(4, hover_command(cfg))
    sim.set_state(thrust_n=u * cfg.vehicle.max_thrust_n)
    hold = sim.X[0:3].copy()
    sim.trigger_gust(peak_m_s=peak_m_s, direction_to_deg=90.0, rise_s=0.5, hold_s=1.0,
                     start_s=1.0)
    log = run_closed_loop(sim, HoverHoldPD(sim, hold), duration_s, CONTROL_HZ)
    drift = np.linalg.norm(log.pos_enu_m - hold, axis=1)
    return GustResult(peak_m_s=peak_m_s, wind_m_s=wind_m_s, max_drift_m=float(drift.max()),
                      max_swing_deg=float(np.degrees(log.swing_rad.max())),
                      final_drift_m=float(drift[-1]), log=log)


# --- plot ------------------------------------------------------------------------------------


def plot(hover: HoverResult, swing: SwingResult, gust: GustResult, out_dir: Path) -> Path | None:
    """Write ``demo.png`` into ``out_dir``; returns its path, or None without matplotlib."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    out_dir.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(3, 1, figsize=(9, 10), constrained_layout=True)

    ax = axes[0]
    lg = hover.log
    ax.plot(lg.t_s, (lg.pos_enu_m[:, 2] - 1.0) * 1e3, label="vehicle z - 1 m")
    ax.plot(lg.t_s, (lg.payload_pos_enu_m[:, 2] - 0.6) * 1e3, "--", label="payload z - 0.6 m")
    ax.axhline(HOVER_HOLD_M * 1e3, color="grey", lw=0.8)
    ax.axhline(-HOVER_HOLD_M * 1e3, color="grey", lw=0.8)
    ax.set(title=f"(1) trimmed hover, u = {hover.u_hover:.4f}: max drift "
                 f"{hover.max_dev_m * 1e3:.2e} mm", xlabel="t [s]", ylabel="mm")
    ax.legend(loc="upper right")

    ax = axes[1]
    ax.plot(swing.t_s, np.degrees(swing.swing_rad))
    ax.set(title=f"(2) pendulum from {math.degrees(swing.theta0_rad):.0f} deg, vehicle fixed: "
                 f"T = {swing.period_s:.5f} s (small-angle {swing.small_angle_period_s:.5f} s, "
                 f"exact {swing.exact_period_s:.5f} s)", xlabel="t [s]", ylabel="beta [deg]")

    ax = axes[2]
    lg = gust.log
    ax.plot(lg.t_s, lg.pos_enu_m[:, 1] * 1e2, label="vehicle y [cm]")
    ax.plot(lg.t_s, np.degrees(lg.swing_angles_rad[:, 0]), label="payload alpha [deg]")
    ax.plot(lg.t_s, lg.wind_enu_m_s[:, 1], label="wind y [m/s]")
    ax.set(title=f"(3) {gust.peak_m_s:g} m/s 1-cos gust toward +y, PD hover hold: max drift "
                 f"{gust.max_drift_m * 1e2:.1f} cm, max swing {gust.max_swing_deg:.1f} deg",
           xlabel="t [s]")
    ax.legend(loc="upper right")
    path = out_dir / "demo.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --- CLI -------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    from qball_common import cliargs as ca
    parser = ca.OneLineParser(
        prog="qball-demo",
        description="Headless demonstration of the QBall2 + payload simulator: trimmed hover, "
                    "pendulum period, and a gust against a PD hover hold. Prints a summary and "
                    "writes demo.png (needs matplotlib, the 'plot' extra).")
    parser.add_argument("--out", type=Path, default=Path("results/demo"), metavar="DIR",
                        help="directory for the plot (default: results/demo)")
    parser.add_argument("--seed", type=ca.seed, default=0, metavar="N",
                        help="seed of the simulator's random streams (default 0)")
    parser.add_argument("--gust-m-s", type=ca.float_in(0.0, 15.0), default=3.0, metavar="M_S",
                        help="peak speed of the 1-cos gust in (3), m/s, 0..15 (default 3)")
    parser.add_argument("--wind-m-s", type=ca.float_in(0.0, 10.0), default=0.0, metavar="M_S",
                        help="mean wind with turbulence under the gust in (3), m/s, 0..10 "
                             "(default 0)")
    args = ca.parse_or_code(parser, argv)
    if isinstance(args, int):  # --help (0) or a usage error (2)
        return args
    if args.out.exists() and not args.out.is_dir():
        print(f"qball-demo: error: --out {args.out} exists and is not a directory",
              file=sys.stderr)
        return 2

    hover = run_hover(args.seed)
    print(f"(1) trimmed hover, u = (M + m) g / (4 Mt) = {hover.u_hover:.5f}, payload hanging, "
          f"5 s: max vehicle drift {hover.max_dev_m:.2e} m, payload {hover.max_payload_dev_m:.2e} m "
          f"(limit {HOVER_HOLD_M:g} m): {'ok' if hover.ok else 'FAILED'}")

    swing = run_swing(args.seed)
    rel_small = swing.period_s / swing.small_angle_period_s - 1.0
    rel_exact = swing.period_s / swing.exact_period_s - 1.0
    print(f"(2) pendulum released from {math.degrees(swing.theta0_rad):.0f} deg, vehicle fixed, "
          f"{swing.n_periods:.1f} periods: T = {swing.period_s:.6f} s; "
          f"2 pi sqrt(L/g) = {swing.small_angle_period_s:.6f} s ({rel_small:+.2e}); "
          f"finite amplitude 4 sqrt(L/g) K = {swing.exact_period_s:.6f} s ({rel_exact:+.2e}): "
          f"{'ok' if swing.ok else 'FAILED'}")

    gust = run_gust(args.seed, args.gust_m_s, args.wind_m_s)
    wind_txt = f" in a {args.wind_m_s:g} m/s turbulent mean wind" if args.wind_m_s > 0 else ""
    print(f"(3) {gust.peak_m_s:g} m/s 1-cos gust toward +y (t = 1 s, 0.5 s rise, 1 s hold)"
          f"{wind_txt} against a PD hover hold: max drift {gust.max_drift_m * 100:.1f} cm, max "
          f"payload swing {gust.max_swing_deg:.1f} deg, drift after "
          f"{gust.log.t_s[-1]:.0f} s {gust.final_drift_m * 100:.1f} cm"
          + (" (a PD hold keeps a steady offset in a mean wind)" if args.wind_m_s > 0 else "")
          + f": {'ok' if gust.ok else 'FAILED'}"
          + (f" ({gust.log.error})" if gust.log.error else ""))

    try:
        path = plot(hover, swing, gust, args.out)
    except OSError as exc:
        print(f"qball-demo: error: cannot write the plot to {args.out}: "
              f"{exc.strerror or exc}", file=sys.stderr)
        return 1
    if path is None:
        print("matplotlib is not installed (pip install 'qball-sitl[plot]'): plot skipped")
    else:
        print(f"plot written to {path}")
    return 0 if (hover.ok and swing.ok and gust.ok) else 1


if __name__ == "__main__":
    raise SystemExit(main())
