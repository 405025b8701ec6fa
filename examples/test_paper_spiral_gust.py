"""A user's SITL test: the paper's spiral in strong wind with a gust, flown through the real
processes; the tracking error and the payload's swing must stay within bounds.

The scenario is the one of ``qball-paper-flight``: the RBF-IBKS controller, the strong
wind (6.7 m/s from 240 deg with turbulence, from flight time 15 s), a 3 m/s gust from the same
direction at flight time 20 s, the spiral mission (take-off, 1.5 turns of a helix, landing).
The clock is held at t = 2 s while the test sets the gust, uploads, arms and starts, so the
flight is the same on every run with the same seed, at any speed (README "Reproducible
flights"); the bounds are what this flight (seed 0) measures, with margin: X 0.0239, Y
0.0204, Z 0.0006 m mean |error| over [5, 35] s of flight time (the figures of README
"Results" for ``qball-paper-flight``), largest swing 14.4 deg.

Run with ``pytest`` once the package is installed: the ``qball_stack`` fixture comes with it.
"""
import pytest

from gcs_tools.spiral import spiral_mission

HOLD_AT_S = 2.0
#: mean |error| over [5, 35] s of flight time (truth), m, and the largest swing there, deg:
#: about twice the measured errors (three times in Z), 1.4 times the measured swing
MAX_MEAN_ERR_XY_M = 0.05
MAX_MEAN_ERR_Z_M = 0.002
MAX_SWING_DEG = 20.0


@pytest.mark.qball_stack(controller="rbf", config="paper_strong", seed=0, hold_at_s=HOLD_AT_S)
def test_paper_spiral_under_a_gust(qball_stack):
    stack = qball_stack
    stack.wait_held()
    stack.gust(peak_m_s=3.0, dir_from_deg=240.0, rise_s=0.5, hold_s=1.0, at_s=20.0)
    mission = spiral_mission()
    stack.gcs.upload_mission(mission)
    stack.gcs.arm(retry_s=0.0)
    stack.gcs.start_mission()
    stack.release_hold()

    stack.wait_mode("MISSION", timeout_s=1.0)
    stack.wait_altitude(0.5, tol_m=0.1, timeout_s=15.0)  # the take-off
    stack.wait_mission_item_reached(len(mission.items) - 2, timeout_s=60.0)  # the helix
    stack.wait_landed(timeout_s=30.0)
    stack.wait_disarmed(timeout_s=10.0)

    report = stack.flight_report(windows=[(5.0, 35.0)], t0_sim_s=HOLD_AT_S)
    truth = report["sources"]["truth"]
    assert report["verdict"]["failed"] is False, report["verdict"]["reasons"]
    assert truth["mean_abs_err_x_5_35_m"] < MAX_MEAN_ERR_XY_M
    assert truth["mean_abs_err_y_5_35_m"] < MAX_MEAN_ERR_XY_M
    assert truth["mean_abs_err_z_5_35_m"] < MAX_MEAN_ERR_Z_M
    assert truth["swing_max_5_35_deg"] < MAX_SWING_DEG
