"""The GCS link's socket side: one non-blocking UDP socket, its peers, MAVLink 2 signing, the
receive loop and the framing of what is sent. No protocol logic here: every valid message goes
to the ``on_message`` callback (:class:`autopilot.gcs.link.GcsLink` dispatches it).

Peers. Everything is sent to the configured ``outputs`` (QGC and MAVProxy listen on 14550)
and to every address that sent us a valid message in the last ``PEER_TIMEOUT_S`` wall seconds.

Datagrams that do not parse (bad CRC, truncated, garbage) are counted (``stats["rx_bad"]``) and
dropped; the valid messages in the same datagram are still handled, except one that a bad
frame's length covers: a stray start byte (0xFD, 0xFE) is read as a frame of the length its
next byte gives, and what that length covers is dropped with it, as the MAVLink C library's
parser drops it.

Framing: the messages of one send (everything due at one ``update``, a COMMAND_ACK and its
follow-ups) go to each destination in as few UDP datagrams as fit ``MAX_DATAGRAM_BYTES``,
several MAVLink messages per datagram as PX4 sends them (QGC, MAVProxy, MAVSDK and pymavlink's
``parse_buffer`` read them all).

MAVLink 2 signing (``signing``: a :class:`~qball_common.signing.SigningConfig`,
``qball-autopilot --signing-key FILE``): every message sent is signed; unsigned, forged and
replayed messages are dropped and counted (``stats["rx_unauthenticated"]``; by cause in
``signing_counters``). Which unsigned messages are still obeyed is the link's rule
(:mod:`autopilot.gcs.link`). Rules and key files: :mod:`qball_common.signing`.

``.tlog`` (``tlog_path``): every sent and received message, each prefixed by its wall-clock
time as a big-endian uint64 in µs since the epoch, the format ``mavutil.mavlink_connection``
reads.
"""
from __future__ import annotations

import logging
import math
import socket
import struct
import time
from pathlib import Path
from typing import Callable, Sequence

from qball_common.net import ipv4_of
from qball_common.signing import SigningConfig, enable_signing

from .wire import mavlink

__all__ = ["Transport", "PEER_TIMEOUT_S", "MAX_PEERS", "MAX_DATAGRAMS_PER_POLL",
           "MAX_DATAGRAM_BYTES"]

log = logging.getLogger(__name__)

PEER_TIMEOUT_S = 30.0  # wall s: forget a peer (not an output) that stayed silent this long
PEER_CHECK_S = 0.5  # wall s between two looks for silent peers
MAX_PEERS = 16
MAX_DATAGRAMS_PER_POLL = 4096
MAX_DATAGRAM_BYTES = 1400  # messages sent together share datagrams up to this size (< MTU)


class Transport:
    """The UDP socket of one GCS link (see the module doc).

    ``stats``: the link's counters (this updates the rx_*/tx_* ones); ``on_message(m,
    wall_now_s)``: called for every valid message, in order. ``t_s`` (set by the link) is the
    sim time its log lines name.
    """

    def __init__(self, sysid: int, compid: int, bind: tuple[str, int],
                 outputs: Sequence[tuple[str, int]], stats: dict,
                 on_message: Callable[[object, float], None], *,
                 signing: SigningConfig | None = None, tlog_path: str | Path | None = None):
        self.sysid = sysid
        self.compid = compid
        self.outputs = [_resolved(h, p) for h, p in outputs]
        self.stats = stats
        self.t_s = 0.0
        self._on_message = on_message
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
            try:
                self._sock.setsockopt(socket.SOL_SOCKET, opt, 1 << 20)
            except OSError:  # pragma: no cover - best effort
                pass
        try:
            self._sock.bind(bind)
        except OSError as exc:  # name the port: "[Errno 98] Address already in use" does not
            self._sock.close()
            raise OSError(exc.errno, f"GCS link: cannot bind udp {bind[0]}:{bind[1]}: "
                                     f"{exc.strerror or exc} (another qball-autopilot on this "
                                     f"port? --instance or --gcs-port choose another)") from exc
        self._sock.setblocking(False)
        #: the encoder of everything sent (sequence numbers, signing state); no file attached
        self.tx = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.signing = signing
        self.signing_counters = (enable_signing(self.tx, signing) if signing is not None
                                 else None)
        self._rx = self._new_parser()
        self._tlog = open(tlog_path, "wb") if tlog_path is not None else None
        self._peers: dict[tuple[str, int], float] = {}
        self._next_peer_check_wall = -math.inf  # wall time of the next look for silent peers
        self._dests: list[tuple[str, int]] = list(dict.fromkeys(self.outputs))

    # ------------------------------------------------------------------------ public
    @property
    def local_address(self) -> tuple[str, int]:
        """The bound (host, port)."""
        return self._sock.getsockname()[:2]

    @property
    def sock(self) -> socket.socket:
        return self._sock

    @property
    def peers(self) -> list[tuple[str, int]]:
        return list(self._peers)

    def receive(self, wall_now_s: float) -> None:
        """Receive and hand on every pending datagram; never blocks."""
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # e.g. an ICMP error surfaced by the OS
                log.debug("recvfrom: %s", exc)
                self.stats["rx_bad"] += 1
                continue
            self._on_datagram(data, addr[:2], wall_now_s)

    def expire_peers(self, wall_now_s: float) -> None:
        """Forget the peers silent for more than PEER_TIMEOUT_S wall seconds (looked at every
        PEER_CHECK_S of wall time: a peer goes at most that much later)."""
        if wall_now_s < self._next_peer_check_wall:
            return
        self._next_peer_check_wall = wall_now_s + PEER_CHECK_S
        stale = [a for a, w in self._peers.items() if wall_now_s - w > PEER_TIMEOUT_S]
        if stale:
            for a in stale:
                del self._peers[a]
            self.update_dests()

    def update_dests(self) -> None:
        """Recompute the destinations (after a change of ``outputs`` or of the peers)."""
        self._dests = list(dict.fromkeys([*self.outputs, *self._peers]))

    def close(self) -> None:
        try:
            self._sock.close()
        finally:
            if self._tlog is not None:
                try:
                    self._tlog.close()
                except OSError as exc:  # (the last buffered bytes: a full disk)
                    log.warning("tlog %s: %s (its last messages are lost)", self._tlog.name, exc)
                self._tlog = None

    def _tlog_write(self, buf: bytes) -> None:
        """One message into the tlog, stamped with the wall clock in µs. A write that fails
        (a full disk, an I/O error) ends the tlog with one warning: the link and the flight go
        on without it."""
        try:
            self._tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + buf)
        except OSError as exc:
            log.warning("t=%.3f tlog %s: %s; no more messages are logged, the flight goes on",
                        self.t_s, self._tlog.name, exc)
            try:
                self._tlog.close()
            except OSError:
                pass
            self._tlog = None

    # ---------------------------------------------------------------------- sending
    def send_all(self, msgs) -> None:
        """Frame ``msgs`` (pymavlink messages or anything with ``pack(mav)``) in order and send
        them to every destination, concatenated into datagrams of at most MAX_DATAGRAM_BYTES."""
        tx = self.tx
        datagrams = []
        part: list[bytes] = []
        size = n = 0
        for msg in msgs:
            try:
                buf = msg.pack(tx)
            except (struct.error, ValueError, OverflowError) as exc:  # a value out of range
                self.tx_fault(exc)
                continue
            tx.seq = (tx.seq + 1) & 0xFF
            n += 1
            if self._tlog is not None:
                self._tlog_write(buf)
            if part and size + len(buf) > MAX_DATAGRAM_BYTES:
                datagrams.append(b"".join(part))
                part, size = [], 0
            part.append(buf)
            size += len(buf)
        if not part:
            return
        self.stats["tx_msgs"] += n
        datagrams.append(part[0] if len(part) == 1 else b"".join(part))
        sendto = self._sock.sendto
        for data in datagrams:
            for addr in self._dests:
                try:
                    sendto(data, addr)
                except OSError as exc:  # full buffer, unreachable: drop, keep going
                    self.stats["tx_errors"] += 1
                    log.debug("sendto %s: %s", addr, exc)

    def send(self, msg) -> None:
        self.send_all((msg,))

    def tx_fault(self, exc: Exception) -> None:
        """Count (and log at 1, 2, 4, 8, ...) a message that could not be encoded."""
        self.stats["tx_errors"] += 1
        if self.stats["tx_errors"] & (self.stats["tx_errors"] - 1) == 0:  # 1, 2, 4, 8, ...
            log.warning("t=%.3f telemetry not encodable (%s; %d so far): dropped",
                        self.t_s, exc, self.stats["tx_errors"])

    # ------------------------------------------------------------------- receiving
    def _new_parser(self):
        rx = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        rx.robust_parsing = True
        if self.signing is not None:  # continues the link's signing state (replay window)
            enable_signing(rx, self.signing, self.signing_counters, share_from=self.tx)
        return rx

    def _on_datagram(self, data: bytes, addr: tuple[str, int], wall_now_s: float) -> None:
        self.stats["rx_datagrams"] += 1
        try:
            msgs = self._rx.parse_buffer(data) or []
        except Exception as exc:  # defensive: pymavlink raising on odd input
            log.debug("parse error from %s: %s", addr, exc)
            self._rx = self._new_parser()
            self.stats["rx_bad"] += 1
            return
        bad = False
        if self._rx.buf_len() > 0:  # a truncated frame: datagrams never continue each other
            bad = True
            self._rx = self._new_parser()
        good = []
        for m in msgs:
            if isinstance(m, mavlink.MAVLink_bad_data):
                if m.reason == "Invalid signature":
                    self.stats["rx_unauthenticated"] += 1
                else:
                    bad = True
            elif isinstance(m, mavlink.MAVLink_unknown):
                bad = True  # an id we do not know: no CRC or signature was checked
            else:
                good.append(m)
        if bad:
            self.stats["rx_bad"] += 1
        if not good:
            return
        if addr not in self._peers:
            if len(self._peers) >= MAX_PEERS:
                del self._peers[min(self._peers, key=self._peers.get)]
            self._peers[addr] = wall_now_s
            self.update_dests()
            log.info("t=%.3f GCS link: new peer %s:%d", self.t_s, *addr)
        self._peers[addr] = wall_now_s
        for m in good:
            self.stats["rx_msgs"] += 1
            if self._tlog is not None:
                self._tlog_write(bytes(m.get_msgbuf()))
            self._on_message(m, wall_now_s)


def _resolved(host, port) -> tuple[str, int]:
    """An output as an IPv4 address, looked up once here: a name looked up on every send
    stalls the control loop while the lookup fails (ValueError for a name that does not
    resolve, naming it)."""
    address = ipv4_of(host, port)
    if address is None:
        raise ValueError(f"GCS output {host}:{port}: cannot resolve host {str(host)!r}")
    return address, int(port)

