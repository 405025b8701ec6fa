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

from gcs_tools.spiral import spiral_mission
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
