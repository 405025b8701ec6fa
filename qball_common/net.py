"""Loopback port helpers for the orchestration (stack, paper flight, tests, benchmarks)."""
from __future__ import annotations

import socket


def free_udp_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """``n`` distinct UDP ports that are free on ``host`` now (bound together, then released:
    another program may still take one before it is used, as with any free-port probe)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((host, 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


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
