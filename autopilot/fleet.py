"""``qball-autopilot-fleet``: many flight stacks in one process, served by one event loop.

    qball-autopilot-fleet --count N [--instance I] [--sitl-ports P,P,..] [--gcs-ports P,P,..]
                          [--outs H:P,H:P,..]... [--tlog 'DIR/vehicle{sysid}.tlog']
                          [qball-autopilot options]

Vehicle k (k = 0 .. N-1) is instance i = I + k and is exactly the :class:`autopilot.app.Autopilot`
that ``qball-autopilot --instance i`` runs: its own flight core, commander, parameters, mission
store, HIL link to its simulator and GCS link (MAVLink system id 1+i on its own port, telemetry
to its own outputs), so QGroundControl, MAVProxy and MAVSDK fly each one as they fly a lone
vehicle. What is shared is the process (interpreter, numpy, the compiled kernels) and the
loop: one selector over the 2N sockets; a vehicle's control step runs when its own frame is
complete, its GCS link is served when a datagram for it arrives, and the wall-clock duties
(HIL heartbeat, link-lost report, telemetry due) of the vehicles without a frame in the last
20 ms are swept every 20 ms, the timeout of :meth:`Autopilot.run`'s own wait.
"""
from __future__ import annotations

import gc
import logging
import selectors
import sys
import threading
import time

from qball_common import cliargs as ca

from .app import Autopilot, AutopilotOptions, hil_timeout_for

__all__ = ["AutopilotFleet", "main"]

PROG = "qball-autopilot-fleet"
log = logging.getLogger("autopilot.fleet")  # also when run as __main__
_alog = logging.getLogger("autopilot.app")  # the autopilot's own messages
_SWEEP_S = 0.02  # as Autopilot.run's select timeout


class AutopilotFleet:
    """Runs the given autopilots in one loop until ``stop`` is set."""

    def __init__(self, autopilots: list[Autopilot]):
        if not autopilots:
            raise ValueError("a fleet needs at least one vehicle")
        self.autopilots = list(autopilots)
        #: the autopilot being served (its sysid stamps the log records)
        self.current: Autopilot | None = None

    def run(self, stop: threading.Event | None = None) -> int:
        stop = stop or threading.Event()
        aps = self.autopilots
        # load the compiled kernels on scratch state before any frame, as Autopilot.run does
        aps[0].warm_up()
        gc.freeze()
        sel = selectors.DefaultSelector()
        timeouts = {}
        for ap in aps:
            self.current = ap
            _alog.info("autopilot %d: HIL client on %s:%d to %s:%d, GCS link on %s",
                       ap.opts.instance, *ap.hil.sock.getsockname()[:2], *ap.hil.sitl_addr[:2],
                       ap.gcs.local_address)
            sel.register(ap.hil.sock, selectors.EVENT_READ, (ap, True))
            sel.register(ap.gcs.sock, selectors.EVENT_READ, (ap, False))
            timeouts[id(ap)] = (ap.opts.hil_timeout_s if ap.opts.hil_timeout_s is not None
                                else hil_timeout_for(ap.opts.speed_factor))
            ap.hil.send_heartbeat()
        self.current = None
        log.info("%d flight stacks in one loop (systems %d..%d)", len(aps), aps[0].opts.sysid,
                 aps[-1].opts.sysid)
        monotonic = time.monotonic
        next_sweep = monotonic() + _SWEEP_S
        try:
            while not stop.is_set():
                timeout = next_sweep - monotonic()
                events = sel.select(timeout if timeout > 0.0 else 0.0)
                wall = monotonic()
                for key, _ in events:
                    ap, is_hil = key.data
                    self.current = ap
                    if not is_hil:
                        ap.gcs.poll(wall)
                        ap.on_idle(wall, timeouts[id(ap)])
                    elif ap.hil.poll():
                        ap.on_frame(wall)
                    else:
                        ap.on_idle(wall, timeouts[id(ap)])
                if wall >= next_sweep:
                    next_sweep = wall + _SWEEP_S
                    for ap in aps:
                        if wall - ap.last_frame_wall < _SWEEP_S:
                            continue  # streaming: Autopilot.run's wait would not time out
                        self.current = ap
                        ap.on_idle(wall, timeouts[id(ap)])
        finally:
            sel.close()
            for ap in aps:
                self.current = ap
                ap.finish()
            self.current = None
        return 0



# --- command line ----------------------------------------------------------------------------

def _port_list(text: str) -> list[int]:
    return [ca.port(part) for part in str(text).split(",")]


def _host_port_list(text: str) -> list[tuple[str, int]]:
    return [ca.host_port(part) for part in str(text).split(",")]


def build_parser():
    from .cli import build_parser as ap_parser
    p = ap_parser()
    p.prog = PROG
    p.description = ("Run N QBall2 flight stacks in one process and one event loop: vehicle k "
                     "is the one 'qball-autopilot --instance I+k' runs, on its own ports, with "
                     "its own MAVLink system id, parameters, missions and logs.")
    p.add_argument("--count", type=ca.int_in(1, 255, "a number of vehicles in 1..255"),
                   default=1, metavar="N", help="number of vehicles (default 1)")
    p.add_argument("--sitl-ports", type=_port_list, default=None, metavar="P,P,..",
                   help="the simulator HIL port of every vehicle, on the --sitl host or "
                        "127.0.0.1 (default 4560+i)")
    p.add_argument("--gcs-ports", type=_port_list, default=None, metavar="P,P,..",
                   help="the GCS link port of every vehicle (default 18570+i)")
    p.add_argument("--outs", type=_host_port_list, action="append", default=None,
                   metavar="H:P,H:P,..",
                   help="one GCS output of every vehicle, listed in vehicle order (repeatable; "
                        "with --out H:P, vehicle k also sends to H:P+k)")
    return p


class _VehicleFilter(logging.Filter):
    def __init__(self, holder: dict):
        super().__init__()
        self._holder = holder

    def filter(self, record: logging.LogRecord) -> bool:
        fleet = self._holder.get("fleet")
        ap = fleet.current if fleet is not None and record.name != log.name else None
        record.vehicle = f"[{ap.opts.sysid}]" if ap is not None else ""
        return True


def _error(msg: str) -> int:
    print(f"{PROG}: error: {msg}", file=sys.stderr)
    return 2


def options_for(args, k: int) -> AutopilotOptions:
    """The options of vehicle ``k``: those ``qball-autopilot --instance I+k`` would get."""
    from qball_common import ports as P
    i = args.instance + k
    outs = [o[k] for o in args.outs or ()]
    outs += [(host, port + k) for host, port in args.out or ()]
    if not outs:
        outs = [(P.LOOPBACK, P.ports_for_instance(i).gcs_out)]
    tlog = args.tlog
    if tlog is not None:
        tlog = tlog.replace("{sysid}", str(1 + i)).replace("{instance}", str(i))
    return AutopilotOptions(
        instance=i, sitl_host=args.sitl[0] if args.sitl else "127.0.0.1",
        sitl_port=(args.sitl_ports[k] if args.sitl_ports
                   else (args.sitl[1] + k if args.sitl else None)),
        bind_host=args.bind,
        gcs_port=(args.gcs_ports[k] if args.gcs_ports
                  else (args.gcs_port + k if args.gcs_port is not None else None)),
        gcs_outputs=outs, controller=args.controller, hil_rate_hz=args.hil_rate,
        speed_factor=args.speed, experiment=args.experiment, params_file=args.params,
        tlog_path=tlog, zenoh=args.zenoh, signing_key_file=args.signing_key,
        hil_timeout_s=args.hil_timeout, identity=args.identity)


def main(argv: list[str] | None = None) -> int:
    args = ca.parse_or_code(build_parser(), argv)
    if isinstance(args, int):  # --help (0) or a usage error (2)
        return args
    n = args.count
    for name in ("sitl_ports", "gcs_ports"):
        ports = getattr(args, name)
        if ports is not None and len(ports) != n:
            return _error(f"--{name.replace('_', '-')} lists {len(ports)} ports for "
                          f"--count {n} vehicles")
    for o in args.outs or ():
        if len(o) != n:
            return _error(f"--outs lists {len(o)} outputs for --count {n} vehicles")
    if args.tlog and n > 1 and "{sysid}" not in args.tlog and "{instance}" not in args.tlog:
        return _error("--tlog with --count > 1 must name every vehicle's file with {sysid} or "
                      "{instance}, e.g. vehicle{sysid}.tlog")
    if args.instance + n - 1 > ca.MAX_INSTANCE:
        return _error(f"--instance {args.instance} with --count {n} needs instances up to "
                      f"{args.instance + n - 1}; the highest is {ca.MAX_INSTANCE}")
    from .cli import input_files_ok
    if not input_files_ok(PROG, args.params, args.signing_key):
        return 2
    holder: dict = {"fleet": None}
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(
        "%(asctime)s %(name)s%(vehicle)s %(levelname)s: %(message)s"))
    handler.addFilter(_VehicleFilter(holder))
    root = logging.getLogger()
    root.setLevel(args.log_level)
    root.addHandler(handler)
    with ca.StartupSignals() as early:  # Ctrl-C / SIGTERM while starting: no traceback
        return _start_and_run(args, n, holder, early)


def _start_and_run(args, n: int, holder: dict, early: ca.StartupSignals) -> int:
    aps: list[Autopilot] = []
    try:
        from qball_common import jit_cache
        if jit_cache.announce(("autopilot",), PROG):
            from . import warmup
            warmup.compile_all()
            jit_cache.mark_ready("autopilot")
        for k in range(n):
            aps.append(Autopilot(options_for(args, k)))
        stop = early.stop_event()  # from here on a signal stops the fleet
    except BaseException as exc:
        for ap in aps:
            ap.gcs.close()
            ap.hil.close()
        if early.cut_short(exc):
            return early.said(PROG)
        if not isinstance(exc, (OSError, ValueError, KeyError)):
            raise
        from .cli import _why
        print(f"{PROG}: error: the vehicle of system {1 + args.instance + len(aps)}: "
              f"{_why(exc)}", file=sys.stderr)
        return 1 if isinstance(exc, OSError) else 2
    if args.realtime:
        from qball_common.realtime import raise_priority
        log.info("scheduling: %s", raise_priority())
    fleet = AutopilotFleet(aps)
    holder["fleet"] = fleet
    return fleet.run(stop)


def cli() -> None:
    """The console script: :func:`main`, then exit without waiting for threads a controller
    of the user's own left running (:func:`qball_common.cliargs.exit_console`)."""
    from qball_common.cliargs import exit_console
    exit_console(PROG, main())


if __name__ == "__main__":
    cli()
