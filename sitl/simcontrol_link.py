"""The sim-control endpoint on its UDP socket: the MAVLink side of
:class:`sitl.simcontrol.SimControl` (peers, HEARTBEAT, the parameter protocol of the SIM_*
parameters, the gust command, FTP refusals, signing). The socket is opened and polled by
:class:`sitl.bridge.SitlBridge`'s loop, which hands every datagram to
:meth:`SimControlLink.on_datagram`.

Sim-control endpoint (the SITL listens on ``127.0.0.1:14560+i``; system id 1+i, component
:data:`~sitl.mavwire.SIM_COMPONENT_ID` = MAV_COMP_ID_USER1 (25), MAVLink 2)
    HEARTBEAT at 1 Hz (wall clock) to every peer that has talked to it in the last minute
    (MAV_TYPE_GENERIC, MAV_AUTOPILOT_GENERIC: MAVProxy talks only to an autopilot); the
    parameter protocol for the
    SIM_* parameters of :data:`sitl.simparams.SIM_PARAMS`, all REAL32, answered as the
    autopilot answers its own: every PARAM_SET of a known name by PARAM_VALUE to every peer,
    with the old value when refused (then after a PARAM_ERROR: VALUE_OUT_OF_RANGE for a value;
    TYPE_MISMATCH or TYPE_UNSUPPORTED for a ``param_type`` other than REAL32, not taken
    either) and with a STATUSTEXT WARNING giving the reason; an unknown name, in a PARAM_SET or a PARAM_REQUEST_READ, and a read by an index
    out of range by PARAM_ERROR DOES_NOT_EXIST; COMMAND_LONG
    MAV_CMD_USER_1 (31010) = start a 1-cos gust (param1 peak m/s, param2 direction the gust
    comes FROM, compass deg, param3 rise s, param4 hold s, param5 time s, param6 what param5
    counts: 0 = sim seconds from now, 1 = flight time since arming, see :mod:`sitl.flightclock`)
    acknowledged ACCEPTED, or DENIED for NaN/negative/out-of-range params or a flight time
    already past; every other COMMAND_LONG/COMMAND_INT is acknowledged UNSUPPORTED; MAVLink FTP
    requests get a NAK (clients then fall back to PARAM_REQUEST_LIST). Messages addressed to
    another system id are ignored.

    Flight time and the clock hold (:mod:`sitl.flightclock`): the SITL takes the arming from the
    armed flag of the answers; SIM_WIND_T0 is the mean wind's onset in flight time (calm until
    the first arming). SIM_HOLD_AT (``--hold-at``) holds the clock at a sim time, SIM_HOLD_DISARM
    (``--hold-on-disarm``) when the vehicle disarms; SIM_HOLD reads 1 while held and releases
    it when set to 0. While held no frame is sent; the HIL link gets a HEARTBEAT
    (MAV_STATE_STANDBY) every 0.1 s instead, and this endpoint's HEARTBEAT says STANDBY.

    MAVLink 2 signing (``BridgeConfig.signing``, ``qball-sitl --signing-key FILE``): everything
    this endpoint sends is signed, and it obeys only validly signed, fresh messages; unsigned
    messages other than HEARTBEAT, forged signatures and replays are counted
    (``unauthenticated``, and by cause in :attr:`sitl.bridge.SitlBridge.signing_counters`) and
    dropped (rules in :mod:`qball_common.signing`). The HIL link is not signed: it carries no
    commands from a ground station, it is bound to loopback, and a HEARTBEAT only takes over a
    silent one.
"""
from __future__ import annotations

import logging
import math
import socket
import time

from qball_common.mavparam import type_error_code
from qball_common.mavwire import f32_decimal, statustext_messages
from qball_common.signing import SigningConfig, enable_signing

from .linkstats import LinkCounters
from .mavwire import SIM_COMPONENT_ID, decode_datagram, mavlink
from .simcontrol import GUST_FLIGHT_TIME, GUST_FROM_NOW, SimControl
from .simparams import PARAM_INDEX, SIM_PARAMS, f32

__all__ = ["SimControlLink", "GUST_COMMAND", "heartbeat_msg"]

log = logging.getLogger(__name__)

GUST_COMMAND = mavlink.MAV_CMD_USER_1  # 31010


def heartbeat_msg(state: int):
    """The simulator's HEARTBEAT (MAV_TYPE_GENERIC, MAV_AUTOPILOT_GENERIC) with ``state``. Not
    MAV_AUTOPILOT_INVALID, the spec's value for a component that is not an autopilot: MAVProxy
    then talks to nothing on the endpoint (no parameter list, ``param set`` unanswered)."""
    M = mavlink
    return M.MAVLink_heartbeat_message(M.MAV_TYPE_GENERIC, M.MAV_AUTOPILOT_GENERIC, 0, 0,
                                       state, 3)


class SimControlLink:
    """The sim-control endpoint of one simulator (see the module doc). ``sock``: its bound,
    non-blocking UDP socket (owned and closed by the caller); ``counters``: what it counts."""

    def __init__(self, sock: socket.socket, control: SimControl, sysid: int,
                 counters: LinkCounters, signing: SigningConfig | None = None):
        self.sock = sock
        self.control = control
        self.sysid = sysid
        self.counters = counters
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=SIM_COMPONENT_ID)
        self.mav.robust_parsing = True
        self.signing_counters = (enable_signing(self.mav, signing)
                                 if signing is not None else None)
        self.peers: dict[tuple[str, int], float] = {}
        self._next_heartbeat = 0.0
        self._statustext_id = 0

    def service(self, now: float) -> None:
        """The 1 Hz (wall clock) HEARTBEAT to the peers, when due."""
        if now >= self._next_heartbeat:
            self._heartbeat(now)

    def on_datagram(self, data: bytes, addr) -> None:
        c = self.counters
        c.datagrams += 1
        msgs = decode_datagram(self.mav, data, c)
        if not msgs:
            return
        now = time.monotonic()
        if addr not in self.peers:
            log.info("sim-control: new peer %s:%d", *addr)
            if len(self.peers) >= 16:  # bounded: forget the longest-silent peer
                del self.peers[min(self.peers, key=self.peers.get)]
            self.peers[addr] = now
            self._heartbeat_to(addr)
        self.peers[addr] = now
        for msg in msgs:
            self._handle_sim_message(msg, addr)

    def _targets_me(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if ts in (0, self.sysid) and tc in (0, SIM_COMPONENT_ID):
            return True
        self.counters.wrong_target += 1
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
                    idx = PARAM_INDEX.get(msg.param_id, -1)
                if 0 <= idx < len(SIM_PARAMS) and msg.param_index >= -1:
                    self._send_param(idx, addr)
                else:  # (-1: by name; below -1: none)
                    log.warning("sim-control: PARAM_REQUEST_READ of unknown %r/%d from %s:%d",
                                msg.param_id, msg.param_index, *addr)
                    self._param_error(msg, msg.param_index,
                                      mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST, addr)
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
        idx = PARAM_INDEX.get(name)
        if idx is None:
            log.warning("sim-control: PARAM_SET of unknown parameter %r from %s:%d refused",
                        name, *addr)
            self._param_error(msg, -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST, addr)
            self._statustext(mavlink.MAV_SEVERITY_WARNING, f"unknown parameter {name}", (addr,))
            return
        error = None
        if msg.param_type != mavlink.MAV_PARAM_TYPE_REAL32:  # its value would be read wrongly
            ok = False  # as the autopilot: PARAM_ERROR, the old value and the reason
            error = type_error_code(msg.param_type)
            entry = mavlink.enums["MAV_PARAM_TYPE"].get(msg.param_type)
            kind = entry.name.replace("MAV_PARAM_TYPE_", "") if entry else str(msg.param_type)
            reason = f"param {name}: param_type {kind} does not match its type REAL32: not set"
        else:
            # a float32 is taken as the decimal it stands for (0.01 arrives as 0.0099999998:
            # a value typed at a range's limit is taken), as the autopilot takes its own
            ok, reason = self.control.set(name, f32_decimal(msg.param_value))
            error = mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE
        if ok:
            log.info("sim-control: %s = %g (from %s:%d)", name, self.control.get(name), *addr)
        else:
            log.warning("sim-control: PARAM_SET rejected: %s", reason)
            if error is not None:
                self._param_error(msg, idx, error, addr)
        for peer in list(self.peers):  # PARAM_VALUE goes to everyone, as autopilots do
            self._send_param(idx, peer)
        if not ok:
            self._statustext(mavlink.MAV_SEVERITY_WARNING, reason, tuple(self.peers))

    def _param_error(self, msg, index: int, error: int, addr) -> None:
        """The parameter protocol's refusal of ``msg`` (PARAM_SET / PARAM_REQUEST_READ), to
        its sender."""
        err = mavlink.MAVLink_param_error_message(
            msg.get_srcSystem(), msg.get_srcComponent(),
            msg.param_id.encode("ascii", "replace")[:16], index, error)
        self._sim_send(err, (addr,))

    def _statustext(self, severity: int, text: str, addrs) -> None:
        msgs, self._statustext_id = statustext_messages(severity, text, self._statustext_id)
        for m in msgs:
            self._sim_send(m, addrs)

    def _command(self, msg, addr) -> None:
        M = mavlink
        result = M.MAV_RESULT_UNSUPPORTED
        denied = ""
        if msg.get_msgId() == M.MAVLINK_MSG_ID_COMMAND_LONG and msg.command == GUST_COMMAND:
            ref = msg.param6
            try:
                if not (math.isfinite(ref) and ref in (GUST_FROM_NOW, GUST_FLIGHT_TIME)):
                    raise ValueError(f"gust param6 (time reference) must be {GUST_FROM_NOW} "
                                     f"(from now) or {GUST_FLIGHT_TIME} (flight time), got {ref!r}")
                peak, direction, rise, hold, at = (f32_decimal(v) for v in (
                    msg.param1, msg.param2, msg.param3, msg.param4, msg.param5))
                start = self.control.gust(peak, direction, rise, hold, at, int(ref))
                result = M.MAV_RESULT_ACCEPTED
                log.info("sim-control: gust %.2f m/s from %.0f deg (rise %.2f s, hold %.2f s) "
                         "%s", peak, direction, rise, hold,
                         f"at t = {start:.3f} s" if start is not None else
                         f"at flight time {at:g} s of the next flight")
            except ValueError as exc:
                result = M.MAV_RESULT_DENIED
                log.warning("sim-control: gust command denied: %s", exc)
                denied = f"gust denied: {exc}"  # said after the ACK, as a refused PARAM_SET is
        ack = M.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(),
                                            msg.get_srcComponent())
        self._sim_send(ack, (addr,))
        if denied:
            self._statustext(M.MAV_SEVERITY_WARNING, denied, (addr,))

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
            p.name.encode(), f32(self.control.get(p.name)), mavlink.MAV_PARAM_TYPE_REAL32,
            len(SIM_PARAMS), idx)
        self._sim_send(pv, (addr,))

    def _heartbeat(self, now: float) -> None:
        self._next_heartbeat = now + 1.0
        for addr, seen in list(self.peers.items()):
            if now - seen > 60.0:
                del self.peers[addr]
        if self.peers:
            self._sim_send(heartbeat_msg(self._state()), tuple(self.peers))

    def _heartbeat_to(self, addr) -> None:
        self._sim_send(heartbeat_msg(self._state()), (addr,))

    def _state(self) -> int:
        return mavlink.MAV_STATE_STANDBY if self.control.clock.held else mavlink.MAV_STATE_ACTIVE

    def _sim_send(self, msg, addrs) -> None:
        mav = self.mav
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
        for addr in addrs:
            try:
                self.sock.sendto(buf, addr)
            except OSError:
                self.counters.tx_errors += 1
