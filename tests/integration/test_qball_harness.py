"""qball_flights.harness: the stack a user's test starts. Determinism across speeds (README
"Reproducible flights"), the waits' sim-time answers, and that no process outlives a stack
(closed by ``with`` on an interrupt, by garbage collection, at interpreter exit, killed when
it ignores SIGTERM)."""
from __future__ import annotations

import gc
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from gcs_tools.mavclient import NoSuchParam, ParamRejected
from gcs_tools.spiral import hover_mission
from qball_flights import waits
from qball_flights.harness import StackError, start_stack
from qball_flights.waits import NotAchieved
from net_harness import TakenLinkPorts


def _gone(pid: int) -> bool:
    """The process has exited (and been reaped, or is a zombie of ours)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1].startswith("Z")
    except FileNotFoundError:
        return True


def _wait_gone(pids, timeout_s: float = 30.0) -> list[int]:
    """The pids still running after ``timeout_s`` (a hang bound: stopping takes < 6 s)."""
    deadline = time.monotonic() + timeout_s
    left = list(pids)
    while left and time.monotonic() < deadline:
        left = [p for p in left if not _gone(p)]
        time.sleep(0.05)
    return left


def _fly_held(speed, log_dir, **options) -> dict:
    """A short hover mission with a gust, started while the clock is held at t = 2 s."""
    with start_stack(seed=4, speed=speed, hold_at_s=2.0, log_dir=log_dir, **options) as stack:
        stack.wait_held()  # the world is changed while the clock stands: same sim time
        stack.set_wind(speed_m_s=2.0, dir_from_deg=90.0, t0_s=1.0)
        stack.gust(peak_m_s=2.0, dir_from_deg=180.0, rise_s=0.3, hold_s=0.5, at_s=2.5)
        stack.gcs.upload_mission(hover_mission(alt_m=0.6, hold_s=1.0))
        stack.gcs.arm(retry_s=0.0)
        stack.gcs.start_mission()
        stack.release_hold()
        t_takeoff = stack.wait_mission_item_reached(0, timeout_s=20)
        t_disarm = stack.wait_disarmed(timeout_s=40)
        stack.stop()
        truth = stack.truth_log_path.read_bytes()
        flight = stack.read_truth()
    return {"truth": truth, "t_takeoff": t_takeoff, "t_disarm": t_disarm, "flight": flight}


def test_same_seed_same_flight_at_max_and_finite_speed(tmp_path):
    """The same flight, byte for byte, unpaced with the processes busy-polling for each other
    (the default at speed "max"), unpaced without it (spin_us=0) and paced at x5."""
    a = _fly_held("max", tmp_path / "max")
    b = _fly_held(5, tmp_path / "x5")
    c = _fly_held("max", tmp_path / "max_blocking", spin_us=0)
    assert "HIL answer spin: 200 us budget" in (tmp_path / "max" / "sitl.log").read_text()
    for quiet in ("x5", "max_blocking"):
        assert "HIL answer spin" not in (tmp_path / quiet / "sitl.log").read_text()
    assert a["flight"].pos_enu_m[:, 2].max() > 0.5  # it flew
    assert len(a["truth"]) > 100_000
    assert a["truth"] == b["truth"] == c["truth"]  # byte for byte: every state of every step
    # a wait returns the sim time of the telemetry before the message it waited for: which
    # sample that is may differ by one period of the 50 Hz streams (20 ms)
    assert a["t_takeoff"] == pytest.approx(b["t_takeoff"], abs=0.021)
    assert a["t_disarm"] == pytest.approx(b["t_disarm"], abs=0.021)


def test_no_process_left_after_interrupt_gc_and_a_process_ignoring_sigterm(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with start_stack(log_dir=tmp_path / "a") as stack:
            pids = list(stack.pids.values())
            raise KeyboardInterrupt
    assert len(pids) == 2 and _wait_gone(pids, 1.0) == []  # stopped before `with` ended

    stack = start_stack(log_dir=tmp_path / "b")
    pids = list(stack.pids.values())
    os.kill(stack.pids["qball-sitl"], signal.SIGSTOP)  # cannot act on SIGTERM: killed
    del stack
    gc.collect()
    assert _wait_gone(pids) == []


def test_no_process_left_at_interpreter_exit(tmp_path):
    script = textwrap.dedent("""
        from qball_flights.harness import start_stack
        stack = start_stack()
        print(*stack.pids.values(), flush=True)
        # exits with the stack still open: the finalizer stops it at exit
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=600, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    pids = [int(p) for p in out.stdout.split()]
    assert len(pids) == 2
    assert _wait_gone(pids) == []


def test_the_bus_status_says_an_arming_at_the_step_it_happens(tmp_path):
    """The autopilot's status on the bus is throttled to 2 per wall second, but a change of
    mode, armed state or estimate health goes out at once: the first status that says armed
    carries the sim time of the arming, not one up to half a wall second later (before: at
    --speed max, many sim seconds later; found by review)."""
    import json

    from gcs_tools.bus_common import open_session

    with start_stack(zenoh=True, log_dir=tmp_path / "logs") as stack:
        statuses: list[dict] = []
        session = open_session("client", [stack.zenoh_endpoint])
        sub = session.declare_subscriber(
            "qball/1/autopilot/status",
            lambda s: statuses.append(json.loads(s.payload.to_bytes())))
        try:
            deadline = time.monotonic() + 20.0  # (a hang bound: the bus connects)
            while not statuses and time.monotonic() < deadline:
                time.sleep(0.05)
            assert statuses, "no autopilot status on the bus"
            stack.gcs.arm()
            t_acked = stack.gcs.state.sim_time_s  # at or after the arming
            deadline = time.monotonic() + 20.0
            while not any(m["armed"] for m in statuses) and time.monotonic() < deadline:
                time.sleep(0.05)
            first = next(m for m in statuses if m["armed"])
            assert first["t_s"] <= t_acked + 0.05, (first, t_acked)
        finally:
            sub.undeclare()
            session.close()


def test_signed_links_and_the_zenoh_truth_stream(tmp_path):
    from qball_common.signing import write_key_file

    key = tmp_path / "key.hex"
    write_key_file(key)
    with start_stack(signing_key=key, zenoh=True, log_dir=tmp_path / "logs") as stack:
        stream = stack.truth_stream()
        # both signed endpoints obey the harness: sim-control (the wind) and the vehicle
        assert stack.set_wind(speed_m_s=1.5)["SIM_WIND_SPD"] == 1.5
        stack.gcs.arm()
        stack.gcs.takeoff(1.0)
        t_up = stack.wait_altitude(1.0, tol_m=0.1, timeout_s=20)
        stack.wait_position((0.0, 0.0, 1.0), tol_m=0.15, timeout_s=10)
        stack.wait_swing_below(10.0, timeout_s=10)  # the payload hangs under the hover
        stack.wait_sim_time(t_up + 1.0)
        # the bus delivers in batches (50 ms of wall time) after the sim time it carries: let
        # the stream catch up before the stack stops (a hang bound, not a timing claim)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            seen = stream.snapshot()
            if seen and seen[-1]["t_s"] > t_up:
                break
            time.sleep(0.05)
        stack.stop()
        records = stream.snapshot()
        flight = stack.read_truth()
    assert len(records) > 50
    t = [r["t_s"] for r in records]
    assert t == sorted(t) and t[-1] > t_up
    # the stream is the truth log, sampled: the same position at the same sim time
    last = records[-1]
    k = int(round(last["t_s"] / 0.004)) - 1  # truth-log rows are HIL steps of 4 ms from 4 ms
    assert abs(flight.t_s[k] - last["t_s"]) < 1e-9
    assert max(abs(a - b) for a, b in zip(flight.pos_enu_m[k], last["pos_enu_m"])) < 1e-6


def test_a_free_port_taken_before_its_process_bound_it_is_chosen_again(tmp_path, monkeypatch):
    """Given another program that takes the autopilot's chosen GCS-link port between the
    choice and the autopilot's start (here: it is bound before the stack starts), Then the
    autopilot's start-up error ("the port is in use") makes the stack start again on newly
    chosen ports, and it comes up and flies."""
    from qball_flights import harness

    pick = TakenLinkPorts()
    monkeypatch.setattr(harness, "free_udp_ports", pick)
    try:
        with start_stack(speed="max", log_dir=tmp_path) as stack:
            assert len(pick.chosen) == 2
            assert stack.ports.gcs_link == pick.chosen[1][2] != pick.busy
            assert stack.gcs.param_get("MPC_XY_VEL_MAX") > 0.0  # the new link answers
    finally:
        pick.close()


def test_waits_one_after_another_see_a_flight_that_ran_ahead_of_the_test(tmp_path):
    """Given an unpaced hover mission that the test does not read while it flies (it polls
    only the simulator, until the clock holds at the disarm), When the test then waits for
    the climb, the descent, the landing and the disarm one after the other, Then each wait
    finds its moment in the queued telemetry, in flight order: a wait leaves the messages
    behind the one that decided it for the next wait (docs/TESTING.md "Waits"; the descent
    was not achieved before, the first wait having read the whole queue)."""
    with start_stack(seed=4, hold_on_disarm=True, log_dir=tmp_path) as stack:
        stack.gcs.upload_mission(hover_mission(alt_m=0.6, hold_s=1.0))
        stack.gcs.arm(retry_s=0.0)
        stack.gcs.start_mission()
        deadline = time.monotonic() + 120.0  # a hang bound: the flight takes ~10 s of sim time
        while stack.sim_param_get("SIM_HOLD") != 1.0:
            assert time.monotonic() < deadline, "the clock did not hold at the disarm"
            time.sleep(0.05)
        t_up = stack.wait_altitude(0.6, tol_m=0.05, timeout_s=20)
        assert stack.gcs.state.armed and stack.sim_time_s == t_up  # the state of that moment
        t_down = stack.wait_altitude(0.3, tol_m=0.05, timeout_s=20)
        t_landed = stack.wait_landed(timeout_s=30)
        t_disarmed = stack.wait_disarmed(timeout_s=30)
        assert 0.0 < t_up < t_down < t_landed <= t_disarmed, (t_up, t_down, t_landed,
                                                              t_disarmed)


@pytest.mark.parametrize("victim", ["qball-autopilot", "qball-sitl"])
def test_a_command_to_a_stack_whose_process_died_names_the_process(tmp_path, victim):
    """Given a stack one of whose processes was killed, When the test sends a command (a
    vehicle command, a world call, a parameter), Then it raises StackError naming the process
    and how it ended, as a wait does, not a link timeout about a MAVLink command."""
    with start_stack(log_dir=tmp_path) as stack:
        os.kill(stack.pids[victim], signal.SIGKILL)
        deadline = time.monotonic() + 30.0  # a hang bound: SIGKILL ends it at once
        while stack.dead_process() is None:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        calls = [lambda: stack.gcs.land(), lambda: stack.gcs.param_get("MPC_XY_VEL_MAX"),
                 lambda: stack.gust(peak_m_s=1.0, dir_from_deg=0.0),
                 lambda: stack.sim_param_get("SIM_WIND_SPD")]
        for call in calls:
            with pytest.raises(StackError, match=rf"^{victim} was killed by SIGKILL"):
                call()


def test_a_held_clock_fails_a_wait_after_the_grace_and_a_release_from_another_thread_passes(
        tmp_path):
    """Given the clock held at t = 2 s and the vehicle armed with a take-off, When nobody
    releases the clock, Then the wait fails after HELD_GRACE_WALL_S of wall time (not after
    its wall guard, 120 s + 20 s per sim second), saying so; When another thread releases it
    during the wait, Then the wait passes; after the landing the clock holds again, which
    stack.wait_held() waits for (docs/TESTING.md "Determinism")."""
    with start_stack(hold_at_s=2.0, log_dir=tmp_path) as stack:
        stack.wait_held()
        stack.gcs.arm(retry_s=0.0)
        stack.gcs.takeoff(1.0)
        wall0 = time.monotonic()
        with pytest.raises(NotAchieved, match=r"altitude 1 m within 0\.1 m \(the simulator "
                                              r"holds its clock at t = 2\.0\d s: no new sim time "
                                              r"for 5 s of wall time; release it with "
                                              r"stack\.release_hold\(\)\)"):
            stack.wait_altitude(1.0, timeout_s=10)
        waited_s = time.monotonic() - wall0
        assert waited_s >= waits.HELD_GRACE_WALL_S  # not before the grace
        assert waited_s < waits.WALL_BASE_S  # a hang bound: the wall guard did not end it
        releaser = threading.Timer(0.5, stack.release_hold)  # within the grace of the wait
        releaser.start()
        try:
            t_up = stack.wait_altitude(1.0, tol_m=0.15, timeout_s=20)
        finally:
            releaser.join(30.0)
        assert t_up > 2.0
        stack.gcs.land()
        stack.wait_disarmed(timeout_s=30)
        stack.wait_held()  # the hold at the disarm
        assert stack.clock_held


def test_the_simulator_refuses_clearly_and_a_stopped_stack_says_what_stopped_it(tmp_path):
    """An unknown SIM_* parameter is refused at once, a refused wind names its range; after
    flight_report() (which stops the stack) every use of the stack says it is stopped, and
    by flight_report()."""
    with start_stack(log_dir=tmp_path) as stack:
        with pytest.raises(NoSuchParam, match="the simulator has no parameter SIM_NOPE"):
            stack.sim_param_set("SIM_NOPE", 1.0)  # not LinkTimeout after 4 tries of 1 s
        with pytest.raises(ParamRejected, match=r"refused SIM_WIND_SPD = 1000.*: it kept 0 "
                                                r"\(SIM_WIND_SPD takes 0 to 40 m/s\)$"):
            stack.set_wind(speed_m_s=1000.0)
        # a name the vehicle lacks gets a spelling hint: the case, or a close name (found by
        # review; a typo beyond the case had none)
        for typo in ("mpc_xy_vel_max", "MPC_XY_VEL_MAXX", "MPC_XYVEL_MAX"):
            for call in (lambda: stack.gcs.param_get(typo),
                         lambda: stack.gcs.param_set(typo, 1.0)):
                with pytest.raises(NoSuchParam, match=f"no parameter {typo} .*did you mean "
                                                      f"MPC_XY_VEL_MAX\\?$"):
                    call()
        stack.gcs.arm()
        stack.gcs.takeoff(0.5)
        stack.wait_altitude(0.5, tol_m=0.15, timeout_s=20)
        report = stack.flight_report(windows=[(0.0, 1.0)])
        assert report
        stopped = r"^the stack is stopped \(by flight_report\(\)\)"
        with pytest.raises(StackError, match=stopped):
            stack.wait_sim_time(100)
        with pytest.raises(StackError, match=stopped):
            stack.gcs.arm()
