"""The autopilot's zenoh edge: controller internals out (errors, disturbance estimates, RBF
weight norms, saturation, setpoints, motor commands, the estimate), never in the way of control.

The only module in :mod:`autopilot` that speaks zenoh (keys, schemas, settings: also
``docs/ZENOH.md``). It does not import :mod:`sitl` (the two share only the wire). Like the
simulator's bus, an :class:`AutopilotBus` never blocks or slows its owner: the constructor
returns at once and a background thread opens the session (retrying every ``retry_s`` while no
router answers); :meth:`AutopilotBus.publish_step` copies one row into a bounded drop-oldest
ring at ``ctrl_rate_hz`` of sim time (about 1-2 us; a compare otherwise) and the thread sends
the ring as ``qball.autopilot.ctrl/3`` batches.

Keys (``<sysid>`` = MAVLink system id 1+i)::

    qball/<sysid>/autopilot/ctrl     qball.autopilot.ctrl/3 (binary batch)   autopilot -> anyone
    qball/<sysid>/autopilot/status   qball.autopilot.status/1 (JSON)         autopilot -> anyone
    qball/<sysid>/autopilot/alive    liveliness token while the bus is up

Binary batch: one byte ``n`` = length of the schema name, the schema name in ASCII, ``<HH``
(records, float64 values per record), the records as little-endian float64 laid out as
:data:`CTRL_FIELDS` (56 values; frames and units of :mod:`autopilot.control.layout`: world ENU,
body FLU, SI). Readers check the schema name and may ignore values past the ones they know.

Status JSON: ``{"schema": "qball.autopilot.status/1", "t_s": ..., ...}`` with whatever fields
the owner passes (mode, armed, controller, est_ok ...), at most ``status_rate_hz`` per wall
second.
"""
from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from qball_common.bus import (DEFAULT_ENDPOINT, MAX_BATCH_RECORDS, ThreadedPublisher,
                              decode_batch, encode_batch, open_session)
from qball_common.bus_schema import (CTRL_FIELDS, CTRL_SLICES, CTRL_WIDTH, FLAG_ARMED,
                                     FLAG_EST_OK, SCHEMA_CTRL, SCHEMA_STATUS, decode_ctrl)

from .control import layout as cl

__all__ = ["AutopilotBus", "AutopilotBusSettings", "AutopilotBusStats",
           # re-exported from qball_common.bus and qball_common.bus_schema
           "DEFAULT_ENDPOINT", "MAX_BATCH_RECORDS", "decode_batch", "encode_batch",
           "open_session", "CTRL_FIELDS", "CTRL_SLICES", "CTRL_WIDTH", "FLAG_ARMED",
           "FLAG_EST_OK", "SCHEMA_CTRL", "SCHEMA_STATUS", "decode_ctrl"]

log = logging.getLogger(__name__)

_D0 = 1  # record offset of D
_U0 = _D0 + cl.N_DIAG
_E0 = _U0 + 4
_F0 = _E0 + cl.N_EST
assert _F0 == CTRL_WIDTH - 1 and CTRL_SLICES["flags"].start == _F0



@dataclass(frozen=True)
class AutopilotBusSettings:
    """Settings of :class:`AutopilotBus` (rates in sim time unless named wall)."""
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    mode: str = "client"  # "client" (joins a router) or "peer"
    ctrl_rate_hz: float = 100.0  # controller-internals records per second of sim time
    status_rate_hz: float = 2.0  # status messages per wall second at most
    ring_samples: int = 4096  # records buffered for the publisher thread (drop-oldest)
    flush_s: float = 0.05  # publisher thread period, wall s (batches of 50 ms at most)
    retry_s: float = 2.0

    def validate(self) -> None:
        if self.mode not in ("client", "peer"):
            raise ValueError(f"mode must be 'client' or 'peer', got {self.mode!r}")
        if not self.connect:
            raise ValueError("connect needs at least one endpoint, e.g. tcp/127.0.0.1:7447")
        for name in ("ctrl_rate_hz", "status_rate_hz", "flush_s", "retry_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v!r}")
        if self.ring_samples < 1:
            raise ValueError(f"ring_samples must be >= 1, got {self.ring_samples}")


@dataclass
class AutopilotBusStats:
    ctrl_samples: int = 0
    ctrl_published: int = 0
    ctrl_dropped: int = 0
    status_published: int = 0
    publish_errors: int = 0
    session_opens: int = 0


class AutopilotBus(ThreadedPublisher):
    """Publishes one flight core's internals (see the module docstring).

    >>> bus = AutopilotBus(sysid=1)
    >>> ok = core.step(S, R, armed)
    >>> bus.publish_step(t_s, core, armed=armed, est_ok=ok)
    >>> bus.publish_status(t_s, mode="MISSION", armed=True)   # throttled to status_rate_hz
    >>> bus.close()
    """

    unaffected = "control is not affected"

    def __init__(self, sysid: int = 1, settings: AutopilotBusSettings | None = None, *,
                 enabled: bool = True):
        self.sysid = int(sysid)
        self.settings = settings or AutopilotBusSettings()
        self.settings.validate()
        self.enabled = enabled
        self.stats = AutopilotBusStats()
        self.prefix = f"qball/{self.sysid}/autopilot"
        # single-producer rings (the owner writes row w % n, then advances w)
        n = self._n = self.settings.ring_samples
        self._ring_d = np.zeros((n, cl.N_DIAG))
        self._ring_u = np.zeros((n, 4))
        self._ring_e = np.zeros((n, cl.N_EST))
        self._ring_t = np.zeros(n)
        self._ring_f = np.zeros(n)
        self._w = 0
        self._r = 0
        self._period_s = 1.0 / self.settings.ctrl_rate_hz
        self._next_t = -math.inf
        self._status = None
        self._next_status_wall = 0.0
        self._start(enabled, f"autopilot-bus-{self.sysid}")

    # --- owner thread (hot path) ---------------------------------------------------------------
    def publish_step(self, t_s: float, core, *, armed: bool, est_ok: bool) -> None:
        """Record the flight core's internals after a control step, if one is due
        (``ctrl_rate_hz`` of sim time). ``core``: anything with ``D``, ``u``, ``E`` arrays in
        the :mod:`autopilot.control.layout` layout (a :class:`autopilot.core.FlightCore`)."""
        if not self.enabled:
            return
        ahead = self._next_t - t_s
        if ahead > 0.0:
            if ahead <= self._period_s:
                return
            self._next_t = -math.inf  # sim time went back (SITL restarted): restart the grid
        nxt = self._next_t + self._period_s
        self._next_t = nxt if nxt > t_s else t_s + self._period_s - 1e-9
        i = self._w % self._n
        self._ring_d[i] = core.D
        self._ring_u[i] = core.u
        self._ring_e[i] = core.E
        self._ring_t[i] = t_s
        self._ring_f[i] = (FLAG_ARMED if armed else 0) | (FLAG_EST_OK if est_ok else 0)
        self._w += 1
        self.stats.ctrl_samples += 1

    def publish_status(self, t_s: float, *, force: bool = False, **fields) -> None:
        """Queue a status message (JSON-able ``fields``) unless one went out less than
        1/``status_rate_hz`` wall seconds ago (``force`` sends anyway, e.g. on a mode change)."""
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now < self._next_status_wall:
            return
        self._next_status_wall = now + 1.0 / self.settings.status_rate_hz
        msg = {"schema": SCHEMA_STATUS, "t_s": float(t_s)}
        msg.update(fields)
        self._status = msg

    # --- zenoh side ----------------------------------------------------------------------------
    def _declare(self, session):
        import zenoh

        block = zenoh.CongestionControl.BLOCK
        rel = zenoh.Reliability.RELIABLE
        pubs = {
            "ctrl": session.declare_publisher(
                f"{self.prefix}/ctrl", congestion_control=block, reliability=rel,
                encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(SCHEMA_CTRL)),
            "status": session.declare_publisher(
                f"{self.prefix}/status", congestion_control=block, reliability=rel,
                encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(SCHEMA_STATUS)),
        }
        keep = [session.liveliness().declare_token(f"{self.prefix}/alive")]
        return pubs, keep

    def _drain(self) -> np.ndarray | None:
        """Records written since the last drain, oldest first (no lock: rows the owner may
        have overwritten while they were copied are dropped and counted)."""
        w, r, n = self._w, self._r, self._n
        if w == r:
            return None
        if w - r > n:
            self.stats.ctrl_dropped += w - r - n
            r = w - n
        i0, i1 = r % n, w % n
        idx = slice(i0, i1) if i0 < i1 else np.arange(r, w) % n  # a slice when contiguous
        rec = np.empty((w - r, CTRL_WIDTH))
        rec[:, 0] = self._ring_t[idx]
        rec[:, _D0:_U0] = self._ring_d[idx]
        rec[:, _U0:_E0] = self._ring_u[idx]
        rec[:, _E0:_F0] = self._ring_e[idx]
        rec[:, _F0] = self._ring_f[idx]
        lapped = self._w - n - r
        if lapped > 0:
            self.stats.ctrl_dropped += min(lapped, len(rec))
            rec = rec[lapped:]
        self._r = w
        return rec if len(rec) else None

    def _flush(self, pubs) -> None:
        if pubs is None:  # offline: nothing to copy, just count
            w = self._w
            self.stats.ctrl_dropped += w - self._r
            self._r = w
        else:
            rows = self._drain()
            if rows is not None:
                for i in range(0, len(rows), MAX_BATCH_RECORDS):
                    part = rows[i:i + MAX_BATCH_RECORDS]
                    if self._put(pubs["ctrl"], encode_batch(SCHEMA_CTRL, part)):
                        self.stats.ctrl_published += len(part)
                    else:
                        self.stats.ctrl_dropped += len(part)
        msg, self._status = self._status, None
        if msg is not None and pubs is not None:
            if self._put(pubs["status"], json.dumps(msg).encode()):
                self.stats.status_published += 1
