"""Waiting on the vehicle in sim time: the conditions of a SITL test and the failure that says
what was seen.

A wait watches the vehicle's telemetry message by message and ends at the first message after
which its condition holds. Its timeout is in *sim* seconds, counted on the vehicle's own clock
(``time_boot_ms`` of qball-autopilot's telemetry is sim time): the same wait gives the same
answer at ``--speed max`` and at ``--speed 1``, on a quiet machine and on a loaded one.
Wall-clock time guards only against what sim time cannot show: a process that died (at once),
a simulation that stopped advancing (:data:`STALL_WALL_S`), a clock held by the simulator
(``--hold-at``) that nobody releases (:data:`HELD_GRACE_WALL_S` after the wait saw it held
without the sim time advancing), and, last, a generous wall-clock limit on the whole wait.
While it waits between reads, a wait leaves the ground station's lock free, so another
thread's command or :meth:`~qball_flights.harness.SitlStack.release_hold` goes through.

A wait that is not achieved raises :class:`NotAchieved`, an ``AssertionError`` (pytest shows it
as a test failure, not as an error), whose message says what was expected, what was last seen
(sim time, mode, armed, landed state, position, altitude, swing) and the vehicle's recent
STATUSTEXTs.
"""
from __future__ import annotations

import math
import numbers
import select
import time
from dataclasses import dataclass
from typing import Callable, Sequence

from pymavlink.dialects.v20 import common as mavlink

__all__ = ["NotAchieved", "Seen", "SwingTracker", "is_number", "number_arg", "wait_for",
           "swing_deg"]

#: wall seconds without a new sim time (clock not held) before a wait calls the simulation
#: stopped: far beyond any pause of a loaded machine, well short of a hung test run
STALL_WALL_S = 60.0
#: wall seconds a wait lets the simulator hold its clock without the sim time advancing (from
#: when the wait first saw it held, or from the last new sim time if later) before it fails:
#: a release (SIM_HOLD = 0) lets the clock run from the simulator's next frame on, so 5 s
#: leaves room for a loaded machine and for a release another thread makes during the wait;
#: a test that forgot the release fails after 5 s, not after minutes
HELD_GRACE_WALL_S = 5.0
#: a wait gives up after this many wall seconds plus WALL_PER_SIM_S per sim second of its
#: timeout (divided by the speed factor when it is below 1): a last guard against a stack
#: that cannot answer, never the reason a working wait fails on a slow machine
WALL_BASE_S = 120.0
WALL_PER_SIM_S = 20.0
_STATUSTEXTS_SHOWN = 8


def is_number(v) -> bool:
    """A real number (not a bool, not a string)."""
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def number_arg(name: str, value, *, lo: float = -math.inf, lo_open: bool = False) -> float:
    """``value`` as a float when it is a finite real number (not a bool, not a string) at or
    above ``lo`` (above, with ``lo_open``); ValueError naming ``name`` otherwise."""
    ok = is_number(value) and math.isfinite(value) and (value > lo if lo_open else value >= lo)
    if not ok:
        bound = "" if lo == -math.inf else f" {'>' if lo_open else '>='} {lo:g}"
        raise ValueError(f"{name} must be a finite number{bound}, got {value!r}")
    return float(value)


def swing_deg(alpha_rad: float, beta_rad: float) -> float:
    """Total rope angle from the vertical (deg) of the two swing angles (README
    "Conventions"): arccos(cos alpha cos beta)."""
    c = math.cos(alpha_rad) * math.cos(beta_rad)
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


class SwingTracker:
    """The controller's swing estimate from NAMED_VALUE_FLOAT SWG_ALPHA / SWG_BETA (10 Hz by
    default): the latest total angle and how many samples came (a wait needs a fresh one)."""

    def __init__(self):
        self.alpha_rad = math.nan
        self.beta_rad = math.nan
        self.samples = 0

    def __call__(self, m) -> None:
        if m.get_msgId() != mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT:
            return
        name = m.name.decode("ascii", "replace") if isinstance(m.name, bytes) else str(m.name)
        name = name.split("\x00", 1)[0]
        if name == "SWG_ALPHA":
            self.alpha_rad = float(m.value)
        elif name == "SWG_BETA":
            self.beta_rad = float(m.value)
            self.samples += 1  # the pair is complete: BETA follows ALPHA in every batch

    @property
    def deg(self) -> float:
        if math.isnan(self.alpha_rad) or math.isnan(self.beta_rad):
            return math.nan
        return swing_deg(self.alpha_rad, self.beta_rad)


@dataclass(frozen=True)
class Seen:
    """What the vehicle had last told when a wait ended (world ENU, SI units)."""
    sim_time_s: float | None
    mode: str
    armed: bool
    landed: str
    pos_enu_m: tuple[float, float, float]
    relative_alt_m: float
    swing_deg: float
    mission_seq: int | None
    reached: tuple[int, ...]
    clock_held: bool

    def describe(self) -> str:
        t = "t = ?" if self.sim_time_s is None else f"t = {self.sim_time_s:.2f} s"
        x, y, z = self.pos_enu_m
        return (f"{t}: mode {self.mode}, {'armed' if self.armed else 'disarmed'}, "
                f"landed state {self.landed}, position ENU ({x:.2f}, {y:.2f}, {z:.2f}) m, "
                f"altitude {self.relative_alt_m:.2f} m above home, swing "
                f"{self.swing_deg:.1f} deg, mission item {self.mission_seq}, items reached "
                f"{list(self.reached[-5:])}" + (", clock held by the simulator"
                                                 if self.clock_held else ""))


class NotAchieved(AssertionError):
    """A wait whose condition did not hold in time. ``expected``: what was waited for;
    ``seen``: the last :class:`Seen`; ``statustexts``: the vehicle's recent texts."""

    def __init__(self, expected: str, why: str, seen: Seen, statustexts: Sequence[str]):
        self.expected = expected
        self.why = why
        self.seen = seen
        self.statustexts = list(statustexts)
        texts = "; ".join(self.statustexts) if self.statustexts else "(none)"
        super().__init__(f"not achieved: {expected} ({why}); last seen at {seen.describe()}; "
                         f"recent STATUSTEXT: {texts}")


def wait_for(stack, cond: Callable[[], bool], timeout_s: float, expected: str, *,
             fresh: Callable[[], bool] | None = None,
             held_since: Callable[[], float | None] | None = None) -> float:
    """Watch the vehicle of ``stack`` (a :class:`qball_flights.harness.SitlStack`) until
    ``cond()`` holds after a message; returns the sim time it held at: the vehicle's sim time
    at that message. The messages queued behind it stay unread (the next wait or call reads
    them), so :attr:`stack.gcs.state` is the vehicle's state at that message. ``timeout_s`` is sim
    seconds from the vehicle's sim time now; ``fresh`` (optional) must also hold, e.g. "a
    sample arrived since the wait began". When ``cond()`` holds already as the wait begins,
    the sim time returned is ``held_since()`` (optional: e.g. when the awaited message
    arrived) or else the vehicle's sim time now. NotAchieved otherwise (see the module
    doc). The ground station's lock is held while the wait reads and decides, and free while
    it waits for the next datagram (another thread's command goes through then; the wait sees
    the messages that command reads, as it sees its own)."""
    __tracebackhide__ = True  # pytest shows the test's line and the message, not this frame
    if not (is_number(timeout_s) and timeout_s >= 0.0 and math.isfinite(timeout_s)):
        raise ValueError(f"timeout_s must be a finite number of sim seconds >= 0, got "
                         f"{timeout_s!r}")
    gcs = stack.gcs
    conn = gcs.conn
    st = conn.state
    factor = stack.speed_factor
    wall_limit_s = WALL_BASE_S + WALL_PER_SIM_S * timeout_s / min(1.0, factor)
    outcome: list[str] = []  # "ok" or the reason it failed, set by the listener
    t_start = [st.sim_time_s]
    t_held = [math.nan]  # the sim time at the message after which cond() held

    def check(m) -> None:
        if outcome:
            return
        t = st.sim_time_s
        if t_start[0] is None:
            t_start[0] = t
        if cond() and (fresh is None or fresh()):
            t_held[0] = t if t is not None else math.nan
            outcome.append("ok")
        elif t is not None and t_start[0] is not None and t - t_start[0] > timeout_s:
            outcome.append(f"not within {timeout_s:g} s of sim time, from t = "
                           f"{t_start[0]:.2f} s")
        if outcome:
            # the messages queued behind this one are the next wait's: leave them unread
            conn.pause_after_this()

    with gcs.lock:
        if cond() and (fresh is None or fresh()):
            t = held_since() if held_since is not None else None
            if t is None:
                t = st.sim_time_s
            return t if t is not None else math.nan
        conn.listeners.append(check)
    try:
        wall0 = time.monotonic()
        held_seen_wall = None  # when this wait saw the clock held (None: it runs)
        for _ in range(100_000_000):  # bounded by the wall guard below
            with gcs.lock:
                conn.drain(0.0)
                stack.poll_sim()
                if outcome:
                    break
                now = time.monotonic()
                dead = stack.dead_process()
                if dead:
                    outcome.append(dead)
                    break
                held = stack.clock_held
                if held:
                    if held_seen_wall is None:
                        held_seen_wall = now
                    since = max(held_seen_wall, st.sim_time_wall_s or held_seen_wall)
                    if now - since > HELD_GRACE_WALL_S:
                        t = "?" if st.sim_time_s is None else f"{st.sim_time_s:.2f}"
                        outcome.append(f"the simulator holds its clock at t = {t} s: no new "
                                       f"sim time for {HELD_GRACE_WALL_S:g} s of wall time; "
                                       f"release it with stack.release_hold()")
                        break
                else:
                    held_seen_wall = None
                    if (st.sim_time_wall_s is not None
                            and now - st.sim_time_wall_s > STALL_WALL_S):
                        outcome.append(f"the simulation stopped advancing: no new sim time "
                                       f"for {STALL_WALL_S:g} s of wall time")
                        break
                if now - wall0 > wall_limit_s:
                    outcome.append(f"still not after {wall_limit_s:g} s of wall time"
                                   + ("; the simulator holds its clock: release it with "
                                      "stack.release_hold()" if held else ""))
                    break
            # the lock is free while we wait: another thread's release_hold() goes through
            # (and the harness's pump may queue datagrams: then read them at once)
            if not getattr(conn.sock, "pending", False) and not conn.has_unread:
                select.select([conn.sock], [], [], 0.05)
    finally:
        with gcs.lock:
            conn.listeners.remove(check)
    if outcome[0] == "ok":
        return t_held[0]
    with gcs.lock:
        seen, texts = stack.seen(), stack.recent_statustexts(_STATUSTEXTS_SHOWN)
    raise NotAchieved(expected, outcome[0], seen, texts)
