"""``qball-autopilot``: the flight stack as a process (HIL link to qball-sitl, GCS link)."""
from __future__ import annotations

import argparse
import errno
import logging
import sys

from qball_common import cliargs as ca
from qball_common import ports as P
from qball_common.controllers import DEFAULT_CONTROLLER
from qball_common.spinwait import DEFAULT_SPIN_US


def build_parser() -> argparse.ArgumentParser:
    p = ca.OneLineParser(
        prog="qball-autopilot",
        description="QBall2 flight stack: estimator, Bks/Adp/RBF-IBKS cascade, commander, "
                    "MAVLink GCS link; flies qball-sitl over the MAVLink HIL link in lockstep.")
    p.add_argument("--instance", type=ca.instance, default=0, metavar="I",
                   help=f"instance i: SITL port {P.HIL_BASE_PORT}+i, GCS output "
                        f"{P.GCS_OUT_BASE_PORT}+i, GCS port {P.GCS_LINK_BASE_PORT}+i, "
                        "system id 1+i (default 0)")
    p.add_argument("--sitl", type=ca.host_port, default=None, metavar="HOST:PORT",
                   help=f"HIL endpoint of qball-sitl (default {P.LOOPBACK}:{P.HIL_BASE_PORT}+i)")
    p.add_argument("--gcs-port", type=ca.port, default=None, metavar="PORT",
                   help=f"local UDP port of the GCS link (default {P.GCS_LINK_BASE_PORT}+i)")
    p.add_argument("--out", type=ca.host_port, action="append", default=None,
                   metavar="HOST:PORT",
                   help=f"send GCS telemetry to HOST:PORT (repeatable; default {P.LOOPBACK}:"
                        f"{P.GCS_OUT_BASE_PORT}+i; "
                        "add 127.0.0.1:14540+i for MAVSDK)")
    p.add_argument("--bind", type=ca.local_address, default="127.0.0.1", metavar="ADDR",
                   help="local address (default 127.0.0.1)")
    p.add_argument("--controller", type=ca.controller,
                   default=DEFAULT_CONTROLLER, metavar="NAME|MODULE:NAME",
                   help="position/swing controller: bks (backstepping), adp (adaptive), rbf "
                        "(RBF-IBKS, the paper's; default), or one of your own: module:Name or "
                        "path/to/file.py:Name (the interface: autopilot.control.external)")
    p.add_argument("--hil-rate", type=ca.rate_hz, default=250.0, metavar="HZ",
                   help="HIL/control rate, Hz (default 250)")
    p.add_argument("--speed", type=ca.speed_factor, default=1.0, metavar="X|max",
                   help="sim speed factor of the SITL (informational: scales nothing in "
                        "control; the GCS-loss timeout runs on the wall clock)")
    p.add_argument("--experiment", choices=("paper", "paper-smooth"), default=None,
                   help="arm at t = 0 and fly the paper's scenario (as the in-process runner "
                        "does): paper = its abrupt helix start, paper-smooth = a smoothed one")
    p.add_argument("--params", default=None, metavar="FILE",
                   help="parameter file applied at start: TOML (.toml) or plain 'NAME value' "
                        "lines; a bad name or value refuses to start, naming the line")
    p.add_argument("--tlog", default=None, metavar="FILE",
                   help="write a MAVLink telemetry log (.tlog)")
    p.add_argument("--zenoh", type=ca.zenoh_endpoint, default=None, metavar="ENDPOINT",
                   help="publish controller internals on the zenoh bus (e.g. tcp/127.0.0.1:7447)")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key of the GCS link (64 hex characters, 32 bytes, or a "
                        "passphrase as MAVProxy's 'signing setup'): sign everything, obey only "
                        "signed commands (qball-gcs signing keygen makes one)")
    p.add_argument("--hil-timeout", type=ca.positive_float, default=None, metavar="S",
                   help="report the simulator link lost after this much wall time without a "
                        "sensor frame (default 0.5 / speed, at least 0.2)")
    p.add_argument("--spin-us", type=ca.nonneg_float, default=None, metavar="US",
                   help="busy-poll the HIL socket for up to US microseconds of wall time before "
                        "blocking for the next sensor frame (faster lockstep, costs a core while "
                        "it spins; backs off by itself on a busy machine). Default: "
                        f"{DEFAULT_SPIN_US:g} with --speed max, 0 (off) otherwise")
    p.add_argument("--realtime", action="store_true",
                   help="ask for real-time scheduling (SCHED_FIFO, else nice -10; needs the "
                        "privilege, says so otherwise): steadier lockstep on a busy machine")
    p.add_argument("--identity", choices=("px4", "generic"), default="px4",
                   help="what the HEARTBEAT says the autopilot is: px4 (default: QGroundControl "
                        "and MAVProxy use their PX4 support, mode names, guided actions) or "
                        "generic (MAV_AUTOPILOT_GENERIC)")
    p.add_argument("--log-level", type=ca.log_level, default="INFO", metavar="LEVEL",
                   help=f"logging level: {', '.join(ca.LOG_LEVELS)} (default INFO)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = ca.parse_or_code(build_parser(), argv)
    if isinstance(args, int):  # --help (0) or a usage error (2)
        return args
    logging.basicConfig(level=args.log_level,
                        format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    # Ctrl-C / SIGTERM while starting: stop without a traceback; then: stop the autopilot
    with ca.StartupSignals() as early:
        ap = None
        try:
            ap = _start(args)
            if isinstance(ap, int):
                return ap
            stop = early.stop_event()
        except BaseException as exc:
            if ap is not None and not isinstance(ap, int):
                ap.finish()  # (started, not run: its links are closed all the same)
            if early.cut_short(exc):
                return early.said("qball-autopilot")
            raise
        return ap.run(stop)


def _start(args):
    """The Autopilot of ``args``, or the exit code of a start that failed (its line said)."""
    if not input_files_ok("qball-autopilot", args.params, args.signing_key):
        return 2
    # the flight stack's kernels are compiled (or loaded from the cache) on these imports and
    # the warm-up; a first run says so while it compiles them, and marks them compiled
    from qball_common import jit_cache
    if jit_cache.announce(("autopilot",), "qball-autopilot"):
        from . import warmup
        warmup.compile_all()
        jit_cache.mark_ready("autopilot")
    from .app import Autopilot, AutopilotOptions
    opts = AutopilotOptions(
        instance=args.instance,
        sitl_host=args.sitl[0] if args.sitl else "127.0.0.1",
        sitl_port=args.sitl[1] if args.sitl else None,
        bind_host=args.bind, gcs_port=args.gcs_port, gcs_outputs=args.out,
        controller=args.controller, hil_rate_hz=args.hil_rate, speed_factor=args.speed,
        experiment=args.experiment, params_file=args.params, tlog_path=args.tlog,
        zenoh=args.zenoh, signing_key_file=args.signing_key, hil_timeout_s=args.hil_timeout,
        identity=args.identity, spin_wait_s=None if args.spin_us is None else args.spin_us * 1e-6)
    try:
        ap = Autopilot(opts)
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            gcs_port = (args.gcs_port if args.gcs_port is not None
                        else P.ports_for_instance(args.instance).gcs_link)
            print(f"qball-autopilot: error: cannot listen on {args.bind}:{gcs_port} (the GCS "
                  f"link): the port is in use: another qball-autopilot on instance "
                  f"{args.instance}? choose another --instance or --gcs-port", file=sys.stderr)
            return 1
        print(f"qball-autopilot: error: {_why(exc)}", file=sys.stderr)
        return 2
    except (ValueError, KeyError) as exc:
        print(f"qball-autopilot: error: {_why(exc)}", file=sys.stderr)
        return 2
    if args.realtime:
        from qball_common.realtime import raise_priority
        logging.getLogger("autopilot.cli").info("scheduling: %s", raise_priority())
    return ap


def input_files_ok(prog: str, params: str | None, signing_key: str | None) -> bool:
    """Check the ``--params`` and ``--signing-key`` files before the kernels compile (a minute
    on a first run): a bad one is refused at once, on one stderr line naming the file."""
    try:
        if params is not None:
            from .params import ParamStore
            ParamStore().load(params)  # ValueError names the file, line and parameter
        if signing_key is not None:
            from qball_common.signing import SigningConfig
            SigningConfig.from_file(signing_key)
    except (OSError, ValueError) as exc:
        print(f"{prog}: error: {_why(exc)}", file=sys.stderr)
        return False
    return True


def _why(exc: BaseException) -> str:
    """One line for a start-up failure: an OSError names its file or address."""
    if isinstance(exc, OSError):
        where = exc.filename or ""
        return f"{where}: {exc.strerror or exc}" if where else f"{exc.strerror or exc}"
    if isinstance(exc, KeyError) and type(exc).__str__ is KeyError.__str__:
        return f"unknown name {exc.args[0]!r}" if exc.args else "unknown name"
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def cli() -> None:
    """The console script: :func:`main`, then exit without waiting for threads a controller
    of the user's own left running (:func:`qball_common.cliargs.exit_console`)."""
    from qball_common.cliargs import exit_console
    exit_console("qball-autopilot", main())


if __name__ == "__main__":
    cli()
