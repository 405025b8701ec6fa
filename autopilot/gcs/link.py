"""The autopilot's ground-station link: MAVLink 2 over UDP (the only GCS-facing MAVLink code),
composed of one part per job: :mod:`~autopilot.gcs.transport` (socket, peers, signing,
framing), :mod:`~autopilot.gcs.telemetry`, :mod:`~autopilot.gcs.commands`,
:mod:`~autopilot.gcs.parameters`, :mod:`~autopilot.gcs.missions`,
:mod:`~autopilot.gcs.ftp` and :mod:`~autopilot.gcs.offboard`; each module's doc has its rules.
This module dispatches the received messages, keeps the clocks and the GCS-loss failsafe, and
sends STATUSTEXT. Frames follow README "Conventions": the flight stack is ENU / FLU, the wire is
NED / FRD (:mod:`autopilot.gcs.wire`).

Clocks. Telemetry intervals are sim time (``update(t_s, ...)``). Wall time (``wall_now_s``, any
monotonic clock in seconds) is used only where a person or a client program is on the other
end: the HEARTBEAT is also sent when a wall second has passed (a frozen simulation still shows a
live vehicle), the parameter list is paced in wall time, and the GCS-loss failsafe compares the
wall time since the last ground-station HEARTBEAT with ``COM_GCS_TIMEOUT`` (only once a ground
station has been heard: a vehicle flown without one, e.g. ``--experiment paper``, never loses
it; ``NAV_GCS_ACT`` then says what the commander does, land by default). Because that clock is
the human's, it scales with the sim speed by itself (at 10x, 5 s of wall time are 50 s of sim
time), as PX4 learned the hard way (its PR #12010); ``speed_factor`` only reports that scale.

Identity (``identity``, ``qball-autopilot --identity``): "px4" (the default) says
MAV_AUTOPILOT_PX4 in the HEARTBEAT, so that QGC loads its PX4 plugin (mode menu, guided
actions) and MAVProxy names the modes; "generic" says MAV_AUTOPILOT_GENERIC. The custom modes
are PX4's either way. What changes with it: the HEARTBEAT's ``autopilot``, the
AUTOPILOT_VERSION ``flight_sw_version`` (:data:`~autopilot.gcs.telemetry.PX4_COMPAT_VERSION`,
or our version), the DO_SET_MODE / SET_MODE rule and NAV_TAKEOFF
(:mod:`autopilot.gcs.commands`).

Messages with a ``target_system`` other than ours and not 0 (broadcast), or a
``target_component`` other than ours and not 0, are ignored and counted
(``stats["rx_ignored"]``). SET_POSITION_TARGET_* must name our system exactly.

MAVLink 2 signing (``signing``): only validly signed, fresh messages are obeyed (commands,
modes, missions, parameters, offboard setpoints, even parameter and mission reads); the
transport drops the others. The one exception is an unsigned HEARTBEAT: it makes its sender a
telemetry peer, so an observer without the key (QGC, a logger) still sees the vehicle, but it
does not count as a ground station for the GCS-loss failsafe.
"""
from __future__ import annotations

import logging
import math
import socket
from pathlib import Path
from typing import Sequence

from qball_common.geodesy import DEFAULT_ORIGIN
from qball_common.mavwire import statustext_messages
from qball_common.ports import GCS_OUT_BASE_PORT, LOOPBACK
from qball_common.signing import SigningConfig, is_verified

from ..commander import Commander
from ..params import ParamStore
from .commands import Commands
from .ftp import Ftp
from .missions import MissionServer
from .offboard import Offboard
from .parameters import ParameterProtocol
from .telemetry import Telemetry
from .transport import Transport
from .wire import SEV_WARNING, mavlink

__all__ = ["GcsLink", "IDENTITIES"]

log = logging.getLogger(__name__)

#: the HEARTBEAT's ``autopilot`` field: "px4" (MAV_AUTOPILOT_PX4, the default: ground stations
#: load their PX4 support) or "generic" (MAV_AUTOPILOT_GENERIC)
IDENTITIES = ("px4", "generic")


class GcsLink:
    """MAVLink 2 ground-station link of one autopilot (see the module doc).

    ``commander``: the :class:`Commander`; ``params``: the :class:`ParamStore`; ``core``: the
    :class:`~autopilot.core.FlightCore` (``E`` estimate, ``D`` diagnostics, ``u`` motors).
    ``origin``: (lat_deg, lon_deg, alt_m AMSL) of the world-frame origin.
    """

    def __init__(self, commander: Commander, params: ParamStore, core, *, sysid: int = 1,
                 compid: int = 1, bind: tuple[str, int] = ("127.0.0.1", 0),
                 outputs: Sequence[tuple[str, int]] | None = None,
                 origin: tuple[float, float, float] = DEFAULT_ORIGIN.as_tuple(),
                 speed_factor: float = 1.0, tlog_path: str | Path | None = None,
                 signing: SigningConfig | None = None, identity: str = "px4"):
        if identity not in IDENTITIES:
            raise ValueError(f"identity must be one of {', '.join(IDENTITIES)}, got {identity!r}")
        if not (1 <= sysid <= 255 and 0 <= compid <= 255):
            raise ValueError(f"sysid must be in [1, 255] and compid in [0, 255], "
                             f"got {sysid}, {compid}")
        lat, lon, alt = (float(v) for v in origin)
        if not (all(math.isfinite(v) for v in (lat, lon, alt)) and abs(lat) <= 90.0
                and abs(lon) <= 180.0):
            raise ValueError(f"origin must be finite (lat in [-90, 90], lon in [-180, 180]), "
                             f"got {origin!r}")
        self.commander = commander
        self.params = params
        self.core = core
        self.sysid = sysid
        self.compid = compid
        self.origin = (lat, lon, alt)
        self.speed_factor = speed_factor
        self.identity = identity
        self.px4 = identity == "px4"
        self.stats = dict.fromkeys(("rx_datagrams", "rx_msgs", "rx_bad", "rx_ignored",
                                    "rx_unhandled", "rx_rejected", "rx_unauthenticated",
                                    "tx_msgs", "tx_errors", "sp_applied", "sp_held",
                                    "sp_refused"), 0)
        self.t_s = 0.0  # sim time of the last update
        self.wall_s = 0.0  # wall time of the last poll or update
        self.transport = Transport(
            sysid, compid, bind, outputs if outputs is not None else [(LOOPBACK, GCS_OUT_BASE_PORT)],
            self.stats, self._dispatch, signing=signing, tlog_path=tlog_path)
        self.signing = signing
        self._tx = self.transport.tx  # the encoder of its own messages
        self._send = self.transport.send
        self._gcs_last_wall: float | None = None
        self._statustext_id = 0
        self.telemetry = Telemetry(self)
        self.missions = MissionServer(self._tx, self._send, commander, self.origin,
                                      wall_clock=lambda: self.wall_s,
                                      statustext=self.statustext)
        self.commands = Commands(self)
        self.offboard = Offboard(self)
        self.ftp = Ftp(self)
        self.parameters = ParameterProtocol(self)
        self._handlers = {
            "HEARTBEAT": self._on_heartbeat,
            **self.commands.handlers,
            **self.parameters.handlers,
            **self.offboard.handlers,
            **self.ftp.handlers,
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
            "SET_GPS_GLOBAL_ORIGIN": self._on_set_gps_global_origin,
            "LOG_REQUEST_LIST": self._on_log_request_list,
            **self.missions.handlers,  # the mission protocol
        }
        log.info("GCS link sysid %d (%s identity) on udp %s:%d, outputs %s", sysid, identity,
                 *self.local_address, ", ".join(f"{h}:{p}" for h, p in self.outputs))

    # ------------------------------------------------------------------------ public
    @property
    def local_address(self) -> tuple[str, int]:
        """The bound (host, port)."""
        return self.transport.local_address

    @property
    def sock(self) -> socket.socket:
        """The UDP socket (for ``select``; read it only through :meth:`poll`)."""
        return self.transport.sock

    @property
    def peers(self) -> list[tuple[str, int]]:
        return self.transport.peers

    @property
    def outputs(self) -> list[tuple[str, int]]:
        """The fixed destinations (after a change: ``transport.update_dests()``)."""
        return self.transport.outputs

    @property
    def signing_counters(self):
        """The signing counters by cause (None without signing)."""
        return self.transport.signing_counters

    def poll(self, wall_now_s: float) -> None:
        """Receive and handle every pending datagram; never blocks."""
        self.wall_s = wall_now_s
        self.transport.receive(wall_now_s)
        self._service(wall_now_s)

    def update(self, t_s: float, wall_now_s: float) -> None:
        """Send what is due at sim time ``t_s`` (telemetry, HEARTBEAT, STATUSTEXT, params)."""
        self.t_s = self.transport.t_s = t_s
        self.wall_s = wall_now_s
        self._flush_texts()
        due = self.telemetry.due(t_s, wall_now_s)  # everything due now is sent together
        if due:
            self.transport.send_all(due)
        self._service(wall_now_s)

    def message_interval_s(self, msg_id: int) -> float:
        """Current interval of a telemetry stream in sim seconds (-1: off)."""
        return self.telemetry.streams[msg_id].interval_s

    def close(self) -> None:
        self.parameters.close()
        self.transport.close()

    def __enter__(self) -> "GcsLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def statustext(self, severity: int, text: str) -> None:
        """Send a STATUSTEXT now (chunked with id / chunk_seq when longer than 50 chars)."""
        msgs, self._statustext_id = statustext_messages(severity, text, self._statustext_id)
        for m in msgs:
            self._send(m)

    # ----------------------------------------------------------------------- internals
    def _flush_texts(self) -> None:
        """The commander's STATUSTEXTs, now: before the HEARTBEAT of a state change they
        explain ("disarmed" arrives no later than the disarmed HEARTBEAT)."""
        msgs = self.commander.messages
        if msgs:
            pending = list(msgs)
            del msgs[:]
            for severity, text in pending:
                log.info("t=%.3f %s", self.t_s, text)
                self.statustext(severity, text)

    def _service(self, wall_now_s: float) -> None:
        self._flush_texts()
        self._check_gcs(wall_now_s)
        self.parameters.stream(wall_now_s)
        self.missions.update(wall_now_s)  # re-requests, MISSION_ITEM_REACHED, current changes
        self.transport.expire_peers(wall_now_s)

    def _dispatch(self, m, wall_now_s: float) -> None:
        ts = getattr(m, "target_system", 0)
        tc = getattr(m, "target_component", 0)
        if ts not in (0, self.sysid) or tc not in (0, self.compid):
            self.stats["rx_ignored"] += 1
            return
        handler = self._handlers.get(m.get_type())
        if handler is None:
            self.stats["rx_unhandled"] += 1
            return
        handler(m)

    def _on_heartbeat(self, m) -> None:
        if m.type == mavlink.MAV_TYPE_GCS and (self.signing is None or is_verified(m)):
            self._gcs_last_wall = self.wall_s
            if self.commander.gcs_lost:
                self.commander.gcs_lost = False
                log.warning("t=%.3f GCS heartbeat regained", self.t_s)
                self.statustext(mavlink.MAV_SEVERITY_NOTICE, "GCS link regained")

    def _check_gcs(self, wall_now_s: float) -> None:
        if self._gcs_last_wall is None or self.commander.gcs_lost:
            return
        timeout = self.params.get("COM_GCS_TIMEOUT")
        if wall_now_s - self._gcs_last_wall > timeout:
            self.commander.gcs_lost = True
            if math.isfinite(self.speed_factor):
                scale = f"{timeout * self.speed_factor:.1f} s sim at {self.speed_factor:g}x"
            else:
                scale = "sim time unpaced: --speed max"
            log.warning("t=%.3f GCS lost: no heartbeat for %.1f s wall (%s)", self.t_s, timeout,
                        scale)
            self.statustext(SEV_WARNING, f"GCS heartbeat lost for {timeout:g} s")

    def _on_set_gps_global_origin(self, m) -> None:
        """SET_GPS_GLOBAL_ORIGIN: the origin is the autopilot's ``--origin``, shared with the
        simulator's world frame and every mission and position report, so it is not moved;
        the answer is GPS_GLOBAL_ORIGIN (what the message asks of a vehicle whether the origin
        changed or not), and a STATUSTEXT when another origin was asked for."""
        lat, lon, alt = self.origin
        asked = (m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
        if (round(asked[0] * 1e7), round(asked[1] * 1e7), round(asked[2] * 1e3)) != \
                (round(lat * 1e7), round(lon * 1e7), round(alt * 1e3)):
            self.statustext(SEV_WARNING, f"global origin not moved: it is fixed at {lat:.7f}, "
                                         f"{lon:.7f}, {alt:.1f} m (--origin)")
        for msg in self.telemetry.msg_gps_global_origin():
            self._send(msg)

    def _on_log_request_list(self, m) -> None:
        """LOG_REQUEST_LIST: no onboard logs (the logs are the processes' files): one LOG_ENTRY
        with ``num_logs`` 0, so that a log download page (QGC's) says so at once."""
        self._send(self._tx.log_entry_encode(0, 0, 0, 0, 0))

    def _on_ping(self, m) -> None:
        """PING (deprecated, still sent by link-latency tools): a request, addressed to every
        system (target 0, 0), is answered to its sender with its ``seq`` and ``time_usec``, as
        PX4 and ArduPilot answer it; one addressed to us would answer a ping we never sent."""
        if m.target_system == 0 and m.target_component == 0:
            self._send(self._tx.ping_encode(m.time_usec, m.seq, m.get_srcSystem(),
                                            m.get_srcComponent()))

    def _on_timesync(self, m) -> None:
        if m.tc1 == 0:  # a request: answer with our (sim) clock in ns, never 0 (at sim t = 0
            # a tc1 of 0 would make the answer a request)
            self._send(self._tx.timesync_encode(max(1, int(self.t_s * 1e9)), m.ts1))
