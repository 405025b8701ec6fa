"""Statistics, tables and command line of the paper campaign (no flights)."""
from __future__ import annotations

import csv
import json
import math

import pytest

from gcs_tools.figures import group_key
from qball_common.jsonable import write_json
from qball_common.paper import PAPER_MEAN_ABS_ERR_M, WIND_LEVELS_M_S
from qball_experiments.experiment import (
    CONTROLLERS,
    flight_specs,
    main,
    markdown_table,
    paired_fraction_le,
    stats,
    summarise,
    write_csv,
)

T975_DOF4 = 2.7764451051977987  # Student t, two-sided 95 %, 4 degrees of freedom


def make_row(controller, wind, seed, ex, ey=None, ez=0.001, swing_rms=3.0, *,
             swing_control=True, diverged=False, sat=0.004):
    """A synthetic result row shaped like fly_one's (both windows get the same numbers)."""
    ey = ex / 2 if ey is None else ey
    row = {"controller": controller, "wind": wind, "seed": seed,
           "swing_control": swing_control, "onset_s": 0.0, "estimator": "observer",
           "diverged": diverged, "error": "non-finite state at t = 20 s" if diverged else ""}
    for win in ("5_35", "15_35"):
        row[f"mean_abs_err_x_{win}_m"] = ex
        row[f"mean_abs_err_y_{win}_m"] = ey
        row[f"mean_abs_err_z_{win}_m"] = ez
        row[f"swing_max_{win}_deg"] = 3 * swing_rms
        row[f"swing_rms_{win}_deg"] = swing_rms
    row["saturated_fraction"] = sat
    return row


def campaign_rows():
    """Four seeds of bks/adp/rbf in weak and strong wind, plus rbf without swing control.
    Per seed s: bks = 0.10 + 0.01 s, adp = 0.05 + 0.01 s, rbf = 0.04 + 0.01 s except seed 3
    where rbf (0.10) is worse than adp (0.08). Swing RMS: on 2 deg, off 5 deg."""
    rows = []
    for wind, k in (("weak", 1.0), ("strong", 2.0)):
        for s in range(4):
            rows.append(make_row("bks", wind, s, k * (0.10 + 0.01 * s)))
            rows.append(make_row("adp", wind, s, k * (0.05 + 0.01 * s)))
            rbf = 0.10 if s == 3 else 0.04 + 0.01 * s
            rows.append(make_row("rbf", wind, s, k * rbf, swing_rms=2.0))
            rows.append(make_row("rbf", wind, s, k * rbf, swing_rms=5.0, swing_control=False))
    return rows


# ------------------------------------------------------------------------------- statistics

def test_stats_mean_std_and_t_confidence_interval():
    """Given five values 1..5
    When summarised
    Then mean 3, sample std sqrt(2.5), CI = mean -/+ t(0.975, 4) std / sqrt(5)."""
    st = stats([1.0, 2.0, 3.0, 4.0, 5.0])
    half = T975_DOF4 * math.sqrt(2.5) / math.sqrt(5)
    assert st["n"] == 5
    assert st["mean"] == pytest.approx(3.0)
    assert st["std"] == pytest.approx(math.sqrt(2.5))
    assert st["ci95_low"] == pytest.approx(3.0 - half, rel=1e-9)
    assert st["ci95_high"] == pytest.approx(3.0 + half, rel=1e-9)
    assert (st["min"], st["max"]) == (1.0, 5.0)


def test_stats_skips_non_finite_and_leaves_undefined_entries_none():
    """Given NaN/inf among the values, a single value, no value
    Then non-finite values are not counted; std and CI need two values."""
    assert stats([2.0, math.nan, math.inf])["n"] == 1
    one = stats([2.0])
    assert one["mean"] == 2.0 and one["std"] is None and one["ci95_low"] is None
    none = stats([])
    assert none["n"] == 0 and none["mean"] is None


def test_summarise_groups_means_over_seeds():
    """Given four seeds per group
    When summarised
    Then each group's mean and std are those of its four values."""
    s = summarise(campaign_rows())
    g = s["groups"][group_key("bks", "strong")]
    assert g["n_flights"] == 4 and g["n_diverged"] == 0
    xs = [2 * (0.10 + 0.01 * k) for k in range(4)]
    st = g["metrics"]["mean_abs_err_x_5_35_m"]
    assert st["mean"] == pytest.approx(sum(xs) / 4)
    assert st["std"] == pytest.approx(stats(xs)["std"])
    assert group_key("rbf", "weak", False) in s["groups"]
    assert s["groups"][group_key("rbf", "weak", False)]["swing_control"] is False


def test_summarise_excludes_diverged_flights_from_statistics_and_lists_them():
    """Given a diverged flight with an absurd error
    Then it is counted and listed but not averaged."""
    rows = campaign_rows()
    rows.append(make_row("adp", "weak", 4, 99.0, diverged=True))
    s = summarise(rows)
    g = s["groups"][group_key("adp", "weak")]
    assert g["n_flights"] == 5 and g["n_diverged"] == 1
    assert g["metrics"]["mean_abs_err_x_5_35_m"]["n"] == 4
    assert g["metrics"]["mean_abs_err_x_5_35_m"]["max"] < 1.0
    assert len(s["diverged_flights"]) == 1
    assert s["diverged_flights"][0].startswith("adp/weak seed 4")


def test_orderings_ratios_and_paired_comparison():
    """Given rbf better than adp on seeds 0-2 and worse on seed 3
    When summarised
    Then the paired fraction Rbf <= Adp is 3/4, the ordering of the means holds and the
    ratios are those of the means."""
    s = summarise(campaign_rows())
    c = s["comparisons"]["weak"]["5_35"]["x"]
    assert c["paired_rbf_le_adp"] == {"n_pairs": 4, "n_le": 3, "fraction": 0.75}
    bks, adp, rbf = 0.115, 0.065, (0.04 + 0.05 + 0.06 + 0.10) / 4
    assert c["mean"]["bks"] == pytest.approx(bks)
    assert c["rbf_lt_adp_lt_bks"] is True
    assert c["bks_over_adp"] == pytest.approx(bks / adp)
    assert c["adp_over_rbf"] == pytest.approx(adp / rbf)
    assert c["paper"] == PAPER_MEAN_ABS_ERR_M["x"]["weak"]
    assert c["paper_bks_over_adp"] == pytest.approx(0.1062 / 0.0536)


def test_ordering_fails_when_rbf_is_worse_on_average():
    """Given rbf worse than adp on every seed
    Then the ordering is reported as not holding and the paired fraction is 0."""
    rows = [make_row(c, "strong", s, e)
            for s in range(3) for c, e in (("bks", 0.2), ("adp", 0.1), ("rbf", 0.15))]
    c = summarise(rows)["comparisons"]["strong"]["5_35"]["y"]
    assert c["rbf_lt_adp_lt_bks"] is False
    assert c["paired_rbf_le_adp"]["fraction"] == 0.0


def test_paired_fraction_only_counts_seeds_flown_by_both():
    rows = [make_row("rbf", "weak", 0, 0.01), make_row("rbf", "weak", 1, 0.03),
            make_row("adp", "weak", 1, 0.02), make_row("adp", "weak", 2, 0.02)]
    p = paired_fraction_le(rows, "rbf/weak", "adp/weak", "mean_abs_err_x_5_35_m")
    assert p == {"n_pairs": 1, "n_le": 0, "fraction": 0.0}


def test_ordering_is_undefined_without_all_three_controllers():
    rows = [make_row("rbf", "weak", 0, 0.01), make_row("adp", "weak", 0, 0.02)]
    c = summarise(rows)["comparisons"]["weak"]["5_35"]["x"]
    assert c["rbf_lt_adp_lt_bks"] is None
    assert c["bks_over_adp"] is None
    assert c["paired_rbf_le_adp"]["fraction"] == 1.0


def test_swing_on_off_ratio():
    """Given rbf RMS swing 2 deg with swing control and 5 deg without
    Then the off/on ratio is 2.5 (of the means and per seed)."""
    sc = summarise(campaign_rows())["swing_compare"]
    for wind in ("weak", "strong"):
        r = sc[wind]["5_35"]["rms"]
        assert (r["on_deg"], r["off_deg"]) == (pytest.approx(2.0), pytest.approx(5.0))
        assert r["off_over_on"] == pytest.approx(2.5)
        assert r["paired_off_over_on"]["mean"] == pytest.approx(2.5)
        assert r["paired_off_over_on"]["n"] == 4


# ------------------------------------------------------------------------------ table, files

def test_markdown_table_has_the_papers_numbers_and_mean_pm_std():
    """Given a summary of both wind levels
    Then the table shows every value of the paper's Tables 2-4 and "mean ± std" cells."""
    text = markdown_table(summarise(campaign_rows()))
    for ax, per_wind in PAPER_MEAN_ABS_ERR_M.items():
        for per_ctrl in per_wind.values():
            for v in per_ctrl.values():
                assert f"{v:.4f}" in text, (ax, v)
    for table in ("Table 2", "Table 3", "Table 4"):
        assert table in text
    mean_bks_x_weak = stats([0.10 + 0.01 * k for k in range(4)])
    assert f"{mean_bks_x_weak['mean']:.4f} ± {mean_bks_x_weak['std']:.4f}" in text
    assert "Rbf < Adp < Bks" in text and "0.75 (3/4)" in text
    assert "swing control off" in text


def test_failed_flights_are_counted_in_every_table_and_in_the_json(tmp_path):
    """Given one adp strong flight that tracks badly without diverging (0.94 m, 88 % of the
    steps saturated, the issue's example) and one bks weak flight that diverged
    When summarised
    Then the verdict (gcs_tools.verdict) fails both: the groups count them (n_failed), the
    summary lists them with their reasons and the limits used, the failed-but-finite flight
    stays in the statistics, and every Markdown table carries a failed count."""
    rows = campaign_rows()
    bad = make_row("adp", "strong", 4, 0.94, 0.02, sat=0.88)
    rows += [bad, make_row("bks", "weak", 4, 0.2, diverged=True)]
    s = summarise(rows)
    g = s["groups"][group_key("adp", "strong")]
    assert (g["n_flights"], g["n_diverged"], g["n_failed"]) == (5, 0, 1)
    assert g["metrics"]["mean_abs_err_x_5_35_m"]["max"] == 0.94  # still averaged
    assert s["groups"][group_key("bks", "weak")]["n_failed"] == 1
    assert s["groups"][group_key("rbf", "weak")]["n_failed"] == 0
    assert s["failed_flights"] == [
        "adp/strong seed 4: mean |error| X 0.940 m > 0.3 m over [5, 35] s; "
        "saturated 88.0 % of the steps > 5 %",
        "bks/weak seed 4: diverged (non-finite state at t = 20 s)"]
    assert s["limits"]["max_saturated_fraction"] == 0.05
    text = markdown_table(s)
    tables = [blk for blk in text.split("\n## ") if "|---" in blk]
    assert len(tables) == 6  # X, Y, Z, swing/saturation, orderings, swing on/off
    for blk in tables:
        assert "failed" in blk.splitlines()[2], blk.splitlines()[0]
    assert "| strong | Adp | 0.1156 |" in text and " | 1/5 |" in text
    assert "## Failed flights" in text and "- adp/strong seed 4: mean |error| X" in text
    assert "saturated > 5 % of the steps" in text  # the definition is stated
    write_json(s, tmp_path / "summary.json")
    loaded = json.loads((tmp_path / "summary.json").read_text(encoding="utf-8"))
    assert loaded["groups"]["adp/strong"]["n_failed"] == 1
    assert len(loaded["failed_flights"]) == 2 and loaded["limits"]["window_s"] == [5.0, 35.0]


def test_other_limits_judge_the_same_rows_differently():
    """The campaign code passes its own limits to the same table builder."""
    from gcs_tools.verdict import FlightLimits

    rows = campaign_rows()
    assert summarise(rows)["failed_flights"] == []
    strict = summarise(rows, FlightLimits(max_mean_abs_err_xy_m=0.2))
    # bks strong: 2 (0.10 + 0.01 s) > 0.2 m for seeds 1-3
    assert strict["groups"]["bks/strong"]["n_failed"] == 3
    assert strict["limits"]["max_mean_abs_err_xy_m"] == 0.2


def test_markdown_table_lists_diverged_flights():
    rows = campaign_rows() + [make_row("bks", "strong", 9, 1.0, diverged=True)]
    text = markdown_table(summarise(rows))
    assert "Diverged flights" in text and "bks/strong seed 9" in text


def test_summary_json_is_strict_and_csv_has_one_row_per_flight(tmp_path):
    """Given a summary with undefined entries (a group of one flight) and a NaN metric
    Then summary.json is strict JSON (null, never NaN) and results.csv has a row per flight."""
    rows = campaign_rows() + [make_row("bks", "none", 0, math.nan)]
    summary = summarise(rows)
    write_json(summary, tmp_path / "summary.json")
    loaded = json.loads((tmp_path / "summary.json").read_text(encoding="utf-8"))
    assert loaded["groups"]["bks/none"]["metrics"]["mean_abs_err_x_5_35_m"]["mean"] is None
    write_csv(rows, tmp_path / "results.csv")
    with open(tmp_path / "results.csv", encoding="utf-8", newline="") as f:
        read = list(csv.DictReader(f))
    assert len(read) == len(rows)
    assert {"controller", "wind", "seed", "mean_abs_err_x_5_35_m", "saturated_fraction"} \
        <= set(read[0])


def test_flight_specs_add_swing_off_rbf_and_keep_only_seed_0_logs():
    specs = flight_specs(CONTROLLERS, ["weak", "strong"], 3)
    assert len(specs) == (3 + 1) * 2 * 3
    assert sum(1 for s in specs if not s.swing_control) == 2 * 3
    assert all(s.controller == "rbf" for s in specs if not s.swing_control)
    assert all(s.keep_log == (s.seed == 0) for s in specs)
    assert len(flight_specs(["bks", "adp"], ["weak"], 2)) == 4  # no rbf: nothing to compare
    assert len(flight_specs(CONTROLLERS, ["weak"], 2, swing_compare=False)) == 6


# ------------------------------------------------------------------------------ command line

@pytest.mark.parametrize("argv, expected", [
    (["paper", "--controllers", "bks,foo"], "unknown controller 'foo'"),
    (["paper", "--wind", "hurricane"], "unknown wind level 'hurricane'"),
    (["paper", "--controllers", ","], "no controller given"),
    (["paper", "--seeds", "0"], "--seeds"),
    (["paper", "--jobs", "two"], "--jobs"),
    (["paper", "--onset", "sudden"], "--onset"),
    (["paper", "--estimator", "oracle"], "--estimator"),
    (["paper", "--controllers", "rbf,json:JSONDecoder"], "does not implement the controller"),
    (["paper", "--controllers", "rbf,no_such_module_q:C"], "cannot import 'no_such_module_q'"),
    (["fly-everything"], "invalid choice"),
    ([], "a command is required"),
])
def test_bad_usage_exits_2_with_a_one_line_message(argv, expected, capsys, tmp_path):
    """Given a bad command line
    When main runs
    Then it returns 2 before flying anything, with a message that names the problem."""
    rc = main(argv + ["--out", str(tmp_path / "out")] if argv and argv[0] == "paper" else argv)
    err = capsys.readouterr().err
    assert rc == 2
    assert expected in err
    assert not (tmp_path / "out").exists()
    assert not (tmp_path / "out").exists()


def test_unknown_controller_message_lists_the_valid_names(capsys):
    assert main(["paper", "--controllers", "pid"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "bks, adp, rbf" in err


def test_out_must_not_be_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["paper", "--out", str(f), "--seeds", "1"]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_help_exits_0(capsys):
    assert main(["paper", "--help"]) == 0
    assert "--no-swing-compare" in capsys.readouterr().out


def test_cli_wind_names_are_the_scenarios():
    """The CLI offers exactly the wind levels the in-process scenario knows."""
    from qball_experiments.experiment import WIND_NAMES
    assert set(WIND_NAMES) == set(WIND_LEVELS_M_S)


def test_a_failed_flight_that_did_not_diverge_exits_1(tmp_path, monkeypatch, capsys):
    """Given a campaign whose only bad flight is finite but saturated 30 % of the time
    When main runs
    Then it returns 1 and names the flight and why; results.csv says failed for that row."""
    import qball_experiments.experiment as experiment

    rows = campaign_rows() + [make_row("rbf", "strong", 4, 0.05, sat=0.3)]
    monkeypatch.setattr(experiment, "run_flights", lambda specs, jobs, progress, **kw: (rows, {}))
    out = tmp_path / "out"
    assert main(["paper", "--seeds", "5", "--out", str(out), "--no-plots", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "1 flight failed: rbf/strong seed 4: saturated 30.0 % of the steps > 5 %" in err
    monkeypatch.setattr(experiment, "run_flights",
                        lambda specs, jobs, progress, **kw: (campaign_rows(), {}))
    assert main(["paper", "--seeds", "4", "--out", str(out), "--no-plots", "--quiet"]) == 0


def test_a_diverged_flight_exits_1_and_still_writes_the_outputs(tmp_path, monkeypatch, capsys):
    """Given a campaign in which one flight diverged (flights replaced by synthetic rows)
    When main runs
    Then it returns 1, names the flight, and writes table, CSV and summary all the same."""
    import qball_experiments.experiment as experiment

    rows = campaign_rows() + [make_row("bks", "strong", 4, 5.0, diverged=True)]
    monkeypatch.setattr(experiment, "run_flights", lambda specs, jobs, progress, **kw: (rows, {}))
    out = tmp_path / "out"
    assert main(["paper", "--seeds", "5", "--out", str(out), "--no-plots", "--quiet"]) == 1
    assert "bks/strong seed 4" in capsys.readouterr().err
    for name in ("table.md", "results.csv", "summary.json"):
        assert (out / name).stat().st_size > 0
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert summary["groups"]["bks/strong"]["n_diverged"] == 1
    assert summary["run"]["seeds"] == 5


RECORDS_ITS_INSTANCE = '''
import os
import threading


class C:
    """Records the process its instance is made in and starts a thread that never ends."""

    name = "records"

    def __init__(self):
        with open(os.environ["QBALL_TEST_PID_FILE"], "a") as f:
            f.write(f"{os.getpid()}\\n")
        threading.Thread(target=threading.Event().wait, name="user-init-thread",
                         daemon=True).start()

    def reset(self, params):
        pass

    def step(self, t_s, est, ref, dt_s):
        raise NotImplementedError
'''


def test_the_paper_command_checks_a_controller_of_ones_own_in_a_process_of_its_own(
        tmp_path, monkeypatch, capsys):
    """``qball-experiment paper`` refuses a controller that does not load before flying, and
    the instance its check makes lives in another process: nothing of it (its __init__, the
    thread it starts) runs in the launcher's (before, it did)."""
    import os
    import threading

    ctl = tmp_path / "records.py"
    ctl.write_text(RECORDS_ITS_INSTANCE, encoding="utf-8")
    pids = tmp_path / "pids.txt"
    monkeypatch.setenv("QBALL_TEST_PID_FILE", str(pids))
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("x")
    # a controller that loads: checked, then the bad --out stops the command before any flight
    assert main(["paper", "--controllers", f"rbf,{ctl}:C", "--out", str(not_a_dir)]) == 2
    assert "not a directory" in capsys.readouterr().err
    made_in = [int(p) for p in pids.read_text().split()]
    assert len(made_in) == 1 and made_in[0] != os.getpid()
    assert "user-init-thread" not in {t.name for t in threading.enumerate()}
