"""Fault campaign: kill -9 of qball-sitl or qball-autopilot at random times of a flight.

The acceptance of the issue "Reliability and security": "Kill -9 of either process at random
times in 20 trials: the other side reports it within 1 s of sim time, nothing hangs, and a
restarted pair flies again." This script runs those 20 trials (alternating SITL and autopilot,
seeded random kill times during arming, climb, hold, landing and relaunch) through the real
processes on free loopback UDP ports, with the trial engine of
``tests/integration/test_kill_trials.py`` (which documents what each trial does and checks),
and prints per trial:

* which process was killed, at what sim time, in what flight phase and altitude;
* the detection delay, wall time from the SIGKILL to the survivor's report (SITL: its log line
  "HIL link lost", by the line's own timestamp; autopilot: STATUSTEXT "simulator link lost" as
  the ground station received it), also when the observer saw it and the autopilot's own log
  line. In lockstep the sim clock stops when the peer dies, so "1 s of sim time" is taken as
  the wall-time length of 1 s of sim time at the speed factor: 1 s / speed (1 s at --speed 1);
* the survivor's answer time on its MAVLink endpoint (SITL sim-control: HEARTBEAT +
  PARAM_VALUE; autopilot: HEARTBEAT + COMMAND_ACK), i.e. it does not hang;
* the recovery time: wall time from restarting the killed process until the pair flies again
  (armed, above 0.6 m), and whether a restarted autopilot took over in the air;
* PASS / FAIL (detected within the bound, survivor answered, pair flew again).

and a summary (min / median / max per killed process, margin to the bound, passes). A trial
that fails for anything but the bound ends that pair; the next trial starts a new pair on new
ports. Exit code 0 when every trial passed, 1 otherwise.

    python benchmarks/faults_kill.py [--trials 20] [--seed 1] [--speed 1] [--workdir DIR]
                                     [--sitl-arg=--link-timeout=0.5] [--autopilot-arg=...]

``--sitl-arg`` / ``--autopilot-arg`` (repeatable) pass options through to the processes, e.g.
to compare another ``qball-sitl --link-timeout``.
"""
from __future__ import annotations

import re
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "integration"))

from qball_common import cliargs as ca  # noqa: E402
from test_kill_trials import KillTrials, summary  # noqa: E402
from test_stack import GroundStation, Proc, Stack  # noqa: E402


class _Pair:
    """A Stack whose processes are all killed by :meth:`close`."""

    def __init__(self, workdir: Path, tag: str):
        self.procs: list[Proc] = []
        self.workdir = workdir
        self.tag = tag
        self.stack = Stack(self._start, workdir)
        self.gcs = GroundStation(self.stack.out_port, self.stack.gcs_port)

    def _start(self, name: str, argv: list[str]) -> Proc:
        safe = re.sub(r"[^A-Za-z0-9_.-]", "_", name)
        p = Proc(name, argv, self.workdir / f"{self.tag}-{len(self.procs):02d}-{safe}.log")
        self.procs.append(p)
        return p

    def close(self) -> None:
        for p in self.procs:
            p.kill()
        self.gcs.close()


def main(argv: list[str] | None = None) -> int:
    ap = ca.OneLineParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=ca.positive_int, default=20)
    ap.add_argument("--seed", type=ca.seed, default=1)
    ap.add_argument("--speed", type=ca.positive_float, default=1.0,
                   help="qball-sitl --speed (paced; the bound is 1 s / speed of wall time)")
    ap.add_argument("--workdir", type=Path, default=None,
                   help="keep the process logs here (default: a temporary directory)")
    ap.add_argument("--sitl-arg", action="append", default=[], metavar="ARG")
    ap.add_argument("--autopilot-arg", action="append", default=[], metavar="ARG")
    args = ap.parse_args(argv)
    if args.trials < 1 or not args.speed > 0:
        ap.error("--trials must be >= 1 and --speed > 0")

    tmp = None
    if args.workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="faults_kill-")
        workdir = Path(tmp.name)
    else:
        workdir = args.workdir
        workdir.mkdir(parents=True, exist_ok=True)
    print(f"{args.trials} kill -9 trials, seed {args.seed}, --speed {args.speed:g} (bound "
          f"{1 / args.speed:.3f} s wall = 1 s of sim time); sitl args {args.sitl_arg}, "
          f"autopilot args {args.autopilot_arg}; logs in {workdir}", flush=True)

    results = []
    pairs = 0
    pair = None
    trials = None
    t0 = time.monotonic()
    try:
        for i in range(args.trials):
            if trials is None:
                pairs += 1
                pair = _Pair(workdir, f"pair{pairs}")
                trials = KillTrials(pair.stack, pair.gcs, seed=args.seed * 1000 + pairs,
                                    speed=args.speed, say=lambda s: print(s, flush=True),
                                    sitl_args=tuple(args.sitl_arg),
                                    autopilot_args=tuple(args.autopilot_arg))
                try:
                    trials.start()
                except AssertionError as exc:
                    print(f"pair {pairs} did not start: {exc}", flush=True)
                    return 1
            r = trials.trial(i, ("sitl", "autopilot")[i % 2], raise_errors=False)
            results.append(r)
            if r.error:
                print(f"   pair {pairs} closed after the failure; the next trial starts a new "
                      f"one", flush=True)
                pair.close()
                pair, trials = None, None
        final = ""
        if trials is not None:
            try:
                final = f"the last pair hovers steadily at {trials.finish():.3f} m"
            except AssertionError as exc:
                final = f"the last pair does not hover steadily at 1 m: {exc}"
                results[-1].error = results[-1].error or "no steady hover at the end"
    finally:
        if pair is not None:
            pair.close()
        if tmp is not None:
            tmp.cleanup()
    wall = time.monotonic() - t0
    print()
    print(summary(results))
    print(f"{final}; {pairs} pair(s), {wall:.0f} s wall")
    return 0 if all(r.ok for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
