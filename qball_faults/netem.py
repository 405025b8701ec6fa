"""``qball-netem``: a UDP proxy that loses, duplicates, reorders and delays datagrams.

It sits between two programs on the loopback interface, e.g. between qball-autopilot and
qball-sitl (HIL link) or between a ground station and the autopilot (GCS link), to show that
the links survive what real networks do::

    client  --->  127.0.0.1:LISTEN  [UdpProxy]  ephemeral port  --->  TARGET host:port
    client  <---                                                <---

The proxy listens on one address (127.0.0.1 by default; another interface only by explicit
choice) and forwards every datagram it receives there to the target, from one ephemeral
socket of its own; it remembers the address of the latest client and forwards whatever the
target sends back to that client. Datagrams are forwarded whole (MAVLink over UDP: one or more
complete frames per datagram), never split, merged or altered.

Impairments, per direction independently (:class:`Impairment`; ``up`` = client -> target,
``down`` = target -> client), decided per datagram in arrival order:

* ``loss``: probability that the datagram is dropped.
* ``dup``: probability that it is sent twice (the copy right after the original).
* ``reorder``: probability that it is held back and released right after the next datagram
  of that direction has been sent (which so overtakes it), or when it has been held
  ``max_hold_s``, whichever comes first. At most ``max_held`` datagrams are held at a time
  (one chosen for holding when the hold is full is sent normally).
* ``delay_s`` + uniform ``jitter_s``: one-way delay of every datagram; jitter larger than the
  gap between datagrams reorders them too.

Every decision comes from a per-direction ``random.Random`` seeded from ``seed`` and the
direction, and each datagram draws the same number of variates whatever happens to it, so
the n-th datagram of a direction gets the same decisions for the same seed, whatever the
timing or the traffic in the other direction (:class:`Decider`). Memory is bounded: at most
``max_queue`` datagrams wait (delay, duplicates, released holds) per direction; beyond that
they are dropped and counted as ``overflow``, as a router's full queue does.

Counters per direction (:attr:`UdpProxy.counters`): ``in`` (datagrams received),
``forwarded`` (datagrams sent, copies included), ``dropped`` (by ``loss``), ``duplicated``
(extra copies made), ``held`` (datagrams held for reordering), ``reordered`` (datagrams sent
after one that arrived after them), ``overflow`` (dropped on a full queue), ``no_client``
(``down`` only: from the target before any client spoke), ``tx_errors``.

The proxy runs in a background thread (:meth:`UdpProxy.start` / :meth:`UdpProxy.stop`, or
``with UdpProxy(...) as proxy:``); the command line runs it in the foreground until
SIGINT/SIGTERM (or ``--duration``) and prints the counters::

    qball-netem --listen 127.0.0.1:14600 --target 127.0.0.1:18570 --loss 0.3 --dup 0.05 \\
        --reorder 0.05 --seed 1
    # then: qball-gcs mission upload missions/paper_spiral.plan --connect udpout:127.0.0.1:14600

Timing uses the wall clock (``time.monotonic``): it is about the link, not about sim time.
"""
from __future__ import annotations

import argparse
import heapq
import logging
import math
import random
import select
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, fields
from typing import Sequence

from qball_common import cliargs as ca

__all__ = ["Impairment", "Decision", "Decider", "DirectionCounters", "UdpProxy",
           "parse_hostport", "main", "DIRECTIONS"]

log = logging.getLogger(__name__)

#: ``up``: client -> target; ``down``: target -> client.
DIRECTIONS = ("up", "down")
MAX_DATAGRAM = 65535
_READ_BURST = 256  # datagrams read from one socket per loop turn (keeps both ways served)
_IDLE_S = 0.05  # longest select() wait (the stop flag also wakes the loop at once)


# ------------------------------------------------------------------------------ impairments
@dataclass(frozen=True)
class Impairment:
    """What one direction does to datagrams (probabilities in [0, 1], times in s)."""

    loss: float = 0.0
    dup: float = 0.0
    reorder: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    max_hold_s: float = 0.05

    def __post_init__(self):
        for name in ("loss", "dup", "reorder"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
                raise ValueError(f"Impairment.{name} must be a probability in [0, 1], got {v!r}")
        for name in ("delay_s", "jitter_s", "max_hold_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and v >= 0.0):
                raise ValueError(f"Impairment.{name} must be a finite number >= 0 s, got {v!r}")

    @property
    def is_clean(self) -> bool:
        return not (self.loss or self.dup or self.reorder or self.delay_s or self.jitter_s)


@dataclass(frozen=True)
class Decision:
    """What happens to one datagram: dropped, or sent ``copies`` times (1 or 2), held for
    reordering or not, after ``delay_s``."""

    drop: bool
    copies: int
    hold: bool
    delay_s: float


class Decider:
    """The seeded decisions of one direction, one :class:`Decision` per datagram.

    Four variates are drawn per datagram (loss, dup, reorder, jitter) whatever the outcome,
    so decision n depends only on (seed, direction, n)."""

    def __init__(self, impairment: Impairment, seed: int, direction: str):
        if direction not in DIRECTIONS:
            raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
        self.impairment = impairment
        self._rng = random.Random(f"qball-netem:{int(seed)}:{direction}")

    def next(self) -> Decision:
        r = self._rng.random
        u_loss, u_dup, u_hold, u_jitter = r(), r(), r(), r()
        imp = self.impairment
        return Decision(drop=u_loss < imp.loss, copies=2 if u_dup < imp.dup else 1,
                        hold=u_hold < imp.reorder,
                        delay_s=imp.delay_s + imp.jitter_s * u_jitter)


@dataclass
class DirectionCounters:
    """Counts of one direction since start (see the module doc)."""

    received: int = 0
    forwarded: int = 0
    dropped: int = 0
    duplicated: int = 0
    held: int = 0
    reordered: int = 0
    overflow: int = 0
    no_client: int = 0
    tx_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters by name, ``received`` as ``in``."""
        return {("in" if f.name == "received" else f.name): getattr(self, f.name)
                for f in fields(self)}


class _Direction:
    """State of one direction: decisions, the hold, the send queue, counters."""

    def __init__(self, name: str, impairment: Impairment, seed: int, max_queue: int,
                 max_held: int):
        self.name = name
        self.decider = Decider(impairment, seed, name)
        self.imp = impairment
        self.counters = DirectionCounters()
        self.max_queue = max_queue
        self.max_held = max_held
        self.n_in = 0  # arrival index of the next datagram
        self.held: list[tuple[float, int, int, bytes]] = []  # (deadline, index, copies, data)
        self.queue: list[tuple[float, int, int, int, bytes]] = []  # heap: (due, order, index,
        # copy, data)
        self._order = 0
        self.max_sent_index = -1

    def _push(self, due: float, index: int, copies: int, data: bytes) -> None:
        for copy in range(copies):
            if len(self.queue) >= self.max_queue:
                self.counters.overflow += 1
                continue
            heapq.heappush(self.queue, (due, self._order, index, copy, data))
            self._order += 1

    def arrive(self, data: bytes, now: float) -> None:
        c = self.counters
        c.received += 1
        index = self.n_in
        self.n_in += 1
        d = self.decider.next()
        if d.drop:
            c.dropped += 1
            return
        if d.copies > 1:
            c.duplicated += d.copies - 1
        if d.hold and len(self.held) < self.max_held:
            c.held += 1
            self.held.append((now + self.imp.max_hold_s, index, d.copies, data))
            return
        due = now + d.delay_s
        self._push(due, index, d.copies, data)
        if self.held:  # released right after this one: it overtakes them
            held, self.held = self.held, []
            for _, h_index, h_copies, h_data in held:
                self._push(due, h_index, h_copies, h_data)

    def expire_holds(self, now: float) -> None:
        if not self.held:
            return
        keep = []
        for item in self.held:
            deadline, index, copies, data = item
            if deadline <= now:
                self._push(now + self.imp.delay_s, index, copies, data)
            else:
                keep.append(item)
        self.held = keep

    def next_event(self) -> float:
        t = self.queue[0][0] if self.queue else math.inf
        for deadline, *_ in self.held:
            t = min(t, deadline)
        return t

    def pop_due(self, now: float):
        """Yield the data of every datagram due by ``now``, in order."""
        q = self.queue
        while q and q[0][0] <= now:
            _, _, index, copy, data = heapq.heappop(q)
            if copy == 0:
                if index < self.max_sent_index:
                    self.counters.reordered += 1
                else:
                    self.max_sent_index = index
            yield data


# ------------------------------------------------------------------------------------ proxy
def _addr_text(addr) -> str:
    return f"{addr[0]}:{addr[1]}" if addr else "-"


class UdpProxy:
    """A lossy UDP proxy on ``listen`` in front of ``target`` (see the module doc).

    ``listen``: (host, port) to bind, port 0 = a free one (see :attr:`listen_address`);
    ``target``: (host, port) datagrams are forwarded to; ``up`` / ``down``: the
    :class:`Impairment` of each direction; ``seed``: seeds both directions' decisions;
    ``max_queue``: datagrams waiting per direction at most; ``max_held``: datagrams held
    for reordering per direction at most. Sockets are opened in the constructor (so the
    port is known at once); :meth:`start` runs the forwarding thread, :meth:`stop` ends it
    and closes the sockets."""

    def __init__(self, target: tuple[str, int], *, listen: tuple[str, int] = ("127.0.0.1", 0),
                 up: Impairment = Impairment(), down: Impairment = Impairment(),
                 seed: int = 0, max_queue: int = 4096, max_held: int = 64,
                 name: str = "netem"):
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ValueError(f"UdpProxy.seed must be an integer, got {seed!r}")
        if max_queue < 1 or max_held < 0:
            raise ValueError(f"UdpProxy.max_queue must be >= 1 and max_held >= 0, got "
                             f"{max_queue!r} and {max_held!r}")
        self.name = name
        self.target = (str(target[0]), int(target[1]))
        self.seed = seed
        self._dirs = {"up": _Direction("up", up, seed, max_queue, max_held),
                      "down": _Direction("down", down, seed, max_queue, max_held)}
        self.client: tuple[str, int] | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        wake_r, wake_w = socket.socketpair()
        try:
            for s in (front, back):
                try:
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
                except OSError:  # pragma: no cover - best effort
                    pass
            front.bind((listen[0], int(listen[1])))
            back_host = "127.0.0.1" if self.target[0] in ("127.0.0.1", "localhost") else ""
            back.bind((back_host, 0))
            back.connect(self.target)  # only the target's datagrams come back in
        except OSError:
            for s in (front, back, wake_r, wake_w):
                s.close()
            raise
        for s in (front, back, wake_r):
            s.setblocking(False)
        self._front, self._back = front, back
        self._wake_r, self._wake_w = wake_r, wake_w

    # --- properties ---------------------------------------------------------------------------
    @property
    def listen_address(self) -> tuple[str, int]:
        """Where clients send to (the bound address, with the real port)."""
        return self._front.getsockname()[:2]

    @property
    def upstream_address(self) -> tuple[str, int]:
        """The proxy's own address as the target sees it."""
        return self._back.getsockname()[:2]

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def closed(self) -> bool:
        """True once :meth:`stop` has closed the sockets."""
        return self._front.fileno() < 0

    @property
    def counters(self) -> dict[str, dict[str, int]]:
        """A consistent snapshot: {"up": {...}, "down": {...}}."""
        with self._lock:
            return {k: d.counters.as_dict() for k, d in self._dirs.items()}

    def impairment(self, direction: str) -> Impairment:
        return self._dirs[direction].imp

    # --- life cycle -----------------------------------------------------------------------------
    def start(self) -> "UdpProxy":
        if self.closed:
            raise RuntimeError(f"{self.name}: stopped proxies cannot be restarted")
        if self._thread is not None:
            raise RuntimeError(f"{self.name}: already started")
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-thread",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """End the thread (datagrams still queued or held are discarded) and close the
        sockets. Idempotent. Re-raises an error that ended the thread."""
        self._stop.set()
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
            if self._thread.is_alive():  # pragma: no cover - the loop waits <= 50 ms
                raise RuntimeError(f"{self.name}: the proxy thread did not stop within "
                                   f"{timeout_s} s")
        for s in (self._front, self._back, self._wake_r, self._wake_w):
            s.close()
        if self._error is not None:
            err, self._error = self._error, None
            raise RuntimeError(f"{self.name}: the proxy thread failed: {err!r}") from err

    def __enter__(self) -> "UdpProxy":
        return self.start() if self._thread is None else self

    def __exit__(self, *exc) -> None:
        self.stop()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until stopped (or ``timeout_s``); True when stopped."""
        return self._stop.wait(timeout_s)

    # --- the loop -------------------------------------------------------------------------------
    def _run(self) -> None:
        up, down = self._dirs["up"], self._dirs["down"]
        front, back, wake = self._front, self._back, self._wake_r
        rlist = [front, back, wake]
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                wait_s = min(up.next_event(), down.next_event()) - now
                wait_s = _IDLE_S if wait_s > _IDLE_S else (wait_s if wait_s > 0.0 else 0.0)
                readable = select.select(rlist, (), (), wait_s)[0]
                if self._stop.is_set():
                    break
                now = time.monotonic()
                with self._lock:
                    for sock in readable:
                        if sock is front:
                            self._read(front, up, now, from_client=True)
                        elif sock is back:
                            self._read(back, down, now, from_client=False)
                    now = time.monotonic()
                    for d in (up, down):
                        d.expire_holds(now)
                    self._send_due(up, now)
                    self._send_due(down, now)
        except BaseException as exc:  # pragma: no cover - reported by stop()
            log.exception("%s: proxy thread failed", self.name)
            self._error = exc
            self._stop.set()

    def _read(self, sock: socket.socket, d: _Direction, now: float, from_client: bool) -> None:
        for _ in range(_READ_BURST):
            try:
                data, addr = sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable from the target: keep going
                continue
            if from_client:
                if self.client != addr[:2]:
                    if self.client is not None:
                        log.info("%s: new client %s (was %s)", self.name, _addr_text(addr),
                                 _addr_text(self.client))
                    self.client = addr[:2]
            elif self.client is None:
                d.counters.received += 1
                d.counters.no_client += 1
                continue
            d.arrive(data, now)

    def _send_due(self, d: _Direction, now: float) -> None:
        if not d.queue or d.queue[0][0] > now:
            return
        c = d.counters
        if d.name == "up":
            sock, dest = self._back, None
        else:
            sock, dest = self._front, self.client
        for data in d.pop_due(now):
            try:
                if dest is None:
                    sock.send(data)
                else:
                    sock.sendto(data, dest)
                c.forwarded += 1
            except OSError:  # the target is not there (yet): UDP, keep going
                c.tx_errors += 1


# ------------------------------------------------------------------------------------- CLI
PROG = "qball-netem"


_Parser = ca.OneLineParser


def parse_hostport(text: str) -> tuple[str, int]:
    """'HOST:PORT' (HOST may be empty: 127.0.0.1) -> (host, port); ValueError otherwise."""
    host, sep, port = str(text).strip().rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) < 65536:
        raise ValueError(f"expected HOST:PORT with a port in 0..65535, got {text!r}")
    return host or "127.0.0.1", int(port)


_hostport = ca.listen_host_port


_probability = ca.probability  # the shared argument types: qball_common.cliargs
_milliseconds = ca.float_in(0.0, what="a number of ms >= 0")
_seconds = ca.float_in(0.0, lo_open=True, what="a number of s > 0")


_KNOBS = (("loss", _probability, "probability that a datagram is dropped"),
          ("dup", _probability, "probability that a datagram is sent twice"),
          ("reorder", _probability, "probability that a datagram is held back until the next "
                                    "one has passed (or --max-hold-ms)"),
          ("delay-ms", _milliseconds, "one-way delay of every datagram, ms"),
          ("jitter-ms", _milliseconds, "extra uniform random delay in [0, J] ms"))


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog=PROG,
        description="A UDP proxy that loses, duplicates, reorders and delays datagrams, per "
                    "direction, with seeded decisions: put it between two programs on the "
                    "loopback interface (clients send to --listen; it forwards to --target and "
                    "sends the replies back to the latest client). Prints its counters on "
                    "exit (SIGINT/SIGTERM or --duration).",
        epilog="Directions: 'up' = client -> target, 'down' = target -> client. --loss etc. "
               "set both; --up-loss / --down-loss etc. override one. Example, a lossy GCS "
               "link: qball-netem --listen 127.0.0.1:14600 --target 127.0.0.1:18570 --loss 0.3 "
               "then qball-gcs mission upload FILE --connect udpout:127.0.0.1:14600")
    p.add_argument("--listen", type=_hostport, default=("127.0.0.1", 0), metavar="HOST:PORT",
                   help="address to listen on (default 127.0.0.1 and a free port, printed)")
    p.add_argument("--target", type=ca.host_port, required=True, metavar="HOST:PORT",
                   help="where datagrams from the client go")
    for name, kind, text in _KNOBS:
        p.add_argument(f"--{name}", type=kind, default=0.0, metavar="X",
                       help=f"{text} (both directions; default 0)")
    for direction in DIRECTIONS:
        way = "client -> target" if direction == "up" else "target -> client"
        g = p.add_argument_group(f"{direction} only ({way})")
        for name, kind, text in _KNOBS:
            g.add_argument(f"--{direction}-{name}", type=kind, default=None, metavar="X",
                           help=f"{text}")
    p.add_argument("--max-hold-ms", type=_milliseconds, default=50.0, metavar="MS",
                   help="longest time a datagram is held back for reordering (default 50)")
    p.add_argument("--max-queue", type=ca.int_in(1, 1_000_000), default=4096, metavar="N",
                   help="datagrams waiting per direction at most; more are dropped "
                        "(default 4096)")
    p.add_argument("--seed", type=ca.seed, default=0, metavar="N",
                   help="seed of the random decisions (default 0)")
    p.add_argument("--duration", type=_seconds, default=None, metavar="S",
                   help="stop after S wall seconds (default: run until SIGINT/SIGTERM)")
    p.add_argument("--stats-every", type=_seconds, default=None, metavar="S",
                   help="also print the counters every S seconds")
    p.add_argument("--log-level", type=ca.log_level, default="WARNING", metavar="LEVEL",
                   help=f"logging level: {', '.join(ca.LOG_LEVELS)} (default WARNING)")
    return p


def _impairment(args, direction: str) -> Impairment:
    def pick(name: str) -> float:
        v = getattr(args, f"{direction}_{name.replace('-', '_')}")
        return getattr(args, name.replace("-", "_")) if v is None else v
    return Impairment(loss=pick("loss"), dup=pick("dup"), reorder=pick("reorder"),
                      delay_s=pick("delay-ms") / 1000.0, jitter_s=pick("jitter-ms") / 1000.0,
                      max_hold_s=args.max_hold_ms / 1000.0)


def format_counters(counters: dict[str, dict[str, int]]) -> str:
    """Two lines, one per direction: 'up   (client -> target): in 10 forwarded 8 ...'."""
    lines = []
    for direction in DIRECTIONS:
        way = "client -> target" if direction == "up" else "target -> client"
        c = counters[direction]
        lines.append(f"{direction:<4} ({way}): " + " ".join(f"{k} {v}" for k, v in c.items()))
    return "\n".join(lines)


def _describe(imp: Impairment) -> str:
    return (f"loss {imp.loss:g} dup {imp.dup:g} reorder {imp.reorder:g} delay "
            f"{imp.delay_s * 1e3:g} ms jitter {imp.jitter_s * 1e3:g} ms")


def main(argv: Sequence[str] | None = None) -> int:
    args = ca.parse_or_code(build_parser(), argv)
    if isinstance(args, int):  # --help (0) or a usage error (2)
        return args
    logging.basicConfig(level=args.log_level, format="%(name)s: %(message)s")
    try:
        up, down = _impairment(args, "up"), _impairment(args, "down")
    except ValueError as exc:  # pragma: no cover - the argument types check the ranges
        print(f"{PROG}: error: {exc} (see --help)", file=sys.stderr)
        return 2
    try:
        proxy = UdpProxy(args.target, listen=args.listen, up=up, down=down, seed=args.seed,
                         max_queue=args.max_queue, name=PROG)
    except OSError as exc:
        print(f"{PROG}: error: cannot listen on {_addr_text(args.listen)} or reach "
              f"{_addr_text(args.target)}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def _on_signal(signum, _frame):
        stop.set()

    previous = {sig: signal.signal(sig, _on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        proxy.start()
        print(f"{PROG}: listening on {_addr_text(proxy.listen_address)}, forwarding to "
              f"{_addr_text(proxy.target)} from {_addr_text(proxy.upstream_address)}; "
              f"up: {_describe(up)}; down: {_describe(down)}; seed {args.seed}", flush=True)
        deadline = math.inf if args.duration is None else time.monotonic() + args.duration
        next_stats = math.inf if args.stats_every is None else \
            time.monotonic() + args.stats_every
        while not stop.is_set():
            now = time.monotonic()
            if now >= deadline:
                break
            if now >= next_stats:
                print(format_counters(proxy.counters), flush=True)
                next_stats = now + args.stats_every
            stop.wait(min(deadline, next_stats, now + 0.5) - now)
        counters = proxy.counters
    finally:
        proxy.stop()
        for sig, h in previous.items():
            signal.signal(sig, h)
    print(f"{PROG}: stopped; counters:\n{format_counters(counters)}", flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
