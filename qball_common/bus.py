"""What every zenoh participant shares: the default endpoint, the binary batch layout of the
high-rate streams, how a session is opened (explicit endpoints, multicast scouting off), and
the background publisher thread of the simulator's and the autopilot's bus edges
(:class:`ThreadedPublisher`). The payload schemas are :mod:`qball_common.bus_schema`.

Binary batch: one byte with the length of the schema name, the schema name (ASCII), ``<HH``
(record count, values per record), then the records as little-endian float64, row-major.
"""
from __future__ import annotations

import json
import logging
import re
import struct
import threading
import time

import numpy as np

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
MAX_BATCH_RECORDS = 256  # records per put (a larger backlog goes out in several puts)

_COUNTS = struct.Struct("<HH")
_ENDPOINT_RE = re.compile(
    r"^(tcp|udp|tls|quic|ws)/(\[[0-9a-fA-F:.]+\]|[A-Za-z0-9_.\-]+):(\d{1,5})$")


def parse_endpoint(text: str) -> str:
    """``tcp/HOST:PORT`` (or udp/tls/quic/ws), validated; ValueError says what is expected."""
    t = text.strip()
    m = _ENDPOINT_RE.match(t)
    if not m or not 0 <= int(m.group(3)) <= 65535:
        raise ValueError(f"expected a zenoh endpoint like tcp/127.0.0.1:7447, got {text!r}")
    return t


def encode_batch(schema: str, records: np.ndarray) -> bytes:
    """The binary batch of ``records`` (n, width) under ``schema`` (module doc)."""
    name = schema.encode("ascii")
    rec = np.ascontiguousarray(records, dtype="<f8")
    n, width = rec.shape
    return bytes((len(name),)) + name + _COUNTS.pack(n, width) + rec.tobytes()


def decode_batch(payload: bytes, schema: str) -> np.ndarray:
    """(n, width) float64 records of a binary batch; ValueError when it is not ``schema``."""
    data = bytes(payload)
    if not data:
        raise ValueError("empty payload")
    k = data[0]
    got = data[1:1 + k].decode("ascii", "replace")
    if got != schema:
        raise ValueError(f"payload schema is {got!r}, expected {schema!r}")
    off = 1 + k
    if len(data) < off + _COUNTS.size:
        raise ValueError("truncated batch header")
    n, width = _COUNTS.unpack_from(data, off)
    off += _COUNTS.size
    if len(data) != off + 8 * n * width:
        raise ValueError(f"batch of {n} x {width} values has {len(data) - off} bytes")
    return np.frombuffer(data, dtype="<f8", offset=off).reshape(n, width)


_RUST_SOURCE = re.compile(r"\s+at \S+\.rs:\d+\.?\s*$")


def zenoh_error_text(exc: BaseException) -> str:
    """A zenoh error's message without the library's own source location (zenoh appends the
    path and line of its Rust source, e.g. "... not known at /.../lib.rs:62.")."""
    return _RUST_SOURCE.sub("", str(exc)) or type(exc).__name__


def open_session(mode: str, connect, listen=()):
    """A zenoh session in ``mode`` ("client", "peer" or "router") with explicit ``connect``
    endpoints and multicast scouting off; peers and routers listen on ``listen``, or on an
    ephemeral loopback port (never on every interface by default)."""
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen or mode != "client":
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen) or ["tcp/127.0.0.1:0"]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(cfg)


class ThreadedPublisher:
    """A zenoh session owned by a background thread, so that its owner is never blocked.

    The thread opens the session (retrying every ``settings.retry_s`` while no router answers;
    an absent or dead bus costs nothing but the thread), then every ``settings.flush_s`` calls
    :meth:`_flush` with the declared publishers (``None`` while offline, so a subclass can count
    what it drops); on :meth:`close` it flushes once more, undeclares and closes the session.
    Every put goes through :meth:`_put`, which never raises.

    A subclass sets ``prefix``, ``settings`` (``mode``, ``connect``, ``flush_s``, ``retry_s``)
    and ``stats`` (``session_opens``, ``publish_errors``), fills its rings, then calls
    :meth:`_start`; it implements :meth:`_declare` and :meth:`_flush`.
    """

    #: what the offline warning says is not affected
    unaffected = "the owner is not affected"

    def _start(self, enabled: bool, thread_name: str) -> None:
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._thread = None
        if enabled:
            self._thread = threading.Thread(target=self._run, name=thread_name, daemon=True)
            self._thread.start()

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def wait_connected(self, timeout_s: float) -> bool:
        """Wait (wall clock, bounded) until the session is open; True when it is."""
        return self._connected.wait(timeout_s)

    def close(self, timeout_s: float = 2.0) -> None:
        """Flush what is queued (bounded), close the session, join the thread (bounded)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.warning("zenoh bus thread did not stop within %.1f s (left as daemon)",
                            timeout_s)
            self._thread = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # --- for the subclass ------------------------------------------------------------------
    def _declare(self, session):
        """(publishers by name, things to undeclare at the end) of an open ``session``."""
        raise NotImplementedError

    def _flush(self, pubs) -> None:
        """Send what the owner queued (``pubs`` None while offline)."""
        raise NotImplementedError

    # --- the thread ------------------------------------------------------------------------
    def _open(self):
        session = open_session(self.settings.mode, self.settings.connect)
        try:
            pubs, keep = self._declare(session)
        except Exception:
            session.close()
            raise
        return session, pubs, keep

    def _run(self) -> None:
        session = pubs = keep = None
        next_try = 0.0
        warned = False
        try:
            while True:
                stopping = self._stop.is_set()
                now = time.monotonic()
                if session is None and not stopping and now >= next_try:
                    try:
                        session, pubs, keep = self._open()
                        self.stats.session_opens += 1
                        self._connected.set()
                        log.info("zenoh bus up: %s/** via %s", self.prefix,
                                 ", ".join(self.settings.connect))
                    except Exception as exc:  # noqa: BLE001 - any failure: stay offline, retry
                        next_try = now + self.settings.retry_s
                        if not warned:
                            log.warning("zenoh bus offline (%s); retrying every %.0f s, %s",
                                        zenoh_error_text(exc), self.settings.retry_s, self.unaffected)
                            warned = True
                self._flush(pubs)
                if stopping:
                    break
                self._stop.wait(self.settings.flush_s)
        finally:
            self._connected.clear()
            if session is not None:
                for k in keep or ():
                    try:
                        k.undeclare()
                    except Exception:  # noqa: BLE001
                        pass
                try:
                    session.close()
                except Exception:  # noqa: BLE001
                    pass

    def _put(self, pub, data: bytes) -> bool:
        try:
            pub.put(data)
            return True
        except Exception as exc:  # noqa: BLE001 - a failing put must never reach the owner
            self.stats.publish_errors += 1
            if self.stats.publish_errors == 1:
                log.warning("zenoh put failed: %s", zenoh_error_text(exc))
            return False
