"""The README's results block as ``qball-experiment paper`` renders it, from synthetic rows (no
flights): what it says, the markers that name its command, and the replacement in a file.
(tests/integration/test_experiment_paper.py runs the named command and compares.)"""
from __future__ import annotations

from pathlib import Path

import pytest

from qball_experiments.experiment import (
    CONTROLLERS,
    RESULTS_BEGIN,
    RESULTS_END,
    _build_parser,
    main,
    replace_results_block,
    results_block,
    results_block_argv,
    results_command,
    summarise,
)
from tests.unit.test_experiment_tables import campaign_rows, make_row

README = Path(__file__).resolve().parents[2] / "README.md"
RUN = {"seeds": 4, "controllers": list(CONTROLLERS), "winds": ["weak", "strong"],
       "onset": "paper", "estimator": "observer", "swing_compare": True, "jobs": 2}


def block_of(rows, **run):
    summary = summarise(rows)
    summary["run"] = {**RUN, **run}
    return results_block(summary)


def test_block_opens_with_the_command_and_closes_with_the_end_marker():
    lines = block_of(campaign_rows()).splitlines()
    assert lines[0] == f"{RESULTS_BEGIN}qball-experiment paper --seeds 4 --jobs 2 -->"
    assert lines[-1] == RESULTS_END
    assert lines[1].startswith("`qball-experiment paper --seeds 4 --jobs 2`: 4 seeds per "
                               "(controller, wind), 32 flights including Rbf without swing "
                               "control; ")


def test_table_rows_give_mean_std_confidence_interval_and_the_papers_value():
    """Rbf weak X over seeds 0.04, 0.05, 0.06, 0.10: mean 0.0625, std 0.02630, 95 % CI of the
    mean 0.0625 -/+ t(0.975, 3) 0.02630 / 2 = [0.02065, 0.10435]; the paper's 0.0489."""
    block = block_of(campaign_rows())
    row = next(line for line in block.splitlines() if line.startswith("| weak | Rbf |"))
    assert row.split(" | ")[2] == "0.06250 ± 0.02630 [0.02065, 0.10435] (0.0489)"
    assert row.endswith("| 0/4 |")


def test_rbf_against_the_paper_counts_columns_and_gives_the_worst_z_seed():
    block = block_of(campaign_rows())
    assert ("* Rbf below the paper's Rbf in 1 of 6 columns (X, Y, Z; weak and strong wind), "
            "the upper end of the confidence interval too in 1 of 6; Z on its worst seed: "
            "0.00100 m (weak; paper 0.0008 m), 0.00100 m (strong; paper 0.0011 m).") in block


def test_ordering_and_paired_seeds():
    """Seed 3 of the synthetic campaign has Rbf worse than Adp: 3 of 4 paired seeds."""
    block = block_of(campaign_rows())
    assert "Rbf < Adp < Bks: in X and Y in 8 of 8 cases (weak and strong wind" in block
    assert "in Z over [5, 35] s in 0 of 2" in block  # the synthetic Z is the same for all
    assert "Rbf ≤ Adp on 3 of 4, Adp ≤ Bks on 4 of 4; Bks/Adp 1.77, Adp/Rbf 1.04." in block


def test_swing_with_and_without_swing_control():
    block = block_of(campaign_rows())
    assert "| strong | RMS | 2.00 ± 0.00 [2.00, 2.00] | 5.00 ± 0.00 [5.00, 5.00] | 2.50 | " \
           "2.50 ± 0.00 |" in block
    assert "| strong | max | 6.00 ± 0.00 [6.00, 6.00] | 15.00 ± 0.00 [15.00, 15.00] |" in block


def test_failed_flights_are_counted_and_listed():
    rows = campaign_rows()
    rows[0] = make_row("bks", "weak", 0, 0.5)  # X 0.5 m > the 0.3 m limit: failed
    block = block_of(rows)
    assert "* Failed flights (README \"Flight verdicts\"): 1 of 32:" in block
    assert "\n  * bks/weak seed 0: " in block
    assert "| weak | Bks |" in block and "| 1/4 |" in block
    assert "* Failed flights (README \"Flight verdicts\"): 0 of 32." in block_of(campaign_rows())


def test_saturation_range_over_the_groups():
    rows = campaign_rows()
    rows[0]["saturated_fraction"] = 0.012
    assert ("* Saturated steps (a control limit active): 0.40–0.60 % on average per group, "
            "at most 1.20 % in one flight.") in block_of(rows)


def test_no_wall_time_in_the_block():
    summary = summarise(campaign_rows())
    summary["run"] = {**RUN, "flight_wall_time_s": 12.34}
    assert "12.3" not in results_block(summary)


@pytest.mark.parametrize("run, words", [
    ({}, "paper --seeds 4 --jobs 2"),
    ({"controllers": ["rbf"], "winds": ["strong"], "onset": "smooth", "estimator": "truth",
      "swing_compare": False, "jobs": 1},
     "paper --seeds 4 --controllers rbf --wind strong --onset smooth --estimator truth "
     "--no-swing-compare --jobs 1"),
])
def test_the_named_command_parses_back_to_the_run(run, words):
    run = {**RUN, **run}
    command = results_command(run)
    assert command == f"qball-experiment {words}"
    text = f"intro\n{RESULTS_BEGIN}{command} -->\nold\n{RESULTS_END}\nrest\n"
    argv = results_block_argv(text)
    args = _build_parser().parse_args(argv)
    assert (args.seeds, args.controllers, args.wind, args.onset, args.estimator,
            args.swing_compare and "rbf" in args.controllers, args.jobs) == (
        run["seeds"], run["controllers"], run["winds"], run["onset"], run["estimator"],
        run["swing_compare"], run["jobs"])


def test_replace_keeps_the_text_around_the_block():
    text = f"intro\n{RESULTS_BEGIN}qball-experiment paper --seeds 1 -->\nold\n{RESULTS_END}\nrest\n"
    new = f"{RESULTS_BEGIN}qball-experiment paper --seeds 2 -->\nnew\n{RESULTS_END}"
    assert replace_results_block(text, new) == f"intro\n{new}\nrest\n"


@pytest.mark.parametrize("text", [
    "no block here\n",
    f"{RESULTS_BEGIN}qball-experiment paper --seeds 1 -->\nunclosed\n",
    f"{RESULTS_BEGIN}qball-experiment paper -->\n{RESULTS_END}\n"
    f"{RESULTS_BEGIN}qball-experiment paper -->\n{RESULTS_END}\n",
    f"{RESULTS_BEGIN}qball-campaign run -->\n{RESULTS_END}\n",
])
def test_a_file_without_one_valid_block_is_refused(text, tmp_path, capsys):
    with pytest.raises(ValueError):
        results_block_argv(text)
    path = tmp_path / "README.md"
    path.write_text(text, encoding="utf-8")
    assert main(["readme", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "qball-experiment readme: error:" in capsys.readouterr().err
    assert path.read_text(encoding="utf-8") == text


def test_readme_has_one_block_naming_a_paper_command():
    argv = results_block_argv(README.read_text(encoding="utf-8"))
    args = _build_parser().parse_args(argv)
    assert args.command == "paper"


def test_a_swing_metric_listed_for_the_block_appears_once_the_groups_have_it(monkeypatch):
    """RESULTS_SWING is the one place a new swing metric is named: a metric no group has is
    left out of the block, one they have gets its row."""
    from qball_experiments import experiment

    monkeypatch.setattr(experiment, "RESULTS_SWING",
                        experiment.RESULTS_SWING + (("dyn RMS", "swing_dyn_rms_5_35_deg"),))
    assert "| dyn RMS |" not in block_of(campaign_rows())
    rows = campaign_rows()
    for r in rows:
        r["swing_dyn_rms_5_35_deg"] = 1.0 if r["swing_control"] else 3.0
    assert "| strong | dyn RMS | 1.00 ± 0.00 [1.00, 1.00] | 3.00 ± 0.00 [3.00, 3.00] | 3.00 | – |" \
        in block_of(rows)
