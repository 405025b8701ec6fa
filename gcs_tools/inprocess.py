"""In-process flights: the simulator and the flight core wired together in one process.

Orchestration is the only place allowed to import both ``sitl`` and ``autopilot``. The flight
core gets exactly the sensor frames the HIL bridge would carry (same layout, ENU/FLU), so an
in-process flight and a flight over UDP are the same flight up to the MAVLink wire's float32
rounding.

:func:`fly_paper` flies the paper's scenario (take-off, helix, wind from t = 15 s) and returns
the log and its metrics (mean |error| per axis over [5, 35] and [15, 35] s, swing statistics,
saturation fraction).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from autopilot.control import layout as cl
from autopilot.control.params import variant_gains
from autopilot.core import FlightCore
from autopilot.estimator import N_INPUT
from autopilot.trajectory import paper_reference, paper_reference_array
from sitl import layout as sl
from sitl.params import SimConfig
from sitl.runner import FlightLog, run_closed_loop
from sitl.sensors import swing_angles
from sitl.simulation import Simulator, swing_rates

assert N_INPUT == sl.N_SENS, "autopilot sensor-input layout must mirror the simulator's"

WIND_LEVELS_M_S = {"none": 0.0, "weak": 4.4, "strong": 6.7}
PAPER_DURATION_S = 35.0
WIND_ONSET_S = 15.0


@dataclass
class PaperFlight:
    controller: str
    wind: str
    seed: int
    log: FlightLog
    reference: np.ndarray  # (n, 10) at log.t_s
    diag: np.ndarray  # (n, N_DIAG) controller diagnostics
    metrics: dict = field(default_factory=dict)


def truth_estimate(X: np.ndarray, E: np.ndarray, rope_length_m: float) -> None:
    """Controller estimate vector from the simulator's true state (experiments only)."""
    E[0:6] = X[0:6]
    w, x, y, z = X[6:10]
    E[cl.E_EUL + 0] = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    E[cl.E_EUL + 1] = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    E[cl.E_EUL + 2] = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    E[cl.E_OMEGA:cl.E_OMEGA + 3] = X[10:13]
    d = X[17:20] - X[0:3]
    dd = X[20:23] - X[3:6]
    E[cl.E_ALPHA], E[cl.E_BETA] = swing_angles(d[0], d[1], d[2])
    E[cl.E_ALPHA_D], E[cl.E_BETA_D] = swing_rates(d, dd)
    E[cl.E_TAUT] = 1.0 if X[19] > 1e-6 and np.linalg.norm(d) > rope_length_m - 0.01 else 0.0


def paper_config(wind: str = "strong", seed: int = 0, **sections) -> SimConfig:
    """The simulator set-up of the paper's scenario: vehicle and payload on the ground, mean
    wind + Dryden turbulence from t = 15 s (MODEL.md defaults)."""
    if wind not in WIND_LEVELS_M_S:
        raise ValueError(f"wind must be one of {', '.join(WIND_LEVELS_M_S)}, got {wind!r}")
    base = {"wind": {"mean_speed_m_s": WIND_LEVELS_M_S[wind], "onset_s": WIND_ONSET_S},
            "sim": {"seed": seed}}
    for sec, vals in sections.items():
        base.setdefault(sec, {}).update(vals)
    return SimConfig().replace(**base)


def fly_paper(controller: str = "rbf", wind: str = "strong", seed: int = 0, *,
              onset_s: float = 0.0, swing_control: bool = True, estimator: str = "observer",
              control_rate_hz: float = 250.0, duration_s: float = PAPER_DURATION_S,
              sim_overrides: dict | None = None, gain_overrides: dict | None = None) -> PaperFlight:
    """Fly the paper's scenario in-process and compute its metrics.

    ``estimator``: "observer" (the autopilot's estimator from sensor frames) or "truth"."""
    if estimator not in ("observer", "truth"):
        raise ValueError(f"estimator must be 'observer' or 'truth', got {estimator!r}")
    cfg = paper_config(wind, seed, **(sim_overrides or {}))
    sim = Simulator(cfg)
    gains = variant_gains(controller, SWG_ENABLE=1 if swing_control else 0,
                          **(gain_overrides or {}))
    core = FlightCore(gains, control_rate_hz, use_estimator=(estimator == "observer"))
    n = int(round(duration_s * control_rate_hz))
    diag = np.zeros((n, cl.N_DIAG))
    R = core.R
    step = [0]
    use_truth = estimator == "truth"
    L_true = cfg.payload.rope_length_m  # truth means the simulated vehicle's own rope

    def ctrl(t_s: float, sens: np.ndarray) -> np.ndarray:
        paper_reference(t_s, onset_s, 0.0, R)
        if use_truth:
            truth_estimate(sim.X, core.E, L_true)
        core.step(sens, R, True)
        k = step[0]
        if k < n:
            diag[k] = core.D
        step[0] = k + 1
        return core.u

    log = run_closed_loop(sim, ctrl, duration_s, control_rate_hz)
    # the reference at the instant of each logged state
    ref = paper_reference_array(log.t_s, onset_s)
    flight = PaperFlight(controller, wind, seed, log, ref, diag[:len(log.t_s)])
    flight.metrics = flight_metrics(log, ref, flight.diag)
    return flight


def flight_metrics(log: FlightLog, ref: np.ndarray, diag: np.ndarray | None = None) -> dict:
    """Mean |error| per axis over [5, 35] and [15, 35] s, RMS error, swing max/RMS (total rope
    angle from the vertical, deg), saturation fraction, and whether the flight diverged."""
    t = log.t_s
    err = ref[:, 0:3] - log.pos_enu_m
    out: dict = {"diverged": log.error is not None or not np.all(np.isfinite(log.state))}
    for name, lo in (("5_35", 5.0), ("15_35", 15.0)):
        m = t >= lo
        if not np.any(m):
            continue
        e = np.abs(err[m])
        for i, ax in enumerate("xyz"):
            out[f"mean_abs_err_{ax}_{name}_m"] = float(e[:, i].mean())
            out[f"rms_err_{ax}_{name}_m"] = float(np.sqrt((err[m][:, i] ** 2).mean()))
        sw = np.degrees(log.swing_rad[m])
        out[f"swing_max_{name}_deg"] = float(sw.max())
        out[f"swing_rms_{name}_deg"] = float(np.sqrt((sw ** 2).mean()))
    if diag is not None and len(diag):
        out["saturated_fraction"] = float(diag[:, cl.D_SAT].mean())
        out["max_rbf_weight_norm"] = float(diag[:, cl.D_WNORM:cl.D_WNORM + 6].max())
    return out
