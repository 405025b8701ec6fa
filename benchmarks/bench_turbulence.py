"""Speed of the Dryden turbulence generator: ``sitl.turbulence.generate`` for 2e6 steps.

The timing goal that used to be a unit test ("2e6 steps in under a second", about 0.3 s on
this project's 2-core CI machine class): a test on a shared machine cannot time it honestly,
so the figure is printed here. Scenario: the strong-wind case (W20 = 6.7 m/s at the MIL-F-8785C
low-altitude scales for 0.5 m), 1 ms steps. The first call (compiling the kernel, or loading
it from numba's on-disk cache) is timed separately; then each repeat generates the whole
series with its own seed, and the best and the median are printed.

    python benchmarks/bench_turbulence.py [--steps 2000000] [--repeats 7]
"""
from __future__ import annotations

import os
import statistics
import sys
import time

from qball_common import cliargs as ca

# one core: keep the numerical libraries single-threaded (set before numpy is imported)
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

W20_M_S = 6.7  # strong wind: the advection speed is the mean wind
ALTITUDE_M = 0.5
DT_S = 1e-3


def main(argv: list[str] | None = None) -> int:
    parser = ca.OneLineParser(
        description="Steps per second of the Dryden turbulence generator (one core).")
    parser.add_argument("--steps", type=ca.positive_int, default=2_000_000,
                        help="steps per run (default 2000000)")
    parser.add_argument("--repeats", type=ca.positive_int, default=7,
                        help="runs (default 7)")
    args = parser.parse_args(argv)

    import numpy as np

    from sitl.turbulence import dryden_discrete, generate, mil_8785c_low_altitude

    disc = dryden_discrete(mil_8785c_low_altitude(ALTITUDE_M, W20_M_S), W20_M_S, DT_S)
    t0 = time.perf_counter()
    generate(disc, 10, seed=0)
    t_first = time.perf_counter() - t0
    walls = []
    for seed in range(1, args.repeats + 1):
        t0 = time.perf_counter()
        y = generate(disc, args.steps, seed=seed)
        walls.append(time.perf_counter() - t0)
        assert y.shape == (args.steps, 3) and np.isfinite(y).all()
    best, med = min(walls), statistics.median(walls)
    load = f"; load average {os.getloadavg()[0]:.2f}" if hasattr(os, "getloadavg") else ""
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, "
          f"numba {__import__('numba').__version__}{load}")
    print(f"first call (compile or cache load): {t_first:.3f} s")
    print(f"generate {args.steps} steps of {DT_S * 1e3:g} ms, {args.repeats} runs: best "
          f"{best:.3f} s, median {med:.3f} s ({args.steps / best:,.0f} steps/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
