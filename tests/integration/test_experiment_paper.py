"""The paper campaign end to end: the command README's results block names (100 seeds of every
controller and wind level, and Rbf without swing control), figures on.

One run of that command (module fixture) and one test per claim, so that a failing bound names
itself: the README block is the run's, character for character; Rbf beats the paper's Rbf in
every column; the ordering Rbf < Adp < Bks; no failed flight. The bounds are the project's
acceptance targets on the [5, 35] s window (the whole helix, abrupt start included); see
qball_experiments.experiment for the definitions. The run costs about 80 s of CPU (800
flights, kernels cached): about a minute on 2 free cores.

When a change to the controllers or the flights moves the figures, ``qball-experiment readme``
regenerates the README block (README "Results").
"""
from __future__ import annotations

import difflib
import json
from pathlib import Path

import pytest

from qball_common.paper import PAPER_MEAN_ABS_ERR_M
from qball_experiments.experiment import (CONTROLLERS, README_RESULTS, main,
                                          results_block_argv, results_block_span)

pytestmark = pytest.mark.slow

README = Path(__file__).resolve().parents[2] / "README.md"
WINDS = ("weak", "strong")
WINDOW = "5_35"
FIGURES = ("fig04_trajectory_3d", "fig05_top_view", "fig06_x", "fig07_x_error", "fig08_y",
           "fig09_y_error", "fig10_z", "fig11_z_error", "fig12_attitude", "fig13_swing")
RBF_STRONG_MAX_ERR_M = {"x": 0.045, "y": 0.030, "z": 0.003}


def readme_argv() -> list[str]:
    return results_block_argv(README.read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """Given the command README's results block names
    When it runs, with its output in a temporary directory and figures on
    Then its exit code, summary.json and output directory are returned."""
    out = tmp_path_factory.mktemp("paper")
    rc = main(readme_argv() + ["--out", str(out), "--quiet"])
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    return rc, summary, out


def test_readme_results_block_is_the_runs(campaign):
    """Then README's results block is the one the run renders, character for character
    (regenerate it with ``qball-experiment readme`` after a change that moves the figures)."""
    text = README.read_text(encoding="utf-8")
    start, end = results_block_span(text)
    committed = text[start:end]
    fresh = (campaign[2] / README_RESULTS).read_text(encoding="utf-8").rstrip("\n")
    diff = "".join(difflib.unified_diff(committed.splitlines(True),
                                        (fresh + "\n").splitlines(True), README.name, "run"))
    assert committed == fresh, "README results block differs from the run:\n" + diff


def test_no_flight_diverged(campaign):
    summary = campaign[1]
    assert summary["diverged_flights"] == []
    assert all(g["n_diverged"] == 0 for g in summary["groups"].values())
    seeds = summary["run"]["seeds"]
    assert summary["run"]["flights"] == (len(CONTROLLERS) + 1) * len(WINDS) * seeds


def test_no_flight_failed(campaign):
    """Then no flight failed (README "Flight verdicts") and the command exits 0."""
    rc, summary, _ = campaign
    assert summary["failed_flights"] == []
    assert all(g["n_failed"] == 0 for g in summary["groups"].values())
    assert rc == 0


@pytest.mark.parametrize("wind", WINDS)
@pytest.mark.parametrize("axis", ("x", "y", "z"))
def test_rbf_beats_the_papers_rbf_in_every_column(campaign, wind, axis):
    """Then Rbf's mean |error| is below the paper's Rbf (Tables 2-4; Z 0.0008 m weak, 0.0011 m
    strong) in X, Y and Z in both winds, the upper end of its 95 % confidence interval too."""
    mean = campaign[1]["groups"][f"rbf/{wind}"]["metrics"][f"mean_abs_err_{axis}_{WINDOW}_m"]
    paper = PAPER_MEAN_ABS_ERR_M[axis][wind]["rbf"]
    assert mean["ci95_high"] < paper, (mean, paper)


@pytest.mark.parametrize("wind", WINDS)
@pytest.mark.parametrize("window", ("5_35", "15_35"))
@pytest.mark.parametrize("axis", ("x", "y"))
def test_mean_error_ordering_rbf_adp_bks(campaign, wind, window, axis):
    """Then the mean X and Y errors are ordered Rbf < Adp < Bks, as in the paper, in both
    windows."""
    c = campaign[1]["comparisons"][wind][window][axis]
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


def test_qball_experiment_readme_checks_and_rewrites_a_block(tmp_path, capsys):
    """Given a file whose results block names a one-flight command and holds stale text
    When ``qball-experiment readme --check`` runs, then ``qball-experiment readme``, then
    ``--check`` again
    Then the first check exits 1 with the difference and leaves the file as it was, the
    rewrite puts the run's block between the text around it, and the second check passes."""
    command = "qball-experiment paper --seeds 1 --controllers rbf --wind weak --no-swing-compare"
    stale = f"# Title\n\n<!-- results: {command} --jobs 1 -->\nstale\n<!-- /results -->\n\nrest\n"
    path = tmp_path / "notes.md"
    path.write_text(stale, encoding="utf-8")
    out = tmp_path / "out"

    assert main(["readme", str(path), "--check", "--out", str(out)]) == 1
    assert "-stale" in capsys.readouterr().err
    assert path.read_text(encoding="utf-8") == stale

    assert main(["readme", str(path), "--out", str(out)]) == 0
    text = path.read_text(encoding="utf-8")
    block = (out / README_RESULTS).read_text(encoding="utf-8")
    assert text == "# Title\n\n" + block + "\nrest\n"
    assert f"`{command} --jobs 1`: 1 seed per (controller, wind), 1 flight;" in block
    assert "| weak | Rbf | " in block and "stale" not in text

    assert main(["readme", str(path), "--check", "--out", str(out)]) == 0
    assert path.read_text(encoding="utf-8") == text


def test_qball_experiment_readme_keeps_edits_made_while_the_flights_ran(tmp_path, monkeypatch):
    """Given a file whose block names a one-flight command
    When the text around the block is edited while the command runs
    Then the rewrite keeps the edit and replaces only the block."""
    from qball_experiments import experiment

    command = "qball-experiment paper --seeds 1 --controllers rbf --wind weak --no-swing-compare"
    path = tmp_path / "notes.md"
    path.write_text(f"old intro\n<!-- results: {command} -->\nstale\n<!-- /results -->\n",
                    encoding="utf-8")
    run_paper = experiment.run_paper

    def edit_then_run(args):
        path.write_text(path.read_text(encoding="utf-8").replace("old intro", "new intro"),
                        encoding="utf-8")
        return run_paper(args)

    monkeypatch.setattr(experiment, "run_paper", edit_then_run)
    assert main(["readme", str(path), "--out", str(tmp_path / "out")]) == 0
    text = path.read_text(encoding="utf-8")
    assert text.startswith("new intro\n<!-- results: ") and "stale" not in text
