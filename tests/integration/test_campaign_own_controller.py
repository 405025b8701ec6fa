"""A controller of one's own in ``qball-campaign`` and ``qball-experiment``, as a user runs them:
real ``qball-campaign`` processes (the embedded Dask LocalCluster on 127.0.0.1) started in the
user's working directory, a real SQLite database. Every wait is bounded; every process is
killed in a finalizer."""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

from qball_common.proctree import ChildProcess

REPO = Path(__file__).resolve().parents[2]
CAMPAIGN_S = 300.0  # wall: bound on one two-flight campaign command (2 loaded cores)


class Procs:
    """``qball-campaign`` commands run in a directory of the test's, output in a log each."""

    def __init__(self, tmp: Path):
        self.tmp, self.children = tmp, []

    def run(self, name: str, cwd: Path, *args: str) -> tuple[int, str]:
        child = ChildProcess(name, [sys.executable, "-m", "qball_experiments.campaign", *args],
                             self.tmp / f"{name}.log", cwd=cwd, new_session=False).start()
        self.children.append(child)
        code = child.proc.wait(timeout=CAMPAIGN_S)
        return code, child.log_path.read_text(errors="replace")

    def kill_all(self) -> None:
        for c in self.children:
            c.kill()


@pytest.fixture
def procs(tmp_path):
    ps = Procs(tmp_path)
    yield ps
    ps.kill_all()


def test_a_stored_campaign_of_ones_own_controller_survives_an_edit_and_another_cwd(procs,
                                                                                  tmp_path):
    """Given ``qball-campaign run --controllers rbf,mypd:PD`` run where mypd.py is (the
    example PD), when a class is appended to mypd.py, then ``status`` and ``report`` (also
    from another directory) count and report both stored flights (before: "1/2 done, 1 not
    flown yet", report exit 1 "incomplete", the PD's rows gone) and say that its results
    flew another version of the file; the same ``run`` again flies the PD's flight again."""
    work, elsewhere = tmp_path / "work", tmp_path / "elsewhere"
    work.mkdir()
    elsewhere.mkdir()
    shutil.copy(REPO / "examples" / "controllers" / "pd_hover.py", work / "mypd.py")
    db = work / "c1.sqlite"
    run_args = ("run", "--controllers", "rbf,mypd:PD", "--wind", "strong", "--seeds", "1",
                "--workers", "1", "--db", str(db), "--out", str(work / "out"), "--quiet",
                "--no-plots")
    code, log = procs.run("first", work, *run_args)
    assert code == 0, log
    assert "campaign c" in log and ": 2 flights (0 already done)" in log, log
    with open(work / "mypd.py", "a", encoding="utf-8") as f:
        f.write("\n\nclass Another(PD):\n    name = 'another'\n")
    for k, cwd in enumerate((work, elsewhere)):
        code, log = procs.run(f"status{k}", cwd, "status", "--db", str(db))
        assert code == 0, log
        assert "2/2 done (2 ok, 0 diverged, 0 controller faults)" in log, log
        assert "0 not flown yet" in log, log
        assert f"mypd:PD: its module file {work / 'mypd.py'} changed since" in log, log
        out = tmp_path / f"rep{k}"
        code, log = procs.run(f"report{k}", cwd, "report", "--db", str(db), "--out", str(out),
                              "--no-plots")
        assert code == 0, log
        assert "incomplete" not in log and "differs from the current files" in log, log
        table = (out / "table.md").read_text()
        assert "| mypd:PD/strong | 1 | 0 |" in table and "| strong | mypd:PD |" in table
    code, log = procs.run("again", work, *run_args)
    assert code == 0, log
    assert "mypd:PD: its module file" in log and "flown again" in log, log
    assert "2/2 done (1 flown now, 1 resumed;" in log, log
    code, log = procs.run("status2", elsewhere, "status", "--db", str(db))
    assert "2/2 done" in log and "differs" not in log, log


def test_qball_experiment_draws_the_figures_of_ones_own_controller(tmp_path, monkeypatch,
                                                                    capsys, request):
    """``qball-experiment paper --controllers mypd:PD --seeds 1 --wind strong --jobs 1``
    writes Figs. 4-11 with the PD (before: "note: no figures written (matplotlib
    missing?)")."""
    from qball_experiments.experiment import main

    shutil.copy(REPO / "examples" / "controllers" / "pd_hover.py", tmp_path / "mypd.py")
    monkeypatch.chdir(tmp_path)
    # this test imports mypd in this process: another test's is not found, nor is this one
    # left for another test to find
    monkeypatch.delitem(sys.modules, "mypd", raising=False)
    request.addfinalizer(lambda: sys.modules.pop("mypd", None))
    out = tmp_path / "out"
    assert main(["paper", "--controllers", "mypd:PD", "--seeds", "1", "--wind", "strong",
                 "--jobs", "1", "--quiet", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "no figures written" not in err, err
    figs = {p.name for p in out.glob("fig*.png")}
    assert {"fig04_trajectory_3d_strong.png", "fig07_x_error_strong.png"} <= figs, figs


_DIES = '''
import os
from autopilot.control.external import ThrustAttitude


class Dies:
    """Hovers, then ends the process that flies it (as a crashing C extension would)."""
    name = "dies"

    def reset(self, params):
        pass

    def step(self, t_s, est, ref, dt_s):
        if t_s > 3.0:
            os._exit(7)
        return ThrustAttitude(thrust_n=2.0 * 9.81, roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.0)
'''


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_qball_experiment_survives_a_controller_that_ends_its_process(tmp_path, jobs):
    """Given a controller of one's own that calls ``os._exit`` in flight, ``qball-experiment
    paper`` finishes: its flights fail with the reason (the flight process died), rbf's fly,
    the tables are written, exit code 1 (before: with --jobs 1 the run died with the
    controller's exit code and wrote nothing; with --jobs 2 the pool hung; found by review)."""
    (tmp_path / "mydies.py").write_text(_DIES)
    out = tmp_path / "out"
    child = ChildProcess("experiment", [
        sys.executable, "-m", "qball_experiments.experiment", "paper", "--controllers",
        "rbf,mydies:Dies", "--seeds", "2", "--wind", "weak", "--no-swing-compare", "--jobs",
        jobs, "--no-plots", "--quiet", "--out", str(out)], tmp_path / "experiment.log",
        cwd=tmp_path, new_session=False).start()
    try:
        code = child.proc.wait(timeout=CAMPAIGN_S)
    finally:
        child.kill()
    log = child.log_path.read_text(errors="replace")
    assert code == 1, log
    import csv
    with open(out / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4, rows
    died = [r for r in rows if r["controller"] == "mydies:Dies"]
    assert len(died) == 2 and all(r["failed"] == "True" for r in died), died
    assert all("FlightProcessDied" in r["failure"] and "exit code 7" in r["failure"]
               for r in died), died
    assert all(r["failed"] == "False" for r in rows if r["controller"] == "rbf"), rows
    assert "flight process died" in (out / "table.md").read_text()


def test_a_campaign_stores_a_controller_that_ends_its_process_as_a_final_fault(procs, tmp_path):
    """Given a controller of one's own that calls ``os._exit`` in flight, ``qball-campaign
    run`` stores its flights as controller faults with the reason, final: the same ``run``
    again flies nothing (they were error rows, flown again on every run, and the campaign
    stayed incomplete for ever; found by review)."""
    (tmp_path / "mydies.py").write_text(_DIES)
    db = tmp_path / "c.sqlite"
    run_args = ("run", "--controllers", "rbf,mydies:Dies", "--wind", "weak", "--seeds", "1",
                "--workers", "1", "--duration", "6", "--db", str(db), "--out",
                str(tmp_path / "out"), "--quiet", "--no-plots")
    code, log = procs.run("first", tmp_path, *run_args)
    assert code == 1, log  # a controller fault fails the verdict
    assert "1 failed the flight verdict, 0 did not finish" in log, log
    assert "controller fault: FlightProcessDied" in log and "exit code 7" in log, log
    code, log = procs.run("again", tmp_path, *run_args)
    assert code == 1, log
    assert "(0 flown now, 2 resumed;" in log, log
    code, log = procs.run("status", tmp_path, "status", "--db", str(db))
    assert "2/2 done (1 ok, 0 diverged, 1 controller fault" in log, log
