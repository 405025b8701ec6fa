"""In-process flights: the simulator and the flight core wired together in one process.

Orchestration is the only place allowed to import both ``sitl`` and ``autopilot``. The flight
core gets exactly the sensor frames the HIL bridge would carry (same layout, ENU/FLU), so an
in-process flight and a flight over UDP are the same flight up to the MAVLink wire's float32
rounding.

:func:`fly_paper` flies the paper's scenario (take-off, helix, wind from t = 15 s) and returns
the log and its metrics (mean |error| per axis over [5, 35] and [15, 35] s, swing statistics,
saturation fraction); :func:`flight_verdict` (re-exported from :mod:`gcs_tools.verdict`) says
whether such a flight failed, a controller fault included.
"""
from __future__ import annotations

import math
import threading
from collections import namedtuple
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from numba import njit

from qball_common.jit_inner import ERROR_MODEL

from autopilot.control import layout as cl
from autopilot.core import FlightCore, core_step
from autopilot.external_core import controller_gains, is_external, make_flight_core
from autopilot.estimator import N_INPUT
from autopilot.trajectory import paper_reference, paper_reference_array
from gcs_tools.verdict import (CONTROLLER_FAULT, DEFAULT_WINDOWS_S, FlightLimits,  # noqa: F401
                               PayloadAero,
                               Verdict, flight_verdict, quasi_static_rope_dir, rope_loaded,
                               swing_decomposition_deg, window_metrics)
from sitl import layout as sl
from sitl.params import SimConfig
from sitl.runner import run_closed_loop
from qball_common.controllers import DEFAULT_CONTROLLER, check_controller_spec
from qball_common.flightlog import FlightLog
from qball_common.paper import PAPER_DURATION_S, WIND_LEVELS_M_S, WIND_ONSET_S
from sitl.dynamics import advance_and_sense
from sitl.sensors import read_sensors, swing_angles, swing_rates
from sitl.simulation import Simulator, StreamBuffers

assert N_INPUT == sl.N_SENS, "autopilot sensor-input layout must mirror the simulator's"


@dataclass
class PaperFlight:
    controller: str
    wind: str
    seed: int
    log: FlightLog
    reference: np.ndarray  # (n, 10) at log.t_s
    diag: np.ndarray  # (n, N_DIAG) controller diagnostics
    metrics: dict = field(default_factory=dict)


@njit(cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
def truth_estimate(X, E, rope_length_m, aux):
    """Controller estimate vector from the simulator's true state and its auxiliary record
    (the vehicle's acceleration; experiments only)."""
    for i in range(3):
        E[cl.E_POS + i] = X[sl.X_POS + i]
        E[cl.E_VEL + i] = X[sl.X_VEL + i]
    w = X[sl.X_QUAT + 0]
    x = X[sl.X_QUAT + 1]
    y = X[sl.X_QUAT + 2]
    z = X[sl.X_QUAT + 3]
    E[cl.E_EUL + 0] = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    E[cl.E_EUL + 1] = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    E[cl.E_EUL + 2] = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    for i in range(3):
        E[cl.E_OMEGA + i] = X[sl.X_OMEGA + i]
    dx = X[sl.X_PPOS + 0] - X[sl.X_POS + 0]
    dy = X[sl.X_PPOS + 1] - X[sl.X_POS + 1]
    dz = X[sl.X_PPOS + 2] - X[sl.X_POS + 2]
    a, b = swing_angles(dx, dy, dz)
    ad, bd = swing_rates(dx, dy, dz, X[sl.X_PVEL + 0] - X[sl.X_VEL + 0],
                         X[sl.X_PVEL + 1] - X[sl.X_VEL + 1], X[sl.X_PVEL + 2] - X[sl.X_VEL + 2])
    E[cl.E_ALPHA] = a
    E[cl.E_BETA] = b
    E[cl.E_ALPHA_D] = ad
    E[cl.E_BETA_D] = bd
    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
    E[cl.E_TAUT] = 1.0 if X[sl.X_PPOS + 2] > 1e-6 and dist > rope_length_m - 0.01 else 0.0
    for i in range(3):
        E[cl.E_ACC + i] = aux[sl.A_ACCEL + i]


#: the flight logs a compiled flight writes, one row per control step: time (s), state X,
#: AUX, motor commands u and controller diagnostics D
FlightLogArrays = namedtuple("FlightLogArrays", "t_s state aux u diag")
#: the settings of a compiled flight: control steps, physics steps per control step, control
#: period (s), reference onset (s), truth instead of the estimator, rope length for the truth
#: estimate (m), first sensor-noise row
FlightRun = namedtuple("FlightRun", "n_ctrl n_sub dt_ctrl_s onset_s use_truth rope_m snoise_idx")


@njit(cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
def _fly_kernel(sim, core, logs, run):
    """The paper flight as one compiled loop: exactly the steps of ``run_closed_loop`` with
    the flight core as controller (same kernels, same noise streams, same order), without
    the Python call overhead. ``sim``: :data:`sitl.simulation.SimArrays`, ``core``:
    :data:`autopilot.core.CoreArrays`, ``logs``: :data:`FlightLogArrays`, ``run``:
    :data:`FlightRun` (numba types each group by its fields: one passed for another does not
    compile). Returns (control steps flown, status, sensor noise index)."""
    X = sim.X
    aux = sim.aux
    D = core.D
    u = core.u
    dt = sim.P[sl.P_DT]
    noise_idx = 0
    snoise_idx = run.snoise_idx
    for k in range(run.n_ctrl):
        t = X[sl.X_STEP] * dt
        paper_reference(t, run.onset_s, 0.0, core.R)
        if run.use_truth:
            truth_estimate(X, core.E, run.rope_m, sim.aux)
        core_step(core, sim.sens, run.dt_ctrl_s, True, not run.use_truth)
        noise_idx, snoise_idx, status = advance_and_sense(
            X, sim.P, sim.W, sim.TD, sim.noise, noise_idx, u, run.n_sub, aux, sim.MB,
            sim.scratch, sim.S, sim.SS, sim.snoise, snoise_idx, sim.sens)
        if status != 0:
            return k, status, snoise_idx
        logs.t_s[k] = X[sl.X_STEP] * dt
        for i in range(X.shape[0]):
            logs.state[k, i] = X[i]
        for i in range(aux.shape[0]):
            logs.aux[k, i] = aux[i]
        for i in range(4):
            logs.u[k, i] = u[i]
        for i in range(D.shape[0]):
            logs.diag[k, i] = D[i]
    return run.n_ctrl, 0, snoise_idx


#: the random-stream memory of this thread's compiled flights, reused from one flight to the
#: next (its simulator is discarded after the flight; campaigns fly many in one process)
_STREAMS = threading.local()


def _stream_buffers() -> StreamBuffers:
    buffers = getattr(_STREAMS, "buffers", None)
    if buffers is None:
        buffers = _STREAMS.buffers = StreamBuffers()
    return buffers


def paper_config(wind: str = "strong", seed: int = 0, /, **sections) -> SimConfig:
    """The simulator set-up of the paper's scenario: vehicle and payload on the ground, mean
    wind + Dryden turbulence from t = 15 s (MODEL.md defaults)."""
    if wind not in WIND_LEVELS_M_S:
        raise ValueError(f"wind must be one of {', '.join(WIND_LEVELS_M_S)}, got {wind!r}")
    base = {"wind": {"mean_speed_m_s": WIND_LEVELS_M_S[wind], "onset_s": WIND_ONSET_S},
            "sim": {"seed": seed}}
    for sec, vals in sections.items():
        base.setdefault(sec, {}).update(vals)
    return SimConfig().replace(**base)


def fly_paper(controller: str = DEFAULT_CONTROLLER, wind: str = "strong", seed: int = 0, *,
              onset_s: float = 0.0, swing_control: bool = True, estimator: str = "observer",
              control_rate_hz: float = 250.0, duration_s: float = PAPER_DURATION_S,
              sim_overrides: dict | None = None, gain_overrides: dict | None = None,
              compiled: bool = True) -> PaperFlight:
    """Fly the paper's scenario in-process and compute its metrics.

    ``estimator``: "observer" (the autopilot's estimator from sensor frames) or "truth".
    ``compiled``: run the whole flight as one compiled loop (same kernels, noise streams and
    order as the Python loop of ``sitl.runner.run_closed_loop``, bit-identical results; the
    tests check it); False runs the Python loop. ``controller``: bks, adp, rbf, or a controller
    of the user's own, ``module:Name`` / ``path/file.py:Name``
    (:mod:`autopilot.control.external`), which always flies the Python loop."""
    if estimator not in ("observer", "truth"):
        raise ValueError(f"estimator must be 'observer' or 'truth', got {estimator!r}")
    check_controller_spec(controller)  # a built-in name or module:Name, said so
    cfg = paper_config(wind, seed, **(sim_overrides or {}))
    sim = Simulator(cfg)
    gains = controller_gains(controller, SWG_ENABLE=1 if swing_control else 0,
                             **(gain_overrides or {}))
    core = make_flight_core(controller, gains, control_rate_hz,
                            use_estimator=(estimator == "observer"))
    compiled = compiled and not is_external(controller)
    n = int(round(duration_s * control_rate_hz))
    diag = np.zeros((n, cl.N_DIAG))
    R = core.R
    step = [0]
    use_truth = estimator == "truth"
    L_true = cfg.payload.rope_length_m  # truth means the simulated vehicle's own rope

    if compiled:
        log, diag = _fly_compiled(sim, core, n, onset_s, use_truth, L_true, control_rate_hz)
        ref = paper_reference_array(log.t_s, onset_s)
        flight = PaperFlight(controller, wind, seed, log, ref, diag)
        flight.metrics = flight_metrics(log, ref, flight.diag, aero=payload_aero(cfg))
        return flight

    fault: list[str] = []

    def ctrl(t_s: float, sens: np.ndarray) -> np.ndarray:
        paper_reference(t_s, onset_s, 0.0, R)
        if use_truth:
            truth_estimate(sim.X, core.E, L_true, sim.aux)
        core.step(sens, R, True)
        why = core.take_controller_fault()
        if why is not None and not fault:  # the built-in flies on; the flight has failed
            fault.append(f"{CONTROLLER_FAULT} at t = {t_s:.4f} s: {why}")
        k = step[0]
        if k < n:
            diag[k] = core.D
        step[0] = k + 1
        return core.u

    log = run_closed_loop(sim, ctrl, duration_s, control_rate_hz)
    if fault and log.error is None:
        log.error = fault[0]
    # the reference at the instant of each logged state
    ref = paper_reference_array(log.t_s, onset_s)
    flight = PaperFlight(controller, wind, seed, log, ref, diag[:len(log.t_s)])
    flight.metrics = flight_metrics(log, ref, flight.diag, aero=payload_aero(cfg))
    return flight


def _fly_compiled(sim: Simulator, core: FlightCore, n: int, onset_s: float, use_truth: bool,
                  rope_m: float, control_rate_hz: float) -> tuple[FlightLog, np.ndarray]:
    n_sub = int(round(sim.cfg.sim.physics_rate_hz / control_rate_hz))
    if n_sub < 1 or abs(sim.cfg.sim.physics_rate_hz / control_rate_hz - n_sub) > 1e-9:
        raise ValueError(f"control_rate_hz = {control_rate_hz} must divide the physics rate")
    # the simulator's arrays and its random streams, continued exactly as Simulator.step and
    # read_sensor_array would draw them (one sensor read before the loop, one per step)
    arrays, sidx = sim.begin_compiled_run(n * n_sub, n + 1, _stream_buffers())
    sidx = read_sensors(sim.X, sim.P, sim.S, sim.SS, sim.aux, sim.MB, arrays.snoise, sidx,
                        sim.sensor_array)
    logs = FlightLogArrays(np.empty(n), np.empty((n, sl.N_STATE)), np.empty((n, sl.N_AUX)),
                           np.empty((n, 4)), np.zeros((n, cl.N_DIAG)))
    run = FlightRun(n, n_sub, core.dt_s, onset_s, use_truth, rope_m, sidx)
    k, status, sidx = _fly_kernel(arrays, core.arrays, logs, run)
    # leave the simulator's stream bookkeeping where the Python path would have left it
    sim.end_compiled_run(k * n_sub + (n_sub if status else 0), sidx)
    error = None
    if status:
        error = f"t = {sim.t_s:.4f} s: {sl.STATUS_TEXT[status]} (compiled flight)"
    log = FlightLog(t_s=logs.t_s[:k], state=logs.state[:k], aux=logs.aux[:k], u=logs.u[:k],
                    error=error)
    return log, logs.diag[:k]


def is_controller_fault(error) -> bool:
    """Whether a flight's error says its controller of the user's own failed (raised, or gave
    no valid command: the built-in flew on), not that the flight diverged."""
    return isinstance(error, str) and error.startswith(CONTROLLER_FAULT)


def payload_aero(cfg: SimConfig) -> PayloadAero:
    """The simulated payload and air, for the quasi-static rope direction of the metrics."""
    return PayloadAero(mass_kg=cfg.payload.mass_kg, drag_area_m2=cfg.payload.drag_area_m2,
                       air_density_kg_m3=cfg.environment.air_density_kg_m3,
                       gravity_m_s2=cfg.environment.gravity_m_s2)


def flight_metrics(log: FlightLog, ref: np.ndarray, diag: np.ndarray | None = None,
                   windows: Sequence[tuple[float, float]] = DEFAULT_WINDOWS_S, *,
                   aero: PayloadAero | None = None) -> dict:
    """Metrics of one flight log (names: :mod:`gcs_tools.verdict`), per window [lo, hi] s
    (default the paper's [5, 35] and [15, 35] s: keys ``..._5_35_...``, ``..._15_35_...``):
    mean |error|, RMS and max error per axis, swing max/RMS (total rope angle from the
    vertical, deg) only while the rope is taut and the payload off the ground, and the
    fraction of the window left out of the swing; the dynamic swing (the rope's angle from
    its quasi-static direction, ``aero``: the simulated payload, default the simulator's) and
    the quasi-static angle's RMS, the floor any controller could reach; the saturation fraction and the largest
    RBF weight norm over the whole flight (with ``diag``); whether the flight diverged
    (``diverged``: the simulator stopped it early, or a non-finite state) and whether its
    controller of the user's own failed (``controller_fault``: ``log.error`` says when and
    why; the built-in flew on, so the flight neither diverged nor stopped). Judge it with
    :func:`flight_verdict` (a controller fault fails it)."""
    fault = is_controller_fault(log.error)
    out: dict = {"diverged": (log.error is not None and not fault)
                 or not bool(np.all(np.isfinite(log.state))),
                 "controller_fault": fault}
    qs_dir = quasi_static_rope_dir(log.state[:, sl.X_PVEL:sl.X_PVEL + 3],
                                   log.aux[:, sl.A_WIND:sl.A_WIND + 3], ref[:, cl.R_ACC:cl.R_ACC + 3],
                                   PayloadAero() if aero is None else aero)
    dyn_deg, qs_deg = swing_decomposition_deg(log.payload_pos_enu_m - log.pos_enu_m, qs_dir)
    out.update(window_metrics(log.t_s, ref[:, 0:3] - log.pos_enu_m, windows,
                              swing_deg=np.degrees(log.swing_rad),
                              swing_loaded=rope_loaded(log.aux),
                              swing_dyn_deg=dyn_deg, swing_qs_deg=qs_deg))
    if diag is not None and len(diag):
        out["saturated_fraction"] = float(diag[:, cl.D_SAT].mean())
        out["max_rbf_weight_norm"] = float(diag[:, cl.D_WNORM:cl.D_WNORM + 6].max())
    return out
