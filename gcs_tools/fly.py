"""Fly a mission over MAVLink: arm, take off if the mission has no take-off, start the
mission, follow it to the end, land, wait for the disarm.

Waiting is in sim time where the vehicle tells it (``time_boot_ms`` of qball-autopilot's
telemetry is sim time), so the same limits hold at any speed factor; two wall-clock watchdogs
catch what sim time cannot: a silent link (no message from the vehicle) and a frozen
simulation (sim time not advancing).

Progress comes from MISSION_ITEM_REACHED and MISSION_CURRENT. The mission counts as complete
when the last item is reached, when MISSION_CURRENT reports MISSION_STATE_COMPLETE, when the
vehicle leaves AUTO.MISSION at its last item, or when it disarms after starting its last item
(a mission that ends with NAV_LAND lands and disarms by itself).

The operator's single commands (``qball-gcs arm``, ``takeoff``, ``land``, ``mode``, ...:
:func:`operator_command`) use the same waits: each prints the vehicle's COMMAND_ACK result and
then waits, in sim time, for the state it asked for, because an ACCEPTED only says the vehicle
will try. :func:`make_safe` is what an interrupted ``fly`` leaves behind: a vehicle that lands
(or holds), never one that keeps flying a mission nobody watches.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

from qball_common.mavwire import mavlink  # the MAVLink 2 dialect, set up once

from qball_common.geodesy import GeoOrigin
from gcs_tools.mavclient import (CommandRejected, Connection, GcsError, LinkTimeout,
                                 command_int, command_long, result_name)
from gcs_tools.mission_client import MISSION_PATIENCE_S, download_mission, upload_mission
from gcs_tools.missionfile import (Mission, MissionItem, command_name, item_position_enu_m)
from qball_common.wording import counted

__all__ = ["FlyOptions", "FlightResult", "MissionInterrupted", "Console", "wait_until", "wait_sim", "arm",
           "takeoff", "start_mission", "follow_mission", "land_and_disarm", "fly",
           "estimate_duration_s", "PX4_MODES", "OPERATOR_WAIT_S", "mode_from_name",
           "operator_command", "OrbitRequest", "ORBIT_YAW",
           "make_safe"]

_ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
_AUTO_MISSION = "AUTO.MISSION"
_LANDING_MODES = ("AUTO.LAND", "AUTO.RTL")
_HOLD = "AUTO.LOITER"
_DEFAULT_SPEED_M_S = 0.5  # for the duration estimate when the mission sets no speed


@dataclass
class FlyOptions:
    """Limits in sim seconds (wall seconds for the watchdogs)."""
    takeoff_alt_m: float | None = None  # when the mission has no take-off (default: first item)
    arm_timeout_s: float = 30.0
    takeoff_timeout_s: float = 60.0
    mission_timeout_s: float | None = None  # None: 2 x the estimated duration + 60 s
    land: bool = True
    land_timeout_s: float = 90.0
    start: str = "auto"  # "command" (MISSION_START), "mode" (DO_SET_MODE AUTO.MISSION), "auto"
    retry_arm: bool = True  # False: a refused arming is an error at once (e.g. clock held)
    silent_wall_s: float = 5.0  # no message at all from the vehicle
    stall_wall_s: float = 10.0  # sim time not advancing


class MissionInterrupted(GcsError):
    """The mission stopped before its end while the vehicle flew it (it left AUTO.MISSION: a
    failsafe, another ground station; it disarmed; it went silent): the message says what
    happened and what to do; ``where`` what happened alone, ``vehicle_said`` the vehicle's
    last STATUSTEXT of WARNING or worse since the arming (None: none), ``result`` the flight
    so far (:func:`fly` fills the last two)."""

    def __init__(self, message: str, where: str, vehicle_said: str | None = None,
                 result: "FlightResult | None" = None):
        super().__init__(message)
        self.where, self.vehicle_said, self.result = where, vehicle_said, result


@dataclass
class FlightResult:
    n_items: int
    arm_time_s: float | None = None
    start_time_s: float | None = None
    complete_time_s: float | None = None
    disarm_time_s: float | None = None
    reached: list[int] = field(default_factory=list)
    how_complete: str = ""


class Console:
    """Where the flight's progress goes: lines on ``out`` and, on a terminal, a tqdm bar."""

    def __init__(self, out=None, quiet: bool = False, bar: bool | None = None):
        self.out = out or sys.stdout
        self.quiet = quiet
        self.bar_enabled = (not quiet) and (sys.stderr.isatty() if bar is None else bar)
        self._bar = None

    def line(self, text: str) -> None:
        if self.quiet:
            return
        if self._bar is not None:
            self._bar.write(text, file=self.out)
        else:
            print(text, file=self.out, flush=True)

    def start_bar(self, total: int, desc: str) -> None:
        if not self.bar_enabled:
            return
        from tqdm import tqdm
        self._bar = tqdm(total=total, desc=desc, unit="item", file=sys.stderr,
                         dynamic_ncols=True, leave=False)

    def bar(self, done: int, postfix: str = "") -> None:
        if self._bar is not None:
            self._bar.n = done
            if postfix:
                self._bar.set_postfix_str(postfix, refresh=False)
            self._bar.refresh()

    def close_bar(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def _t(conn: Connection) -> float:
    """The vehicle's sim time, or the wall clock when it does not tell (s)."""
    st = conn.state.sim_time_s
    return st if st is not None else time.monotonic()


class _Elapsed:
    """Sim seconds since it was made. The wall clock stands in until the vehicle tells its sim
    time, and the first sim time heard restarts the count: the two clocks cannot be
    subtracted from each other (a start on the monotonic clock, thousands of seconds, against
    sim times of tens of seconds never times out)."""

    def __init__(self, conn: Connection):
        self.conn = conn
        self.told = conn.state.sim_time_s is not None
        self.t0 = _t(conn)

    def __call__(self) -> float:
        st = self.conn.state.sim_time_s
        if not self.told and st is not None:
            self.told, self.t0 = True, st
        return _t(self.conn) - self.t0


def _fmt_t(conn: Connection) -> str:
    st = conn.state.sim_time_s
    return f"sim t = {st:.2f} s" if st is not None else "sim t = ?"


def wait_until(conn: Connection, cond: Callable[[], object], sim_timeout_s: float, what: str,
               opts: FlyOptions | None = None, on_tick: Callable[[], None] | None = None):
    """Process messages until ``cond()`` is truthy (returns its value). LinkTimeout after
    ``sim_timeout_s`` of sim time, when the vehicle goes silent or the simulation freezes."""
    opts = opts or FlyOptions()
    elapsed = _Elapsed(conn)
    while True:
        value = cond()
        if value:
            return value
        conn.recv(0.05)
        now = time.monotonic()
        st = conn.state
        if on_tick is not None:
            on_tick()
        if elapsed() > sim_timeout_s:
            raise LinkTimeout(f"timed out after {sim_timeout_s:g} s of sim time waiting for "
                              f"{what} (mode {st.mode}, {'armed' if st.armed else 'disarmed'},"
                              f" {_fmt_t(conn)})")
        if st.last_message_wall_s is not None and now - st.last_message_wall_s > \
                opts.silent_wall_s:
            raise LinkTimeout(f"lost the vehicle while waiting for {what}: no message for "
                              f"{opts.silent_wall_s:g} s (did qball-autopilot stop?)")
        if st.sim_time_wall_s is not None and now - st.sim_time_wall_s > opts.stall_wall_s:
            raise LinkTimeout(f"the simulation stopped advancing at {_fmt_t(conn)} while "
                              f"waiting for {what} (no new sim time for {opts.stall_wall_s:g} "
                              f"s wall: did qball-sitl stop?)")


def wait_sim(conn: Connection, dt_s: float, opts: FlyOptions | None = None) -> None:
    """Let ``dt_s`` of sim time pass (at most about 10 dt of wall time when sim time is not
    known)."""
    elapsed = _Elapsed(conn)
    wall_end = time.monotonic() + max(0.05, 10 * dt_s)
    wait_until(conn, lambda: elapsed() >= dt_s or (conn.state.sim_time_s is None
                                                      and time.monotonic() > wall_end),
               dt_s + 5.0, f"{dt_s:g} s to pass", opts)


def _refusal(conn: Connection, st0: int, result: int) -> str:
    """The refusal's result and the vehicle's reason: the last warning (or worse) STATUSTEXT
    since ``st0`` (an informational one, e.g. "armed" arriving late, is not a reason)."""
    conn.drain(0.05)
    texts = conn.statustexts_since(st0, max_severity=mavlink.MAV_SEVERITY_WARNING)
    return result_name(result) + (f": {texts[-1]}" if texts else "")


def arm(conn: Connection, opts: FlyOptions, console: Console) -> float:
    """Arm, retrying while the vehicle's preflight checks refuse (e.g. no position estimate
    yet); returns the sim time of arming."""
    elapsed = _Elapsed(conn)
    said: set[str] = set()
    while True:
        st0 = conn.state.statustext_count
        result = command_long(conn, _ARM, (1.0,))
        if result == mavlink.MAV_RESULT_ACCEPTED:
            # the vehicle said yes: armed from now on, without waiting up to a second for
            # the HEARTBEAT that says so (the next one confirms it or not)
            conn.state.base_mode |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            conn.drain(0.0)
            t = _t(conn)
            console.line(f"armed at {_fmt_t(conn)}")
            return t
        why = _refusal(conn, st0, result)
        if why not in said:
            said.add(why)
            console.line(f"arming refused ({why}); retrying")
        if not opts.retry_arm or result not in (mavlink.MAV_RESULT_DENIED,
                                                mavlink.MAV_RESULT_TEMPORARILY_REJECTED):
            raise CommandRejected(f"the vehicle refused to arm: {why}", result)
        if elapsed() > opts.arm_timeout_s:
            raise CommandRejected(f"the vehicle still refused to arm after "
                                  f"{opts.arm_timeout_s:g} s of sim time: {why}", result)
        wait_sim(conn, 0.1, opts)


def _first_positional(items: Sequence[MissionItem]) -> MissionItem | None:
    return next((it for it in items if it.is_positional), None)


def has_takeoff(items: Sequence[MissionItem]) -> bool:
    first = _first_positional(items)
    return first is not None and first.command == mavlink.MAV_CMD_NAV_TAKEOFF


def takeoff(conn: Connection, alt_m: float, opts: FlyOptions, console: Console) -> None:
    """NAV_TAKEOFF to ``alt_m`` above home; waits until the climb is done."""
    st0 = conn.state.statustext_count
    result = command_long(conn, mavlink.MAV_CMD_NAV_TAKEOFF,
                          (0, 0, 0, math.nan, math.nan, math.nan, alt_m))
    if result != mavlink.MAV_RESULT_ACCEPTED:
        raise CommandRejected(f"the vehicle refused to take off: "
                              f"{_refusal(conn, st0, result)}", result)
    console.line(f"taking off to {alt_m:g} m at {_fmt_t(conn)}")
    st = conn.state
    wait_until(conn, lambda: (st.relative_alt_m >= alt_m - 0.1
                              or st.pos_enu_m[2] >= alt_m - 0.1),
               opts.takeoff_timeout_s, f"the take-off to {alt_m:g} m", opts)
    console.line(f"at {alt_m:g} m at {_fmt_t(conn)}")


def start_mission(conn: Connection, n_items: int, opts: FlyOptions, console: Console) -> str:
    """MISSION_START (300) and/or DO_SET_MODE AUTO.MISSION (176); returns what worked."""
    tried = []
    if opts.start in ("auto", "command"):
        st0 = conn.state.statustext_count
        r = command_long(conn, mavlink.MAV_CMD_MISSION_START, (0, max(0, n_items - 1)))
        if r == mavlink.MAV_RESULT_ACCEPTED:
            return "MISSION_START"
        tried.append(f"MISSION_START {_refusal(conn, st0, r)}")
    if opts.start in ("auto", "mode"):
        st0 = conn.state.statustext_count
        r = command_long(conn, mavlink.MAV_CMD_DO_SET_MODE,
                         (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 4))  # PX4 AUTO.MISSION
        if r == mavlink.MAV_RESULT_ACCEPTED:
            return "DO_SET_MODE AUTO.MISSION"
        tried.append(f"DO_SET_MODE AUTO.MISSION {_refusal(conn, st0, r)}")
    raise CommandRejected("the vehicle would not start the mission: " + "; ".join(tried),
                          mavlink.MAV_RESULT_DENIED)


#: commands whose param1 is a time the vehicle holds, s
_HOLDING_COMMANDS = frozenset({mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_SPLINE_WAYPOINT,
                               mavlink.MAV_CMD_NAV_LOITER_TIME, mavlink.MAV_CMD_NAV_DELAY})


def estimate_duration_s(mission: Mission) -> float:
    """Rough flight time of a mission: path length at its speed, the times it holds (a
    waypoint's hold, LOITER_TIME, NAV_DELAY), climbs and descents (used for the default
    timeout)."""
    speed = _DEFAULT_SPEED_M_S
    total = 0.0
    prev = (0.0, 0.0, 0.0)
    for item in mission.items:
        if item.command == mavlink.MAV_CMD_DO_CHANGE_SPEED and item.param2 > 0:
            speed = item.param2
        elif item.command in _HOLDING_COMMANDS and math.isfinite(item.param1) \
                and item.param1 > 0:
            total += item.param1
        if item.is_positional:
            try:
                pos = item_position_enu_m(item, mission.home)
            except ValueError:
                continue
            horiz = math.hypot(pos[0] - prev[0], pos[1] - prev[1])
            climb = abs(pos[2] - prev[2])
            if horiz > 0.05:
                total += math.hypot(horiz, climb) / max(speed, 0.05)
            else:  # take-off, landing: at about the climb / landing speed
                total += climb / 0.3
            prev = pos
    return total


def follow_mission(conn: Connection, items: Sequence[MissionItem], timeout_s: float,
                   opts: FlyOptions, console: Console, result: FlightResult,
                   on_tick: Callable[[], None] | None = None,
                   reached_before: int | None = None) -> None:
    """Wait for the mission to complete, reporting every item reached (the MISSION_ITEM_REACHED
    after the first ``reached_before`` ones, default: from now)."""
    st = conn.state
    n = len(items)
    if reached_before is None:
        reached_before = len(st.reached)
    seen_auto = [False]
    paused = [False]  # another ground station selected HOLD: wait for MISSION again
    announced: set[int] = set()
    console.start_bar(n, "mission")

    def report_progress() -> None:
        for seq in st.reached[reached_before:]:
            if seq in announced:
                continue
            announced.add(seq)
            name = command_name(items[seq].command) if 0 <= seq < n else "?"
            console.line(f"  item {seq + 1}/{n} {name} reached at {_fmt_t(conn)}")
        err = [st.named.get(k, math.nan) for k in ("ERR_X", "ERR_Y", "ERR_Z")]
        post = f"{_fmt_t(conn)} {st.mode}"
        if all(math.isfinite(e) for e in err):
            post += f" |err| {math.sqrt(sum(e * e for e in err)):.3f} m"
        console.bar(len(announced), post)

    modes_read = [len(st.mode_changes)]
    left_as = [None]  # the first mode after AUTO.MISSION (or after a pause) since the last check

    def done() -> str:
        report_progress()
        if on_tick is not None:
            on_tick()
        # the modes said since the last check, in order: the one the mission was left for
        # counts, not whichever came last (a short AUTO.LAND, then POSCTL after the disarm)
        for name in st.mode_changes[modes_read[0]:]:
            if name == _AUTO_MISSION:
                seen_auto[0] = True
                left_as[0] = None
            elif seen_auto[0] and left_as[0] in (None, _HOLD):
                left_as[0] = name  # (a mode after a pause ends the pause)
        modes_read[0] = len(st.mode_changes)
        if st.mode == _AUTO_MISSION:
            seen_auto[0] = True
        if n - 1 in st.reached[reached_before:]:
            return "last item reached"
        if seen_auto[0] and st.mission_state == mavlink.MISSION_STATE_COMPLETE:
            return "MISSION_STATE_COMPLETE"
        at_last = st.mission_seq is not None and st.mission_seq >= n - 1
        if seen_auto[0] and st.mode == _AUTO_MISSION and paused[0]:
            paused[0] = False
            console.line(f"mission resumed at {_fmt_t(conn)} at item "
                         f"{(st.mission_seq or 0) + 1}/{n}")
        if seen_auto[0] and st.mode != _AUTO_MISSION:
            mode = left_as[0] or st.mode  # (the mode the mission was left for)
            seq = st.mission_seq
            own_rtl = (mode == "AUTO.RTL" and seq is not None and 0 <= seq < n
                       and items[seq].command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)
            if own_rtl:  # the mission's NAV_RETURN_TO_LAUNCH hands over to RTL
                return f"switched to {mode} at the mission's RTL (item {seq + 1}/{n})"
            if at_last and mode not in _LANDING_MODES:
                return f"switched to {mode} at the last item"
            if mode == _HOLD and st.armed:  # a pause (QGC's "Pause", another GCS's HOLD)
                if not paused[0]:
                    paused[0] = True
                    console.line(f"mission paused (AUTO.LOITER) at {_fmt_t(conn)} at item "
                                 f"{(st.mission_seq or 0) + 1}/{n}, by another ground station: "
                                 f"waiting for AUTO.MISSION again (Ctrl-C lands it, or holds with --on-interrupt hold)")
                return ""
            where = (f"mission interrupted: the vehicle switched to {mode} at item "
                     f"{(st.mission_seq or 0) + 1}/{n} ({_fmt_t(conn)})")
            if mode == "AUTO.LAND":
                msg = (f"{where} and is landing there; it disarms after touchdown "
                               f"('qball-gcs disarm' if it stays armed on the ground)")
            elif mode == "AUTO.RTL":
                msg = f"{where} and is returning home, where it lands and disarms"
            elif not st.armed:  # e.g. a failsafe cut the motors: nothing left to land
                msg = (f"{where} and is disarmed, "
                       + ("its motors off in the air: it falls to the ground"
                          if st.landed != "ON_GROUND" else "on the ground")
                       + " (nothing to land; 'qball-gcs arm' to fly again)")
            else:
                msg = (f"{where} and is "
                       f"{'in the air' if st.landed != 'ON_GROUND' else 'on the ground'}"
                       f", armed: 'qball-gcs land' lands it; with no ground station left it "
                       f"takes the GCS-loss action (NAV_GCS_ACT, land by default) "
                       f"COM_GCS_TIMEOUT s after this command exits")
            raise MissionInterrupted(msg, where)
        if not st.armed and st.heartbeats:
            if at_last:
                return "disarmed after the last item"
            raise GcsError(f"the vehicle disarmed during the mission at item "
                           f"{(st.mission_seq or 0) + 1}/{n} ({_fmt_t(conn)})")
        return ""

    try:
        how = wait_until(conn, done, timeout_s, "the mission to complete", opts)
    finally:
        console.close_bar()
    report_progress()
    result.reached = list(st.reached[reached_before:])
    result.how_complete = how
    result.complete_time_s = conn.state.sim_time_s
    if how == "last item reached":  # the sim time the vehicle said so, not when we looked
        result.complete_time_s = st.reached_t_s[reached_before + result.reached.index(n - 1)]
    console.line(f"mission complete at {_fmt_t(conn)} ({how})")


def land_and_disarm(conn: Connection, opts: FlyOptions, console: Console,
                    result: FlightResult, mission_lands: bool = False) -> None:
    """Land (unless the vehicle is landing or on the ground already, or ``mission_lands``:
    its last item, a NAV_LAND, is being landed or was reached) and wait for the disarm."""
    st = conn.state
    if mission_lands and st.armed:
        touched = result.n_items - 1 in result.reached  # reached at the touchdown
        console.line(f"the mission's NAV_LAND touched down at {_fmt_t(conn)}; waiting for the "
                     f"disarm" if touched else
                     f"landing (the mission's NAV_LAND) at {_fmt_t(conn)}")
    elif st.armed and opts.land and st.mode not in _LANDING_MODES \
            and st.landed != "ON_GROUND":
        st0 = st.statustext_count
        r = command_long(conn, mavlink.MAV_CMD_NAV_LAND,
                         (0, 0, 0, math.nan, math.nan, math.nan, math.nan))
        if r != mavlink.MAV_RESULT_ACCEPTED:
            raise CommandRejected(f"the vehicle refused to land: {_refusal(conn, st0, r)}", r)
        console.line(f"landing at {_fmt_t(conn)}")
    if not opts.land and not mission_lands and st.armed:
        return
    wait_until(conn, lambda: not st.armed, opts.land_timeout_s, "the disarm after landing",
               opts)
    result.disarm_time_s = st.sim_time_s
    console.line(f"disarmed at {_fmt_t(conn)} (landed)")


def fly(conn: Connection, mission: Mission | None, opts: FlyOptions, console: Console, *,
        on_armed: Callable[[float], None] | None = None,
        on_started: Callable[[], None] | None = None,
        on_tick: Callable[[], None] | None = None) -> FlightResult:
    """Fly ``mission`` (uploaded first) or, when None, the mission already on the vehicle
    (downloaded to follow it). ``on_armed(t_arm_s)`` runs right after arming (e.g. to schedule
    wind), ``on_started()`` right after the vehicle accepted the mission start (e.g. to release
    a held simulator clock), ``on_tick()`` on every loop while the mission flies."""
    st = conn.state
    # refused before anything is sent: the vehicle keeps the mission it has
    if st.armed:
        conn.await_landed_state()
        raise GcsError(f"the vehicle is already armed ({st.mode}, {st.landed_words}): "
                       f"'qball-gcs land' lands it (then it disarms), 'qball-gcs disarm' "
                       f"disarms it on the ground; then fly again")
    if mission is not None and not mission.items:
        raise GcsError("the mission is empty: nothing to fly (the vehicle keeps its mission)")
    if mission is not None:
        t0 = time.monotonic()
        upload_mission(conn, mission.items, patience_s=MISSION_PATIENCE_S)
        console.line(f"uploaded {len(mission.items)} items in {time.monotonic() - t0:.2f} s")
        items = list(mission.items)
    else:
        items = download_mission(conn, patience_s=MISSION_PATIENCE_S)
        console.line(f"flying the vehicle's mission of {counted(len(items), 'item')}")
        first = _first_positional(items)  # stands in for home in the duration estimate
        mission = Mission(items=items, home=GeoOrigin(first.lat_deg, first.lon_deg, 0.0)
                          if first is not None else GeoOrigin(0.0, 0.0, 0.0))
    if not items:
        raise GcsError("the mission is empty: nothing to fly")
    result = FlightResult(n_items=len(items))
    texts_before = st.statustext_count
    result.arm_time_s = arm(conn, opts, console)
    try:
        if on_armed is not None:
            on_armed(result.arm_time_s)
        if not has_takeoff(items):
            first = _first_positional(items)
            alt = opts.takeoff_alt_m
            if alt is None:
                alt = first.alt_m if first is not None and first.frame in (3, 6) else 1.0
            takeoff(conn, max(alt, 0.2), opts, console)
        reached_before = len(st.reached)
        how = start_mission(conn, len(items), opts, console)
    except Exception as exc:  # (Ctrl-C: the caller makes it safe)
        # armed, but the flight cannot go on: not left armed on the ground (or hovering)
        console.close_bar()
        try:
            outcome = make_safe(conn, console)
        except Exception as again:  # noqa: BLE001 - the first error is the one to report
            outcome = (f"could not make the vehicle safe ({again}): 'qball-gcs land' or "
                       f"'qball-gcs disarm'")
        if isinstance(exc, GcsError):
            exc.args = (f"{exc}; {outcome}",) + exc.args[1:]
        else:
            console.line(outcome)
        raise
    result.start_time_s = st.sim_time_s
    if on_started is not None:
        on_started()
    console.line(f"mission started ({how}) at {_fmt_t(conn)}")
    timeout = opts.mission_timeout_s
    if timeout is None:
        timeout = 2.0 * estimate_duration_s(mission) + 60.0
    try:
        follow_mission(conn, items, timeout, opts, console, result, on_tick, reached_before)
    except GcsError as exc:
        # the vehicle's own reason (a failsafe's STATUSTEXT) beside ours, and the flight so
        # far for a caller that reports it
        said = (conn.statustexts_since(texts_before, max_severity=mavlink.MAV_SEVERITY_CRITICAL)
                or conn.statustexts_since(texts_before,
                                          max_severity=mavlink.MAV_SEVERITY_WARNING))
        said = said[-1] if said else None
        where = exc.where if isinstance(exc, MissionInterrupted) else str(exc)
        outcome = ""
        if isinstance(exc, LinkTimeout) and st.armed:
            # the mission took longer than --timeout: not left flying it unattended
            console.close_bar()
            try:
                outcome = "; " + make_safe(conn, console)
            except Exception as again:  # noqa: BLE001 - the timeout is the error to report
                outcome = (f"; could not make the vehicle safe ({again}): 'qball-gcs land' or "
                           f"'qball-gcs disarm'")
        raise MissionInterrupted(f"{exc}" + (f" (the vehicle said: {said})" if said else "")
                                 + outcome, where, said, result) from exc
    # the vehicle lands the mission's NAV_LAND itself (it is reached at touchdown)
    mission_lands = (items[-1].command == mavlink.MAV_CMD_NAV_LAND
                     and (len(items) - 1 in result.reached or st.mode in _LANDING_MODES))
    land_and_disarm(conn, opts, console, result, mission_lands)
    # the vehicle's reports as they stand at the end, when all it sent before the disarm has
    # arrived: the same account of the flight however its messages were batched on the way
    result.reached = list(st.reached[reached_before:])
    last = len(items) - 1
    if last in result.reached:
        result.how_complete = "last item reached"
        result.complete_time_s = st.reached_t_s[reached_before + result.reached.index(last)]
    return result


# ------------------------------------------------------------------------- operator commands
#: The PX4 mode names qball-autopilot supports (``qball-gcs mode NAME``), as (main, sub) of
#: PX4's custom_mode; HOLD and the short names are aliases.
PX4_MODES = {"POSCTL": (3, 0), "AUTO.LOITER": (4, 3), "AUTO.TAKEOFF": (4, 2),
             "AUTO.MISSION": (4, 4), "AUTO.RTL": (4, 5), "AUTO.LAND": (4, 6),
             "OFFBOARD": (6, 0), "POSCTL.ORBIT": (3, 1)}
_MODE_ALIASES = {"POSITION": "POSCTL", "HOLD": "AUTO.LOITER", "LOITER": "AUTO.LOITER",
                 "TAKEOFF": "AUTO.TAKEOFF", "MISSION": "AUTO.MISSION", "RTL": "AUTO.RTL",
                 "LAND": "AUTO.LAND", "ORBIT": "POSCTL.ORBIT"}


#: How long each operator command waits for its state by default (sim seconds).
OPERATOR_WAIT_S = {"arm": 5.0, "disarm": 5.0, "takeoff": FlyOptions.takeoff_timeout_s,
                   "land": FlyOptions.land_timeout_s, "rtl": 5.0, "hold": 5.0, "mode": 5.0,
                   "orbit": 5.0}

#: ``qball-gcs orbit --yaw``: name -> ORBIT_YAW_BEHAVIOUR
ORBIT_YAW = {"centre": 0, "heading": 1, "tangent": 3}


@dataclass(frozen=True)
class OrbitRequest:
    """``qball-gcs orbit``: a DO_ORBIT. ``radius_m`` signed as MAVLink's (positive clockwise
    seen from above); ``around_en_m`` the centre east and north of home, m (None: the
    vehicle's position, or the current centre when orbiting); ``alt_m`` the height above home
    (None: as now); ``turns`` how many times round (None: forever)."""
    radius_m: float
    speed_m_s: float | None = None
    around_en_m: tuple[float, float] | None = None
    alt_m: float | None = None
    turns: float | None = None
    yaw: str = "centre"


def _home_deg_m(conn: Connection) -> tuple[float, float, float]:
    """The vehicle's home (latitude, longitude deg, altitude m AMSL): its HOME_POSITION, asked
    for by REQUEST_MESSAGE. LinkTimeout when none comes."""
    def is_home(m) -> bool:
        return m.get_msgId() == mavlink.MAVLINK_MSG_ID_HOME_POSITION and conn.from_target(m)

    r = command_long(conn, mavlink.MAV_CMD_REQUEST_MESSAGE,
                     (float(mavlink.MAVLINK_MSG_ID_HOME_POSITION),))
    m = conn.wait(is_home, 3.0) if r == mavlink.MAV_RESULT_ACCEPTED else None
    if m is None:
        raise LinkTimeout(f"no HOME_POSITION from the vehicle ({result_name(r)}): the centre "
                          f"and the height are counted from home")
    return m.latitude * 1e-7, m.longitude * 1e-7, m.altitude / 1000.0


def _send_orbit(conn: Connection, o: OrbitRequest, console: Console) -> None:
    """DO_ORBIT as COMMAND_INT in the GLOBAL frame (latitude, longitude degE7, AMSL: read the
    same way under both identities), the centre and the height counted from the vehicle's
    home (HOME_POSITION)."""
    int32_max = 0x7FFFFFFF
    x = y = int32_max
    z = math.nan
    if o.around_en_m is not None or o.alt_m is not None:
        lat, lon, alt = _home_deg_m(conn)
        if o.around_en_m is not None:
            import pymap3d
            c_lat, c_lon, _ = pymap3d.enu2geodetic(o.around_en_m[0], o.around_en_m[1], 0.0,
                                                   lat, lon, alt, deg=True)
            x, y = int(round(float(c_lat) * 1e7)), int(round(float(c_lon) * 1e7))
        if o.alt_m is not None:
            z = alt + o.alt_m
    sweep = math.nan if o.turns is None else 2.0 * math.pi * o.turns
    speed = math.nan if o.speed_m_s is None else o.speed_m_s
    turn = "clockwise" if o.radius_m > 0 else "counter-clockwise"
    what = (f"orbit {abs(o.radius_m):g} m {turn}"
            + (f" at {o.speed_m_s:g} m/s" if o.speed_m_s is not None else ""))
    params = (o.radius_m, speed, float(ORBIT_YAW[o.yaw]), sweep)
    _send(conn, mavlink.MAV_CMD_DO_ORBIT, params, what, console,
          send=lambda: command_int(conn, mavlink.MAV_CMD_DO_ORBIT, mavlink.MAV_FRAME_GLOBAL,
                                   params, x, y, z))


def mode_from_name(text: str) -> str:
    """The canonical PX4 mode name of ``text`` (any case, aliases accepted); ValueError."""
    name = str(text).strip().upper()
    name = _MODE_ALIASES.get(name, name)
    if name not in PX4_MODES:
        raise ValueError(f"unknown mode {text!r}; choose from {', '.join(PX4_MODES)} (or "
                         f"{', '.join(_MODE_ALIASES)})")
    return name


def _send(conn: Connection, command: int, params: Sequence[float], what: str,
          console: Console, send: Callable[[], int] | None = None) -> None:
    """COMMAND_LONG (or ``send()``, another way of sending that returns the MAV_RESULT);
    prints the vehicle's answer; CommandRejected (with the STATUSTEXT reason) unless
    ACCEPTED."""
    st0 = conn.state.statustext_count
    r = command_long(conn, command, params) if send is None else send()
    if r != mavlink.MAV_RESULT_ACCEPTED:
        raise CommandRejected(f"{what}: the vehicle answered {_refusal(conn, st0, r)}", r)
    conn.drain(0.05)
    texts = conn.statustexts_since(st0)  # what the vehicle said about it, in order
    console.line(f"{what}: {result_name(r)}" + (f" ({'; '.join(texts)})" if texts else ""))


def _mode_params(name: str) -> tuple[float, ...]:
    main, sub = PX4_MODES[name]
    # NaN in param4..7: the PX4 reading of DO_SET_MODE also for sub-mode 0 (POSCTL, OFFBOARD)
    return (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub),
            math.nan, math.nan, math.nan, math.nan)


def operator_command(conn: Connection, action: str, console: Console, *,
                     alt_m: float | None = None, mode: str | None = None, force: bool = False,
                     wait: bool = True, timeout_s: float | None = None,
                     opts: FlyOptions | None = None, orbit: OrbitRequest | None = None) -> None:
    """One operator command (``arm``, ``disarm``, ``takeoff``, ``land``, ``rtl``, ``hold``,
    ``mode``, ``orbit``): sends it, prints the COMMAND_ACK result (CommandRejected with the
    vehicle's STATUSTEXT reason on a refusal) and, with ``wait``, waits in sim time (at most
    ``timeout_s``) for the state it asked for: armed / disarmed, the take-off altitude, the
    touchdown and disarm, the mode."""
    opts = opts or FlyOptions()
    st = conn.state
    if action == "arm":
        _send(conn, _ARM, (1.0,), "arm", console)
        target, cond = "armed", lambda: st.armed
    elif action == "disarm":
        _send(conn, _ARM, (0.0, 21196.0 if force else 0.0), "disarm" + (" (forced)" if force
                                                                         else ""), console)
        target, cond = "disarmed", lambda: not st.armed
    elif action == "takeoff":
        assert alt_m is not None
        _send(conn, mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, math.nan, math.nan, math.nan, alt_m),
              f"takeoff to {alt_m:g} m", console)
        if not st.armed:  # PX4's order (QGC's too): the vehicle climbs when it is armed
            console.line(f"the vehicle is disarmed: it takes off to {alt_m:g} m when armed "
                         f"('qball-gcs arm')")
            return
        target = f"{alt_m:g} m above home"
        cond = lambda: (st.relative_alt_m >= alt_m - 0.1  # noqa: E731
                        or st.pos_enu_m[2] >= alt_m - 0.1)
    elif action == "land":
        _send(conn, mavlink.MAV_CMD_NAV_LAND, (0, 0, 0, math.nan, math.nan, math.nan, math.nan),
              "land", console)
        target, cond = "touchdown and disarm", lambda: not st.armed
    elif action == "rtl":
        _send(conn, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, (), "rtl", console)
        target, cond = "return under way", lambda: st.mode in ("AUTO.RTL", "AUTO.LAND") \
            or not st.armed
    elif action in ("hold", "mode"):
        name = "AUTO.LOITER" if action == "hold" else mode_from_name(mode or "")
        _send(conn, mavlink.MAV_CMD_DO_SET_MODE, _mode_params(name), f"mode {name}", console)
        target, cond = f"mode {name}", lambda: st.mode == name
    elif action == "orbit":
        assert orbit is not None
        _send_orbit(conn, orbit, console)
        target, cond = "mode POSCTL.ORBIT", lambda: st.mode == "POSCTL.ORBIT"
    else:
        raise ValueError(action)
    if not wait:
        return
    wait_until(conn, cond, OPERATOR_WAIT_S[action] if timeout_s is None else timeout_s, target,
               opts)
    conn.await_landed_state()
    console.line(f"{target} at {_fmt_t(conn)} (mode {st.mode}, "
                 f"{'armed' if st.armed else 'disarmed'}, {st.landed_words})")


def make_safe(conn: Connection, console: Console, *, hold: bool = False) -> str:
    """After an interrupted flight: leave the vehicle in a safe, stated state and return the
    line that says so (and what to do next). In the air it lands (or holds, ``hold``); armed
    on the ground it disarms; disarmed it is left alone."""
    st = conn.state
    conn.drain(0.1)  # the latest HEARTBEAT / EXTENDED_SYS_STATE
    if not st.armed:
        return "the vehicle is disarmed; nothing to do"
    conn.await_landed_state()  # not yet reported (just connected): counts as airborne
    airborne = st.landed != "ON_GROUND" or st.relative_alt_m > 0.1
    if not airborne:
        _send(conn, _ARM, (0.0,), "disarm", console)
        return "the vehicle was armed on the ground and is now disarming"
    if st.mode in _LANDING_MODES and not hold:
        return (f"the vehicle is already in {st.mode}; 'qball-gcs disarm' after touchdown if "
                f"it stays armed")
    if hold:
        _send(conn, mavlink.MAV_CMD_DO_SET_MODE, _mode_params("AUTO.LOITER"),
              "mode AUTO.LOITER", console)
        return ("the vehicle is holding its position in the air (AUTO.LOITER): 'qball-gcs "
                "land' to land it, 'qball-gcs rtl' to bring it home, 'qball-gcs fly' does "
                "not start from the air")
    _send(conn, mavlink.MAV_CMD_NAV_LAND, (0, 0, 0, math.nan, math.nan, math.nan, math.nan),
          "land", console)
    return ("the vehicle is landing (AUTO.LAND) and disarms after touchdown; 'qball-gcs "
            "disarm' if it stays armed on the ground")
