"""Every fault-injection campaign of the issue "Reliability and security", one after the other.

    python benchmarks/fault_injection.py [--only lossy,fuzz,kill] [--quick]

* ``lossy`` (benchmarks/faults_lossy.py): 100 uploads + downloads of the 200-item spiral
  through qball-netem at 30 % loss each way; the lockstep paper flight at 10 % HIL loss
  against the loss-free one.
* ``fuzz`` (benchmarks/faults_fuzz.py): >= 100,000 random and mutated datagrams into every UDP
  endpoint during a flight; crashes, hangs, counters, flight error against the reference.
  ``fuzz-signed``: the same into the signing endpoints (GCS link, sim-control) with
  ``--signing-key``, CRC-valid unsigned commands included: none may be obeyed.
* ``kill`` (benchmarks/faults_kill.py): 20 kill -9 trials of either process at random times;
  detection delay, survivor alive, restarted pair flies.

Each campaign prints its own figures; this script adds the wall time and exit code of each
and exits non-zero when any failed. ``--quick`` runs each with a fraction of its trials (a
smoke run, not the acceptance figures).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from qball_common import cliargs as ca
from qball_common.proctree import ChildProcess

HERE = Path(__file__).resolve().parent
CAMPAIGNS = {
    "lossy": ("faults_lossy.py", [], ["--trials", "10"]),
    "fuzz": ("faults_fuzz.py", [], ["--count", "20000", "--extra-count", "5000"]),
    "fuzz-signed": ("faults_fuzz.py", ["--signed", "--stream", "sitl-sim", "--stream",
                                       "autopilot-gcs"],
                    ["--signed", "--stream", "sitl-sim", "--stream", "autopilot-gcs",
                     "--count", "20000"]),
    "kill": ("faults_kill.py", ["--trials", "20"], ["--trials", "4"]),
}


def main(argv: list[str] | None = None) -> int:
    ap = ca.OneLineParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", default=",".join(CAMPAIGNS),
                    help=f"comma-separated campaigns (default all: {','.join(CAMPAIGNS)})")
    ap.add_argument("--quick", action="store_true", help="fewer trials: a smoke run")
    args = ap.parse_args(argv)
    names = [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = [n for n in names if n not in CAMPAIGNS]
    if unknown:
        ap.error(f"unknown campaign(s) {', '.join(unknown)}; choose from {', '.join(CAMPAIGNS)}")
    results = []
    for name in names:
        script, full, quick = CAMPAIGNS[name]
        cmd = [sys.executable, str(HERE / script), *(quick if args.quick else full)]
        print(f"=== {name}: {' '.join(cmd[1:])}", flush=True)
        t0 = time.monotonic()
        # its output is ours; in our process group, so Ctrl-C stops it with us
        code = ChildProcess(name, cmd, new_session=False).start().wait()
        results.append((name, code, time.monotonic() - t0))
    print("=== summary")
    for name, code, wall in results:
        print(f"  {name:<6} {'ok' if code == 0 else f'FAILED (exit {code})':<16} {wall:7.1f} s")
    return 0 if all(code == 0 for _, code, _ in results) else 1


if __name__ == "__main__":
    sys.exit(main())
