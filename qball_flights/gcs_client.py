"""The harness's ground-station client on one vehicle: the project's client
(:mod:`gcs_tools.mavclient`) with the operator's commands as methods, and a queue in front of
its socket so that the waits read every message in order (:class:`GcsClient`)."""
from __future__ import annotations

import contextlib
import math
import numbers
import os
import threading
import time
from collections import deque
from typing import Callable, Sequence

from pymavlink.dialects.v20 import common as mavlink

from gcs_tools import mavclient as mc
from gcs_tools import mission_client
from gcs_tools.fly import PX4_MODES, mode_from_name
from gcs_tools.missionfile import Mission, MissionItem, load_mission

from .waits import SwingTracker

__all__ = ["GcsClient"]


class _BufferedSocket:
    """The vehicle link's UDP socket with a queue in front: between the test's calls a
    thread moves what arrives into the queue (:meth:`buffer`) without decoding it, and the
    connection reads the queue first. So a wait sees every message the vehicle sent since the
    previous call, in order, however far an unpaced simulation ran ahead of the test, and the
    kernel's receive buffer never overflows while the test does something else.
    :data:`MAX_QUEUED` datagrams at most (the oldest are dropped and counted beyond that:
    about half an hour of unpaced flight that nobody reads, tens of MB)."""

    MAX_QUEUED = 200_000

    def __init__(self, sock):
        self._sock = sock
        self._queue: deque = deque()
        self._lock = threading.Lock()
        self.dropped = 0

    def buffer(self) -> None:
        with self._lock:
            for _ in range(100_000):
                try:
                    item = self._sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    return
                except OSError:  # ECONNREFUSED and the like: the connection's business
                    return
                if len(self._queue) >= self.MAX_QUEUED:
                    self._queue.popleft()
                    self.dropped += 1
                self._queue.append(item)

    @property
    def pending(self) -> bool:
        """Datagrams wait in the queue (a select on the socket would not see them)."""
        return bool(self._queue)

    def recvfrom(self, n: int):
        with self._lock:
            if self._queue:
                return self._queue.popleft()
        return self._sock.recvfrom(n)

    def __getattr__(self, name):  # send, sendto, fileno, close, getsockname, ...
        return getattr(self._sock, name)


class GcsClient:
    """The project's ground-station client (:class:`gcs_tools.mavclient.Connection`) on one
    vehicle, with the operator's commands as methods. Each command returns once the vehicle
    answered ACCEPTED (CommandRejected with its reason otherwise); what the command leads to
    is for the stack's waits. ``conn`` is the connection itself, ``state`` what the vehicle
    told (:class:`gcs_tools.mavclient.VehicleState`), as of the last message read: the link
    is read by the calls (commands, waits, :meth:`pump`), in order. Between calls a
    background thread queues what arrives and keeps sending the ground station's HEARTBEAT,
    so the vehicle does not see a GCS loss while a test does something else."""

    def __init__(self, conn: mc.Connection):
        self.conn = conn
        self.lock = threading.RLock()
        #: what to raise instead when the link is silent (None: nothing to add): the stack
        #: that owns this client names a process of it that exited (checked before each
        #: exchange, and when one timed out)
        self.explain_silence: Callable[[], Exception | None] | None = None
        self._param_names: list[str] | None = None  # the vehicle's, read at the first typo
        self.buffered = _BufferedSocket(conn.sock)
        conn.sock = self.buffered
        self.swing = SwingTracker()
        conn.listeners.append(self.swing)

    @property
    def state(self) -> mc.VehicleState:
        return self.conn.state

    @contextlib.contextmanager
    def exchange(self):
        """Hold the link (:attr:`lock`) for one request and its answer; a link that timed out
        (:class:`gcs_tools.mavclient.LinkTimeout`) is explained by :attr:`explain_silence`
        when it has something to say (e.g. the process that should answer has exited)."""
        with self.lock:
            why = self._why_silent()
            if why is not None:
                raise why
            try:
                yield
            except mc.LinkTimeout as exc:
                why = self._why_silent()
                if why is None:
                    raise
                raise why from exc

    def _why_silent(self) -> Exception | None:
        return self.explain_silence() if self.explain_silence is not None else None

    # --- commands ---------------------------------------------------------------------
    def command(self, command: int, params: Sequence[float] = (), what: str = "") -> int:
        """COMMAND_LONG; returns MAV_RESULT_ACCEPTED, CommandRejected (with the vehicle's
        STATUSTEXT reason) for any other answer."""
        with self.exchange():
            st0 = self.state.statustext_count
            r = mc.command_long(self.conn, command, params)
            if r != mavlink.MAV_RESULT_ACCEPTED:
                self.conn.drain(0.05)
                texts = self.conn.statustexts_since(st0)
                raise mc.CommandRejected(
                    f"{what or command}: the vehicle answered {mc.result_name(r)}"
                    + (f": {texts[-1]}" if texts else ""), r)
            return r

    def arm(self, force: bool = False, retry_s: float = 5.0) -> None:
        """Arm. While the preflight checks refuse (DENIED / TEMPORARILY_REJECTED, e.g. no
        position estimate in the first sim second) it tries again every 0.1 s of sim time
        for up to ``retry_s`` sim seconds (0: one try), then raises CommandRejected with the
        vehicle's reason."""
        t0 = self.state.sim_time_s
        for _ in range(100_000):  # bounded by retry_s (and the wall limit of _let_pass)
            try:
                self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                             (1.0, 21196.0 if force else 0.0), "arm")
                # the vehicle said yes: armed from now on, without waiting for the HEARTBEAT
                # that says so (a wait_disarmed() right after must not pass on the old one)
                self.state.base_mode |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
                return
            except mc.CommandRejected as exc:
                t = self.state.sim_time_s
                if (exc.result not in (mavlink.MAV_RESULT_DENIED,
                                       mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
                        or t is None or t0 is None or t - t0 >= retry_s):
                    raise
                if not self._let_pass(0.1):
                    raise
        raise mc.CommandRejected("arm: still refused", mavlink.MAV_RESULT_DENIED)

    def _let_pass(self, dt_s: float, wall_limit_s: float = 10.0) -> bool:
        """Read the link until ``dt_s`` of sim time passed (False: it did not within
        ``wall_limit_s``, e.g. the clock is held)."""
        with self.exchange():
            t0 = self.state.sim_time_s or 0.0
            deadline = time.monotonic() + wall_limit_s
            while (self.state.sim_time_s or 0.0) - t0 < dt_s:
                if time.monotonic() > deadline:
                    return False
                self.conn.recv(0.05)
            return True

    def disarm(self, force: bool = False) -> None:
        self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (0.0, 21196.0 if force else 0.0),
                     "disarm")
        self.state.base_mode &= ~mavlink.MAV_MODE_FLAG_SAFETY_ARMED

    def set_mode(self, name: str) -> None:
        """A PX4 mode by name: POSCTL, HOLD, TAKEOFF, MISSION, RTL, LAND, OFFBOARD, ORBIT (or the
        AUTO.* names)."""
        canonical = mode_from_name(name)
        main, sub = PX4_MODES[canonical]
        self.command(mavlink.MAV_CMD_DO_SET_MODE,
                     (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub),
                      math.nan, math.nan, math.nan, math.nan), f"mode {canonical}")

    def takeoff(self, alt_m: float) -> None:
        """NAV_TAKEOFF to ``alt_m`` above home (armed: climbs now; disarmed: at the arm).
        ValueError for an altitude that is not a finite number above 0 (nothing is sent: the
        vehicle would take a NaN for its default altitude)."""
        if isinstance(alt_m, bool) or not isinstance(alt_m, numbers.Real) \
                or not (math.isfinite(alt_m) and alt_m > 0.0):
            raise ValueError(f"takeoff: the altitude must be a finite number of metres above "
                             f"0, got {alt_m!r}")
        self.command(mavlink.MAV_CMD_NAV_TAKEOFF,
                     (0, 0, 0, math.nan, math.nan, math.nan, float(alt_m)),
                     f"takeoff to {alt_m:g} m")

    def land(self) -> None:
        self.command(mavlink.MAV_CMD_NAV_LAND, (0, 0, 0, math.nan, math.nan, math.nan, math.nan),
                     "land")

    def rtl(self) -> None:
        self.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, (), "rtl")

    def start_mission(self, first: int = 0, last: int | None = None) -> None:
        """MISSION_START (items ``first`` .. ``last``; default: to the end)."""
        n = self.state.mission_total
        self.command(mavlink.MAV_CMD_MISSION_START,
                     (first, last if last is not None else max(0, (n or 1) - 1)),
                     "mission start")

    # --- missions and parameters ------------------------------------------------------
    def upload_mission(self, mission: Mission | Sequence[MissionItem] | str | os.PathLike
                       ) -> None:
        """Upload a :class:`gcs_tools.missionfile.Mission`, a list of items or a mission
        file (.plan / .waypoints). MissionRejected (``.result``, ``.result_name``: the
        vehicle's MAV_MISSION_RESULT) when the vehicle refuses it. An empty mission is a
        ValueError, nothing sent (a count of 0 would clear the vehicle's mission:
        :meth:`clear_mission` says so)."""
        if isinstance(mission, (str, os.PathLike)):
            mission = load_mission(mission)
        items = mission.items if isinstance(mission, Mission) else list(mission)
        if not items:
            raise ValueError("upload_mission: the mission is empty, nothing was sent (the "
                             "vehicle keeps its mission; clear_mission() removes it)")
        with self.exchange():
            mission_client.upload_mission(self.conn, items, patience_s=mission_client.MISSION_PATIENCE_S)
            self.state.mission_total = len(items)

    def download_mission(self) -> list[MissionItem]:
        with self.exchange():
            return mission_client.download_mission(self.conn)

    def clear_mission(self) -> None:
        with self.exchange():
            mission_client.clear_mission(self.conn)

    def param_get(self, name: str) -> float:
        """A parameter's value (NoSuchParam, with a spelling hint, for a name the vehicle
        lacks)."""
        with self.exchange():
            try:
                return mc.param_read(self.conn, name)
            except mc.NoSuchParam as exc:
                raise self._with_hint(exc, name) from None

    def param_set(self, name: str, value: float) -> float:
        """Set a parameter; returns the value the vehicle echoed (ParamRejected when it kept
        the old one; NoSuchParam, with a spelling hint, for a name the vehicle lacks)."""
        with self.exchange():
            try:
                return mc.param_set(self.conn, name, value)
            except mc.NoSuchParam as exc:
                raise self._with_hint(exc, name) from None

    def _with_hint(self, exc: Exception, name: str) -> Exception:
        """``exc`` with the closest name the vehicle has ("did you mean MPC_XY_VEL_MAX?"),
        from its parameter list (read once, at the first unknown name: the names do not change
        while it runs)."""
        from gcs_tools.params import spelling_hint
        if self._param_names is None:
            try:
                self._param_names = list(mc.param_list(self.conn))
            except mc.LinkTimeout:
                pass  # no list: the hint for a name in the wrong case only, as qball-gcs gives
        if self._param_names:
            hint = spelling_hint(name, names=self._param_names)
        else:
            hint = spelling_hint(name, conn=self.conn)
        return type(exc)(f"{exc}: {hint}" if hint else str(exc))

    def request_interval(self, msg_id: int, rate_hz: float) -> int:
        with self.exchange():
            return mc.request_interval(self.conn, msg_id, rate_hz)

    def pump(self) -> None:
        """Read everything that arrived (never blocks): :attr:`state` is then up to date."""
        with self.lock:
            self.conn.drain(0.0)

    def background_step(self) -> None:
        """What the background thread does between calls: queue, HEARTBEAT when due."""
        self.buffered.buffer()
        now = time.monotonic()
        if now >= self._next_heartbeat_wall_s:
            self._next_heartbeat_wall_s = now + 1.0
            self.conn.heartbeat()

    _next_heartbeat_wall_s = 0.0
