"""``qball-autopilot``: the flight stack as a process (HIL link to qball-sitl, GCS link)."""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading


def _hostport(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not (0 < int(port) < 65536):
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host or "127.0.0.1", int(port)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="qball-autopilot",
        description="QBall2 flight stack: estimator, Bks/Adp/RBF-IBKS cascade, commander, "
                    "MAVLink GCS link; flies qball-sitl over the MAVLink HIL link in lockstep.")
    p.add_argument("--instance", type=int, default=0,
                   help="instance i: SITL port 4560+i, GCS output 14550+i, GCS port 18570+i, "
                        "system id 1+i (default 0)")
    p.add_argument("--sitl", type=_hostport, default=None,
                   help="HIL endpoint of qball-sitl (default 127.0.0.1:4560+i)")
    p.add_argument("--gcs-port", type=int, default=None,
                   help="local UDP port of the GCS link (default 18570+i)")
    p.add_argument("--out", type=_hostport, action="append", default=None,
                   help="send GCS telemetry to HOST:PORT (repeatable; default 127.0.0.1:14550+i; "
                        "add 127.0.0.1:14540+i for MAVSDK)")
    p.add_argument("--bind", default="127.0.0.1", help="local address (default 127.0.0.1)")
    p.add_argument("--controller", choices=("bks", "adp", "rbf"), default="rbf")
    p.add_argument("--hil-rate", type=float, default=250.0, help="HIL/control rate, Hz (default 250)")
    p.add_argument("--speed", default="1", help="sim speed factor of the SITL (informational: "
                   "scales nothing in control; the GCS-loss timeout runs on the wall clock)")
    p.add_argument("--experiment", choices=("paper", "paper-smooth"), default=None,
                   help="arm at t = 0 and fly the paper's scenario (as the in-process runner does)")
    p.add_argument("--params", default=None, help="parameter file to load at start")
    p.add_argument("--tlog", default=None, help="write a MAVLink telemetry log (.tlog)")
    p.add_argument("--zenoh", default=None, metavar="ENDPOINT",
                   help="publish controller internals on the zenoh bus (e.g. tcp/127.0.0.1:7447)")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key of the GCS link (64 hex characters, 32 bytes, or a "
                        "passphrase as MAVProxy's 'signing setup'): sign everything, obey only "
                        "signed commands (qball-gcs signing keygen makes one)")
    p.add_argument("--hil-timeout", type=float, default=None, metavar="S",
                   help="report the simulator link lost after this much wall time without a "
                        "sensor frame (default 0.5 / speed, at least 0.2)")
    p.add_argument("--realtime", action="store_true",
                   help="ask for real-time scheduling (SCHED_FIFO, else nice -10; needs the "
                        "privilege, says so otherwise): steadier lockstep on a busy machine")
    p.add_argument("--identity", choices=("px4", "generic"), default="px4",
                   help="what the HEARTBEAT says the autopilot is: px4 (default: QGroundControl "
                        "and MAVProxy use their PX4 support, mode names, guided actions) or "
                        "generic (MAV_AUTOPILOT_GENERIC)")
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO),
                        format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    from .app import Autopilot, AutopilotOptions
    try:
        speed = float("inf") if args.speed == "max" else float(args.speed)
    except ValueError:
        print(f"qball-autopilot: --speed must be a number or 'max', got {args.speed!r}", file=sys.stderr)
        return 2
    if args.hil_timeout is not None and not (0.0 < args.hil_timeout < float("inf")):
        print(f"qball-autopilot: --hil-timeout must be a positive number of seconds, got "
              f"{args.hil_timeout}", file=sys.stderr)
        return 2
    opts = AutopilotOptions(
        instance=args.instance,
        sitl_host=args.sitl[0] if args.sitl else "127.0.0.1",
        sitl_port=args.sitl[1] if args.sitl else None,
        bind_host=args.bind, gcs_port=args.gcs_port, gcs_outputs=args.out,
        controller=args.controller, hil_rate_hz=args.hil_rate, speed_factor=speed,
        experiment=args.experiment, params_file=args.params, tlog_path=args.tlog,
        zenoh=args.zenoh, signing_key_file=args.signing_key, hil_timeout_s=args.hil_timeout,
        identity=args.identity)
    try:
        ap = Autopilot(opts)
    except (ValueError, KeyError, OSError) as exc:
        print(f"qball-autopilot: {exc}", file=sys.stderr)
        return 2
    if args.realtime:
        from qball_common.realtime import raise_priority
        logging.getLogger("autopilot.cli").info("scheduling: %s", raise_priority())
    stop = threading.Event()

    def _stop(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    return ap.run(stop)


if __name__ == "__main__":
    sys.exit(main())
