"""Physics throughput of the simulator core: steps per second for one vehicle on one core.

Scenario: the QBall2 with the payload hanging, hovering at the trim command at 1 m, in the
paper's strong wind (6.7 m/s mean with MIL-F-8785C turbulence, switched on at 15 s), so every
part of the step pipeline (wind, drag, rope, motors, attitude, RK4, events, mocap sampling)
runs. 35 s of flight at 1 kHz (35 000 physics steps) are flown

* kernel only: one ``Simulator.step(u, 35000)`` call (the compiled loop; the Python side only
  refills the noise block every 8192 steps);
* with sensors: ``Simulator.step_and_read(u, 4)`` at 250 Hz (4 physics steps and one sensor
  frame per call), the way the in-process runner and the HIL bridge drive it.

Each is repeated (fresh simulator each time) and the best and the median are printed. The time
numba needs before the first step (compiling the kernels, or loading them from its on-disk
cache) is measured and printed separately; ``--cold`` points numba at an empty cache
directory so that it is a real compile.

    python benchmarks/bench_sim.py [--repeats 7] [--duration-s 35] [--cold] [--no-pin]
"""
from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time

from qball_common import cliargs as ca

# one core: keep the numerical libraries single-threaded (set before numpy is imported)
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

PHYSICS_HZ = 1000.0
CONTROL_HZ = 250.0


def _pin_to_one_core() -> str:
    if not hasattr(os, "sched_setaffinity"):
        return "not pinned (no sched_setaffinity on this platform)"
    cpus = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpus[0]})
    return f"pinned to CPU {cpus[0]}"


def _make_sim(Simulator, SimConfig, hover_command):
    import numpy as np

    cfg = SimConfig().replace(
        wind={"mean_speed_m_s": 6.7, "onset_s": 15.0, "turbulence": True},
        initial={"position_enu_m": [0.0, 0.0, 1.0], "payload": "hanging"},
        sim={"physics_rate_hz": PHYSICS_HZ, "seed": 1})
    sim = Simulator(cfg)
    u = np.full(4, hover_command(cfg))
    sim.set_state(thrust_n=u * cfg.vehicle.max_thrust_n)
    return sim, u


def kernel_only_s(duration_s: float = 35.0) -> tuple[float, float]:
    """(wall, CPU) time in s of the "kernel only" case: one ``Simulator.step(u, n)`` call over
    ``duration_s`` of sim time on a fresh simulator (hover in the strong wind, as above). The
    closed-loop benchmark measures it interleaved with its flights as their anchor. The CPU
    time is this thread's (``time.thread_time``): on a shared machine it leaves out the time
    the thread waited for a core."""
    from sitl.params import SimConfig
    from sitl.simulation import Simulator, hover_command

    sim, u = _make_sim(Simulator, SimConfig, hover_command)
    n_steps = int(round(duration_s * PHYSICS_HZ))
    c0 = time.thread_time()
    t0 = time.perf_counter()
    sim.step(u, n_steps)
    return time.perf_counter() - t0, time.thread_time() - c0


def _kernel_dispatchers():
    from sitl import dynamics, sensors

    # the cached kernels the steps run (their helpers are not cached: qball_common.jit_inner)
    groups = ((dynamics, ("advance_and_sense", "rope_is_taut")), (sensors, ("read_sensors",)))
    return {name: getattr(mod, name) for mod, names in groups for name in names}


def main(argv: list[str] | None = None) -> int:
    parser = ca.OneLineParser(
        description="Physics steps per second of the simulator core (one vehicle, one core).")
    parser.add_argument("--repeats", type=ca.positive_int, default=7, help="runs per case (default 7)")
    parser.add_argument("--duration-s", type=ca.positive_float, default=35.0,
                        help="sim time per run, s (default 35, the paper's flight)")
    parser.add_argument("--cold", action="store_true",
                        help="compile the kernels into an empty cache (measures a real compile)")
    parser.add_argument("--no-pin", action="store_true", help="do not pin to one CPU core")
    args = parser.parse_args(argv)
    if args.repeats < 1 or not args.duration_s > 0.0:
        parser.error("--repeats must be >= 1 and --duration-s > 0")

    cold_dir = None
    if args.cold:
        cold_dir = tempfile.TemporaryDirectory(prefix="numba-cold-")
        os.environ["NUMBA_CACHE_DIR"] = cold_dir.name
    pin = "not pinned (--no-pin)" if args.no_pin else _pin_to_one_core()

    t0 = time.perf_counter()
    import numpy as np

    from sitl.params import SimConfig
    from sitl.simulation import Simulator, hover_command
    t_import = time.perf_counter() - t0

    # --- numba: compile or load from cache (first call of every kernel) ---
    t0 = time.perf_counter()
    sim, u = _make_sim(Simulator, SimConfig, hover_command)
    sim.step(u, 1)
    sim.step_and_read(u, 4)
    t_jit = time.perf_counter() - t0
    hits = misses = 0
    for disp in _kernel_dispatchers().values():
        hits += sum(disp.stats.cache_hits.values())
        misses += sum(disp.stats.cache_misses.values())

    n_steps = int(round(args.duration_s * PHYSICS_HZ))
    n_sub = int(round(PHYSICS_HZ / CONTROL_HZ))
    n_calls = n_steps // n_sub

    kernel_rates, sensed_rates = [], []
    for _ in range(args.repeats):
        kernel_rates.append(n_steps / kernel_only_s(args.duration_s)[0])

        sim, u = _make_sim(Simulator, SimConfig, hover_command)
        step_and_read = sim.step_and_read
        t0 = time.perf_counter()
        for _ in range(n_calls):
            step_and_read(u, n_sub)
        sensed_rates.append(n_calls * n_sub / (time.perf_counter() - t0))
        assert np.isfinite(sim.X).all()

    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, "
          f"numba {__import__('numba').__version__}; {pin}")
    print(f"import of sitl.simulation: {t_import:.3f} s")
    source = (f"compiled {misses} kernel signature(s)" if misses
              else f"loaded {hits} kernel signature(s) from the cache")
    print(f"numba before the first step: {t_jit:.3f} s ({source})")
    print(f"flight: {args.duration_s:g} s at {PHYSICS_HZ:g} Hz = {n_steps} physics steps, "
          f"{args.repeats} runs, wind 6.7 m/s + turbulence from 15 s, payload hanging")
    for name, rates in (("kernel only (step)", kernel_rates),
                        (f"step_and_read at {CONTROL_HZ:g} Hz", sensed_rates)):
        best, med = max(rates), statistics.median(rates)
        print(f"  {name:<26s} best {best:12,.0f} steps/s   median {med:12,.0f} steps/s   "
              f"(x{best / PHYSICS_HZ:,.0f} real time, {args.duration_s:g} s of flight in "
              f"{n_steps / best * 1e3:.1f} ms)")
    if cold_dir is not None:
        cold_dir.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
