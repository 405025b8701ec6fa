"""Loopback port helpers for the orchestration (stack, paper flight, tests, benchmarks).

A free port is picked below the system's ephemeral range (the ports the kernel hands out to
every socket bound to port 0 or connected without a bind: each client socket of every other
program). A probe that binds port 0 and releases it returns a port of that range, which any
program may be given again before our process binds it; on a machine running many flights or
tests side by side that happened (an autopilot's GCS port taken between the probe and its
start). Below the range only another explicit choice can take it: the ports are drawn at random
(from the operating system's randomness, not a seeded stream: two processes must not draw the
same sequence) and each is checked by binding it.

A port handed out is also kept out of the picks of every process of this user on this machine
for :data:`RECENT_S` (a small file in the temporary directory, under a lock): a port that was
free at the pick may still be someone's, e.g. the simulator port of a test whose simulator has
exited while its autopilot still sends there, which a simulator started on the same port by a
test beside it would take for its own (seen once in CI). Only when the range has nothing else
(after half the attempts) is a recent port handed out again.
"""
from __future__ import annotations

import errno
import os
import random
import socket
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

#: the range free ports are drawn from, [low, high): above the project's fixed port bases
#: (HIL 4560, GCS 14550, sim-control 14560, GCS link 18570, plus an instance number) and below
#: Linux's default ephemeral range (32768-60999); lowered to end below a lower ephemeral range
PICK_RANGE = (20000, 32768)
#: attempts to find free ports before giving up
_PICK_ATTEMPTS = 2000
_rng = random.SystemRandom()
#: wall seconds a port handed out stays out of later picks on this machine (module doc)
RECENT_S = 600.0
_uid = os.getuid() if hasattr(os, "getuid") else os.environ.get("USERNAME", "user")
_RECENT_FILE = Path(tempfile.gettempdir()) / f"qball-sitl-free-ports-{_uid}"


@contextmanager
def _recent_ports():
    """The ports handed out in the last :data:`RECENT_S` s on this machine (a set to add the
    new ones to), under an exclusive lock of the file that keeps them, written back after the
    block. Without the file (no fcntl, no writable temporary directory) an empty set and
    nothing kept: picks are then as free as before."""
    try:
        import fcntl
        fh = open(_RECENT_FILE, "a+", encoding="ascii")
    except (ImportError, OSError):
        yield set()
        return
    with fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX)
            fh.seek(0)
            now = time.time()
            kept: dict[int, float] = {}
            for line in fh.read().split("\n"):
                parts = line.split()
                try:
                    port, t = int(parts[0]), float(parts[1])
                except (IndexError, ValueError):
                    continue
                if now - RECENT_S < t <= now + 1.0:
                    kept[port] = t
        except OSError:
            yield set()
            return
        ports = set(kept)
        yield ports
        try:
            for port in ports - set(kept):
                kept[port] = now
            fh.seek(0)
            fh.truncate()
            # (ms, rounded down: a time written is never later than the pick)
            fh.write("".join(f"{port} {int(t * 1000) / 1000:.3f}\n" for port, t in kept.items()))
            fh.flush()
        except OSError:
            pass


def _ephemeral_low() -> int | None:
    """The first port of the system's ephemeral range (None: the system does not tell)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range", encoding="ascii") as fh:
            return int(fh.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def _pick_range() -> tuple[int, int] | None:
    """[low, high) to draw from, or None when the ephemeral range leaves too little room
    below it (then the kernel's choice, port 0, is all there is)."""
    low, high = PICK_RANGE
    eph = _ephemeral_low()
    if eph is not None:
        high = min(high, eph)
    return (low, high) if high - low >= 1000 else None


def _free_ports(n: int, kind: int, host: str) -> list[int]:
    socks: list[socket.socket] = []
    try:
        span = _pick_range()
        if span is None:
            for _ in range(n):
                s = socket.socket(socket.AF_INET, kind)
                s.bind((host, 0))
                socks.append(s)
        else:
            with _recent_ports() as recent:
                tries = 0
                while len(socks) < n:
                    if tries == _PICK_ATTEMPTS:
                        raise OSError(errno.EADDRINUSE,
                                      f"no {n} free ports in {span[0]}-{span[1] - 1} after "
                                      f"{_PICK_ATTEMPTS} tries")
                    tries += 1
                    port = _rng.randrange(*span)
                    if port in recent and tries <= _PICK_ATTEMPTS // 2:
                        continue  # handed out lately: maybe still someone's (module doc)
                    s = socket.socket(socket.AF_INET, kind)
                    try:
                        s.bind((host, port))
                    except OSError as e:
                        s.close()
                        if e.errno not in (errno.EADDRINUSE, errno.EACCES):
                            raise
                        continue
                    socks.append(s)  # (held until all n are found: distinct ports)
                recent.update(s.getsockname()[1] for s in socks)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


#: start-ups tried when a port chosen free was taken by another program before the process
#: meant for it bound it (each try on newly chosen ports): the harnesses, ``qball-stack
#: --free-ports`` and ``qball-paper-flight --free-ports``
PORT_TAKEN_TRIES = 3
#: what qball-sitl ("cannot bind ...: Address already in use") and qball-autopilot ("the port
#: is in use") print when a port they must bind is held by another socket
_PORT_TAKEN_TEXTS = ("the port is in use", "Address already in use")


def ipv4_of(host: str, port: int) -> str | None:
    """The IPv4 address ``host`` (a name or an address) sends to, looked up once by whoever
    calls this (a name looked up on every send stalls a loop while each lookup fails); None
    when it does not resolve."""
    try:
        infos = socket.getaddrinfo(str(host), int(port), socket.AF_INET, socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError):
        return None
    return infos[0][4][0]


def says_port_taken(text: str) -> bool:
    """Whether a process's start-up error ``text`` says that a port it must bind is in use."""
    return any(t in text for t in _PORT_TAKEN_TEXTS)


def free_udp_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """``n`` distinct UDP ports that are free on ``host`` now, below the ephemeral range (bound
    together, then released: only another program choosing the same port explicitly can take
    one before it is used; see the module's notes)."""
    return _free_ports(n, socket.SOCK_DGRAM, host)


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` now, below the ephemeral range."""
    return _free_ports(1, socket.SOCK_STREAM, host)[0]


def udp_ports_bound() -> set[int] | None:
    """The local UDP (IPv4) ports bound in this network namespace now; None where the system
    does not tell (no ``/proc/net/udp``)."""
    try:
        with open("/proc/net/udp", encoding="ascii", errors="replace") as fh:
            lines = fh.read().splitlines()[1:]
    except OSError:
        return None
    out = set()
    for line in lines:
        fields = line.split()
        if len(fields) > 1 and ":" in fields[1]:
            try:
                out.add(int(fields[1].rsplit(":", 1)[1], 16))
            except ValueError:
                continue
    return out


def wait_udp_bound(ports, alive, timeout_s: float, step_s: float = 0.02) -> list[int] | None:
    """Wait until every port of ``ports`` is bound (by the processes that serve them). Returns
    None once they are (or when the system cannot tell), else the ports still unbound when
    ``alive()`` turned False or ``timeout_s`` wall seconds passed. Used to start the processes
    that take ephemeral ports (autopilots, clients) only after the simulators bound the free
    ports planned for them: an ephemeral port may be one of those."""
    import time

    wanted = set(ports)
    deadline = time.monotonic() + timeout_s
    for _ in range(int(timeout_s / step_s) + 2):
        bound = udp_ports_bound()
        if bound is None or wanted <= bound:
            return None
        if not alive() or time.monotonic() > deadline:
            return sorted(wanted - bound)
        time.sleep(step_s)
    bound = udp_ports_bound()
    return None if bound is None or wanted <= bound else sorted(wanted - bound)
