"""The simulator's MAVLink edge: the HIL link to the autopilot, and the loop that serves it and
the sim-control endpoint (:mod:`sitl.simcontrol_link`).

The simulator speaks MAVLink only here and in :mod:`sitl.simcontrol_link`, both through
:mod:`sitl.mavwire` (pymavlink and its environment switch stay in there). Frame conversions go
through :mod:`qball_common.frames`. Two UDP endpoints, both bound to loopback by default, both served
by one single-threaded loop:

HIL link (the SITL listens on ``127.0.0.1:4560+i``)
    The autopilot sends HEARTBEAT first; from then on each HIL step (default 250 Hz = 4 physics
    steps of 1 ms) the SITL sends one *frame*, all of it in one UDP datagram (MAVLink over UDP
    carries any number of whole messages per datagram; parsers such as pymavlink's
    ``parse_buffer``, MAVProxy's, QGC's and MAVSDK's read them all), in this order:

    1. HIL_STATE_QUATERNION (truth; every step, or at ``state_rate_hz``): attitude body FRD ->
       NED, body rates FRD rad/s, lat/lon degE7 and alt mm (AMSL) around the origin, NED
       velocity cm/s, kinematic acceleration (gravity not included) in body FRD in mG,
       true airspeed ``|v - wind|`` and indicated airspeed (density-scaled) in cm/s.
    2. ATT_POS_MOCAP, when a new motion-capture sample is delivered (default 100 Hz of sim
       time, after the configured latency): time_usec = when the sample was taken; q body FRD
       -> NED; x, y, z NED m; covariance = the configured noise variances on the diagonal.
    3. DEBUG_VECT named "PAYLOAD" with the same time_usec: the payload marker relative to the
       vehicle marker, NED m (x north, y east, z down: +rope length when hanging still).
    4. HIL_SENSOR, always last, so it marks a complete frame: time_usec = sim time in us from 0,
       specific force FRD m/s^2 (about -9.81 on z at rest), gyro FRD rad/s, mag FRD gauss,
       abs_pressure hPa, pressure_alt m, temperature degC, fields_updated = 0x1BFF
       (accel 0x7 | gyro 0x38 | mag 0x1C0 | abs pressure, pressure alt, temperature 0x1A00).

    The autopilot answers each frame with HIL_ACTUATOR_CONTROLS whose time_usec echoes the
    HIL_SENSOR time_usec it answers; controls[0..3] = u1..u4 in [0, 1]; mode carries
    MAV_MODE_FLAG_SAFETY_ARMED when armed (the SITL applies zero thrust otherwise); flags bit 0
    = lockstep. Lockstep: exactly one HIL step per *new* answer; answers whose time_usec is not
    the outstanding frame's (duplicates, stale ones) are counted and ignored. If no answer comes
    within ``resend_timeout_s`` (wall clock) the identical frame bytes are sent again (an
    autopilot that sees a HIL_SENSOR time_usec it already answered should repeat its answer,
    not run its controller again). After ``link_lost_timeout_s`` (0.5 s; qball-sitl: 0.5 / speed,
    at least 0.2 s) without any packet from the
    autopilot the SITL logs "HIL link lost" once and keeps waiting with sim time frozen (and
    the frame re-sent every ``lost_resend_s``); the next packet from it logs "HIL link
    restored". A HEARTBEAT from a new address is adopted as the autopilot only when there is
    none yet or the current one is lost (a restarted autopilot continues the same flight);
    while the link is up, other senders are counted (``foreign``) and ignored.

    Latency: the wall time from (the first) sending of each frame to the arrival of its answer
    is kept in a constant-size histogram (:class:`sitl.linkstats.LatencyRecord`,
    :attr:`SitlBridge.latency`) and its percentiles are logged at exit ("HIL latency ...").

    System calls: one ``sendto`` per frame and one ``recvfrom`` per answer. The answer is
    awaited on the HIL socket alone (blocking, kernel timeout :data:`WAIT_SLICE_S`); at least
    every :data:`SERVICE_EVERY_S` of wall time, and whenever that receive brings no answer,
    the wait goes on with a ``select`` on both sockets, which serves the sim-control endpoint.

The frames are built by :class:`sitl.hilframe_builder.HilFrameBuilder` (the bridge owns the
sockets and the lockstep, the builder the bytes). The sim-control endpoint shares this loop: its
socket is polled here and its datagrams go to :class:`sitl.simcontrol_link.SimControlLink`. The wire (dialect, fast framing, decoding) is
:mod:`sitl.mavwire`; frame conversions go through :mod:`qball_common.frames`.
"""
from __future__ import annotations

import gc
import logging
import math
import select
import socket
import struct
import time
from dataclasses import dataclass

import numpy as np

from qball_common import geodesy, jit_inner
from qball_common.ports import HIL_BASE_PORT, SIM_BASE_PORT
from qball_common.truthlog import DEFAULT_MAX_MB, TruthLogWriter
from qball_common.signing import SigningConfig
from qball_common.spinwait import SpinBudget, spin_budget_s
from .linkstats import LatencyRecord, LinkCounters, fmt_counters as _fmt_counters
from .hilframe_builder import HilFrameBuilder
from .layout import A_CONTACT
from .mavwire import (SIM_COMPONENT_ID, _ACT_EXTRA, _ACT_ID, _ACT_SIZE, _ACT_UNPACK, _x25crc,
                      decode_datagram, mavlink)
from .simcontrol import SimControl
from .simcontrol_link import SimControlLink, heartbeat_msg
from .simulation import SimulationError, Simulator

__all__ = ["SitlBridge", "BridgeConfig"]

log = logging.getLogger(__name__)
_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
_DONTWAIT = socket.MSG_DONTWAIT
_monotonic = time.monotonic
_perf_counter = time.perf_counter
_isfinite = math.isfinite
#: the kernel timeout of the blocking wait for an answer on the HIL socket alone (wall clock):
#: at most this late are the re-send and link-lost checks of a frame whose answer is late
WAIT_SLICE_S = 0.002
#: during a fast lockstep the sim-control endpoint (and the sim-control HEARTBEAT) is served
#: at least this often (wall clock), by a step that waits on both sockets as all steps did
SERVICE_EVERY_S = 0.005
#: a paced run is checked over windows of this much wall time (s), and said to be behind the
#: wall clock when it ran slower than BEHIND_FRACTION of its speed over one
BEHIND_WINDOW_S = 5.0
BEHIND_FRACTION = 0.9
#: while the clock is held, the autopilot is sent a HEARTBEAT this often (wall clock), so that
#: it does not report the simulator lost
HELD_HEARTBEAT_S = 0.1


# --- the bridge --------------------------------------------------------------------------------

def _divides(hil_rate_hz: float, physics_rate_hz: float) -> bool:
    """A whole number of physics steps per HIL step."""
    n = physics_rate_hz / hil_rate_hz
    return math.isfinite(n) and abs(n - round(n)) <= 1e-9


def _exact(x: float) -> str:
    """``x`` in at most 6 digits when that is ``x``, else every digit it needs."""
    short = f"{x:.6g}"
    return short if float(short) == x else repr(x)


def _divisors_as_written(physics_rate_hz: float, count: int = 4) -> list[str]:
    """HIL rates that divide the physics rate as written down (333.333 is not 1000/3): those
    with at most 6 digits first, then exact ones."""
    def taken(r: str) -> bool:  # (a 6-digit 2 for 1.999999999998 Hz would be above it)
        return float(r) <= physics_rate_hz and _divides(float(r), physics_rate_hz)
    divisors = range(1, 1001)
    out = [r for r in (f"{physics_rate_hz / k:.6g}" for k in divisors) if taken(r)][:count]
    for exact in (repr(physics_rate_hz / k) for k in divisors):  # (1/1 is one: never empty)
        if len(out) >= count:
            break
        if exact not in out and taken(exact):
            out.append(exact)
    return sorted(out, key=float, reverse=True)


@dataclass(frozen=True)
class BridgeConfig:
    """Network and timing settings of :class:`SitlBridge`."""
    instance: int = 0
    bind: str = "127.0.0.1"
    hil_port: int | None = None  # default HIL_BASE_PORT + instance
    sim_port: int | None = None  # default SIM_BASE_PORT + instance
    hil_rate_hz: float = 250.0
    state_rate_hz: float | None = None  # HIL_STATE_QUATERNION rate; None = every HIL step
    speed: float = 1.0  # sim time = wall time * speed; math.inf = unpaced
    resend_timeout_s: float | None = None  # wall clock; None: 20 ms, at least 5 HIL periods
    link_lost_timeout_s: float = 0.5  # wall clock (qball-sitl: max(0.2, 0.5 / speed))
    lost_resend_s: float = 0.25  # re-send interval while the link is lost
    origin: geodesy.GeoOrigin | None = None  # None: DEFAULT_ORIGIN at the configured ground altitude
    truth_log_path: str | None = None  # binary truth log, one row per HIL step (qball_common.truthlog)
    truth_log_max_bytes: int | None = int(DEFAULT_MAX_MB * 1e6)  # it stops there; None: no limit
    stop_at_s: float | None = None  # stop (exit code 0) once sim time reaches this
    hold_at_s: float | None = None  # hold the clock when sim time reaches this (SIM_HOLD_AT)
    hold_on_disarm: bool = False  # hold the clock when the vehicle disarms (SIM_HOLD_DISARM)
    signing: SigningConfig | None = None  # MAVLink 2 signing of the sim-control endpoint
    #: busy-poll for the answer before blocking (wall clock; qball_common.spinwait); None:
    #: DEFAULT_SPIN_US when unpaced (speed inf), 0 (off) when paced
    spin_wait_s: float | None = None

    @property
    def sysid(self) -> int:
        return 1 + self.instance

    @property
    def hil_address(self) -> tuple[str, int]:
        port = HIL_BASE_PORT + self.instance if self.hil_port is None else self.hil_port
        return self.bind, port

    @property
    def sim_address(self) -> tuple[str, int]:
        port = SIM_BASE_PORT + self.instance if self.sim_port is None else self.sim_port
        return self.bind, port

    def validate(self, physics_rate_hz: float) -> None:
        """ValueError naming the setting when it cannot work with this physics rate."""
        if not 0 <= self.instance <= 254:
            raise ValueError(f"instance must be in [0, 254] (system id 1+i), got {self.instance}")
        # (the physics rate is the configuration's sim.physics_rate_hz: name both, since the
        # HIL rate may be the default the user never chose)
        what = f"hil_rate_hz (--hil-rate) = {_exact(self.hil_rate_hz)} Hz"
        physics = f"the physics rate sim.physics_rate_hz = {_exact(physics_rate_hz)} Hz"
        if not (math.isfinite(self.hil_rate_hz) and 0 < self.hil_rate_hz <= physics_rate_hz):
            raise ValueError(f"{what} must be in (0, {_exact(physics_rate_hz)}]: at most "
                             f"{physics}")
        if not _divides(self.hil_rate_hz, physics_rate_hz):
            examples = ", ".join(_divisors_as_written(physics_rate_hz))
            raise ValueError(f"{what} must divide {physics}: {_exact(physics_rate_hz)}/n for "
                             f"a whole n, e.g. {examples}")
        if self.state_rate_hz is not None:
            r = self.state_rate_hz
            if not (math.isfinite(r) and 0 < r <= self.hil_rate_hz):
                raise ValueError(f"state_rate_hz must be in (0, {self.hil_rate_hz:g}], "
                                 f"got {self.state_rate_hz}")
        if not (self.speed > 0):
            raise ValueError(f"speed must be > 0 (or inf for unpaced), got {self.speed}")
        for name in ("resend_timeout_s", "link_lost_timeout_s", "lost_resend_s"):
            v = getattr(self, name)
            if v is None and name == "resend_timeout_s":
                continue
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        for name, port in (("hil_port", self.hil_port), ("sim_port", self.sim_port)):
            if port is not None and not 0 <= port <= 65535:
                raise ValueError(f"{name} must be in [0, 65535], got {port}")
        v = self.spin_wait_s
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise ValueError(f"spin_wait_s must be a finite number >= 0, got {v}")


class SitlBridge:
    """Serves one simulator over the HIL link and the sim-control endpoint.

    ``run()`` blocks until :meth:`stop` (e.g. from a signal handler) and returns an exit code.
    """

    def __init__(self, sim: Simulator, cfg: BridgeConfig = BridgeConfig(), bus=None):
        self.bus = bus  # sitl.bus.SimBus or None: truth/wind out, wind/gust commands in
        cfg.validate(sim.cfg.sim.physics_rate_hz)
        self.sim = sim
        self.cfg = cfg
        self.control = SimControl(sim)
        self.clock = self.control.clock
        self.clock.hold_at_s = cfg.hold_at_s
        self.clock.hold_on_disarm = cfg.hold_on_disarm
        self.hil_counters = LinkCounters()
        self.sim_counters = LinkCounters()
        self._n_physics = int(round(sim.cfg.sim.physics_rate_hz / cfg.hil_rate_hz))
        self._resend_s = (max(0.02, 5.0 / cfg.hil_rate_hz) if cfg.resend_timeout_s is None
                          else cfg.resend_timeout_s)
        origin = cfg.origin or geodesy.GeoOrigin(geodesy.DEFAULT_ORIGIN.lat_deg,
                                                geodesy.DEFAULT_ORIGIN.lon_deg,
                                                sim.cfg.environment.ground_altitude_amsl_m)
        self.origin = origin
        state_every = (1 if cfg.state_rate_hz is None
                       else max(1, int(round(cfg.hil_rate_hz / cfg.state_rate_hz))))
        sysid = cfg.sysid
        #: the outgoing frame (its bytes, its encoders and frame state)
        self.frame_builder = HilFrameBuilder(sim, sysid=sysid, state_every=state_every,
                                      geo=geodesy.LocalGeodetic(origin))
        self._mav_hil = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=SIM_COMPONENT_ID)
        self._mav_hil.robust_parsing = True

        self._hil = self._open(cfg.hil_address, "HIL")
        try:
            self._ctl = self._open(cfg.sim_address, "sim-control")
        except OSError:
            self._hil.close()
            raise
        self._rlist = [self._hil, self._ctl]
        # the HIL socket blocks with a kernel timeout (one recvfrom per answer, no select);
        # every other call on it passes MSG_DONTWAIT, so it behaves as a non-blocking socket
        self._hil.setblocking(True)
        slice_s = min(WAIT_SLICE_S, self._resend_s)
        self._hil.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack(
            "@ll", int(slice_s), max(1, int(round((slice_s % 1.0) * 1e6)))))
        self._next_service = 0.0  # wall clock: the next step that also serves sim-control
        self.spin = SpinBudget(spin_budget_s(cfg.spin_wait_s, cfg.speed))
        self.sim_link = SimControlLink(self._ctl, self.control, sysid, self.sim_counters,
                                       cfg.signing)
        #: the sim-control endpoint's signing counters by cause (None without signing)
        self.signing_counters = self.sim_link.signing_counters

        self._stop = False
        self._peer: tuple[str, int] | None = None
        self._peer_rx_wall = 0.0
        self._lost = False
        self._resend_now = False
        self._warned: set = set()
        self._u = np.zeros(4)
        self._outstanding_us: int | None = None
        self._steps = 0
        self._truth_log = (TruthLogWriter(cfg.truth_log_path, cfg.truth_log_max_bytes)
                           if cfg.truth_log_path else None)
        self._truth_pending = False  # a truth row of the last step not written yet
        self.latency = LatencyRecord()
        self._lockstep_flag_warned = False
        # a new autopilot took over the HIL link of an armed flight and has not answered armed
        # yet: its first answers (disarmed, until it has seen the vehicle and decided to take
        # over in flight) are no disarm while the vehicle is off the ground
        self._takeover_undecided = False

    # --- sockets ---------------------------------------------------------------------------
    @staticmethod
    def _open(addr: tuple[str, int], what: str) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(addr)
        except OSError as exc:
            sock.close()
            raise OSError(exc.errno, f"cannot bind the {what} port {addr[0]}:{addr[1]}: "
                                     f"{exc.strerror} (another qball-sitl on this instance? "
                                     f"use --instance or --hil-port/--sim-port)") from None
        sock.setblocking(False)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        return sock

    @property
    def hil_address(self) -> tuple[str, int]:
        return self._hil.getsockname()

    @property
    def sim_address(self) -> tuple[str, int]:
        return self._ctl.getsockname()

    @property
    def counters(self) -> dict[str, dict[str, int]]:
        return {"hil": self.hil_counters.as_dict(), "sim": self.sim_counters.as_dict()}

    @property
    def steps(self) -> int:
        """HIL steps taken (answered frames)."""
        return self._steps

    def close(self) -> None:
        if self._truth_log is not None:
            self.flush_truth()
            self._truth_log.close()
            self._truth_log = None
        self._hil.close()
        self._ctl.close()

    def stop(self) -> None:
        """Ask :meth:`run` to return (safe from a signal handler)."""
        self._stop = True

    # --- main loop ---------------------------------------------------------------------------
    def run(self) -> int:
        """Serve until :meth:`stop`. Returns 0, or 1 when the simulation failed."""
        self.warm_up()
        # the start-up objects (imports, compiled kernels) live as long as the process: keep the
        # collector from scanning them again while serving (a full pass takes tens of ms)
        gc.freeze()
        log.info("HIL link on %s:%d (waiting for the autopilot's HEARTBEAT), sim-control on "
                 "%s:%d (system %d, component %d); %g Hz HIL, speed %s",
                 *self.hil_address, *self.sim_address, self.cfg.sysid, SIM_COMPONENT_ID,
                 self.cfg.hil_rate_hz,
                 "max" if math.isinf(self.cfg.speed) else f"{self.cfg.speed:g}")
        self.frame_builder.build(self.sim.read_sensor_array().tolist(), self.control.mocap_drop)
        speed = self.cfg.speed
        paced = not math.isinf(speed)
        wall0 = sim0 = 0.0
        anchored = False
        code = 0
        stream_wall0 = None  # wall clock and sim time of the first frame sent
        stream_sim0 = 0.0
        steps0 = 0
        perf_counter = time.perf_counter
        latency_add = self.latency.add
        answer_s = None  # the wall time the last frame took to be answered, not booked yet
        behind = None  # paced: (wall, sim time) where the current speed window began
        try:
            while not self._stop:
                if self._peer is None:
                    self._poll(0.05)
                    anchored = False
                    continue
                if self.hold_due():
                    self._serve_held()  # until released or stopped; sim time stands still
                    anchored = False
                    continue
                if paced:
                    t = self.frame_builder.t_us * 1e-6
                    now = time.monotonic()
                    if not anchored:
                        behind = None  # (a hold, no autopilot: the speed is measured anew)
                    lat = self.latency
                    if behind is None:
                        behind = (now, t, lat.sum_s, lat.n)
                    elif now - behind[0] >= BEHIND_WINDOW_S:
                        n = lat.n - behind[3]
                        self._warn_if_behind(speed, (t - behind[1]) / (now - behind[0]),
                                             (lat.sum_s - behind[2]) / n if n else math.nan)
                        behind = (now, t, lat.sum_s, lat.n)
                    if not anchored or now - (wall0 + (t - sim0) / speed) > 0.2:
                        wall0, sim0, anchored = now, t, True  # start, or fell behind: re-anchor
                    target = wall0 + (t - sim0) / speed
                    while now < target and not self._stop:
                        self._poll(min(target - now, 0.05))
                        now = time.monotonic()
                    if self._stop:
                        break
                sent = perf_counter()
                if stream_wall0 is None:
                    stream_wall0, stream_sim0, steps0 = sent, self.sim.t_s, self._steps
                self.send_frame()
                # the bookkeeping of the last step, while the autopilot computes its answer
                if answer_s is not None:
                    latency_add(answer_s)
                    answer_s = None
                self.flush_truth()
                if not self._await_answer():
                    break
                answer_s = perf_counter() - sent
                self.step()
        except SimulationError as exc:
            log.error("simulation stopped: %s", exc)
            code = 1
        stream_end = perf_counter()
        if answer_s is not None:
            latency_add(answer_s)
        self.flush_truth()
        self.log_summary(stream_wall0, stream_sim0, steps0, stream_end)
        return code

    # --- the parts of a loop (also driven by sitl.fleet for many vehicles in one loop) ------
    def hold_due(self) -> bool:
        """The clock is held, or its hold time has come: the next frame waits."""
        clock = self.clock
        return clock.held or (clock.hold_at_s is not None and clock.hold_due(self.sim.t_s))

    def check_link(self, now: float, waited_warn: float) -> float:
        """While a frame waits for its answer at wall time ``now``: report the link lost (no
        packet for ``link_lost_timeout_s``) or, at ``waited_warn``, an autopilot that talks but
        does not answer. Returns the next ``waited_warn`` (inf once reported)."""
        lost_s = self.cfg.link_lost_timeout_s
        if not self._lost and now - self._peer_rx_wall >= lost_s:
            self._lost = True
            log.warning("HIL link lost: no packet from the autopilot at %s:%d for %.1f s; "
                        "sim time frozen at %.3f s, waiting", *self._peer,
                        now - self._peer_rx_wall, self.frame_builder.t_us * 1e-6)
        elif not self._lost and now >= waited_warn:
            waited_warn = math.inf
            log.warning("the autopilot at %s:%d talks but has not answered HIL_SENSOR "
                        "time_usec=%d for %.1f s (is it in lockstep and echoing time_usec?)",
                        *self._peer, self.frame_builder.t_us, lost_s)
        return waited_warn

    def _warn_if_behind(self, speed: float, achieved: float, answer_s: float) -> None:
        """A paced run that keeps slower than asked (the autopilot or this machine cannot
        answer each frame within its share of the wall clock) says so, once per
        :data:`BEHIND_WINDOW_S` of wall time it lasts (``achieved``: its speed over the
        window, ``answer_s``: the mean wall time a frame took to be answered)."""
        if not achieved < BEHIND_FRACTION * speed:
            return
        log.warning("t=%.1f s: behind the wall clock: x%.3g real time over the last %g s of "
                    "wall time, not the x%g asked (a frame took %.1f ms to be answered on "
                    "average, its share is %.1f ms)", self.frame_builder.t_us * 1e-6, achieved,
                    BEHIND_WINDOW_S, speed, answer_s * 1e3,
                    1e3 / (self.cfg.hil_rate_hz * speed))

    def log_summary(self, stream_wall0: float | None, stream_sim0: float, steps0: int,
                    stream_end: float) -> None:
        """The end of a run in the log: steps, link counters, latency and the stream's
        real-time factor since the first frame (sent at ``stream_wall0``, sim time
        ``stream_sim0``, after ``steps0`` steps; None: no frame was sent)."""
        log.info("stopped after %d HIL steps (t = %.3f s); HIL link %s; sim-control %s",
                 self._steps, self.sim.t_s, _fmt_counters(self.hil_counters),
                 _fmt_counters(self.sim_counters))
        if self.signing_counters is not None:
            log.info("sim-control signing: %s", " ".join(
                f"{k}={v}" for k, v in self.signing_counters.as_dict().items()))
        log.info("HIL latency (wall time from sending a frame to its answer): %s",
                 self.latency.describe())
        if self.spin.budget_s > 0.0:
            log.info("HIL answer spin: %s", self.spin.describe())
        helpers = jit_inner.describe_python_calls()
        if helpers is not None:
            log.info("%s", helpers)
        if stream_wall0 is not None:
            wall = stream_end - stream_wall0
            sim_s = self.sim.t_s - stream_sim0
            log.info("HIL stream: %d steps, %.3f s of sim time in %.3f s of wall time since "
                     "the first frame (x%.2f real time)", self._steps - steps0, sim_s, wall,
                     sim_s / wall if wall > 0 else math.inf)

    @property
    def peer(self) -> tuple[str, int] | None:
        """The autopilot's address (None until its first HEARTBEAT)."""
        return self._peer

    @property
    def stopping(self) -> bool:
        """:meth:`stop` was called, or ``--stop-at`` was reached: serve no further step."""
        return self._stop

    @property
    def sockets(self) -> tuple[socket.socket, socket.socket]:
        """The HIL socket and the sim-control socket (to wait on them in another loop; the HIL
        socket blocks with a kernel timeout, so read it with MSG_DONTWAIT there)."""
        return self._hil, self._ctl

    @property
    def resend_timeout_s(self) -> float:
        """Wall time a frame waits for its answer before it is sent again."""
        return self._resend_s

    @property
    def resend_interval_s(self) -> float:
        """The wait before the next resend: :attr:`resend_timeout_s`, or ``lost_resend_s``
        while the link is lost."""
        return self.cfg.lost_resend_s if self._lost else self._resend_s

    def warm_up(self) -> None:
        """Compile (or load from the cache) the step kernel on a scratch copy of the
        simulator, so that the first lockstep answer is not held up by the JIT."""
        Simulator(self.sim.cfg).step_and_read(np.zeros(4), self._n_physics)

    def held_heartbeat(self) -> bytes:
        """The HEARTBEAT (MAV_STATE_STANDBY) that tells the autopilot, while the clock is
        held, that the simulator is alive."""
        return heartbeat_msg(mavlink.MAV_STATE_STANDBY).pack(self._mav_hil)

    def send_to_peer(self, data: bytes) -> None:
        """Send ``data`` to the autopilot, if there is one (never blocks; errors counted)."""
        if self._peer is None:
            return
        try:
            self._hil.sendto(data, _DONTWAIT, self._peer)
        except OSError:
            self.hil_counters.tx_errors += 1

    def take_resend_now(self) -> bool:
        """Whether the frame must go out at once (a restored link, a new autopilot); clears
        the request."""
        now = self._resend_now
        self._resend_now = False
        return now

    def excuse_silence(self, now: float) -> None:
        """The autopilot had nothing to answer until wall time ``now`` (the clock was held):
        its silence until then does not count towards a lost link."""
        self._peer_rx_wall = max(self._peer_rx_wall, now)

    def flush_truth(self) -> None:
        """Write the truth row of the last step, if it is not written yet (run() does it
        while the autopilot computes its next answer)."""
        if self._truth_pending:
            self._write_truth()

    def _serve_held(self) -> None:
        """While the clock is held: serve both endpoints, and tell the autopilot every
        :data:`HELD_HEARTBEAT_S` that the link is alive (HEARTBEAT, MAV_STATE_STANDBY) so that
        it does not report the simulator lost."""
        log.info("t=%.3f s: clock held; set SIM_HOLD 0 to release", self.frame_builder.t_us * 1e-6)
        hb = self.held_heartbeat()
        next_hb = 0.0
        while self.clock.held and not self._stop:
            now = time.monotonic()
            if now >= next_hb and self._peer is not None:
                next_hb = now + HELD_HEARTBEAT_S
                self.send_to_peer(hb)
            self._poll(0.05)
        self.excuse_silence(time.monotonic())

    def send_frame(self) -> None:
        """Send the current frame to the autopilot (again, on a resend) and make it the one
        awaited."""
        try:
            self._hil.sendto(self.frame_builder.frame, _DONTWAIT, self._peer)
        except OSError:
            self.hil_counters.tx_errors += 1
        self._outstanding_us = self.frame_builder.t_us
        self._resend_now = False

    def _await_answer(self) -> bool:
        """Wait for the answer to the outstanding frame (re-sending it on timeouts). Returns
        False when stopped.

        The answer of a lockstep step is awaited on the HIL socket alone: one blocking
        ``recvfrom`` (kernel timeout :data:`WAIT_SLICE_S`), the system calls of a bare UDP
        echo. At least every :data:`SERVICE_EVERY_S` of wall time, and whenever that one
        datagram is not the answer (late, stale, from another sender), the wait goes on on both
        sockets (:meth:`_poll`), serving the sim-control endpoint as before."""
        start = now = _monotonic()
        if now < self._next_service:
            if self.spin.take() and self._spin_for_answer():
                answered = True
            else:
                answered = False
                try:
                    data, addr = self._hil.recvfrom(65535)
                except OSError:  # the kernel timeout (EAGAIN), or an ICMP error
                    pass
                else:
                    answered = self.on_hil_datagram(data, addr)
            if answered:
                if self.bus is not None:
                    self.bus.apply_pending(self.sim, self.clock)
                return True
            now = _monotonic()
        else:
            self._next_service = now + SERVICE_EVERY_S
        next_resend = start + self._resend_s
        waited_warn = start + self.cfg.link_lost_timeout_s
        while not self._stop:
            timeout = next_resend - now
            if timeout > 0.05:
                timeout = 0.05
            elif timeout < 0.0:
                timeout = 0.0
            if self._poll(timeout):
                return True
            now = time.monotonic()
            if self.take_resend_now():
                next_resend = now  # restored / new autopilot: send the frame at once
                waited_warn = now + self.cfg.link_lost_timeout_s
            waited_warn = self.check_link(now, waited_warn)
            if now >= next_resend:
                self.send_frame()
                self.hil_counters.resends += 1
                next_resend = now + self.resend_interval_s
        return False

    def _spin_for_answer(self) -> bool:
        """Poll the HIL socket for the answer for up to :attr:`spin`'s budget of wall time
        (each datagram handled as a blocking wait would). True when it came."""
        spin = self.spin
        recvfrom = self._hil.recvfrom
        end = _perf_counter() + spin.budget_s
        while True:
            try:
                data, addr = recvfrom(65535, _DONTWAIT)
            except BlockingIOError:
                if _perf_counter() < end:
                    continue
                spin.miss()
                return False
            except OSError:  # an ICMP error: wait as without spinning
                return False
            if self.on_hil_datagram(data, addr):
                spin.hit()
                return True

    def _poll(self, timeout: float) -> bool:
        """One wait on both sockets; handles what arrived. True when the outstanding frame was
        answered (the command is then in ``self._u``)."""
        answered = False
        try:
            readable = select.select(self._rlist, (), (), timeout)[0]
        except InterruptedError:  # pragma: no cover - PEP 475 retries; kept for safety
            readable = ()
        for sock in readable:
            try:
                data, addr = sock.recvfrom(65535, _DONTWAIT)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:  # e.g. ICMP port unreachable reported on some platforms
                continue
            if sock is self._hil:
                answered = self.on_hil_datagram(data, addr) or answered
            else:
                self.sim_link.on_datagram(data, addr)
        self.sim_link.service(time.monotonic())
        if self.bus is not None:
            self.bus.apply_pending(self.sim, self.clock)  # also while sim time is frozen
        return answered

    def step(self) -> None:
        """One HIL step with the answered command: the physics, the truth row marked for
        writing (:meth:`flush_truth`), the next frame built."""
        sim = self.sim
        s = sim.step_and_read(self._u, self._n_physics)
        self._steps += 1
        if self.bus is not None:
            self.bus.after_step(sim)
        # the truth row (state after the step, the command that made it) is written after the
        # next frame went out, off the lockstep's critical path; X, aux and u stay as they are
        # until the answer to that frame arrives
        self._truth_pending = self._truth_log is not None
        stop_at_s = self.cfg.stop_at_s
        if stop_at_s is not None and sim.t_s >= stop_at_s - 1e-9:
            log.info("t=%.3f s: reached --stop-at, stopping", sim.t_s)
            self._stop = True
        self.frame_builder.build(s, self.control.mocap_drop)

    def _write_truth(self) -> None:
        self._truth_pending = False
        self._truth_log.write(self.sim.X, self.sim.aux, self._u)

    # --- HIL link input ----------------------------------------------------------------------
    def on_hil_datagram(self, data: bytes, addr) -> bool:
        c = self.hil_counters
        c.datagrams += 1
        # fast path: one unsigned MAVLink 2 HIL_ACTUATOR_CONTROLS from the autopilot
        if (addr == self._peer and len(data) >= 12 and data[0] == 253 and data[2] == 0
                and data[7] == _ACT_ID and data[8] == 0 and data[9] == 0
                and len(data) == 12 + data[1]):
            n = data[1]
            if _x25crc(data[1:10 + n] + _ACT_EXTRA) != data[10 + n] | (data[11 + n] << 8):
                c.bad_crc += 1
                return False
            p = data[10:10 + n]
            if n < _ACT_SIZE:
                p += bytes(_ACT_SIZE - n)
            v = _ACT_UNPACK(p[:_ACT_SIZE])
            c.messages += 1
            self._peer_rx_wall = _monotonic()  # _on_peer_packet, inline
            if self._lost:
                self._on_peer_packet()
            return self._on_actuators(v[0], v[2:6], v[18], v[1])
        answered = False
        for msg in decode_datagram(self._mav_hil, data, c):
            answered = self._on_hil_message(msg, addr) or answered
        return answered

    def _on_peer_packet(self) -> bool:
        """Bookkeeping for any valid packet from the autopilot. Always False. (The fast path
        of :meth:`on_hil_datagram` does it inline and calls this only when the link was lost.)"""
        self._peer_rx_wall = _monotonic()
        if self._lost:
            self._lost = False
            self._resend_now = True
            log.info("HIL link restored: autopilot at %s:%d; resuming at t = %.3f s",
                     *self._peer, self.frame_builder.t_us * 1e-6)
        return False

    def _on_hil_message(self, msg, addr) -> bool:
        mid = msg.get_msgId()
        if addr != self._peer:
            if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                return self._adopt(addr, msg)
            self.hil_counters.foreign += 1
            return False
        self._on_peer_packet()
        if mid == _ACT_ID:
            return self._on_actuators(msg.time_usec, msg.controls[0:4], msg.mode, msg.flags)
        return False

    def _adopt(self, addr, msg) -> bool:
        now = time.monotonic()
        if self._peer is not None and not self._lost:  # only a lost autopilot is replaced
            self.hil_counters.foreign += 1
            if addr not in self._warned:
                self._warned.add(addr)
                log.warning("ignoring a second autopilot at %s:%d (system %d) while %s:%d is "
                            "answering; two autopilots on one HIL port? (use --instance)",
                            *addr, msg.get_srcSystem(), *self._peer)
            return False
        old = self._peer
        self._peer = addr
        self._peer_rx_wall = now
        self._lost = False
        self._resend_now = True
        self._warned.discard(addr)
        if old is None:
            log.info("autopilot (system %d) at %s:%d: starting the HIL stream at t = %.3f s",
                     msg.get_srcSystem(), *addr, self.frame_builder.t_us * 1e-6)
        else:
            log.info("HIL link restored: new autopilot (system %d) at %s:%d continues the "
                     "flight at t = %.3f s", msg.get_srcSystem(), *addr, self.frame_builder.t_us * 1e-6)
            self._takeover_undecided = self.clock.armed
        return False

    def _on_actuators(self, time_usec: int, controls, mode: int, flags: int) -> bool:
        if time_usec != self._outstanding_us:
            self.hil_counters.stale += 1
            return False
        u = self._u
        armed = bool(mode & _ARMED)
        if armed is not self.clock.armed:
            # the flight clock starts (or ends) here; not at a new autopilot's first answers
            # over an airborne vehicle (it answers disarmed until it has decided to take over:
            # the flight goes on, or the vehicle comes down and its disarm counts there)
            if armed or not self._takeover_undecided or self.sim.aux[A_CONTACT] >= 0.5:
                self.clock.set_armed(armed, self.sim.t_s)  # the frame's time
                self._takeover_undecided = False
        elif self._takeover_undecided:  # answered armed, as the flight: it took over
            self._takeover_undecided = False
        if armed:
            c0, c1, c2, c3 = controls
            if not (_isfinite(c0) and _isfinite(c1) and _isfinite(c2) and _isfinite(c3)):
                self.hil_counters.bad_controls += 1
                if "nonfinite" not in self._warned:
                    self._warned.add("nonfinite")
                    log.warning("dropping HIL_ACTUATOR_CONTROLS with non-finite controls %s",
                                list(controls))
                return False
            if not (0.0 <= c0 <= 1.0 and 0.0 <= c1 <= 1.0 and 0.0 <= c2 <= 1.0
                    and 0.0 <= c3 <= 1.0):
                # applied clipped to [0, 1] (a motor saturates), counted and said once
                self.hil_counters.clipped_controls += 1
                if "clipped" not in self._warned:
                    self._warned.add("clipped")
                    log.warning("motor commands outside [0, 1] are applied clipped (first: %s "
                                "at t = %.3f s); counted as clipped_controls",
                                [float(c) for c in controls], time_usec * 1e-6)
            u[0] = c0
            u[1] = c1
            u[2] = c2
            u[3] = c3
        else:
            u[:] = 0.0
        if not flags & 1 and not self._lockstep_flag_warned:
            self._lockstep_flag_warned = True
            log.warning("the autopilot does not set the lockstep flag (HIL_ACTUATOR_CONTROLS."
                        "flags bit 0); this SITL always steps in lockstep")
        self._outstanding_us = None
        return True
