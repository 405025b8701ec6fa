"""Sending hostile datagrams: the rate-bounded multi-stream sender (:class:`Blaster`), a one-set
sender (:func:`blast`), the in-path HIL tap that injects from the addresses each side trusts
(:class:`HilTap`), and the kernel's per-socket receive-queue and drop counters
(:func:`kernel_udp_stats`).
"""
from __future__ import annotations

import math
import socket
import struct
import time
from dataclasses import dataclass
from typing import Iterable, Sequence

from qball_faults.fuzz.frames import _SIGNED, _V2

__all__ = ["blast", "Blaster", "HilTap", "kernel_bytes", "kernel_udp_stats"]


# --- sending -------------------------------------------------------------------------------------

@dataclass
class _Stream:
    name: str
    datagrams: Sequence[bytes]
    addr: tuple[str, int]
    socks: list
    max_rate_hz: float
    sent: int = 0
    errors: int = 0
    tokens: float = 0.0
    t_last: float = 0.0
    t_first: float | None = None
    t_done: float | None = None


class Blaster:
    """Sends several datagram streams, each to its address from ``sources`` sockets (round
    robin), no stream faster than ``max_rate_hz``. Nothing is random here: the order is the
    datagrams' order.

    ``pump(fraction)`` sends until every stream has sent ``fraction`` of its datagrams (or the
    call's wall ``budget_s`` is used up; ``room`` limits a stream to what fits in its
    receiver's kernel queue now); ``drain()`` reads and discards what the endpoints answered
    (counted in :attr:`replies` / :attr:`reply_bytes`)."""

    def __init__(self, streams: dict[str, tuple], *, max_rate_hz: float = 20_000.0,
                 sources: int = 4, bind: str = "127.0.0.1"):
        """``streams``: name -> (datagrams, addr) or (datagrams, addr, sockets): with sockets
        given (e.g. a :class:`HilTap`'s), those send the stream; they are neither drained nor
        closed here."""
        if not (max_rate_hz > 0 and math.isfinite(max_rate_hz)):
            raise ValueError("max_rate_hz must be finite and > 0")
        if not 1 <= sources <= 64:
            raise ValueError("sources must be in [1, 64]")
        self.streams: dict[str, _Stream] = {}
        self._own: set[int] = set()  # id() of the sockets made here
        self.replies = 0
        self.reply_bytes = 0
        try:
            for name, spec in streams.items():
                datagrams, addr = spec[0], spec[1]
                socks = list(spec[2]) if len(spec) > 2 else []
                for _ in range(0 if socks else sources):
                    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                    socks.append(s)
                    self._own.add(id(s))
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
                    s.bind((bind, 0))
                    s.setblocking(False)
                self.streams[name] = _Stream(name, datagrams, (addr[0], int(addr[1])), socks,
                                             float(max_rate_hz))
        except OSError:
            self.close()
            raise

    def source_ports(self, name: str) -> list[int]:
        return [s.getsockname()[1] for s in self.streams[name].socks]

    @property
    def done(self) -> bool:
        return all(s.sent + s.errors >= len(s.datagrams) for s in self.streams.values())

    def sent(self) -> dict[str, int]:
        return {k: s.sent for k, s in self.streams.items()}

    def errors(self) -> dict[str, int]:
        return {k: s.errors for k, s in self.streams.items()}

    def rates(self) -> dict[str, float]:
        """Mean send rate of each stream from its first to its last datagram (Hz)."""
        out = {}
        for k, s in self.streams.items():
            end = s.t_done if s.t_done is not None else time.monotonic()
            out[k] = s.sent / (end - s.t_first) if s.t_first is not None and end > s.t_first \
                else 0.0
        return out

    def pump(self, fraction: float = 1.0, budget_s: float = 0.02,
             room: dict[str, int] | None = None) -> int:
        """Send towards ``fraction`` (0..1) of every stream; a stream named in ``room`` sends
        only datagrams whose kernel memory (:func:`kernel_bytes`) fits in its room, which is
        used up in place (so one look at the receivers' queues can serve several calls).
        Returns the datagrams sent."""
        fraction = min(1.0, max(0.0, fraction))
        deadline = time.monotonic() + budget_s
        total = 0
        left = room if room is not None else {}
        for s in self.streams.values():
            left.setdefault(s.name, math.inf)
        live = [s for s in self.streams.values() if left[s.name] > 0]
        for _ in range(1_000_000):  # bounded; each pass sends at most 64 per stream
            progressed = False
            now = time.monotonic()
            for s in live:
                goal = min(len(s.datagrams), math.ceil(fraction * len(s.datagrams)))
                if s.sent + s.errors >= goal:
                    continue
                if s.t_first is None:
                    s.t_first = s.t_last = now
                    s.tokens = min(64.0, s.max_rate_hz * 0.01)
                s.tokens = min(s.max_rate_hz * 0.05 + 1.0,
                               s.tokens + (now - s.t_last) * s.max_rate_hz)
                s.t_last = now
                k = min(int(s.tokens), goal - s.sent - s.errors, 64)
                for _j in range(k):
                    i = s.sent + s.errors
                    cost = kernel_bytes(len(s.datagrams[i]))
                    if cost > left[s.name]:
                        break
                    left[s.name] -= cost
                    sock = s.socks[i % len(s.socks)]
                    try:
                        sock.sendto(s.datagrams[i], s.addr)
                        s.sent += 1
                    except BlockingIOError:  # our send buffer is full: later
                        break
                    except OSError:  # e.g. refused (the endpoint is gone): skip this one
                        s.errors += 1
                    s.tokens -= 1.0
                    total += 1
                    progressed = True
                if s.sent + s.errors >= len(s.datagrams) and s.t_done is None:
                    s.t_done = time.monotonic()
            if time.monotonic() >= deadline:
                break
            if not progressed:
                if all(s.sent + s.errors >= min(len(s.datagrams),
                                                math.ceil(fraction * len(s.datagrams)))
                       or kernel_bytes(len(s.datagrams[min(s.sent + s.errors,
                                                           len(s.datagrams) - 1)]))
                       > left[s.name]
                       for s in live):
                    break
                time.sleep(0.0005)  # rate-limited: wait for tokens
        return total

    def drain(self, max_datagrams: int = 10_000) -> int:
        """Read and drop what the endpoints sent back (bounded); returns the count."""
        n = 0
        for s in self.streams.values():
            for sock in s.socks:
                if id(sock) not in self._own:
                    continue
                for _ in range(max_datagrams):
                    try:
                        data = sock.recv(65535)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:  # ICMP errors surface here
                        continue
                    n += 1
                    self.reply_bytes += len(data)
        self.replies += n
        return n

    def close(self) -> None:
        for s in self.streams.values():
            for sock in s.socks:
                if id(sock) in self._own:
                    sock.close()

    def __enter__(self) -> "Blaster":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class HilTap:
    """A transparent relay on the HIL link that can inject datagrams from the addresses each
    side trusts: the autopilot is pointed at :attr:`listen_address` (``--sitl``), the tap
    forwards every datagram to the SITL's HIL port from :attr:`sitl_side` and everything the
    SITL sends back to the autopilot from :attr:`autopilot_side`. So what is sent from
    ``autopilot_side`` to :attr:`client` reaches the autopilot's HIL client as if the SITL had
    sent it (that socket is connected to its SITL and receives nothing from anyone else), and
    what is sent from ``sitl_side`` to the SITL comes from the SITL's autopilot. Datagrams are
    forwarded whole and unchanged, in order. :attr:`sim_time_s` is the time_usec of the
    newest HIL_SENSOR forwarded (the flight's sim clock). Single-threaded: call
    :meth:`service` often (a late forward only slows the lockstep, it does not change it)."""

    def __init__(self, sitl_addr: tuple[str, int], bind: tuple[str, int] = ("127.0.0.1", 0)):
        self.sitl_addr = (sitl_addr[0], int(sitl_addr[1]))
        self.autopilot_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sitl_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for sock, addr in ((self.autopilot_side, bind), (self.sitl_side, (bind[0], 0))):
                for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
                    sock.setsockopt(socket.SOL_SOCKET, opt, 1 << 21)
                sock.bind(addr)
                sock.setblocking(False)
        except OSError:
            self.close()
            raise
        self.client: tuple[str, int] | None = None
        self.sim_time_s = 0.0
        self.counters = {"up": 0, "down": 0, "no_client": 0, "tx_errors": 0}

    @property
    def listen_address(self) -> tuple[str, int]:
        return self.autopilot_side.getsockname()[:2]

    @property
    def sitl_side_address(self) -> tuple[str, int]:
        return self.sitl_side.getsockname()[:2]

    def fileno_list(self) -> list:
        return [self.autopilot_side, self.sitl_side]

    def service(self, timeout_s: float = 0.0, max_datagrams: int = 2000) -> int:
        """Forward what is pending (waiting at most ``timeout_s`` for the first datagram);
        returns the number forwarded."""
        import select
        r = select.select(self.fileno_list(), (), (), max(0.0, timeout_s))[0]
        n = 0
        for _ in range(max_datagrams):
            if not r:
                break
            moved = False
            if self.autopilot_side in r:
                moved |= self._move_up()
            if self.sitl_side in r:
                moved |= self._move_down()
            if not moved:
                break
            n += 1
        return n

    def _move_up(self) -> bool:
        try:
            data, addr = self.autopilot_side.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError:
            return True
        self.client = addr[:2]
        self.counters["up"] += 1
        try:
            self.sitl_side.sendto(data, self.sitl_addr)
        except OSError:
            self.counters["tx_errors"] += 1
        return True

    def _move_down(self) -> bool:
        try:
            data, _addr = self.sitl_side.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError:
            return True
        self.counters["down"] += 1
        self._clock(data)
        if self.client is None:
            self.counters["no_client"] += 1
            return True
        try:
            self.autopilot_side.sendto(data, self.client)
        except OSError:
            self.counters["tx_errors"] += 1
        return True

    def _clock(self, data: bytes) -> None:
        i, n = 0, len(data)
        for _ in range(64):  # the messages of one frame
            if n - i < 12 or data[i] != _V2:
                return
            ln = data[i + 1]
            if data[i + 7] == 107 and data[i + 8] == 0 and data[i + 9] == 0 and ln >= 8:
                self.sim_time_s = struct.unpack_from("<Q", data, i + 10)[0] * 1e-6
            i += 12 + ln + (13 if data[i + 2] & _SIGNED else 0)

    def close(self) -> None:
        self.autopilot_side.close()
        self.sitl_side.close()

    def __enter__(self) -> "HilTap":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def kernel_bytes(n: int) -> int:
    """Estimated receive-buffer memory of one n-byte UDP datagram over loopback (Linux charges
    the buffer's kmalloc size: the payload plus headers rounded up to a power of two, plus the
    sk_buff): 768 for 100 bytes, ~4.3 k for 2000, ~128 k for 65507."""
    return (1 << (n + 320).bit_length()) + 256


def blast(datagrams: Sequence[bytes], addr: tuple[str, int], rate_hz: float = 10_000.0, *,
          max_wall_s: float = 600.0, sources: int = 4) -> dict:
    """Send ``datagrams`` to ``addr`` at most ``rate_hz`` for at most ``max_wall_s``; returns
    sent, errors, wall_s, rate_hz."""
    t0 = time.monotonic()
    with Blaster({"x": (datagrams, addr)}, max_rate_hz=rate_hz, sources=sources) as b:
        for _ in range(10_000_000):
            if b.done or time.monotonic() - t0 > max_wall_s:
                break
            b.pump(1.0, budget_s=0.05)
            b.drain(1000)
        wall = time.monotonic() - t0
        return {"sent": b.sent()["x"], "errors": b.errors()["x"], "wall_s": wall,
                "rate_hz": b.rates()["x"], "replies": b.replies}


def kernel_udp_stats(ports: Iterable[int]) -> dict[int, dict[str, int]]:
    """Per local UDP port on 127.0.0.1 (IPv4): the receive queue in bytes and the datagrams the
    kernel dropped on that socket (receive buffer full), from Linux's ``/proc/net/udp``; empty
    where that file does not exist."""
    want = set(int(p) for p in ports)
    out: dict[int, dict[str, int]] = {}
    try:
        with open("/proc/net/udp", encoding="ascii") as f:
            lines = f.read().splitlines()[1:]
    except OSError:
        return out
    for line in lines:
        cols = line.split()
        if len(cols) < 13:
            continue
        try:
            port = int(cols[1].split(":")[1], 16)
            rx_queue = int(cols[4].split(":")[1], 16)
            drops = int(cols[12])
        except (IndexError, ValueError):
            continue
        if port in want:
            out[port] = {"rx_queue": rx_queue, "drops": drops}
    return out
