"""Where the in-process paper flight's time goes, part by part, against the physics kernel.

    python benchmarks/flight_breakdown.py [--repeats 9] [--duration-s 35] [--no-pin]

(``bench_closed_loop.py --breakdown`` prints the same after its own figures.) One flight of ``fly_paper`` is recorded (the
motor command, the sensor frame and the reference of every control step); then, with a fresh
simulator and flight core each time, the parts are replayed on their own with exactly the
inputs they had in the flight:

* ``noise``: the random streams the compiled flight draws before its loop
  (``Simulator.begin_compiled_run``: physics noise for 35,000 steps, sensor noise for 8,751
  reads);
* ``physics``: the flight's 35,000 physics steps, driven by the recorded motor commands, no
  sensor read (the same kernel ``advance_and_sense`` the flight runs);
* ``physics + sensors``: the same with the sensor read of every control step, as the flight
  does it; ``sensors`` is the difference;
* ``flight core``: the estimator, payload identification and cascade (``_core_step``) on the
  recorded sensor frames and references;
* the whole ``fly_paper`` call, and the physics kernel alone (the anchor, ``bench_sim.py``'s
  "kernel only").

The replays are checked against the flight: the replayed physics must end in the flight's
final state and the replayed core must give the flight's last motor command, bit for bit,
or the breakdown stops with an error. Times are the thread's CPU time (``time.thread_time``),
medians over the repeats, interleaved with the anchor.
"""
from __future__ import annotations

import os
import statistics
import time
from dataclasses import dataclass

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
from numba import njit  # noqa: E402

from autopilot.core import _core_step, core_step
from autopilot.external_core import controller_gains, make_flight_core
from autopilot.trajectory import paper_reference
from qball_flights import inprocess as ip
from sitl import layout as sl
from sitl.dynamics import advance_and_sense
from sitl.sensors import read_sensors
from sitl.simulation import Simulator  # noqa: E402
from qball_common import cliargs as ca  # noqa: E402

CONTROL_HZ = 250.0


@dataclass
class Recording:
    """One flight's inputs per control step: motor command (n, 4), sensor frame the core read
    (n, N_SENS), reference (n, N_REF); and the final simulator state and motor command."""
    u: np.ndarray
    sens: np.ndarray
    ref: np.ndarray
    final_state: np.ndarray
    final_u: np.ndarray


@njit(cache=True)
def _record(sim, core, n_ctrl, n_sub, dt_ctrl, snoise_idx, U, S, R):
    """The loop of ``qball_flights.inprocess._fly_kernel`` (observer estimator, onset 0), with
    each step's inputs recorded."""
    X = sim.X
    dt = sim.P[sl.P_DT]
    noise_idx = 0
    for k in range(n_ctrl):
        paper_reference(X[sl.X_STEP] * dt, 0.0, 0.0, core.R)
        S[k, :] = sim.sens
        R[k, :] = core.R
        core_step(core, sim.sens, dt_ctrl, True, True)
        U[k, :] = core.u
        noise_idx, snoise_idx, status = advance_and_sense(
            X, sim.P, sim.W, sim.TD, sim.noise, noise_idx, core.u, n_sub, sim.aux, sim.MB,
            sim.scratch, sim.S, sim.SS, sim.snoise, snoise_idx, sim.sens)
        if status != 0:
            return k
    return n_ctrl


@njit(cache=True)
def _replay_physics(sim, U, n_sub, snoise_idx, read, u):
    """The flight's physics steps on the recorded commands, with or without the sensor read."""
    noise_idx = 0
    no_read = sim.sens[:0]
    for k in range(U.shape[0]):
        for i in range(4):
            u[i] = U[k, i]
        out = sim.sens if read else no_read
        noise_idx, snoise_idx, status = advance_and_sense(
            sim.X, sim.P, sim.W, sim.TD, sim.noise, noise_idx, u, n_sub, sim.aux, sim.MB,
            sim.scratch, sim.S, sim.SS, sim.snoise, snoise_idx, out)
        if status != 0:
            return k
    return U.shape[0]


@njit(cache=True)
def _replay_core(core, S, R, dt):
    """The flight core's steps on the recorded sensor frames and references."""
    for k in range(S.shape[0]):
        for i in range(R.shape[1]):
            core.R[i] = R[k, i]
        _core_step(core.ES, core.Q, S[k], core.C, core.G, core.E, core.D, core.R, core.u, dt,
                   True, True)


def _fresh(controller: str, wind: str, seed: int, n: int, n_sub: int):
    cfg = ip.paper_config(wind, seed)
    sim = Simulator(cfg)
    gains = controller_gains(controller, SWG_ENABLE=1)
    core = make_flight_core(controller, gains, CONTROL_HZ, use_estimator=True)
    c0 = time.thread_time()
    arrays, sidx = sim.begin_compiled_run(n * n_sub, n + 1, ip._stream_buffers())
    t_noise = time.thread_time() - c0
    sidx = read_sensors(sim.X, sim.P, sim.S, sim.SS, sim.aux, sim.MB, arrays.snoise, sidx,
                        sim.sensor_array)
    return sim, core, arrays, sidx, t_noise


def record(controller: str, wind: str, seed: int, duration_s: float) -> Recording:
    n = int(round(duration_s * CONTROL_HZ))
    sim, core, arrays, sidx, _ = _fresh(controller, wind, seed, n, 4)
    U = np.zeros((n, 4))
    S = np.zeros((n, arrays.sens.shape[0]))
    R = np.zeros((n, core.R.shape[0]))
    k = _record(arrays, core.arrays, n, 4, core.dt_s, sidx, U, S, R)
    if k != n:
        raise RuntimeError(f"the recorded flight stopped at control step {k} of {n}")
    flight = ip.fly_paper(controller, wind, seed, duration_s=duration_s)
    if not (np.array_equal(flight.log.state[-1], sim.X) and np.array_equal(flight.log.u[-1],
                                                                           U[-1])):
        raise RuntimeError("the recording loop is not the compiled flight (fly_paper) any more")
    return Recording(U, S, R, sim.X.copy(), U[-1].copy())


def time_parts(rec: Recording, controller: str, wind: str, seed: int) -> dict[str, float]:
    """One measurement of each part (thread CPU time, s)."""
    n = rec.u.shape[0]
    out: dict[str, float] = {}
    for read, name in ((False, "physics"), (True, "physics + sensors")):
        sim, _, arrays, sidx, t_noise = _fresh(controller, wind, seed, n, 4)
        out["noise"] = t_noise
        u = np.zeros(4)
        c0 = time.thread_time()
        k = _replay_physics(arrays, rec.u, 4, sidx, read, u)
        out[name] = time.thread_time() - c0
        if k != n or not np.array_equal(sim.X, rec.final_state):
            raise RuntimeError(f"the {name} replay is not the flight's physics")
    _, core, _, _, _ = _fresh(controller, wind, seed, n, 4)
    c0 = time.thread_time()
    _replay_core(core.arrays, rec.sens, rec.ref, core.dt_s)
    out["flight core"] = time.thread_time() - c0
    if not np.array_equal(core.u, rec.final_u):
        raise RuntimeError("the flight core replay is not the flight's control")
    c0 = time.thread_time()
    ip.fly_paper(controller, wind, seed, duration_s=n / CONTROL_HZ)
    out["fly_paper"] = time.thread_time() - c0
    return out


def report(parts: list[dict[str, float]], kernel_cpu: list[float]) -> list[str]:
    """Lines of the breakdown: each part's median and its share of the kernel's median."""
    k = statistics.median(kernel_cpu)
    med = {name: statistics.median(p[name] for p in parts) for name in parts[0]}
    med["sensors"] = med["physics + sensors"] - med["physics"]
    accounted = med["noise"] + med["physics + sensors"] + med["flight core"]
    med["the rest (log, reference, metrics, set-up)"] = med["fly_paper"] - accounted
    lines = [f"breakdown of fly_paper (thread CPU, medians of {len(parts)} repeats; physics "
             f"kernel alone {k * 1e3:.1f} ms = 1.00):"]
    for name in ("noise", "physics", "sensors", "flight core",
                 "the rest (log, reference, metrics, set-up)", "fly_paper"):
        lines.append(f"  {name:<44s} {med[name] * 1e3:7.2f} ms  {med[name] / k:5.2f}")
    floor = med["noise"] + med["physics + sensors"]
    lines.append(f"  without any control, the flight's noise + physics + sensors alone: "
                 f"{floor / k:.2f} x the physics kernel")
    return lines


def measure(controller: str, wind: str, seed: int, repeats: int,
            duration_s: float) -> list[str]:
    """Record one flight, then replay its parts ``repeats`` times, each repeat after one run
    of the physics kernel alone (the anchor); the report's lines."""
    from bench_sim import kernel_only_s

    rec = record(controller, wind, seed, duration_s)
    time_parts(rec, controller, wind, seed)  # the replay kernels compiled or loaded
    parts, kernel_cpu = [], []
    for _ in range(repeats):
        kernel_cpu.append(kernel_only_s(duration_s)[1])
        parts.append(time_parts(rec, controller, wind, seed))
    return report(parts, kernel_cpu)


def main(argv: list[str] | None = None) -> int:
    from bench_closed_loop import _loadavg
    from bench_sim import _pin_to_one_core
    from qball_common.controllers import DEFAULT_CONTROLLER

    parser = ca.OneLineParser(
        description="The in-process paper flight (rbf, strong wind, observer) part by part "
                    "(noise, physics, sensor reads, flight core, the rest) against the physics "
                    "kernel alone, thread CPU time.")
    parser.add_argument("--repeats", type=ca.positive_int, default=9,
                        help="replays of each part (default 9)")
    parser.add_argument("--duration-s", type=ca.positive_float, default=35.0,
                        help="sim time of the flight, s (default 35, the paper's flight)")
    parser.add_argument("--no-pin", action="store_true", help="do not pin to one CPU core")
    args = parser.parse_args(argv)
    pin = "not pinned (--no-pin)" if args.no_pin else _pin_to_one_core()
    load = _loadavg()
    for line in measure(DEFAULT_CONTROLLER, "strong", 0, args.repeats, args.duration_s):
        print(line)
    print(f"{pin}; machine: {load} before, {_loadavg()} at the end")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
