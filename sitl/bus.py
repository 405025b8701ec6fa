"""The simulator's zenoh edge: truth and wind out, wind and gust commands in.

This is the only module in :mod:`sitl` that speaks zenoh (keys, schemas and settings: also
``docs/ZENOH.md``). A :class:`SimBus` never blocks or slows its owner:

* the constructor returns at once; a background thread opens the zenoh session (and keeps
  retrying every ``retry_s`` while no router answers), so an absent or dead bus costs nothing
  but that thread;
* :meth:`SimBus.publish` (call it after every step) copies the raw state into a bounded
  drop-oldest ring at ``truth_rate_hz`` of sim time (about 1 us per sample; a no-op
  otherwise). The thread turns the ring into ``qball.truth/1`` batches and puts them, so a
  slow, stalled or absent subscriber or router only ever drops the oldest samples (counted in
  :attr:`SimBus.stats`);
* commands arrive on zenoh's own threads, are validated there and queued (bounded); the owner
  applies them between steps with :meth:`SimBus.apply_pending` (a no-op when nothing is queued),
  so the simulator is only ever touched by its own thread. Each command is answered on the ack
  key.

Keys (``<sysid>`` = MAVLink system id 1+i of instance i)::

    qball/<sysid>/sim/truth     qball.truth/1 (binary batch, below)      SITL -> anyone
    qball/<sysid>/sim/wind      qball.wind/1 (JSON)                       SITL -> anyone
    qball/<sysid>/sim/cmd/wind  qball.cmd.wind/1 (JSON)                   anyone -> SITL
    qball/<sysid>/sim/cmd/gust  qball.cmd.gust/1 (JSON)                   anyone -> SITL
    qball/<sysid>/sim/ack       qball.ack/1 (JSON), one per command       SITL -> anyone
    qball/<sysid>/sim/alive     liveliness token while the bus is up

Frames and units: README "Conventions" (world ENU z up, body FLU, SI; wind directions are
``direction_to_deg``, the direction the air moves toward, from +x toward +y, as in
:meth:`Simulator.set_wind`; MAVLink's compass "from" convention stays in :mod:`sitl.simcontrol`).

Binary batch (``qball.truth/1``): one byte ``n`` = length of the schema name, the schema name in
ASCII, ``<HH`` (number of records, float64 values per record), then the records as
little-endian float64, each laid out as :data:`TRUTH_FIELDS` (38 values). A reader must check the
schema name and may ignore values past the ones it knows (a later ``/1`` may append fields; a
change of meaning bumps the version).

JSON payloads carry ``"schema"``. Commands::

    {"schema": "qball.cmd.wind/1", "id": "w1", "mean_speed_m_s": 6.7, "direction_to_deg": 30.0,
     "turbulence_scale": 1.0, "onset_s": 0.0}                       # any non-empty subset
    {"schema": "qball.cmd.gust/1", "id": "g1", "peak_m_s": 3.0, "direction_to_deg": 90.0,
     "rise_s": 0.5, "hold_s": 1.0, "delay_s": 0.0}                  # or "flight_time_s"

Times: in a SITL (qball-sitl --zenoh) ``onset_s`` and ``flight_time_s`` are flight time since
arming, as everywhere a user gives a time (:mod:`sitl.flightclock`); ``delay_s`` is sim seconds
from now; ``start_s`` (an absolute sim time) is for scripts that step a Simulator themselves.
A gust at a flight time given before the arming is acknowledged with ``"start_s": null``.

``id`` is optional (a string the ack echoes). Reliable delivery: publishers of commands should
use ``Reliability.RELIABLE`` and ``CongestionControl.BLOCK`` (``gcs_tools.bus_common`` does) and
may wait for the ack; this module publishes everything with BLOCK from its own thread (a
blocked put stalls only that thread; the ring then drops the oldest samples).
"""
from __future__ import annotations

import collections
import json
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from qball_common.bus import (DEFAULT_ENDPOINT, MAX_BATCH_RECORDS, ThreadedPublisher,
                              decode_batch, encode_batch, open_session)
from qball_common.bus_schema import (  # the schemas (defined there, for every reader)
    FLAG_ON_GROUND, FLAG_PAYLOAD_ON_GROUND, FLAG_ROPE_TAUT, GUST_COMMAND_KEYS, GUST_DEFAULTS,
    SCHEMA_ACK, SCHEMA_CMD_GUST, SCHEMA_CMD_WIND, SCHEMA_TRUTH, SCHEMA_WIND, TRUTH_FIELDS,
    ID_MAX_CHARS, TRUTH_SLICES, TRUTH_WIDTH, WIND_COMMAND_KEYS, decode_truth, parse_command)
from qball_common.wind import GUST_TIME_MAX_S

from . import layout as ly

__all__ = ["SimBus", "SimBusSettings", "SimBusStats", "truth_records", "WIND_MAX_WALL_HZ",
           # re-exported from qball_common.bus and qball_common.bus_schema
           "DEFAULT_ENDPOINT", "MAX_BATCH_RECORDS", "decode_batch", "encode_batch",
           "open_session", "FLAG_ON_GROUND", "FLAG_PAYLOAD_ON_GROUND", "FLAG_ROPE_TAUT",
           "GUST_COMMAND_KEYS", "GUST_DEFAULTS", "SCHEMA_ACK", "SCHEMA_CMD_GUST",
           "SCHEMA_CMD_WIND", "SCHEMA_TRUTH", "SCHEMA_WIND", "TRUTH_FIELDS", "TRUTH_SLICES",
           "TRUTH_WIDTH", "WIND_COMMAND_KEYS", "decode_truth", "parse_command"]

log = logging.getLogger(__name__)


WIND_MAX_WALL_HZ = 20.0  # wind messages per wall second at most (faster-than-real-time runs)



# --- payload encoding --------------------------------------------------------------------------

def _direct_columns() -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """((record columns, state columns), (record columns, aux columns)) of the fields that
    are copied as they are."""
    S = TRUTH_SLICES
    from_x = (("pos_enu_m", ly.X_POS), ("vel_enu_m_s", ly.X_VEL), ("quat_wxyz", ly.X_QUAT),
              ("omega_flu_rad_s", ly.X_OMEGA), ("thrust_n", ly.X_THRUST),
              ("payload_pos_enu_m", ly.X_PPOS), ("payload_vel_enu_m_s", ly.X_PVEL))
    from_a = (("accel_enu_m_s2", ly.A_ACCEL), ("rope_tension_n", ly.A_TENSION),
              ("wind_enu_m_s", ly.A_WIND), ("mean_wind_enu_m_s", ly.A_MEAN_WIND))
    out = []
    for pairs in (from_x, from_a):
        dst, src = [], []
        for name, first in pairs:
            sl = S[name]
            dst.extend(range(sl.start, sl.stop))
            src.extend(range(first, first + sl.stop - sl.start))
        out.append((np.array(dst), np.array(src)))
    return out[0], out[1]


(_X_DST, _X_SRC), (_A_DST, _A_SRC) = _direct_columns()
_ALPHA, _BETA, _SWING, _FLAGS = (TRUTH_SLICES[k].start for k in
                                 ("alpha_rad", "beta_rad", "swing_rad", "flags"))


def truth_records(X: np.ndarray, A: np.ndarray, dt_s: float, ground: bool) -> np.ndarray:
    """Wire records (n, TRUTH_WIDTH) from n raw samples: state vectors ``X`` (n, N_STATE) and
    auxiliary outputs ``A`` (n, N_AUX) as the simulator holds them (vectorised)."""
    out = np.empty((X.shape[0], TRUTH_WIDTH))
    out[:, _X_DST] = X[:, _X_SRC]
    out[:, _A_DST] = A[:, _A_SRC]
    out[:, 0] = X[:, ly.X_STEP] * dt_s
    d = X[:, ly.X_PPOS:ly.X_PPOS + 3] - X[:, ly.X_POS:ly.X_POS + 3]
    dist = np.sqrt(np.einsum("ij,ij->i", d, d))
    ok = dist >= 1e-9
    alpha = np.where(ok, np.arctan2(d[:, 1], -d[:, 2]), 0.0)
    beta = np.where(ok, np.arcsin(np.clip(d[:, 0] / np.where(ok, dist, 1.0), -1.0, 1.0)), 0.0)
    out[:, _ALPHA] = alpha
    out[:, _BETA] = beta
    out[:, _SWING] = np.arccos(np.clip(np.cos(alpha) * np.cos(beta), -1.0, 1.0))
    flags = (A[:, ly.A_TAUT] > 0.5) * FLAG_ROPE_TAUT
    if ground:
        flags = (flags + (X[:, ly.X_POS + 2] <= 1e-9) * FLAG_ON_GROUND
                 + (X[:, ly.X_PPOS + 2] <= 1e-9) * FLAG_PAYLOAD_ON_GROUND)
    out[:, _FLAGS] = flags
    return out


# --- the bus ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SimBusSettings:
    """Settings of :class:`SimBus` (rates in sim time unless named wall)."""
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)  # explicit endpoints, e.g. a qball-router
    mode: str = "client"  # "client" (joins a router) or "peer"
    truth_rate_hz: float = 100.0  # truth samples per second of sim time
    wind_rate_hz: float = 10.0  # wind messages per second of sim time (and after each command)
    max_truth_wall_hz: float | None = None  # optional cap in wall time (None: every sample)
    ring_samples: int = 4096  # truth samples buffered for the publisher thread (drop-oldest)
    command_queue: int = 64  # commands waiting for apply_pending (further ones are refused)
    flush_s: float = 0.05  # publisher thread period, wall s (batches of 50 ms at most)
    retry_s: float = 2.0  # session (re)open interval while no router answers, wall s

    def validate(self) -> None:
        if self.mode not in ("client", "peer"):
            raise ValueError(f"mode must be 'client' or 'peer', got {self.mode!r}")
        if not self.connect:
            raise ValueError("connect needs at least one endpoint, e.g. tcp/127.0.0.1:7447")
        for name in ("truth_rate_hz", "wind_rate_hz", "flush_s", "retry_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v!r}")
        if self.max_truth_wall_hz is not None and not self.max_truth_wall_hz > 0:
            raise ValueError(f"max_truth_wall_hz must be > 0 or None, "
                             f"got {self.max_truth_wall_hz!r}")
        for name in ("ring_samples", "command_queue"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


@dataclass
class SimBusStats:
    truth_samples: int = 0  # samples taken by publish()
    truth_published: int = 0  # samples put on the bus
    truth_dropped: int = 0  # ring overflow or no session: never sent
    wind_published: int = 0
    commands_received: int = 0
    commands_applied: int = 0
    commands_rejected: int = 0
    publish_errors: int = 0
    session_opens: int = 0
    extra: dict = field(default_factory=dict)


class SimBus(ThreadedPublisher):
    """Zenoh publisher/command receiver for one simulator (see the module docstring); the
    session thread is :class:`qball_common.bus.ThreadedPublisher`'s.

    >>> bus = SimBus(sysid=1)                       # returns at once, connects in the background
    >>> while flying:
    ...     sim.step_and_read(u, 4)
    ...     bus.after_step(sim)                     # = bus.publish(sim); bus.apply_pending(sim)
    >>> bus.close()
    """

    unaffected = "the flight is not affected"

    def __init__(self, sysid: int = 1, settings: SimBusSettings | None = None, *,
                 enabled: bool = True):
        self.sysid = int(sysid)
        self.settings = settings or SimBusSettings()
        self.settings.validate()
        self.enabled = enabled
        self.stats = SimBusStats()
        s = self.settings
        self.prefix = f"qball/{self.sysid}/sim"
        # single-producer ring of raw samples (the owner writes, the bus thread reads)
        self._n = s.ring_samples
        self._ring_x = np.zeros((self._n, ly.N_STATE))
        self._ring_a = np.zeros((self._n, ly.N_AUX))
        self._w = 0  # samples written (monotonic)
        self._r = 0  # samples consumed
        self._countdown = 0  # calls of publish() until the next check
        self._armed = 0  # the countdown last set
        self._due = 0.0  # physics step of the next sample
        self._last_check = 0.0
        self._last_sample = -1.0
        self._truth_every = None  # physics steps between samples, from the first sim seen
        self._wind_every = None
        self._next_wind_step = -1.0
        self._next_wind_wall = 0.0
        self._wall_period = (1.0 / s.max_truth_wall_hz) if s.max_truth_wall_hz else 0.0
        self._next_wall = 0.0
        self._dt_s = None
        self._ground = True
        self._wind_msgs: collections.deque = collections.deque(maxlen=4)
        self._commands: collections.deque = collections.deque()
        self._clock = None  # the flight clock of the SITL that steps it (apply_pending)
        self._acks: collections.deque = collections.deque(maxlen=256)
        self._start(enabled, f"sim-bus-{self.sysid}")

    # --- owner thread (hot path) ---------------------------------------------------------------
    def publish(self, sim) -> None:
        """Take a truth sample if one is due (``truth_rate_hz`` of sim time); call it after
        every step. Cheap: a countdown of calls between samples (about 0.1 us), a copy of the
        raw state into the ring when a sample is due (about 1 us)."""
        self._countdown -= 1
        if self._countdown > 0:
            return
        self._check(sim)

    def _check(self, sim) -> None:
        if not self.enabled:
            self._countdown = 1 << 62
            return
        step = float(sim.X[ly.X_STEP])
        if self._truth_every is None:
            self._attach(sim)
            self._due = self._next_wind_step = step
            self._last_check = step
        # physics steps per call since the last check: how many calls until the next due time
        per_call = (step - self._last_check) / self._armed if self._armed else 0.0
        self._last_check = step
        if step < self._last_sample:  # sim time went back (simulator reset): restart the grid
            self._due = self._next_wind_step = step
        elif step > self._due + self._truth_every:  # a jump forward: restart the grid too
            self._due = step
        if step < self._due:  # early: the step size shrank; wait for the due time
            self._arm(per_call, step)
            return
        self._due += self._truth_every
        self._last_sample = step
        self._arm(per_call, step)
        if self._wall_period:
            now = time.monotonic()
            if now < self._next_wall:
                return
            self._next_wall = now + self._wall_period
        i = self._w % self._n
        self._ring_x[i] = sim.X
        self._ring_a[i] = sim.aux
        self._w += 1  # publishes the row to the consumer (single producer, GIL-ordered)
        self.stats.truth_samples += 1
        if step >= self._next_wind_step:
            nxt = self._next_wind_step + self._wind_every
            self._next_wind_step = nxt if nxt > step else step + self._wind_every
            now = time.monotonic()
            if now >= self._next_wind_wall:  # unpaced runs: at most WIND_MAX_WALL_HZ
                self._next_wind_wall = now + 1.0 / WIND_MAX_WALL_HZ
                self._queue_wind(sim)

    def _arm(self, per_call: float, step: float) -> None:
        n = math.ceil((self._due - step) / per_call - 1e-9) if per_call > 0.0 else 1
        self._armed = n if n > 1 else 1
        self._countdown = self._armed

    def apply_pending(self, sim, clock=None) -> int:
        """Apply the queued wind/gust commands to ``sim`` (call between steps, on the thread
        that steps it). Returns the number applied or rejected. ``clock``: the
        :class:`sitl.flightclock.FlightClock` of a SITL, which places ``onset_s`` and
        ``flight_time_s`` in flight time (without one, ``onset_s`` is sim time and
        ``flight_time_s`` is refused)."""
        if clock is not None:
            self._clock = clock  # (the published settings place the onset on it too)
        if not self._commands:
            return 0
        done = 0
        while self._commands and done < 64:
            cmd = self._commands.popleft()
            done += 1
            a = cmd["args"]
            ack = {"schema": SCHEMA_ACK, "id": cmd["id"], "command": cmd["kind"], "ok": True,
                   "t_s": sim.t_s}
            try:
                if cmd["kind"] == "wind":
                    if clock is not None and "onset_s" in a:
                        a = dict(a)
                        clock.set_wind_onset(a.pop("onset_s"))
                    if a:
                        sim.set_wind(**a)
                    ack["wind"] = _settings(sim, clock)
                else:
                    shape = {k: a[k] for k in ("peak_m_s", "direction_to_deg", "rise_s",
                                               "hold_s")}
                    if "flight_time_s" in a:
                        if clock is None:
                            raise ValueError("flight_time_s needs a SITL (its flight clock)")
                        ack["start_s"] = clock.gust_at_flight_time(a["flight_time_s"], **shape)
                    else:
                        start = (a["start_s"] if "start_s" in a
                                 else sim.t_s + a.get("delay_s", 0.0))
                        if start > sim.t_s + GUST_TIME_MAX_S:
                            raise ValueError(f"start_s must be at most {GUST_TIME_MAX_S:g} s "
                                             f"after the sim time {sim.t_s:.3f} s, got {start}")
                        ack["start_s"] = sim.trigger_gust(start_s=start, **shape)
                self.stats.commands_applied += 1
                log.info("t=%.3f s: bus %s command applied: %s", sim.t_s, cmd["kind"], a)
            except ValueError as exc:
                ack.update(ok=False, error=str(exc))
                self.stats.commands_rejected += 1
                log.warning("t=%.3f s: bus %s command rejected: %s", sim.t_s, cmd["kind"], exc)
            self._acks.append(ack)
        if self._truth_every is not None:
            self._queue_wind(sim)
        return done

    def after_step(self, sim) -> None:
        """:meth:`publish` then :meth:`apply_pending`: the one call per step for an owner."""
        self._countdown -= 1
        if self._countdown <= 0:
            self._check(sim)
        if self._commands:
            self.apply_pending(sim)

    # --- helpers of the owner thread ---------------------------------------------------------
    def _attach(self, sim) -> None:
        rate = sim.cfg.sim.physics_rate_hz
        self._dt_s = sim.dt_s
        self._ground = bool(sim.cfg.environment.ground)
        self._truth_every = max(1.0, round(rate / self.settings.truth_rate_hz))
        self._wind_every = max(1.0, round(rate / self.settings.wind_rate_hz))

    def _queue_wind(self, sim) -> None:
        aux = sim.aux
        self._wind_msgs.append({
            "schema": SCHEMA_WIND, "t_s": sim.t_s,
            "wind_enu_m_s": aux[ly.A_WIND:ly.A_WIND + 3].tolist(),
            "mean_wind_enu_m_s": aux[ly.A_MEAN_WIND:ly.A_MEAN_WIND + 3].tolist(),
            "settings": _settings(sim, self._clock)})

    # --- zenoh side ----------------------------------------------------------------------------
    def _on_command(self, sample) -> None:
        """zenoh thread: validate and queue (never touches the simulator)."""
        self.stats.commands_received += 1
        kind = str(sample.key_expr).rsplit("/", 1)[-1]
        try:
            cmd = parse_command(kind, sample.payload.to_bytes())
        except ValueError as exc:
            self.stats.commands_rejected += 1
            cid = None
            try:
                cid = json.loads(sample.payload.to_bytes()).get("id")
            except Exception:  # noqa: BLE001 - the id is best effort on a malformed command
                pass
            ok_id = isinstance(cid, str) and len(cid) <= ID_MAX_CHARS  # (never echo a huge id)
            self._acks.append({"schema": SCHEMA_ACK, "id": cid if ok_id else None,
                               "command": kind, "ok": False, "error": str(exc)})
            log.warning("bus command on %s rejected: %s", sample.key_expr, exc)
            return
        if len(self._commands) >= self.settings.command_queue:
            self.stats.commands_rejected += 1
            self._acks.append({"schema": SCHEMA_ACK, "id": cmd["id"], "command": kind,
                               "ok": False,
                               "error": "command queue full (simulator not stepping?)"})
            return
        self._commands.append(cmd)

    def _declare(self, session):
        import zenoh

        block = zenoh.CongestionControl.BLOCK
        rel = zenoh.Reliability.RELIABLE
        pubs = {
            "truth": session.declare_publisher(
                f"{self.prefix}/truth", congestion_control=block, reliability=rel,
                encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(SCHEMA_TRUTH)),
            "wind": session.declare_publisher(
                f"{self.prefix}/wind", congestion_control=block, reliability=rel,
                encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(SCHEMA_WIND)),
            "ack": session.declare_publisher(
                f"{self.prefix}/ack", congestion_control=block, reliability=rel,
                encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(SCHEMA_ACK)),
        }
        keep = [session.declare_subscriber(f"{self.prefix}/cmd/**", self._on_command),
                session.liveliness().declare_token(f"{self.prefix}/alive")]
        return pubs, keep

    def _drain(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(states, aux) of the samples written since the last drain, oldest first. No lock:
        the owner only ever writes row ``w % n`` and then advances ``w``; rows the owner may
        have overwritten while they were copied are dropped (counted)."""
        w, r, n = self._w, self._r, self._n
        if w == r:
            return None
        if w - r > n:
            self.stats.truth_dropped += w - r - n
            r = w - n
        i0, i1 = r % n, w % n
        if i0 < i1:  # contiguous: plain slices (copies)
            X, A = self._ring_x[i0:i1].copy(), self._ring_a[i0:i1].copy()
        else:
            idx = np.arange(r, w) % n
            X, A = self._ring_x[idx], self._ring_a[idx]
        lapped = self._w - n - r  # rows [r, r + lapped) were being overwritten meanwhile
        if lapped > 0:
            k = min(lapped, len(X))
            self.stats.truth_dropped += k
            X, A = X[k:], A[k:]
        self._r = w
        return (X, A) if len(X) else None

    def _flush(self, pubs) -> None:
        if pubs is None or self._dt_s is None:  # offline: nothing to copy, just count
            w = self._w
            self.stats.truth_dropped += w - self._r
            self._r = w
        else:
            rows = self._drain()
            if rows is not None:
                rec = truth_records(rows[0], rows[1], self._dt_s, self._ground)
                for i in range(0, len(rec), MAX_BATCH_RECORDS):
                    part = rec[i:i + MAX_BATCH_RECORDS]
                    if self._put(pubs["truth"], encode_batch(SCHEMA_TRUTH, part)):
                        self.stats.truth_published += len(part)
                    else:
                        self.stats.truth_dropped += len(part)
        if self._wind_msgs:
            msg = self._wind_msgs[-1]  # conflate: the latest wind is what matters
            self._wind_msgs.clear()
            if pubs is not None and self._put(pubs["wind"], json.dumps(msg).encode()):
                self.stats.wind_published += 1
        while self._acks:
            ack = self._acks.popleft()
            if pubs is not None:
                self._put(pubs["ack"], json.dumps(ack).encode())


def _settings(sim, clock=None) -> dict:
    """The wind settings as published: the simulator's, but in a SITL (``clock``: its flight
    clock) ``onset_s`` is the flight time of the onset, as a command gives it (the simulator
    holds 1e9 s of sim time until the first arming), and ``onset_sim_s`` its sim time (None
    until the arming places it)."""
    out = {k: float(v) for k, v in sim.wind_settings.items()}
    if clock is not None:
        out["onset_s"] = float(clock.wind_onset_flight_s)
        out["onset_sim_s"] = clock.wind_onset_sim_s()
    return out
