"""Fuzzing every UDP endpoint of the stack during a flight, with its measured figures.

The paper's flight (``qball-autopilot --experiment paper``, strong wind, rbf, seed 0) through
``qball-sitl`` and ``qball-autopilot`` in lockstep at ``--speed``, while
:func:`qball_faults.fuzz.campaign.run_campaign` sends ``--count`` seeded hostile datagrams
(:mod:`qball_faults.fuzz`: random and oversized bytes, valid frames of random types with random
fields, mutated real frames) into each of the four endpoints, and ``--extra-count`` into each
of two extra streams (+), spread over sim time 0.5..30 s (the campaign of
tests/integration/test_fuzz.py):

* ``sitl-hil``: the SITL's HIL port, from other addresses than its autopilot's
* ``sitl-hil-peer`` (+): the SITL's HIL port, from its autopilot's address (an in-path tap)
* ``sitl-sim``: the SITL's sim-control port
* ``autopilot-gcs``: the autopilot's GCS link
* ``autopilot-hil``: the autopilot's HIL client, from its SITL's address (through the tap)
* ``autopilot-hil-foreign`` (+): the autopilot's HIL client port, from other addresses
  (CRC-valid sensor frames included: the client must receive nothing from them)

Printed: datagrams per stream, send rate, kernel drops, each endpoint's counters (the exit log
lines of both processes), signing counters, exit codes, tracebacks, "HIL link lost" warnings,
the flight's tracking errors against the same flight flown in-process, and the wall times.
Exit code 0 when nothing crashed or hung and the flight error is within 10 % of the reference.

    python benchmarks/faults_fuzz.py [--count 101000] [--extra-count 20000] [--speed 2]
                                     [--signed] [--seed 0]
                                     [--stream NAME ...] [--avoid STREAM:MESSAGE ...]
                                     [--workdir DIR]
"""
from __future__ import annotations

import math
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from qball_common import cliargs as ca  # noqa: E402
from qball_faults.fuzz.campaign import (STREAMS, CampaignOptions, format_result,  # noqa: E402
                                        run_campaign)


def main(argv: list[str] | None = None) -> int:
    ap = ca.OneLineParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=ca.nonneg_int, default=101_000, help="datagrams per endpoint")
    ap.add_argument("--extra-count", type=ca.nonneg_int, default=20_000,
                    help="datagrams in each of the streams sitl-hil-peer, autopilot-hil-foreign")
    ap.add_argument("--seed", type=ca.seed, default=0, help="fuzz seed")
    ap.add_argument("--flight-seed", type=ca.seed, default=0, help="the SITL's --seed")
    ap.add_argument("--speed", type=ca.positive_float, default=2.0,
                    help="sim speed factor (lockstep: the flight is the same at any speed)")
    ap.add_argument("--signed", action="store_true",
                    help="MAVLink 2 signing on the GCS link and the sim-control endpoint "
                         "(then CRC-valid commands are in their streams)")
    ap.add_argument("--stream", action="append", choices=STREAMS, default=None,
                    help="fuzz only these streams (repeatable; default all)")
    ap.add_argument("--avoid", action="append", default=[], metavar="STREAM:MESSAGE",
                    help="keep a message type out of a stream (e.g. to bisect a crash)")
    ap.add_argument("--max-rate", type=ca.rate_hz, default=20_000.0, help="per stream, Hz")
    ap.add_argument("--workdir", type=Path, default=None,
                    help="logs, truth log and key here (default: a temporary directory)")
    args = ap.parse_args(argv)
    avoid: dict[str, list[str]] = {}
    for item in args.avoid:
        stream, _, msg = item.partition(":")
        if stream not in STREAMS or not msg:
            ap.error(f"--avoid {item!r}: expected STREAM:MESSAGE, STREAM one of "
                     f"{', '.join(STREAMS)}")
        avoid.setdefault(stream, []).append(msg)
    with tempfile.TemporaryDirectory(prefix="faults_fuzz_") as tmp:
        work = args.workdir or Path(tmp)
        extra = {"sitl-hil-peer": args.extra_count, "autopilot-hil-foreign": args.extra_count}
        opts = CampaignOptions(workdir=work, count=args.count, counts=extra, seed=args.seed,
                               flight_seed=args.flight_seed, speed=args.speed,
                               signed=args.signed, max_rate_hz=args.max_rate,
                               streams=tuple(args.stream or STREAMS),
                               avoid={k: tuple(v) for k, v in avoid.items()})
        res = run_campaign(opts, progress=lambda text: print(f"  .. {text}", flush=True))
        print(format_result(res))
        crashed = res.crashed
        errors = [k for k in res.ref_metrics if k.startswith("mean_abs_err_")]
        within = bool(errors) and all(
            abs(res.metrics.get(k, math.inf) - res.ref_metrics[k])
            <= 0.10 * abs(res.ref_metrics[k]) for k in errors)
        hang = "yes: " + res.timed_out if res.timed_out else "no"
        print(f"verdict: crashed {crashed or 'none'}"
              f"{' (' + res.aborted + ')' if res.aborted else ''}, hang {hang}, flight "
              f"error within 10 % of the reference: {within}, logs in "
              f"{work if args.workdir else '(temporary)'}")
        ok = not crashed and not res.timed_out and res.flight_finished and within
        return 0 if ok and not math.isnan(res.worst_metric_rel) else 1


if __name__ == "__main__":
    sys.exit(main())
