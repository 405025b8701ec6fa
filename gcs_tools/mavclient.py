"""The ground station's MAVLink edge: UDP connections, the client side of the command and
parameter protocols (the mission protocol's client is :mod:`gcs_tools.mission_client`;
``.tlog`` files are read by :mod:`gcs_tools.tlog`).

This is the only module of ``qball-gcs`` that talks MAVLink to a vehicle or a simulator
(:mod:`gcs_tools.tlog` reads recorded MAVLink). pymavlink is used through its generated
``dialects.v20.common`` module (:data:`qball_common.mavwire.mavlink`) on a plain UDP socket
(no ``mavutil``: it keeps process-wide state and environment switches). Frames on the wire
are NED / FRD (README "Conventions"); the few conversions to the world frame (ENU) happen
here, in :class:`VehicleState`.

Connection model (QGC / MAVProxy)
    ``udpin:HOST:PORT`` binds that address and replies to the source of the last datagram:
    qball-autopilot instance ``i`` sends its telemetry to ``127.0.0.1:14550+i``, so the
    default ground-station endpoint is ``udpin:127.0.0.1:14550+i``. ``udpout:HOST:PORT``
    sends to that address from an ephemeral port; the autopilot answers whoever talks to it
    (its GCS link listens on ``18570+i``) and the simulator's sim-control endpoint listens on
    ``14560+i``. The vehicle's system and component id are taken from its first HEARTBEAT
    (optionally only a given system id). We identify as system 255, component 190
    (MAV_COMP_ID_MISSIONPLANNER) and send a GCS HEARTBEAT once per wall second.

Protocols (client side, per the MAVLink spec)
    Commands: COMMAND_LONG, re-sent with ``confirmation`` + 1 until a COMMAND_ACK arrives.
    Parameters: PARAM_SET answered by PARAM_VALUE (the old value when the vehicle refuses).
    Missions: :mod:`gcs_tools.mission_client`.

Signing (``signing=``, ``qball-gcs ... --signing-key FILE``): with a key every message sent is
MAVLink 2 signed and only validly signed, fresh messages from the remote are accepted (unsigned
ones, even HEARTBEATs, are dropped and counted: a ground station that holds the key trusts only
the vehicle that holds it). Rules and key files: :mod:`qball_common.signing`. A timeout names
the likely cause when signing does not match (the vehicle signs but we have no key, or we sign
and the vehicle answers unsigned).

Timeouts here are wall clock (they are about the link). Sim time, for waiting on the vehicle,
comes from ``time_boot_ms`` of its telemetry (:attr:`VehicleState.sim_time_s`).

Errors are :class:`GcsError` subclasses whose message is one line saying what failed and,
where it helps, what to do.
"""
from __future__ import annotations

import errno
import math
import select
import socket
import struct
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Sequence

from qball_common.mavparam import (INT_FORMATS, PARAM_ERROR_TYPE_MISMATCH,
                                   PARAM_ERROR_TYPE_UNSUPPORTED, decode_int, encode_int)
from qball_common.mavwire import mavlink  # the MAVLink 2 dialect, set up once

from gcs_tools.errors import GcsError, InputError  # noqa: F401 (raised by every client here)
from qball_common.ports import GCS_LINK_BASE_PORT, GCS_OUT_BASE_PORT, SIM_BASE_PORT
from qball_common.signing import SigningConfig, enable_signing
from qball_common.wording import counted

__all__ = [
    "GcsError", "InputError", "LinkTimeout", "CommandRejected", "ParamRejected",
    "Endpoint", "parse_endpoint", "vehicle_endpoint", "sim_endpoint",
    "Connection", "VehicleState", "StatustextAssembler", "px4_mode_name", "result_name",
    "command_long", "command_int", "param_set", "param_read", "param_read_message",
    "param_list",
    "param_table", "NoSuchParam", "same_param_value",
    "request_interval", "GCS_SYSID", "GCS_COMPID",
]

GCS_SYSID = 255
GCS_COMPID = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190
VEHICLE_OUT_BASE_PORT = GCS_OUT_BASE_PORT  # qball-autopilot sends telemetry here (+ instance)
VEHICLE_LINK_BASE_PORT = GCS_LINK_BASE_PORT  # qball-autopilot's own GCS-link port (+ instance)

_PX4_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
             7: "STABILIZED", 8: "RATTITUDE"}
_PX4_POSCTL_SUB = {1: "ORBIT", 2: "SLOW"}
_PX4_AUTO_SUB = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND",
                 8: "FOLLOW_TARGET", 9: "PRECLAND"}
_LANDED = {0: "UNDEFINED", 1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}
_LANDED_WORDS = {0: "landed state undefined", 1: "on the ground", 2: "in the air",
                 3: "taking off", 4: "landing"}
_SEVERITY = {0: "EMERGENCY", 1: "ALERT", 2: "CRITICAL", 3: "ERROR", 4: "WARNING",
             5: "NOTICE", 6: "INFO", 7: "DEBUG"}


# ----------------------------------------------------------------------------------- errors
class LinkTimeout(GcsError):
    """Nothing (or not the expected answer) arrived in time."""


class CommandRejected(GcsError):
    def __init__(self, message: str, result: int):
        super().__init__(message)
        self.result = result


class ParamRejected(GcsError):
    def __init__(self, message: str, value: float):
        super().__init__(message)
        self.value = value


def result_name(result: int) -> str:
    """MAV_RESULT number -> 'ACCEPTED', 'DENIED', ..."""
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name.removeprefix("MAV_RESULT_") if entry else f"result {result}"


def px4_mode_name(custom_mode: int) -> str:
    """PX4 custom_mode (main << 16 | sub << 24) -> 'AUTO.MISSION', 'POSCTL', ..."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    name = _PX4_MAIN.get(main, f"mode {main}")
    if main == 4:
        return f"AUTO.{_PX4_AUTO_SUB.get(sub, sub)}"
    if main == 3 and sub in _PX4_POSCTL_SUB:
        return f"POSCTL.{_PX4_POSCTL_SUB[sub]}"
    return name if sub == 0 else f"{name}.{sub}"


def landed_name(state: int) -> str:
    return _LANDED.get(state, str(state))


def severity_name(severity: int) -> str:
    return _SEVERITY.get(severity, str(severity))


# -------------------------------------------------------------------------------- endpoints
@dataclass(frozen=True)
class Endpoint:
    """``udpin`` (bind, reply to the sender) or ``udpout`` (send to host:port)."""
    mode: str
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.mode}:{self.host}:{self.port}"


def parse_endpoint(text: str) -> Endpoint:
    """``udpin:HOST:PORT`` / ``udp:HOST:PORT`` (= udpin, as mavutil) / ``udpout:HOST:PORT``.
    ValueError with a one-line message otherwise."""
    scheme, sep, rest = text.strip().partition(":")
    scheme = scheme.lower()
    if not sep or scheme not in ("udpin", "udp", "udpout"):
        raise ValueError(f"expected udpin:HOST:PORT or udpout:HOST:PORT, got {text!r}")
    host, sep, port_text = rest.rpartition(":")
    if not sep or not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise ValueError(f"expected udpin:HOST:PORT or udpout:HOST:PORT with a port in "
                         f"1..65535, got {text!r}")
    host = host or "127.0.0.1"
    if scheme == "udpout" and host in ("0.0.0.0", ""):
        raise ValueError(f"udpout needs a destination host, got {text!r}")
    return Endpoint("udpout" if scheme == "udpout" else "udpin", host, int(port_text))


def vehicle_endpoint(instance: int = 0) -> Endpoint:
    """Where qball-autopilot instance ``i`` sends its telemetry (we listen there)."""
    return Endpoint("udpin", "127.0.0.1", VEHICLE_OUT_BASE_PORT + instance)


def sim_endpoint(instance: int = 0) -> Endpoint:
    """The sim-control endpoint of qball-sitl instance ``i``."""
    return Endpoint("udpout", "127.0.0.1", SIM_BASE_PORT + instance)


# ----------------------------------------------------------------------------- vehicle state
@dataclass
class VehicleState:
    """What the target system has told us (world frame ENU, SI units; NaN = not heard yet)."""
    sysid: int | None = None
    compid: int | None = None
    mav_type: int | None = None
    heartbeats: int = 0
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    last_heartbeat_wall_s: float | None = None
    last_message_wall_s: float | None = None
    sim_time_s: float | None = None  # from time_boot_ms (qball-autopilot: sim time)
    sim_time_wall_s: float | None = None  # wall time when sim_time_s last advanced
    landed_state: int = 0
    landed_state_seen: bool = False  # an EXTENDED_SYS_STATE has come (landed_state is its)
    pos_enu_m: tuple[float, float, float] = (math.nan,) * 3
    vel_enu_m_s: tuple[float, float, float] = (math.nan,) * 3
    rpy_ned_rad: tuple[float, float, float] = (math.nan,) * 3
    relative_alt_m: float = math.nan
    servo_norm: tuple[float, ...] = ()
    sensors_health: int | None = None
    sensors_present: int | None = None
    mission_seq: int | None = None
    mission_total: int | None = None
    mission_state: int = 0
    reached: list[int] = field(default_factory=list)  # MISSION_ITEM_REACHED seqs, in order
    reached_t_s: list = field(default_factory=list)  # the sim time each of them arrived at
    named: dict[str, float] = field(default_factory=dict)  # NAMED_VALUE_FLOAT
    statustext: deque = field(default_factory=lambda: deque(maxlen=50))  # (sim_t, sev, text)
    statustext_count: int = 0
    autopilot: int | None = None  # HEARTBEAT's MAV_AUTOPILOT
    param_types: dict[str, int] = field(default_factory=dict)  # PARAM_VALUE: name -> type
    #: every mode the HEARTBEATs said, in order, each once per change (a mode that lasted
    #: less than one poll, e.g. a short AUTO.LAND at --speed max, is still here)
    mode_changes: list[str] = field(default_factory=list)

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode(self) -> str:
        if not self.heartbeats:
            return "?"
        if not self.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return f"base mode {self.base_mode}"
        return px4_mode_name(self.custom_mode)

    @property
    def landed(self) -> str:
        return landed_name(self.landed_state)

    @property
    def landed_words(self) -> str:
        """The landed state for a sentence ("on the ground", "in the air", ...; "landed
        state not reported yet" before the first EXTENDED_SYS_STATE)."""
        if not self.landed_state_seen:
            return "landed state not reported yet"
        return _LANDED_WORDS.get(self.landed_state, f"landed state {self.landed_state}")


# ------------------------------------------------------------------------------- statustext
class StatustextAssembler:
    """Long STATUSTEXTs (MAVLink 2 ``id`` / ``chunk_seq``) put back together.

    ``id`` 0 is a complete text. Otherwise the chunks of one ``id`` (50 characters each,
    ``chunk_seq`` 0, 1, ...) are joined until a chunk shorter than 50 characters (the
    terminating one; an empty chunk ends a text that is a multiple of 50 long). A missing middle
    chunk is shown as ``...``; a text whose terminating chunk never comes is dropped once
    :attr:`MAX_PENDING` newer texts wait, so the memory stays bounded whatever arrives."""

    CHUNK = 50
    MAX_PENDING = 4

    def __init__(self):
        self._pending: dict[int, dict[int, str]] = {}  # id -> chunk_seq -> text

    def add(self, m) -> str | None:
        """The complete text when ``m`` completes one (None while chunks are missing)."""
        text = _text(m.text)
        ident = getattr(m, "id", 0) or 0
        seq = getattr(m, "chunk_seq", 0) or 0
        if ident == 0:
            return text
        chunks = self._pending.setdefault(ident, {})
        chunks[seq] = text
        if len(text) >= self.CHUNK:
            if len(self._pending) > self.MAX_PENDING:  # drop the oldest unfinished text
                self._pending.pop(next(iter(self._pending)))
            return None
        del self._pending[ident]
        return "".join(chunks.get(k, "...") for k in range(max(chunks) + 1))


# ------------------------------------------------------------------------------- connection
class Connection:
    """One MAVLink 2 link over UDP to one remote system (a vehicle or the sim endpoint).

    ``want_sysid``: accept only this system id as the target (None: the first system that
    sends a non-GCS HEARTBEAT). Every received message updates :attr:`state` (for the target
    system) and is passed to the listeners.
    """

    def __init__(self, endpoint: Endpoint, *, want_sysid: int | None = None,
                 sysid: int = GCS_SYSID, compid: int = GCS_COMPID,
                 heartbeat_period_s: float | None = 1.0, name: str = "vehicle",
                 ignore_ids: frozenset[int] = frozenset(),
                 expect_from: tuple[str, int] | None = None,
                 signing: SigningConfig | None = None):
        self.endpoint = endpoint
        # udpin: only datagrams from this address count (set to the target's address when it
        # is discovered), so that another sender on the same port cannot take over the link
        self.expect_from = expect_from
        self.foreign = 0
        self.ignore_ids = ignore_ids  # message ids dropped undecoded (cheap: header peek)
        self.ignored = 0
        self.want_sysid = want_sysid
        self.other_sysids: set[int] = set()  # vehicles heard that are not want_sysid
        self.name = name
        self.state = VehicleState()
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.signing = signing
        self.signing_counters = None
        if signing is not None:  # strict: nothing unsigned is believed
            self.signing_counters = enable_signing(
                self.mav, SigningConfig(signing.key, signing.link_id, frozenset()))
        self.rx_signed_datagrams = 0  # datagrams whose first frame carries a signature
        self.sysid = sysid
        self.compid = compid
        self.heartbeat_period_s = heartbeat_period_s
        self.listeners: list[Callable] = []
        #: set by a listener (:meth:`pause_after_this`): :meth:`poll` stops after the message
        #: being delivered and leaves the rest unread (``_unread``: the rest of its datagram,
        #: delivered first by the next poll; the datagrams behind it stay in the socket)
        self.pause_requested = False
        self._unread: deque = deque()
        self.refused = False  # udpout: the OS reported "connection refused" (nothing listens)
        self._queue: deque = deque()
        self._chunks = StatustextAssembler()
        self._next_heartbeat = 0.0
        self.remote: tuple[str, int] | None = None
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        except OSError:  # pragma: no cover - best effort
            pass
        try:
            if endpoint.mode == "udpin":
                sock.bind((endpoint.host, endpoint.port))
            else:
                sock.connect((endpoint.host, endpoint.port))  # also filters other senders
                self.remote = (endpoint.host, endpoint.port)
        except OSError as exc:
            sock.close()
            if isinstance(exc, socket.gaierror):  # the host named cannot be used: bad input
                raise InputError(f"cannot open {endpoint}: cannot resolve host "
                                 f"{endpoint.host!r} ({exc.strerror})") from None
            if exc.errno == errno.EADDRINUSE:
                raise GcsError(
                    f"cannot listen on {endpoint}: the port is in use (another ground station "
                    f"or qball-gcs on it? talk to the autopilot's own port instead, e.g. "
                    f"--connect udpout:127.0.0.1:{VEHICLE_LINK_BASE_PORT})") from None
            raise GcsError(f"cannot open {endpoint}: {exc.strerror or exc}") from None
        sock.setblocking(False)
        self.sock = sock

    # --- plumbing ------------------------------------------------------------------------
    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> "Connection":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def target_system(self) -> int:
        return self.state.sysid if self.state.sysid is not None else (self.want_sysid or 1)

    @property
    def target_component(self) -> int:
        return self.state.compid if self.state.compid is not None else 0

    def send(self, msg) -> bool:
        """Send a message to the remote (False when there is none yet, udpin before the
        first datagram)."""
        if self.remote is None:
            return False
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        try:
            if self.endpoint.mode == "udpout":
                self.sock.send(buf)
            else:
                self.sock.sendto(buf, self.remote)
        except ConnectionRefusedError:
            self.refused = True
        except OSError:
            return False
        return True

    def heartbeat(self) -> None:
        self.send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                            0, 0, mavlink.MAV_STATE_ACTIVE))

    def _service(self, now: float) -> None:
        if self.heartbeat_period_s is not None and now >= self._next_heartbeat \
                and self.remote is not None:
            self._next_heartbeat = now + self.heartbeat_period_s
            self.heartbeat()

    def pause_after_this(self) -> None:
        """Called by a listener: stop reading after the message it is being given, so that
        the messages behind it update :attr:`state` only when they are read (a wait that ended
        at a message leaves the vehicle's later messages for the next wait)."""
        self.pause_requested = True

    @property
    def has_unread(self) -> bool:
        """Decoded messages wait to be delivered (a pause stopped in a datagram)."""
        return bool(self._unread)

    def poll(self) -> list:
        """Read every pending datagram (never blocks); returns the decoded messages (which
        also went through :meth:`_observe` and the listeners). A listener's
        :meth:`pause_after_this` ends it after that message."""
        out = []
        now = time.monotonic()
        self.pause_requested = False
        while self._unread:
            m, addr = self._unread.popleft()
            self._deliver(m, addr, now, out)
            if self.pause_requested:
                self._service(now)
                return out
        for _ in range(10000):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:
                self.refused = True
                continue
            except OSError:
                continue
            if self.expect_from is not None and addr[:2] != self.expect_from:
                self.foreign += 1
                continue
            if len(data) >= 3 and data[0] == mavlink.PROTOCOL_MARKER_V2 and data[2] & 1:
                self.rx_signed_datagrams += 1
            if (self.ignore_ids and len(data) >= 12 and data[0] == mavlink.PROTOCOL_MARKER_V2
                    and len(data) == 12 + data[1] + (13 if data[2] & 1 else 0)
                    and (data[7] | data[8] << 8 | data[9] << 16) in self.ignore_ids):
                self.ignored += 1  # exactly one frame in the datagram, of an ignored type
                continue
            try:
                msgs = self.mav.parse_buffer(data) or []
            except Exception:  # pymavlink may raise on odd input: drop the datagram
                self.mav = _fresh_parser(self.mav)
                continue
            if self.mav.buf_len() > 0:  # a truncated frame: datagrams never continue
                self.mav = _fresh_parser(self.mav)
            good = [m for m in msgs if not isinstance(m, mavlink.MAVLink_bad_data)]
            if not good:
                continue
            if self.endpoint.mode == "udpin":
                self.remote = addr[:2]
            for i, m in enumerate(good):
                self._deliver(m, addr, now, out)
                if self.pause_requested:
                    self._unread.extend((rest, addr) for rest in good[i + 1:])
                    break
            if self.pause_requested:
                break
        self._service(now)
        return out

    def _deliver(self, m, addr, now: float, out: list) -> None:
        known = self.state.sysid is not None
        self._observe(m, now)
        if not known and self.state.sysid is not None and self.endpoint.mode == "udpin":
            self.expect_from = addr[:2]  # the target's address from now on
        for fn in self.listeners:
            fn(m)
        out.append(m)

    def recv(self, timeout_s: float) -> object | None:
        """The next message, waiting up to ``timeout_s`` wall seconds (None on timeout)."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            if self._queue:
                return self._queue.popleft()
            self._queue.extend(self.poll())
            if self._queue:
                return self._queue.popleft()
            now = time.monotonic()
            if now >= deadline:
                return None
            wait = min(deadline - now, 0.05)
            if self.heartbeat_period_s is not None:
                wait = min(wait, max(0.0, self._next_heartbeat - now))
            select.select([self.sock], [], [], wait)

    def wait(self, pred: Callable[[object], bool], timeout_s: float) -> object | None:
        """The first message for which ``pred`` is true, within ``timeout_s`` (None)."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            m = self.recv(left)
            if m is not None and pred(m):
                return m

    def drain(self, duration_s: float = 0.0) -> None:
        """Process messages for ``duration_s`` (updates the state; discards the queue), or
        until a listener pauses the reading (:meth:`pause_after_this`)."""
        deadline = time.monotonic() + duration_s
        while True:
            self._queue.clear()
            if self.recv(max(0.0, deadline - time.monotonic())) is None:
                return
            if self.pause_requested:
                self._queue.clear()
                self.pause_requested = False
                return

    def await_landed_state(self, timeout_s: float = 1.0) -> bool:
        """Read messages until the vehicle has reported its landed state (EXTENDED_SYS_STATE,
        2 Hz of sim time from qball-autopilot), at most ``timeout_s`` of wall time (a frozen
        simulation sends none); True if it has. Discards the queue, as :meth:`drain`."""
        deadline = time.monotonic() + timeout_s
        while not self.state.landed_state_seen:
            left = deadline - time.monotonic()
            if left <= 0.0:
                return False
            self._queue.clear()
            self.recv(min(0.05, left))
        self._queue.clear()
        return True

    def from_target(self, m) -> bool:
        return self.state.sysid is not None and m.get_srcSystem() == self.state.sysid

    def for_us(self, m) -> bool:
        """From the target and addressed to us (or broadcast)."""
        return self.from_target(m) and getattr(m, "target_system", 0) in (0, self.sysid)

    # --- target discovery ------------------------------------------------------------------
    def connect(self, timeout_s: float = 5.0) -> VehicleState:
        """Wait for the target's HEARTBEAT (announcing ourselves first in udpout mode)."""
        if self.state.heartbeats:
            return self.state
        deadline = time.monotonic() + timeout_s
        self._next_heartbeat = 0.0
        t_start = time.monotonic()
        announce = 0.0
        while time.monotonic() < deadline:
            if self.endpoint.mode == "udpout" and time.monotonic() >= announce:
                announce = time.monotonic() + 0.25  # a remote that is still starting
                self.heartbeat()
            self.recv(min(0.1, max(0.0, deadline - time.monotonic())))
            if self.state.heartbeats:
                self._queue.clear()
                return self.state
            if self.refused and time.monotonic() - t_start > 1.0:
                break  # the OS says nothing listens there: no point in waiting longer
        raise LinkTimeout(self._no_heartbeat_message(timeout_s))

    def signing_hint(self) -> str:
        """Why a remote may be ignoring us or we it, when signing does not match ('' if it
        does not look like a signing problem)."""
        c = self.signing_counters
        if c is not None and c.rejected_unsigned:
            return (f" ({c.rejected_unsigned} unsigned messages from it were dropped: it does "
                    f"not sign; start it with the same --signing-key, or drop ours)")
        if c is not None and c.rejected_bad_signature:
            return (f" ({c.rejected_bad_signature} messages with a wrong signature were "
                    f"dropped: are both sides using the same key?)")
        if c is None and self.rx_signed_datagrams:
            return (" (it signs its messages and so obeys only signed commands: pass "
                    "--signing-key with its key)")
        if c is not None and c.accepted_signed == 0:
            return (f" (we sign with key {self.signing.fingerprint}: a remote with another key "
                    f"ignores us; compare with 'qball-gcs signing show FILE')")
        return ""

    def _no_heartbeat_message(self, timeout_s: float) -> str:
        if self.other_sysids:  # the link works: another system answers there
            others = sorted(self.other_sysids)
            return (f"no HEARTBEAT from system {self.want_sysid} at {self.endpoint} within "
                    f"{timeout_s:g} s, but {'system' if len(others) == 1 else 'systems'} "
                    f"{', '.join(map(str, others))} sent one there: pass --sysid "
                    f"{others[0]}, or leave --sysid out to take the first vehicle")
        return self._no_heartbeat_reason(timeout_s) + self.signing_hint()

    def _no_heartbeat_reason(self, timeout_s: float) -> str:
        who = f"system {self.want_sysid}" if self.want_sysid is not None else "any system"
        if self.endpoint.mode == "udpin":
            return (f"no HEARTBEAT from {who} on {self.endpoint} within {timeout_s:g} s: is "
                    f"the {self.name} running and sending there? (qball-autopilot instance i "
                    f"sends to 127.0.0.1:{VEHICLE_OUT_BASE_PORT}+i; or use --connect "
                    f"udpout:127.0.0.1:{VEHICLE_LINK_BASE_PORT}+i)")
        if self.refused:
            return (f"no HEARTBEAT from {who} at {self.endpoint}: connection refused, nothing "
                    f"listens there: is the {self.name} running on that port?")
        return (f"no HEARTBEAT from {who} at {self.endpoint} within {timeout_s:g} s: is the "
                f"{self.name} running on that port?")

    def _observe(self, m, now: float) -> None:
        st = self.state
        mid = m.get_msgId()
        src = m.get_srcSystem()
        if st.sysid is None:
            if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT and m.type != mavlink.MAV_TYPE_GCS:
                if self.want_sysid is None or src == self.want_sysid:
                    st.sysid, st.compid = src, m.get_srcComponent()
                else:
                    self.other_sysids.add(src)
                    return
            else:
                return
        if src != st.sysid:
            return
        st.last_message_wall_s = now
        t_ms = getattr(m, "time_boot_ms", None)
        if t_ms is not None:
            t = t_ms / 1000.0
            if st.sim_time_s is None or t != st.sim_time_s:
                st.sim_time_s = t
                st.sim_time_wall_s = now
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            if m.get_srcComponent() != st.compid:
                return
            st.heartbeats += 1
            st.mav_type = m.type
            st.base_mode = m.base_mode
            st.custom_mode = m.custom_mode
            if not st.mode_changes or st.mode_changes[-1] != st.mode:
                st.mode_changes.append(st.mode)
            st.system_status = m.system_status
            st.autopilot = m.autopilot
            st.last_heartbeat_wall_s = now
        elif mid == mavlink.MAVLINK_MSG_ID_PARAM_VALUE:
            st.param_types[_text(m.param_id)] = int(m.param_type)
        elif mid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            st.pos_enu_m = (m.y, m.x, -m.z)
            st.vel_enu_m_s = (m.vy, m.vx, -m.vz)
        elif mid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            st.rpy_ned_rad = (m.roll, m.pitch, m.yaw)
        elif mid == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            st.relative_alt_m = m.relative_alt / 1000.0
        elif mid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            st.landed_state = m.landed_state
            st.landed_state_seen = True
        elif mid == mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT:
            st.named[_text(m.name)] = float(m.value)
        elif mid == mavlink.MAVLINK_MSG_ID_MISSION_CURRENT:
            st.mission_seq = m.seq
            st.mission_total = getattr(m, "total", None)
            st.mission_state = getattr(m, "mission_state", 0)
        elif mid == mavlink.MAVLINK_MSG_ID_MISSION_ITEM_REACHED:
            if not st.reached or st.reached[-1] != m.seq:
                st.reached.append(m.seq)
                st.reached_t_s.append(st.sim_time_s)
        elif mid == mavlink.MAVLINK_MSG_ID_STATUSTEXT:
            text = self._chunks.add(m)
            if text is not None:
                st.statustext.append((st.sim_time_s, m.severity, text))
                st.statustext_count += 1
        elif mid == mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            st.servo_norm = tuple((v - 1000) / 1000.0 for v in
                                  (m.servo1_raw, m.servo2_raw, m.servo3_raw, m.servo4_raw))
        elif mid == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            st.sensors_present = m.onboard_control_sensors_present
            st.sensors_health = m.onboard_control_sensors_health

    # --- convenience ------------------------------------------------------------------------
    def statustexts_since(self, count: int, max_severity: int | None = None) -> list[str]:
        """Texts received after the ``count``-th STATUSTEXT (as counted by the state); with
        ``max_severity`` only those at least that severe (MAV_SEVERITY: 4 = WARNING and
        worse, what a refusal says)."""
        st = self.state
        new = st.statustext_count - count
        if new <= 0:
            return []
        return [text for _, sev, text in list(st.statustext)[-min(new, len(st.statustext)):]
                if max_severity is None or sev <= max_severity]


def _fresh_parser(old):
    mav = mavlink.MAVLink(None, srcSystem=old.srcSystem, srcComponent=old.srcComponent)
    mav.robust_parsing = True
    mav.seq = old.seq
    verifier = getattr(old, "_qb_verifier", None)
    if verifier is not None:  # the same signing state: no replay window re-opens
        enable_signing(mav, verifier.config, verifier.counters, share_from=old)
    return mav


def _text(value) -> str:
    if isinstance(value, bytes):
        value = value.decode("ascii", "replace")
    return str(value).split("\x00", 1)[0]


# --------------------------------------------------------------------------------- commands
def command_long(conn: Connection, command: int, params: Sequence[float] = (), *,
                 timeout_s: float = 1.0, retries: int = 3) -> int:
    """Send COMMAND_LONG to the target and return the MAV_RESULT of its COMMAND_ACK.

    Re-sent (``confirmation`` + 1) after ``timeout_s`` without an ACK, ``retries`` times;
    IN_PROGRESS keeps waiting. LinkTimeout when no ACK comes at all."""
    p = [float(v) for v in params] + [0.0] * (7 - len(params))
    return _command(conn, command, lambda confirmation: conn.mav.command_long_encode(
        conn.target_system, conn.target_component, command, confirmation, *p[:7]),
        timeout_s, retries)


def command_int(conn: Connection, command: int, frame: int, params: Sequence[float],
                x: int, y: int, z: float, *, timeout_s: float = 1.0, retries: int = 3) -> int:
    """Send COMMAND_INT (``params`` param1..4; ``x``, ``y`` degE7 or as ``frame`` says, ``z``)
    to the target and return the MAV_RESULT of its COMMAND_ACK, as :func:`command_long`
    (COMMAND_INT has no confirmation field: a re-send is the same message)."""
    p = [float(v) for v in params] + [0.0] * (4 - len(params))
    msg = conn.mav.command_int_encode(conn.target_system, conn.target_component, frame,
                                      command, 0, 0, *p[:4], int(x), int(y), float(z))
    return _command(conn, command, lambda confirmation: msg, timeout_s, retries)


def _command(conn: Connection, command: int, make, timeout_s: float, retries: int) -> int:
    """Send ``make(confirmation)`` until its COMMAND_ACK comes (the retry loop of
    :func:`command_long` and :func:`command_int`)."""
    for confirmation in range(retries + 1):
        conn.send(make(confirmation))
        deadline = time.monotonic() + timeout_s
        while True:
            m = conn.wait(lambda m: (m.get_msgId() == mavlink.MAVLINK_MSG_ID_COMMAND_ACK
                                     and m.command == command and conn.for_us(m)),
                          max(0.0, deadline - time.monotonic()))
            if m is None:
                break
            if m.result == mavlink.MAV_RESULT_IN_PROGRESS:
                deadline = time.monotonic() + timeout_s
                continue
            return m.result
    raise LinkTimeout(f"no COMMAND_ACK for {_cmd_name(command)} from system "
                      f"{conn.target_system} after {retries + 1} tries of {timeout_s:g} s"
                      f"{conn.signing_hint()}")


def _cmd_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry else f"command {command}"


def request_interval(conn: Connection, msg_id: int, rate_hz: float) -> int:
    """SET_MESSAGE_INTERVAL (511) for one message; returns the MAV_RESULT."""
    interval_us = -1.0 if rate_hz <= 0 else 1e6 / rate_hz
    return command_long(conn, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, interval_us))


# ------------------------------------------------------------------------------- parameters
def _param_value_for(conn: Connection, name: str) -> Callable[[object], bool]:
    def pred(m) -> bool:
        return (m.get_msgId() == mavlink.MAVLINK_MSG_ID_PARAM_VALUE and conn.from_target(m)
                and _text(m.param_id) == name)
    return pred


def _param_answer_for(conn: Connection, name: str) -> Callable[[object], bool]:
    """The PARAM_VALUE of ``name``, or a PARAM_ERROR about it (the parameter protocol's
    refusal: an unknown name, a value out of range)."""
    value = _param_value_for(conn, name)

    def pred(m) -> bool:
        if m.get_msgId() == mavlink.MAVLINK_MSG_ID_PARAM_ERROR:
            return conn.from_target(m) and _text(m.param_id) == name
        return value(m)
    return pred


#: the MAV_PARAM_ERROR codes a pymavlink older than common.xml may not name
_PARAM_ERROR_NAMES = {PARAM_ERROR_TYPE_UNSUPPORTED: "TYPE_UNSUPPORTED",
                      PARAM_ERROR_TYPE_MISMATCH: "TYPE_MISMATCH"}


def _param_error_name(code: int) -> str:
    entry = mavlink.enums["MAV_PARAM_ERROR"].get(code)
    if entry is not None and not entry.name.endswith("_ENUM_END"):
        return entry.name.replace("MAV_PARAM_ERROR_", "")
    return _PARAM_ERROR_NAMES.get(code, str(code))


class NoSuchParam(GcsError):
    """The vehicle has no parameter of that name (PARAM_ERROR DOES_NOT_EXIST)."""


def param_number(m) -> float:
    """A PARAM_VALUE's number: REAL32 as sent, an integer type read C-cast or bytewise (a PX4
    autopilot's way; :mod:`qball_common.mavparam`)."""
    as_int = decode_int(float(m.param_value), m.param_type)
    return float(m.param_value) if as_int is None else as_int


def same_param_value(a: float, b: float) -> bool:
    """Equal up to float32 rounding of a value converted on the way (e.g. deg -> rad)."""
    return a == b or abs(a - b) <= 1e-5 * max(1.0, abs(b)) or (math.isnan(a) and math.isnan(b))



def param_set(conn: Connection, name: str, value: float, *, timeout_s: float = 1.0,
              retries: int = 3, same: Callable[[float, float], bool] = same_param_value) -> float:
    """PARAM_SET in the parameter's own type and wait for the PARAM_VALUE echo; returns the
    echoed value. The type is the one the vehicle gave in a PARAM_VALUE of the parameter (read
    first when none came yet); an integer type is sent bytewise to a PX4 autopilot (HEARTBEAT
    MAV_AUTOPILOT_PX4) and C-cast to others (:mod:`qball_common.mavparam`), as QGC sends it.
    ParamRejected when the echo is not the value sent (``same(echo, sent)`` false: the remote
    kept its old value; the message gives the vehicle's reason when it sent one) or, not sent,
    when an integer parameter's ``value`` is no whole number its type holds; NoSuchParam when
    the vehicle answers PARAM_ERROR DOES_NOT_EXIST."""
    if len(name) > 16:
        raise GcsError(f"parameter name {name!r} is longer than 16 characters")
    current = None
    ptype = conn.state.param_types.get(name)
    if ptype is None:
        current = param_read_message(conn, name, timeout_s=timeout_s, retries=retries)
        ptype = int(current.param_type)
    field_value = float(value)
    if ptype in INT_FORMATS:
        why = ""
        if not (math.isfinite(value) and value == int(value)):
            why = "a whole number"
        else:
            try:
                field_value = encode_int(int(value), ptype,
                                         bytewise=conn.state.autopilot
                                         == mavlink.MAV_AUTOPILOT_PX4)
            except ValueError as exc:
                why = f"a number it can carry ({exc})"
        if why:  # not sent: no encoding of it means that number to the vehicle
            if current is None:
                current = param_read_message(conn, name, timeout_s=timeout_s, retries=retries)
            kept = param_number(current)
            raise ParamRejected(f"{name} = {value:g} not sent: an integer parameter (MAV_PARAM_"
                                f"TYPE {ptype}) takes {why}; it kept {kept:g}", kept)
    want = struct.unpack("<f", struct.pack("<f", float(value)))[0]
    texts0 = conn.state.statustext_count
    for _ in range(retries + 1):
        conn.send(conn.mav.param_set_encode(conn.target_system, conn.target_component,
                                            name.encode("ascii"), field_value, ptype))
        error = None
        deadline = time.monotonic() + timeout_s
        m = None
        while m is None and time.monotonic() < deadline:
            m = conn.wait(_param_answer_for(conn, name), max(1e-3, deadline - time.monotonic()))
            if m is not None and m.get_msgId() == mavlink.MAVLINK_MSG_ID_PARAM_ERROR:
                if m.error == mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST:
                    raise NoSuchParam(f"{conn.name} has no parameter {name}")
                error = _param_error_name(m.error)  # the echo of the kept value follows
                m = None
        if m is None:
            continue
        got = param_number(m)
        if not same(got, want):
            conn.drain(0.05)  # the vehicle's STATUSTEXT with the reason comes with the echo
            reasons = [t for t in conn.statustexts_since(texts0) if name in t]
            why = f" ({error}: {reasons[-1]})" if error and reasons else (
                f" ({error})" if error else (f" ({reasons[-1]})" if reasons else ""))
            raise ParamRejected(f"{conn.name} refused {name} = {value:g}{why}: it kept "
                                f"{got:g}", got)
        return got
    raise LinkTimeout(f"no PARAM_VALUE echo for {name} from {conn.endpoint} after "
                      f"{retries + 1} tries of {timeout_s:g} s{conn.signing_hint()}")


def param_read_message(conn: Connection, name: str, *, timeout_s: float = 1.0,
                       retries: int = 3):
    """PARAM_REQUEST_READ by name; returns the PARAM_VALUE (NoSuchParam on PARAM_ERROR
    DOES_NOT_EXIST, LinkTimeout without an answer)."""
    if len(name) > 16:
        raise GcsError(f"parameter name {name!r} is longer than 16 characters")
    for _ in range(retries + 1):
        conn.send(conn.mav.param_request_read_encode(conn.target_system, conn.target_component,
                                                     name.encode("ascii"), -1))
        m = conn.wait(_param_answer_for(conn, name), timeout_s)
        if m is None:
            continue
        if m.get_msgId() == mavlink.MAVLINK_MSG_ID_PARAM_ERROR:
            raise NoSuchParam(f"{conn.name} has no parameter {name} "
                              f"({_param_error_name(m.error)})")
        return m
    raise LinkTimeout(f"no PARAM_VALUE for {name} from {conn.endpoint} after {retries + 1} "
                      f"tries of {timeout_s:g} s{conn.signing_hint()}")


def param_read(conn: Connection, name: str, *, timeout_s: float = 1.0,
               retries: int = 3) -> float:
    """PARAM_REQUEST_READ by name; returns the value (:func:`param_read_message`)."""
    return param_number(param_read_message(conn, name, timeout_s=timeout_s, retries=retries))


def param_list(conn: Connection, *, timeout_s: float = 2.0) -> dict[str, float]:
    """PARAM_REQUEST_LIST; returns name -> value once param_count values arrived (missing
    indices are requested one by one)."""
    return {name: v for name, v, _ in param_table(conn, timeout_s=timeout_s)}


def param_table(conn: Connection, *, timeout_s: float = 2.0) -> list[tuple[str, float, int]]:
    """PARAM_REQUEST_LIST; returns (name, value, MAV_PARAM_TYPE) in the vehicle's index order
    once param_count values arrived (missing indices are requested one by one)."""
    conn.send(conn.mav.param_request_list_encode(conn.target_system, conn.target_component))
    values: dict[int, tuple[str, float, int]] = {}
    count = None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = conn.wait(lambda m: m.get_msgId() == mavlink.MAVLINK_MSG_ID_PARAM_VALUE
                      and conn.from_target(m), 0.3)
        if m is None:
            if count is None:
                conn.send(conn.mav.param_request_list_encode(conn.target_system,
                                                             conn.target_component))
                continue
            for idx in range(count):
                if idx not in values:
                    conn.send(conn.mav.param_request_read_encode(
                        conn.target_system, conn.target_component, b"", idx))
            continue
        count = m.param_count
        values[m.param_index] = (_text(m.param_id), param_number(m), int(m.param_type))
        if count is not None and len(values) >= count:
            break
    if count is None:
        raise LinkTimeout(f"no PARAM_VALUE from {conn.endpoint} within {timeout_s:g} s"
                          f"{conn.signing_hint()}")
    if len(values) < count:
        raise LinkTimeout(f"{len(values)} of {counted(count, 'parameter')} from {conn.endpoint} within "
                          f"{timeout_s:g} s")
    return [values[i] for i in sorted(values)]