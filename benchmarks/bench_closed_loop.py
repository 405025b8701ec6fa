"""Closed-loop throughput: the paper's flight in-process, simulator + flight core on one core.

Scenario: ``qball_flights.inprocess.fly_paper("rbf", "strong", estimator="observer")``: take-off,
helix, 6.7 m/s wind with MIL-F-8785C turbulence from 15 s; physics at 1 kHz (RK4), the
autopilot's estimator + RBF-IBKS cascade at 250 Hz on the simulator's sensor frames; 35 s of
sim time. Printed:

* numba before the first step (compiling the kernels, or loading them from the on-disk
  cache; ``--cold`` points numba at an empty cache directory so that it is a real compile),
  with the number of kernel signatures compiled / loaded;
* one flight: wall time, best and median of ``--repeats`` runs, and the real-time factor
  (sim time / wall time), for the whole ``fly_paper`` call (loop + log + metrics) and for the
  bare loop (``run_closed_loop`` with the flight core, no metrics);
* the anchor, measured in the same run, interleaved with those repeats: the physics kernel
  alone for the same number of physics steps (``bench_sim.py``'s "kernel only" case, one
  ``Simulator.step`` call), and the median (and range) over the repeats of the ratio
  fly_paper / kernel, printed as "... x the physics kernel" (the machine's speed drifts
  between runs; the ratio of neighbours does not), of wall time and of the thread's CPU time
  (which leaves out the waits for a core of a shared machine);
* ``--flights`` flights back to back in this process (seeds 0, 1, ...): flights per second.

* with ``--breakdown``: the flight's parts replayed on their own with the inputs they had in
  the flight (noise, physics, sensor reads, flight core: ``flight_breakdown.py``), each against
  the same anchor.

    python benchmarks/bench_closed_loop.py [--repeats 7] [--flights 20] [--cold] [--no-pin]
        [--breakdown]
"""
from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from bench_sim import kernel_only_s  # noqa: E402
from qball_common import cliargs as ca  # noqa: E402
from qball_common.controllers import DEFAULT_CONTROLLER  # noqa: E402

CONTROL_HZ = 250.0
CONTROLLER = DEFAULT_CONTROLLER
WIND = "strong"


def _pin_to_one_core() -> str:
    if not hasattr(os, "sched_setaffinity"):
        return "not pinned (no sched_setaffinity on this platform)"
    cpus = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpus[0]})
    return f"pinned to CPU {cpus[0]}"


def _cache_stats() -> tuple[int, int]:
    """(cache hits, cache misses) over every numba kernel of the simulator and the autopilot."""
    from numba.core.registry import CPUDispatcher

    import autopilot.control.laws
    import autopilot.core
    import autopilot.estimator
    import autopilot.trajectory
    import sitl.dynamics
    import sitl.sensors
    import sitl.turbulence

    hits = misses = 0
    seen = set()
    for mod in (sitl.dynamics, sitl.sensors, sitl.turbulence, autopilot.control.laws,
                autopilot.estimator, autopilot.trajectory, autopilot.core):
        for obj in vars(mod).values():
            if isinstance(obj, CPUDispatcher) and id(obj) not in seen:
                seen.add(id(obj))
                hits += sum(obj.stats.cache_hits.values())
                misses += sum(obj.stats.cache_misses.values())
    return hits, misses


def _bare_loop(duration_s: float, seed: int) -> float:
    """The closed loop alone (no reference array, no metrics); returns the wall time."""
    from autopilot.control.params import variant_gains
    from autopilot.core import FlightCore
    from autopilot.trajectory import paper_reference
    from qball_flights.inprocess import paper_config
    from sitl.runner import run_closed_loop
    from sitl.simulation import Simulator

    sim = Simulator(paper_config(WIND, seed))
    core = FlightCore(variant_gains(CONTROLLER), CONTROL_HZ)
    R = core.R
    step = core.step

    def ctrl(t_s, sens):
        paper_reference(t_s, 0.0, 0.0, R)
        step(sens, R, True)
        return core.u

    t0 = time.perf_counter()
    log = run_closed_loop(sim, ctrl, duration_s, CONTROL_HZ)
    wall = time.perf_counter() - t0
    if log.error is not None:
        raise RuntimeError(f"benchmark flight failed: {log.error}")
    return wall


def _summary(name: str, walls: list[float], duration_s: float) -> str:
    best, med = min(walls), statistics.median(walls)
    return (f"  {name:<34s} best {best * 1e3:8.1f} ms  median {med * 1e3:8.1f} ms  "
            f"(range {best * 1e3:.1f}-{max(walls) * 1e3:.1f})   "
            f"real-time factor best x{duration_s / best:6.1f}  median x{duration_s / med:6.1f}")


def _loadavg() -> str:
    try:
        with open("/proc/loadavg") as fh:
            return "load average " + " ".join(fh.read().split()[:3])
    except OSError:
        return "load average not available"


def main(argv: list[str] | None = None) -> int:
    parser = ca.OneLineParser(
        description="Wall time and real-time factor of the in-process closed-loop paper flight "
                    "(physics 1 kHz + control 250 Hz, rbf, strong wind, observer).")
    parser.add_argument("--repeats", type=ca.positive_int, default=7, help="runs per case (default 7)")
    parser.add_argument("--flights", type=ca.positive_int, default=20,
                        help="flights back to back for the flights/s figure (default 20)")
    parser.add_argument("--duration-s", type=ca.positive_float, default=35.0,
                        help="sim time per flight, s (default 35, the paper's flight)")
    parser.add_argument("--cold", action="store_true",
                        help="compile the kernels into an empty cache (measures a real compile)")
    parser.add_argument("--no-pin", action="store_true", help="do not pin to one CPU core")
    parser.add_argument("--breakdown", action="store_true",
                        help="also replay the flight's parts on their own (noise, physics, "
                             "sensors, flight core) against the physics kernel "
                             "(flight_breakdown.py)")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.flights < 1 or not args.duration_s > 0.0:
        parser.error("--repeats and --flights must be >= 1 and --duration-s > 0")

    cold_dir = None
    if args.cold:
        cold_dir = tempfile.TemporaryDirectory(prefix="numba-cold-")
        os.environ["NUMBA_CACHE_DIR"] = cold_dir.name
    pin = "not pinned (--no-pin)" if args.no_pin else _pin_to_one_core()

    t0 = time.perf_counter()
    import numpy as np

    from qball_flights.inprocess import fly_paper
    t_import = time.perf_counter() - t0

    # --- numba: compile or load from cache (first call of every kernel on the path) ---
    t0 = time.perf_counter()
    fly_paper(CONTROLLER, WIND, 0, duration_s=0.1)
    kernel_only_s(0.1)
    t_jit = time.perf_counter() - t0
    hits, misses = _cache_stats()
    load_before = _loadavg()

    # interleaved: the physics kernel alone, the whole flight, the bare loop; one of each per
    # repeat, so that the ratio compares neighbours in time
    whole, bare, kernel = [], [], []
    whole_cpu, kernel_cpu = [], []
    metrics = None
    for _ in range(args.repeats):
        wall, cpu = kernel_only_s(args.duration_s)
        kernel.append(wall)
        kernel_cpu.append(cpu)
        c0 = time.thread_time()
        t0 = time.perf_counter()
        f = fly_paper(CONTROLLER, WIND, 0, duration_s=args.duration_s)
        whole.append(time.perf_counter() - t0)
        whole_cpu.append(time.thread_time() - c0)
        metrics = f.metrics
        bare.append(_bare_loop(args.duration_s, 0))

    t0 = time.perf_counter()
    diverged = 0
    for seed in range(args.flights):
        f = fly_paper(CONTROLLER, WIND, seed, duration_s=args.duration_s)
        diverged += bool(f.metrics["diverged"])
    t_batch = time.perf_counter() - t0

    n_ctrl = int(round(args.duration_s * CONTROL_HZ))
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, "
          f"numba {__import__('numba').__version__}; {pin}")
    print(f"import of qball_flights.inprocess (simulator + autopilot): {t_import:.3f} s")
    source = (f"compiled {misses} kernel signature(s), loaded {hits}" if misses
              else f"loaded {hits} kernel signature(s) from the cache")
    print(f"numba before the first step: {t_jit:.3f} s ({source})")
    print(f"flight: {CONTROLLER}, wind {WIND}, observer, {args.duration_s:g} s = "
          f"{n_ctrl} control steps at {CONTROL_HZ:g} Hz, {n_ctrl * 4} physics steps at 1 kHz; "
          f"{args.repeats} runs")
    print(_summary("fly_paper (loop + log + metrics)", whole, args.duration_s))
    print(_summary("closed loop only", bare, args.duration_s))
    print(_summary("physics kernel alone (bench_sim)", kernel, args.duration_s))
    for what, num, den in (("wall", whole, kernel), ("CPU", whole_cpu, kernel_cpu)):
        ratios = sorted(w / k for w, k in zip(num, den))
        print(f"  fly_paper = median {statistics.median(ratios):.2f} x the physics kernel "
              f"({what} time; range {ratios[0]:.2f}-{ratios[-1]:.2f} over {len(ratios)} "
              f"interleaved repeats of {n_ctrl * 4} physics steps; kernel median "
              f"{statistics.median(den) * 1e3:.1f} ms, fly_paper {statistics.median(num) * 1e3:.1f} ms)")
    best = min(bare)
    print(f"  per control step (loop only, best): {best / n_ctrl * 1e6:.1f} us")
    print(f"{args.flights} flights back to back (seeds 0..{args.flights - 1}): "
          f"{t_batch:.2f} s = {args.flights / t_batch:.2f} flights/s on one core "
          f"({diverged} diverged)")
    print(f"machine: {load_before} before the repeats, {_loadavg()} at the end")
    if metrics is not None:
        print(f"  seed 0 check: mean |error| x {metrics['mean_abs_err_x_5_35_m'] * 100:.2f} cm, "
              f"y {metrics['mean_abs_err_y_5_35_m'] * 100:.2f} cm over [5, 35] s")
    if args.breakdown:
        for line in _breakdown(args.repeats, args.duration_s):
            print(line)
    if cold_dir is not None:
        cold_dir.cleanup()
    return 0


def _breakdown(repeats: int, duration_s: float) -> list[str]:
    """The flight's parts replayed on their own, interleaved with the physics kernel."""
    import flight_breakdown

    return (flight_breakdown.measure(CONTROLLER, WIND, 0, repeats, duration_s)
            + [f"machine: {_loadavg()} after the breakdown"])

if __name__ == "__main__":
    raise SystemExit(main())
