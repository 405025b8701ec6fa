"""A controller of the user's own flies the paper mission through the real processes: the
example PD (examples/controllers/pd_hover.py, named by its file) in ``qball-autopilot
--controller FILE:PD``, against ``qball-sitl`` in strong wind, started by the harness.

The clock is held at t = 2 s while the mission is uploaded and started (README "Reproducible
flights"). The PD has no integral action, no disturbance estimate and no swing feedback: in
process it measures X 0.134, Y 0.092, Z 0.016 m mean |error| over [5, 35] s (the unit test of
autopilot.control.external); the bounds here are the flight verdict's and that order, with
margin for the mission's take-off and timing.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from gcs_tools.spiral import spiral_mission
from qball_common import truth_layout as sl
from qball_common.truthlog import read_truth_log
from qball_flights.harness import start_stack

REPO = Path(__file__).resolve().parents[2]
PD_SPEC = f"{REPO / 'examples' / 'controllers' / 'pd_hover.py'}:PD"
HOLD_AT_S = 2.0


def test_the_pd_example_flies_the_paper_mission_through_the_processes(tmp_path):
    with start_stack(controller=PD_SPEC, config="paper_strong", seed=0, hold_at_s=HOLD_AT_S,
                     log_dir=tmp_path) as stack:
        stack.wait_held()
        mission = spiral_mission()
        stack.gcs.upload_mission(mission)
        stack.gcs.arm(retry_s=0.0)
        stack.gcs.start_mission()
        stack.release_hold()
        stack.wait_mode("MISSION", timeout_s=1.0)
        stack.wait_altitude(0.5, tol_m=0.15, timeout_s=15.0)
        stack.wait_mission_item_reached(len(mission.items) - 2, timeout_s=60.0)
        stack.wait_landed(timeout_s=30.0)
        stack.wait_disarmed(timeout_s=10.0)
        report = stack.flight_report(windows=[(5.0, 35.0)], t0_sim_s=HOLD_AT_S)
    truth = report["sources"]["truth"]
    assert report["verdict"]["failed"] is False, report["verdict"]["reasons"]
    assert truth["mean_abs_err_x_5_35_m"] < 0.25
    assert truth["mean_abs_err_y_5_35_m"] < 0.2
    assert truth["mean_abs_err_z_5_35_m"] < 0.04
    log = (tmp_path / "autopilot.log").read_text()
    assert "Traceback" not in log


_FAILS_IN_FLIGHT = '''
from autopilot.control.external import MotorCommands, ThrustAttitude


class FailsInFlight:
    """Hovers until t = 6 s, then commands a NaN motor value (a user's bug)."""

    name = "fails-in-flight"

    def reset(self, params):
        self.kp, self.mt = 4.0, params["MOT_MT"]

    def step(self, t_s, est, ref, dt_s):
        if t_s >= 6.0:
            return MotorCommands(float("nan"), 0.5, 0.5, 0.5)
        ez = ref.pos_enu_m[2] - est.pos_enu_m[2]
        thrust = 2.0 * self.mt + self.kp * ez - 2.0 * est.vel_enu_m_s[2]
        return ThrustAttitude(thrust, 0.0, 0.0, 0.0)
'''


def test_a_controller_that_fails_in_flight_is_replaced_and_the_vehicle_lands(tmp_path):
    # the user's controller commands NaN in the climb, more than 1 m up: the motors never see it, the built-in
    # controller flies on and lands the vehicle (before: the failsafe disarmed it in the air)
    ctl = tmp_path / "fails.py"
    ctl.write_text(_FAILS_IN_FLIGHT, encoding="utf-8")
    with start_stack(controller=f"{ctl}:FailsInFlight", config="paper_weak", seed=0,
                     log_dir=tmp_path / "logs") as stack:
        stack.gcs.arm()
        stack.gcs.takeoff(2.0)
        stack.wait_sim_time(6.2)
        stack.wait_mode("LAND", timeout_s=1.0)
        texts = stack.recent_statustexts(16)
        assert any("failsafe: controller 'fails-in-flight': step() returned MotorCommands.u1 = "
                   "nan: not a finite number; the built-in controller flies" in t
                   for t in texts), texts
        assert stack.gcs.state.armed
        stack.wait_landed(timeout_s=30.0)
        stack.wait_disarmed(timeout_s=10.0)
        truth_path = stack.truth_log_path
    truth = read_truth_log(truth_path)
    after = truth.t_s >= 6.0
    assert after.sum() > 100
    assert truth.state[after][0, sl.X_POS + 2] > 1.0  # it failed well off the ground
    vel = truth.state[after][:, sl.X_VEL:sl.X_VEL + 3]
    assert np.isfinite(vel).all()
    assert vel[:, 2].min() > -1.5  # landed, not fallen (a free fall from 2 m reaches -6 m/s)
    log = (tmp_path / "logs" / "autopilot.log").read_text()
    assert "the built-in controller flies in its place" in log


_TIPS_OVER = '''
from autopilot.control.external import MotorCommands


class TipsOver:
    """Three motors full, one reversed (clipped to 0): a user's sign bug that rolls the
    vehicle over as it lifts."""

    name = "tips-over"

    def reset(self, params):
        pass

    def step(self, t_s, est, ref, dt_s):
        return MotorCommands(1.5, 1.5, -0.2, 1.5)
'''


def test_a_controller_that_tips_the_vehicle_over_has_its_motors_cut(tmp_path):
    # commands within the interface (clipped to [0, 1]) but a vehicle out of control: the
    # attitude-failure check (FD_FAIL_R / FD_FAIL_P) cuts the motors (before: it tumbled on,
    # armed, for as long as one waited)
    ctl = tmp_path / "tips.py"
    ctl.write_text(_TIPS_OVER, encoding="utf-8")
    with start_stack(controller=f"{ctl}:TipsOver", config="paper_weak", seed=0,
                     log_dir=tmp_path / "logs") as stack:
        stack.gcs.arm()
        t_arm = stack.gcs.state.sim_time_s
        stack.gcs.takeoff(1.0)
        t_disarm = stack.wait_disarmed(timeout_s=10.0)
        texts = stack.recent_statustexts(16)
        assert any("CRITICAL: failsafe: attitude failure (roll " in t
                   and t.endswith("motors cut") for t in texts), texts
        stack.wait_sim_time(t_disarm + 1.0)
        truth_path = stack.truth_log_path
    assert t_disarm - t_arm < 5.0
    truth = read_truth_log(truth_path)
    late = truth.t_s > t_disarm + 0.5
    assert late.sum() > 100
    assert np.all(truth.u[late] == 0.0)  # the motors stay off


def test_the_main_job_reports_a_controller_fault_with_its_reason_and_exits_1(tmp_path):
    """``qball-paper-flight --controller FILE:FailsInFlight``: the failsafe lands the vehicle
    at t = 6 s; the main job reports the flight (table.md) with the verdict FAILED, the
    vehicle's reason quoted, and exits 1 (before: exit 1 with "mission interrupted" only, the
    reason in autopilot.log alone, no table; found by review)."""
    import subprocess
    import sys

    ctl = tmp_path / "fails.py"
    ctl.write_text(_FAILS_IN_FLIGHT, encoding="utf-8")
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "qball_flights.paper_flight", "--free-ports",
                        "--controller", f"{ctl}:FailsInFlight", "--out", str(out),
                        "--no-plots", "-q"], capture_output=True, text=True, timeout=300,
                       cwd=tmp_path)
    assert r.returncode == 1, r.stdout + r.stderr
    table = (out / "table.md").read_text()
    verdict = table.split("## Verdict", 1)[1]
    assert "**FAILED**: mission interrupted: the vehicle switched to AUTO.LAND" in verdict
    assert ("the vehicle said: failsafe: controller 'fails-in-flight': step() returned "
            "MotorCommands.u1 = nan") in verdict, verdict
    assert "Traceback" not in r.stderr
    # the flight landed before the wind (15 s) and the gust (20 s): the report does not list
    # them as events of the flight (found by review)
    assert "t = 15 s wind on" not in table and "t = 20 s gust" not in table, table


_THREADED = '''
import threading
import time

from autopilot.control.external import ThrustAttitude


class Threaded:
    """A researcher's controller with a background logger thread (not a daemon) that it
    never stops."""

    name = "threaded"

    def __init__(self):
        threading.Thread(target=self._log, name="user-logger").start()

    def _log(self):
        while True:
            time.sleep(0.2)

    def reset(self, params):
        self.m = params["VEH_MASS"] + params["PAY_MASS"]
        self.g = params["GRAVITY"]

    def step(self, t_s, est, ref, dt_s):
        return ThrustAttitude(self.m * self.g, 0.0, 0.0, 0.0)
'''


def test_a_controller_thread_keeps_neither_a_launcher_nor_the_autopilot_from_exiting(tmp_path):
    """Given a controller that starts a thread and never stops it, Then qball-experiment
    exits when its work is done (it checks the controller in a process of its own and flies
    it in flight processes: the thread never runs in it) and qball-autopilot on SIGTERM,
    naming the thread it did not wait for (both hung for as long as one waited: the
    launcher's check of the controller made an instance, the autopilot its own; found by
    review)."""
    import signal
    import subprocess
    import sys

    from qball_common.net import free_udp_ports

    (tmp_path / "threaded.py").write_text(_THREADED, encoding="utf-8")
    said = "exiting without waiting for 1 thread(s) still running"
    r = subprocess.run([sys.executable, "-m", "qball_experiments.experiment", "paper",
                        "--seeds", "1", "--controllers", "threaded.py:Threaded", "--wind",
                        "weak", "--no-swing-compare", "--no-plots", "--jobs", "1", "--out",
                        str(tmp_path / "exp")],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    # (1: the hover-only controller does not track the helix, a failed flight; the point is
    # that the command ends, its outputs written)
    assert r.returncode == 1 and (tmp_path / "exp" / "results.csv").is_file(), \
        r.stdout[-2000:] + r.stderr[-2000:]
    assert said not in r.stderr and "Traceback" not in r.stderr, r.stderr
    sitl, gcs, out = free_udp_ports(3)
    p = subprocess.Popen([sys.executable, "-m", "autopilot.cli", "--controller",
                          "threaded.py:Threaded", "--sitl", f"127.0.0.1:{sitl}", "--gcs-port",
                          str(gcs), "--out", f"127.0.0.1:{out}"], cwd=tmp_path,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        for line in p.stdout:  # (ends when the process does)
            lines.append(line)
            if "HIL client on" in line:
                break
        p.send_signal(signal.SIGTERM)
        rest, _ = p.communicate(timeout=60.0)  # a hang bound: it exits within a few seconds
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    text = "".join(lines) + rest
    assert p.returncode == 0, text[-2000:]
    assert f"qball-autopilot: {said}" in text, text[-2000:]


def test_the_harness_checks_a_controller_without_an_instance_in_the_test_process(tmp_path):
    """The harness refuses a controller that does not load before anything starts; the
    instance that check makes lives in a process of its own: the test's process gets no
    thread of it (before, the controller's never-ending thread kept pytest from exiting)."""
    import threading

    ctl = tmp_path / "threaded.py"
    ctl.write_text(_THREADED, encoding="utf-8")
    with start_stack(controller=f"{ctl}:Threaded", log_dir=tmp_path / "logs") as stack:
        stack.wait_sim_time(0.5)
    assert "user-logger" not in {t.name for t in threading.enumerate()}


def test_the_main_job_does_not_tell_to_land_a_vehicle_whose_motors_were_cut(tmp_path):
    """``qball-paper-flight`` with a controller that tips the vehicle over: the attitude
    failsafe cuts the motors and disarms it; the interruption says so, not "'qball-gcs land'
    lands it" (which the vehicle then denies: not armed; found by review)."""
    import subprocess
    import sys

    ctl = tmp_path / "tips.py"
    ctl.write_text(_TIPS_OVER, encoding="utf-8")
    r = subprocess.run([sys.executable, "-m", "qball_flights.paper_flight", "--free-ports",
                        "--controller", f"{ctl}:TipsOver", "--out", str(tmp_path / "out"),
                        "--no-plots"], capture_output=True, text=True, timeout=300,
                       cwd=tmp_path)
    text = r.stdout + r.stderr
    assert r.returncode == 1, text[-3000:]
    assert "mission interrupted: the vehicle switched to" in text, text[-3000:]
    assert "and is disarmed, its motors off in the air: it falls to the ground (nothing to " \
           "land; 'qball-gcs arm' to fly again)" in text, text[-3000:]
    assert "'qball-gcs land' lands it" not in text


_HANGS_IN_FLIGHT = '''
import time

from autopilot.control.external import ThrustAttitude


class HangsAt3:
    """Hovers, then from t = 3 s never returns from its step (a researcher's deadlock)."""

    name = "hangs"

    def reset(self, params):
        self.m = params["VEH_MASS"] + params["PAY_MASS"]
        self.g = params["GRAVITY"]

    def step(self, t_s, est, ref, dt_s):
        while t_s > 3.0:
            time.sleep(1.0)
        return ThrustAttitude(self.m * self.g, 0.0, 0.0, 0.0)
'''


def test_qball_experiment_fails_a_hung_flight_after_its_flight_timeout(tmp_path):
    """``qball-experiment paper --flight-timeout 20`` with a controller that hangs: its flight
    fails with the reason after 20 s of wall time, the others (Rbf) fly, the tables are
    written (before, only the fixed 600 s or Ctrl-C, which writes no table)."""
    import csv
    import subprocess
    import sys
    import time

    (tmp_path / "hangs.py").write_text(_HANGS_IN_FLIGHT, encoding="utf-8")
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "qball_experiments.experiment", "paper",
                        "--seeds", "1", "--controllers", "rbf,hangs.py:HangsAt3", "--wind",
                        "weak", "--no-swing-compare", "--no-plots", "--jobs", "1",
                        "--flight-timeout", "20", "--out", str(tmp_path / "exp"), "--quiet"],
                       capture_output=True, text=True, timeout=400, cwd=tmp_path)
    waited_s = time.monotonic() - t0
    assert r.returncode == 1, r.stdout[-2000:] + r.stderr[-2000:]
    assert waited_s >= 20.0  # not before its timeout (and well short of the 600 s default)
    with open(tmp_path / "exp" / "results.csv", newline="") as f:
        rows = {row["controller"]: row for row in csv.DictReader(f)}
    assert rows["rbf"]["failed"] == "False"
    assert "FlightTimeout" in rows["hangs.py:HangsAt3"]["error"]
    assert rows["hangs.py:HangsAt3"]["failed"] == "True"
