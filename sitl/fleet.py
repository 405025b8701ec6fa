"""``qball-sitl-fleet``: many simulated vehicles in one process, served by one event loop.

    qball-sitl-fleet --count N [--instance I] [--hil-ports P,P,..] [--sim-ports P,P,..]
                     [--seed S] [--truth-log 'DIR/vehicle{sysid}.truth.bin'] [qball-sitl options]

Vehicle k (k = 0 .. N-1) is instance i = I + k and is exactly the vehicle that ``qball-sitl
--instance i --seed S+k`` would serve: its own :class:`sitl.bridge.SitlBridge` (simulator,
flight clock, HIL link on its own port, sim-control endpoint on its own port, MAVLink system
id 1+i, truth log), its own seed. What is shared is the process (the interpreter, numpy and
the compiled kernels are loaded once instead of N times) and the loop: one selector over
all 2N sockets, and each vehicle is stepped when its own autopilot's answer arrives (lockstep
per vehicle, paced per vehicle at ``--speed``). A vehicle's HIL steps, and so its truth log,
are the ones it would have alone: nothing of one vehicle reaches another.

Paced vehicles (``--speed`` X) send their frames spread evenly over the HIL period rather than
all at the same instant, so that one answer does not queue behind every other vehicle's step.

The loop drives each bridge through the same public methods as :meth:`SitlBridge.run` (the
"parts of a loop" of :class:`sitl.bridge.SitlBridge`: send the frame, decode a datagram, step,
write the truth row, check the link) and keeps, per vehicle, the state that
``run`` keeps on its stack: the pacing anchor, the outstanding frame's send time, the re-send
and link-lost deadlines, the held clock. ``run``'s blocking waits become deadlines in one
timer heap. Exit codes as ``qball-sitl``: 0 after SIGINT/SIGTERM (or when every vehicle
reached ``--stop-at``), 1 when a simulation or the network failed, 2 for bad input.
"""
from __future__ import annotations

import gc
import heapq
import logging
import math
import selectors
import signal
import socket
import sys
import time

from qball_common import cliargs as ca

from .bridge import HELD_HEARTBEAT_S, BridgeConfig, SitlBridge
from .simulation import SimulationError, Simulator

__all__ = ["SitlFleet", "main"]

PROG = "qball-sitl-fleet"
log = logging.getLogger("sitl.fleet")  # also when run as __main__
_blog = logging.getLogger("sitl.bridge")  # the bridge's own messages, as qball-sitl logs them

# the states of one vehicle in the loop
_WAIT_PEER, _DUE, _AWAIT, _HELD, _DONE = range(5)
_SWEEP_S = 0.05  # sim-control heartbeats, bus commands: at least this often (as run()'s polls)


class _Vehicle:
    """What :meth:`SitlBridge.run` keeps in its locals, for one vehicle of the fleet."""

    __slots__ = ("bridge", "index", "state", "deadline", "gen", "anchored", "wall0", "sim0",
                 "sent", "next_resend", "waited_warn", "next_hb", "hb", "stream_wall0",
                 "stream_sim0", "steps0", "stream_end", "code", "phase_s")

    def __init__(self, bridge: SitlBridge, index: int):
        self.bridge = bridge
        self.index = index
        self.state = _WAIT_PEER
        self.deadline = math.inf
        self.gen = 0
        self.anchored = False
        self.wall0 = self.sim0 = 0.0
        self.sent = 0.0
        self.next_resend = self.waited_warn = self.next_hb = 0.0
        self.hb = b""
        self.stream_wall0: float | None = None
        self.stream_sim0 = 0.0
        self.steps0 = 0
        self.stream_end = 0.0
        self.code = 0
        self.phase_s = 0.0  # wall offset of this vehicle's frames within a HIL period (paced)


class SitlFleet:
    """Serves the given bridges in one loop until :meth:`stop` or until all are stopped
    (``stop_at_s``). The bridges are closed by :meth:`close`, not by :meth:`run`."""

    def __init__(self, bridges: list[SitlBridge]):
        if not bridges:
            raise ValueError("a fleet needs at least one vehicle")
        self.bridges = list(bridges)
        self._v = [_Vehicle(b, k) for k, b in enumerate(self.bridges)]
        n = len(self._v)
        for v in self._v:
            # paced vehicles send their frames spread over the HIL period, not all at once:
            # an answer then does not wait behind every other vehicle's step
            cfg = v.bridge.cfg
            if not math.isinf(cfg.speed):
                v.phase_s = v.index / n / cfg.hil_rate_hz / cfg.speed
        self._stop = False
        self._heap: list = []
        self._seq = 0
        self._sel: selectors.BaseSelector | None = None
        #: the vehicle being served (its sysid and sim time stamp the log records)
        self.current: SitlBridge | None = None

    def stop(self) -> None:
        """Ask :meth:`run` to return (safe from a signal handler)."""
        self._stop = True

    def close(self) -> None:
        for b in self.bridges:
            b.close()

    # --- timers ------------------------------------------------------------------------------
    def _at(self, v: _Vehicle, deadline: float) -> None:
        v.deadline = deadline
        v.gen += 1
        if deadline < math.inf:
            self._seq += 1
            heapq.heappush(self._heap, (deadline, self._seq, v.gen, v))

    # --- the loop ----------------------------------------------------------------------------
    def run(self) -> int:
        """Serve until :meth:`stop` or until every vehicle stopped. Returns 0, or 1 when a
        simulation failed."""
        first = self.bridges[0]
        first.warm_up()  # as SitlBridge.run does
        gc.freeze()
        self._sel = sel = selectors.DefaultSelector()
        for v in self._v:
            b = v.bridge
            self.current = b
            hil_sock, ctl_sock = b.sockets
            sel.register(hil_sock, selectors.EVENT_READ, (v, True))
            sel.register(ctl_sock, selectors.EVENT_READ, (v, False))
            _blog.info("HIL link on %s:%d (waiting for the autopilot's HEARTBEAT), sim-control "
                       "on %s:%d (system %d); %g Hz HIL, speed %s", *b.hil_address,
                       *b.sim_address, b.cfg.sysid, b.cfg.hil_rate_hz,
                       "max" if math.isinf(b.cfg.speed) else f"{b.cfg.speed:g}")
            b.frame_builder.build(b.sim.read_sensor_array().tolist(), b.control.mocap_drop)
            v.hb = b.held_heartbeat()
        self.current = None
        log.info("%d vehicles in one loop (systems %d..%d)", len(self._v),
                 self.bridges[0].cfg.sysid, self.bridges[-1].cfg.sysid)
        active = len(self._v)
        heap = self._heap
        next_sweep = 0.0
        select = sel.select
        monotonic = time.monotonic
        try:
            while not self._stop and active:
                now = monotonic()
                timeout = next_sweep - now
                if heap and heap[0][0] - now < timeout:
                    timeout = heap[0][0] - now
                for key, _ in select(timeout if timeout > 0.0 else 0.0):
                    v, is_hil = key.data
                    if v.state == _DONE:
                        continue
                    b = v.bridge
                    self.current = b
                    try:
                        # MSG_DONTWAIT: a bridge's HIL socket blocks (with a short kernel
                        # timeout) for its own lockstep wait; this loop never waits in a read
                        data, addr = key.fileobj.recvfrom(65535, socket.MSG_DONTWAIT)
                    except (BlockingIOError, InterruptedError):
                        continue
                    except OSError:  # e.g. ICMP port unreachable reported on some platforms
                        continue
                    if is_hil:
                        if b.on_hil_datagram(data, addr):
                            if v.state == _AWAIT:
                                b.latency.add(time.perf_counter() - v.sent)
                                if self._stepped(v):
                                    active -= 1
                                continue
                    else:
                        b.sim_link.on_datagram(data, addr)
                        if b.bus is not None:
                            b.bus.apply_pending(b.sim, b.clock)
                    if self._after_input(v, monotonic()):
                        active -= 1
                now = monotonic()
                while heap and heap[0][0] <= now:
                    _, _, gen, v = heapq.heappop(heap)
                    if gen != v.gen or v.state == _DONE:
                        continue
                    self.current = v.bridge
                    if self._on_timer(v, now):
                        active -= 1
                if now >= next_sweep:
                    next_sweep = now + _SWEEP_S
                    for v in self._v:
                        if v.state == _DONE:
                            continue
                        b = v.bridge
                        self.current = b
                        b.sim_link.service(now)
                        if b.bus is not None:
                            b.bus.apply_pending(b.sim, b.clock)
                        if v.state == _HELD and self._held_check(v, now):
                            active -= 1
        finally:
            sel.close()
            code = 0
            end = time.perf_counter()
            for v in self._v:
                self.current = v.bridge
                if v.state != _DONE:
                    v.stream_end = end
                self._finish(v)
                code = max(code, v.code)
            self.current = None
        return code

    # --- one vehicle's transitions -------------------------------------------------------------
    def _advance(self, v: _Vehicle, now: float) -> bool:
        """Between two steps of ``v`` (or after its peer came): hold, wait for the pacing time
        or send the next frame -- what the top of SitlBridge.run's loop does. True when the
        vehicle is done."""
        b = v.bridge
        if b.stopping:
            return self._done(v)
        if b.peer is None:
            v.state = _WAIT_PEER
            v.anchored = False
            self._at(v, math.inf)
            return False
        if b.hold_due():
            _blog.info("t=%.3f s: clock held; set SIM_HOLD 0 to release",
                       b.frame_builder.t_us * 1e-6)
            v.state = _HELD
            v.anchored = False
            v.next_hb = 0.0
            return self._held_check(v, now)
        speed = b.cfg.speed
        if not math.isinf(speed):
            t = b.frame_builder.t_us * 1e-6
            if not v.anchored or now - (v.wall0 + (t - v.sim0) / speed) > 0.2:
                # start, or fell behind: re-anchor
                v.wall0, v.sim0, v.anchored = now + v.phase_s, t, True
            target = v.wall0 + (t - v.sim0) / speed
            if now < target:
                v.state = _DUE
                self._at(v, target)
                return False
        self._send(v, now)
        return False

    def _send(self, v: _Vehicle, now: float) -> None:
        b = v.bridge
        v.sent = time.perf_counter()
        if v.stream_wall0 is None:
            v.stream_wall0, v.stream_sim0, v.steps0 = v.sent, b.sim.t_s, b.steps
        b.send_frame()
        b.flush_truth()  # while the autopilot computes its answer
        v.state = _AWAIT
        v.next_resend = now + b.resend_timeout_s
        v.waited_warn = now + b.cfg.link_lost_timeout_s
        self._at(v, min(v.next_resend, now + _SWEEP_S))

    def _stepped(self, v: _Vehicle) -> bool:
        """The outstanding frame of ``v`` was answered: step it and go on. True when done."""
        b = v.bridge
        try:
            b.step()
        except SimulationError as exc:
            _blog.error("simulation stopped: %s", exc)
            v.code = 1
            return self._done(v)
        return self._advance(v, time.monotonic())

    def _after_input(self, v: _Vehicle, now: float) -> bool:
        """A datagram for ``v`` that answered nothing: what run()'s waits do after a poll."""
        if v.state == _WAIT_PEER:
            if v.bridge.peer is not None:
                return self._advance(v, now)
        elif v.state == _AWAIT:
            if v.bridge.take_resend_now():
                return self._resend_at_once(v, now)
        elif v.state == _HELD:
            return self._held_check(v, now)
        elif v.bridge.stopping:
            return self._done(v)
        return False

    def _on_timer(self, v: _Vehicle, now: float) -> bool:
        if v.state == _DUE:
            if v.bridge.stopping:
                return self._done(v)
            self._send(v, now)
            return False
        if v.state == _HELD:
            return self._held_check(v, now)
        if v.state != _AWAIT:
            return False
        # SitlBridge._await_answer's timeouts
        b = v.bridge
        if b.take_resend_now():
            return self._resend_at_once(v, now)
        return self._check_answer(v, now)

    def _resend_at_once(self, v: _Vehicle, now: float) -> bool:
        """A restored link or a new autopilot (the resend request taken): send the frame at
        once."""
        v.next_resend = now
        v.waited_warn = now + v.bridge.cfg.link_lost_timeout_s
        return self._check_answer(v, now)

    def _check_answer(self, v: _Vehicle, now: float) -> bool:
        """The outstanding frame of ``v`` still waits: report the link, resend when due."""
        b = v.bridge
        v.waited_warn = b.check_link(now, v.waited_warn)
        if now >= v.next_resend:
            b.send_frame()
            b.hil_counters.resends += 1
            v.next_resend = now + b.resend_interval_s
        self._at(v, min(v.next_resend, now + _SWEEP_S))
        return False

    def _held_check(self, v: _Vehicle, now: float) -> bool:
        """While the clock of ``v`` is held: a HEARTBEAT to its autopilot every HELD_HEARTBEAT_S (as
        SitlBridge._serve_held); once released, go on stepping."""
        b = v.bridge
        if b.stopping:
            return self._done(v)
        if not b.clock.held:
            b.excuse_silence(now)
            v.state = _DUE
            return self._advance(v, now)
        if now >= v.next_hb and b.peer is not None:
            v.next_hb = now + HELD_HEARTBEAT_S
            b.send_to_peer(v.hb)
        self._at(v, v.next_hb if b.peer is not None else now + _SWEEP_S)
        return False

    def _done(self, v: _Vehicle) -> bool:
        if v.state == _DONE:
            return False
        v.state = _DONE
        v.stream_end = time.perf_counter()
        self._at(v, math.inf)
        for sock in v.bridge.sockets:  # nothing more is read for it
            self._sel.unregister(sock)
        return True

    def _finish(self, v: _Vehicle) -> None:
        """What SitlBridge.run logs at its end, for one vehicle."""
        b = v.bridge
        b.flush_truth()
        b.log_summary(v.stream_wall0, v.stream_sim0, v.steps0, v.stream_end)


# --- command line ----------------------------------------------------------------------------

def _port_list(text: str) -> list[int]:
    out = []
    for part in str(text).split(","):
        out.append(ca.listen_port(part))
    return out


def build_parser():
    from .cli import build_parser as sitl_parser
    p = sitl_parser()
    p.prog = PROG
    p.description = ("Serve N simulated QBall2 vehicles from one process and one event loop: "
                     "vehicle k is the one 'qball-sitl --instance I+k --seed S+k' serves, on "
                     "its own ports, with its own MAVLink system id, seed and truth log.")
    p.add_argument("--count", type=ca.int_in(1, 255, "a number of vehicles in 1..255"),
                   default=1, metavar="N", help="number of vehicles (default 1)")
    p.add_argument("--hil-ports", type=_port_list, default=None, metavar="P,P,..",
                   help="the HIL port of every vehicle (default 4560+i)")
    p.add_argument("--sim-ports", type=_port_list, default=None, metavar="P,P,..",
                   help="the sim-control port of every vehicle (default 14560+i)")
    return p


def _truth_path(pattern: str | None, instance: int) -> str | None:
    if pattern is None:
        return None
    return pattern.replace("{sysid}", str(1 + instance)).replace("{instance}", str(instance))


class _VehicleFilter(logging.Filter):
    """Stamps every record with the served vehicle's system id and sim time (not the fleet's
    own records: they are about all vehicles)."""

    def __init__(self, fleet_holder: dict):
        super().__init__()
        self._holder = fleet_holder

    def filter(self, record: logging.LogRecord) -> bool:
        fleet = self._holder.get("fleet")
        b = fleet.current if fleet is not None and record.name != log.name else None
        record.vehicle = f"[{b.cfg.sysid}]" if b is not None else ""
        record.sim_t = float(b.sim.t_s) if b is not None else 0.0
        return True


def _error(msg: str) -> int:
    print(f"{PROG}: error: {msg}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    args = ca.parse_or_code(build_parser(), argv)
    if isinstance(args, int):  # --help (0) or a usage error (2)
        return args
    holder: dict = {"fleet": None}
    with ca.stderr_logging(
            args.log_level,
            "%(asctime)s t=%(sim_t).3fs %(levelname)s %(name)s%(vehicle)s: %(message)s",
            _VehicleFilter(holder)):
        with ca.StartupSignals() as early:  # Ctrl-C / SIGTERM while starting: no traceback
            return early.call(PROG, _run, args, holder, early)


def _run(args, holder: dict, early: ca.StartupSignals) -> int:
    from .params import ConfigError, load_config
    n = args.count
    for name in ("hil_ports", "sim_ports"):
        ports = getattr(args, name)
        if ports is not None and len(ports) != n:
            return _error(f"--{name.replace('_', '-')} lists {len(ports)} ports for "
                          f"--count {n} vehicles")
    if n > 1 and (args.hil_port is not None or args.sim_port is not None):
        return _error("--hil-port/--sim-port name one vehicle's port: with --count > 1 use "
                      "--hil-ports/--sim-ports")
    if args.truth_log and n > 1 and "{sysid}" not in args.truth_log \
            and "{instance}" not in args.truth_log:
        return _error("--truth-log with --count > 1 must name every vehicle's file with "
                      "{sysid} or {instance}, e.g. vehicle{sysid}.truth.bin")
    if args.instance + n - 1 > ca.MAX_INSTANCE:
        return _error(f"--instance {args.instance} with --count {n} needs instances up to "
                      f"{args.instance + n - 1}; the highest is {ca.MAX_INSTANCE}")
    try:
        base_cfg = load_config(args.config)
    except ConfigError as exc:
        return _error(str(exc))
    base_seed = args.seed if args.seed is not None else base_cfg.sim.seed
    signing = None
    if args.signing_key is not None:
        from qball_common.signing import SigningConfig, SigningKeyError
        try:
            signing = SigningConfig.from_file(args.signing_key)
        except SigningKeyError as exc:
            return _error(str(exc))

    from qball_common import jit_cache
    if jit_cache.announce(("sitl",), PROG):
        from . import warmup
        warmup.compile_all()
        jit_cache.mark_ready("sitl")
    from .cli import link_timeout_for, origin_of

    bridges: list[SitlBridge] = []
    fleet = None
    try:
        for k in range(n):
            i = args.instance + k
            cfg = base_cfg.replace(sim={"seed": base_seed + k})
            origin = origin_of(args.origin, cfg)
            hil_port = args.hil_ports[k] if args.hil_ports else args.hil_port
            sim_port = args.sim_ports[k] if args.sim_ports else args.sim_port
            bcfg = BridgeConfig(instance=i, bind=args.bind, hil_port=hil_port, sim_port=sim_port,
                                hil_rate_hz=args.hil_rate, state_rate_hz=args.state_rate,
                                speed=args.speed,
                                resend_timeout_s=(None if args.resend_ms is None
                                                  else args.resend_ms / 1000.0),
                                link_lost_timeout_s=(args.link_timeout if args.link_timeout
                                                     else link_timeout_for(args.speed)),
                                origin=origin, truth_log_path=_truth_path(args.truth_log, i),
                                stop_at_s=args.stop_at, hold_at_s=args.hold_at,
                                hold_on_disarm=args.hold_on_disarm,
                                truth_log_max_bytes=math.ceil(args.truth_log_max_mb * 1e6),
                                signing=signing)
            bcfg.validate(cfg.sim.physics_rate_hz)
            bus = None
            if args.zenoh:
                from .bus import SimBus, SimBusSettings
                bus = SimBus(bcfg.sysid, SimBusSettings(connect=(args.zenoh,)))
            bridges.append(SitlBridge(Simulator(cfg), bcfg, bus=bus))
        fleet = SitlFleet(bridges)
    except (ConfigError, ValueError) as exc:
        _close(bridges)
        return _error(str(exc))
    except OSError as exc:
        _close(bridges)
        log.error("%s", exc.strerror or exc)
        return 1
    except BaseException:  # (a signal while starting: main says so)
        _close(bridges)
        raise
    holder["fleet"] = fleet

    def _on_signal(signum: int) -> None:
        log.info("%s: stopping", signal.Signals(signum).name)
        fleet.stop()
    try:
        early.on_stop(_on_signal)  # (at once for a signal the JIT's C code swallowed)
        if args.realtime:
            from qball_common.realtime import raise_priority
            log.info("scheduling: %s", raise_priority())
        return fleet.run()
    finally:
        _close(bridges)


def _close(bridges: list[SitlBridge]) -> None:
    for b in bridges:
        b.close()
        if b.bus is not None:
            b.bus.close()


if __name__ == "__main__":
    sys.exit(main())
