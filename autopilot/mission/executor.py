"""Mission executor: the stored mission as a smooth, time-parameterised reference.

The commander (:mod:`autopilot.commander`) calls :meth:`MissionExecutor.start` when MISSION
mode is entered and :meth:`MissionExecutor.reference` once per control step; the reference
(layout R_* of :mod:`autopilot.control.layout`: position ENU m, velocity m/s, acceleration
m/s^2, yaw rad; README "Conventions") feeds the backstepping feed-forward, so position,
velocity and acceleration are exact derivatives of one another and continuous. ``reference``
returns False while the mission runs, True when it has ended (the commander holds the last
reference) and ``Mode.LAND`` / ``Mode.RTL`` to hand over to the commander's landing / return.

How the items are flown (one *action* at a time, each starting and ending at rest, so every
junction is continuous in position, velocity and acceleration):

* NAV_TAKEOFF: a vertical climb at the current horizontal position to the item's altitude
  above home at the climb speed (MPC_Z_VEL_MAX_UP or a DO_CHANGE_SPEED climb speed); nothing
  when already that high. The item's lat/lon are not used. A mission started (or resumed) on
  the ground at an item that is not a NAV_TAKEOFF climbs so to MIS_TAKEOFF_ALT first, as PX4
  does, rather than lifting off along a slant that drags the payload.
* A *run*: consecutive NAV_WAYPOINT / NAV_SPLINE_WAYPOINT items without a hold (and the
  DO_CHANGE_SPEED and DO_JUMP items between them, jumps unrolled with their repeat counts) is
  one curve through the point where the vehicle is at rest and the waypoints, flown at the
  commanded speed (DO_CHANGE_SPEED ground/air speed, default MPC_XY_VEL_MAX) along the curve.
  A run ends at a waypoint with a hold (param1 > 0 s), a NAV_LOITER_TIME (its position, then
  param1 s), a NAV_LOITER_UNLIM (its position, held until a MISSION_SET_CURRENT, another mode
  or a new mission moves the vehicle on; param4 its yaw), a waypoint with autocontinue 0 (the mission then pauses: HOLD until MISSION is
  started again), the point above a NAV_LAND, before a NAV_TAKEOFF or NAV_RETURN_TO_LAUNCH, at
  the end of the mission, after ``MAX_RUN_POINTS`` points, and at a *corner*: a waypoint where
  the path turns by more than ``SHARP_TURN_DEG`` (60 deg) or whose legs differ in length by
  more than ``SPACING_RATIO_MAX`` (4x). Waypoints that turn gently at an even spacing sample a
  smooth path (the paper's helix turns 15 deg per waypoint); through sparse corners a spline
  is a poor path (one through the 2 m square's corners bulges 0.67 m outside it, and uneven
  spacing makes it ring by metres), so a corner is a stop and the legs meet there.
* A waypoint within its acceptance radius (at most ``MERGE_TOL_M``) of the point before it,
  e.g. of where the vehicle is, is reached there (no separate point).
* Holds and loiters keep the position (reference at rest) for their time.
* NAV_LAND: the run ends above the landing point (at the altitude reached), then the landing
  is handed to the commander (descent, touchdown detection, disarm), which lands it in MISSION
  as PX4 does. The item is reached at the touchdown (:meth:`MissionExecutor.touched_down`);
  until then MISSION_CURRENT says ACTIVE at the land item, and a landing left before it
  (another mode, a disarm in the air) leaves the mission paused at the land item. NAV_RETURN_TO_LAUNCH: RTL is handed over (the
  item is reached at the hand-over). Items after either are not flown.
* Waypoint yaw (param4, heading in degrees, NaN: keep) is reached at the waypoint, blended
  smoothly along the leg before it; a takeoff's yaw during its climb.
* ArduPilot's home row as item 0 (:func:`autopilot.mission.items.is_home_item`) is not flown.

The curve of a run is fitted by :mod:`autopilot.mission.curve` and flown with the speed
profile of :mod:`autopilot.mission.timing` (their docs say how); the actions are
:mod:`autopilot.mission.actions`, the planning :mod:`autopilot.mission.planner`.

Changes in flight: an accepted upload or MISSION_CLEAR_ALL (a new store version), and
MISSION_SET_CURRENT, make the vehicle brake smoothly along its current path (the speed ramps
down from its current speed and acceleration) and then fly the new mission from item 0 (or the
set item; an empty mission ends in HOLD). Entering MISSION again after leaving it resumes at
the first item not yet reached (from the start once the mission was completed).

MISSION_ITEM_REACHED: every navigation item is reported when the reference arrives at it
along the trajectory (waypoints of a run when the reference passes their point of the curve,
a takeoff at the end of its climb, a LAND at its touchdown, an RTL at the hand-over);
:meth:`pop_reached` hands them to the mission server.
"""
from __future__ import annotations

import logging
import math
from collections import deque

import numpy as np

from qball_common.geodesy import DEFAULT_ORIGIN

from ..commander import Mode
from ..control import layout as cl
from .actions import (STATE_ACTIVE, STATE_COMPLETE, STATE_NO_MISSION, STATE_NOT_STARTED,
                      STATE_PAUSED, _Action, _BrakeAction, _Cursor, _Handover, _Item)
from .curve import RESIDUAL_FRACTION
from .items import MissionStore, is_home_item, positions_enu_m
from .planner import MissionPlanner
from .timing import ACC_MAX_M_S2, JERK_MAX_M_S3

__all__ = ["MissionExecutor", "attach_executor", "LAT_ACC_MAX_M_S2"]

log = logging.getLogger(__name__)

LAT_ACC_MAX_M_S2 = 1.0  # centripetal acceleration cap of a run's speed
_MAX_ACTIONS_PER_STEP = 64


# ============================================================================ executor
class MissionExecutor(MissionPlanner):
    """Flies the mission of ``store`` (see the module doc).

    ``origin``: (lat_deg, lon_deg, alt_m AMSL) of the world frame (home altitude = origin
    altitude). ``params``: the :class:`~autopilot.commander.Commander` or its
    :class:`~autopilot.commander.CommanderParams` (MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_UP defaults,
    read when a run is planned).
    """

    def __init__(self, origin: tuple[float, float, float] = DEFAULT_ORIGIN.as_tuple(),
                 params=None, store: MissionStore | None = None, *,
                 acc_max_m_s2: float = ACC_MAX_M_S2, jerk_max_m_s3: float = JERK_MAX_M_S3,
                 lat_acc_max_m_s2: float = LAT_ACC_MAX_M_S2,
                 residual_fraction: float = RESIDUAL_FRACTION):
        self.origin = tuple(float(v) for v in origin)
        self._params = params
        self.store = store if store is not None else MissionStore()
        self.acc_max_m_s2 = acc_max_m_s2
        self.jerk_max_m_s3 = jerk_max_m_s3
        self.lat_acc_max_m_s2 = lat_acc_max_m_s2
        self.residual_fraction = residual_fraction
        self._reached: deque[int] = deque(maxlen=4096)
        self._state = STATE_NOT_STARTED
        self._version = self.store.version  # the version flown (or last started)
        self._items_cache: tuple[int, list[_Item]] | None = None
        self._cursor = _Cursor()
        self._actions: deque[_Action] = deque()
        self._active: _Action | None = None
        self._pending_start = False
        self._pending_goto: int | None = None  # read through _goto (its version's only)
        self._pending_goto_version = -1  # the store version the goto was asked for
        self._last_t: float | None = None
        self._t_next = 0.0
        self._rest_pos = np.zeros(3)
        self._rest_yaw = 0.0
        self._last_R: np.ndarray | None = None  # the reference written by the last call
        # a NAV_LAND handed to the commander, not touched down yet: (seq, store version,
        # the cursor after it); meanwhile the executor is paused at the land item
        self._landing: tuple[int, int, _Cursor] | None = None
        # started on the ground: climb vertically to this height (ENU z) first unless the
        # mission starts with its NAV_TAKEOFF (planner._plan_climb_first)
        self._climb_first_z_m: float | None = None
        self._start_climb_z_m: float | None = None
        self.last_plan_info: dict = {}  # the last run planned: points, length, duration, speeds

    # ------------------------------------------------------------------ public state
    def has_mission(self) -> bool:
        return len(self.store) > 0

    @property
    def mission_state(self) -> int:
        """MISSION_STATE value (NO_MISSION, NOT_STARTED, ACTIVE, PAUSED, COMPLETE)."""
        if not self.has_mission():
            return STATE_NO_MISSION
        if self.store.version != self._version and self._state != STATE_ACTIVE:
            return STATE_NOT_STARTED
        if self.landing:
            return STATE_ACTIVE  # the mission's NAV_LAND, flown by the commander
        return self._state

    @property
    def landing(self) -> bool:
        """True while the commander lands the mission's NAV_LAND (handed over, no touchdown
        yet, the same mission stored)."""
        return self._landing is not None and self._landing[1] == self.store.version

    @property
    def taking_off(self) -> bool:
        """True while the mission flies a vertical climb to a takeoff altitude: its NAV_TAKEOFF
        (until the item is reached) or the climb to MIS_TAKEOFF_ALT that a mission started on
        the ground flies before its first item (the planner's takeoff actions)."""
        return (self._state == STATE_ACTIVE and not self.landing and self._active is not None
                and self._active.climbing)

    def touched_down(self) -> None:
        """The commander's landing of the mission's NAV_LAND touched down: the item is reached
        (MISSION_ITEM_REACHED, as PX4 reports it) and the mission complete. Nothing when no
        such landing is on."""
        if self.landing:
            seq, _, after = self._landing
            self._reached.append(seq)
            self._cursor = after
            self._state = STATE_COMPLETE
            log.info("mission: NAV_LAND (item %d) touched down, mission complete", seq)
        self._landing = None

    def landing_ended(self) -> None:
        """The commander left that landing without a touchdown (another mode, a disarm in
        the air): the land item is not reached, and MISSION resumes at it."""
        self._landing = None

    @property
    def _goto(self) -> int | None:
        """The MISSION_SET_CURRENT waiting for the next reference, if it was asked for the
        mission stored now (an upload after it makes it void: a new mission starts at 0)."""
        if self._pending_goto is not None and self._pending_goto_version != self.store.version:
            self._pending_goto = None
        return self._pending_goto

    @property
    def new_mission_pending(self) -> bool:
        """A mission was stored (or cleared) since the one last started: it is not started."""
        return self.store.version != self._version

    @property
    def current_seq(self) -> int:
        """The item flown toward / executed (MISSION_CURRENT.seq)."""
        n = len(self.store)
        if n == 0:
            return 0
        if self._goto is not None:
            return self._goto
        if self.store.version != self._version:
            return 0
        if self._active is not None and self._last_t is not None:
            seq = self._active.current_seq(self._last_t - self._active.t0_s)
        else:
            seq = self._cursor.seq
        return min(max(seq, 0), n - 1)

    def flown_positions(self, items=None) -> list[tuple[int, int, np.ndarray]]:
        """(seq, MAV_CMD, position ENU m) of every positional item of the stored mission (or of
        ``items``, StoredItems of a mission not stored yet) that is flown (ArduPilot's home row
        is not), in order: what the geofence checks."""
        if items is None:
            return [(it.seq, it.command, it.pos) for it in self._items()
                    if it.pos is not None and not it.home]
        pos = positions_enu_m(items, self.origin)
        return [(k, it.command, pos[k]) for k, it in enumerate(items)
                if it.is_positional and not is_home_item(it, k, self.origin[2])]

    def pop_reached(self) -> list[int]:
        """The seqs reached since the last call (MISSION_ITEM_REACHED), oldest first."""
        out = list(self._reached)
        self._reached.clear()
        return out

    # --------------------------------------------------------------------- requests
    def start(self, t_s: float, pos_enu_m=None, climb_first_z_m: float | None = None) -> None:
        """MISSION mode entered: the reference continues from the commander's reference at
        the next :meth:`reference` (resuming at the first item not reached; from item 0 for a
        new or a completed mission). A start while the mission is being flown (nothing else
        wrote the reference since the last :meth:`reference`) changes nothing.
        ``climb_first_z_m``: the vehicle is on the ground; unless the mission continues with
        its NAV_TAKEOFF it climbs vertically to this height (ENU z) first, as PX4 takes off
        to MIS_TAKEOFF_ALT before a mission started on the ground."""
        self._pending_start = True
        self._start_climb_z_m = climb_first_z_m
        if pos_enu_m is not None:
            self._rest_pos = np.asarray(pos_enu_m, dtype=float).copy()

    def set_current(self, seq: int) -> bool:
        """MISSION_SET_CURRENT: continue at item ``seq`` (braking first when flying). False
        (and nothing changes) when there is no such item. Jump counters are kept."""
        if not 0 <= seq < len(self.store):
            return False
        self._landing = None  # a landing under way is the commander's now, not an item
        if self._state == STATE_ACTIVE:
            # applied at the next reference, also to a mission uploaded while this one flies
            # (it is flown from seq: the mission stays active, not "not started")
            self._pending_goto = seq
            self._pending_goto_version = self.store.version
            return True
        if self.store.version != self._version:  # a new mission not started yet
            self._version = self.store.version
            self._items_cache = None
            self._cursor = _Cursor()
            self._active = None
            self._actions.clear()
            self._state = STATE_NOT_STARTED
        self._cursor.seq = seq
        self._active = None
        self._actions.clear()
        if self._state == STATE_COMPLETE:
            self._state = STATE_PAUSED  # the next start continues at seq
        return True

    # ------------------------------------------------------------------- reference
    def reference(self, t_s: float, R: np.ndarray):
        """Fill R for sim time t_s. Returns False while flying, True when the mission ended or
        paused (HOLD), ``Mode.LAND`` / ``Mode.RTL`` to hand over to the commander."""
        result = self._reference(t_s, R)
        self._last_R = R.copy()
        return result

    def _reference(self, t_s: float, R: np.ndarray):
        if self._last_t is not None and t_s < self._last_t - 1e-9:
            self._pending_start = True  # sim time went back: start again from R
            self._last_R = None
        if self._pending_start:
            flying = (self._state == STATE_ACTIVE and self._last_R is not None
                      and self._last_t is not None and 0.0 <= t_s - self._last_t <= 0.1
                      and np.array_equal(R, self._last_R)
                      and self.store.version == self._version and self._goto is None)
            if flying:  # MISSION requested again while it is being flown: go on
                self._pending_start = False
            else:
                self._begin(t_s, R)
        if self.store.version != self._version:
            self._redirect(t_s, self._goto)  # the new mission: from item 0, or the set one
        elif self._goto is not None:
            self._redirect(t_s, self._goto)
        self._last_t = t_s
        for _ in range(_MAX_ACTIONS_PER_STEP):
            if self._active is None:
                if not self._actions:
                    self._plan()
                act = self._actions.popleft()
                act.t0_s = self._t_next
                self._active = act
            act = self._active
            if isinstance(act, _Handover):
                self._reached.extend(act.reached)
                self._cursor = act.after
                self._active = None
                self._actions.clear()
                self._state = act.state
                if act.result == Mode.LAND:  # paused at the land item until touchdown
                    self._landing = (act.seq, self._version, act.after.copy())
                    self._cursor = act.after.copy()
                    self._cursor.seq = act.seq
                    self._state = STATE_PAUSED
                act.fill(0.0, R)
                return act.result
            tau = t_s - act.t0_s
            self._reached.extend(act.fill(min(tau, act.duration_s), R))
            if tau < act.duration_s:
                return False
            # complete: the next action starts at this one's exact end time
            self._t_next = act.t0_s + act.duration_s
            self._cursor = act.after
            self._rest_pos = act.end_pos.copy()
            self._rest_yaw = act.end_yaw
            self._active = None
        return False  # many zero-length actions: the rest at the next step

    # -------------------------------------------------------------------- internals
    def _begin(self, t_s: float, R: np.ndarray) -> None:
        """Start or resume from the reference state in R."""
        self._pending_start = False
        self._landing = None
        self._climb_first_z_m, self._start_climb_z_m = self._start_climb_z_m, None
        new_version = self.store.version != self._version
        if new_version or self._state == STATE_COMPLETE:
            self._cursor = _Cursor()  # from item 0, jump counters reset
        elif self._active is not None:
            self._cursor = self._active.resume(t_s - self._active.t0_s).copy()
        if self._goto is not None:
            self._cursor.seq = self._goto
        self._pending_goto = None
        self._version = self.store.version
        self._items_cache = None
        self._actions.clear()
        self._active = None
        self._state = STATE_ACTIVE
        self._t_next = t_s
        pos = np.array(R[cl.R_POS:cl.R_POS + 3], dtype=float)
        vel = np.array(R[cl.R_VEL:cl.R_VEL + 3], dtype=float)
        acc = np.array(R[cl.R_ACC:cl.R_ACC + 3], dtype=float)
        yaw = float(R[cl.R_YAW])
        self._rest_yaw = yaw if math.isfinite(yaw) else 0.0
        if np.all(np.isfinite(pos)):
            self._rest_pos = pos
        if np.all(np.isfinite(vel)) and np.all(np.isfinite(acc)) and \
                (np.linalg.norm(vel) > 1e-6 or np.linalg.norm(acc) > 1e-6):
            brake = _BrakeAction(self._rest_pos, vel, acc, self._rest_yaw, self._cursor)
            self._actions.append(brake)
        log.info("t=%.3f mission %s at item %d", t_s,
                 "started" if self._cursor.seq == 0 else "resumed", self._cursor.seq)

    def _redirect(self, t_s: float, goto: int | None) -> None:
        """A new mission (from item ``goto``, None: 0) or MISSION_SET_CURRENT (``goto``): brake
        smoothly where the reference is, then continue there."""
        act = self._active
        if self.store.version != self._version:  # a new mission: a fresh cursor
            self._version = self.store.version
            self._items_cache = None
            cursor = _Cursor()
            cursor.seq = goto if goto is not None else 0
            self._pending_goto = None
            log.info("t=%.3f mission replaced in flight: braking, then item %d", t_s, cursor.seq)
        else:
            base = act.resume(t_s - act.t0_s) if act is not None else self._cursor
            cursor = base.copy()
            cursor.seq = goto
            self._pending_goto = None
            log.info("t=%.3f mission: braking, then item %d", t_s, goto)
        self._actions.clear()
        self._cursor = cursor
        if act is not None:
            act.redirect(t_s - act.t0_s, cursor)


def attach_executor(commander, origin: tuple[float, float, float],
                    store: MissionStore | None = None) -> MissionExecutor:
    """The commander's mission executor, built here (the one place) when it has none yet:
    missions are global about ``origin`` (home altitude = origin altitude). Both the
    application and the GCS link's mission server call this, so they share one executor."""
    if commander.mission_executor is None:
        commander.mission_executor = MissionExecutor(origin, commander, store)
    return commander.mission_executor
