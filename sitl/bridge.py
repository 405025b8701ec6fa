"""The simulator's MAVLink edge: the HIL link to the autopilot and the sim-control endpoint.

This is the only module in :mod:`sitl` that speaks MAVLink (pymavlink and its environment
switches stay in here). Frame conversions go through :mod:`sitl.frames`. Two UDP endpoints,
both bound to loopback by default, both served by one single-threaded loop:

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
    is kept in a constant-size histogram (:class:`LatencyRecord`, :attr:`SitlBridge.latency`)
    and its percentiles are logged at exit ("HIL latency ...").

Sim-control endpoint (the SITL listens on ``127.0.0.1:14560+i``; system id 1+i, component
:data:`SIM_COMPONENT_ID` = MAV_COMP_ID_USER1 (25), MAVLink 2)
    HEARTBEAT at 1 Hz (wall clock) to every peer that has talked to it in the last minute;
    the parameter protocol for the SIM_* parameters of :data:`SIM_PARAMS` (every PARAM_SET is
    answered by PARAM_VALUE, with the old value when rejected); COMMAND_LONG MAV_CMD_USER_1
    (31010) = start a 1-cos gust (param1 peak m/s, param2 direction the gust comes FROM, compass
    deg, param3 rise s, param4 hold s, param5 time s, param6 what param5 counts: 0 = sim
    seconds from now, 1 = flight time since arming, see :mod:`sitl.flightclock`) acknowledged
    ACCEPTED, or DENIED for NaN/negative/out-of-range params or a flight time already past;
    every other COMMAND_LONG/COMMAND_INT is acknowledged
    UNSUPPORTED; MAVLink FTP requests get a NAK (clients then fall back to PARAM_REQUEST_LIST).
    Messages addressed to another system id are ignored.

    Flight time and the clock hold (:mod:`sitl.flightclock`): the SITL takes the arming from the
    armed flag of the answers; SIM_WIND_T0 is the mean wind's onset in flight time (calm until
    the first arming). SIM_HOLD_AT (``--hold-at``) holds the clock at a sim time, SIM_HOLD_DISARM
    (``--hold-on-disarm``) when the vehicle disarms; SIM_HOLD reads 1 while held and releases
    it when set to 0. While held no frame is sent; the HIL link gets a HEARTBEAT
    (MAV_STATE_STANDBY) every 0.1 s instead, and this endpoint's HEARTBEAT says STANDBY.

    MAVLink 2 signing (``BridgeConfig.signing``, ``qball-sitl --signing-key FILE``): everything
    this endpoint sends is signed, and it obeys only validly signed, fresh messages; unsigned
    messages other than HEARTBEAT, forged signatures and replays are counted
    (``unauthenticated``, and by cause in :attr:`SitlBridge.signing_counters`) and dropped
    (rules in :mod:`qball_common.signing`). The HIL link is not signed: it carries no commands
    from a ground station, it is bound to loopback, and a HEARTBEAT only takes over a silent one.

Malformed, wrong-CRC and unknown datagrams are counted (:attr:`SitlBridge.counters`) and
dropped. Encoding and decoding of the per-step messages use a fast path that produces the
same bytes as pymavlink's ``pack()`` (tested); everything else goes through pymavlink.
"""
from __future__ import annotations

import binascii
import gc
import logging
import math
import os
import select
import socket
import struct
import time
from dataclasses import dataclass, fields
import numpy as np

from . import frames
from . import hilframe
from . import layout as ly
from .flightclock import FlightClock
from .params import GustParams
from qball_common.truthlog import DEFAULT_MAX_MB, TruthLogWriter
from .simulation import SimulationError, Simulator

# pymavlink's global switch: only mavutil reads it, and this module imports the MAVLink 2
# dialect directly; set it anyway so that any mavutil use in this process agrees.
os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from qball_common.signing import SigningConfig, enable_signing  # noqa: E402

log = logging.getLogger(__name__)

HIL_BASE_PORT = 4560
SIM_BASE_PORT = 14560
SIM_COMPONENT_ID = mavlink.MAV_COMP_ID_USER1
GUST_COMMAND = mavlink.MAV_CMD_USER_1  # 31010
#: param6 of the gust command: what param5 counts
GUST_FROM_NOW = 0  # sim seconds from now
GUST_FLIGHT_TIME = 1  # flight time since arming (waits for the arming while disarmed)
FIELDS_UPDATED = 0x7 | 0x38 | 0x1C0 | 0x1A00  # accel, gyro, mag, abs pressure + alt + temp
PAYLOAD_DEBUG_NAME = b"PAYLOAD"
G0_M_S2 = 9.80665  # the "G" of MAVLink's mG unit
RHO0_KG_M3 = 1.225  # sea-level density for indicated airspeed

_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
_HDR = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")

try:  # the C checksum pymavlink itself uses when it is installed
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except ImportError:  # pragma: no cover - depends on the environment
    _mcrf4xx = None
_BITREV = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))


def _x25crc_portable(data) -> int:
    """MAVLink's checksum (CRC-16/MCRF4XX) with the standard library: a reflected CRC is the
    bit-reversed plain CRC (``binascii.crc_hqx``, same polynomial) of the bit-reversed bytes."""
    c = binascii.crc_hqx(bytes(data).translate(_BITREV), 0xFFFF)
    return (_BITREV[c & 0xFF] << 8) | _BITREV[c >> 8]


#: ``_x25crc(data) -> int``: the MAVLink checksum of ``data`` (pymavlink's ``x25crc(data).crc``)
_x25crc = _mcrf4xx if _mcrf4xx is not None else _x25crc_portable


# --- fast MAVLink 2 framing for the per-step messages ------------------------------------------

class _Encoder:
    """Packs one message type as unsigned MAVLink 2 frames, byte for byte what pymavlink's
    ``msg.pack(mav)`` produces; ``values`` in wire order (pymavlink's ``ordered_fieldnames``,
    arrays flattened)."""

    __slots__ = ("_payload", "_extra", "_id_lo", "_id_hi", "_sysid", "_compid")

    def __init__(self, msg_cls, sysid: int, compid: int):
        self._payload = msg_cls.unpacker.pack
        self._extra = bytes([msg_cls.crc_extra])
        self._id_lo = msg_cls.id & 0xFFFF
        self._id_hi = msg_cls.id >> 16
        self._sysid = sysid
        self._compid = compid

    def encode(self, seq: int, *values) -> bytes:
        p = self._payload(*values).rstrip(b"\x00") or b"\x00"  # MAVLink 2 trims trailing zeros
        body = _HDR.pack(253, len(p), 0, 0, seq, self._sysid, self._compid,
                         self._id_lo, self._id_hi) + p
        return body + _CRC.pack(_x25crc(body[1:] + self._extra))


_ACT = mavlink.MAVLink_hil_actuator_controls_message
_ACT_ID = _ACT.id
_ACT_SIZE = _ACT.unpacker.size
_ACT_UNPACK = _ACT.unpacker.unpack
_ACT_EXTRA = bytes([_ACT.crc_extra])


def _frames_of(data: bytes):
    """Split a datagram into MAVLink frames. Returns (frames, malformed) where malformed is
    True when bytes were left that are not a complete frame."""
    out = []
    i, n = 0, len(data)
    while i < n:
        magic = data[i]
        if magic == 253:
            if n - i < 12:
                return out, True
            if data[i + 2] & ~mavlink.MAVLINK_IFLAG_SIGNED:
                return out, True
            size = 12 + data[i + 1] + (13 if data[i + 2] & mavlink.MAVLINK_IFLAG_SIGNED else 0)
        elif magic == 254:
            if n - i < 8:
                return out, True
            size = 8 + data[i + 1]
        else:
            return out, True
        if i + size > n:
            return out, True
        out.append(data[i:i + size])
        i += size
    return out, False


# --- latency ----------------------------------------------------------------------------------

class LatencyRecord:
    """Histogram of wall-clock latencies: 1 us bins up to ``max_s`` (constant memory however
    long the flight), a count of the ones above, and the exact maximum."""

    __slots__ = ("counts", "n", "over", "max_s", "sum_s", "_bins")

    def __init__(self, max_s: float = 0.02):
        self._bins = int(round(max_s * 1e6))
        self.counts = [0] * self._bins
        self.n = 0
        self.over = 0
        self.max_s = 0.0
        self.sum_s = 0.0

    def add(self, dt_s: float) -> None:
        k = int(dt_s * 1e6)
        if k < self._bins:
            self.counts[k if k > 0 else 0] += 1
        else:
            self.over += 1
        self.n += 1
        self.sum_s += dt_s
        if dt_s > self.max_s:
            self.max_s = dt_s

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile in s (upper edge of its 1 us bin; ``inf`` when it lies above
        the histogram's range, ``nan`` when empty)."""
        if self.n == 0:
            return math.nan
        rank = max(1, math.ceil(q / 100.0 * self.n))
        seen = 0
        for k, c in enumerate(self.counts):
            seen += c
            if seen >= rank:
                return (k + 1) * 1e-6
        return math.inf

    def summary(self) -> dict[str, float]:
        """n, mean, p50, p90, p99, p99.9 and max, in s (n a count)."""
        out: dict[str, float] = {"n": self.n,
                                 "mean": self.sum_s / self.n if self.n else math.nan}
        for q in (50.0, 90.0, 99.0, 99.9):
            out[f"p{q:g}"] = self.percentile(q)
        out["max"] = self.max_s if self.n else math.nan
        return out

    def describe(self) -> str:
        d = self.summary()
        parts = [f"n={d['n']}"] + [
            f"{k}={v * 1e6:.0f}us" if math.isfinite(v) or math.isnan(v) else f"{k}=>{self._bins}us"
            for k, v in d.items() if k != "n"]
        return " ".join(parts)


# --- counters ------------------------------------------------------------------------------------

@dataclass(slots=True)
class LinkCounters:
    """What one endpoint received and dropped (all counts since start)."""
    datagrams: int = 0
    messages: int = 0  # well-formed MAVLink messages decoded
    malformed: int = 0  # datagrams (or their tails) that are not MAVLink framing
    bad_crc: int = 0
    unknown_msgid: int = 0
    foreign: int = 0  # valid messages from an address that is not the autopilot (HIL link)
    stale: int = 0  # actuator answers that do not match the outstanding frame
    bad_controls: int = 0  # actuator answers with non-finite controls
    unauthenticated: int = 0  # unsigned, badly signed or replayed messages (signing on)
    wrong_target: int = 0  # messages addressed to another system (sim-control)
    resends: int = 0  # frames sent again after a timeout
    tx_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @property
    def dropped(self) -> int:
        return self.malformed + self.bad_crc + self.unknown_msgid + self.unauthenticated


# --- sim-control parameters ------------------------------------------------------------------

@dataclass(frozen=True)
class SimParam:
    """One SIM_* parameter of the sim-control endpoint (sent as MAV_PARAM_TYPE_REAL32)."""
    name: str
    unit: str
    min: float
    max: float
    doc: str


SIM_PARAMS: tuple[SimParam, ...] = (
    SimParam("SIM_WIND_SPD", "m/s", 0.0, 40.0, "mean wind speed (ArduPilot SIM_WIND_SPD)"),
    SimParam("SIM_WIND_DIR", "deg", 0.0, 360.0,
             "compass direction the mean wind comes FROM, 0 = from north (ArduPilot)"),
    SimParam("SIM_WIND_TURB", "", 0.0, 10.0,
             "turbulence intensity scale, 1 = MIL-F-8785C with W20 = mean speed"),
    SimParam("SIM_WIND_T0", "s", 0.0, 1.0e6,
             "flight time (since arming) at which the mean wind starts; calm before"),
    SimParam("SIM_GUST_PEAK", "m/s", 0.0, 40.0, "peak speed of the next gust"),
    SimParam("SIM_GUST_DIR", "deg", 0.0, 360.0, "compass direction the next gust comes FROM"),
    SimParam("SIM_GUST_RISE", "s", 0.01, 60.0, "1-cos rise time of the next gust"),
    SimParam("SIM_GUST_HOLD", "s", 0.0, 600.0, "time the next gust holds its peak"),
    SimParam("SIM_GUST_NOW", "", 0.0, 1.0, "set to 1: start a gust with SIM_GUST_* now (reads 0)"),
    SimParam("SIM_HOLD", "", 0.0, 1.0,
             "reads 1 while the clock is held (sim time frozen); set 0 to release, 1 to hold"),
    SimParam("SIM_HOLD_AT", "s", -1.0, 1.0e6,
             "hold the clock when sim time reaches this (-1: no hold pending)"),
    SimParam("SIM_HOLD_DISARM", "", 0.0, 1.0,
             "1: hold the clock when the vehicle disarms after a flight"),
    SimParam("SIM_MOCAP_DROP", "", 0.0, 1.0,
             "1: the motion-capture system loses the vehicle (no ATT_POS_MOCAP / payload "
             "DEBUG_VECT is sent) until set to 0; for failsafe tests"),
)
_PARAM_INDEX = {p.name: i for i, p in enumerate(SIM_PARAMS)}


def _f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", v))[0]


class SimControl:
    """The sim-control logic: SIM_* parameters and the gust command, applied to a simulator.
    No sockets: :class:`SitlBridge` feeds it decoded messages and sends what it returns."""

    def __init__(self, sim: Simulator):
        self.sim = sim
        self.clock = FlightClock(sim)  # arming, flight time, wind onset, gusts, clock hold
        g = sim.cfg.wind.gusts[0] if sim.cfg.wind.gusts else GustParams()
        self._gust = {"SIM_GUST_PEAK": g.peak_m_s,
                      "SIM_GUST_DIR": frames.compass_from_deg_from_direction_to(g.direction_to_deg),
                      "SIM_GUST_RISE": g.rise_s, "SIM_GUST_HOLD": g.hold_s}
        self._gust_now_until_s = -1.0
        self.mocap_drop = False  # SIM_MOCAP_DROP: motion-capture samples are not delivered

    def get(self, name: str) -> float:
        w = self.sim.wind_settings
        if name == "SIM_WIND_SPD":
            return w["mean_speed_m_s"]
        if name == "SIM_WIND_DIR":
            return frames.compass_from_deg_from_direction_to(w["direction_to_deg"])
        if name == "SIM_WIND_TURB":
            return w["turbulence_scale"]
        if name == "SIM_WIND_T0":
            return self.clock.wind_onset_flight_s
        if name == "SIM_HOLD":
            return 1.0 if self.clock.held else 0.0
        if name == "SIM_HOLD_AT":
            return -1.0 if self.clock.hold_at_s is None else self.clock.hold_at_s
        if name == "SIM_HOLD_DISARM":
            return 1.0 if self.clock.hold_on_disarm else 0.0
        if name == "SIM_GUST_NOW":
            # reads 1 while the gust it started blows, so a client that re-sends the set
            # (MAVProxy does until the echo matches) neither retries nor starts more gusts
            return 1.0 if self.sim.t_s < self._gust_now_until_s else 0.0
        if name == "SIM_MOCAP_DROP":
            return 1.0 if self.mocap_drop else 0.0
        return self._gust[name]

    def set(self, name: str, value: float) -> tuple[bool, str]:
        """Apply a parameter; returns (accepted, reason). The caller answers with
        :meth:`get` (the new value, or the old one when rejected)."""
        p = SIM_PARAMS[_PARAM_INDEX[name]]
        if not math.isfinite(value) or not p.min <= value <= p.max:
            return False, f"{name} must be in [{p.min:g}, {p.max:g}] {p.unit}, got {value!r}"
        try:
            if name == "SIM_WIND_SPD":
                self.sim.set_wind(mean_speed_m_s=value)
            elif name == "SIM_WIND_DIR":
                self.sim.set_wind(direction_to_deg=frames.direction_to_deg_from_compass_from(value))
            elif name == "SIM_WIND_TURB":
                self.sim.set_wind(turbulence_scale=value)
            elif name == "SIM_WIND_T0":
                self.clock.set_wind_onset(value)
            elif name in ("SIM_MOCAP_DROP", "SIM_HOLD", "SIM_HOLD_DISARM"):
                if value not in (0.0, 1.0):
                    return False, f"{name} takes 0 or 1, got {value!r}"
                on = value == 1.0
                if name == "SIM_MOCAP_DROP":
                    self.mocap_drop = on
                elif name == "SIM_HOLD_DISARM":
                    self.clock.hold_on_disarm = on
                elif on:
                    self.clock.held = True
                else:
                    self.clock.release()
            elif name == "SIM_HOLD_AT":
                if value < 0.0 and value != -1.0:
                    return False, f"SIM_HOLD_AT takes a sim time >= 0 s or -1 (none), got {value!r}"
                self.clock.hold_at_s = None if value < 0.0 else value
            elif name == "SIM_GUST_NOW":
                if value not in (0.0, 1.0):
                    return False, f"SIM_GUST_NOW takes 0 or 1, got {value!r}"
                if value == 0.0:
                    self._gust_now_until_s = -1.0  # release the latch (the gust blows on)
                elif self.sim.t_s >= self._gust_now_until_s:
                    g = self._gust
                    self.gust(g["SIM_GUST_PEAK"], g["SIM_GUST_DIR"], g["SIM_GUST_RISE"],
                              g["SIM_GUST_HOLD"], 0.0)
                    self._gust_now_until_s = (self.sim.t_s + 2.0 * g["SIM_GUST_RISE"]
                                              + g["SIM_GUST_HOLD"])
            else:
                self._gust[name] = value
        except ValueError as exc:
            return False, str(exc)
        return True, ""

    def gust(self, peak_m_s: float, compass_from_deg: float, rise_s: float, hold_s: float,
             at_s: float, reference: int = GUST_FROM_NOW) -> float | None:
        """A 1-cos gust at ``at_s``: sim seconds from now (``reference`` GUST_FROM_NOW) or
        flight time since arming (GUST_FLIGHT_TIME; waits for the next arming while disarmed).
        Returns its sim start time, or None while it waits for an arming. Raises ValueError on
        invalid arguments (NaN, negative, direction outside [-360, 360], rise 0, a flight time
        already past)."""
        for name, v in (("peak", peak_m_s), ("direction", compass_from_deg), ("rise", rise_s),
                        ("hold", hold_s), ("time", at_s)):
            if not math.isfinite(v):
                raise ValueError(f"gust {name} must be finite, got {v!r}")
        if peak_m_s < 0 or rise_s <= 0 or hold_s < 0 or at_s < 0 or peak_m_s > 40.0:
            raise ValueError(f"gust needs 0 <= peak <= 40 m/s, rise > 0, hold >= 0, time >= 0; "
                             f"got {peak_m_s}, {rise_s}, {hold_s}, {at_s}")
        if not -360.0 <= compass_from_deg <= 360.0:
            raise ValueError(f"gust direction must be in [-360, 360] deg, got {compass_from_deg}")
        shape = {"peak_m_s": float(peak_m_s), "rise_s": float(rise_s), "hold_s": float(hold_s),
                 "direction_to_deg": frames.direction_to_deg_from_compass_from(compass_from_deg)}
        if reference == GUST_FLIGHT_TIME:
            return self.clock.gust_at_flight_time(at_s, **shape)
        if reference != GUST_FROM_NOW:
            raise ValueError(f"gust time reference must be {GUST_FROM_NOW} (from now) or "
                             f"{GUST_FLIGHT_TIME} (flight time), got {reference!r}")
        return self.clock.gust_in(at_s, **shape)


# --- the bridge --------------------------------------------------------------------------------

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
    origin: frames.GeoOrigin | None = None  # None: DEFAULT_ORIGIN at the configured ground altitude
    truth_log_path: str | None = None  # binary truth log, one row per HIL step (qball_common.truthlog)
    truth_log_max_bytes: int | None = int(DEFAULT_MAX_MB * 1e6)  # it stops there; None: no limit
    stop_at_s: float | None = None  # stop (exit code 0) once sim time reaches this
    hold_at_s: float | None = None  # hold the clock when sim time reaches this (SIM_HOLD_AT)
    hold_on_disarm: bool = False  # hold the clock when the vehicle disarms (SIM_HOLD_DISARM)
    signing: SigningConfig | None = None  # MAVLink 2 signing of the sim-control endpoint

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
        if not (math.isfinite(self.hil_rate_hz) and 0 < self.hil_rate_hz <= physics_rate_hz):
            raise ValueError(f"hil_rate_hz must be in (0, {physics_rate_hz:g}], "
                             f"got {self.hil_rate_hz}")
        n = physics_rate_hz / self.hil_rate_hz
        if abs(n - round(n)) > 1e-9:
            raise ValueError(f"hil_rate_hz = {self.hil_rate_hz:g} must divide the physics rate "
                             f"{physics_rate_hz:g} Hz (e.g. 250, 200, 500)")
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
        self._state_every = (1 if cfg.state_rate_hz is None
                             else max(1, int(round(cfg.hil_rate_hz / cfg.state_rate_hz))))
        self._resend_s = (max(0.02, 5.0 / cfg.hil_rate_hz) if cfg.resend_timeout_s is None
                          else cfg.resend_timeout_s)
        origin = cfg.origin or frames.GeoOrigin(frames.DEFAULT_ORIGIN.lat_deg,
                                                frames.DEFAULT_ORIGIN.lon_deg,
                                                sim.cfg.environment.ground_altitude_amsl_m)
        self.origin = origin
        self._geo = frames.LocalGeodetic(origin)
        self._ias_scale = math.sqrt(sim.cfg.environment.air_density_kg_m3 / RHO0_KG_M3)
        s = sim.cfg.sensors
        cov = [0.0] * 21
        for k, var in zip((0, 6, 11, 15, 18, 20), (s.mocap_pos_noise_m ** 2,) * 3
                          + (s.mocap_att_noise_rad ** 2,) * 3, strict=True):
            cov[k] = var
        self._mocap_cov = tuple(cov)

        sysid = cfg.sysid
        self._enc_sensor = _Encoder(mavlink.MAVLink_hil_sensor_message, sysid, SIM_COMPONENT_ID)
        self._enc_state = _Encoder(mavlink.MAVLink_hil_state_quaternion_message, sysid,
                                   SIM_COMPONENT_ID)
        self._enc_mocap = _Encoder(mavlink.MAVLink_att_pos_mocap_message, sysid, SIM_COMPONENT_ID)
        self._enc_debug = _Encoder(mavlink.MAVLink_debug_vect_message, sysid, SIM_COMPONENT_ID)
        # the compiled frame encoder (sitl.hilframe): its tables hold the constants and the
        # frame state that it and the Python reference encoder both advance (sequence number,
        # HIL_STATE_QUATERNION countdown, time of the last mocap sample sent)
        frame_msgs = (mavlink.MAVLink_hil_state_quaternion_message,
                      mavlink.MAVLink_att_pos_mocap_message, mavlink.MAVLink_debug_vect_message,
                      mavlink.MAVLink_hil_sensor_message)
        self._frame_f, self._frame_i = hilframe.frame_tables(
            sysid=sysid, compid=SIM_COMPONENT_ID, state_every=self._state_every, geo=self._geo,
            ias_scale=self._ias_scale, mg_per_m_s2=1000.0 / G0_M_S2, mocap_cov=self._mocap_cov,
            fields_updated=FIELDS_UPDATED, debug_name=PAYLOAD_DEBUG_NAME,
            msg_ids=[m.id for m in frame_msgs], crc_extras=[m.crc_extra for m in frame_msgs])
        self._frame_buf = np.zeros(hilframe.FRAME_BYTES, dtype=np.uint8)
        # pymavlink's payload layouts are the ones the kernel writes (else: the Python encoder)
        self._frame_compiled = tuple(m.unpacker.format for m in frame_msgs) == hilframe.FORMATS
        self._mav_hil = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=SIM_COMPONENT_ID)
        self._mav_sim = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=SIM_COMPONENT_ID)
        self._mav_hil.robust_parsing = True
        self._mav_sim.robust_parsing = True
        self.signing_counters = (enable_signing(self._mav_sim, cfg.signing)
                                 if cfg.signing is not None else None)

        self._hil = self._open(cfg.hil_address, "HIL")
        try:
            self._ctl = self._open(cfg.sim_address, "sim-control")
        except OSError:
            self._hil.close()
            raise
        self._rlist = [self._hil, self._ctl]

        self._stop = False
        self._peer: tuple[str, int] | None = None
        self._peer_rx_wall = 0.0
        self._lost = False
        self._resend_now = False
        self._warned: set = set()
        self._u = np.zeros(4)
        self._outstanding_us: int | None = None
        self._frame = b""  # the current frame: every message of it, one datagram
        self._frame_us = 0
        self._sim_peers: dict[tuple[str, int], float] = {}
        self._next_heartbeat = 0.0
        self._steps = 0
        self._truth_log = (TruthLogWriter(cfg.truth_log_path, cfg.truth_log_max_bytes)
                           if cfg.truth_log_path else None)
        self._truth_pending = False  # a truth row of the last step not written yet
        self.latency = LatencyRecord()
        self._lockstep_flag_warned = False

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
            if self._truth_pending:
                self._write_truth()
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
        # compile (or load from the cache) the step kernel on a scratch copy now, so that the
        # first lockstep answer is not held up by the JIT
        Simulator(self.sim.cfg).step_and_read(np.zeros(4), self._n_physics)
        # the start-up objects (imports, compiled kernels) live as long as the process: keep the
        # collector from scanning them again while serving (a full pass takes tens of ms)
        gc.freeze()
        log.info("HIL link on %s:%d (waiting for the autopilot's HEARTBEAT), sim-control on "
                 "%s:%d (system %d, component %d); %g Hz HIL, speed %s",
                 *self.hil_address, *self.sim_address, self.cfg.sysid, SIM_COMPONENT_ID,
                 self.cfg.hil_rate_hz,
                 "max" if math.isinf(self.cfg.speed) else f"{self.cfg.speed:g}")
        self._build_frame(self.sim.read_sensor_array().tolist())
        speed = self.cfg.speed
        clock = self.clock
        paced = not math.isinf(speed)
        wall0 = sim0 = 0.0
        anchored = False
        code = 0
        stream_wall0 = None  # wall clock and sim time of the first frame sent
        stream_sim0 = 0.0
        steps0 = 0
        try:
            while not self._stop:
                if self._peer is None:
                    self._poll(0.05)
                    anchored = False
                    continue
                if clock.held or (clock.hold_at_s is not None
                                  and clock.hold_due(self.sim.t_s)):
                    self._serve_held()  # until released or stopped; sim time stands still
                    anchored = False
                    continue
                if paced:
                    t = self._frame_us * 1e-6
                    now = time.monotonic()
                    if not anchored or now - (wall0 + (t - sim0) / speed) > 0.2:
                        wall0, sim0, anchored = now, t, True  # start, or fell behind: re-anchor
                    target = wall0 + (t - sim0) / speed
                    while now < target and not self._stop:
                        self._poll(min(target - now, 0.05))
                        now = time.monotonic()
                    if self._stop:
                        break
                sent = time.perf_counter()
                if stream_wall0 is None:
                    stream_wall0, stream_sim0, steps0 = sent, self.sim.t_s, self._steps
                self._send_frame()
                if self._truth_pending:  # while the autopilot computes its answer
                    self._write_truth()
                if not self._await_answer():
                    break
                self.latency.add(time.perf_counter() - sent)
                self._step()
        except SimulationError as exc:
            log.error("simulation stopped: %s", exc)
            code = 1
        stream_end = time.perf_counter()
        if self._truth_pending:
            self._write_truth()
        log.info("stopped after %d HIL steps (t = %.3f s); HIL link %s; sim-control %s",
                 self._steps, self.sim.t_s, _fmt_counters(self.hil_counters),
                 _fmt_counters(self.sim_counters))
        if self.signing_counters is not None:
            log.info("sim-control signing: %s", " ".join(
                f"{k}={v}" for k, v in self.signing_counters.as_dict().items()))
        log.info("HIL latency (wall time from sending a frame to its answer): %s",
                 self.latency.describe())
        if stream_wall0 is not None:
            wall = stream_end - stream_wall0
            sim_s = self.sim.t_s - stream_sim0
            log.info("HIL stream: %d steps, %.3f s of sim time in %.3f s of wall time since "
                     "the first frame (x%.2f real time)", self._steps - steps0, sim_s, wall,
                     sim_s / wall if wall > 0 else math.inf)
        return code

    def _serve_held(self) -> None:
        """While the clock is held: serve both endpoints, and tell the autopilot every 0.1 s
        that the link is alive (HEARTBEAT, MAV_STATE_STANDBY) so that it does not report the
        simulator lost."""
        log.info("t=%.3f s: clock held; set SIM_HOLD 0 to release", self._frame_us * 1e-6)
        hb = self._heartbeat_msg(mavlink.MAV_STATE_STANDBY).pack(self._mav_hil)
        next_hb = 0.0
        while self.clock.held and not self._stop:
            now = time.monotonic()
            if now >= next_hb and self._peer is not None:
                next_hb = now + 0.1
                try:
                    self._hil.sendto(hb, self._peer)
                except OSError:
                    self.hil_counters.tx_errors += 1
            self._poll(0.05)
        # the autopilot had nothing to answer while held: its silence does not count as lost
        self._peer_rx_wall = max(self._peer_rx_wall, time.monotonic())

    def _send_frame(self) -> None:
        try:
            self._hil.sendto(self._frame, self._peer)
        except OSError:
            self.hil_counters.tx_errors += 1
        self._outstanding_us = self._frame_us
        self._resend_now = False

    def _await_answer(self) -> bool:
        """Wait for the answer to the outstanding frame (re-sending it on timeouts). Returns
        False when stopped."""
        now = time.monotonic()
        next_resend = now + self._resend_s
        waited_warn = now + self.cfg.link_lost_timeout_s
        while not self._stop:
            timeout = next_resend - now
            if timeout > 0.05:
                timeout = 0.05
            elif timeout < 0.0:
                timeout = 0.0
            if self._poll(timeout):
                return True
            now = time.monotonic()
            if self._resend_now:
                self._resend_now = False
                next_resend = now  # restored / new autopilot: send the frame at once
                waited_warn = now + self.cfg.link_lost_timeout_s
            if not self._lost and now - self._peer_rx_wall >= self.cfg.link_lost_timeout_s:
                self._lost = True
                log.warning("HIL link lost: no packet from the autopilot at %s:%d for %.1f s; "
                            "sim time frozen at %.3f s, waiting", *self._peer,
                            now - self._peer_rx_wall, self._frame_us * 1e-6)
            elif not self._lost and now >= waited_warn:
                waited_warn = math.inf
                log.warning("the autopilot at %s:%d talks but has not answered HIL_SENSOR "
                            "time_usec=%d for %.1f s (is it in lockstep and echoing time_usec?)",
                            *self._peer, self._frame_us, self.cfg.link_lost_timeout_s)
            if now >= next_resend:
                self._send_frame()
                self.hil_counters.resends += 1
                next_resend = now + (self.cfg.lost_resend_s if self._lost else self._resend_s)
        return False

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
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:  # e.g. ICMP port unreachable reported on some platforms
                continue
            if sock is self._hil:
                answered = self._on_hil(data, addr) or answered
            else:
                self._on_sim(data, addr)
        now = time.monotonic()
        if now >= self._next_heartbeat:
            self._heartbeat(now)
        if self.bus is not None:
            self.bus.apply_pending(self.sim, self.clock)  # also while sim time is frozen
        return answered

    def _step(self) -> None:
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
        self._build_frame(s)

    def _write_truth(self) -> None:
        self._truth_pending = False
        self._truth_log.write(self.sim.X, self.sim.aux, self._u)

    # --- outgoing frame ----------------------------------------------------------------------
    def _build_frame(self, s) -> None:
        """The frame of the sensor array ``s`` (``sim.sensor_array``, or a list of its values)
        and the state of ``sim`` into ``self._frame``: one call of the compiled encoder
        (:func:`sitl.hilframe.encode_frame`), the bytes of :meth:`_build_frame_reference`."""
        if self.control.mocap_drop:  # the sample "was sent": nothing new for the frame
            self._frame_f[hilframe.FF_LAST_MOCAP_T] = s[ly.S_MOC_T]
        if self._frame_compiled:
            if type(s) is not np.ndarray:
                s = np.asarray(s, dtype=np.float64)
            n, t_us = hilframe.encode_frame(self.sim.X, self.sim.aux, s, self._frame_f,
                                            self._frame_i, self._frame_buf)
            if n >= 0:
                self._frame = self._frame_buf[:n].tobytes()
                self._frame_us = t_us
                return
        # a value the kernel does not pack (non-finite, out of range): Python decides
        self._build_frame_reference(s.tolist() if type(s) is np.ndarray else list(s))

    def _build_frame_reference(self, s: list) -> None:
        """:meth:`_build_frame` in Python with :class:`_Encoder` (the reference of the compiled
        encoder, and its fallback); ``s`` the sensor array as a list. Advances the same frame
        state (``_frame_i``, ``_frame_f``)."""
        fi, ff = self._frame_i, self._frame_f
        t_us = int(round(s[ly.S_T] * 1e6))
        frame = []
        seq = int(fi[hilframe.FI_SEQ])
        fi[hilframe.FI_COUNTDOWN] -= 1
        if fi[hilframe.FI_COUNTDOWN] <= 0:
            fi[hilframe.FI_COUNTDOWN] = self._state_every
            frame.append(self._encode_state(seq, t_us))
            seq = (seq + 1) & 0xFF
        mt = s[ly.S_MOC_T]
        if mt >= 0.0 and mt != ff[hilframe.FF_LAST_MOCAP_T]:
            ff[hilframe.FF_LAST_MOCAP_T] = mt
            m_us = int(round(mt * 1e6))
            q = frames.quat_enu_flu_to_ned_frd(s[ly.S_MOC_QUAT:ly.S_MOC_QUAT + 4])
            p = frames.enu_to_ned(s[ly.S_MOC_POS:ly.S_MOC_POS + 3])
            frame.append(self._enc_mocap.encode(seq, m_us, q[0], q[1], q[2], q[3],
                                                p[0], p[1], p[2], *self._mocap_cov))
            seq = (seq + 1) & 0xFF
            d = frames.enu_to_ned((s[ly.S_PAY_POS] - s[ly.S_MOC_POS],
                                   s[ly.S_PAY_POS + 1] - s[ly.S_MOC_POS + 1],
                                   s[ly.S_PAY_POS + 2] - s[ly.S_MOC_POS + 2]))
            frame.append(self._enc_debug.encode(seq, m_us, d[0], d[1], d[2], PAYLOAD_DEBUG_NAME))
            seq = (seq + 1) & 0xFF
        a = frames.flu_to_frd(s[ly.S_ACC:ly.S_ACC + 3])
        g = frames.flu_to_frd(s[ly.S_GYRO:ly.S_GYRO + 3])
        m = frames.flu_to_frd(s[ly.S_MAG:ly.S_MAG + 3])
        frame.append(self._enc_sensor.encode(
            seq, t_us, a[0], a[1], a[2], g[0], g[1], g[2], m[0], m[1], m[2],
            s[ly.S_PRESS], 0.0, s[ly.S_BARO_ALT], s[ly.S_TEMP], FIELDS_UPDATED, 0))
        fi[hilframe.FI_SEQ] = (seq + 1) & 0xFF
        self._frame = b"".join(frame)
        self._frame_us = t_us

    def _encode_state(self, seq: int, t_us: int) -> bytes:
        X = self.sim.X.tolist()
        aux = self.sim.aux.tolist()
        q_enu = X[ly.X_QUAT:ly.X_QUAT + 4]
        q = frames.quat_enu_flu_to_ned_frd(q_enu)
        w = frames.flu_to_frd(X[ly.X_OMEGA:ly.X_OMEGA + 3])
        lat, lon, alt = self._geo.enu_to_geodetic(X[0], X[1], X[2])
        v = frames.enu_to_ned(X[ly.X_VEL:ly.X_VEL + 3])
        ax = X[3] - aux[ly.A_WIND]
        ay = X[4] - aux[ly.A_WIND + 1]
        az = X[5] - aux[ly.A_WIND + 2]
        tas = math.sqrt(ax * ax + ay * ay + az * az) * 100.0
        acc = frames.flu_to_frd(frames.rotate_world_to_body(q_enu, aux[ly.A_ACCEL:ly.A_ACCEL + 3]))
        k = 1000.0 / G0_M_S2
        # int16 fields: cm/s and mG saturate at +-327 m/s and +-33 g (only a diverging run)
        i16 = (round(v[0] * 100.0), round(v[1] * 100.0), round(v[2] * 100.0),
               round(acc[0] * k), round(acc[1] * k), round(acc[2] * k))
        if not (-32767 <= min(i16) and max(i16) <= 32767):
            i16 = tuple(-32767 if x < -32767 else (32767 if x > 32767 else x) for x in i16)
        tas_cm = round(tas) if tas < 65535.0 else 65535
        ias_cm = round(tas * self._ias_scale) if tas * self._ias_scale < 65535.0 else 65535
        return self._enc_state.encode(
            seq, t_us, q[0], q[1], q[2], q[3], w[0], w[1], w[2],
            round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0),
            i16[0], i16[1], i16[2], ias_cm, tas_cm, i16[3], i16[4], i16[5])

    # --- HIL link input ----------------------------------------------------------------------
    def _on_hil(self, data: bytes, addr) -> bool:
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
            return self._on_peer_packet() or self._on_actuators(v[0], v[2:6], v[18], v[1])
        answered = False
        for msg in self._decode(self._mav_hil, data, c):
            answered = self._on_hil_message(msg, addr) or answered
        return answered

    def _on_peer_packet(self) -> bool:
        """Bookkeeping for any valid packet from the autopilot. Always False."""
        self._peer_rx_wall = time.monotonic()
        if self._lost:
            self._lost = False
            self._resend_now = True
            log.info("HIL link restored: autopilot at %s:%d; resuming at t = %.3f s",
                     *self._peer, self._frame_us * 1e-6)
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
                     msg.get_srcSystem(), *addr, self._frame_us * 1e-6)
        else:
            log.info("HIL link restored: new autopilot (system %d) at %s:%d continues the "
                     "flight at t = %.3f s", msg.get_srcSystem(), *addr, self._frame_us * 1e-6)
        return False

    def _on_actuators(self, time_usec: int, controls, mode: int, flags: int) -> bool:
        if time_usec != self._outstanding_us:
            self.hil_counters.stale += 1
            return False
        u = self._u
        armed = bool(mode & _ARMED)
        if armed is not self.clock.armed:  # the flight clock starts (or ends) here
            self.clock.set_armed(armed, self.sim.t_s)  # the frame's time
        if armed:
            c0, c1, c2, c3 = controls
            if not (math.isfinite(c0) and math.isfinite(c1) and math.isfinite(c2)
                    and math.isfinite(c3)):
                self.hil_counters.bad_controls += 1
                if "nonfinite" not in self._warned:
                    self._warned.add("nonfinite")
                    log.warning("dropping HIL_ACTUATOR_CONTROLS with non-finite controls %s",
                                list(controls))
                return False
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

    # --- decoding (both endpoints) ------------------------------------------------------------
    @staticmethod
    def _decode(mav, data: bytes, c: LinkCounters) -> list:
        frames_, malformed = _frames_of(data)
        if malformed:
            c.malformed += 1
        out = []
        for f in frames_:
            try:
                msg = mav.decode(bytearray(f))
            except mavlink.MAVError as exc:
                reason = str(exc)
                if "CRC" in reason:
                    c.bad_crc += 1
                elif "signature" in reason:
                    c.unauthenticated += 1
                else:
                    c.malformed += 1
                continue
            except Exception:  # pymavlink may raise others on odd payloads
                c.malformed += 1
                continue
            if msg.get_msgId() < 0:  # MAVLink_unknown / bad data
                c.unknown_msgid += 1
                continue
            c.messages += 1
            out.append(msg)
        return out

    # --- sim-control endpoint ----------------------------------------------------------------
    def _on_sim(self, data: bytes, addr) -> None:
        c = self.sim_counters
        c.datagrams += 1
        msgs = self._decode(self._mav_sim, data, c)
        if not msgs:
            return
        now = time.monotonic()
        if addr not in self._sim_peers:
            log.info("sim-control: new peer %s:%d", *addr)
            if len(self._sim_peers) >= 16:  # bounded: forget the longest-silent peer
                del self._sim_peers[min(self._sim_peers, key=self._sim_peers.get)]
            self._sim_peers[addr] = now
            self._heartbeat_to(addr)
        self._sim_peers[addr] = now
        for msg in msgs:
            self._handle_sim_message(msg, addr)

    def _targets_me(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if ts in (0, self.cfg.sysid) and tc in (0, SIM_COMPONENT_ID):
            return True
        self.sim_counters.wrong_target += 1
        return False

    def _handle_sim_message(self, msg, addr) -> None:
        mid = msg.get_msgId()
        M = mavlink
        if mid == M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            if self._targets_me(msg):
                for i in range(len(SIM_PARAMS)):
                    self._send_param(i, addr)
        elif mid == M.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            if self._targets_me(msg):
                idx = msg.param_index
                if idx < 0:
                    idx = _PARAM_INDEX.get(msg.param_id, -1)
                if 0 <= idx < len(SIM_PARAMS):
                    self._send_param(idx, addr)
                else:
                    log.warning("sim-control: PARAM_REQUEST_READ of unknown %r/%d from %s:%d",
                                msg.param_id, msg.param_index, *addr)
        elif mid == M.MAVLINK_MSG_ID_PARAM_SET:
            if self._targets_me(msg):
                self._param_set(msg, addr)
        elif mid in (M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_COMMAND_INT):
            if self._targets_me(msg):
                self._command(msg, addr)
        elif mid == M.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL:
            if self._targets_me(msg):
                self._ftp_nak(msg, addr)

    def _param_set(self, msg, addr) -> None:
        name = msg.param_id
        idx = _PARAM_INDEX.get(name)
        if idx is None:
            log.warning("sim-control: PARAM_SET of unknown parameter %r from %s:%d ignored",
                        name, *addr)
            return
        ok, reason = self.control.set(name, float(msg.param_value))
        if ok:
            log.info("sim-control: %s = %g (from %s:%d)", name, self.control.get(name), *addr)
        else:
            log.warning("sim-control: PARAM_SET rejected: %s", reason)
        for peer in list(self._sim_peers):  # PARAM_VALUE goes to everyone, as autopilots do
            self._send_param(idx, peer)

    def _command(self, msg, addr) -> None:
        M = mavlink
        result = M.MAV_RESULT_UNSUPPORTED
        if msg.get_msgId() == M.MAVLINK_MSG_ID_COMMAND_LONG and msg.command == GUST_COMMAND:
            ref = msg.param6
            try:
                if not (math.isfinite(ref) and ref in (GUST_FROM_NOW, GUST_FLIGHT_TIME)):
                    raise ValueError(f"gust param6 (time reference) must be {GUST_FROM_NOW} "
                                     f"(from now) or {GUST_FLIGHT_TIME} (flight time), got {ref!r}")
                start = self.control.gust(msg.param1, msg.param2, msg.param3, msg.param4,
                                          msg.param5, int(ref))
                result = M.MAV_RESULT_ACCEPTED
                log.info("sim-control: gust %.2f m/s from %.0f deg (rise %.2f s, hold %.2f s) "
                         "%s", msg.param1, msg.param2, msg.param3, msg.param4,
                         f"at t = {start:.3f} s" if start is not None else
                         f"at flight time {msg.param5:g} s of the next flight")
            except ValueError as exc:
                result = M.MAV_RESULT_DENIED
                log.warning("sim-control: gust command denied: %s", exc)
        ack = M.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(),
                                            msg.get_srcComponent())
        self._sim_send(ack, (addr,))

    def _ftp_nak(self, msg, addr) -> None:
        req = bytes(msg.payload)
        seq = req[0] | (req[1] << 8)
        out = bytearray(251)
        out[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
        out[2] = req[2]  # session
        out[3] = 129  # NAK
        out[4] = 1  # size
        out[5] = req[3]  # the request's opcode
        out[12] = 10  # MAV_FTP_ERR_FILENOTFOUND
        nak = mavlink.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(),
                                                             msg.get_srcComponent(), list(out))
        self._sim_send(nak, (addr,))

    def _send_param(self, idx: int, addr) -> None:
        p = SIM_PARAMS[idx]
        pv = mavlink.MAVLink_param_value_message(
            p.name.encode(), _f32(self.control.get(p.name)), mavlink.MAV_PARAM_TYPE_REAL32,
            len(SIM_PARAMS), idx)
        self._sim_send(pv, (addr,))

    def _heartbeat(self, now: float) -> None:
        self._next_heartbeat = now + 1.0
        for addr, seen in list(self._sim_peers.items()):
            if now - seen > 60.0:
                del self._sim_peers[addr]
        if self._sim_peers:
            self._sim_send(self._heartbeat_msg(), tuple(self._sim_peers))

    def _heartbeat_to(self, addr) -> None:
        self._sim_send(self._heartbeat_msg(), (addr,))

    def _heartbeat_msg(self, state: int | None = None):
        M = mavlink
        if state is None:
            state = M.MAV_STATE_STANDBY if self.clock.held else M.MAV_STATE_ACTIVE
        return M.MAVLink_heartbeat_message(M.MAV_TYPE_GENERIC, M.MAV_AUTOPILOT_GENERIC, 0, 0,
                                           state, 3)

    def _sim_send(self, msg, addrs) -> None:
        mav = self._mav_sim
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
        for addr in addrs:
            try:
                self._ctl.sendto(buf, addr)
            except OSError:
                self.sim_counters.tx_errors += 1


def _fmt_counters(c: LinkCounters) -> str:
    return " ".join(f"{k}={v}" for k, v in c.as_dict().items())
