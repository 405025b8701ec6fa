"""The actions a mission is flown as (a path at a speed profile, a hold, a brake, a turn on
the spot, a hand-over to the commander), each filling the reference R from its own start time,
and the planner's view of an item (:class:`_Item`). Every action starts and ends at rest, so
every junction is continuous in position, velocity and acceleration.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..commander import Mode
from ..control import layout as cl
from .timing import SpeedProfile, _hermite, ramp_time

TURN_RATE_RAD_S = 0.5  # mean yaw rate of a turn on the spot
SHARP_TURN_DEG = 60.0  # a waypoint where the path turns more than this ends a run
SPACING_RATIO_MAX = 4.0  # ... and one whose legs differ in length more than this

# MAV_CMD and MISSION_STATE values (the numbers are fixed by MAVLink)
_WAYPOINT, _SPLINE_WAYPOINT, _LOITER_TIME, _LAND, _TAKEOFF, _RTL = 16, 82, 19, 21, 22, 20
_DELAY = 93  # MAV_CMD_NAV_DELAY
_LOITER_UNLIM = 17  # MAV_CMD_NAV_LOITER_UNLIM: hold at its position until told otherwise
_CHANGE_SPEED, _JUMP = 178, 177
STATE_NO_MISSION, STATE_NOT_STARTED, STATE_ACTIVE, STATE_PAUSED, STATE_COMPLETE = 1, 2, 3, 4, 5


# ============================================================================= actions
@dataclass
class _Cursor:
    """Where the mission continues: item index, DO_JUMP counts, mission speeds."""
    seq: int = 0
    jumps: dict[int, int] = field(default_factory=dict)
    speed_m_s: float | None = None  # None: MPC_XY_VEL_MAX
    climb_m_s: float | None = None  # None: MPC_Z_VEL_MAX_UP

    def copy(self) -> "_Cursor":
        return _Cursor(self.seq, dict(self.jumps), self.speed_m_s, self.climb_m_s)


def _turn_deg(a, b, c) -> float:
    """Angle (deg) between the directions a -> b and b -> c."""
    d1, d2 = np.asarray(b) - np.asarray(a), np.asarray(c) - np.asarray(b)
    n = float(np.linalg.norm(d1) * np.linalg.norm(d2))
    if n <= 0.0:
        return 0.0
    return math.degrees(math.acos(min(1.0, max(-1.0, float(d1 @ d2) / n))))


def _corner(pts: list, p) -> bool:
    """True when p, appended to a run's points, would make a corner the run must stop at:
    the path turns by more than SHARP_TURN_DEG at the last point, or the legs on either side of
    it differ in length by more than SPACING_RATIO_MAX (a spline through such points rings)."""
    if len(pts) < 2:
        return False
    l1 = float(np.linalg.norm(pts[-1] - pts[-2]))
    l2 = float(np.linalg.norm(np.asarray(p) - pts[-1]))
    if min(l1, l2) <= 0.0:
        return False
    return (_turn_deg(pts[-2], pts[-1], p) > SHARP_TURN_DEG
            or max(l1, l2) > SPACING_RATIO_MAX * min(l1, l2))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _smooth5(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)


class _Action:
    t0_s = 0.0
    duration_s = 0.0
    end_pos: np.ndarray
    end_yaw: float
    after: _Cursor  # cursor once the action is complete
    redirected = False  # braking toward another item (new mission / set current)
    takeoff = False  # a vertical climb to a takeoff altitude (the landed state TAKEOFF)

    @property
    def climbing(self) -> bool:
        """Still taking off: a takeoff action whose item, if it reports one, is not reached
        yet (the item can be reached a few steps before the action's end, where the speed
        profile settles: from then on the landed state is IN_AIR, as the MISSION_ITEM_REACHED
        already sent says)."""
        return self.takeoff and not self._item_reached()

    def _item_reached(self) -> bool:
        return False

    def fill(self, tau: float, R: np.ndarray) -> list[int]:
        """Write the reference at tau into R; return the seqs reached up to tau."""
        raise NotImplementedError

    def current_seq(self, tau: float) -> int:
        return self.after.seq

    def resume(self, tau: float) -> _Cursor:
        return self.after

    def brake(self, tau: float) -> None:
        """Come to rest as soon as smoothly possible."""

    def redirect(self, tau: float, cursor: _Cursor) -> None:
        """Brake, then continue at ``cursor`` (nothing more of this action is reported)."""
        self.brake(tau)
        self.after = cursor
        self.redirected = True


class _PathAction(_Action):
    def __init__(self, path, profile: SpeedProfile, marks: list[tuple[float, int, _Cursor]],
                 yaw_legs: list[tuple[float, float, float, float]], yaw0: float,
                 after: _Cursor, end_seq: int, takeoff: bool = False):
        self.takeoff = takeoff
        self.path = path
        self.profile = profile
        self.marks = sorted(marks, key=lambda m: m[0])
        self.yaw_legs = yaw_legs
        self.yaw0 = yaw0
        self.after = after
        self.end_seq = end_seq
        self.duration_s = profile.duration_s
        self._next_mark = 0
        self.end_pos = path.eval(profile.length_m)[0]
        self.end_yaw = self._yaw(profile.length_m)

    def _yaw(self, s: float) -> float:
        yaw = self.yaw0
        for s_a, s_b, y_a, y_b in self.yaw_legs:
            if s < s_a:
                break
            x = 1.0 if s_b <= s_a else (s - s_a) / (s_b - s_a)
            yaw = y_a + _wrap(y_b - y_a) * _smooth5(x)
        return _wrap(yaw)

    def fill(self, tau: float, R: np.ndarray) -> list[int]:
        s, v, a = self.profile.eval(tau)
        p, d1, d2 = self.path.eval(s)
        R[cl.R_POS:cl.R_POS + 3] = p
        R[cl.R_VEL:cl.R_VEL + 3] = d1 * v
        R[cl.R_ACC:cl.R_ACC + 3] = d2 * (v * v) + d1 * a
        R[cl.R_YAW] = self._yaw(s)
        reached = []
        done = tau >= self.duration_s
        while self._next_mark < len(self.marks) and (
                done or self.marks[self._next_mark][0] <= s + 1e-9):
            reached.append(self.marks[self._next_mark][1])
            self._next_mark += 1
        return reached

    def _item_reached(self) -> bool:
        return bool(self.marks) and self._next_mark >= len(self.marks)

    def current_seq(self, tau: float) -> int:
        if not self.redirected and self._next_mark < len(self.marks):
            return self.marks[self._next_mark][1]
        return self.after.seq if self.redirected else self.end_seq

    def resume(self, tau: float) -> _Cursor:
        if not self.redirected and self._next_mark < len(self.marks):
            return self.marks[self._next_mark][2]
        return self.after

    def redirect(self, tau: float, cursor: _Cursor) -> None:
        super().redirect(tau, cursor)
        self.marks = self.marks[:self._next_mark]  # passed while braking: not reported

    def brake(self, tau: float) -> None:
        self.profile = self.profile.braked(tau)
        self.duration_s = self.profile.duration_s
        self.end_pos = self.path.eval(self.profile.length_m)[0]
        self.end_yaw = self._yaw(self.profile.length_m)
        self.marks = [m for m in self.marks if m[0] <= self.profile.length_m + 1e-9]
        self._next_mark = min(self._next_mark, len(self.marks))


class _HoldAction(_Action):
    def __init__(self, pos, yaw: float, duration_s: float, seq: int, after: _Cursor):
        self.end_pos = np.asarray(pos, dtype=float).copy()
        self.end_yaw = yaw
        self.duration_s = max(0.0, float(duration_s))
        self.seq = seq
        self.after = after

    def fill(self, tau: float, R: np.ndarray) -> list[int]:
        R[cl.R_POS:cl.R_POS + 3] = self.end_pos
        R[cl.R_VEL:cl.R_ACC + 3] = 0.0
        R[cl.R_YAW] = self.end_yaw
        return []

    def current_seq(self, tau: float) -> int:
        return self.after.seq if self.redirected else self.seq

    def resume(self, tau: float) -> _Cursor:
        if self.redirected:
            return self.after
        c = self.after.copy()
        c.seq = self.seq  # hold again
        return c

    def brake(self, tau: float) -> None:
        self.duration_s = min(self.duration_s, max(tau, 0.0))


class _BrakeAction(_Action):
    """From any reference state to rest: per axis a cubic-Hermite velocity (v0, a0) -> 0."""

    def __init__(self, pos, vel, acc, yaw: float, after: _Cursor):
        self.p0 = np.asarray(pos, dtype=float).copy()
        self.v0 = np.asarray(vel, dtype=float).copy()
        self.a0 = np.asarray(acc, dtype=float).copy()
        self.yaw = yaw
        self.after = after
        self.duration_s = max(ramp_time(abs(v), a if v >= 0 else -a, 0.0)
                              for v, a in zip(self.v0, self.a0))
        self.duration_s = max(self.duration_s, 1e-3)
        self.end_pos = self._state(self.duration_s)[0]
        self.end_yaw = yaw

    def _state(self, tau: float):
        T = self.duration_s
        x = min(max(tau / T, 0.0), 1.0)
        out = [_hermite(v, a, 0.0, T, x) for v, a in zip(self.v0, self.a0)]
        return (self.p0 + np.array([o[0] for o in out]), np.array([o[1] for o in out]),
                np.array([o[2] for o in out]))

    def fill(self, tau: float, R: np.ndarray) -> list[int]:
        p, v, a = self._state(tau)
        if tau >= self.duration_s:
            v, a = np.zeros(3), np.zeros(3)
        R[cl.R_POS:cl.R_POS + 3] = p
        R[cl.R_VEL:cl.R_VEL + 3] = v
        R[cl.R_ACC:cl.R_ACC + 3] = a
        R[cl.R_YAW] = self.yaw
        return []


class _TurnAction(_Action):
    """At rest, turn smoothly from yaw0 to yaw1 (``TURN_RATE_RAD_S`` on average)."""

    def __init__(self, pos, yaw0: float, yaw1: float, after: _Cursor, seq: int):
        self.end_pos = np.asarray(pos, dtype=float).copy()
        self.yaw0 = yaw0
        self.end_yaw = _wrap(yaw1)
        self.after = after
        self.seq = seq
        self.duration_s = max(1.0, abs(_wrap(yaw1 - yaw0)) / TURN_RATE_RAD_S)

    def fill(self, tau: float, R: np.ndarray) -> list[int]:
        R[cl.R_POS:cl.R_POS + 3] = self.end_pos
        R[cl.R_VEL:cl.R_ACC + 3] = 0.0
        R[cl.R_YAW] = _wrap(self.yaw0 + _wrap(self.end_yaw - self.yaw0)
                            * _smooth5(tau / self.duration_s))
        return []

    def current_seq(self, tau: float) -> int:
        return self.after.seq if self.redirected else self.seq


class _Handover(_Action):
    """The end of the flown part: hand a mode over (LAND / RTL) or end (HOLD / pause)."""

    def __init__(self, pos, yaw: float, seq: int, result, after: _Cursor, state: int):
        self.end_pos = np.asarray(pos, dtype=float).copy()
        self.end_yaw = yaw
        self.seq = seq
        self.result = result  # Mode.LAND / Mode.RTL / True
        self.after = after
        self.state = state
        # a NAV_LAND is reached at touchdown (the executor's ``touched_down``), as in PX4
        self.reached = [seq] if result == Mode.RTL else []

    def fill(self, tau: float, R: np.ndarray) -> list[int]:
        R[cl.R_POS:cl.R_POS + 3] = self.end_pos
        R[cl.R_VEL:cl.R_ACC + 3] = 0.0
        R[cl.R_YAW] = self.end_yaw
        return []

    def current_seq(self, tau: float) -> int:
        return self.seq


# ================================================================================ items
@dataclass(frozen=True)
class _Item:
    seq: int
    command: int
    pos: np.ndarray | None  # ENU m
    sigma: np.ndarray  # ENU m
    p1: float
    p2: float
    p4: float
    autocontinue: bool
    home: bool = False  # ArduPilot's home row (missions.is_home_item): not flown
