"""Planning of a mission: the stored items turned into actions (:mod:`autopilot.mission.actions`)
-- the run or takeoff starting at the cursor, the curve through its points
(:mod:`autopilot.mission.curve`), its speed zones and profile (:mod:`autopilot.mission.timing`)
and what ends it. The rules are in :mod:`autopilot.mission.executor`'s doc.
:class:`MissionPlanner` is the planning half of :class:`~autopilot.mission.executor.MissionExecutor`
(it reads and appends to the executor's cursor, rest state and action queue).
"""
from __future__ import annotations

import logging
import math

import numpy as np

from ..commander import Mode
from .actions import (_CHANGE_SPEED, _DELAY, _JUMP, _LAND, _LOITER_TIME, _LOITER_UNLIM, _RTL,
                      _SPLINE_WAYPOINT, _TAKEOFF, _WAYPOINT, STATE_COMPLETE, STATE_PAUSED, _corner, _Cursor,
                      _Handover, _HoldAction, _Item, _PathAction, _TurnAction, _wrap)
from .curve import PathCurve, _Line, fit_curve
from .items import is_home_item, position_sigmas_m, positions_enu_m
from .timing import _MIN_SPEED_M_S, SpeedProfile

__all__ = ["MissionPlanner", "MAX_RUN_POINTS"]

log = logging.getLogger(__name__)

MAX_RUN_POINTS = 500
MERGE_TOL_M = 0.1  # a waypoint this close to the point before it (or to the start) is merged
TAKEOFF_TOL_M = 0.02  # already at the takeoff altitude
_MAX_WALK_STEPS = 100_000


class MissionPlanner:
    """The planning methods of the mission executor (see the module doc)."""

    def _speeds(self) -> tuple[float, float]:
        """(ground, climb) speed now: MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP, or a DO_CHANGE_SPEED
        command's below them (:meth:`autopilot.commander.Commander.speed_limits`)."""
        p = self._params
        limits = getattr(p, "speed_limits", None)
        if limits is not None:
            xy, up, _ = limits()
            return float(xy), float(up)
        p = getattr(p, "params", p)
        return float(getattr(p, "xy_speed_m_s", 1.0)), float(getattr(p, "climb_speed_m_s", 0.5))

    def _items(self) -> list[_Item]:
        if self._items_cache is not None and self._items_cache[0] == self.store.version:
            return self._items_cache[1]
        stored = self.store.items
        pos = positions_enu_m(stored, self.origin)
        sig = position_sigmas_m(stored)
        items = [_Item(k, it.command, pos[k] if it.is_positional else None, sig[k],
                       it.param1, it.param2, it.param4, bool(it.autocontinue),
                       is_home_item(it, k, self.origin[2]))
                 for k, it in enumerate(stored)]
        self._items_cache = (self.store.version, items)
        return items

    def _plan(self) -> None:
        """Append the next action(s), planned from the rest state and the cursor: the run (or
        takeoff) starting here and what ends it. Always appends at least one action."""
        items = self._items()
        n = len(items)
        cur = self._cursor.copy()
        xy_default, z_default = self._speeds()
        climb_to, self._climb_first_z_m = self._climb_first_z_m, None
        if climb_to is not None and self._plan_climb_first(items, cur, climb_to, z_default):
            return
        speed_start = cur.speed_m_s if cur.speed_m_s is not None else xy_default
        p0, yaw0 = self._rest_pos.copy(), self._rest_yaw
        pts = [p0]
        sig = [np.zeros(3)]
        marks: list[tuple[int, int, _Cursor]] = []  # (point index, seq, resume cursor)
        zones: list[tuple[int, float]] = []  # (point index, path speed from there)
        yaw_targets: list[tuple[int, float]] = []
        end: tuple = ("end",)
        for _ in range(_MAX_WALK_STEPS):
            if cur.seq >= n:
                end = ("end",)
                break
            it = items[cur.seq]
            c = it.command
            if it.home:
                cur.seq += 1
                continue
            if c == _CHANGE_SPEED:
                if it.p2 > 0.0 or it.p2 == -2.0:  # -1: no change
                    v = None if it.p2 == -2.0 else float(it.p2)
                    if it.p1 in (0.0, 1.0):
                        cur.speed_m_s = v
                        zones.append((len(pts) - 1, v if v is not None else xy_default))
                    else:
                        cur.climb_m_s = v
                cur.seq += 1
                continue
            if c == _JUMP:
                done = cur.jumps.get(cur.seq, 0)
                if it.p2 < 0 or done < it.p2:
                    cur.jumps[cur.seq] = done + 1
                    cur.seq = int(it.p1)
                else:
                    cur.seq += 1
                continue
            if c == _TAKEOFF:
                if len(pts) > 1:
                    end = ("next",)
                    break
                self._plan_takeoff(it, cur, p0, yaw0, z_default, marks)
                return
            if c in (_WAYPOINT, _SPLINE_WAYPOINT, _LOITER_TIME, _LOITER_UNLIM):
                resume = cur.copy()
                accept = it.p2 if c == _WAYPOINT and it.p2 > 0.0 else MERGE_TOL_M
                if np.linalg.norm(it.pos - pts[-1]) <= min(accept, MERGE_TOL_M):
                    idx = len(pts) - 1  # merged with the point before (e.g. where we are)
                elif _corner(pts, it.pos):
                    end = ("next",)  # stop at the point before; a new run starts there
                    break
                else:
                    pts.append(it.pos)
                    sig.append(it.sigma)
                    idx = len(pts) - 1
                marks.append((idx, cur.seq, resume))
                if math.isfinite(it.p4) and c != _LOITER_TIME:
                    yaw_targets.append((idx, math.pi / 2.0 - math.radians(it.p4)))
                hold = it.p1 if math.isfinite(it.p1) else 0.0
                if c == _LOITER_UNLIM:  # until a MISSION_SET_CURRENT, another mode, a new
                    hold = math.inf     # mission (PX4's unlimited loiter)
                cur.seq += 1
                if c in (_LOITER_TIME, _LOITER_UNLIM) or hold > 0.0:
                    end = ("hold", it.seq, max(hold, 0.0))
                    break
                if not it.autocontinue:
                    end = ("pause", it.seq)
                    break
                if len(pts) >= MAX_RUN_POINTS:
                    end = ("next",)
                    break
                continue
            if c == _LAND:
                approach = np.array([it.pos[0], it.pos[1], pts[-1][2]])
                if np.linalg.norm(approach[:2] - pts[-1][:2]) > 0.01:
                    if _corner(pts, approach):
                        end = ("next",)
                        break
                    pts.append(approach)
                    sig.append(np.array([it.sigma[0], it.sigma[1], 1e-6]))
                end = ("land", it.seq)
                cur.seq += 1
                break
            if c == _RTL:
                end = ("rtl", it.seq)
                cur.seq += 1
                break
            if c == _DELAY:  # hold where the run ends for param1 s (reached as it begins)
                marks.append((len(pts) - 1, cur.seq, cur.copy()))
                cur.seq += 1
                end = ("hold", it.seq, max(it.p1, 0.0))
                break
            cur.seq += 1  # nothing to fly (the camera and gimbal items): skip
        after = cur
        end_pos, end_yaw = p0, yaw0
        if len(pts) > 1:
            act = self._run_action(pts, sig, marks, zones, yaw_targets, yaw0, speed_start,
                                   after, end, z_default)
            self._actions.append(act)
            end_pos, end_yaw = act.end_pos, act.end_yaw
        else:  # nothing to fly: the items are reached where we are
            for _, seq, _ in marks:
                self._reached.append(seq)
            yaw1 = yaw_targets[-1][1] if yaw_targets else yaw0
            seq_here = marks[-1][1] if marks else after.seq
            if abs(_wrap(yaw1 - yaw0)) > 1e-6:
                self._actions.append(_TurnAction(p0, yaw0, yaw1, after, seq_here))
                end_yaw = _wrap(yaw1)
            else:
                self._actions.append(_HoldAction(p0, yaw0, 0.0, seq_here, after))
        kind = end[0]
        if kind == "hold":
            self._actions.append(_HoldAction(end_pos, end_yaw, end[2], end[1], after))
        elif kind in ("land", "rtl"):
            mode = Mode.LAND if kind == "land" else Mode.RTL
            self._actions.append(_Handover(end_pos, end_yaw, end[1], mode, after,
                                           STATE_COMPLETE))
        elif kind == "pause":
            self._actions.append(_Handover(end_pos, end_yaw, end[1], True, after, STATE_PAUSED))
        elif kind == "end":
            self._actions.append(_Handover(end_pos, end_yaw, max(n - 1, 0), True, after,
                                           STATE_COMPLETE))
        # "next": planned again when this run is complete

    def _plan_climb_first(self, items: list[_Item], cur: _Cursor, z_target: float,
                          z_default: float) -> bool:
        """A mission started on the ground at an item that is not a NAV_TAKEOFF climbs
        vertically to ``z_target`` first (PX4 takes off to MIS_TAKEOFF_ALT so), instead of
        lifting off along a slant that drags the payload. True when a climb was planned."""
        seq = cur.seq
        while seq < len(items) and (items[seq].home or items[seq].command == _CHANGE_SPEED):
            seq += 1
        p0 = self._rest_pos.copy()
        if seq >= len(items) or items[seq].command == _TAKEOFF \
                or p0[2] >= z_target - TAKEOFF_TOL_M:
            return False
        line = _Line(p0, (p0[0], p0[1], z_target))
        climb = cur.climb_m_s if cur.climb_m_s is not None else z_default
        prof = SpeedProfile.rest_to_rest(line.length_m, [(0.0, climb)], self.acc_max_m_s2,
                                         self.jerk_max_m_s3)
        self._actions.append(_PathAction(line, prof, [], [], self._rest_yaw, cur, cur.seq,
                                         takeoff=True))
        self.last_plan_info = {"takeoff_m": line.length_m, "duration_s": prof.duration_s,
                               "implicit": True}
        return True

    def _plan_takeoff(self, it: _Item, cur: _Cursor, p0, yaw0: float, z_default: float,
                      marks) -> None:
        """NAV_TAKEOFF: climb vertically to the item's altitude (already there: reached)."""
        for _, seq, _ in marks:  # waypoints merged with where we are
            self._reached.append(seq)
        z_target = float(it.pos[2])
        cur.seq += 1
        yaw1 = math.pi / 2.0 - math.radians(it.p4) if math.isfinite(it.p4) else yaw0
        if p0[2] >= z_target - TAKEOFF_TOL_M:
            self._reached.append(it.seq)
            if abs(_wrap(yaw1 - yaw0)) > 1e-6:
                self._actions.append(_TurnAction(p0, yaw0, yaw1, cur, it.seq))
            else:
                self._actions.append(_HoldAction(p0, yaw0, 0.0, it.seq, cur))
            return
        line = _Line(p0, (p0[0], p0[1], z_target))
        climb = cur.climb_m_s if cur.climb_m_s is not None else z_default
        prof = SpeedProfile.rest_to_rest(line.length_m, [(0.0, climb)], self.acc_max_m_s2,
                                         self.jerk_max_m_s3)
        legs = [(0.0, line.length_m, yaw0, yaw1)] if abs(_wrap(yaw1 - yaw0)) > 1e-9 else []
        resume = cur.copy()
        resume.seq = it.seq
        self._actions.append(_PathAction(line, prof, [(line.length_m, it.seq, resume)], legs,
                                         yaw0, cur, it.seq, takeoff=True))
        self.last_plan_info = {"takeoff_m": line.length_m, "duration_s": prof.duration_s}

    def _run_action(self, pts, sig, marks, zones, yaw_targets, yaw0: float,
                    speed_start: float, after: _Cursor, end: tuple, z_default: float
                    ) -> _PathAction:
        """The curve through the run's points and its speed profile."""
        P = np.array(pts)
        S = np.array(sig)
        S[0] = 1.0  # the start point is held exactly
        path = None
        if len(P) > 2:
            spline, u = fit_curve(P, S, self.residual_fraction)
            try:
                path = PathCurve(spline, u)
                s_pts = path.s_points
            except ValueError as exc:  # a cusp: fly the chord to the last point instead
                log.warning("mission run: %s; flying straight to the last point", exc)
        if path is None:
            path = _Line(P[0], P[-1])
            chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0),
                                                                    axis=1))])
            s_pts = chord * (path.length_m / chord[-1])
        L = path.length_m
        # commanded speed zones (s, speed): the speed in force, then every DO_CHANGE_SPEED
        cmd = [(0.0, speed_start)] + [(float(s_pts[idx]), v) for idx, v in zones]
        cmd.sort(key=lambda z: z[0])
        climb = after.climb_m_s if after.climb_m_s is not None else z_default
        capped = self._speed_zones(path, cmd, climb, len(P))
        prof = SpeedProfile.rest_to_rest(L, capped, self.acc_max_m_s2, self.jerk_max_m_s3)
        mk = [(min(float(s_pts[idx]), prof.length_m), seq, resume) for idx, seq, resume in marks]
        legs = []
        y_prev, s_prev = yaw0, 0.0
        for idx, yaw in yaw_targets:
            s_i = float(s_pts[idx])
            legs.append((s_prev, s_i, y_prev, yaw))
            y_prev, s_prev = yaw, s_i
        end_seq = end[1] if len(end) > 1 else after.seq
        self.last_plan_info = {"points": len(P), "length_m": L, "duration_s": prof.duration_s,
                               "speeds_m_s": [v for _, v in capped]}
        log.info("mission run: %d points, %.2f m, %.1f s at %s m/s", len(P), L,
                 prof.duration_s, ", ".join(f"{v:.3f}" for _, v in capped))
        return _PathAction(path, prof, mk, legs, yaw0, after, end_seq)

    def _speed_zones(self, path, cmd: list[tuple[float, float]], climb_m_s: float,
                     n_points: int) -> list[tuple[float, float]]:
        """Speed zones (s_start, speed) of a run: the commanded speed, lowered where the curve
        needs it, so that the centripetal acceleration stays within lat_acc_max and the climb
        or descent rate within the vertical limit (the lowest limit of each such stretch, from
        one sample before it)."""
        n = max(200, 20 * n_points)
        s_smp, _, tangent, curvature = path.sample(n)
        k_cmd = np.searchsorted([z[0] for z in cmd], s_smp, side="right") - 1
        v_cmd = np.array([cmd[max(k, 0)][1] for k in k_cmd])
        kappa = np.linalg.norm(curvature, axis=1)
        tz = np.abs(tangent[:, 2])
        with np.errstate(divide="ignore"):
            v_lim = np.minimum(np.sqrt(self.lat_acc_max_m_s2 / np.maximum(kappa, 1e-12)),
                               climb_m_s / np.maximum(tz, 1e-12))
        limited = v_lim < v_cmd
        out: list[tuple[float, float]] = []
        i = 0
        while i < n:
            j = i
            while j + 1 < n and limited[j + 1] == limited[i] and k_cmd[j + 1] == k_cmd[i]:
                j += 1
            if limited[i]:
                v = float(v_lim[max(i - 1, 0):j + 2].min())
                s0 = float(s_smp[max(i - 1, 0)])
            else:
                v, s0 = float(v_cmd[i]), float(s_smp[i])
            v = max(v, _MIN_SPEED_M_S)
            if out and abs(out[-1][1] - v) < 1e-12:
                pass
            elif out and s0 <= out[-1][0]:
                out[-1] = (out[-1][0], min(out[-1][1], v))
            else:
                out.append((s0, v))
            i = j + 1
        if not out or out[0][0] > 0.0:
            out.insert(0, (0.0, float(v_cmd[0])))
        return out
