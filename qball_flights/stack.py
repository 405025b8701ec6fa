"""``qball-stack``: start N simulator + autopilot pairs and stop them together.

Vehicle k (k = 0 .. count-1) is instance i = ``--instance`` + k: SITL HIL port 4560+i,
sim-control port 14560+i, autopilot GCS output 14550+i, GCS link port 18570+i, MAVLink system
id 1+i. With ``--free-ports`` every one of those ports is a free loopback port chosen here
instead (printed; the system id stays 1+i), so a stack can run beside another one or beside
anything holding the default ports. When another program takes one of them before the process
meant for it binds it, that process exits at start-up; the stack says so, stops the others and
starts them all again on newly chosen ports (:data:`qball_common.net.PORT_TAKEN_TRIES` times
in all).

"Up" means heard: every autopilot also sends its telemetry to a private port of qball-stack,
and the stack reports the vehicles up only once each has sent a HEARTBEAT and telemetry
whose sim time (``time_boot_ms``) has advanced, i.e. its simulator is stepping it. A child
that exits before that, or at any time after (unless ``--restart``), is reported with its last
log line and the stack stops everything and exits 1; a child that does not come up within
``--startup-timeout`` wall seconds (the first start compiles the numba kernels) likewise. (The
zenoh router of ``--zenoh`` is the exception once the vehicles are up: the observers' bus
never stops a flight, so a router that exits is said and the flights go on; ``--restart``
restarts it.) Ctrl-C or SIGTERM stops all of them (exit 0). The children are tied to the
stack (Linux, ``PR_SET_PDEATHSIG``): a stack killed outright (SIGKILL) leaves none running.

``--processes pairs`` (the default) runs one ``qball-sitl`` and one ``qball-autopilot`` per
vehicle. ``--processes shared`` runs the same vehicles, on the same ports and with the same
seeds, in shared processes: the vehicles are split into ``--groups`` groups of consecutive
vehicles (:mod:`qball_flights.fleet_groups`; ``auto``: one per 16 vehicles, at most one per
core), and each group is one ``qball-sitl-fleet`` (:mod:`sitl.fleet`) serving its simulators and
one ``qball-autopilot-fleet`` (:mod:`autopilot.fleet`) running its flight stacks, each in one
event loop; the interpreter, numpy and the compiled kernels are then loaded twice per group
instead of 2N times. Each vehicle is still its own MAVLink system on its own ports, whatever the
grouping. With ``--restart`` a shared process that dies is restarted with all its vehicles.
"""
from __future__ import annotations

import argparse
import math
import select
import signal
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from qball_common import cliargs as ca
from qball_common import jit_cache
from qball_common import ports as P
from qball_common.controllers import DEFAULT_CONTROLLER
from qball_common.net import PORT_TAKEN_TRIES, free_udp_ports, says_port_taken, wait_udp_bound
from qball_common.proctree import ChildProcess
from qball_common.wording import counted, exited
from qball_flights import fleet_groups
from qball_flights.precompile import precompile

PROG = "qball-stack"
HIL_BASE, SIM_BASE, GCS_OUT_BASE, GCS_LINK_BASE = (P.HIL_BASE_PORT, P.SIM_BASE_PORT,
                                                   P.GCS_OUT_BASE_PORT, P.GCS_LINK_BASE_PORT)


def _child(name: str, argv: list[str]) -> ChildProcess:
    """A child of the stack: in our process group (Ctrl-C in the terminal reaches it too), its
    output on to our stderr line by line, its last lines kept for the report of a failure."""
    return ChildProcess(name, argv, forward_to=sys.stderr, new_session=False)


def _last_line(k: ChildProcess) -> str:
    return k.tail(1) or "(no output)"


@dataclass
class Vehicle:
    """The ports of one simulator + autopilot pair."""
    instance: int
    hil_port: int
    sim_port: int
    gcs_out_port: int
    gcs_link_port: int
    watch_port: int  # qball-stack's private telemetry port for this vehicle

    @property
    def sysid(self) -> int:
        return 1 + self.instance


def _count(text: str) -> int:
    return ca.int_in(1, 100, "a number of vehicles in 1..100")(text)


def _groups(text: str) -> int | str:
    try:
        return fleet_groups.parse_groups(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser():
    p = ca.OneLineParser(
        prog=PROG, description="Run qball-sitl + qball-autopilot pairs together; report them "
                               "up once their heartbeats arrive; stop them together.",
        epilog="Exit codes: 0 after Ctrl-C / SIGTERM / --duration, 1 when a child failed "
               "(its last log line is shown) or did not come up, 2 bad usage.")
    p.add_argument("--count", type=_count, default=1, metavar="N",
                   help="number of vehicles (default 1)")
    p.add_argument("--instance", type=ca.instance, default=0, metavar="I",
                   help="instance of the first vehicle: vehicle k is instance I+k (ports + I+k, "
                        "system id 1+I+k; default 0)")
    p.add_argument("--free-ports", action="store_true",
                   help="run every vehicle on free loopback ports chosen here (printed) "
                        "instead of the default ports of its instance (chosen again, up to 3 "
                        "times, when another program takes one first)")
    p.add_argument("--processes", choices=("pairs", "shared"), default="pairs",
                   help="pairs: one qball-sitl + qball-autopilot per vehicle (default); shared: "
                        "one simulator process serving every vehicle and one autopilot process "
                        "running every flight stack (same ports, ids and seeds; far less memory "
                        "and CPU per vehicle)")
    p.add_argument("--groups", type=_groups, default=None, metavar="K|auto",
                   help="with --processes shared: split the vehicles into K groups, each one "
                        "simulator process and one autopilot process (default auto: one group "
                        "per 16 vehicles, at most one per core)")
    p.add_argument("--speed", type=ca.speed_factor, default=1.0, metavar="X|max",
                   help="sim speed: a factor of real time or 'max' (default 1)")
    p.add_argument("--config", default=None, metavar="FILE.toml",
                   help="simulator TOML config for every instance, or the name of a "
                        "shipped one: paper_strong, paper_weak")
    p.add_argument("--controller", type=ca.controller, default=DEFAULT_CONTROLLER,
                   metavar="NAME|MODULE:NAME",
                   help="flight controller of every autopilot: bks, adp, rbf (RBF-IBKS, the "
                        "default) or one of your own, module:Name or path/to/file.py:Name "
                        "(the interface: autopilot.control.external)")
    p.add_argument("--experiment", choices=("paper", "paper-smooth"), default=None,
                   help="every autopilot arms at t = 0 and flies the paper's scenario")
    p.add_argument("--identity", choices=("px4", "generic"), default="px4",
                   help="what every autopilot says it is (as qball-autopilot --identity): px4 "
                        "(default; PX4 modes, parameters and version for QGC / MAVSDK / "
                        "MAVProxy) or generic (MAV_AUTOPILOT_GENERIC, REAL32 parameters)")
    p.add_argument("--seed", type=ca.seed, default=0, metavar="N",
                   help="base seed (instance i uses seed + i; default 0)")
    p.add_argument("--tlog-dir", default=None, metavar="DIR",
                   help="write one .tlog per autopilot here")
    p.add_argument("--out", type=ca.host_port, action="append", default=None,
                   metavar="HOST:PORT",
                   help="extra GCS output for every autopilot, port + i (e.g. 127.0.0.1:14540 "
                        "for MAVSDK; repeatable)")
    p.add_argument("--restart", action="store_true",
                   help="restart a child that dies (at most 10 times each)")
    p.add_argument("--duration", type=ca.positive_float, default=None, metavar="S",
                   help="stop everything this many wall-clock seconds after every vehicle is "
                        "up (a first run compiles the kernels before; --startup-timeout "
                        "bounds that)")
    p.add_argument("--startup-timeout", type=ca.positive_float, default=120.0, metavar="S",
                   help="wall seconds for every vehicle to come up (default 120: a first "
                        "start compiles the numba kernels)")
    p.add_argument("--zenoh", nargs="?", const="tcp/127.0.0.1:7447", default=None,
                   type=ca.zenoh_endpoint, metavar="ENDPOINT", help="one zenoh router for the whole fleet (started here)")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key for every autopilot's GCS link and every "
                        "simulator's sim-control endpoint (qball-gcs signing keygen FILE)")
    p.add_argument("--spin-us", type=ca.nonneg_float, default=None, metavar="US",
                   help="with --processes pairs: each simulator and autopilot busy-polls for "
                        "the other's answer up to US microseconds before blocking (as their "
                        "--spin-us). Default: their own (on at --speed max) for one vehicle, 0 "
                        "(off) for more, whose pairs share the cores")
    p.add_argument("--realtime", action="store_true",
                   help="pass --realtime to every simulator and autopilot")
    p.add_argument("--log-level", type=ca.log_level, default="INFO", metavar="LEVEL",
                   help=f"logging level of every child: {', '.join(ca.LOG_LEVELS)} "
                        f"(default INFO)")
    return p


def _speed_text(speed: float) -> str:
    return "max" if math.isinf(speed) else f"{speed:g}"


def plan_vehicles(args, watch_ports: list[int]) -> list[Vehicle]:
    """The ports of every vehicle: the instance defaults, or free ones (``--free-ports``)."""
    out = []
    free = None
    if args.free_ports:
        free = iter(free_udp_ports(4 * args.count))
    for k in range(args.count):
        i = args.instance + k
        if free is not None:
            ports = [next(free) for _ in range(4)]
        else:
            ports = [HIL_BASE + i, SIM_BASE + i, GCS_OUT_BASE + i, GCS_LINK_BASE + i]
        out.append(Vehicle(i, *ports, watch_ports[k]))
    return out


def _both_argv(args) -> list[str]:
    """The arguments every simulator and every autopilot of the stack gets alike."""
    out = []
    if args.zenoh:
        out += ["--zenoh", args.zenoh]
    if args.realtime:
        out.append("--realtime")
    if args.signing_key:
        out += ["--signing-key", args.signing_key]
    return out


def children_for(args, v: Vehicle) -> list[ChildProcess]:
    py = sys.executable
    speed = _speed_text(args.speed)
    sitl = [py, "-m", "sitl.cli", "--instance", str(v.instance), "--hil-port", str(v.hil_port),
            "--sim-port", str(v.sim_port), "--speed", speed, "--seed", str(args.seed + v.instance),
            "--log-level", args.log_level]
    if args.config:
        sitl += ["--config", args.config]
    ap = [py, "-m", "autopilot.cli", "--instance", str(v.instance),
          "--sitl", f"127.0.0.1:{v.hil_port}", "--gcs-port", str(v.gcs_link_port),
          "--controller", args.controller, "--speed", speed, "--log-level", args.log_level,
          "--out", f"127.0.0.1:{v.gcs_out_port}", "--out", f"127.0.0.1:{v.watch_port}",
          "--identity", args.identity]
    if args.experiment:
        ap += ["--experiment", args.experiment]
    if args.tlog_dir:
        ap += ["--tlog", str(Path(args.tlog_dir) / f"vehicle{v.sysid}.tlog")]
    for host, port in args.out or ():
        ap += ["--out", f"{host}:{port + v.instance}"]
    both = _both_argv(args)
    spin = args.spin_us if args.spin_us is not None else (None if args.count == 1 else 0.0)
    if spin is not None:
        both += ["--spin-us", f"{spin:g}"]
    sitl += both
    ap += both
    return [_child(f"sitl[{v.instance}]", sitl), _child(f"autopilot[{v.instance}]", ap)]


def shared_children_for(args, vehicles: list[Vehicle]) -> list[ChildProcess]:
    """The processes of ``--processes shared``: per group of vehicles (``--groups``), one
    simulator process serving its vehicles and one autopilot process running their flight
    stacks, with the arguments :func:`children_for` gives a pair."""
    groups = fleet_groups.split(len(vehicles), args.groups or "auto")
    kids: list[ChildProcess] = []
    for j, (first, n) in enumerate(groups):
        tag = "" if len(groups) == 1 else f"[{j}]"
        sitl, ap = _group_argv(args, vehicles[first:first + n])
        kids += [_child(f"sitl-fleet{tag}", sitl), _child(f"autopilot-fleet{tag}", ap)]
    return kids


def _group_argv(args, vehicles: list[Vehicle]) -> tuple[list[str], list[str]]:
    """The command lines of one group's two shared processes (its vehicles consecutive)."""
    py = sys.executable
    speed = _speed_text(args.speed)

    def ports(attr: str) -> str:
        return ",".join(str(getattr(v, attr)) for v in vehicles)

    def outs(attr: str) -> str:
        return ",".join(f"127.0.0.1:{getattr(v, attr)}" for v in vehicles)

    n = str(len(vehicles))
    first = str(vehicles[0].instance)
    sitl = [py, "-m", "sitl.fleet", "--count", n, "--instance", first,
            "--hil-ports", ports("hil_port"), "--sim-ports", ports("sim_port"), "--speed", speed,
            "--seed", str(args.seed + vehicles[0].instance), "--log-level", args.log_level]
    if args.config:
        sitl += ["--config", args.config]
    ap = [py, "-m", "autopilot.fleet", "--count", n, "--instance", first,
          "--sitl-ports", ports("hil_port"), "--gcs-ports", ports("gcs_link_port"),
          "--controller", args.controller, "--speed", speed, "--log-level", args.log_level,
          "--outs", outs("gcs_out_port"), "--outs", outs("watch_port"),
          "--identity", args.identity]
    if args.experiment:
        ap += ["--experiment", args.experiment]
    if args.tlog_dir:
        ap += ["--tlog", str(Path(args.tlog_dir) / "vehicle{sysid}.tlog")]
    if args.out:  # vehicle k of the stack: port + instance + k, listed per vehicle
        for host, port in args.out:
            ap += ["--outs", ",".join(f"{host}:{port + v.instance}" for v in vehicles)]
    both = _both_argv(args)
    sitl += both
    ap += both
    return sitl, ap


class Watcher:
    """Reads the telemetry every autopilot also sends to the stack's private ports: a vehicle
    is up once its HEARTBEAT came and the sim time of its telemetry advanced. Signed telemetry
    (``--signing-key``) is parsed without checking signatures: it is only watched here."""

    def __init__(self, n: int):
        from qball_common.mavwire import mavlink  # the MAVLink 2 dialect, set up once
        self._mavlink = mavlink
        self.socks = []
        try:
            for _ in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self.socks.append(s)
                s.bind(("127.0.0.1", 0))
                s.setblocking(False)
        except OSError:
            self.close()
            raise
        self.ports = [s.getsockname()[1] for s in self.socks]
        self.parsers = []
        for _ in range(n):
            mav = mavlink.MAVLink(None)
            mav.robust_parsing = True
            self.parsers.append(mav)
        self.heartbeat = [False] * n
        self.t0_ms: list[int | None] = [None] * n
        self.up = [False] * n

    def poll(self, timeout_s: float) -> None:
        """Read what arrived (waiting up to ``timeout_s``); discards everything after up."""
        r, _, _ = select.select(self.socks, [], [], timeout_s)
        for k, s in enumerate(self.socks):
            if s not in r:
                continue
            for _ in range(1000):
                try:
                    data = s.recv(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break
                if self.up[k]:
                    continue
                try:
                    msgs = self.parsers[k].parse_buffer(data) or []
                except Exception:  # noqa: BLE001 - a bad datagram: skip it
                    continue
                for m in msgs:
                    if m.get_type() == "HEARTBEAT":
                        self.heartbeat[k] = True
                    t = getattr(m, "time_boot_ms", None)
                    if t is not None:
                        if self.t0_ms[k] is None:
                            self.t0_ms[k] = t
                        elif t > self.t0_ms[k] and self.heartbeat[k]:
                            self.up[k] = True

    def close(self) -> None:
        for s in self.socks:
            s.close()


def _err(msg: str) -> None:
    print(f"{PROG}: error: {msg}", file=sys.stderr, flush=True)


def _check_inputs(args) -> str | None:
    """What is wrong with the inputs the children would only refuse one by one (None: ok)."""
    last = args.instance + args.count - 1
    if last > ca.MAX_INSTANCE:
        return (f"--instance {args.instance} with --count {args.count} needs instances up to "
                f"{last}; the highest is {ca.MAX_INSTANCE}")
    if args.groups is not None:
        if args.processes != "shared":
            return "--groups applies to --processes shared only"
        try:
            fleet_groups.split(args.count, args.groups)
        except ValueError as exc:
            return f"--groups: {exc}"
    from autopilot.control.external import load_problem_elsewhere
    why = load_problem_elsewhere(args.controller)  # refused here, once, not by every child
    if why is not None:
        return why
    if args.spin_us is not None and args.processes == "shared":
        return "--spin-us applies to --processes pairs only (the shared processes never spin)"
    for host, port in args.out or ():
        if port + last > 65535:
            return f"--out {host}:{port} + instance {last} is beyond port 65535"
    if args.signing_key:
        from qball_common.signing import SigningKeyError, load_key
        try:
            load_key(args.signing_key)  # fail here, once, rather than in every child
        except SigningKeyError as exc:
            return str(exc)
    if args.config:
        from sitl.params import ConfigError, load_config
        try:
            load_config(args.config)
        except ConfigError as exc:
            return str(exc)
    if args.tlog_dir:
        try:
            Path(args.tlog_dir).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            return f"--tlog-dir {args.tlog_dir}: {exc.strerror or exc}"
    return None


def _describe(v: Vehicle, signing_key: str | None = None) -> str:
    """One vehicle's ports and the monitor command that watches it (with the stack's signing
    key, when it has one: without it the signed links do not answer)."""
    key = f" --signing-key {signing_key}" if signing_key else ""
    return (f"system {v.sysid}: telemetry to udp 127.0.0.1:{v.gcs_out_port} (qball-gcs "
            f"monitor --connect udpin:127.0.0.1:{v.gcs_out_port} --sim udpout:127.0.0.1:"
            f"{v.sim_port}{key}), GCS link udpout:127.0.0.1:{v.gcs_link_port}, sim-control "
            f"udpout:127.0.0.1:{v.sim_port}, HIL {v.hil_port}")


def main(argv: list[str] | None = None) -> int:
    args = ca.parse_or_code(build_parser(), argv)
    if isinstance(args, int):  # --help (0) or a usage error (2)
        return args
    problem = _check_inputs(args)
    if problem is not None:
        _err(problem)
        return 2
    stopping = False

    def _stop(signum, frame):
        nonlocal stopping
        stopping = True

    previous = {sig: signal.signal(sig, _stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        # one parallel compile on an empty cache, instead of every pair compiling the same
        # kernels at once (and printing its own notice); before the free ports are chosen, so
        # that they are not left unbound for the compile's time
        if jit_cache.announce(("sitl", "autopilot"), PROG, stream=sys.stderr):
            precompile()
        for attempt in range(1, PORT_TAKEN_TRIES + 1):
            code, problem, at_start = _run_stack(args, lambda: stopping)
            if problem is None:
                return code
            # a port chosen free taken by another program before our process bound it (at
            # start-up only: once the vehicles are up their ports are known to the user)
            if args.free_ports and attempt < PORT_TAKEN_TRIES and at_start \
                    and says_port_taken(problem) and not stopping:
                print(f"{PROG}: note: {problem}; starting again on other free ports",
                      file=sys.stderr, flush=True)
                continue
            _err(problem)
            return code
        return 1  # not reached: the last attempt returns
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)


def _run_stack(args, stopping) -> tuple[int, str | None, bool]:
    """Plan the vehicles' ports, start every child, watch them until told to stop, and stop
    them all. Returns (exit code, what went wrong, not printed yet: None when nothing did,
    whether a simulator or an autopilot failed at start-up, before the vehicles were up)."""
    try:
        watcher = Watcher(args.count)
    except OSError as exc:
        return 1, (f"cannot open a loopback port to watch the vehicles: "
                   f"{exc.strerror or exc}"), False
    vehicles = plan_vehicles(args, watcher.ports)
    kids: list[ChildProcess] = []
    if args.zenoh:
        kids.append(_child("router", [sys.executable, "-m", "gcs_tools.router", "--listen",
                                      args.zenoh, "--log-level", args.log_level]))
    if args.processes == "shared":
        kids += shared_children_for(args, vehicles)
    else:
        for v in vehicles:
            kids += children_for(args, v)
    try:
        # the simulators first, and the autopilots only once every simulator port is bound:
        # an autopilot's own sockets take ephemeral ports, which may be the free ports
        # planned for a simulator that has not bound them yet
        sims = [k for k in kids if k.name.startswith("sitl")]
        first = [k for k in kids if k in sims or k.name == "router"]
        for k in first:
            k.start()
        problem = _wait_bound(sims, [p for v in vehicles for p in (v.hil_port, v.sim_port)],
                              args.startup_timeout, stopping)
        if problem is not None:
            return 1, problem, True
        for k in kids:
            if k not in first:
                k.start()
        return _supervise(args, kids, vehicles, watcher, stopping)
    finally:
        _stop_all(kids)
        watcher.close()


def _wait_bound(sims: list[ChildProcess], ports: list[int], timeout_s: float,
                stopping) -> str | None:
    """Wait until the simulators bound every port in ``ports``; None when they did (or the
    system cannot tell, or we are stopping), else what went wrong."""
    missing = wait_udp_bound(ports, lambda: not stopping() and all(k.alive() for k in sims),
                             timeout_s)
    if missing is None or stopping():
        return None
    for k in sims:
        if not k.alive():
            return (f"{k.name} {exited(k.returncode)} before its vehicles came up: "
                    f"{_last_line(k)}")
    return (f"the simulators did not bind their ports within {timeout_s:g} s (missing: "
            f"{', '.join(map(str, missing))})")


def _supervise(args, kids: list[ChildProcess], vehicles: list[Vehicle], watcher: Watcher,
               stopping) -> tuple[int, str | None, bool]:
    """Wait for every vehicle to come up, then watch the children until told to stop. Returns
    (exit code, what went wrong: None when nothing did, whether a simulator or an autopilot
    exited before the vehicles were up)."""
    restarts = {id(k): 0 for k in kids}
    gone: set[int] = set()  # routers that exited for good: the flights go on without a bus
    t0 = time.monotonic()
    t_up = None  # when every vehicle was up (--duration counts from there)
    reported = False
    for _ in range(10_000_000):  # bounded: at 0.05 s a round, far beyond any duration
        if stopping():
            return 0, None, False
        now = time.monotonic()
        if args.duration is not None and t_up is not None and now - t_up > args.duration:
            return 0, None, False
        watcher.poll(0.05 if not reported else 0.0)
        for k in kids:
            if id(k) in gone or k.alive():
                continue
            rc = k.returncode
            line = _last_line(k)
            if args.restart and reported and restarts[id(k)] < 10:
                restarts[id(k)] += 1
                print(f"{PROG}: {k.name} {exited(rc)} ({line}); restart "
                      f"{restarts[id(k)]}/10", file=sys.stderr, flush=True)
                k.start()
                continue
            if reported and k.name.startswith("router"):
                # the observers' bus is down: that never stops a flight (docs/ZENOH.md); the
                # processes reconnect by themselves to a router started again on its endpoint
                gone.add(id(k))
                print(f"{PROG}: {k.name} {exited(rc)} ({line}); the zenoh bus is "
                      f"down, the flights go on without it"
                      + (" (10 restarts used)" if args.restart else
                         " (--restart restarts it)"), file=sys.stderr, flush=True)
                continue
            when = "" if reported else " before its vehicle came up"
            return (1, f"{k.name} {exited(rc)}{when}: {line}",
                    not reported and not k.name.startswith("router"))
        if not reported:
            if all(watcher.up):
                reported = True
                t_up = now
                print(f"{PROG}: {counted(len(vehicles), 'vehicle')} up after "
                      f"{time.monotonic() - t0:.1f} s (heartbeats and advancing sim time "
                      f"heard); Ctrl-C stops", file=sys.stderr, flush=True)
                if args.processes == "shared":
                    groups = fleet_groups.split(len(vehicles), args.groups or "auto")
                    spans = " | ".join(f"systems {vehicles[a].sysid}..{vehicles[a + n - 1].sysid}"
                                       for a, n in groups)
                    print(f"{PROG}: shared processes: {counted(len(groups), 'group')} of a "
                          f"simulator and an autopilot process ({spans})", file=sys.stderr,
                          flush=True)
                for v in vehicles:
                    print(f"{PROG}:   {_describe(v, args.signing_key)}", file=sys.stderr,
                          flush=True)
            elif now - t0 > args.startup_timeout:
                missing = [f"system {v.sysid}" for v, up in zip(vehicles, watcher.up)
                           if not up]
                return 1, (f"{', '.join(missing)} not up within {args.startup_timeout:g} s "
                           f"(no HEARTBEAT with advancing sim time); stopping"), False
        else:
            time.sleep(0.1)
    return 0, None, False


def _stop_all(kids: list[ChildProcess]) -> None:
    """SIGTERM to all at once, then each stopped (SIGKILL) when 5 s have passed in all."""
    for k in kids:
        k.terminate()
    deadline = time.monotonic() + 5.0
    for k in kids:
        k.stop(timeout_s=max(0.1, deadline - time.monotonic()))


def cli() -> None:
    """The console script: :func:`main`, then exit without waiting for threads a controller
    of the user's own left running (:func:`qball_common.cliargs.exit_console`)."""
    from qball_common.cliargs import exit_console
    exit_console(PROG, main())


if __name__ == "__main__":
    cli()
