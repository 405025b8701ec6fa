"""The research tools as a demanding user meets them: ``qball-campaign`` and ``qball-experiment``
on stored flights, bad arguments and a controller of one's own (a real SQLite database, short
in-process flights; no Dask cluster: the cluster's part is in
``tests/integration/test_campaign_review.py``)."""
from __future__ import annotations

import csv
import json
import sys

import numpy as np
import pytest

from autopilot.control.external import ThrustAttitude
from qball_experiments.campaign.cli import main
from qball_experiments.campaign.grid import (GridError, expand, flight_id, grid_from_dict,
                                             validate_grid)
from qball_experiments.campaign.report import write_report
from qball_experiments.campaign.store import CampaignDB

#: metrics of a flight that passes the flight verdict (README "Flight verdicts")
GOOD = {"diverged": False, "controller_fault": False, "mean_abs_err_x_5_35_m": 0.03,
        "mean_abs_err_y_5_35_m": 0.02, "mean_abs_err_z_5_35_m": 0.001,
        "saturated_fraction": 0.004, "swing_max_5_35_deg": 12.0, "swing_rms_5_35_deg": 3.0}

MYPD = '''
from autopilot.control.external import ThrustAttitude


class MyPD:
    name = "mypd"

    def reset(self, params):
        self.mt = params["MOT_MT"]

    def step(self, t_s, est, ref, dt_s):
        ez = ref.pos_enu_m[2] - est.pos_enu_m[2]
        return ThrustAttitude(2.0 * self.mt + 4.0 * ez, 0.0, 0.0, 0.0)
'''


@pytest.fixture(autouse=True)
def _no_mypd_imported(monkeypatch):
    """Each test's ``mypd`` is its own folder's: a module of that name another test of this
    process imported (from its folder) would be the one found, its file the one read."""
    monkeypatch.delitem(sys.modules, "mypd", raising=False)
    yield
    sys.modules.pop("mypd", None)


def _store_ok(db: CampaignDB, ids) -> None:
    db.record([{"id": fid, "status": "ok", "error": "", "metrics": dict(GOOD), "worker": "w1",
                "wall_s": 0.2} for fid in ids])


# ------------------------------------------------------------------ 1. stored flights, as flown

def test_status_and_report_show_the_flights_a_run_stored_after_the_controller_is_edited(
        tmp_path, monkeypatch, capsys):
    """Given a campaign of rbf and ``mypd:MyPD`` (a module in the working directory) whose
    flights are stored, when a class is appended to mypd.py, or status / report run from
    another directory, then both still count and report every stored flight (before: "1/2
    done, 1 not flown yet", report exit 1 "incomplete", the mypd rows gone from table.md), and
    say that the stored results flew a controller file that differs from the current one."""
    work = tmp_path / "work"
    work.mkdir()
    (work / "mypd.py").write_text(MYPD, encoding="utf-8")
    monkeypatch.chdir(work)
    monkeypatch.syspath_prepend(str(work))
    grid = grid_from_dict({"controllers": ["rbf", "mypd:MyPD"], "wind": ["weak"], "seeds": 1})
    ids = [flight_id(s) for s in expand(grid)]  # the flights as a run flies them now
    db_path = tmp_path / "c1.sqlite"
    db = CampaignDB(db_path)
    try:
        db.register("c1", grid)
        _store_ok(db, ids)
    finally:
        db.close()
    out = tmp_path / "rep"

    def status() -> str:
        assert main(["status", "--db", str(db_path)]) == 0
        return capsys.readouterr().out

    assert "c1: 2/2 done" in status() and "differs" not in capsys.readouterr().out
    with open(work / "mypd.py", "a", encoding="utf-8") as f:
        f.write("\n\nclass Another(MyPD):\n    name = 'another'\n")
    for where in (work, tmp_path):  # edited, then also from another working directory
        monkeypatch.chdir(where)
        text = status()
        assert "c1: 2/2 done (2 ok, 0 diverged, 0 controller faults), 0 did not finish" in text
        assert "0 not flown yet" in text
        assert "differs from the current files" in text, text
        assert f"mypd:MyPD: its module file {work / 'mypd.py'} changed since" in text, text
        assert main(["report", "--db", str(db_path), "--out", str(out), "--no-plots"]) == 0
        err = capsys.readouterr().err
        assert "incomplete" not in err and "mypd:MyPD: its module file" in err, err
        table = (out / "table.md").read_text()
        assert "2 of 2 flights finished" in table and "| mypd:MyPD/weak | 1 |" in table
        assert "Note: the stored results were flown with code that differs" in table
        with open(out / "results.csv", encoding="utf-8") as f:
            assert sorted(r["flight_id"] for r in csv.DictReader(f)) == sorted(ids)
        assert json.loads((out / "summary.json").read_text())["code_changes"]
    # the same file again: nothing to say
    (work / "mypd.py").write_text(MYPD, encoding="utf-8")
    assert "differs" not in status()


def test_a_later_run_after_an_edit_flies_the_changed_controllers_flights_again(tmp_path,
                                                                               monkeypatch):
    """Given a stored campaign, when the controller's file (or the project's kernels) changed
    and ``run`` registers the campaign again, then the campaign's flights are those of the
    current code: the changed controller's flight is to fly again, rbf's only after a kernel
    change; and the change is named."""
    import qball_common.jit_cache as jc
    from qball_experiments.campaign.grid import code_changes

    ctl = tmp_path / "mine.py"
    ctl.write_text(MYPD, encoding="utf-8")
    spec = f"{ctl}:MyPD"
    grid = grid_from_dict({"controllers": ["rbf", spec], "wind": ["weak"], "seeds": 1})
    db = CampaignDB(tmp_path / "c.sqlite")
    try:
        _store_ok(db, [flight_id(s) for s in expand(db.register("c", grid))])
        assert db.counts(db.grid("c"))["done"] == 2
        assert code_changes(db.code_record("c")) == []
        ctl.write_text(MYPD + "\n# tuned\n", encoding="utf-8")
        assert db.counts(db.grid("c"))["done"] == 2  # as flown
        assert code_changes(db.code_record("c")) == [f"{spec}: its module file {ctl} changed "
                                                     f"since"]
        again = db.register("c", grid)  # what run does
        c = db.counts(again)
        assert (c["done"], c["missing"]) == (1, 1)
        assert [s["controller"] for s in expand(again)
                if db.status_of(flight_id(s)) is None] == [spec]
        assert code_changes(db.code_record("c")) == []
        monkeypatch.setattr(jc, "source_digest", lambda root=None: "an edited kernel")
        assert code_changes(db.code_record("c"))[0].startswith(
            "the project's kernel sources changed since")
        assert db.counts(db.grid("c"))["done"] == 1  # still the stored flights
        assert db.counts(db.register("c", grid))["done"] == 0
        ctl.unlink()
        assert code_changes(db.code_record("c")) == [f"{spec}: its module file {ctl} is gone"]
    finally:
        db.close()


# ------------------------------------------------------------------- 2. a sweep of the seed

@pytest.mark.parametrize("argv", [["--sweep", "sim.sim.seed=5", "--seeds", "2"],
                                  ["--sweep", "sim.sim.seed=1,2", "--seeds", "3"]])
def test_a_sweep_of_the_simulators_seed_is_refused(argv, tmp_path, capsys):
    """It would give every "seed" of a cell the same flight (a zero-width confidence
    interval): refused in one line naming the key and --seeds, exit 2, nothing created."""
    db = tmp_path / "c.sqlite"
    assert main(["run", *argv, "--controllers", "rbf", "--wind", "weak", "--workers", "1",
                 "--quiet", "--no-plots", "--db", str(db), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert "sweep key 'sim.sim.seed'" in err and "use --seeds" in err, err
    assert not db.exists() and not (tmp_path / "o").exists()


def test_a_grid_file_that_sweeps_the_seed_is_refused(tmp_path, capsys):
    with pytest.raises(GridError, match=r"sweep key 'sim.sim.seed'.*--seeds.*seeds, seed_start"):
        grid_from_dict({"seeds": 3, "sweep": {"sim.sim.seed": [1, 2]}})
    f = tmp_path / "g.toml"
    f.write_text('seeds = 3\n[sweep]\n"sim.sim.seed" = [7]\n', encoding="utf-8")
    assert main(["run", "--grid", str(f), "--controllers", "rbf", "--wind", "weak", "--workers",
                 "1", "--quiet", "--no-plots", "--db", str(tmp_path / "c.sqlite"),
                 "--out", str(tmp_path / "o")]) == 2
    assert "sweep key 'sim.sim.seed'" in capsys.readouterr().err
    grid_from_dict({"sweep": {"sim.sim.physics_rate_hz": [1000]}})  # other sim fields: fine


# -------------------------------------------------------------------- 3. a bad scheduler file

@pytest.mark.parametrize("content, what", [
    ("{}", 'it has no "address" of a scheduler'),
    ("not json", "not JSON"),
    ('["tcp://127.0.0.1:8786"]', "expected a JSON object"),
    ('{"address": 8786}', 'it has no "address" of a scheduler'),
    ('{"address": "somewhere"}', 'its "address": expected a Dask scheduler address'),
])
def test_a_bad_scheduler_file_is_named_in_one_line(content, what, tmp_path, capsys):
    """(Before: an AssertionError traceback from distributed, or exit 1 "no Dask cluster".)"""
    sf = tmp_path / "sf.json"
    sf.write_text(content, encoding="utf-8")
    db = tmp_path / "c.sqlite"
    assert main(["run", "--scheduler-file", str(sf), "--controllers", "rbf", "--wind", "weak",
                 "--seeds", "1", "--quiet", "--no-plots", "--db", str(db),
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and "Assertion" not in err, err
    assert f"--scheduler-file {sf}: " in err and what in err, err
    assert not db.exists()


# -------------------------------------------------------------- 4. the figures of one's own

def _logs(n: int = 60, offset: float = 0.0) -> dict:
    t = np.linspace(0.0, 35.0, n)
    pos = np.stack([np.sin(t) + offset, np.cos(t), 1.0 + 0.0 * t], axis=1)
    return {"t_s": t, "pos_enu_m": pos, "payload_pos_enu_m": pos - [0.0, 0.0, 0.4],
            "ref_pos_enu_m": pos + 0.01, "ref_yaw_rad": 0.0 * t,
            "euler_rpy_rad": np.zeros((n, 3)), "euler_setpoint_rpy_rad": np.zeros((n, 3)),
            "swing_angles_rad": np.zeros((n, 2))}


def _legends(monkeypatch) -> dict[str, list[str]]:
    """File name -> the legend labels of its first axes, of every figure saved."""
    from gcs_tools import figures

    seen: dict[str, list[str]] = {}
    save = figures._Sheet.save

    def spy(self, fig, name):
        seen[name] = fig.axes[0].get_legend_handles_labels()[1]
        save(self, fig, name)

    monkeypatch.setattr(figures._Sheet, "save", spy)
    return seen


def test_paper_figures_draw_every_controller_of_the_run(tmp_path, monkeypatch):
    """Given kept logs of ``mypd:MyPD`` alone, then Figs. 4-11 are written with it (before:
    none); with Rbf, its swing-off twin and a file's controller, each with swing control is
    drawn, labelled by its name (Figs. 12-13 need Rbf)."""
    from gcs_tools.figures import group_key, write_paper_figures

    legends = _legends(monkeypatch)
    only = {group_key("mypd:MyPD", "strong"): _logs()}
    files = {p.name for p in write_paper_figures(only, ["strong"], tmp_path)}
    assert "fig06_x_strong.png" in files and "fig13_swing_strong.png" not in files
    assert legends["fig06_x_strong.png"] == ["reference", "mypd:MyPD", "wind on"]
    file_spec = f"{tmp_path / 'ctl' / 'pd.py'}:PD"
    logs = {group_key("rbf", "strong"): _logs(), group_key("rbf", "strong", False): _logs(),
            group_key("mypd:MyPD", "strong"): _logs(offset=0.2),
            group_key(file_spec, "strong"): _logs(offset=0.4),
            group_key("mypd:MyPD", "weak"): _logs()}
    files = {p.name for p in write_paper_figures(logs, ["strong"], tmp_path)}
    assert "fig13_swing_strong.png" in files and not any("weak" in f for f in files)
    assert legends["fig06_x_strong.png"] == ["reference", "Rbf", "mypd:MyPD", "pd.py:PD",
                                             "wind on"]
    assert legends["fig07_x_error_strong.png"] == ["Rbf", "mypd:MyPD", "pd.py:PD", "wind on"]


def test_paper_figures_say_where_a_controller_fault_handed_over_to_the_built_in(tmp_path,
                                                                              monkeypatch):
    """A controller of one's own that failed at t = 10 s flew only until then (the built-in
    flew the rest): its curve is labelled so and the hand-over marked (before: drawn as the
    controller's whole flight; found by review)."""
    from gcs_tools.figures import fault_time_s, group_key, write_paper_figures

    legends = _legends(monkeypatch)
    failed = dict(_logs(offset=0.2), controller_fault="controller fault at t = 9.9960 s: "
                                                      "step() returned MotorCommands.u1 = nan")
    logs = {group_key("rbf", "strong"): _logs(), group_key("mypd:MyPD", "strong"): failed}
    write_paper_figures(logs, ["strong"], tmp_path)
    want = "mypd:MyPD (controller fault at t = 10.0 s, the built-in flew after)"
    assert legends["fig06_x_strong.png"] == ["reference", "Rbf", want, "wind on"]
    assert legends["fig07_x_error_strong.png"] == ["Rbf", want, "wind on"]
    assert fault_time_s("controller fault: FlightProcessDied: ...") is None


def test_the_note_of_no_figures_says_why(monkeypatch):
    import sys

    from gcs_tools.figures import group_key, paper_figures_problem

    logs = {group_key("rbf", "weak"): _logs()}
    assert paper_figures_problem({group_key("mypd:MyPD", "weak"): _logs()}, ["weak"]) is None
    assert "no kept flight log of strong wind" in paper_figures_problem(logs, ["strong"])
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if it were not installed
    assert paper_figures_problem(logs, ["weak"]).startswith("matplotlib is not installed")


# --------------------------------------------------------------- 5. controller faults as such

class RaisesAt2s:
    """Holds altitude (thrust only) until t = 2 s, then raises: a user's bug in flight."""

    name = "raises-at-2s"

    def reset(self, params):
        self.mt = params["MOT_MT"]

    def step(self, t_s, est, ref, dt_s):
        if t_s >= 2.0:
            raise RuntimeError("boom")
        ez = ref.pos_enu_m[2] - est.pos_enu_m[2]
        return ThrustAttitude(2.0 * self.mt + 4.0 * ez - 2.0 * est.vel_enu_m_s[2], 0.0, 0.0, 0.0)


RAISES = "tests.unit.test_campaign_review:RaisesAt2s"
WHY = ("controller fault at t = 2.0000 s: controller 'raises-at-2s': step() raised "
       "RuntimeError: boom")


@pytest.fixture(scope="module")
def faulted():
    from qball_flights.inprocess import fly_paper

    return fly_paper(RAISES, "weak", 0, duration_s=4.0)


def test_a_controller_fault_is_not_a_divergence_and_still_fails_the_verdict(faulted):
    from qball_flights.inprocess import flight_verdict

    assert faulted.log.error == WHY and np.isfinite(faulted.log.state).all()
    assert faulted.metrics["diverged"] is False and faulted.metrics["controller_fault"] is True
    v = flight_verdict({**faulted.metrics, "error": faulted.log.error})
    assert v.failed and v.reasons[0] == WHY


def test_qball_experiment_lists_a_controller_fault_as_such(faulted, tmp_path):
    """(Before: the flight was under "## Diverged flights" and diverged=True in results.csv.)"""
    from qball_experiments.experiment import (FlightSpec, flight_row, markdown_table, summarise,
                                              write_csv)

    spec = FlightSpec(RAISES, "weak", 0)
    row = flight_row(spec, faulted.metrics, faulted.log.error)
    assert (row["diverged"], row["controller_fault"], row["failed"]) == (False, True, True)
    assert row["failure"].startswith(WHY)  # (a 4 s flight: no error over [5, 35] s either)
    # a row from an older campaign database: "diverged" held the fault
    legacy = dict(faulted.metrics)
    legacy.pop("controller_fault")
    legacy["diverged"] = True
    old = flight_row(spec, legacy, faulted.log.error)
    assert (old["diverged"], old["controller_fault"], old["failed"]) == (False, True, True)
    summary = summarise([row])
    assert summary["diverged_flights"] == []
    assert summary["controller_fault_flights"] == [f"{RAISES}/weak seed 0: {WHY}"]
    g = summary["groups"][f"{RAISES}/weak"]
    assert (g["n_diverged"], g["n_controller_fault"], g["n_failed"]) == (0, 1, 1)
    assert g["metrics"]["saturated_fraction"]["n"] == 0  # left out of the statistics
    table = markdown_table(summary)
    assert "## Diverged flights" not in table
    assert "## Flights whose controller failed" in table and WHY in table
    write_csv([row], tmp_path / "results.csv")
    with open(tmp_path / "results.csv", encoding="utf-8") as f:
        (r,) = csv.DictReader(f)
    assert (r["diverged"], r["controller_fault"], r["failed"]) == ("False", "True", "True")


def test_a_campaign_stores_a_controller_fault_as_such(faulted, tmp_path, capsys):
    from qball_experiments.campaign.worker import fly_job

    grid = grid_from_dict({"controllers": [RAISES], "wind": ["weak"], "seeds": 1,
                           "duration_s": 4.0})
    (spec,) = expand(grid)
    r = fly_job(spec)
    assert r["status"] == "fault" and r["error"] == WHY
    db = CampaignDB(tmp_path / "c.sqlite")
    try:
        db.register("f", grid)
        db.record([{**r, "id": flight_id(spec), "worker": "w1"}])
        table, summary = write_report(db, "f", tmp_path / "out", plots=False)
    finally:
        db.close()
    # 7. one flight is "1 flight"
    assert "1 of 1 flight finished: 0 passed the flight verdict, 1 failed it (0 of them " \
           "diverged, 1 controller fault: the built-in flew on)" in table, table
    assert "1 flights" not in table and WHY in table
    assert summary["counts"]["fault"] == 1 and summary["verdict"]["failed"] == 1
    assert main(["status", "--db", str(tmp_path / "c.sqlite")]) == 0
    assert "1/1 done (0 ok, 0 diverged, 1 controller fault)" in capsys.readouterr().out
    assert main(["report", "--db", str(tmp_path / "c.sqlite"), "--out", str(tmp_path / "o"),
                 "--no-plots"]) == 1
    err = capsys.readouterr().err
    assert "1 of 1 finished flight failed the flight verdict" in err, err


# ------------------------------------------------------------------ 6. the flight's length

@pytest.mark.parametrize("value", ["1e9", "601", "inf"])
def test_duration_is_bounded_on_the_command_line(value, tmp_path, capsys):
    from qball_experiments.campaign.grid import MAX_DURATION_S

    db = tmp_path / "c.sqlite"
    assert main(["run", "--duration", value, "--controllers", "rbf", "--wind", "weak",
                 "--seeds", "1", "--workers", "1", "--quiet", "--no-plots", "--db", str(db),
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"<= {MAX_DURATION_S:g}" in err and "--duration" in err
    assert not db.exists()


def test_duration_is_bounded_in_grid_files_and_sweeps():
    from qball_experiments.campaign.grid import MAX_DURATION_S

    assert grid_from_dict({"duration_s": MAX_DURATION_S}).duration_s == MAX_DURATION_S
    with pytest.raises(GridError, match=r"duration_s must be a number > 0 and <= 600"):
        grid_from_dict({"duration_s": 1e9})
    with pytest.raises(GridError, match=r"sweep duration_s must be a number > 0 and <= 600"):
        validate_grid(grid_from_dict({"controllers": ["rbf"], "seeds": 1,
                                      "sweep": {"duration_s": [10.0, 1e9]}}))


# ----------------------------------------------------------------------------- 7. --seeds 0

def test_seeds_0_is_refused_by_the_parser(tmp_path, capsys):
    assert main(["run", "--seeds", "0", "--controllers", "rbf", "--wind", "weak", "--quiet",
                 "--no-plots", "--db", str(tmp_path / "c.sqlite"),
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "argument --seeds: expected an integer >= 1, got '0'" in err, err
    assert main(["run", "--seed-start", "0", "--seeds", "1", "--sweep", "gain.NOPE=1",
                 "--db", str(tmp_path / "c.sqlite")]) == 2  # --seed-start 0 parses
    assert "NOPE" in capsys.readouterr().err
