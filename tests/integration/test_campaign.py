"""``qball-campaign`` on a real Dask cluster on 127.0.0.1.

A ``dask scheduler`` and two ``dask worker`` processes (``python -m distributed.cli...``, no
nanny: the process a test kills is the worker itself) run on free TCP ports for the module;
campaigns run as real ``qball-campaign run`` processes with their output in files under the
test's ``tmp_path``. The tests read the campaign's SQLite database read-only while it runs
(WAL). Every wait is bounded in wall time; every process is killed in a finalizer, and a killed
worker's flight process is waited for.
"""
from __future__ import annotations

import csv

import json
import os
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from qball_experiments.campaign.cli import main
from qball_experiments.campaign.grid import (GridError, cell_label, expand, flight_id,
                                             grid_from_dict, load_grid, validate_grid)
from qball_experiments.campaign.store import CampaignDB

REPO = Path(__file__).resolve().parents[2]
CAMPAIGN_S = 300.0  # wall: bound on any one campaign run in these tests (2 loaded cores)

from qball_common.proctree import children  # noqa: E402
from net_harness import PopenProcs, free_tcp_port, start_router, wait_for, wait_tcp  # noqa: E402


# ================================================================================================
# grid and database (no cluster)
# ================================================================================================

def test_grid_expands_every_combination_seed_major():
    g = grid_from_dict({"controllers": ["bks", "rbf"], "wind": ["strong"], "seeds": 3,
                        "gusts": {"none": {}, "side": {"peak_m_s": 3.0, "direction_to_deg": 90}},
                        "sweep": {"gain.RBF_LAMBDA": [1.0, 4.0]}})
    specs = list(expand(g))
    assert len(specs) == g.n_flights == 2 * 1 * 2 * 2 * 3
    assert [s["seed"] for s in specs[:8]] == [0] * 8  # every cell of seed 0 first
    ids = {flight_id(s) for s in specs}
    assert len(ids) == len(specs)
    labels = {cell_label(s) for s in specs}
    assert "rbf/strong/gust=side/RBF_LAMBDA=4" in labels and "bks/strong/RBF_LAMBDA=1" in labels
    # the identity is the flight (controller, wind, seed, hash of the rest), not its label
    s = dict(specs[0])
    assert flight_id({**s, "gust_name": "renamed"}) == flight_id(s)
    assert flight_id({**s, "seed": 99}) != flight_id(s)
    assert flight_id(s).startswith(f"{s['controller']}-strong-s0-")
    assert load_grid("paper").n_flights == 600
    # the experiment's swing-control comparison: rbf without swing control in every wind
    sc = grid_from_dict({"controllers": ["bks", "rbf"], "wind": ["weak"], "seeds": 2,
                         "swing_compare": True})
    assert sc.n_flights == 6
    assert {cell_label(x) for x in expand(sc)} == {"bks/weak", "rbf/weak", "rbf/weak/noswing"}


def test_a_controllers_code_is_part_of_its_flights_identity(tmp_path, monkeypatch):
    # a researcher tunes a gain in the controller's file and runs the campaign again: the
    # flights are new ones (their old results are not reused), and so after an edit of the
    # project's kernels for the built-ins
    import qball_common.jit_cache as jc

    ctl = tmp_path / "tuned.py"
    ctl.write_text("GAIN = 1.0\n", encoding="utf-8")
    grid = {"controllers": [f"{ctl}:Tuned", "rbf"], "wind": ["strong"], "seeds": 1}

    def ids():
        return [flight_id(s) for s in expand(grid_from_dict(grid))]

    first = ids()
    assert ids() == first                      # the same code: the same flights
    ctl.write_text("GAIN = 0.5\n", encoding="utf-8")
    second = ids()
    assert second[0] != first[0] and second[1] == first[1]
    monkeypatch.setattr(jc, "source_digest", lambda root=None: "an edited kernel")
    third = ids()
    assert third[0] != second[0] and third[1] != second[1]
    # a module by name: its file, found without importing it
    (tmp_path / "tuned_mod.py").write_text("GAIN = 2.0\n", encoding="utf-8")
    monkeypatch.chdir(tmp_path)
    from autopilot.control.external import controller_source

    assert controller_source("tuned_mod:Tuned") == b"GAIN = 2.0\n"
    assert controller_source(f"{ctl}:Tuned") == b"GAIN = 0.5\n"
    assert controller_source("no_such_module_here:Tuned") is None


@pytest.mark.parametrize("grid, match", [
    ({"controllers": ["pid"]}, "unknown 'pid'"),
    ({"winds": ["weak"]}, "unknown grid key 'winds'"),
    ({"sweep": {"foo": [1]}}, "sweep key 'foo'"),
    ({"gusts": {"g": {"peak": 3}}}, "gusts.g.peak: unknown"),
    ({"gusts": {"g": {"direction_from_deg": 0, "direction_to_deg": 90}}}, "not both"),
    ({"seeds": 0}, "seeds must be"),
    ({"swing_compare": "yes"}, "swing_compare must be true or false"),
])
def test_bad_grids_are_named(grid, match):
    with pytest.raises(GridError, match=match):
        grid_from_dict(grid)


def test_a_gust_direction_in_the_users_convention():
    """A gust's direction is given as the compass direction the wind comes from (the users'
    convention, README "Conventions") or as direction_to_deg: the same gust either way."""
    g_from = grid_from_dict({"gusts": {"side": {"peak_m_s": 3.0, "direction_from_deg": 180}}})
    g_to = grid_from_dict({"gusts": {"side": {"peak_m_s": 3.0, "direction_to_deg": 90}}})
    assert g_from == g_to
    g_north = grid_from_dict({"gusts": {"n": {"direction_from_deg": 0}}})
    assert g_north.to_dict()["gusts"]["n"]["direction_to_deg"] == -90.0  # toward the south


def test_grid_file_loads(tmp_path):
    """A TOML grid file (read with tomllib, or tomli on Python 3.10) and a JSON one."""
    f = tmp_path / "g.toml"
    f.write_text('controllers = ["rbf"]\nwind = ["weak"]\nseeds = 3\n[gusts.none]\n'
                 '[gusts.side]\npeak_m_s = 2.0\n[sweep]\n"sim.payload.mass_kg" = [0.2, 0.3]\n')
    g = load_grid(str(f))
    assert g.n_flights == 1 * 1 * 2 * 2 * 3
    j = tmp_path / "g.json"
    j.write_text(json.dumps(g.to_dict()))
    assert load_grid(str(j)) == g
    bad = tmp_path / "bad.toml"
    bad.write_text("controllers = [\n")
    with pytest.raises(GridError, match="bad.toml"):
        load_grid(str(bad))


def test_grid_validation_names_the_bad_parameter():
    with pytest.raises(GridError, match="NOT_A_GAIN"):
        validate_grid(grid_from_dict({"sweep": {"gain.NOT_A_GAIN": [1.0]}}))
    # one readable line (not a KeyError's quoted repr), with the names the user may have meant
    with pytest.raises(GridError) as typo:
        validate_grid(grid_from_dict({"sweep": {"gain.RBF_LAMDA": [1.0]}}))
    assert str(typo.value).endswith(
        "unknown controller parameter 'RBF_LAMDA' (did you mean RBF_LAMBDA, RBF_LAMBDA_ATT, "
        "RBF_W_MAX?)"), str(typo.value)
    with pytest.raises(GridError, match="payload.mass_kg"):
        validate_grid(grid_from_dict({"sweep": {"sim.payload.mass_kg": [-1.0]}}))
    validate_grid(grid_from_dict({"gusts": {"g": {"peak_m_s": 3.0}},
                                  "sweep": {"sim.payload.mass_kg": [0.3]}}))


def test_a_file_that_is_not_a_campaign_database_is_named(tmp_path, capsys):
    not_db = tmp_path / "notes.txt"
    not_db.write_text("these are notes, not a database\n" * 100)
    for what in ("report", "status"):
        assert main([what, "--db", str(not_db)]) == 2
        err = capsys.readouterr().err
        assert f"{not_db}: file is not a database" in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]  # nothing left beside


def test_an_sqlite_file_of_something_else_is_refused_and_left_as_it_was(tmp_path, capsys):
    import sqlite3
    other = tmp_path / "other.sqlite"
    con = sqlite3.connect(other)
    con.execute("CREATE TABLE notes(id INTEGER, text TEXT)")
    con.execute("INSERT INTO notes VALUES (1, 'mine')")
    con.commit()
    con.close()
    before = other.read_bytes()
    for argv in (["status", "--db", str(other)], ["report", "--db", str(other)],
                 ["run", "--grid", "paper", "--seeds", "1", "--db", str(other)]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert "not a campaign's (its tables: notes)" in err and "Traceback" not in err
    assert other.read_bytes() == before  # no table added, no journal mode changed
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.endswith(".lock")) == [
        "other.sqlite"]


def test_report_of_a_database_without_a_campaign_says_so(tmp_path, capsys):
    from qball_experiments.campaign.store import CampaignDB
    empty = tmp_path / "empty.sqlite"
    CampaignDB(empty).close()
    assert main(["status", "--db", str(empty)]) == 0
    assert "no campaign in the database" in capsys.readouterr().out
    assert main(["report", "--db", str(empty)]) == 1
    err = capsys.readouterr().err
    assert f"no campaign in {empty} yet" in err and "None" not in err


def test_cli_bad_usage_exits_2(tmp_path, capsys):
    db = str(tmp_path / "x.sqlite")
    assert main(["run", "--grid", "no-such-grid", "--db", db]) == 2
    assert main(["run", "--sweep", "gain.NOPE=1", "--db", db]) == 2
    assert main(["run", "--scheduler", "nonsense", "--db", db]) == 2
    assert main(["run", "--scheduler", "tcp://127.0.0.1:1", "--workers", "2", "--db", db]) == 2
    assert main(["run", "--scheduler-file", str(tmp_path / "none.json"), "--db", db]) == 2
    assert main(["worker"]) == 2  # the zenoh worker command is gone: Dask workers fly
    assert main([]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "tcp://HOST:8786" in err
    # a database in a directory that is not there, or a directory: named, nothing created
    missing = tmp_path / "no" / "such"
    assert main(["run", "--db", str(missing / "c.sqlite"), "--out", str(tmp_path / "o")]) == 2
    assert main(["run", "--db", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert f"argument --db: no such directory {missing}" in err, err
    assert f"argument --db: {tmp_path} is a directory" in err, err
    assert not (tmp_path / "no").exists() and not (tmp_path / "o").exists()


def test_every_stored_flight_has_its_row_in_results_csv(tmp_path):
    """Given a campaign whose first flight (in the grid's order) did not finish and whose
    second did, then results.csv has a row for each, the unfinished one with empty metrics
    (before, a row ahead of the first finished flight was left out)."""
    from qball_experiments.campaign.report import write_report

    grid = grid_from_dict({"controllers": ["rbf"], "wind": ["weak"], "seeds": 2})
    first, second = (flight_id(s) for s in expand(grid))
    db = CampaignDB(tmp_path / "c.sqlite")
    try:
        db.register("two", grid)
        db.record([{"id": first, "status": "timeout", "error": "FlightTimeout: 4 s",
                    "metrics": {}, "worker": "w1", "wall_s": 4.0},
                   {"id": second, "status": "ok", "error": "",
                    "metrics": {"diverged": False, "mean_abs_err_x_5_35_m": 0.02},
                    "worker": "w1", "wall_s": 0.2}])
        write_report(db, "two", tmp_path / "out", plots=False)
    finally:
        db.close()
    with open(tmp_path / "out" / "results.csv", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert [(r["flight_id"], r["status"]) for r in rows] == [(first, "timeout"),
                                                            (second, "ok")]
    assert rows[0]["mean_abs_err_x_5_35_m"] == "" and rows[1]["mean_abs_err_x_5_35_m"] == "0.02"
    assert "Note:" not in (tmp_path / "out" / "table.md").read_text()  # 35 s flights


def test_the_report_of_an_incomplete_campaign_exits_1_and_says_so(tmp_path, capsys):
    """Given a campaign with a flight that did not finish and one not flown yet, then
    ``report`` writes the report and exits 1 naming what is missing; once every flight is
    stored and passed, it exits 0."""
    from qball_experiments.campaign.worker import fly_job

    grid = grid_from_dict({"controllers": ["rbf"], "wind": ["weak"], "seeds": 3})
    specs = list(expand(grid))
    ids = [flight_id(s) for s in specs]

    def flown(k):
        r = fly_job(specs[k])
        assert r["status"] == "ok", r["error"]
        return {"id": ids[k], "status": "ok", "error": "", "metrics": r["metrics"],
                "worker": "w1", "wall_s": r["wall_s"]}

    db = CampaignDB(tmp_path / "c.sqlite")
    try:
        db.register("three", grid)
        db.record([{"id": ids[0], "status": "timeout", "error": "FlightTimeout: 4 s",
                    "metrics": {}, "worker": "w1", "wall_s": 4.0}, flown(1)])
    finally:
        db.close()
    argv = ["report", "--db", str(tmp_path / "c.sqlite"), "--out", str(tmp_path / "out"),
            "--no-plots"]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "report: incomplete (1/3 done, 1 did not finish)" in err, err
    assert (tmp_path / "out" / "results.csv").is_file()  # written all the same
    db = CampaignDB(tmp_path / "c.sqlite")
    try:
        db.record([flown(0), flown(2)])
    finally:
        db.close()
    assert main(argv) == 0
    assert "incomplete" not in capsys.readouterr().err


def test_a_campaign_of_short_flights_says_what_its_windows_cover(tmp_path):
    from qball_experiments.campaign.report import write_report

    grid = grid_from_dict({"controllers": ["rbf"], "wind": ["weak"], "seeds": 1,
                           "duration_s": 12.0})
    (spec,) = expand(grid)
    db = CampaignDB(tmp_path / "c.sqlite")
    try:
        db.register("short", grid)
        db.record([{"id": flight_id(spec), "status": "ok", "error": "",
                    "metrics": {"diverged": False}, "worker": "w1", "wall_s": 0.1}])
        table, _ = write_report(db, "short", tmp_path / "out", plots=False)
    finally:
        db.close()
    assert ("Note: flights of 12 s end before 35 s: their [5, 35] s figures (and the verdict) "
            "cover [5, 12] s at most.") in table


def test_database_stores_each_flight_once(tmp_path):
    """A final result is never replaced (a second copy counts as a duplicate); a failure row
    is replaced by the flight's result when a later run flies it."""
    db = CampaignDB(tmp_path / "c.sqlite")
    try:
        ok = {"id": "rbf-weak-s0-x", "status": "ok", "error": "", "metrics": {"a": 1.5},
              "worker": "w1", "wall_s": 0.1}
        assert db.record([ok]) == (1, 0)
        assert db.record([{**ok, "metrics": {"a": 9.0}, "worker": "w2"}]) == (0, 1)
        assert db.result("rbf-weak-s0-x")[2] == {"a": 1.5}
        bad = {"id": "rbf-weak-s1-x", "status": "timeout", "error": "FlightTimeout: ...",
               "metrics": {}, "worker": "w1", "wall_s": 5.0}
        assert db.record([bad]) == (1, 0)
        assert db.record([{**ok, "id": "rbf-weak-s1-x", "worker": "w2"}]) == (1, 0)
        assert db.result("rbf-weak-s1-x")[0] == "ok"
        assert db.con.execute("SELECT COUNT(*) FROM results").fetchone()[0] == 2
    finally:
        db.close()
    with pytest.raises(RuntimeError, match="in use"):
        a = CampaignDB(tmp_path / "d.sqlite")
        try:
            CampaignDB(tmp_path / "d.sqlite")
        finally:
            a.close()


# ================================================================================================
# the cluster
# ================================================================================================

def sql(db: Path, query: str, *params):
    """One read-only query against the campaign's database (it may be writing)."""
    if not db.exists():
        return None
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10.0)
    try:
        return con.execute(query, params).fetchall()
    except sqlite3.OperationalError:
        return None  # tables not created yet
    finally:
        con.close()


def n_results(db: Path) -> int:
    rows = sql(db, "SELECT COUNT(*) FROM results")
    return rows[0][0] if rows else 0


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (exited, not yet reaped by its parent) counts as gone
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


class Cluster:
    """``dask scheduler`` + ``dask worker`` processes on 127.0.0.1."""

    def __init__(self, procs: PopenProcs):
        self.procs = procs
        self.port = free_tcp_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.workers: dict[str, subprocess.Popen] = {}
        procs.start("scheduler", [sys.executable, "-m", "distributed.cli.dask_scheduler",
                                  "--host", "127.0.0.1", "--port", str(self.port),
                                  "--no-dashboard"])
        wait_tcp(self.port, 60.0)

    def start_worker(self, name: str) -> subprocess.Popen:
        p = self.procs.start(name, [sys.executable, "-m", "distributed.cli.dask_worker",
                                    self.address, "--nthreads", "1", "--no-nanny",
                                    "--no-dashboard", "--host", "127.0.0.1", "--name", name])
        self.workers[name] = p
        return p

    def ensure_workers(self, names=("w0", "w1")) -> None:
        """Every named worker up (restarted if a test killed it) and known to the scheduler."""
        from distributed import Client

        for n in names:
            if n not in self.workers or self.workers[n].poll() is not None:
                self.start_worker(n)
        with Client(self.address, timeout="30s") as c:
            c.wait_for_workers(len(names), timeout=120)
            wait_for(lambda: len(c.scheduler_info()["workers"]) == len(names), 60.0,
                     "the scheduler to forget killed workers", step_s=0.2)

    def address_of(self, name: str) -> str:
        from distributed import Client

        with Client(self.address, timeout="30s") as c:
            return next(a for a, w in c.scheduler_info()["workers"].items()
                        if w["name"] == name)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    procs = PopenProcs(tmp_path_factory.mktemp("dask"))
    try:
        cl = Cluster(procs)
        cl.ensure_workers()
        yield cl
    finally:
        procs.kill_all()


@pytest.fixture
def procs(tmp_path):
    ps = PopenProcs(tmp_path)
    yield ps
    ps.kill_all()


def campaign_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "qball_experiments.campaign", *args]


def run_campaign(procs, name: str, db: Path, out: Path, *args: str) -> subprocess.Popen:
    return procs.start(name, campaign_argv("run", "--db", str(db), "--out", str(out),
                                           "--quiet", "--no-plots", "--log-level", "WARNING",
                                           *args))


def summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def assert_stored_once(db: Path, grid_args: dict) -> None:
    """Every flight of the grid has exactly one final result, and nothing else is there."""
    want = {flight_id(s) for s in expand(grid_from_dict(grid_args))}
    rows = sql(db, "SELECT flight_id, status FROM results")
    assert len(rows) == len(want)
    assert {r[0] for r in rows} == want
    assert {r[1] for r in rows} <= {"ok", "diverged"}


GRID_36 = {"controllers": ["bks", "adp", "rbf"], "wind": ["weak", "strong"], "seeds": 6}
GRID_36_ARGS = ("--controllers", "bks,adp,rbf", "--wind", "weak,strong", "--seeds", "6")


def test_killed_worker_loses_and_duplicates_nothing(cluster, procs, tmp_path):
    """Given a 36-flight campaign on the two workers (one flight per task), when one worker
    is killed with SIGKILL once it has stored its first results, then the other worker flies
    the rest (Dask re-runs the lost task), every flight is stored exactly once, the campaign
    exits 0, and the killed worker's flight process exits too."""
    cluster.ensure_workers()
    victim = cluster.workers["w0"]
    victim_addr = cluster.address_of("w0")
    db, out = tmp_path / "c.sqlite", tmp_path / "out"
    run = run_campaign(procs, "campaign", db, out, "--scheduler", cluster.address,
                       "--batch", "1", "--name", "kill", *GRID_36_ARGS)
    def victim_flew():
        rows = sql(db, "SELECT COUNT(*) FROM results WHERE worker=?", victim_addr)
        return (rows and rows[0][0] >= 1) or run.poll() is not None

    wait_for(victim_flew, CAMPAIGN_S, "the first results of the worker to kill")
    flyers = children(victim.pid)
    os.kill(victim.pid, signal.SIGKILL)
    victim.wait(timeout=10)
    at_kill = n_results(db)
    assert at_kill < 36, "the campaign finished before the kill: nothing was tested"
    assert run.wait(timeout=CAMPAIGN_S) == 0, procs.log(run)
    assert_stored_once(db, GRID_36)
    s = summary(out)
    assert s["counts"]["done"] == 36 and s["counts"]["failed"] == 0
    assert s["run"]["flights_new"] == 36
    by_worker = s["run"]["by_worker"]
    assert sum(by_worker.values()) == 36
    assert victim_addr in by_worker and len(by_worker) == 2  # both flew; the survivor the rest
    assert flyers, "the worker had no flight process"
    wait_for(lambda: not any(pid_alive(p) for p in flyers), 60.0,
             "the killed worker's flight process to exit", step_s=0.1)
    # status and report keep working on the finished database
    assert main(["status", "--db", str(db)]) == 0
    assert main(["report", "--db", str(db), "--out", str(tmp_path / "rep"), "--no-plots"]) == 0
    assert (tmp_path / "rep" / "results.csv").read_text() == (out / "results.csv").read_text()


def test_killed_client_resumes_flying_only_the_missing(cluster, procs, tmp_path):
    """Given a 36-flight campaign on the cluster, when the client (``qball-campaign run``) is
    killed with SIGKILL after some results are stored, then the same command run again flies
    exactly the missing flights and the database holds each flight once."""
    cluster.ensure_workers()
    db, out = tmp_path / "c.sqlite", tmp_path / "out"
    args = ("--scheduler", cluster.address, "--batch", "1", "--name", "resume", *GRID_36_ARGS)
    first = run_campaign(procs, "first", db, out, *args)
    wait_for(lambda: n_results(db) >= 3 or first.poll() is not None, CAMPAIGN_S,
             "the first results")
    first.kill()
    first.wait(timeout=10)
    k = n_results(db)
    assert 3 <= k < 36, f"{k} results at the kill: nothing was tested"
    second = run_campaign(procs, "second", db, out, *args)
    assert second.wait(timeout=CAMPAIGN_S) == 0, procs.log(second)
    s = summary(out)
    assert s["run"]["flights_resumed"] == k
    assert s["run"]["flights_new"] == 36 - k
    assert_stored_once(db, GRID_36)
    # a third run has nothing to fly (and does not even need the cluster)
    third = run_campaign(procs, "third", db, out, *args)
    assert third.wait(timeout=CAMPAIGN_S) == 0, procs.log(third)
    assert summary(out)["run"]["flights_new"] == 0


def test_timed_out_flights_are_failure_rows_and_do_not_stop_the_others(cluster, procs,
                                                                         tmp_path):
    """Given four flights of 105 s in one task, two of them at 100 kHz physics (100 times the
    work: at least 10 s of CPU even on a fast idle core, whose 1 kHz flights take 0.2 s) and a
    4 s per-flight timeout (the 1 kHz flights take 0.2-1.5 s: a 2.7x margin on a loaded core,
    and the slow ones are at least 2.5x over the limit), then the two slow flights become ``timeout`` rows
    naming the flight, the error and the worker, the two others are flown (the flight process
    is restarted after each kill), and ``run`` exits 1 for the incomplete campaign."""
    cluster.ensure_workers()
    db, out = tmp_path / "c.sqlite", tmp_path / "out"
    run = run_campaign(procs, "campaign", db, out, "--scheduler", cluster.address,
                       "--controllers", "rbf", "--wind", "weak", "--seeds", "2",
                       "--sweep", "sim.sim.physics_rate_hz=1000,100000", "--batch", "4",
                       "--duration", "105", "--flight-timeout", "4")
    assert run.wait(timeout=CAMPAIGN_S) == 1, procs.log(run)
    rows = {r[0]: r[1:] for r in sql(db, "SELECT flight_id, status, error, worker FROM results")}
    assert len(rows) == 4
    slow = {fid for fid, (st, err, w) in rows.items() if st == "timeout"}
    assert len(slow) == 2
    for fid, (st, err, worker) in rows.items():
        assert worker.startswith("tcp://127.0.0.1:")
        if fid in slow:
            assert "FlightTimeout" in err and "4 s" in err
        else:
            assert st == "ok"
    table = (out / "table.md").read_text()
    for fid in slow:
        assert fid in table
    s = summary(out)
    assert s["counts"]["timeout"] == 2 and s["counts"]["ok"] == 2
    assert "incomplete" in procs.log(run)


@pytest.mark.parametrize("how", ["timeout", "sigint"])
def test_a_stopped_run_of_the_local_cluster_ends_its_flights_at_once(procs, tmp_path, how):
    """Given 8 flights of 105 s at 100 kHz physics in one task of the embedded cluster (each
    at least 10 s of CPU on a fast idle core: the batch at least 80 s), when the run is
    stopped (``--timeout 3``, or SIGINT once flights fly), then it exits (code 1, incomplete)
    within a 60 s hang bound, its flight processes are gone, and no traceback is printed
    (before: it flew the batch to its end, 41-82 s after the stop, and printed Dask's
    CancelledError tracebacks; found by review)."""
    db, out = tmp_path / "c.sqlite", tmp_path / "out"
    extra = ("--timeout", "3") if how == "timeout" else ()
    run = run_campaign(procs, "campaign", db, out, "--workers", "1", "--controllers", "rbf",
                       "--wind", "weak", "--seeds", "8", "--batch", "8", "--duration", "105",
                       "--sweep", "sim.sim.physics_rate_hz=100000", *extra)
    wait_for(lambda: children(run.pid) or run.poll() is not None, CAMPAIGN_S,
             "the flight process to start")
    flyers = children(run.pid)
    assert flyers and run.poll() is None, procs.log(run)
    if how == "sigint":
        run.send_signal(signal.SIGINT)
    try:
        code = run.wait(timeout=60.0)  # (a hang bound: see the docstring)
    except subprocess.TimeoutExpired:
        pytest.fail("the stopped run did not exit within 60 s:\n" + procs.log(run))
    log = procs.log(run)
    assert code == 1, log
    assert "incomplete" in log and "Traceback" not in log, log
    wait_for(lambda: not any(pid_alive(p) for p in flyers), 30.0,
             "the run's flight processes to exit", step_s=0.1)
    assert n_results(db) == 0  # nothing of the cut flights is stored


def test_gusts_and_sweeps_fly_every_cell(cluster, procs, tmp_path):
    """Given two gust settings and a gain sweep, then every cell is flown and a gust changes
    the result of the same seed."""
    cluster.ensure_workers()
    db, out = tmp_path / "c.sqlite", tmp_path / "out"
    run = run_campaign(
        procs, "campaign", db, out, "--scheduler", cluster.address, "--seeds", "2",
        "--controllers", "rbf", "--wind", "strong", "--gust", "none", "--gust",
        "side:peak_m_s=4,direction_to_deg=90,start_s=20,rise_s=0.5,hold_s=2",
        "--sweep", "gain.RBF_LAMBDA=1,4")
    assert run.wait(timeout=CAMPAIGN_S) == 0, procs.log(run)
    s = summary(out)
    assert set(s["cells"]) == {"rbf/strong/RBF_LAMBDA=1", "rbf/strong/RBF_LAMBDA=4",
                               "rbf/strong/gust=side/RBF_LAMBDA=1",
                               "rbf/strong/gust=side/RBF_LAMBDA=4"}
    m = {c: v["metrics"]["mean_abs_err_y_5_35_m"]["mean"] for c, v in s["cells"].items()}
    assert m["rbf/strong/gust=side/RBF_LAMBDA=1"] > m["rbf/strong/RBF_LAMBDA=1"]
    assert "paper" not in s  # no plain-scenario cell: no paper comparison


# ================================================================================================
# the embedded local cluster, against qball-experiment
# ================================================================================================

def test_local_cluster_equals_qball_experiment(procs, tmp_path):
    """Given ``qball-campaign run`` on its embedded local cluster (no scheduler given) and
    ``qball-experiment paper`` for the same flights (Bks and Rbf in weak wind, 2 seeds, with
    the swing-control comparison), then the campaign's paper/ table and per-flight CSV are the
    experiment's byte for byte (identical numbers), its figures are written, and its progress
    reaches ``qball-gcs monitor --bus`` over zenoh."""
    from gcs_tools.bus_common import Monitor, open_session

    ep = start_router(procs)
    session = open_session("client", [ep])
    mon = Monitor(session)
    try:
        db, out = tmp_path / "c.sqlite", tmp_path / "out"
        run = procs.start("campaign", campaign_argv(
            "run", "--db", str(db), "--out", str(out), "--quiet", "--workers", "1",
            "--controllers", "bks,rbf", "--wind", "weak", "--seeds", "2", "--swing-compare",
            "--name", "eq", "--zenoh", ep))
        exp = procs.start("experiment", [sys.executable, "-m", "qball_experiments.experiment",
                                         "paper",
                                         "--controllers", "bks,rbf", "--wind", "weak",
                                         "--seeds", "2", "--jobs", "1", "--quiet",
                                         "--no-plots", "--out", str(tmp_path / "exp")])
        assert exp.wait(timeout=CAMPAIGN_S) == 0, procs.log(exp)
        assert run.wait(timeout=CAMPAIGN_S) == 0, procs.log(run)
        wait_for(lambda: mon.state.campaigns.get("eq", {}).get("state") == "finished", 20.0,
                 "the campaign's final status on the bus")
        st = mon.state.campaigns["eq"]
        assert st["done"] == st["total"] == 6 and st["failed"] == 0
        assert st["workers"] == 1  # the workers that flew (before: 0 at the end; review)
    finally:
        mon.close()
        session.close()
    for f in ("results.csv", "table.md"):
        assert (out / "paper" / f).read_bytes() == (tmp_path / "exp" / f).read_bytes(), f
    figs = {p.name for p in (out / "paper").glob("fig*.png")}
    assert {"fig04_trajectory_3d_weak.png", "fig13_swing_weak.png"} <= figs
    s = summary(out)
    assert s["counts"]["done"] == 6
    assert s["run"]["cluster"].startswith("local cluster")


# ================================================================================================
# a controller of the user's own next to Rbf
# ================================================================================================

PD_SPEC = f"{REPO / 'examples' / 'controllers' / 'pd_hover.py'}:PD"


def test_a_controller_of_ones_own_is_checked_when_the_grid_is():
    """A grid names a user's controller as module:Name; its form is checked when the grid is
    read, its import and interface when the grid is validated (before anything flies)."""
    with pytest.raises(GridError, match="unknown 'x:'"):
        grid_from_dict({"controllers": ["rbf", "x:"]})
    with pytest.raises(GridError, match="controller interface"):
        validate_grid(grid_from_dict({"controllers": ["rbf", "json:JSONDecoder"]}))
    g = grid_from_dict({"controllers": f"rbf,{PD_SPEC}", "wind": ["strong"], "seeds": 1})
    assert g.controllers == ("rbf", PD_SPEC)
    validate_grid(g)
    assert {cell_label(s) for s in expand(g)} == {"rbf/strong", f"{PD_SPEC}/strong"}


def test_campaign_compares_a_controller_of_ones_own_with_rbf(procs, tmp_path):
    """Given ``qball-campaign run --controllers rbf,FILE:PD`` (strong wind, one seed, the
    embedded local cluster), then both are flown and stored, the paper table has a row for
    each, and Rbf's mean |error| is below the PD's in X and Y."""
    db, out = tmp_path / "c.sqlite", tmp_path / "out"
    run = run_campaign(procs, "byoc", db, out, "--workers", "1", "--controllers",
                       f"rbf,{PD_SPEC}", "--wind", "strong", "--seeds", "1", "--name", "byoc")
    assert run.wait(timeout=CAMPAIGN_S) == 0, procs.log(run)
    assert sorted(r[0] for r in sql(db, "SELECT status FROM results")) == ["ok", "ok"]
    paper = json.loads((out / "paper" / "summary.json").read_text())
    for ax in "xy":
        means = paper["comparisons"]["strong"]["5_35"][ax]["mean"]
        assert means["rbf"] < means[PD_SPEC], (ax, means)
    table = (out / "paper" / "table.md").read_text()
    assert f"| strong | {PD_SPEC} |" in table and "| strong | Rbf |" in table


_RAISES_AT_6S = '''
from autopilot.control.external import ThrustAttitude


class RaisesAt6s:
    """Holds altitude (thrust only) until t = 6 s, then raises: a user's bug in flight."""

    name = "raises-at-6s"

    def reset(self, params):
        self.mt = params["MOT_MT"]

    def step(self, t_s, est, ref, dt_s):
        if t_s >= 6.0:
            raise RuntimeError("boom")
        ez = ref.pos_enu_m[2] - est.pos_enu_m[2]
        return ThrustAttitude(2.0 * self.mt + 4.0 * ez - 2.0 * est.vel_enu_m_s[2], 0.0, 0.0, 0.0)
'''


def test_a_flight_that_fails_the_verdict_is_listed_with_its_reason_and_run_exits_1(procs,
                                                                                   tmp_path,
                                                                                   capsys):
    """Given a campaign of a controller of one's own that raises in flight (the built-in flies
    on, so the flight finishes) next to Rbf, then the report counts it as failing the flight
    verdict, names the controller fault (not "diverged") in table.md, summary.json and
    results.csv, and ``run`` exits 1 (before, it said "0 failed" and exited 0)."""
    ctl = tmp_path / "raises.py"
    ctl.write_text(_RAISES_AT_6S, encoding="utf-8")
    spec = f"{ctl}:RaisesAt6s"
    db, out = tmp_path / "c.sqlite", tmp_path / "out"
    run = run_campaign(procs, "verdict", db, out, "--workers", "1", "--controllers",
                       f"rbf,{spec}", "--wind", "weak", "--seeds", "1", "--name", "verdict")
    assert run.wait(timeout=CAMPAIGN_S) == 1, procs.log(run)
    log = procs.log(run)
    assert "1 of 2 finished flights failed the flight verdict" in log, log
    why = "controller fault at t = 6.0000 s: controller 'raises-at-6s': step() raised " \
          "RuntimeError: boom"
    table = (out / "table.md").read_text()
    assert "2 of 2 flights finished: 1 passed the flight verdict, 1 failed it" in table
    assert "## Flights that failed the flight verdict" in table and why in table
    assert "diverged (" not in table
    s = summary(out)
    assert s["verdict"]["failed"] == 1 and why in s["verdict"]["flights"][0]
    assert s["cells"][f"{spec}/weak"]["n_failed_verdict"] == 1
    assert s["cells"]["rbf/weak"]["n_failed_verdict"] == 0
    with open(out / "results.csv", encoding="utf-8") as f:
        rows = {r["controller"]: r for r in csv.DictReader(f)}
    assert rows[spec]["failed"] == "True" and rows[spec]["failure"] == why
    assert rows["rbf"]["failed"] == "False" and rows["rbf"]["failure"] == ""
    # the report of the database judges the same way (before, it exited 0 whatever it held)
    assert main(["report", "--db", str(db), "--out", str(tmp_path / "rep"), "--no-plots"]) == 1
    assert "report: 1 of 2 finished flights failed the flight verdict" in capsys.readouterr().err


def _listening_tcp_of_this_process() -> list[tuple[str, int]]:
    """(address, port) of every TCP socket this process listens on (/proc, Linux)."""
    import os
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = []
    for table, width in (("/proc/net/tcp", 8), ("/proc/net/tcp6", 32)):
        try:
            lines = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if f[3] != "0A" or f[9] not in inodes:  # 0A: LISTEN
                continue
            addr, port = f[1].split(":")
            out.append((addr, int(port, 16)))
    return out


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs Linux /proc")
def test_the_local_cluster_listens_on_loopback_only_and_not_on_8787():
    from qball_experiments.campaign.run import open_client
    client, cluster, _ = open_client(None, None, 2)
    try:
        listening = _listening_tcp_of_this_process()
    finally:
        client.close()
        cluster.close()
    assert listening, "Dask's HTTP servers listen somewhere"
    loopback = {"0100007F", "00000000000000000000000001000000"}  # 127.0.0.1, ::1
    assert all(addr in loopback for addr, _ in listening), listening
    assert 8787 not in {port for _, port in listening}




def test_grid_validation_checks_a_controller_of_ones_own_in_a_process_of_its_own(
        tmp_path, monkeypatch):
    """A grid's own controller is loaded once to check it, in a Python process of its own (the
    campaign's client flies nothing, so nothing of the instance stays in it); one that does not
    load is a GridError with the reason."""
    import os

    from tests.unit.test_experiment_tables import RECORDS_ITS_INSTANCE

    ctl = tmp_path / "records.py"
    ctl.write_text(RECORDS_ITS_INSTANCE, encoding="utf-8")
    pids = tmp_path / "pids.txt"
    monkeypatch.setenv("QBALL_TEST_PID_FILE", str(pids))
    validate_grid(grid_from_dict({"controllers": ["rbf", f"{ctl}:C"]}))
    made_in = [int(p) for p in pids.read_text().split()]
    assert len(made_in) == 1 and made_in[0] != os.getpid()
    with pytest.raises(GridError, match=r"controllers: controller 'no_such_module_q:C': cannot "
                                        r"import 'no_such_module_q'"):
        validate_grid(grid_from_dict({"controllers": ["no_such_module_q:C"]}))
    with pytest.raises(GridError, match="does not implement the controller"):
        validate_grid(grid_from_dict({"controllers": ["json:JSONDecoder"]}))
