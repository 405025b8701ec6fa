"""A simulator + autopilot pair for a user's own test: start it, fly it, wait on it, stop it.

::

    from qball_flights.harness import start_stack

    with start_stack(controller="rbf", seed=0, speed="max") as stack:
        stack.gcs.arm()
        stack.gcs.takeoff(1.0)
        stack.wait_altitude(1.0, tol_m=0.1, timeout_s=30)
        stack.gcs.land()
        stack.wait_disarmed(timeout_s=60)

:func:`start_stack` starts ``qball-sitl`` and ``qball-autopilot`` (``python -m sitl.cli`` /
``python -m autopilot.cli`` of the running interpreter, so an installed package works as well
as a checkout) on free loopback ports, connects a ground station to the autopilot and to the
simulator's sim-control endpoint, and returns once the vehicle's HEARTBEAT has come and its
sim time advances. The :class:`SitlStack` it returns offers

* ``stack.gcs``: the project's ground-station client (:mod:`gcs_tools.mavclient`) on the
  vehicle, as :class:`GcsClient`: arm / disarm, modes, take-off, land, RTL, missions,
  parameters; every command answers with the vehicle's COMMAND_ACK or raises
  :class:`gcs_tools.mavclient.CommandRejected` with the vehicle's reason;
* the simulator's world: :meth:`SitlStack.set_wind`, :meth:`SitlStack.gust`, the clock hold
  (:meth:`SitlStack.wait_held`, :meth:`SitlStack.release_hold`);
* the waits of :mod:`qball_flights.waits` as methods (sim-time timeouts, :class:`NotAchieved`);
* the truth: the truth log (:attr:`SitlStack.truth_log_path`, :meth:`SitlStack.read_truth`),
  and with ``zenoh=True`` the live truth stream (:meth:`SitlStack.truth_stream`);
* the ports and the addresses for other clients: :attr:`SitlStack.mavsdk_address`
  (``udpin://127.0.0.1:P``, MAVSDK-Python's ``add_any_connection``) and
  :attr:`SitlStack.mavproxy_master` (``udpin:127.0.0.1:Q``, ``mavproxy.py --master=...``),
  each a telemetry output of its own.

Several stacks at once do not collide: each has its own free ports and, within one Python
process, its own instance (system id 1 + instance: the lowest one no live stack uses).

Stopping. ``with`` stops the stack on any exit (an exception, a failed assertion, Ctrl-C);
:meth:`SitlStack.close` does it by hand. A stack that is never closed is stopped when it is
garbage-collected and, at the latest, when the interpreter exits (``weakref.finalize``, which
runs at exit). Stopping sends SIGTERM (the processes close their logs and exit), waits
:data:`TERMINATE_TIMEOUT_S`, then kills what is left together with every process it started
(:mod:`qball_common.proctree`, and the process group). On Linux the children also get SIGTERM
when the Python process that started them dies without cleaning up (``PR_SET_PDEATHSIG``).

Reproducible flights (README "Reproducible flights"): with ``hold_at_s`` the simulator stops
its clock at that sim time (``--hold-at``, and ``--hold-on-disarm``); a test sets the wind and
gusts, uploads, arms and starts while it stands (:meth:`SitlStack.wait_held`), then releases
it: the same seed and the same commands give the same truth log, byte for byte, at any speed.
What is changed while the clock runs takes effect at a sim time that depends on when it
arrived (also the wind before the arming: the air is calm, but the setting is not).
"""
from __future__ import annotations

import contextlib
import dataclasses
import difflib
import math
import numbers
import os
import re
import shutil
import sys
import tempfile
import threading
import time
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from pymavlink.dialects.v20 import common as mavlink

from gcs_tools import mavclient as mc
from gcs_tools.fly import mode_from_name
from gcs_tools.mavclient import NoSuchParam, ParamRejected
from gcs_tools.wind import When, gust as _gust, set_wind as _set_wind
from qball_common import jit_cache, shipped
from qball_common.cliargs import LOG_LEVELS, SEED_MAX
from qball_common.controllers import check_controller_spec
from qball_common.net import (PORT_TAKEN_TRIES, free_tcp_port, free_udp_ports, says_port_taken,
                              wait_udp_bound)
from qball_common.signing import SigningConfig
from qball_common.wording import exited

from .gcs_client import GcsClient
from .processes import Child, stop_children
from .waits import NotAchieved, Seen, is_number, number_arg, wait_for

__all__ = ["StackOptions", "SitlStack", "GcsClient", "TruthStream", "StackError",
           "NotAchieved", "start_stack", "shipped_config", "TERMINATE_TIMEOUT_S"]

#: wall seconds a process has to exit after SIGTERM before it is killed
TERMINATE_TIMEOUT_S = 5.0
#: wall seconds for the processes to come up (a first start compiles the numba kernels)
STARTUP_TIMEOUT_S = 180.0


class StackError(RuntimeError):
    """The stack could not be started (a process exited, a port was taken, no HEARTBEAT, a
    controller that does not load): the message names the process and its last log lines, or
    the reason; or it is used after it stopped (the message says what stopped it)."""


def shipped_config(name: str) -> Path:
    """The path of a simulator configuration shipped with the project (``"paper_strong"``,
    ``"paper_weak"``): ``configs/`` of a checkout, or the copy an installed package puts under
    ``<prefix>/share/qball-sitl/configs`` (:mod:`qball_common.shipped`). FileNotFoundError when
    none has it."""
    return shipped.find("configs", name)


def _config_path(config: str | os.PathLike | None) -> Path | None:
    if config is None:
        return None
    p = Path(config)
    if p.is_file():
        return p
    if isinstance(config, str) and "/" not in config and os.sep not in config:
        return shipped_config(config)
    raise FileNotFoundError(f"simulator configuration {config}: no such file")


def _speed(speed: str | float) -> tuple[str, float]:
    """('max', inf) or ('5', 5.0) from "max" or a factor > 0."""
    if isinstance(speed, str) and speed.strip().lower() == "max":
        return "max", math.inf
    try:
        v = float(speed) if not isinstance(speed, bool) else math.nan
    except (TypeError, ValueError):
        v = math.nan  # "fast", None, a list: the message below
    if math.isinf(v) and v > 0:
        return "max", math.inf
    if not (v > 0.0 and math.isfinite(v)):
        raise ValueError(f"speed must be 'max' or a factor > 0 of real time, got {speed!r}")
    return f"{v:g}", v


@dataclass(frozen=True)
class StackOptions:
    """How to start a stack (the keywords of :func:`start_stack`)."""
    controller: str = "rbf"  # bks, adp, rbf or the user's own module:Name / path/file.py:Name
    config: str | os.PathLike | None = None  # TOML file, or a shipped name ("paper_strong")
    seed: int = 0
    speed: str | float = "max"  # "max" (unpaced) or a factor of real time
    signing_key: str | os.PathLike | None = None  # key file for the GCS and sim-control links
    zenoh: bool = False  # start a zenoh router and publish truth / internals on it
    hold_at_s: float | None = None  # hold the sim clock at this sim time (and at the disarm)
    hold_on_disarm: bool | None = None  # None: when hold_at_s is given
    log_dir: str | os.PathLike | None = None  # None: a temporary directory, removed at close
    identity: str = "px4"  # the autopilot's HEARTBEAT identity (px4 or generic)
    params: str | os.PathLike | None = None  # autopilot parameter file applied at start
    startup_timeout_s: float = STARTUP_TIMEOUT_S  # wall seconds
    log_level: str = "INFO"
    #: both processes' busy-poll for the other's datagram, microseconds (their --spin-us);
    #: None: theirs (200 at speed "max", off when paced); 0: off. A lone stack only
    spin_us: float | None = None

    def __post_init__(self):
        if not isinstance(self.controller, str):
            raise ValueError(f"controller must be bks, adp, rbf or module:Name, got "
                             f"{type(self.controller).__name__} {self.controller!r}")
        check_controller_spec(self.controller)
        for name in ("config", "signing_key", "log_dir", "params"):
            v = getattr(self, name)
            if v is not None and not isinstance(v, (str, os.PathLike)):
                what = ("the path of a parameter file (NAME VALUE lines)" if name == "params"
                        else "a path (str or os.PathLike) or None")
                raise ValueError(f"{name} must be {what}, got {type(v).__name__} {v!r}")
        if self.identity not in ("px4", "generic"):
            raise ValueError(f"identity must be px4 or generic, got {self.identity!r}")
        if (isinstance(self.seed, bool) or not isinstance(self.seed, numbers.Integral)
                or not 0 <= self.seed <= SEED_MAX):
            raise ValueError(f"seed must be an integer in 0..2**63-1, got {self.seed!r}")
        _speed(self.speed)
        for name in ("zenoh", "hold_on_disarm"):
            v = getattr(self, name)
            if not (isinstance(v, bool) or (v is None and name == "hold_on_disarm")):
                raise ValueError(f"{name} must be True or False"
                                 + (" (or None)" if name == "hold_on_disarm" else "")
                                 + f", got {v!r}")
        if self.hold_at_s is not None and not (is_number(self.hold_at_s)
                                               and math.isfinite(self.hold_at_s)
                                               and self.hold_at_s >= 0.0):
            raise ValueError(f"hold_at_s must be a sim time >= 0 s, got {self.hold_at_s!r}")
        if not (is_number(self.startup_timeout_s) and math.isfinite(self.startup_timeout_s)
                and self.startup_timeout_s > 0.0):
            raise ValueError(f"startup_timeout_s must be a number of wall seconds > 0, got "
                             f"{self.startup_timeout_s!r}")
        if not isinstance(self.log_level, str) or self.log_level.upper() not in LOG_LEVELS:
            raise ValueError(f"log_level must be one of {', '.join(LOG_LEVELS)}, got "
                             f"{self.log_level!r}")
        if self.spin_us is not None and not (is_number(self.spin_us)
                                             and math.isfinite(self.spin_us)
                                             and self.spin_us >= 0):
            raise ValueError(f"spin_us must be a number of microseconds >= 0, got "
                             f"{self.spin_us!r}")
        if self.params is not None and not Path(self.params).is_file():
            raise ValueError(f"params: no such parameter file {self.params}")

    @classmethod
    def of(cls, **options) -> "StackOptions":
        """The options from keywords; TypeError naming an unknown keyword (with the closest
        option's name) and listing the options."""
        known = [f.name for f in dataclasses.fields(cls)]
        for key in options:
            if key not in known:
                close = difflib.get_close_matches(key, known, n=1)
                raise TypeError(f"unknown option {key!r}"
                                + (f" (did you mean {close[0]!r}?)" if close else "")
                                + f"; the options are: {', '.join(known)}")
        return cls(**options)


@dataclass(frozen=True)
class Ports:
    """The loopback UDP ports of one stack (TCP for the zenoh router)."""
    hil: int  # qball-sitl's HIL link
    sim_control: int  # qball-sitl's sim-control endpoint (wind, gusts, clock hold)
    gcs_link: int  # qball-autopilot's own GCS-link port (udpout:127.0.0.1:PORT talks to it)
    gcs: int  # where the autopilot sends telemetry to the harness's own client
    mavsdk: int  # a telemetry output for MAVSDK (udpin://127.0.0.1:PORT)
    mavproxy: int  # a telemetry output for MAVProxy (--master=udpin:127.0.0.1:PORT)
    zenoh: int | None = None


# ----------------------------------------------------------------------------- instances
_instances_lock = threading.Lock()
_live_instances: set[int] = set()


def _take_instance() -> int:
    with _instances_lock:
        i = next(k for k in range(254) if k not in _live_instances)
        _live_instances.add(i)
        return i


def _give_instance(i: int) -> None:
    with _instances_lock:
        _live_instances.discard(i)


class _StoppedSocket:
    """What the connections of a stopped stack hold in place of their closed sockets: any use
    (a command, a wait, a read) raises StackError saying that the stack is stopped and by
    what, where a closed socket fails deep in the client ("file descriptor cannot be a
    negative integer")."""

    def __init__(self, message: str):
        self.message = message

    def close(self) -> None:
        pass  # closed already

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        raise StackError(self.message)


class _Resources:
    """Everything a stack holds that must be released: what ``weakref.finalize`` closes when
    the stack itself is gone (it must not refer to the stack)."""

    #: what a StackError calls the user's object once it is stopped
    kind = "stack"

    def __init__(self):
        self.children: list[Child] = []
        self.connections: list[mc.Connection] = []
        self.closers: list = []  # zenoh sessions, subscribers
        self.pump_stop = threading.Event()
        self.pump: threading.Thread | None = None
        self.instance: int | None = None
        self.temp_dir: Path | None = None
        self.stopped = False
        self.stopped_by: str | None = None  # what stopped it: "flight_report()", "close()", ...
        self.closed = False
        self.lock = threading.Lock()

    def stopped_message(self) -> str:
        """The one line of the StackError a use after the stop raises."""
        return (f"the {self.kind} is stopped (by {self.stopped_by}): its processes have "
                f"exited; start a new {self.kind} to fly again")

    def check_running(self) -> None:
        """StackError when stopped (:meth:`stopped_message`)."""
        if self.stopped:
            raise StackError(self.stopped_message())

    def stop(self, by: str = "stop()") -> None:
        """Stop everything; ``by``: what stopped it, for the error of a later use."""
        with self.lock:
            if self.stopped:
                return
            self.stopped = True
            self.stopped_by = by
        self.pump_stop.set()
        if self.pump is not None and self.pump is not threading.current_thread():
            self.pump.join(5.0)
        for fn in reversed(self.closers):
            with contextlib.suppress(Exception):
                fn()
        self.closers.clear()
        stop_children(self.children, TERMINATE_TIMEOUT_S)
        for c in self.connections:
            with contextlib.suppress(OSError):
                c.close()
            c.sock = _StoppedSocket(self.stopped_message())
        if self.instance is not None:
            _give_instance(self.instance)
            self.instance = None

    def close(self, by: str = "close()") -> None:
        self.stop(by)
        self.closed = True
        if self.temp_dir is not None:
            shutil.rmtree(self.temp_dir, ignore_errors=True)
            self.temp_dir = None


# ---------------------------------------------------------------------------- truth stream
class TruthStream:
    """The simulator's truth on the zenoh bus (``qball/<sysid>/sim/truth``, 100 Hz of sim
    time; docs/ZENOH.md "Keys"): every record received, as the dicts of
    :func:`sitl.bus.decode_truth` (``t_s``, ``pos_enu_m``, ...), in arrival order."""

    def __init__(self, session, sysid: int):
        from sitl.bus import decode_truth

        self.key = f"qball/{sysid}/sim/truth"
        self._decode = decode_truth
        self._lock = threading.Lock()
        self.records: list[dict] = []
        self._sub = session.declare_subscriber(self.key, self._on_sample)

    def _on_sample(self, sample) -> None:
        try:
            recs = self._decode(bytes(sample.payload.to_bytes()))
        except (ValueError, AttributeError):
            return
        with self._lock:
            self.records.extend(recs)

    def snapshot(self) -> list[dict]:
        with self._lock:
            return list(self.records)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()


# ------------------------------------------------------------------------------- the stack
class _Running:
    """Stopping and closing what ``self._res`` (a :class:`_Resources`) holds, and ``with``."""
    _res: "_Resources"

    @property
    def running(self) -> bool:
        return not self._res.stopped

    def _stopper(self, call: str) -> str:
        """How a later StackError names what stopped it: ``call`` ("stop()", ...)."""
        return call

    def stop(self) -> None:
        """Stop the processes (logs complete, files kept); idempotent. Using the stack after
        it raises StackError."""
        self._res.stop(self._stopper("stop()"))

    def close(self) -> None:
        """Stop, and remove the temporary log directory if the start made one."""
        self._res.close(self._stopper("close()"))

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self._res.close(self._stopper("the end of its with block"))


@dataclass
class SitlStack(_Running):
    """One running simulator + autopilot pair (see the module doc). Made by
    :func:`start_stack`."""
    options: StackOptions
    instance: int
    ports: Ports
    log_dir: Path
    gcs: GcsClient
    sim: mc.Connection
    _res: _Resources = field(repr=False)
    _zenoh_session: object | None = field(default=None, repr=False)
    _truth_stream: TruthStream | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        # a command to a vehicle whose process exited names the process, as a wait does (a
        # weak reference: the client must not keep the stack from its garbage collection)
        ref = weakref.ref(self)

        def explain() -> Exception | None:
            stack = ref()
            dead = stack.dead_process() if stack is not None else None
            return StackError(dead) if dead else None

        self.gcs.explain_silence = explain

    # --- identity and addresses ------------------------------------------------------------
    @property
    def sysid(self) -> int:
        return 1 + self.instance

    def _stopper(self, call: str) -> str:
        """``call``, and in a fleet (shared processes) the vehicle it was called on."""
        return call if self._res.kind == "stack" else f"{call} of system {self.sysid}"

    @property
    def speed_factor(self) -> float:
        return _speed(self.options.speed)[1]

    @property
    def mavsdk_address(self) -> str:
        """For MAVSDK-Python: ``await mavsdk.add_any_connection(stack.mavsdk_address)``."""
        return f"udpin://127.0.0.1:{self.ports.mavsdk}"

    @property
    def mavproxy_master(self) -> str:
        """For MAVProxy: ``mavproxy.py --master=<this>``."""
        return f"udpin:127.0.0.1:{self.ports.mavproxy}"

    @property
    def gcs_link_address(self) -> str:
        """The autopilot's own GCS-link port (any client that talks first is answered)."""
        return f"udpout:127.0.0.1:{self.ports.gcs_link}"

    @property
    def sim_control_address(self) -> str:
        return f"udpout:127.0.0.1:{self.ports.sim_control}"

    @property
    def zenoh_endpoint(self) -> str | None:
        return None if self.ports.zenoh is None else f"tcp/127.0.0.1:{self.ports.zenoh}"

    # --- logs --------------------------------------------------------------------------------
    @property
    def truth_log_path(self) -> Path:
        return self.log_dir / "truth.bin"

    @property
    def tlog_path(self) -> Path:
        return self.log_dir / "flight.tlog"

    @property
    def pids(self) -> dict[str, int]:
        """Process name -> pid of every process the stack started."""
        return {c.name: c.proc.pid for c in self._res.children if c.proc is not None}

    @property
    def process_log_paths(self) -> list[Path]:
        return [c.log_path for c in self._res.children]

    @property
    def log_paths(self) -> list[Path]:
        """Every log of this stack: tlog, truth log, the process logs."""
        return [self.tlog_path, self.truth_log_path, *self.process_log_paths]

    def read_truth(self):
        """The truth log as a :class:`qball_common.flightlog.FlightLog` (complete once the
        stack is stopped; while it runs, the rows written so far)."""
        from qball_common.truthlog import read_truth_log
        return read_truth_log(self.truth_log_path)

    def truth_stream(self) -> TruthStream:
        """The live truth on zenoh (needs ``zenoh=True``); one per stack, started on the
        first call, so start it before the part of the flight it should see."""
        if self._zenoh_session is None:
            raise RuntimeError("the truth stream needs start_stack(..., zenoh=True)")
        if self._truth_stream is None:
            self._truth_stream = TruthStream(self._zenoh_session, self.sysid)
            self._res.closers.append(self._truth_stream.close)
        return self._truth_stream

    def flight_report(self, windows: Sequence[tuple[float, float]] = ((5.0, 35.0),), *,
                      t0_sim_s: float | str = "arm") -> dict:
        """The flight's error table as ``qball-gcs report`` computes it
        (:func:`gcs_tools.report.build_report`: mean |error| per axis, swing, the verdict per
        window of flight time), from the tlog and the truth log. Stops the stack first (the
        logs are complete then). ``t0_sim_s``: the sim time of flight time 0 ("arm": the
        arming the tlog shows)."""
        from gcs_tools.report import build_report, load_flight
        self._res.stop(self._stopper("flight_report()"))
        data = load_flight(self.tlog_path, self.truth_log_path, t0=t0_sim_s)
        return build_report(data, list(windows), controller=self.options.controller)

    # --- the world ----------------------------------------------------------------------------
    def set_wind(self, *, speed_m_s: float | None = None, dir_from_deg: float | None = None,
                 turbulence: float | None = None, t0_s: float | None = None) -> dict:
        """The mean wind (SIM_WIND_*): speed, compass direction it comes from, turbulence
        scale, onset in flight time; returns what the simulator echoed. ParamRejected (with
        the parameter's range) when the simulator kept its old value."""
        self._res.check_running()
        with self.gcs.exchange(), _with_range():
            return _set_wind(self.sim, speed_m_s=speed_m_s, dir_from_deg=dir_from_deg,
                             turbulence=turbulence, t0_s=t0_s)

    def gust(self, *, peak_m_s: float, dir_from_deg: float, rise_s: float = 0.5,
             hold_s: float = 1.0, at_s: float | None = None, in_s: float | None = None) -> None:
        """A 1 - cos gust at flight time ``at_s`` or ``in_s`` sim seconds from now (default:
        now)."""
        if at_s is not None and in_s is not None:
            raise ValueError("give at_s (flight time) or in_s (from now), not both")
        when = When(at_s) if at_s is not None else When(in_s or 0.0, from_now=True)
        self._res.check_running()
        with self.gcs.exchange():
            _gust(self.sim, peak_m_s=peak_m_s, dir_from_deg=dir_from_deg, rise_s=rise_s,
                  hold_s=hold_s, when=when)

    def sim_param_get(self, name: str) -> float:
        """The value of the simulator's parameter ``name`` (``SIM_*``, ARCHITECTURE
        "Sim-control"); NoSuchParam for a name the simulator does not have."""
        self._res.check_running()
        _check_sim_param(name)
        with self.gcs.exchange():
            return mc.param_read(self.sim, name)

    def sim_param_set(self, name: str, value: float) -> float:
        """Set the simulator's parameter ``name``; returns the value it echoed. NoSuchParam
        for a name it does not have (at once: the simulator does not answer those),
        ParamRejected (with the parameter's range) when it kept its old value."""
        self._res.check_running()
        _check_sim_param(name)
        with self.gcs.exchange(), _with_range():
            return mc.param_set(self.sim, name, value)

    @property
    def clock_held(self) -> bool:
        """The simulator says its clock is held (sim-control HEARTBEAT MAV_STATE_STANDBY)."""
        return self.sim.state.heartbeats > 0 and \
            self.sim.state.system_status == mavlink.MAV_STATE_STANDBY

    def wait_held(self, timeout_wall_s: float = 120.0) -> None:
        """Wait until the simulator holds its clock (``hold_at_s`` reached, or the disarm with
        ``hold_on_disarm``: SIM_HOLD reads 1); :attr:`clock_held` is True from then on.
        StackError when a process exits or it does not within ``timeout_wall_s``."""
        __tracebackhide__ = True  # pytest shows the test's line and the message
        self._res.check_running()
        deadline = time.monotonic() + timeout_wall_s
        while True:
            dead = self.dead_process()
            if dead:
                raise StackError(dead)
            with self.gcs.lock:
                if self.sim_param_get("SIM_HOLD") == 1.0:
                    self._set_clock_held(True)
                    return
            if time.monotonic() > deadline:
                raise StackError(f"the simulator did not hold its clock within "
                                 f"{timeout_wall_s:g} s (hold_at_s={self.options.hold_at_s})")
            self.gcs.pump()
            time.sleep(0.05)

    def release_hold(self) -> None:
        """Let the held clock run (SIM_HOLD = 0); :attr:`clock_held` is False from the echo
        on. It may come from another thread while a wait runs (the wait lets it through)."""
        with self.gcs.lock:  # (a wait in another thread reads the flag under this lock)
            self.sim_param_set("SIM_HOLD", 0.0)
            self._set_clock_held(False)

    def hold(self) -> None:
        """Hold the clock now (SIM_HOLD = 1)."""
        with self.gcs.lock:
            self.sim_param_set("SIM_HOLD", 1.0)
            self._set_clock_held(True)

    def _set_clock_held(self, held: bool) -> None:
        """What the simulator's echo of SIM_HOLD said, before its next HEARTBEAT (1 Hz of wall
        time) says so: a wait right after a release must not take the clock for held, nor
        one right after :meth:`wait_held` for running."""
        st = self.sim.state
        st.heartbeats = max(st.heartbeats, 1)
        st.system_status = mavlink.MAV_STATE_STANDBY if held else mavlink.MAV_STATE_ACTIVE

    # --- what is seen ---------------------------------------------------------------------------
    @property
    def sim_time_s(self) -> float | None:
        return self.gcs.state.sim_time_s

    def seen(self) -> Seen:
        st = self.gcs.state
        return Seen(sim_time_s=st.sim_time_s, mode=st.mode, armed=st.armed, landed=st.landed,
                    pos_enu_m=tuple(st.pos_enu_m), relative_alt_m=st.relative_alt_m,
                    swing_deg=self.gcs.swing.deg, mission_seq=st.mission_seq,
                    reached=tuple(st.reached), clock_held=self.clock_held)

    def recent_statustexts(self, n: int = 8) -> list[str]:
        """The vehicle's last ``n`` STATUSTEXTs as ``[t=S] SEVERITY: text``."""
        out = []
        for t, sev, text in list(self.gcs.state.statustext)[-n:]:
            ts = "?" if t is None else f"{t:.2f}"
            out.append(f"[t={ts}] {mc.severity_name(sev)}: {text}")
        return out

    def dead_process(self) -> str | None:
        """A line naming a process of the stack that exited (None while all run)."""
        for c in self._res.children:
            if not c.alive() and not self._res.stopped:
                return f"{c.name} {exited(c.proc.returncode)}: {c.tail(3)}"
        return None

    def poll_sim(self) -> None:
        """Read what the simulator's sim-control endpoint sent, without waiting."""
        self.sim.drain(0.0)

    # --- waits (sim-time timeouts; NotAchieved) -------------------------------------------------
    def wait_mode(self, name: str, timeout_s: float = 10.0) -> float:
        """Until the HEARTBEAT shows mode ``name`` (POSCTL, HOLD, TAKEOFF, MISSION, RTL, ORBIT,
        LAND, OFFBOARD or the AUTO.* names); returns the sim time."""
        __tracebackhide__ = True  # pytest shows the test's line and the message
        self._res.check_running()
        canonical = mode_from_name(name)
        st = self.gcs.state
        return wait_for(self, lambda: st.mode == canonical, timeout_s, f"mode {canonical}")

    def wait_armed(self, timeout_s: float = 10.0) -> float:
        __tracebackhide__ = True
        self._res.check_running()
        st = self.gcs.state
        return wait_for(self, lambda: st.armed, timeout_s, "armed")

    def wait_disarmed(self, timeout_s: float = 60.0) -> float:
        __tracebackhide__ = True
        self._res.check_running()
        st = self.gcs.state
        return wait_for(self, lambda: not st.armed, timeout_s, "disarmed")

    def wait_position(self, enu_m: Sequence[float], tol_m: float = 0.2,
                      timeout_s: float = 30.0) -> float:
        """Until the estimated position (LOCAL_POSITION_NED, as ENU) is within ``tol_m``
        of ``enu_m`` (3-D distance)."""
        __tracebackhide__ = True
        self._res.check_running()
        target = tuple(number_arg("enu_m", v) for v in enu_m)
        tol_m = number_arg("tol_m", tol_m, lo=0.0)
        if len(target) != 3:
            raise ValueError(f"enu_m needs 3 values (east, north, up), got {enu_m!r}")
        st = self.gcs.state
        return wait_for(self, lambda: math.dist(st.pos_enu_m, target) <= tol_m, timeout_s,
                        f"position ENU ({target[0]:g}, {target[1]:g}, {target[2]:g}) m within "
                        f"{tol_m:g} m")

    def wait_altitude(self, alt_m: float, tol_m: float = 0.1, timeout_s: float = 30.0) -> float:
        """Until the height above home (the ENU up of the local position) is within
        ``tol_m`` of ``alt_m``."""
        __tracebackhide__ = True
        self._res.check_running()
        alt_m = number_arg("alt_m", alt_m)
        tol_m = number_arg("tol_m", tol_m, lo=0.0)
        st = self.gcs.state
        return wait_for(self, lambda: abs(st.pos_enu_m[2] - alt_m) <= tol_m, timeout_s,
                        f"altitude {alt_m:g} m within {tol_m:g} m")

    def wait_mission_item_reached(self, seq: int, timeout_s: float = 60.0) -> float:
        """Until MISSION_ITEM_REACHED ``seq`` has arrived (during this stack's life); returns
        the sim time it arrived at (the last time, if it arrived more than once)."""
        __tracebackhide__ = True
        self._res.check_running()
        st = self.gcs.state

        def arrived_at():
            k = len(st.reached) - 1 - st.reached[::-1].index(seq)
            return st.reached_t_s[k]

        return wait_for(self, lambda: seq in st.reached, timeout_s,
                        f"mission item {seq} reached", held_since=arrived_at)

    def wait_landed(self, timeout_s: float = 60.0) -> float:
        """Until EXTENDED_SYS_STATE says ON_GROUND."""
        __tracebackhide__ = True
        self._res.check_running()
        st = self.gcs.state
        return wait_for(self, lambda: st.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND,
                        timeout_s, "landed (ON_GROUND)")

    def wait_swing_below(self, deg: float, timeout_s: float = 30.0) -> float:
        """Until the controller's swing estimate (total rope angle, SWG_ALPHA / SWG_BETA)
        is below ``deg``, on a sample that arrived after the wait began."""
        __tracebackhide__ = True
        self._res.check_running()
        deg = number_arg("deg", deg, lo=0.0, lo_open=True)
        sw = self.gcs.swing
        n0 = sw.samples
        return wait_for(self, lambda: sw.deg < deg, timeout_s, f"swing below {deg:g} deg",
                        fresh=lambda: sw.samples > n0)

    def wait_sim_time(self, t_s: float) -> float:
        """Until the vehicle's sim time reaches ``t_s`` (s since the simulator started)."""
        __tracebackhide__ = True
        self._res.check_running()
        t_s = number_arg("t_s", t_s, lo=0.0)
        st = self.gcs.state
        now = st.sim_time_s or 0.0
        return wait_for(self, lambda: (st.sim_time_s or 0.0) >= t_s, max(0.0, t_s - now) + 1.0,
                        f"sim time {t_s:g} s")

    # stopping: running, stop(), close() and ``with`` come from _Running


# ------------------------------------------------------------------------------- starting
def _pump(gcs: GcsClient, sim: mc.Connection, stop: threading.Event) -> None:
    """Between the test's calls: queue the vehicle's messages, send our HEARTBEAT, read the
    simulator's (its clock-hold state)."""
    while not stop.wait(0.05):
        try:
            if gcs.lock.acquire(timeout=0.2):
                try:
                    gcs.background_step()
                    sim.drain(0.0)
                finally:
                    gcs.lock.release()
        except (OSError, ValueError, StackError):  # the stack is stopping: sockets closed
            return


def _wait_heartbeat(conn: mc.Connection, children: Sequence[Child], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        for c in children:
            if not c.alive():
                raise StackError(f"{c.name} {exited(c.proc.returncode)} at start-up: "
                                 f"{c.tail()}")
        conn.refused = False
        try:
            conn.connect(min(1.0, max(0.05, deadline - time.monotonic())))
            return
        except mc.LinkTimeout:
            if time.monotonic() >= deadline:
                raise StackError(f"no HEARTBEAT from the {conn.name} on {conn.endpoint} within "
                                 f"{timeout_s:g} s of starting it{conn.signing_hint()}") from None


def _wait_sim_time(conn: mc.Connection, sim: mc.Connection, children: Sequence[Child],
                   timeout_s: float) -> None:
    """Until the sim time of the vehicle's telemetry advances (its simulator steps it), or the
    simulator says it holds its clock (``hold_at_s`` 0)."""
    deadline = time.monotonic() + timeout_s
    first = None
    for _ in range(100_000_000):  # bounded by the deadline
        t = conn.state.sim_time_s
        if first is None:
            first = t
        elif t is not None and t > first:
            return
        if sim.state.system_status == mavlink.MAV_STATE_STANDBY and t is not None:
            return
        for c in children:
            if not c.alive():
                raise StackError(f"{c.name} {exited(c.proc.returncode)} at start-up: "
                                 f"{c.tail()}")
        if time.monotonic() > deadline:
            raise StackError(f"the vehicle's sim time did not advance within {timeout_s:g} s "
                             f"of starting it (last: {t})")
        conn.recv(0.05)
        sim.drain(0.0)


def _option_argv(opts: StackOptions, config: Path | None,
                signing: SigningConfig | None) -> tuple[list[str], list[str]]:
    """The simulator's and the autopilot's command-line arguments that follow from the
    options, the same for a lone stack and for every process of a fleet."""
    sitl: list[str] = []
    ap = ["--controller", opts.controller, "--identity", opts.identity]
    if config is not None:
        sitl += ["--config", str(config)]
    if opts.hold_at_s is not None:
        sitl += ["--hold-at", f"{opts.hold_at_s:g}"]
    if opts.hold_on_disarm or (opts.hold_on_disarm is None and opts.hold_at_s is not None):
        sitl.append("--hold-on-disarm")
    if opts.params is not None:
        ap += ["--params", str(opts.params)]
    if signing is not None:
        sitl += ["--signing-key", str(opts.signing_key)]
        ap += ["--signing-key", str(opts.signing_key)]
    return sitl, ap


def _retrying_taken_ports(start_once, *args, **options):
    """``start_once(*args, **options)``, started again when it raised a StackError because a
    child's chosen free port was taken in the meantime (:data:`PORT_TAKEN_TRIES` in all)."""
    for _ in range(PORT_TAKEN_TRIES - 1):
        try:
            return start_once(*args, **options)
        except StackError as exc:
            if not says_port_taken(str(exc)):
                raise
    return start_once(*args, **options)  # the last try: whatever it raises


def _check_controller_loads(controller: str) -> None:
    """StackError with the reason (one line) when ``controller`` is a controller of the user's
    own that does not load: the check of qball-stack and qball-paper-flight
    (:func:`autopilot.control.external.load_problem_elsewhere`: it imports ``module:Name``
    and calls ``Name()`` in a process of its own, so nothing of the instance stays in the
    test's), made before anything starts rather than found through qball-autopilot's exit
    at start-up."""
    from autopilot.control.external import load_problem_elsewhere
    why = load_problem_elsewhere(controller)
    if why is not None:
        raise StackError(why)


def _child_env(controller: str) -> dict[str, str]:
    """The children's environment: this process's, unbuffered, and for a controller of the
    user's own named ``module:Name`` the ``sys.path`` entry this process imports it from (or
    imported it from) first on ``PYTHONPATH``, so that qball-autopilot imports the same
    module (pytest puts a test's folder on ``sys.path``, a child started from another folder
    would not find it)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    from autopilot.control.external import is_external
    if not is_external(controller):
        return env
    module = controller.rpartition(":")[0]
    if module.endswith(".py") or os.sep in module or "/" in module:
        return env  # a file: found by its path
    from autopilot.control.external import controller_file
    top = module.partition(".")[0]
    # where this process imported it from, or would (found without importing it)
    where = getattr(sys.modules.get(top), "__file__", None) or controller_file(f"{top}:_")
    if where is None:
        return env
    entry = os.path.dirname(os.path.abspath(where))
    if os.path.basename(where).startswith("__init__."):
        entry = os.path.dirname(entry)  # a package: its parent folder
    paths = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    if entry not in paths:
        env["PYTHONPATH"] = os.pathsep.join([entry, *paths])
    return env


def _check_sim_param(name: str) -> None:
    """NoSuchParam when the simulator has no parameter ``name`` (its table,
    :data:`sitl.simparams.SIM_PARAMS`: the simulator the harness starts is this package's):
    the simulator does not answer an unknown name, so a read or a set of one would only time
    out."""
    from sitl.simparams import PARAM_INDEX  # (the sitl package loads numba: not at import)
    if name in PARAM_INDEX:
        return
    # every name begins with SIM_: a match must share more than that
    close = difflib.get_close_matches(str(name).upper(), PARAM_INDEX, n=3, cutoff=0.75)
    hint = (f"did you mean {', '.join(close)}?" if close
            else f"its parameters: {', '.join(PARAM_INDEX)}")
    raise NoSuchParam(f"the simulator has no parameter {name} ({hint})")


@contextlib.contextmanager
def _with_range():
    """A ParamRejected from the simulator, raised again with the parameter's range and unit
    (:data:`sitl.simparams.SIM_PARAMS`) added to its message ("... refused NAME = VALUE...":
    the name is read from there, the exception does not carry it)."""
    try:
        yield
    except ParamRejected as exc:
        from sitl.simparams import SIM_PARAMS
        text = str(exc)
        for p in SIM_PARAMS:
            if f" {p.name} = " in text:
                unit = f" {p.unit}" if p.unit else ""
                raise ParamRejected(f"{text} ({p.name} takes {p.min:g} to {p.max:g}{unit})",
                                    exc.value) from None
        raise


def start_stack(**options) -> SitlStack:
    """Start a stack with the :class:`StackOptions` given as keywords (``controller``,
    ``config``, ``seed``, ``speed``, ``signing_key``, ``zenoh``, ``hold_at_s``, ``log_dir``,
    ...) and return it once the vehicle is up; use it as a context manager. StackError when
    it does not come up (nothing is left running then). A child that exits at start-up because
    its free port was taken in the meantime (another program chose the same one) is started
    again on other ports, up to :data:`PORT_TAKEN_TRIES` times in all."""
    return _retrying_taken_ports(_start_stack_once, **options)


def _start_stack_once(**options) -> SitlStack:
    """One start-up of :func:`start_stack` on newly chosen free ports."""
    opts = StackOptions.of(**options)
    _check_controller_loads(opts.controller)  # before anything starts
    config = _config_path(opts.config)
    speed_text, _ = _speed(opts.speed)
    signing = SigningConfig.from_file(opts.signing_key) if opts.signing_key else None
    res = _Resources()
    try:
        if opts.log_dir is None:
            res.temp_dir = Path(tempfile.mkdtemp(prefix="qball-stack-"))
            log_dir = res.temp_dir
        else:
            log_dir = Path(opts.log_dir)
            log_dir.mkdir(parents=True, exist_ok=True)
        # a first run compiles both processes' kernels, in parallel, and says so (as
        # qball-stack and the main job do); before the free ports are chosen, so that they are
        # not left unbound for the compile's tens of seconds
        if jit_cache.announce(("sitl", "autopilot"), "qball_flights.harness"):
            from .precompile import precompile
            precompile()
        res.instance = i = _take_instance()
        # our listening port first (bound here, so it cannot be taken between probe and use)
        vehicle = mc.Connection(mc.Endpoint("udpin", "127.0.0.1", 0), want_sysid=1 + i,
                                name="autopilot (qball-autopilot)", signing=signing)
        res.connections.append(vehicle)
        gcs_port = vehicle.sock.getsockname()[1]
        vehicle.endpoint = mc.Endpoint("udpin", "127.0.0.1", gcs_port)
        hil, sim_port, link, mavsdk_port, mavproxy_port = free_udp_ports(5)
        vehicle.expect_from = ("127.0.0.1", link)
        zenoh_port = free_tcp_port() if opts.zenoh else None
        ports = Ports(hil, sim_port, link, gcs_port, mavsdk_port, mavproxy_port, zenoh_port)
        py = sys.executable
        common = ["--instance", str(i), "--speed", speed_text, "--log-level", opts.log_level]
        if opts.spin_us is not None:
            common += ["--spin-us", f"{opts.spin_us:g}"]
        sitl_opts, ap_opts = _option_argv(opts, config, signing)
        sitl = [py, "-m", "sitl.cli", *common, "--hil-port", str(hil), "--sim-port",
                str(sim_port), "--seed", str(opts.seed), "--truth-log",
                str(log_dir / "truth.bin"), *sitl_opts]
        ap = [py, "-m", "autopilot.cli", *common, "--sitl", f"127.0.0.1:{hil}", "--gcs-port",
              str(link), "--out", f"127.0.0.1:{gcs_port}", "--out", f"127.0.0.1:{mavsdk_port}",
              "--out", f"127.0.0.1:{mavproxy_port}", "--tlog", str(log_dir / "flight.tlog"),
              *ap_opts]
        env = _child_env(opts.controller)
        if opts.zenoh:
            ep = f"tcp/127.0.0.1:{zenoh_port}"
            router = Child("qball-router", [py, "-m", "gcs_tools.router", "--listen", ep,
                                             "--log-level", "WARNING"], log_dir / "router.log")
            res.children.append(router)
            router.start(env)
            _wait_tcp(zenoh_port, router, opts.startup_timeout_s)
            sitl += ["--zenoh", ep]
            ap += ["--zenoh", ep]
        sitl_child = Child("qball-sitl", sitl, log_dir / "sitl.log")
        ap_child = Child("qball-autopilot", ap, log_dir / "autopilot.log")
        res.children += [sitl_child, ap_child]
        # the simulator first: its clock stands at 0 until an autopilot connects; nothing
        # else takes a port (every socket made after this takes an ephemeral one) until the
        # simulator holds the free ones planned for it
        sitl_child.start(env)
        _wait_bound([sitl_child], [hil, sim_port], opts.startup_timeout_s)
        sim = mc.Connection(mc.Endpoint("udpout", "127.0.0.1", sim_port), signing=signing,
                            name="simulator (qball-sitl sim-control endpoint)")
        res.connections.append(sim)
        _wait_heartbeat(sim, [sitl_child], opts.startup_timeout_s)
        ap_child.start(env)
        _wait_heartbeat(vehicle, [sitl_child, ap_child], opts.startup_timeout_s)
        _wait_sim_time(vehicle, sim, [sitl_child, ap_child], opts.startup_timeout_s)
        gcs = GcsClient(vehicle)
        session = None
        if opts.zenoh:
            from qball_common.bus import open_session
            session = open_session("client", [f"tcp/127.0.0.1:{zenoh_port}"])
            res.closers.append(session.close)
        res.pump = threading.Thread(target=_pump, args=(gcs, sim, res.pump_stop), daemon=True,
                                    name=f"qball stack {i} link reader")
        res.pump.start()
        stack = SitlStack(options=opts, instance=i, ports=ports, log_dir=log_dir, gcs=gcs,
                          sim=sim, _res=res, _zenoh_session=session)
    except BaseException:
        res.close()
        raise
    # at garbage collection, and at interpreter exit
    weakref.finalize(stack, res.close, "garbage collection or the interpreter's exit")
    return stack


def _wait_bound(sims: list[Child], ports: list[int], timeout_s: float) -> None:
    """Wait until the simulator processes ``sims`` bound ``ports`` (the free ports planned for
    them); StackError when one exits first or they are not bound within ``timeout_s``."""
    missing = wait_udp_bound(ports, lambda: all(k.alive() for k in sims), timeout_s)
    if missing is None:
        return
    for k in sims:
        if not k.alive():
            raise StackError(f"{k.name} {exited(k.proc.returncode)} at start-up: "
                             f"{k.tail()}")
    raise StackError(f"the simulator did not bind its ports {missing} within {timeout_s:g} s")


def _wait_tcp(port: int, child: Child, timeout_s: float) -> None:
    import socket
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not child.alive():
            raise StackError(f"{child.name} {exited(child.proc.returncode)} at "
                             f"start-up: {child.tail()}")
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise StackError(f"the zenoh router does not listen on 127.0.0.1:{port} after "
                     f"{timeout_s:g} s")


def safe_name(text: str) -> str:
    """``text`` as one file-name component (a test id as a log folder)."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_.") or "test"

