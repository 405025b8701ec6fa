"""The paper campaign end to end: two seeds of every controller and wind level, figures on.

One run of ``qball-experiment paper`` (module fixture) and one test per claim, so that a
failing bound names itself. The bounds are the project's acceptance targets on the [5, 35] s
window (the whole helix, abrupt start included); see qball_experiments.experiment for the
definitions.
"""
from __future__ import annotations

import json

import pytest

from qball_experiments.experiment import CONTROLLERS, main

pytestmark = pytest.mark.slow

WINDS = ("weak", "strong")
WINDOW = "5_35"
FIGURES = ("fig04_trajectory_3d", "fig05_top_view", "fig06_x", "fig07_x_error", "fig08_y",
           "fig09_y_error", "fig10_z", "fig11_z_error", "fig12_attitude", "fig13_swing")
RBF_STRONG_MAX_ERR_M = {"x": 0.045, "y": 0.030, "z": 0.003}


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """Given two seeds per (controller, wind) and the swing-control-off rbf flights
    When the campaign runs on two worker processes with figures
    Then its exit code, summary.json and output directory are returned."""
    out = tmp_path_factory.mktemp("paper")
    rc = main(["paper", "--seeds", "2", "--jobs", "2", "--out", str(out), "--quiet"])
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    return rc, summary, out


def test_no_flight_diverged(campaign):
    rc, summary, _ = campaign
    assert summary["diverged_flights"] == []
    assert all(g["n_diverged"] == 0 for g in summary["groups"].values())
    assert rc == 0
    assert summary["run"]["flights"] == (len(CONTROLLERS) + 1) * len(WINDS) * 2


@pytest.mark.parametrize("wind", WINDS)
@pytest.mark.parametrize("axis", ("x", "y"))
def test_mean_error_ordering_rbf_adp_bks(campaign, wind, axis):
    """Then the mean X and Y errors are ordered Rbf < Adp < Bks, as in the paper."""
    c = campaign[1]["comparisons"][wind][WINDOW][axis]
    assert c["rbf_lt_adp_lt_bks"], c["mean"]


@pytest.mark.parametrize("axis", ("x", "y", "z"))
def test_rbf_strong_wind_error_bounds(campaign, axis):
    """Then Rbf in strong wind keeps the mean |error| within the acceptance bound per axis."""
    mean = campaign[1]["groups"]["rbf/strong"]["metrics"][f"mean_abs_err_{axis}_{WINDOW}_m"]
    assert mean["mean"] <= RBF_STRONG_MAX_ERR_M[axis], mean


@pytest.mark.parametrize("wind", WINDS)
@pytest.mark.parametrize("axis", ("x", "y"))
def test_bks_error_at_least_twice_adp(campaign, wind, axis):
    c = campaign[1]["comparisons"][wind][WINDOW][axis]
    assert c["bks_over_adp"] >= 2.0, c["mean"]


@pytest.mark.parametrize("wind", WINDS)
def test_swing_control_halves_rms_swing(campaign, wind):
    """Then without swing control the RMS rope angle is at least twice that with it (Fig. 13)."""
    r = campaign[1]["swing_compare"][wind][WINDOW]["rms"]
    assert r["off_over_on"] >= 2.0, r


def test_saturation_is_rare(campaign):
    for key, g in campaign[1]["groups"].items():
        sat = g["metrics"]["saturated_fraction"]
        assert sat["max"] < 0.02, (key, sat)


def test_all_figures_and_tables_written(campaign):
    out = campaign[2]
    for name in ("table.md", "results.csv", "summary.json"):
        assert (out / name).stat().st_size > 0, name
    missing = [f"{fig}_{wind}.png" for fig in FIGURES for wind in WINDS
               if not (out / f"{fig}_{wind}.png").is_file()
               or (out / f"{fig}_{wind}.png").stat().st_size == 0]
    assert missing == []
    assert "0.0962" in (out / "table.md").read_text(encoding="utf-8")
