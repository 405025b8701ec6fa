"""``qball-campaign`` with real zenoh sessions on 127.0.0.1: coordinator, workers, router.

Routers (``python -m gcs_tools.router``), coordinators (``python -m gcs_tools.campaign run``)
and workers (``... worker``) are real processes on free TCP ports with their output in files
under the test's ``tmp_path``; the tests read the coordinator's SQLite database read-only
while it runs (WAL). Every wait is bounded in wall time; every process is killed (after a
SIGCONT, in case a test froze it) in a finalizer.
"""
from __future__ import annotations

import json
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gcs_tools.campaign import (CampaignDB, GridError, cell_label, expand, grid_from_dict,
                                job_id, load_grid, main, validate_grid)

REPO = Path(__file__).resolve().parents[2]
CAMPAIGN_S = 180.0  # wall: bound on any one coordinator run in these tests


# ================================================================================================
# harness
# ================================================================================================

from net_harness import PopenProcs, free_tcp_port, start_router, wait_for, wait_tcp  # noqa: E402


@pytest.fixture
def procs(tmp_path):
    ps = PopenProcs(tmp_path)
    yield ps
    ps.kill_all()


@pytest.fixture
def router(procs):
    """A qball-router on a free port; its endpoint."""
    return start_router(procs)


def campaign_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "gcs_tools.campaign", *args]


def start_worker(procs, ep: str, name: str, *extra: str) -> subprocess.Popen:
    return procs.start(name, campaign_argv("worker", "--connect", ep, "--name", name,
                                           "--log-level", "INFO", *extra))


def sql(db: Path, query: str, *params):
    """One read-only query against the coordinator's database (it may be writing)."""
    if not db.exists():
        return None
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10.0)
    try:
        return con.execute(query, params).fetchall()
    except sqlite3.OperationalError:
        return None  # tables not created yet
    finally:
        con.close()


def scalar(db: Path, query: str, *params) -> int:
    rows = sql(db, query, *params)
    return rows[0][0] if rows else 0


def assert_exactly_once(db: Path, name: str, n_jobs: int) -> None:
    """Every job of the campaign is done and has exactly one result; nothing else is there."""
    assert scalar(db, "SELECT COUNT(*) FROM jobs WHERE campaign=?", name) == n_jobs
    assert scalar(db, "SELECT COUNT(*) FROM jobs WHERE campaign=? AND state!='done'", name) == 0
    assert scalar(db, "SELECT COUNT(*) FROM jobs j JOIN results r USING(job_id) "
                      "WHERE j.campaign=?", name) == n_jobs
    assert scalar(db, "SELECT COUNT(*) FROM results") == n_jobs
    assert scalar(db, "SELECT COUNT(*) FROM results WHERE status NOT IN ('ok', 'diverged')") == 0


def summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


# ================================================================================================
# grid and database (no network)
# ================================================================================================

def test_grid_expands_every_combination_seed_major():
    g = grid_from_dict({"controllers": ["bks", "rbf"], "wind": ["strong"], "seeds": 3,
                        "gusts": {"none": {}, "side": {"peak_m_s": 3.0, "direction_to_deg": 90}},
                        "sweep": {"gain.RBF_LAMBDA": [1.0, 4.0]}})
    specs = list(expand(g))
    assert len(specs) == g.n_jobs == 2 * 1 * 2 * 2 * 3
    assert [s["seed"] for s in specs[:8]] == [0] * 8  # every cell of seed 0 first
    ids = {job_id(s) for s in specs}
    assert len(ids) == len(specs)
    labels = {cell_label(s) for s in specs}
    assert "rbf/strong/gust=side/RBF_LAMBDA=4" in labels and "bks/strong/RBF_LAMBDA=1" in labels
    # the identity is the flight, not its label
    s = dict(specs[0])
    assert job_id({**s, "gust_name": "renamed"}) == job_id(s)
    assert job_id({**s, "seed": 99}) != job_id(s)
    assert load_grid("paper").n_jobs == 600


@pytest.mark.parametrize("grid, match", [
    ({"controllers": ["pid"]}, "unknown 'pid'"),
    ({"winds": ["weak"]}, "unknown grid key 'winds'"),
    ({"sweep": {"foo": [1]}}, "sweep key 'foo'"),
    ({"gusts": {"g": {"peak": 3}}}, "gusts.g.peak: unknown"),
    ({"seeds": 0}, "seeds must be"),
])
def test_bad_grids_are_named(grid, match):
    with pytest.raises(GridError, match=match):
        grid_from_dict(grid)


def test_grid_validation_names_the_bad_parameter():
    with pytest.raises(GridError, match="NOT_A_GAIN"):
        validate_grid(grid_from_dict({"sweep": {"gain.NOT_A_GAIN": [1.0]}}))
    with pytest.raises(GridError, match="payload.mass_kg"):
        validate_grid(grid_from_dict({"sweep": {"sim.payload.mass_kg": [-1.0]}}))
    validate_grid(grid_from_dict({"gusts": {"g": {"peak_m_s": 3.0}},
                                  "sweep": {"sim.payload.mass_kg": [0.3]}}))


def test_cli_bad_usage_exits_2(tmp_path):
    assert main(["run", "--grid", "no-such-grid", "--db", str(tmp_path / "x.sqlite")]) == 2
    assert main(["run", "--sweep", "gain.NOPE=1", "--db", str(tmp_path / "x.sqlite")]) == 2
    assert main(["worker", "--connect", "nonsense"]) == 2
    assert main([]) == 2


def test_database_records_each_job_once(tmp_path):
    """Given a registered campaign, when the same result arrives twice (a re-issued job whose
    first worker comes back), then it is acknowledged both times and counted once; a job lost
    too often is recorded as lost; registering again (resume) adds nothing."""
    db = CampaignDB(tmp_path / "c.sqlite")
    try:
        grid = grid_from_dict({"controllers": ["rbf"], "wind": ["weak"], "seeds": 3})
        assert db.register("t", grid)["total"] == 3
        (jid, _), = db.lease("t", "L1", "wA", 1)
        res = {"id": jid, "status": "ok", "metrics": {"m": 1.0}, "wall_s": 0.1}
        assert db.record("t", "wA", [res]) == ([jid], 1)
        assert db.record("t", "wB", [dict(res, metrics={"m": 2.0})]) == ([jid], 0)
        assert json.loads(db.con.execute("SELECT metrics FROM results WHERE job_id=?",
                                         (jid,)).fetchone()[0]) == {"m": 1.0}
        rows = db.lease("t", "L2", "wA", 2)
        assert len(rows) == 2 and jid not in {j for j, _ in rows}
        assert db.release("t", "L2", max_attempts=1) == (0, 2)  # each lost once: recorded lost
        assert db.counts("t") == {"pending": 0, "leased": 0, "done": 3, "total": 3}
        assert db.register("t", grid)["total"] == 3
        with pytest.raises(GridError, match="another grid"):
            db.register("t", grid_from_dict({"seeds": 4}))
        with pytest.raises(RuntimeError, match="in use by another coordinator"):
            CampaignDB(tmp_path / "c.sqlite")
    finally:
        db.close()
    CampaignDB(tmp_path / "c.sqlite").close()  # free again


# ================================================================================================
# campaigns over zenoh
# ================================================================================================

def run_coordinator(procs, name: str, db: Path, out: Path, *args: str) -> subprocess.Popen:
    return procs.start(name, campaign_argv("run", "--db", str(db), "--out", str(out),
                                           "--quiet", "--no-plots", *args))


def test_campaign_with_two_workers_completes(procs, router, tmp_path):
    """Given two workers joined to a router, when a coordinator runs a 24-flight grid there,
    then it completes with every job flown once, both workers took part, and it writes the
    statistics table, the CSV, the JSON summary and the plots."""
    wa = start_worker(procs, router, "wA", "--exit-when-done")
    wb = start_worker(procs, router, "wB", "--exit-when-done")
    db, out = tmp_path / "c.sqlite", tmp_path / "out"
    coord = procs.start("coord", campaign_argv(
        "run", "--grid", "paper", "--seeds", "4", "--connect", router, "--name", "two",
        "--db", str(db), "--out", str(out), "--quiet"))
    assert coord.wait(timeout=CAMPAIGN_S) == 0, procs.log(coord)
    assert_exactly_once(db, "two", 24)
    s = summary(out)
    assert set(s["run"]["by_worker"]) == {"wA", "wB"}, s["run"]["by_worker"]
    assert sum(s["run"]["by_worker"].values()) == 24
    assert len(s["cells"]) == 6 and all(c["n_ok"] == 4 for c in s["cells"].values())
    st = s["cells"]["rbf/strong"]["metrics"]["mean_abs_err_y_5_35_m"]
    assert st["n"] == 4 and st["ci95_low"] < st["mean"] < st["ci95_high"]
    table = (out / "table.md").read_text()
    assert "| rbf/strong | 4 | 0 | 0 |" in table and "Paper comparison" in table
    assert len((out / "results.csv").read_text().splitlines()) == 25
    assert (out / "campaign_errors.png").stat().st_size > 1000
    for w in (wa, wb):  # --exit-when-done
        assert w.wait(timeout=30) == 0, procs.log(w)


def test_killed_worker_jobs_are_flown_exactly_once(procs, router, tmp_path):
    """Given a campaign with two workers, when one is killed (SIGKILL) while it holds a lease,
    then its jobs are re-issued, the campaign completes and every job has exactly one result."""
    db, out = tmp_path / "c.sqlite", tmp_path / "out"
    coord = run_coordinator(procs, "coord", db, out, "--grid", "paper", "--seeds", "8",
                            "--connect", router, "--name", "kill", "--lease-timeout", "3")
    wa = start_worker(procs, router, "wA", "--batch", "6")
    start_worker(procs, router, "wB", "--exit-when-done")
    wait_for(lambda: scalar(db, "SELECT COUNT(*) FROM results WHERE worker='wA'") >= 1
             and scalar(db, "SELECT COUNT(*) FROM jobs WHERE worker='wA' AND state='leased'") >= 2,
             60.0, "worker A to hold a lease after a first result")
    wa.send_signal(signal.SIGKILL)
    wa.wait(timeout=10)
    killed_with = scalar(db, "SELECT COUNT(*) FROM jobs WHERE worker='wA' AND state='leased'")
    assert coord.wait(timeout=CAMPAIGN_S) == 0, procs.log(coord)
    assert_exactly_once(db, "kill", 48)
    assert scalar(db, "SELECT COUNT(*) FROM jobs WHERE attempts >= 2") >= min(1, killed_with)
    run = summary(out)["run"]
    assert run["reissued"] >= 1 and run["lost"] == 0
    assert "left with" in procs.log(coord) or "silent" in procs.log(coord)


def test_stalled_worker_is_reissued_and_its_late_results_ignored(procs, router, tmp_path):
    """Given a campaign with two workers, when one freezes (SIGSTOP) holding a lease, then its
    lease expires after --lease-timeout and the other worker flies those jobs; when it thaws
    and hands in the same jobs, the duplicates are acknowledged but not counted."""
    db, out = tmp_path / "c.sqlite", tmp_path / "out"
    coord = run_coordinator(procs, "coord", db, out, "--grid", "paper", "--seeds", "10",
                            "--connect", router, "--name", "stall", "--lease-timeout", "2")
    wa = start_worker(procs, router, "wA", "--batch", "8")
    start_worker(procs, router, "wB", "--exit-when-done")
    leased_a = "SELECT COUNT(*) FROM jobs WHERE worker='wA' AND state='leased'"
    wait_for(lambda: scalar(db, leased_a) >= 4
             and scalar(db, "SELECT COUNT(*) FROM results WHERE worker='wB'") >= 1,
             60.0, "worker A to hold a lease while B works")
    wa.send_signal(signal.SIGSTOP)
    try:
        frozen = {r[0] for r in sql(db, "SELECT job_id FROM jobs WHERE worker='wA' AND "
                                        "state='leased'")}
        assert frozen
        # B takes over A's jobs once the lease expires
        wait_for(lambda: scalar(db, "SELECT COUNT(*) FROM jobs WHERE attempts >= 2") >= 1,
                 30.0, "A's lease to be re-issued")
    finally:
        wa.send_signal(signal.SIGCONT)
    assert coord.wait(timeout=CAMPAIGN_S) == 0, procs.log(coord)
    assert_exactly_once(db, "stall", 60)
    run = summary(out)["run"]
    assert run["reissued"] >= 1
    assert run["duplicates_ignored"] >= 1, run
    assert "silent" in procs.log(coord)


def test_restarted_coordinator_resumes_from_the_database(procs, router, tmp_path):
    """Given a campaign whose coordinator is killed part-way, when the same command runs
    again on the same database, then it skips the finished jobs, the workers (still running)
    join it again, and every job ends with exactly one result."""
    db, out = tmp_path / "c.sqlite", tmp_path / "out"
    args = ("--grid", "paper", "--seeds", "10", "--connect", router, "--name", "resume")
    start_worker(procs, router, "wA", "--max-idle", "60")
    start_worker(procs, router, "wB", "--max-idle", "60")
    first = run_coordinator(procs, "coord1", db, out, *args)
    wait_for(lambda: scalar(db, "SELECT COUNT(*) FROM results") >= 15, 90.0, "15 results")
    first.send_signal(signal.SIGKILL)
    first.wait(timeout=10)
    done_before = scalar(db, "SELECT COUNT(*) FROM results")
    assert 15 <= done_before < 60
    second = run_coordinator(procs, "coord2", db, out, *args)
    assert second.wait(timeout=CAMPAIGN_S) == 0, procs.log(second)
    assert_exactly_once(db, "resume", 60)
    run = summary(out)["run"]
    assert run["flights_resumed"] >= done_before
    assert run["flights_new"] + run["flights_resumed"] == 60
    assert f"({run['flights_resumed']} already done)" in procs.log(second)


def test_local_workers_fly_gusts_and_sweeps(procs, tmp_path):
    """Given ``run --workers-local 2`` (the coordinator is the router), when the grid has two
    gust settings and a parameter sweep, then every cell is flown and a gust changes the
    result of the same seed."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    db, out = tmp_path / "c.sqlite", tmp_path / "out"
    coord = run_coordinator(
        procs, "coord", db, out, "--grid", "paper", "--seeds", "2", "--controllers", "rbf",
        "--wind", "strong", "--gust", "none", "--gust",
        "side:peak_m_s=4,direction_to_deg=90,start_s=20,rise_s=0.5,hold_s=2",
        "--sweep", "gain.RBF_LAMBDA=1,4", "--workers-local", "2", "--listen", ep)
    assert coord.wait(timeout=CAMPAIGN_S) == 0, procs.log(coord)
    s = summary(out)
    assert set(s["cells"]) == {"rbf/strong/RBF_LAMBDA=1", "rbf/strong/RBF_LAMBDA=4",
                               "rbf/strong/gust=side/RBF_LAMBDA=1",
                               "rbf/strong/gust=side/RBF_LAMBDA=4"}
    assert_exactly_once(db, scalar(db, "SELECT name FROM campaigns"), 8)
    m = {c: v["metrics"]["mean_abs_err_y_15_35_m"]["mean"] for c, v in s["cells"].items()}
    assert m["rbf/strong/gust=side/RBF_LAMBDA=1"] > m["rbf/strong/RBF_LAMBDA=1"]
    assert "paper" not in s  # no plain-scenario cell: no paper comparison


@pytest.mark.slow
def test_paper_comparison_600_flights_under_two_minutes(procs, tmp_path):
    """Given ``qball-campaign run --grid paper --seeds 100 --workers-local 2`` (600 flights),
    then it finishes in under 2 minutes of wall time and reproduces the paper's ordering
    Rbf < Adp < Bks of the mean position errors in strong wind."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    db, out = tmp_path / "c.sqlite", tmp_path / "out"
    t0 = time.monotonic()
    coord = run_coordinator(procs, "coord", db, out, "--grid", "paper", "--seeds", "100",
                            "--workers-local", "2", "--listen", ep, "--name", "paper")
    assert coord.wait(timeout=CAMPAIGN_S) == 0, procs.log(coord)
    wall_s = time.monotonic() - t0
    assert wall_s < 120.0, f"600 flights took {wall_s:.0f} s"
    assert_exactly_once(db, "paper", 600)
    s = summary(out)
    assert len(s["run"]["by_worker"]) == 2
    for ax in ("x", "y"):
        assert s["paper"]["comparisons"]["strong"]["5_35"][ax]["rbf_lt_adp_lt_bks"] is True
    for c in ("bks", "adp", "rbf"):
        for w in ("weak", "strong"):
            assert s["cells"][f"{c}/{w}"]["n_ok"] == 100
