"""The autopilot application: HIL link -> estimator -> commander -> control cascade -> HIL link,
with the GCS link served in the same loop.

One control step per HIL_SENSOR frame (lockstep with the SITL). Sim time, taken from the
frames, is the only clock of estimation and control; the wall clock is read only for link
timeouts (HIL link lost, GCS heartbeat loss) and for the GCS heartbeat fallback while the sim is
frozen.

While frames stream, each one is awaited on the HIL socket alone (:meth:`HilClient.wait`: one
blocking receive, no ``select``) and answered with one datagram; the GCS socket is read by a
``select`` on both sockets at least every ``GCS_POLL_EVERY_S`` of wall time and whenever no
frame came within ``HIL_WAIT_SLICE_S``; once no frame came for 0.1 s every wait is that
``select``, as before.
"""
from __future__ import annotations

import gc
import logging
import select
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from qball_common import jit_inner
from qball_common.controllers import DEFAULT_CONTROLLER
from qball_common.geodesy import DEFAULT_ORIGIN
from qball_common.ports import LOOPBACK, ports_for_instance
from qball_common.spinwait import SpinBudget, spin_budget_s

from .commander import Commander, CommanderParams, Mode
from .core import FlightCore
from .external_core import controller_gains, make_flight_core
from .estimator import I_MOC_QUAT, I_MOC_T, I_T
from .hil import HilClient
from .trajectory import paper_reference

log = logging.getLogger(__name__)

HIL_LOST_WALL_S = 0.5  # default at --speed 1; see hil_timeout_for


def hil_timeout_for(speed: float) -> float:
    """Wall time without a sensor frame after which the SITL is reported lost: 0.5 s at real
    time, shorter when faster (at most 1 s of sim time up to 5x), never below 0.2 s."""
    return max(0.2, HIL_LOST_WALL_S / speed)
HIL_HEARTBEAT_WALL_S = 0.5
#: while the simulator holds its clock (HEARTBEATs, no frames: sim time stands still) its link
#: is reported lost only after this much wall time without a HEARTBEAT, or the normal timeout
#: if longer: it keeps the link alive with a HEARTBEAT every 0.1 s, and a busy machine can delay
#: one past the 0.2 s an unpaced link allows (sim time does not move, so nothing is late)
HIL_HELD_LOST_WALL_S = 1.0
#: the kernel timeout of the lockstep wait for a frame on the HIL socket alone (wall clock;
#: the wait on both sockets had this timeout too)
HIL_WAIT_SLICE_S = 0.02
#: while frames stream, the GCS link's socket is read at least this often (wall clock), by a
#: wait on both sockets as every wait was before
GCS_POLL_EVERY_S = 0.005


@dataclass
class AutopilotOptions:
    instance: int = 0
    sitl_host: str = "127.0.0.1"
    sitl_port: int | None = None  # default 4560 + instance
    bind_host: str = "127.0.0.1"
    gcs_port: int | None = None  # local port of the GCS link, default 18570 + instance
    gcs_outputs: list[tuple[str, int]] | None = None  # default [(127.0.0.1, 14550 + instance)]
    controller: str = DEFAULT_CONTROLLER
    hil_rate_hz: float = 250.0
    speed_factor: float = 1.0
    experiment: str | None = None  # "paper" | "paper-smooth": fly the paper's scenario from t = 0
    params_file: str | None = None
    tlog_path: str | None = None
    origin: tuple[float, float, float] = DEFAULT_ORIGIN.as_tuple()
    air_restart: bool = True  # a restarted autopilot that finds itself flying takes over in HOLD
    gain_overrides: dict = field(default_factory=dict)
    zenoh: str | None = None  # zenoh endpoint: publish controller internals on the bus
    signing_key_file: str | None = None  # MAVLink 2 signing of the GCS link (qball_common.signing)
    hil_timeout_s: float | None = None  # None: hil_timeout_for(speed_factor)
    identity: str = "px4"  # HEARTBEAT autopilot type: "px4" or "generic" (gcs.link.IDENTITIES)
    #: busy-poll for the next frame before blocking (wall clock; qball_common.spinwait); None:
    #: DEFAULT_SPIN_US when unpaced (speed_factor inf), 0 (off) when paced
    spin_wait_s: float | None = None

    @property
    def sysid(self) -> int:
        return 1 + self.instance


class Autopilot:
    def __init__(self, opts: AutopilotOptions):
        self.opts = opts
        i = opts.instance
        ports = ports_for_instance(i)
        # the controller is chosen here: a built-in's compiled cascade, or module:Name
        self.core = make_flight_core(opts.controller,
                                     controller_gains(opts.controller, **opts.gain_overrides),
                                     opts.hil_rate_hz)
        self.commander = Commander(CommanderParams())
        from .mission.executor import attach_executor
        # missions are global about the origin (home altitude = origin altitude); the GCS
        # link's mission server fills the executor's store
        attach_executor(self.commander, opts.origin)
        from .gcs.link import GcsLink
        from .params import ParamStore
        self.params = ParamStore(self.core, self.commander)
        if opts.params_file:
            self.params.load(opts.params_file)
        spin = SpinBudget(spin_budget_s(opts.spin_wait_s, opts.speed_factor))  # ValueError first
        self.hil = HilClient((opts.sitl_host, opts.sitl_port or ports.hil), sysid=opts.sysid,
                             bind=(opts.bind_host, 0))
        self.hil.spin = spin
        signing = None
        if opts.signing_key_file is not None:
            from qball_common.signing import SigningConfig, key_file_is_private
            signing = SigningConfig.from_file(opts.signing_key_file)  # ValueError: bad file
            if not key_file_is_private(opts.signing_key_file):
                log.warning("signing key file %s is readable by group/others (chmod 600 it)",
                            opts.signing_key_file)
            log.info("GCS link: MAVLink 2 signing on (key %s)", signing.fingerprint)
        outputs = opts.gcs_outputs if opts.gcs_outputs is not None else [(LOOPBACK, ports.gcs_out)]
        self.gcs = GcsLink(self.commander, self.params, self.core, sysid=opts.sysid, compid=1,
                           bind=(opts.bind_host, opts.gcs_port if opts.gcs_port is not None else ports.gcs_link),
                           outputs=outputs, origin=opts.origin, speed_factor=opts.speed_factor,
                           tlog_path=opts.tlog_path, signing=signing,
                           identity=opts.identity)
        self.est_ok = False
        self.last_t_s = -1.0
        self.steps = 0
        self._started_experiment = False
        self._decided_air_restart = False
        self._hil_lost = False
        self._last_frame_wall = time.monotonic()
        self._last_link_wall = self._last_frame_wall  # a frame or a HEARTBEAT from the SITL
        self._hil_heartbeats = 0
        self._sim_held = False  # HEARTBEATs came after the last frame: the clock is held
        self._last_hb_wall = 0.0
        self._answered_usec: int | None = None
        self.bus = None
        self._bus_seen = None  # (mode, armed, est_ok) of the last status queued on the bus
        if opts.zenoh:
            from .bus import AutopilotBus, AutopilotBusSettings
            self.bus = AutopilotBus(opts.sysid, AutopilotBusSettings(connect=(opts.zenoh,)))
        self.resent_answers = 0
        self.numerical_faults = 0
        self.controller_faults = 0

    # ------------------------------------------------------------------------------------------
    def _start_experiment(self) -> None:
        onset = 2.0 if self.opts.experiment == "paper-smooth" else 0.0
        c = self.commander
        c.armed = True
        c.home_enu_m = np.zeros(3)

        def ref(t_s: float, out: np.ndarray) -> None:
            paper_reference(t_s, onset, 0.0, out)

        c.start_trajectory(ref, t0_s=0.0)
        c.say(6, f"experiment {self.opts.experiment}: flying the paper's scenario from t = 0")
        self._started_experiment = True

    def _maybe_air_restart(self) -> None:
        c = self.commander
        if self._decided_air_restart or not self.est_ok:
            return
        self._decided_air_restart = True
        if self.opts.air_restart and not c.armed and self.core.E[2] > 0.15:
            c.take_over_in_flight(self.core.E)

    @property
    def last_frame_wall(self) -> float:
        """Wall time (monotonic) of the last sensor frame from the SITL."""
        return self._last_frame_wall

    def control_step(self) -> None:
        hil = self.hil
        S = hil.S
        ft = hil.frame_time_usec
        if ft == self._answered_usec:
            # the SITL re-sent a frame whose answer was lost: answer again, do not step twice
            hil.send_actuators(self.core.u, self.commander.armed)
            self.resent_answers += 1
            return
        self._answered_usec = ft
        t = float(S[I_T])
        if t < self.last_t_s - 1e-6:
            log.warning("t=%.3f s: sim time went back (SITL restarted): resetting the flight core", t)
            self.core.reset()
            if S[I_MOC_T] > t:  # a mocap sample of the previous run: not valid any more
                S[I_MOC_T] = -1.0
            self.commander.armed = False
            self.commander.mode = Mode.POSITION
            self._started_experiment = False
            self._decided_air_restart = False
            self.est_ok = False
        if self.opts.experiment and not self._started_experiment:
            self._start_experiment()
        core, commander = self.core, self.commander
        R = commander.update(t, core.dt_s, core.E, self.est_ok)
        self.est_ok = core.step(S, R, commander.armed)
        fault = core.take_controller_fault()
        if fault is not None:  # the user's controller failed: the built-in flies, failsafe
            self.controller_faults += 1
            log.error("t=%.3f s: %s: the built-in controller flies in its place", t, fault)
            commander.controller_fault(fault)
        if not core.outputs_finite():  # never send or keep a NaN: reset, failsafe
            self.numerical_faults += 1
            log.error("t=%.3f s: non-finite motor command or estimate: flight core reset", t)
            core.reset()
            # the estimate until the estimator has started again: where the vehicle was last
            # seen (not zeros: the landing would read them as "on the ground" and disarm in
            # the air)
            core.forget_estimate(commander.last_pose())
            self.est_ok = False
            commander.numerical_fault()
        # the bus sees the state of this step as before, published after the answer went out
        armed, mode = commander.armed, commander.mode
        if not self.opts.experiment:
            self._maybe_air_restart()
        hil.send_actuators(core.u, commander.armed)
        if self.bus is not None:
            self.bus.publish_step(t, self.core, armed=armed, est_ok=self.est_ok)
            seen = (mode, armed, self.est_ok)  # a change goes out at once, not throttled
            self.bus.publish_status(t, force=seen != self._bus_seen, mode=mode.name,
                                    armed=armed, controller=self.opts.controller,
                                    est_ok=self.est_ok)
            self._bus_seen = seen
        self.last_t_s = t
        self.steps += 1

    def warm_up(self) -> None:
        """Load every compiled kernel a control step runs (from the on-disk cache, ~0.4 s) on
        scratch state, before the SITL starts streaming: on the first frame (or the first
        step that needs one) they would hold up the lockstep, and the SITL would re-send that
        frame every resend timeout."""
        scratch = np.zeros_like(self.hil.S)
        scratch[I_MOC_QUAT] = 1.0  # a valid (level) motion-capture attitude at t = 0
        warm = FlightCore(self.core.gains, self.opts.hil_rate_hz)
        warm.step(scratch, np.zeros_like(self.commander.R), False)
        warm.outputs_finite()  # the numerical-fault check after every step (all_finite)
        paper_reference(0.0, 0.0, 0.0, np.zeros_like(self.commander.R))

    def run(self, stop: threading.Event | None = None, max_steps: int | None = None) -> int:
        stop = stop or threading.Event()
        log.info("autopilot %d: HIL client on %s:%d to %s:%d, GCS link on %s; controller %s",
                 self.opts.instance, *self.hil.sock.getsockname()[:2], self.hil.sitl_addr[0],
                 self.hil.sitl_addr[1], self.gcs.local_address, self.opts.controller)
        self.warm_up()
        # the objects of start-up (imports, compiled kernels) live as long as the process: keep
        # the collector from scanning them again and again while flying (a full pass over them
        # takes tens of ms)
        gc.freeze()
        self.hil.send_heartbeat()
        socks = [self.hil.sock, self.gcs.sock]
        hil_timeout = (self.opts.hil_timeout_s if self.opts.hil_timeout_s is not None
                       else hil_timeout_for(self.opts.speed_factor))
        # lockstep: the next frame is awaited on the HIL socket alone (one blocking recv), and
        # on both sockets (select) at least every GCS_POLL_EVERY_S and whenever none came
        hil, gcs = self.hil, self.gcs
        hil.set_wait_timeout(HIL_WAIT_SLICE_S)
        next_select = 0.0
        monotonic = time.monotonic
        stopped = stop.is_set
        on_frame = self.on_frame
        try:
            while not stopped():
                if max_steps is not None and self.steps >= max_steps:
                    break
                wall = monotonic()
                if (wall < next_select and wall - self._last_frame_wall < 0.1
                        and hil.wait()):  # frames stream: the fast path
                    got = True
                    wall = monotonic()
                else:
                    next_select = wall + GCS_POLL_EVERY_S
                    r, _, _ = select.select(socks, [], [], 0.02)
                    wall = monotonic()
                    if gcs.sock in r:
                        gcs.poll(wall)
                    got = hil.sock in r and hil.poll()
                if got:
                    on_frame(wall)
                else:
                    self.on_idle(wall, hil_timeout)
        finally:
            self.finish()
        return 0

    # --- the loop's parts (also driven by autopilot.fleet for many vehicles in one loop) ---
    def on_frame(self, wall: float) -> None:
        """A complete sensor frame arrived at wall time ``wall``: step and answer it, then
        send the telemetry due."""
        self._last_link_wall = wall
        if self._hil_lost:
            log.info("t=%.3f s: HIL link restored", self.hil.S[I_T])
            self.commander.say(5, "simulator link restored")
            self._hil_lost = False
        self._last_frame_wall = wall
        self._sim_held = False
        self.control_step()
        self.gcs.update(self.last_t_s, wall)

    def on_idle(self, wall: float, hil_timeout: float) -> None:
        """No frame now: a simulator holding its clock (heartbeats) is alive, a silent one is
        reported lost after ``hil_timeout`` wall seconds and sent HEARTBEATs, and the
        telemetry due is sent."""
        hbs = self.hil.stats["heartbeats"]
        if hbs != self._hil_heartbeats:  # the SITL holds its clock: alive, no frames
            self._hil_heartbeats = hbs
            self._last_link_wall = wall
            self._sim_held = True
            if self._hil_lost:
                log.info("t=%.3f s: HIL link restored (simulator clock held)", self.hil.S[I_T])
                self.commander.say(5, "simulator link restored")
                self._hil_lost = False
        if self._sim_held:
            hil_timeout = max(hil_timeout, HIL_HELD_LOST_WALL_S)
        if (wall - self._last_link_wall > hil_timeout and not self._hil_lost
                and self.hil.stats["frames"] > 0):
            self._hil_lost = True
            log.warning("t=%.3f s: HIL link lost (no %s for %.1f s)", self.last_t_s,
                        "HEARTBEAT of the held simulator" if self._sim_held else "sensor frame",
                        hil_timeout)
            self.commander.say(3, "simulator link lost")
        if wall - self._last_hb_wall > HIL_HEARTBEAT_WALL_S and \
                wall - self._last_frame_wall > 0.1:
            self.hil.send_heartbeat()
            self._last_hb_wall = wall
        self.gcs.update(max(self.last_t_s, 0.0), wall)

    def finish(self) -> None:
        """Log the link counters and close the links (the end of :meth:`run`)."""
        links = (" ".join(f"{k}={v}" for k, v in self.gcs.stats.items()),
                 " ".join(f"{k}={v}" for k, v in self.hil.stats.items()))
        if self.steps:
            log.info("stopped after %d control steps (t = %.3f s); GCS link %s; HIL link %s",
                     self.steps, self.last_t_s, *links)
        else:  # no sim time to tell: the simulator never sent a frame, or none was stepped
            log.info("stopped before the first control step (%s); GCS link %s; HIL link %s",
                     "no simulator connected" if self.hil.stats["frames"] == 0
                     else "HIL frames received, none stepped", *links)
        if self.hil.spin.budget_s > 0.0:
            log.info("HIL wait spin: %s", self.hil.spin.describe())
        helpers = jit_inner.describe_python_calls()
        if helpers is not None:
            log.info("%s", helpers)
        if self.gcs.signing_counters is not None:
            log.info("GCS link signing: %s", " ".join(
                f"{k}={v}" for k, v in self.gcs.signing_counters.as_dict().items()))
        self.gcs.close()
        if self.bus is not None:
            self.bus.close()
        self.hil.close()
