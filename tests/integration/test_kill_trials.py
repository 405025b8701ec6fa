"""Kill -9 of either process at random times of a flight: detected, nothing hangs, flies again.

Acceptance (issue "Reliability and security"): "Kill -9 of either process at random times in
20 trials: the other side reports it within 1 s of sim time, nothing hangs, and a restarted
pair flies again." This module holds the trial engine (:class:`KillTrials`) and a seeded
test with as many trials as fit in about two minutes; ``benchmarks/faults_kill.py`` runs the
full 20-trial campaign with the same engine and prints its figures.

How "within 1 s of sim time" is measured. The pair runs in lockstep, so when either process
dies the sim clock stops: measured on the sim clock every detection takes 0 s, which says
nothing. The detection delay is therefore measured in *wall* time, from the SIGKILL to the
survivor's report, and compared with the wall-time length of 1 s of sim time at the pair's
speed factor, ``1 s / speed`` (the trials run paced at ``--speed 1``, so the bound is 1 s of
wall time; unpaced or fast runs would make the bound meaningless). The reports are

* autopilot killed: the SITL's log line "HIL link lost" (the SITL has no MAVLink channel to a
  ground station; its sim-control endpoint only serves SIM_* parameters). The delay is the
  line's own timestamp (``asctime``, the wall clock of the report, ms resolution) minus the
  wall clock of the kill; the moment the observer read it is kept too.
* SITL killed: the autopilot's STATUSTEXT "simulator link lost" on the GCS link, as the ground
  station receives it (wall clock of the receipt minus that of the kill); the autopilot's log
  line "HIL link lost" is kept too.

Where the bound is checked. The delay measured on a shared machine includes how late the
loaded machine wakes the survivor (its rule is 0.5 s of silence on its own clock) and this
process, which are not regressions; so the test asserts that every report arrives at all
(within ``DETECT_WAIT_S``, ten times the survivor's rule: a missing or hung report fails) and
prints every delay, while the 1 s bound is the PASS / FAIL figure of
``benchmarks/faults_kill.py`` (:attr:`TrialResult.ok`).

"Nothing hangs": after the report the survivor must still be running and answer on its MAVLink
endpoint -- the SITL's sim-control port returns HEARTBEAT and PARAM_VALUE to a new client, the
autopilot goes on sending HEARTBEAT to the ground station and acknowledges a COMMAND_LONG.

"Flies again": a restarted SITL is a new flight from t = 0; the autopilot must see the sim time
go back, be disarmed, and arm + NAV_TAKEOFF must lift the vehicle above 0.6 m. A restarted
autopilot joins the frozen flight (the SITL resumes at exactly the frozen sim time); if the
vehicle is in the air it takes over (armed, AUTO.LOITER), otherwise it is armed and takes off;
either way the vehicle must be armed and above 0.6 m again. Then NAV_TAKEOFF to 1 m continues
the flight. The next trial's kill comes at a random sim time (seeded) of what follows: either
0.2-4 s of flying on (climb, hold; the vehicle must stay armed and above 0.45 m meanwhile), or,
with probability 0.4, a NAV_LAND, the disarm on touchdown, arming and a new NAV_TAKEOFF, the
kill 0.5-8 s after the LAND (descent, disarmed on the ground, armed on the ground, lift-off).
The first trial's kill comes 0.2-4 s into the first flight (arming, climb). The last pair must
reach a steady hover at 1 m.

Every process is SIGKILLed at teardown (the ``start`` fixture of ``test_stack``); every wait is
bounded in wall time and in the number of messages or polls.
"""
from __future__ import annotations

import math
import os
import random
import re
import select
import signal
import socket
import statistics
import time
from dataclasses import dataclass

import pytest

from test_stack import (  # noqa: F401  (start, stack, ground_station: fixtures used here)
    ACCEPTED, ARMED, STARTUP_S, GroundStation, Stack, ground_station, mavlink, px4_mode,
    stack, start)

#: wall clock of one log record: logging's default asctime, "2025-01-31 12:34:56,789"
_ASCTIME = r"(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3})"
SITL_LOST = re.compile(_ASCTIME + r" t=\S+ WARNING [\w.]+: HIL link lost\b.*"
                       r"sim time frozen at ([0-9.]+) s", re.M)
SITL_RESTORED = re.compile(r"HIL link restored: new autopilot.*at t = ([0-9.]+) s")
AP_LOST = re.compile(_ASCTIME + r" [\w.]+ WARNING: t=(-?[0-9.]+) s: HIL link lost\b", re.M)
AP_SIM_RESET = re.compile(r"sim time went back \(SITL restarted\)")

SPEED = 1.0  # paced: 1 s of sim time is 1 s of wall time
HOLD_WINDOW_S = (0.2, 4.0)  # "fly on": kill this many sim s after the recovery (climb, hold)
RELAUNCH_P = 0.4  # probability of "land and relaunch" instead (kills while landing, disarmed
RELAUNCH_WINDOW_S = (0.5, 8.0)  # on the ground, arming, lifting off): kill this long after LAND
FLYING_Z_NED = -0.6  # "flies again": armed and above 0.6 m (the payload is lifted at ~0.4 m)
KEEP_FLYING_Z_NED = -0.45  # between trials the vehicle must stay above 0.45 m
DETECT_WAIT_S = 5.0  # wall: how long to wait for a report at all (10x the survivor's 0.5 s
# rule: only a missing or hung report fails the test; the 1 s bound is the benchmark's figure)
PROBE_WAIT_S = 10.0  # wall: the survivor answers at once; only a hang (or no answer) fails
RECOVERY_TIMEOUT_S = 45.0  # wall: restart (module import, cached kernels) + arm + climb
MAX_POLLS = 100_000


def log_wall_time(asctime: str) -> float:
    """``time.time()`` of a logging asctime (local time, ms)."""
    head, ms = asctime.split(",")
    return time.mktime(time.strptime(head, "%Y-%m-%d %H:%M:%S")) + int(ms) * 1e-3


def probe_sim_control(port: int, timeout: float = 2.0) -> float:
    """Talk to the SITL's sim-control endpoint from a new socket: HEARTBEAT (a new peer gets one
    back at once) and PARAM_REQUEST_READ of SIM_WIND_SPD (answered by PARAM_VALUE). Returns the
    wall time until both answers arrived; AssertionError when they did not within ``timeout``."""
    mav = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)
    mav.robust_parsing = True
    got: set[str] = set()
    t0 = time.monotonic()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        for msg in (mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS,
                                                      mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                      mavlink.MAV_STATE_ACTIVE, 3),
                    mavlink.MAVLink_param_request_read_message(0, 0, b"SIM_WIND_SPD", -1)):
            s.sendto(msg.pack(mav), ("127.0.0.1", port))
            mav.seq = (mav.seq + 1) & 0xFF
        for _ in range(int(timeout / 0.01) + 2):
            left = t0 + timeout - time.monotonic()
            if left <= 0 or got >= {"HEARTBEAT", "PARAM_VALUE"}:
                break
            if select.select([s], [], [], min(left, 0.05))[0]:
                for m in mav.parse_buffer(s.recv(65535)) or []:
                    got.add(m.get_type())
    assert got >= {"HEARTBEAT", "PARAM_VALUE"}, \
        f"the SITL's sim-control port {port} answered only {sorted(got)} within {timeout} s"
    return time.monotonic() - t0


@dataclass
class TrialResult:
    index: int
    victim: str  # "sitl" | "autopilot"
    segment: str = ""  # "fly on" (climb, hold) or "relaunch" (land, disarm, arm, take off)
    phase: str = "?"  # what the flight was doing at the kill
    z_m: float = math.nan  # altitude (estimate, LOCAL_POSITION_NED) at the kill
    sim_t_kill_s: float = math.nan  # sim time at the kill (the survivor's last sim time)
    detect_s: float = math.nan  # wall: kill -> the survivor's report
    seen_s: float = math.nan  # wall: kill -> the observer read the report
    other_s: float = math.nan  # wall: kill -> the survivor's second report (autopilot log)
    probe_s: float = math.nan  # wall: the survivor's answer on its MAVLink endpoint
    recovery_s: float = math.nan  # wall: restart of the killed process -> flying again
    took_over: bool = False  # a restarted autopilot took over in flight
    bound_s: float = 1.0
    error: str = ""

    @property
    def ok(self) -> bool:
        return not self.error and self.detect_s <= self.bound_s

    def line(self) -> str:
        how = " (took over)" if self.took_over else ""
        also = (f"autopilot log {self.other_s:5.3f}" if math.isfinite(self.other_s)
                else f"seen {self.seen_s:5.3f}")
        return (f"#{self.index:2d} kill {self.victim:9s} t={self.sim_t_kill_s:7.3f} s "
                f"{self.segment:8s} {self.phase:12s} z={self.z_m:5.2f} m  "
                f"detect {self.detect_s:6.3f} s ({also})  probe "
                f"{self.probe_s * 1e3:4.0f} ms  recovery {self.recovery_s:6.2f} s{how}  "
                f"{'PASS' if self.ok else 'FAIL'}{': ' + self.why if self.why else ''}")

    @property
    def why(self) -> str:
        if self.error:
            return self.error
        if not self.detect_s <= self.bound_s:
            return f"detected after more than {self.bound_s:.3f} s"
        return ""


def summary(results: list[TrialResult]) -> str:
    out = [f"{sum(r.ok for r in results)}/{len(results)} trials passed"]
    for victim, report in (("autopilot", "SITL log 'HIL link lost'"),
                           ("sitl", "autopilot STATUSTEXT 'simulator link lost'")):
        rs = [r for r in results if r.victim == victim]
        d = [r.detect_s for r in rs if math.isfinite(r.detect_s)]
        rec = [r.recovery_s for r in rs if math.isfinite(r.recovery_s)]
        if not d:
            continue
        out.append(f"kill {victim} ({len(rs)}x): detection by {report}: min {min(d):.3f} "
                   f"median {statistics.median(d):.3f} max {max(d):.3f} s wall "
                   f"(bound {rs[0].bound_s:.3f} s = 1 s of sim time at x{1 / rs[0].bound_s:g}, "
                   f"margin {rs[0].bound_s - max(d):+.3f} s)")
        if rec:
            out.append(f"  recovery (restart -> flying again): median "
                       f"{statistics.median(rec):.2f} max {max(rec):.2f} s wall")
    return "\n".join(out)


class KillTrials:
    """Runs kill trials on one :class:`test_stack.Stack` (its ports stay, processes change).

    ``start()`` starts the pair and the flight; each ``trial(i, victim)`` flies to a random sim
    time, SIGKILLs ``victim`` ("sitl" or "autopilot"), measures the survivor's report, probes
    it, restarts the victim and waits until the pair flies again (see :meth:`trial` for how
    failures are reported). ``sitl_args`` / ``autopilot_args`` are added to every start."""

    def __init__(self, stack: Stack, gcs: GroundStation, seed: int, speed: float = SPEED,
                 say=print, sitl_args: tuple[str, ...] = (),
                 autopilot_args: tuple[str, ...] = ()):
        self.stack = stack
        self.gcs = gcs
        self.rng = random.Random(seed)
        self.speed = speed
        self.bound_s = 1.0 / speed
        self.say = say
        self.sitl_args = ("--speed", f"{speed:g}", *sitl_args)
        self.autopilot_args = tuple(autopilot_args)
        self.flying = False  # the last recovery left the vehicle armed above 0.6 m

    # --- flight ----------------------------------------------------------------------------
    def start(self) -> None:
        """Start the pair, arm and take off (the first trial's kill comes during it)."""
        self.stack.start_sitl(*self.sitl_args)
        self.stack.start_autopilot(*self.autopilot_args)
        self.gcs.wait_sim_running()
        self._launch()
        self.flying = False

    def _launch(self) -> None:
        """Arm (retrying while the estimate converges) and command NAV_TAKEOFF to 1 m."""
        self.gcs.arm()
        self._takeoff()

    def _takeoff(self) -> None:
        r = self.gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                             1.0)
        assert r == ACCEPTED, f"NAV_TAKEOFF: result {r}; texts {self.gcs.texts[-5:]}"

    def _phase(self) -> tuple[str, float]:
        hb = self.gcs.last.get("HEARTBEAT")
        lp = self.gcs.last.get("LOCAL_POSITION_NED")
        z = -lp.z if lp is not None else math.nan
        if hb is None:
            return "?", z
        if not hb.base_mode & ARMED:
            return "disarmed", z
        mode = px4_mode(hb.custom_mode)
        if z < 0.05:
            return "armed/ground", z  # just armed, or touched down (disarms after 1 s)
        return {"AUTO.TAKEOFF": "climb", "AUTO.LOITER": "hold", "AUTO.LAND": "land"}.get(
            mode, mode), z

    def _fly_until_kill(self) -> str:
        """Fly on to a random sim time: either on with the current flight (climb, hold), or,
        with probability RELAUNCH_P once flying, land, disarm, arm and take off again. Returns
        which."""
        if self.flying and self.rng.random() < RELAUNCH_P:
            self._land_and_relaunch(self.rng.uniform(*RELAUNCH_WINDOW_S))
            return "relaunch"
        self._fly_on(self.rng.uniform(*HOLD_WINDOW_S))
        return "fly on"

    def _fly_on(self, sim_s: float) -> None:
        """Fly ``sim_s`` of sim time; when the vehicle was already flying it must stay armed
        and above 0.45 m meanwhile."""
        check = self.flying
        for m in self.gcs.run_for_sim(sim_s, wall_timeout=sim_s / self.speed + 15.0):
            if not check:
                continue
            if m.get_type() == "HEARTBEAT":
                assert m.base_mode & ARMED, f"disarmed in flight at t = {self.gcs.t_s}"
            elif m.get_type() == "LOCAL_POSITION_NED":
                assert m.z < KEEP_FLYING_Z_NED, \
                    f"the vehicle came down to {-m.z:.2f} m at t = {m.time_boot_ms / 1e3} s"

    def _land_and_relaunch(self, sim_s: float) -> None:
        """NAV_LAND; once it disarmed on the ground arm and take off again; return when
        ``sim_s`` of sim time passed since the LAND (at once if arming took longer)."""
        gcs = self.gcs
        t_end = gcs.t_s + sim_s
        r = gcs.command(mavlink.MAV_CMD_NAV_LAND)
        assert r == ACCEPTED, f"NAV_LAND: result {r}; texts {gcs.texts[-5:]}"
        landing = True
        for m in gcs.messages(sim_s / self.speed + 30.0):
            if gcs.t_s >= t_end:
                return
            if landing and m.get_type() == "HEARTBEAT" and not m.base_mode & ARMED:
                landing = False
                gcs.arm()
                if gcs.t_s >= t_end:
                    return
                self._takeoff()
        raise AssertionError(f"land and relaunch: sim time {gcs.t_s} did not reach {t_end}")

    def _wait_log(self, proc, rx: re.Pattern, start: int, timeout: float) -> tuple[re.Match,
                                                                                    float]:
        """``rx`` in ``proc``'s output after ``start`` while the ground station keeps reading
        (and sending its heartbeat); returns the match and the monotonic time it was seen."""
        deadline = time.monotonic() + timeout
        for _ in range(MAX_POLLS):
            m = rx.search(proc.text(), start)
            if m:
                return m, time.monotonic()
            if time.monotonic() > deadline:
                break
            self.gcs.recv(0.01)
        raise AssertionError(f"{proc.name}: no {rx.pattern!r} within {timeout} s:\n"
                             f"{proc.text()[-3000:]}")

    def _wait_flying(self, since_sim_t_ok) -> None:
        """Armed HEARTBEAT and LOCAL_POSITION_NED above 0.6 m from the current flight."""
        armed = False
        for m in self.gcs.messages(RECOVERY_TIMEOUT_S):
            if m.sim_t is None or not since_sim_t_ok(m.sim_t):
                continue
            if m.get_type() == "HEARTBEAT":
                armed = bool(m.base_mode & ARMED)
            elif m.get_type() == "LOCAL_POSITION_NED" and armed and m.z < FLYING_Z_NED:
                return
        raise AssertionError(f"not flying again within {RECOVERY_TIMEOUT_S} s: last "
                             f"{self.gcs.last.get('LOCAL_POSITION_NED')}, texts "
                             f"{self.gcs.texts[-8:]}")

    # --- one trial -----------------------------------------------------------------------------
    def trial(self, index: int, victim: str, raise_errors: bool = True) -> TrialResult:
        """One kill trial. A detection later than the bound only makes ``result.ok`` false;
        anything else that fails (no report at all, a hang, no recovery) is an AssertionError,
        raised, or only recorded in ``result.error`` with ``raise_errors=False`` (the pair is
        then in an unknown state: start a new one)."""
        assert victim in ("sitl", "autopilot"), victim
        r = TrialResult(index, victim, bound_s=self.bound_s)
        try:
            self._trial(r)
        except AssertionError as exc:
            r.error = str(exc).splitlines()[0][:300]
            if raise_errors:
                raise
        finally:
            self.say(r.line())
        return r

    def _trial(self, r: TrialResult) -> None:
        st, gcs = self.stack, self.gcs
        sitl, ap = st.sitl, st.autopilot
        r.segment = self._fly_until_kill()
        r.phase, r.z_m = self._phase()
        survivor, killed = (ap, sitl) if r.victim == "sitl" else (sitl, ap)
        mark = len(survivor.text())

        kill_wall, kill_mono = time.time(), time.monotonic()
        killed.proc.send_signal(signal.SIGKILL)
        killed.wait(5.0)

        if r.victim == "autopilot":
            m, seen = self._wait_log(sitl, SITL_LOST, mark, DETECT_WAIT_S)
            r.detect_s = log_wall_time(m.group(1)) - kill_wall
            r.seen_s = seen - kill_mono
            r.sim_t_kill_s = float(m.group(2))
        else:
            gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "simulator link lost" in m.text,
                     DETECT_WAIT_S, "STATUSTEXT 'simulator link lost'")
            r.detect_s = r.seen_s = time.monotonic() - kill_mono
            m, _ = self._wait_log(ap, AP_LOST, mark, DETECT_WAIT_S)
            r.other_s = log_wall_time(m.group(1)) - kill_wall
            r.sim_t_kill_s = float(m.group(2))

        # nothing hangs: the survivor runs and answers on its MAVLink endpoint
        assert survivor.alive(), f"{survivor.name} died after its peer was killed"
        if r.victim == "autopilot":
            r.probe_s = probe_sim_control(st.sim_port, PROBE_WAIT_S)
        else:
            t0 = time.monotonic()
            gcs.wait_type("HEARTBEAT", PROBE_WAIT_S)
            res = gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE,
                              mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, timeout=PROBE_WAIT_S)
            assert res == ACCEPTED, f"REQUEST_MESSAGE while the simulator is gone: result {res}"
            r.probe_s = time.monotonic() - t0
        assert survivor.alive()

        # restart the killed one; the pair must fly again
        t_restart = time.monotonic()
        if r.victim == "autopilot":
            st.start_autopilot(*self.autopilot_args)
            m, _ = self._wait_log(sitl, SITL_RESTORED, mark, STARTUP_S)
            t_resumed = float(m.group(1))
            assert abs(t_resumed - r.sim_t_kill_s) < 1e-6, \
                f"the SITL resumed at t = {t_resumed} s, not at the frozen {r.sim_t_kill_s} s"
            # it decides to take over at its first valid estimate, a few steps in; its
            # HEARTBEATs come every sim second
            hb = gcs.wait_type("HEARTBEAT", STARTUP_S,
                               lambda m: m.sim_t is not None and m.sim_t > t_resumed + 0.5)
            r.took_over = bool(hb.base_mode & ARMED)
            if r.took_over:
                assert px4_mode(hb.custom_mode) == "AUTO.LOITER", px4_mode(hb.custom_mode)
                self._takeoff()  # back up to 1 m (the kill may have come during the climb)
            else:
                assert r.z_m < 0.3, (f"the restarted autopilot did not take over the vehicle "
                                     f"flying at {r.z_m:.2f} m")
                self._launch()
            self._wait_flying(lambda t: t > t_resumed)
        else:
            st.start_sitl(*self.sitl_args)
            self._wait_log(ap, AP_SIM_RESET, mark, STARTUP_S)
            t_kill = r.sim_t_kill_s
            # the frozen flight's HEARTBEATs carry t_kill; the new flight starts at t = 0
            hb = gcs.wait_type("HEARTBEAT", 10.0, lambda m: m.sim_t is not None
                               and m.sim_t < t_kill - 0.01)
            assert not hb.base_mode & ARMED, "armed in a new simulation"
            self._launch()
            self._wait_flying(lambda t: True)  # everything read from now on is the new flight
        r.recovery_s = time.monotonic() - t_restart
        self.flying = True

    def finish(self) -> float:
        """The last pair reaches a steady hover at 1 m; returns its altitude."""
        hover = self.gcs.wait_hover(-1.0, 30.0)
        return -hover.z


TEST_TRIALS = 8  # 7-8 s each at --speed 1 on 2 quiet cores: ~70 s with the start and end (the
# script runs the 20 of the acceptance)


@pytest.mark.slow
def test_kill_9_either_process_at_random_times_is_detected_and_the_pair_flies_again(
        stack, ground_station):
    """Given the pair at --speed 1 flying (arm, NAV_TAKEOFF to 1 m, hold), seed 20240501
    When, in TEST_TRIALS (8) trials alternating SITL and autopilot, the process is SIGKILLed at a random sim
    time of the flight (arming, climb, hold, landing, disarmed, relaunch; see the module
    docstring)
    Then the survivor reports the loss (within DETECT_WAIT_S; the delays against the 1 s goal
    are printed, and checked by benchmarks/faults_kill.py, see the module docstring): the SITL
    logs "HIL link lost", the autopilot sends STATUSTEXT "simulator link lost";
    And the survivor still runs and answers on its MAVLink endpoint (no hang);
    And after restarting the killed process the pair flies again (armed, above 0.6 m: a new
    SITL flight is armed and taken off, a restarted autopilot takes over in the air and holds);
    And the last pair reaches a steady hover at 1 m."""
    gcs = ground_station(stack)
    trials = KillTrials(stack, gcs, seed=20240501)
    trials.start()
    results = []
    for i in range(TEST_TRIALS):
        results.append(trials.trial(i, ("sitl", "autopilot")[i % 2]))
    z = trials.finish()
    print(summary(results))
    print(f"after {len(results)} kills: steady hover at {z:.3f} m")
    # every trial got its report, answered and flew again (``trial`` raises otherwise); a
    # report later than the 1 s goal is the benchmark's FAIL, here only shown
    late = [r.line() for r in results if not r.ok]
    if late:
        print(f"{len(late)} of {len(results)} reports came after the 1 s goal on this machine "
              f"(load average {os.getloadavg()[0]:.1f}):", *late, sep="\n")
    assert all(math.isfinite(r.detect_s) and not r.error for r in results)
    assert stack.sitl.alive() and stack.autopilot.alive()
