"""``qball-router``: the zenoh router of a fleet's telemetry bus (a Python session in router
mode; no separate zenohd is needed).

    qball-router [--listen tcp/127.0.0.1:7447 ...] [--connect tcp/OTHER:7447 ...]
                 [--duration S] [--log-level LEVEL]

Everything on the bus joins it with an explicit endpoint (multicast scouting is off, on the
router and on every session of this project). The default listens on loopback only; to take
vehicles or observers from other machines listen on an interface they can reach, e.g.
``--listen tcp/0.0.0.0:7447`` (the bus has no authentication: only on a trusted network).
Exit codes: 0 after SIGINT/SIGTERM or ``--duration``, 1 when it cannot listen (port taken),
2 for a bad command line.
"""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time

from qball_common import cliargs as ca

from qball_common.bus import zenoh_error_text

from .bus_common import DEFAULT_ENDPOINT, open_session

PROG = "qball-router"
log = logging.getLogger("gcs_tools.router")


def start_router(listen, connect=()):
    """Open a router-mode session listening on ``listen`` (and joining the routers in
    ``connect``). The caller closes it. Raises ``zenoh.ZError`` when it cannot listen."""
    return open_session("router", connect=connect, listen=listen)


def _log_router_changes(session, known: set[str]) -> set[str]:
    """Log each other router that joined or left this one since ``known``; the routers now."""
    try:
        now = {str(z) for z in session.info.routers_zid()}
    except Exception:  # noqa: BLE001 - the session is closing: nothing to report
        return known
    for zid in sorted(now - known):
        log.info("router %s joined", zid)
    for zid in sorted(known - now):
        log.info("router %s left", zid)
    return now


def build_parser() -> argparse.ArgumentParser:
    p = ca.OneLineParser(
        prog=PROG,
        description="zenoh router for qball fleets (qball/<sysid>/...) and campaign progress "
                    "(qball/campaign/<name>/status). Sessions join it with --connect ENDPOINT.",
        epilog="Two machines: on A 'qball-router --listen tcp/0.0.0.0:7447', on B "
               "'qball-gcs monitor --bus tcp/A:7447' (see docs/ZENOH.md).")
    p.add_argument("--listen", type=ca.zenoh_endpoint, action="append", default=None,
                   metavar="ENDPOINT",
                   help=f"endpoint to listen on (default {DEFAULT_ENDPOINT}; repeatable)")
    p.add_argument("--connect", type=ca.zenoh_endpoint, action="append", default=[], metavar="ENDPOINT",
                   help="another router to join (repeatable)")
    p.add_argument("--duration", type=ca.positive_float, default=None, metavar="S",
                   help="stop after S wall seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--log-level", type=ca.log_level, default="INFO", metavar="LEVEL",
                   help=f"logging level: {', '.join(ca.LOG_LEVELS)} (default INFO)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = ca.parse_or_code(build_parser(), argv)
    if isinstance(args, int):  # --help (0) or a usage error (2)
        return args
    logging.basicConfig(level=args.log_level,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    listen = args.listen or [DEFAULT_ENDPOINT]
    # SIGINT / SIGTERM stop the router from here on, also while zenoh is imported and binds
    # its ports (a signal then stops it as soon as the session is open)
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        try:
            session = start_router(listen, args.connect)
        except Exception as exc:  # noqa: BLE001 - zenoh.ZError: e.g. the port is taken
            print(f"{PROG}: error: cannot listen on {', '.join(listen)}: "
                  f"{zenoh_error_text(exc)}", file=sys.stderr)
            return 1
        log.info("zenoh router %s listening on %s%s", session.zid(), ", ".join(listen),
                 f"; joining {', '.join(args.connect)} (retried until it answers)"
                 if args.connect else "")
        t_end = None if args.duration is None else time.monotonic() + args.duration
        routers: set[str] = set()
        try:
            while not stop.is_set():
                if t_end is not None and time.monotonic() >= t_end:
                    break
                routers = _log_router_changes(session, routers)
                stop.wait(0.2)
        finally:
            session.close()
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)
    log.info("router stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
