"""``qball-campaign``: Monte Carlo campaigns of in-process flights, distributed over zenoh.

    qball-campaign run --grid paper --seeds 100 --workers-local 2 --db campaign.sqlite --out DIR
    qball-campaign worker --connect tcp/HOST:7447
    qball-campaign status --db campaign.sqlite
    qball-campaign report --db campaign.sqlite --out DIR

A *grid* (controllers x wind levels x gust settings x seeds x parameter sweeps, see
:func:`load_grid`) expands into *jobs*, one headless flight each
(:func:`gcs_tools.inprocess.fly_paper`). The *coordinator* (``run``) keeps every job and result
in an embedded SQLite database and hands jobs out over zenoh; *workers* on any host joined to
the router fly them and send back the metrics. Then the coordinator writes the statistics
table (mean, std, 95 % CI per cell, and the paper's comparison for the plain scenario), a CSV of
every flight, ``summary.json`` and plots.

Guarantees (each has an integration test):

* **Exactly once.** A job's identity is a hash of everything that defines its flight; results
  are stored under it with ``INSERT OR IGNORE``, and a job turns ``done`` in one conditional
  update, so a duplicate result (a re-issued job whose first worker comes back) is acknowledged
  and ignored: no job is ever counted twice.
* **Nothing lost.** Jobs are *leased* to a worker. A lease ends when the worker is gone (its
  liveliness token disappears: killed, crashed, disconnected), when its heartbeats stop for
  ``lease_timeout_s`` (stalled, frozen, partitioned) or when a job runs longer than
  ``job_timeout_s``; its unfinished jobs go back to the queue. A job lost ``max_attempts``
  times is recorded as ``lost`` rather than retried forever.
* **Resumable.** Re-running the same command on the same database skips every job that has a
  result (a job id found in the results of any campaign in the file is not flown again).
* **Flat memory.** Results stream into SQLite; the coordinator holds only the open leases, a
  worker only the results of its current lease.

Protocol (JSON, ``schema`` in every payload; keys under ``qball/campaign/<name>``):

* ``.../work`` (queryable of the coordinator): a worker's get with
  ``{"schema": "qball.campaign.work/1", "worker", "want", "results": [...]}`` is answered by
  ``{"schema": "qball.campaign.lease/1", "state", "ack": [job ids stored], "lease", "jobs":
  [{"id", "spec"}], "retry_s", "heartbeat_s", "done", "total"}``. Results go with the next
  request and stay in the worker until acknowledged, so a lost reply only costs a resend.
* ``.../heartbeat/<worker>``: ``qball.campaign.heartbeat/1`` every ``heartbeat_s`` (lease, job,
  job_elapsed_s), put with CongestionControl.BLOCK.
* ``.../status``: ``qball.campaign.status/1`` progress, 1 Hz, for monitors.
* liveliness token ``qball/workers/<worker>`` while a worker is up.
"""
from __future__ import annotations

import argparse
import contextlib
import csv
import hashlib
import itertools
import json
import logging
import math
import os
import queue
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

from .bus_common import DEFAULT_ENDPOINT, open_session, parse_endpoint

log = logging.getLogger(__name__)

PROG = "qball-campaign"
SCHEMA_WORK = "qball.campaign.work/1"
SCHEMA_LEASE = "qball.campaign.lease/1"
SCHEMA_HEARTBEAT = "qball.campaign.heartbeat/1"
SCHEMA_STATUS = "qball.campaign.status/1"
DB_SCHEMA_VERSION = "1"
KEY_ROOT = "qball/campaign"
WORKER_TOKENS = "qball/workers"

CONTROLLERS = ("bks", "adp", "rbf")
WINDS = ("none", "weak", "strong")
ESTIMATORS = ("observer", "truth")
GUST_FIELDS = ("start_s", "peak_m_s", "direction_to_deg", "rise_s", "hold_s")
#: Metrics of the cell table (and plots), from :func:`gcs_tools.inprocess.flight_metrics`.
TABLE_METRICS = (("mean_abs_err_x_5_35_m", "mean abs err x [5,35] s, m", 4),
                 ("mean_abs_err_y_5_35_m", "mean abs err y [5,35] s, m", 4),
                 ("mean_abs_err_z_5_35_m", "mean abs err z [5,35] s, m", 4),
                 ("swing_rms_5_35_deg", "RMS swing [5,35] s, deg", 2),
                 ("saturated_fraction", "saturated fraction", 4))
FLIGHT_STATUSES = ("ok", "diverged", "error", "lost")

__all__ = ["CampaignDB", "Coordinator", "CoordinatorSettings", "Grid", "Worker",
           "WorkerSettings", "cell_label", "expand", "fly_job", "job_id", "load_grid", "main",
           "write_report"]


# =============================================================================================
# grid
# =============================================================================================

@dataclass(frozen=True)
class Grid:
    """What a campaign flies: the Cartesian product of every list, times seeds.

    ``gusts``: name -> None (no gust) or a gust table (``start_s``, ``peak_m_s``,
    ``direction_to_deg``, ``rise_s``, ``hold_s``; sim time, m/s, deg toward, s).
    ``sweep``: key -> values; keys ``gain.NAME`` (a controller parameter of
    :mod:`autopilot.control.params`), ``sim.SECTION.FIELD`` (a simulator config field, e.g.
    ``sim.payload.mass_kg``), or ``swing_control`` / ``onset_s`` / ``estimator`` /
    ``duration_s``; every combination of the sweep values is one parameter set.
    """
    controllers: tuple[str, ...] = CONTROLLERS
    wind: tuple[str, ...] = ("weak", "strong")
    seeds: int = 100
    seed_start: int = 0
    gusts: tuple[tuple[str, dict | None], ...] = (("none", None),)
    sweep: tuple[tuple[str, tuple], ...] = ()
    swing_control: bool = True
    onset_s: float = 0.0
    estimator: str = "observer"
    duration_s: float = 35.0

    def to_dict(self) -> dict:
        return {"controllers": list(self.controllers), "wind": list(self.wind),
                "seeds": self.seeds, "seed_start": self.seed_start,
                "gusts": {n: g for n, g in self.gusts},
                "sweep": {k: list(v) for k, v in self.sweep},
                "swing_control": self.swing_control, "onset_s": self.onset_s,
                "estimator": self.estimator, "duration_s": self.duration_s}

    @property
    def n_jobs(self) -> int:
        n = len(self.controllers) * len(self.wind) * len(self.gusts) * self.seeds
        for _, v in self.sweep:
            n *= len(v)
        return n


class GridError(ValueError):
    """A grid that cannot be flown; the message names the entry."""


def _names(value, valid: Sequence[str], what: str) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [v.strip() for v in value.split(",") if v.strip()]
    if not isinstance(value, (list, tuple)) or not value:
        raise GridError(f"{what}: give a non-empty list of {', '.join(valid)}")
    out = []
    for v in value:
        if v not in valid:
            raise GridError(f"{what}: unknown {v!r} (choose from {', '.join(valid)})")
        if v not in out:
            out.append(v)
    return tuple(out)


def _gust(name: str, g) -> dict | None:
    if g is None or g == {} or g == "none":
        return None
    if not isinstance(g, dict):
        raise GridError(f"gusts.{name} must be a table of {', '.join(GUST_FIELDS)}")
    out = {"start_s": 20.0, "peak_m_s": 3.0, "direction_to_deg": 90.0, "rise_s": 0.5,
           "hold_s": 1.0}
    for k, v in g.items():
        if k not in GUST_FIELDS:
            raise GridError(f"gusts.{name}.{k}: unknown (known: {', '.join(GUST_FIELDS)})")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise GridError(f"gusts.{name}.{k} must be a finite number, got {v!r}")
        out[k] = float(v)
    return out


def _sweep_key(key: str) -> str:
    parts = key.split(".")
    if key in ("swing_control", "onset_s", "estimator", "duration_s"):
        return key
    if len(parts) == 2 and parts[0] == "gain" and parts[1]:
        return key
    if len(parts) == 3 and parts[0] == "sim" and all(parts[1:]):
        return key
    raise GridError(f"sweep key {key!r}: use gain.NAME, sim.SECTION.FIELD, swing_control, "
                    f"onset_s, estimator or duration_s")


def grid_from_dict(d: dict) -> Grid:
    """A :class:`Grid` from a parsed TOML/JSON table (keys as :meth:`Grid.to_dict`)."""
    known = set(Grid().to_dict())
    for k in d:
        if k not in known and k != "name":
            raise GridError(f"unknown grid key {k!r} (known: {', '.join(sorted(known))})")
    g = Grid()
    kw: dict = {}
    if "controllers" in d:
        kw["controllers"] = _names(d["controllers"], CONTROLLERS, "controllers")
    if "wind" in d:
        kw["wind"] = _names(d["wind"], WINDS, "wind")
    for k in ("seeds", "seed_start"):
        if k in d:
            v = d[k]
            if isinstance(v, bool) or not isinstance(v, int) or v < (1 if k == "seeds" else 0):
                raise GridError(f"{k} must be an integer >= {1 if k == 'seeds' else 0}, got {v!r}")
            kw[k] = v
    if "gusts" in d:
        gs = d["gusts"]
        if isinstance(gs, list):  # [[gusts]] array of tables with a name each
            gs = {str(x.pop("name", f"g{i}")) if isinstance(x, dict) else f"g{i}": x
                  for i, x in enumerate(gs)}
        if not isinstance(gs, dict) or not gs:
            raise GridError("gusts must be a table of named gust settings (an empty table "
                            "[gusts.none] means no gust)")
        kw["gusts"] = tuple((str(n), _gust(str(n), v)) for n, v in gs.items())
    if "sweep" in d:
        sw = d["sweep"]
        if not isinstance(sw, dict):
            raise GridError("sweep must be a table of key = [values]")
        items = []
        for k, v in sw.items():
            vals = tuple(v) if isinstance(v, (list, tuple)) else (v,)
            if not vals:
                raise GridError(f"sweep.{k}: give at least one value")
            items.append((_sweep_key(k), vals))
        kw["sweep"] = tuple(items)
    if "swing_control" in d:
        if not isinstance(d["swing_control"], bool):
            raise GridError("swing_control must be true or false")
        kw["swing_control"] = d["swing_control"]
    for k in ("onset_s", "duration_s"):
        if k in d:
            v = d[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0 or (k == "duration_s" and v <= 0):
                raise GridError(f"{k} must be a number {'> 0' if k == 'duration_s' else '>= 0'}, "
                                f"got {v!r}")
            kw[k] = float(v)
    if "estimator" in d:
        kw["estimator"] = _names([d["estimator"]], ESTIMATORS, "estimator")[0]
    return Grid(**{**g.__dict__, **kw})


#: Built-in grids: ``paper`` is the paper's comparison (Bks / Adp / RBF-IBKS, weak and strong
#: wind, 100 seeds per cell = 600 flights).
BUILTIN_GRIDS = {"paper": {"controllers": list(CONTROLLERS), "wind": ["weak", "strong"],
                           "seeds": 100}}


def load_grid(spec: str) -> Grid:
    """``paper`` (built in) or a TOML / JSON file::

        controllers = ["bks", "adp", "rbf"]
        wind = ["weak", "strong"]
        seeds = 20
        [gusts.none]
        [gusts.side]
        start_s = 20.0
        peak_m_s = 3.0
        direction_to_deg = 90.0
        [sweep]
        "gain.RBF_LAMBDA" = [1.0, 2.0, 4.0]
        "sim.payload.mass_kg" = [0.2, 0.3]
    """
    if spec in BUILTIN_GRIDS:
        return grid_from_dict(json.loads(json.dumps(BUILTIN_GRIDS[spec])))
    path = Path(spec)
    if not path.is_file():
        raise GridError(f"--grid {spec!r}: neither a built-in grid ({', '.join(BUILTIN_GRIDS)}) "
                        f"nor a file")
    text = path.read_text(encoding="utf-8")
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            import tomllib
            data = tomllib.loads(text)
    except Exception as exc:  # noqa: BLE001 - TOML/JSON syntax error
        raise GridError(f"{path}: {exc}") from None
    if not isinstance(data, dict):
        raise GridError(f"{path}: expected a table at the top level")
    return grid_from_dict(data)


def _canonical(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


def _apply_sweep(spec: dict, key: str, value) -> None:
    parts = key.split(".")
    if parts[0] == "gain":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise GridError(f"sweep {key}: values must be numbers, got {value!r}")
        spec["gains"][parts[1]] = float(value)
    elif parts[0] == "sim":
        spec["sim"].setdefault(parts[1], {})[parts[2]] = value
    elif key == "swing_control":
        if not isinstance(value, bool):
            raise GridError(f"sweep swing_control: values must be true/false, got {value!r}")
        spec[key] = value
    elif key == "estimator":
        spec[key] = _names([value], ESTIMATORS, "sweep estimator")[0]
    else:
        spec[key] = float(value)


def expand(grid: Grid) -> Iterator[dict]:
    """Every job spec of the grid, seed-major (so partial results cover every cell)."""
    keys = [k for k, _ in grid.sweep]
    combos = list(itertools.product(*[v for _, v in grid.sweep])) or [()]
    cells = []
    for c in grid.controllers:
        for w in grid.wind:
            for gname, gust in grid.gusts:
                for combo in combos:
                    spec = {"controller": c, "wind": w, "gust_name": gname, "gust": gust,
                            "swing_control": grid.swing_control, "onset_s": grid.onset_s,
                            "estimator": grid.estimator, "duration_s": grid.duration_s,
                            "gains": {}, "sim": {}}
                    for k, v in zip(keys, combo, strict=True):
                        _apply_sweep(spec, k, v)
                    cells.append(spec)
    for seed in range(grid.seed_start, grid.seed_start + grid.seeds):
        for cell in cells:
            yield {**cell, "seed": seed}


def job_id(spec: dict) -> str:
    """Identity of a flight: a hash of everything that defines it (not of its labels)."""
    ident = {k: v for k, v in spec.items() if k != "gust_name"}
    return hashlib.sha256(_canonical(ident).encode()).hexdigest()[:24]


def cell_of(spec: dict) -> dict:
    return {k: v for k, v in spec.items() if k != "seed"}


def cell_label(spec: dict) -> str:
    """``rbf/strong``, plus ``gust=NAME`` and every non-default setting: a cell's name."""
    parts = [spec["controller"], spec["wind"]]
    if spec.get("gust_name", "none") != "none":
        parts.append(f"gust={spec['gust_name']}")
    if not spec.get("swing_control", True):
        parts.append("noswing")
    for k, d in (("onset_s", 0.0), ("estimator", "observer"), ("duration_s", 35.0)):
        if spec.get(k, d) != d:
            parts.append(f"{k}={spec[k]:g}" if isinstance(spec[k], float) else f"{k}={spec[k]}")
    for k, v in sorted(spec.get("gains", {}).items()):
        parts.append(f"{k}={v:g}")
    for sec, vals in sorted(spec.get("sim", {}).items()):
        for k, v in sorted(vals.items()):
            parts.append(f"{sec}.{k}={v:g}" if isinstance(v, (int, float)) else f"{sec}.{k}={v}")
    return "/".join(parts)


def is_plain(spec: dict) -> bool:
    """The paper's scenario (no gust, no parameter change): the paper comparison applies."""
    return (spec.get("gust") is None and not spec.get("gains") and not spec.get("sim")
            and spec.get("onset_s", 0.0) == 0.0 and spec.get("duration_s", 35.0) == 35.0)


def validate_grid(grid: Grid) -> None:
    """Build every cell's gains and simulator config once: GridError names a bad entry."""
    from autopilot.control.params import variant_gains
    from gcs_tools import inprocess
    from sitl.params import ConfigError

    seen = set()
    n_cells = grid.n_jobs // grid.seeds  # expand() is seed-major: the first seed has every cell
    for spec in itertools.islice(expand(grid), n_cells):
        key = _canonical(cell_of(spec))
        if key in seen:
            continue
        seen.add(key)
        try:
            variant_gains(spec["controller"], **spec["gains"])
        except (KeyError, ValueError) as exc:
            raise GridError(f"cell {cell_label(spec)}: {exc}") from None
        try:
            inprocess.paper_config(spec["wind"], 0, **_sim_overrides(spec))
        except (ConfigError, ValueError, TypeError) as exc:
            raise GridError(f"cell {cell_label(spec)}: {exc}") from None


def _sim_overrides(spec: dict) -> dict:
    sim = {sec: dict(vals) for sec, vals in spec.get("sim", {}).items()}
    if spec.get("gust") is not None:
        sim.setdefault("wind", {})["gusts"] = [dict(spec["gust"])]
    return sim


# =============================================================================================
# one flight (worker side)
# =============================================================================================

def fly_job(spec: dict) -> dict:
    """Fly one job headless and in-process; returns ``{"status", "error", "metrics",
    "wall_s"}`` (status ok / diverged / error; an exception becomes status error)."""
    from gcs_tools.inprocess import fly_paper

    t0 = time.perf_counter()
    try:
        flight = fly_paper(spec["controller"], spec["wind"], int(spec["seed"]),
                           onset_s=float(spec.get("onset_s", 0.0)),
                           swing_control=bool(spec.get("swing_control", True)),
                           estimator=spec.get("estimator", "observer"),
                           duration_s=float(spec.get("duration_s", 35.0)),
                           sim_overrides=_sim_overrides(spec) or None,
                           gain_overrides=dict(spec.get("gains", {})) or None)
        metrics = dict(flight.metrics)
        diverged = bool(metrics.pop("diverged", False))
        out = {"status": "diverged" if diverged else "ok", "error": flight.log.error or "",
               "metrics": metrics}
        del flight
    except Exception as exc:  # noqa: BLE001 - a bad job must not kill the worker
        out = {"status": "error", "error": f"{type(exc).__name__}: {exc}", "metrics": {}}
    out["wall_s"] = time.perf_counter() - t0
    return out


# =============================================================================================
# database
# =============================================================================================

class CampaignDB:
    """The coordinator's SQLite store (one coordinator per file: a lock file enforces it).

    Tables: ``campaigns(name, grid, n_jobs, created, updated)``; ``jobs(campaign, job_id, seq,
    cell, spec, state pending|leased|done, attempts, lease, worker)``; ``results(job_id,
    status, error, metrics JSON, worker, wall_s, recorded)``. WAL journal: readers (``status``,
    tests) never block the coordinator.
    """

    def __init__(self, path: str | Path, *, lock: bool = True):
        self.path = Path(path)
        self._lock_fd = None
        if lock:
            self._take_lock()
        self.con = sqlite3.connect(str(self.path), timeout=30.0, isolation_level=None)
        self.con.execute("PRAGMA journal_mode=WAL")
        self.con.execute("PRAGMA synchronous=NORMAL")
        self.con.executescript("""
            CREATE TABLE IF NOT EXISTS meta(key TEXT PRIMARY KEY, value TEXT);
            CREATE TABLE IF NOT EXISTS campaigns(name TEXT PRIMARY KEY, grid TEXT NOT NULL,
                n_jobs INTEGER NOT NULL, created REAL, updated REAL);
            CREATE TABLE IF NOT EXISTS jobs(campaign TEXT NOT NULL, job_id TEXT NOT NULL,
                seq INTEGER NOT NULL, cell TEXT NOT NULL, spec TEXT NOT NULL,
                state TEXT NOT NULL DEFAULT 'pending', attempts INTEGER NOT NULL DEFAULT 0,
                lease TEXT, worker TEXT, PRIMARY KEY(campaign, job_id));
            CREATE INDEX IF NOT EXISTS jobs_state ON jobs(campaign, state, seq);
            CREATE INDEX IF NOT EXISTS jobs_id ON jobs(job_id);
            CREATE TABLE IF NOT EXISTS results(job_id TEXT PRIMARY KEY, status TEXT NOT NULL,
                error TEXT, metrics TEXT NOT NULL, worker TEXT, wall_s REAL, recorded REAL);
        """)
        row = self.con.execute("SELECT value FROM meta WHERE key='schema'").fetchone()
        if row is None:
            self.con.execute("INSERT INTO meta VALUES('schema', ?)", (DB_SCHEMA_VERSION,))
        elif row[0] != DB_SCHEMA_VERSION:
            raise RuntimeError(f"{self.path}: database schema {row[0]}, this version reads "
                               f"{DB_SCHEMA_VERSION}")

    def _take_lock(self) -> None:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX: no lock
            return
        fd = os.open(str(self.path) + ".lock", os.O_CREAT | os.O_RDWR, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise RuntimeError(f"{self.path} is in use by another coordinator (one per "
                               f"database)") from None
        self._lock_fd = fd

    def close(self) -> None:
        self.con.close()
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    @contextlib.contextmanager
    def tx(self):
        self.con.execute("BEGIN IMMEDIATE")
        try:
            yield self.con
        except BaseException:
            self.con.execute("ROLLBACK")
            raise
        self.con.execute("COMMIT")

    # --- campaign set-up ----------------------------------------------------------------------
    def register(self, name: str, grid: Grid) -> dict:
        """Create the campaign (or find it again: resume) and its jobs; leases of an earlier
        coordinator are void. Returns counts."""
        gtext = _canonical(grid.to_dict())
        now = time.time()
        with self.tx() as c:
            row = c.execute("SELECT grid FROM campaigns WHERE name=?", (name,)).fetchone()
            if row is not None and row[0] != gtext:
                raise GridError(f"campaign {name!r} in {self.path} has another grid; use "
                                f"another --name (or --db)")
            if row is None:
                c.execute("INSERT INTO campaigns VALUES(?,?,?,?,?)", (name, gtext, 0, now, now))

                def rows():
                    for seq, spec in enumerate(expand(grid)):
                        yield (name, job_id(spec), seq, _canonical(cell_of(spec)), _canonical(spec))
                c.executemany("INSERT OR IGNORE INTO jobs(campaign, job_id, seq, cell, spec) "
                              "VALUES(?,?,?,?,?)", rows())
                n = c.execute("SELECT COUNT(*) FROM jobs WHERE campaign=?", (name,)).fetchone()[0]
                c.execute("UPDATE campaigns SET n_jobs=? WHERE name=?", (n, name))
            c.execute("UPDATE jobs SET state='pending', lease=NULL, worker=NULL "
                      "WHERE campaign=? AND state='leased'", (name,))
            c.execute("UPDATE jobs SET state='done' WHERE campaign=? AND state!='done' AND "
                      "job_id IN (SELECT job_id FROM results)", (name,))
            c.execute("UPDATE campaigns SET updated=? WHERE name=?", (now, name))
        return self.counts(name)

    def counts(self, name: str) -> dict:
        out = {"pending": 0, "leased": 0, "done": 0}
        for state, n in self.con.execute("SELECT state, COUNT(*) FROM jobs WHERE campaign=? "
                                         "GROUP BY state", (name,)):
            out[state] = n
        out["total"] = sum(out.values())
        return out

    def campaigns(self) -> list[str]:
        return [r[0] for r in self.con.execute("SELECT name FROM campaigns ORDER BY created")]

    # --- leases ---------------------------------------------------------------------------------
    def lease(self, name: str, lease_id: str, worker: str, n: int) -> list[tuple[str, str]]:
        with self.tx() as c:
            rows = c.execute("SELECT job_id, spec FROM jobs WHERE campaign=? AND state='pending' "
                             "ORDER BY seq LIMIT ?", (name, n)).fetchall()
            c.executemany("UPDATE jobs SET state='leased', lease=?, worker=?, "
                          "attempts=attempts+1 WHERE campaign=? AND job_id=?",
                          [(lease_id, worker, name, j) for j, _ in rows])
        return rows

    def release(self, name: str, lease_id: str, max_attempts: int) -> tuple[int, int]:
        """End a lease: its unfinished jobs back to pending, or recorded ``lost`` after
        ``max_attempts`` leases. Returns (re-queued, lost)."""
        with self.tx() as c:
            rows = c.execute("SELECT job_id, attempts FROM jobs WHERE campaign=? AND lease=? "
                             "AND state='leased'", (name, lease_id)).fetchall()
            lost = [j for j, a in rows if a >= max_attempts]
            again = [j for j, a in rows if a < max_attempts]
            c.executemany("UPDATE jobs SET state='pending', lease=NULL, worker=NULL "
                          "WHERE campaign=? AND job_id=?", [(name, j) for j in again])
            now = time.time()
            for j in lost:
                c.execute("INSERT OR IGNORE INTO results VALUES(?,?,?,?,?,?,?)",
                          (j, "lost", f"lease lost {max_attempts} times (a worker died or "
                              f"stalled on this job each time)", "{}", None, None, now))
                c.execute("UPDATE jobs SET state='done' WHERE job_id=?", (j,))
        return len(again), len(lost)

    def record(self, name: str, worker: str, results: list[dict]) -> tuple[list[str], int]:
        """Store results (idempotent). Returns (job ids acknowledged, jobs of ``name`` newly
        done). A result for a job that already has one is acknowledged and ignored."""
        acked = []
        newly = 0
        now = time.time()
        with self.tx() as c:
            for r in results:
                jid = r.get("id")
                status = r.get("status")
                if not isinstance(jid, str) or status not in ("ok", "diverged", "error"):
                    continue  # malformed (or a status only the coordinator may give): not acked
                metrics = r.get("metrics") if isinstance(r.get("metrics"), dict) else {}
                c.execute("INSERT OR IGNORE INTO results VALUES(?,?,?,?,?,?,?)",
                          (jid, status, str(r.get("error") or ""), json.dumps(metrics), worker,
                           float(r.get("wall_s") or 0.0), now))
                cur = c.execute("UPDATE jobs SET state='done', lease=NULL WHERE job_id=? AND "
                                "state!='done' AND campaign=?", (jid, name))
                newly += cur.rowcount
                c.execute("UPDATE jobs SET state='done', lease=NULL WHERE job_id=? AND "
                          "state!='done'", (jid,))
                acked.append(jid)
        return acked, newly

    def job_counts_by_worker(self, name: str) -> dict:
        return dict(self.con.execute(
            "SELECT r.worker, COUNT(*) FROM jobs j JOIN results r USING(job_id) "
            "WHERE j.campaign=? GROUP BY r.worker", (name,)).fetchall())

    def iter_results(self, name: str, plain_only: bool = False):
        """(spec dict, status, error, metrics dict, worker, wall_s) of every finished job of
        the campaign, ordered by cell then seed (a cursor: nothing is held in memory)."""
        cur = self.con.execute(
            "SELECT j.spec, r.status, r.error, r.metrics, r.worker, r.wall_s FROM jobs j "
            "JOIN results r USING(job_id) WHERE j.campaign=? ORDER BY j.cell, j.seq", (name,))
        for spec, status, error, metrics, worker, wall in cur:
            s = json.loads(spec)
            if plain_only and not is_plain(s):
                continue
            yield s, status, error, json.loads(metrics), worker, wall


# =============================================================================================
# coordinator
# =============================================================================================

@dataclass(frozen=True)
class CoordinatorSettings:
    lease_timeout_s: float = 10.0  # wall s without heartbeat before a lease is re-issued
    job_timeout_s: float = 300.0  # wall s one job may run before its lease is re-issued
    heartbeat_s: float = 1.0  # what workers are told to use
    max_attempts: int = 5  # leases per job before it is recorded as lost
    max_batch: int = 64  # jobs per lease at most
    retry_s: float = 0.2  # what idle workers are told to wait
    status_s: float = 1.0  # progress messages on .../status

    def validate(self) -> None:
        for k in ("lease_timeout_s", "job_timeout_s", "heartbeat_s", "retry_s", "status_s"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be > 0, got {v!r}")
        if self.heartbeat_s * 2 > self.lease_timeout_s:
            raise ValueError(f"lease_timeout_s ({self.lease_timeout_s}) must be at least twice "
                             f"heartbeat_s ({self.heartbeat_s})")
        if self.max_attempts < 1 or self.max_batch < 1:
            raise ValueError("max_attempts and max_batch must be >= 1")


@dataclass
class Lease:
    lease_id: str
    worker: str
    jobs: set[str]
    expiry: float
    started: float


@dataclass
class WorkerInfo:
    last_seen: float
    alive: bool = True
    host: str = ""


class Coordinator:
    """Serves one campaign of a :class:`CampaignDB` over a zenoh session (single-threaded:
    zenoh callbacks only queue what arrives; this object's :meth:`step` does the rest)."""

    def __init__(self, db: CampaignDB, name: str, session,
                 settings: CoordinatorSettings | None = None):
        import zenoh

        self.db = db
        self.name = name
        self.session = session
        self.settings = settings or CoordinatorSettings()
        self.settings.validate()
        self.inbox: queue.Queue = queue.Queue()
        self.leases: dict[str, Lease] = {}
        self.workers: dict[str, WorkerInfo] = {}
        self.told_finished: set[str] = set()
        c = db.counts(name)
        self.total = c["total"]
        self.done = c["done"]
        self.done_at_start = self.done
        self.leased = 0
        self.reissued = 0
        self.duplicates = 0
        self.lost = 0
        self.first_result_wall: float | None = None
        self.last_result_wall: float | None = None
        self.t0 = time.monotonic()
        self._next_house = 0.0
        self._next_status = 0.0
        prefix = f"{KEY_ROOT}/{name}"
        self.work_key = f"{prefix}/work"
        block = zenoh.CongestionControl.BLOCK
        self._status_pub = session.declare_publisher(
            f"{prefix}/status", congestion_control=block, reliability=zenoh.Reliability.RELIABLE,
            encoding=zenoh.Encoding.APPLICATION_JSON)
        self._decls = [
            session.declare_queryable(self.work_key, lambda q: self.inbox.put(("work", q))),
            session.declare_subscriber(f"{prefix}/heartbeat/*",
                                       lambda s: self.inbox.put(("hb", s.payload.to_bytes()))),
            session.liveliness().declare_subscriber(
                f"{WORKER_TOKENS}/*", lambda s: self.inbox.put(
                    ("live", str(s.key_expr).rsplit("/", 1)[-1], s.kind == zenoh.SampleKind.PUT)),
                history=True),
            self._status_pub,
        ]

    def close(self) -> None:
        for d in self._decls:
            with contextlib.suppress(Exception):
                d.undeclare()
        self._decls = []

    @property
    def finished(self) -> bool:
        return self.done >= self.total

    @property
    def active_workers(self) -> int:
        now = time.monotonic()
        return sum(1 for w in self.workers.values()
                   if w.alive and now - w.last_seen < self.settings.lease_timeout_s)

    def step(self, timeout_s: float) -> int:
        """Handle what arrived (waiting at most ``timeout_s``) and do the housekeeping.
        Returns the number of results newly recorded."""
        before = self.done
        try:
            item = self.inbox.get(timeout=timeout_s)
        except queue.Empty:
            item = None
        n = 0
        while item is not None and n < 200:
            self._handle(item)
            n += 1
            try:
                item = self.inbox.get_nowait()
            except queue.Empty:
                item = None
        now = time.monotonic()
        if now >= self._next_house:
            self._next_house = now + 0.2
            self._expire(now)
        if now >= self._next_status:
            self._next_status = now + self.settings.status_s
            self.publish_status()
        return self.done - before

    def _handle(self, item) -> None:
        kind = item[0]
        if kind == "work":
            query = item[1]
            try:
                reply = self._on_work(query)
                query.reply(self.work_key, json.dumps(reply).encode())
            except Exception as exc:  # noqa: BLE001 - a bad request must not stop the campaign
                log.warning("work request rejected: %s", exc)
                with contextlib.suppress(Exception):
                    query.reply_err(json.dumps({"error": str(exc)}).encode())
            finally:
                query.drop()
        elif kind == "hb":
            self._on_heartbeat(item[1])
        elif kind == "live":
            wid, alive = item[1], item[2]
            info = self.workers.setdefault(wid, WorkerInfo(time.monotonic()))
            info.alive = alive
            info.last_seen = time.monotonic()
            if not alive:
                for lease in [x for x in self.leases.values() if x.worker == wid]:
                    log.warning("worker %s left with %d job(s) leased: re-issuing them", wid,
                                len(lease.jobs))
                    self._end_lease(lease)

    def _on_work(self, query) -> dict:
        payload = query.payload.to_bytes() if query.payload is not None else b"{}"
        req = json.loads(payload)
        if not isinstance(req, dict) or req.get("schema") != SCHEMA_WORK:
            raise ValueError(f"expected schema {SCHEMA_WORK}")
        wid = str(req.get("worker", ""))[:128]
        if not wid:
            raise ValueError("worker id missing")
        now = time.monotonic()
        info = self.workers.setdefault(wid, WorkerInfo(now))
        info.last_seen = now
        info.alive = True
        info.host = str(req.get("host", ""))[:128]
        results = req.get("results") or []
        acked: list[str] = []
        if results:
            acked, newly = self.db.record(self.name, wid, results)
            self.duplicates += len(acked) - newly
            self.done += newly
            if newly:
                self.first_result_wall = self.first_result_wall or now
                self.last_result_wall = now
            for lease in list(self.leases.values()):
                lease.jobs.difference_update(acked)
                if lease.worker == wid:
                    lease.expiry = now + self.settings.lease_timeout_s
                if not lease.jobs:
                    del self.leases[lease.lease_id]
            self.leased = sum(len(x.jobs) for x in self.leases.values())
        want = max(0, min(int(req.get("want", 0)), self.settings.max_batch))
        if self.finished:
            self.told_finished.add(wid)
        reply = {"schema": SCHEMA_LEASE, "campaign": self.name, "ack": acked, "lease": None,
                 "jobs": [], "retry_s": self.settings.retry_s,
                 "heartbeat_s": self.settings.heartbeat_s, "done": self.done, "total": self.total,
                 "state": "finished" if self.finished else "running"}
        if want and not self.finished:
            pending = self.total - self.done - self.leased
            # small leases near the end so that the tail is shared by every worker
            fair = max(1, math.ceil(pending / (2 * max(1, self.active_workers))))
            n = min(want, fair)
            lease_id = uuid.uuid4().hex[:16]
            rows = self.db.lease(self.name, lease_id, wid, n) if pending > 0 else []
            if rows:
                self.leases[lease_id] = Lease(lease_id, wid, {j for j, _ in rows},
                                              now + self.settings.lease_timeout_s, now)
                self.leased += len(rows)
                reply["lease"] = lease_id
                reply["jobs"] = [{"id": j, "spec": json.loads(s)} for j, s in rows]
            else:
                reply["state"] = "waiting"  # everything left is leased: ask again soon
        return reply

    def _on_heartbeat(self, payload: bytes) -> None:
        try:
            hb = json.loads(payload)
        except (json.JSONDecodeError, UnicodeDecodeError):
            return
        if not isinstance(hb, dict) or hb.get("schema") != SCHEMA_HEARTBEAT:
            return
        wid = str(hb.get("worker", ""))
        now = time.monotonic()
        info = self.workers.setdefault(wid, WorkerInfo(now))
        info.last_seen = now
        info.alive = True
        elapsed = hb.get("job_elapsed_s")
        stuck = isinstance(elapsed, (int, float)) and elapsed > self.settings.job_timeout_s
        for lease in self.leases.values():
            if lease.worker == wid and not stuck:
                lease.expiry = now + self.settings.lease_timeout_s

    def _expire(self, now: float) -> None:
        for lease in [x for x in self.leases.values() if now >= x.expiry]:
            log.warning("worker %s silent for %.1f s with %d job(s) leased: re-issuing them",
                        lease.worker, self.settings.lease_timeout_s, len(lease.jobs))
            self._end_lease(lease)

    def _end_lease(self, lease: Lease) -> None:
        self.leases.pop(lease.lease_id, None)
        again, lost = self.db.release(self.name, lease.lease_id, self.settings.max_attempts)
        self.reissued += again
        self.lost += lost
        self.done += lost
        self.leased = sum(len(x.jobs) for x in self.leases.values())

    def untold_workers(self) -> list[str]:
        """Workers seen recently (and alive) that have not been told the campaign is over."""
        now = time.monotonic()
        return [w for w, info in self.workers.items()
                if info.alive and now - info.last_seen < self.settings.lease_timeout_s
                and w not in self.told_finished]

    def flights_per_min(self) -> float | None:
        if self.first_result_wall is None or self.last_result_wall is None:
            return None
        span = self.last_result_wall - self.first_result_wall
        n = self.done - self.done_at_start
        return 60.0 * n / span if span > 0 and n > 1 else None

    def publish_status(self, state: str | None = None) -> None:
        msg = {"schema": SCHEMA_STATUS, "campaign": self.name,
               "state": state or ("finished" if self.finished else "running"),
               "done": self.done, "total": self.total, "leased": self.leased,
               "workers": self.active_workers, "reissued": self.reissued,
               "duplicates": self.duplicates, "flights_per_min": self.flights_per_min(),
               "elapsed_s": time.monotonic() - self.t0}
        with contextlib.suppress(Exception):
            self._status_pub.put(json.dumps(msg).encode())


# =============================================================================================
# worker
# =============================================================================================

@dataclass(frozen=True)
class WorkerSettings:
    name: str | None = None  # worker id (default host-pid-random)
    campaign: str | None = None  # only this campaign (default: whichever runs)
    batch: int = 0  # jobs per lease; 0 = about target_lease_s of work
    target_lease_s: float = 2.0
    exit_when_done: bool = False  # exit when the campaign it worked on is finished
    max_idle_s: float | None = None  # exit after this long without work
    max_jobs: int | None = None  # exit after this many flights
    request_timeout_s: float = 10.0
    parent_pid: int | None = None  # exit when this process is gone


class Worker:
    """Takes jobs from whichever coordinator answers, flies them, returns the metrics."""

    def __init__(self, session, settings: WorkerSettings | None = None):
        self.session = session
        self.settings = settings or WorkerSettings()
        s = self.settings
        wid = s.name or f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:4]}"
        self.wid = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in wid)[:96]
        self.outbox: list[dict] = []
        self.flown = 0
        self.campaign: str | None = s.campaign
        self._stop = threading.Event()
        self._hb_lock = threading.Lock()
        self._lease: str | None = None
        self._job: str | None = None
        self._job_t0: float | None = None
        self._heartbeat_s = 1.0
        self._mean_wall_s = 0.15
        self._worked_on: set[str] = set()

    def stop(self) -> None:
        self._stop.set()

    def _heartbeats(self) -> None:
        import zenoh

        while not self._stop.wait(self._heartbeat_s):
            with self._hb_lock:
                camp, lease, job, t0 = self.campaign, self._lease, self._job, self._job_t0
            if camp is None:
                continue
            msg = {"schema": SCHEMA_HEARTBEAT, "worker": self.wid, "campaign": camp,
                   "lease": lease, "job": job,
                   "job_elapsed_s": None if t0 is None else time.monotonic() - t0,
                   "flown": self.flown}
            with contextlib.suppress(Exception):
                self.session.put(f"{KEY_ROOT}/{camp}/heartbeat/{self.wid}",
                                 json.dumps(msg).encode(),
                                 congestion_control=zenoh.CongestionControl.BLOCK)

    def _request(self, key: str, want: int, consolidate: bool = True) -> list[dict]:
        import zenoh

        camp = key.split("/")[2]
        body = {"schema": SCHEMA_WORK, "worker": self.wid, "host": socket.gethostname(),
                "want": want, "results": [r for r in self.outbox if r["campaign"] == camp]}
        replies = []
        kw = {} if consolidate else {"consolidation": zenoh.ConsolidationMode.NONE}
        try:
            for r in self.session.get(key, payload=json.dumps(body).encode(),
                                      timeout=self.settings.request_timeout_s,
                                      congestion_control=zenoh.CongestionControl.BLOCK, **kw):
                if r.ok is None:
                    continue
                try:
                    msg = json.loads(r.ok.payload.to_bytes())
                except (json.JSONDecodeError, UnicodeDecodeError):
                    continue
                if isinstance(msg, dict) and msg.get("schema") == SCHEMA_LEASE:
                    replies.append(msg)
        except Exception as exc:  # noqa: BLE001 - zenoh error: treat as no answer
            log.debug("work request failed: %s", exc)
        return replies

    def _discover(self) -> str | None:
        key = f"{KEY_ROOT}/{self.settings.campaign or '*'}/work"
        replies = self._request(key, 0, consolidate=False)  # "*": carries no results
        live = sorted(r["campaign"] for r in replies if r.get("state") != "finished")
        if not live:
            if any(r.get("campaign") in self._worked_on for r in replies):
                self._campaign_finished = True
            return None
        return live[0]

    def _want(self) -> int:
        if self.settings.batch:
            return self.settings.batch
        return max(1, min(64, round(self.settings.target_lease_s / max(1e-3, self._mean_wall_s))))

    def run(self) -> int:
        """Until stopped, ``max_jobs``, ``max_idle_s`` or (``exit_when_done``) the end of the
        campaign. Returns an exit code (0)."""
        s = self.settings
        token = self.session.liveliness().declare_token(f"{WORKER_TOKENS}/{self.wid}")
        hb = threading.Thread(target=self._heartbeats, name="campaign-heartbeat", daemon=True)
        hb.start()
        idle_since = time.monotonic()
        backoff = 0.2
        self._campaign_finished = False
        log.info("worker %s up", self.wid)
        try:
            while not self._stop.is_set():
                if s.parent_pid is not None and not _parent_alive(s.parent_pid):
                    log.warning("coordinator process %d is gone: stopping", s.parent_pid)
                    break
                if s.max_jobs is not None and self.flown >= s.max_jobs and not self.outbox:
                    break
                if self.campaign is None:
                    self.campaign = self._discover()
                    if self.campaign is None:
                        if s.exit_when_done and self._campaign_finished:
                            break
                        idle = time.monotonic() - idle_since
                        if s.max_idle_s is not None and idle > s.max_idle_s:
                            log.info("no work for %.0f s: stopping", s.max_idle_s)
                            break
                        self._stop.wait(backoff)
                        backoff = min(2.0, backoff * 1.5)
                        continue
                    stale = [r for r in self.outbox if r["campaign"] != self.campaign]
                    if stale:  # their coordinator is gone; it re-issues them if it returns
                        log.warning("dropping %d result(s) of campaign %s", len(stale),
                                    stale[0]["campaign"])
                        self.outbox = [r for r in self.outbox if r["campaign"] == self.campaign]
                    log.info("joined campaign %s", self.campaign)
                want = 0 if (s.max_jobs is not None and self.flown >= s.max_jobs) else self._want()
                replies = self._request(f"{KEY_ROOT}/{self.campaign}/work", want)
                if not replies:  # the coordinator is gone (or restarting): keep the results
                    log.info("campaign %s does not answer", self.campaign)
                    self.campaign = s.campaign
                    self._stop.wait(backoff)
                    backoff = min(2.0, backoff * 1.5)
                    continue
                rep = replies[0]
                backoff = 0.2
                acked = set(rep.get("ack") or ())
                self.outbox = [r for r in self.outbox if r["id"] not in acked]
                self._heartbeat_s = float(rep.get("heartbeat_s") or 1.0)
                jobs = rep.get("jobs") or []
                if not jobs:
                    if rep.get("state") == "finished":
                        self._worked_on.add(rep["campaign"])
                        if not self.outbox:
                            log.info("campaign %s finished", rep["campaign"])
                            if s.exit_when_done:
                                break
                            self.campaign = s.campaign
                            self._campaign_finished = True
                    if s.max_idle_s is not None and time.monotonic() - idle_since > s.max_idle_s:
                        break
                    self._stop.wait(float(rep.get("retry_s") or 0.2))
                    continue
                self._worked_on.add(rep["campaign"])
                self._fly(rep["lease"], jobs)
                idle_since = time.monotonic()
            if self.outbox and self.campaign:  # hand in what is finished (best effort)
                self._request(f"{KEY_ROOT}/{self.campaign}/work", 0)
        finally:
            self._stop.set()
            hb.join(2.0)
            with contextlib.suppress(Exception):
                token.undeclare()
        log.info("worker %s: %d flight(s)", self.wid, self.flown)
        return 0

    def _fly(self, lease: str, jobs: list[dict]) -> None:
        for job in jobs:
            if self._stop.is_set():
                break
            with self._hb_lock:
                self._lease, self._job, self._job_t0 = lease, job["id"], time.monotonic()
            res = fly_job(job["spec"])
            with self._hb_lock:
                self._job = self._job_t0 = None
            res["id"] = job["id"]
            res["lease"] = lease
            res["campaign"] = self.campaign
            self.outbox.append(res)
            self.flown += 1
            self._mean_wall_s = 0.8 * self._mean_wall_s + 0.2 * res["wall_s"]
        with self._hb_lock:
            self._lease = None


def _parent_alive(pid: int) -> bool:
    """True while ``pid`` is still this process's parent (a worker started by a coordinator
    stops when the coordinator is gone, whichever way it went)."""
    return os.getppid() == pid


def warm_up() -> float:
    """Load (or compile) the flight kernels with a short flight; returns the wall time."""
    from gcs_tools.inprocess import fly_paper

    t0 = time.perf_counter()
    fly_paper("rbf", "weak", 0, duration_s=0.2)
    return time.perf_counter() - t0


# =============================================================================================
# report
# =============================================================================================

def _cell_stats(values: dict[str, list[float]]) -> dict:
    from gcs_tools.experiment import stats

    return {m: stats(v) for m, v in values.items()}


def _fmt_stat(st: dict | None, digits: int) -> str:
    if not st or st.get("mean") is None:
        return "–"
    if st.get("std") is None:
        return f"{st['mean']:.{digits}f}"
    return (f"{st['mean']:.{digits}f} ± {st['std']:.{digits}f} "
            f"[{st['ci95_low']:.{digits}f}, {st['ci95_high']:.{digits}f}]")


def write_report(db: CampaignDB, name: str, out_dir: Path, *, plots: bool = True,
                 run_info: dict | None = None) -> tuple[str, dict]:
    """results.csv, summary.json, table.md (+ plots) from the database, streaming the rows.
    Returns (table markdown, summary)."""
    from gcs_tools.experiment import markdown_table, summarise, write_json

    out_dir.mkdir(parents=True, exist_ok=True)
    grid = json.loads(db.con.execute("SELECT grid FROM campaigns WHERE name=?",
                                     (name,)).fetchone()[0])
    counts = db.counts(name)
    metric_names: list[str] = []
    for (m,) in db.con.execute("SELECT r.metrics FROM jobs j JOIN results r USING(job_id) "
                               "WHERE j.campaign=? AND r.status IN ('ok', 'diverged') LIMIT 1",
                               (name,)):
        metric_names = list(json.loads(m))
    cells: dict[str, dict] = {}
    status_counts = dict.fromkeys(FLIGHT_STATUSES, 0)
    plain_rows: list[dict] = []
    plain_metrics = [m for m in metric_names if m.startswith(("mean_abs_err_", "swing_",
                                                              "saturated"))]
    cols = ["cell", "controller", "wind", "gust", "seed", "status", "error", "worker", "wall_s"]
    cur_label, cur_spec, cur_vals, cur_n = None, None, None, None

    def close_cell():
        if cur_label is not None:
            cells[cur_label] = {"spec": cell_of(cur_spec), "n_flights": sum(cur_n.values()),
                                **{f"n_{k}": v for k, v in cur_n.items()},
                                "metrics": _cell_stats(cur_vals)}

    with open(out_dir / "results.csv", "w", encoding="utf-8", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(cols + metric_names)
        for spec, status, error, metrics, worker, wall in db.iter_results(name):
            label = cell_label(spec)
            if label != cur_label:
                close_cell()
                cur_label, cur_spec = label, spec
                cur_vals = {m: [] for m in metric_names}
                cur_n = dict.fromkeys(FLIGHT_STATUSES, 0)
            cur_n[status] = cur_n.get(status, 0) + 1
            status_counts[status] = status_counts.get(status, 0) + 1
            if status == "ok":
                for m in metric_names:
                    v = metrics.get(m)
                    if isinstance(v, (int, float)):
                        cur_vals[m].append(float(v))
            w.writerow([label, spec["controller"], spec["wind"], spec.get("gust_name", "none"),
                        spec["seed"], status, error, worker,
                        "" if wall is None else f"{wall:.4f}"]
                       + [metrics.get(m, "") for m in metric_names])
            if is_plain(spec) and status in ("ok", "diverged"):
                row = {"controller": spec["controller"], "wind": spec["wind"],
                       "seed": spec["seed"], "swing_control": spec["swing_control"],
                       "onset_s": spec["onset_s"], "estimator": spec["estimator"],
                       "diverged": status == "diverged", "error": error or ""}
                row.update({m: metrics[m] for m in plain_metrics if m in metrics})
                plain_rows.append(row)
        close_cell()

    lines = [f"# Campaign {name}", ""]
    lines.append(f"{counts['done']} of {counts['total']} flights finished "
                 f"({status_counts['ok']} ok, {status_counts['diverged']} diverged, "
                 f"{status_counts['error']} errors, {status_counts['lost']} lost); "
                 f"{len(cells)} cell(s). Cells: mean ± sample std [95 % CI of the mean, "
                 f"Student t] over the seeds, flights that finished without diverging.")
    lines.append("")
    lines.append("| cell | flights | diverged | errors | "
                 + " | ".join(lbl for _, lbl, _ in TABLE_METRICS) + " |")
    lines.append("|---|---|---|---|" + "---|" * len(TABLE_METRICS))
    for label, c in cells.items():
        lines.append(f"| {label} | {c['n_flights']} | {c['n_diverged']} | "
                     f"{c['n_error'] + c['n_lost']} | "
                     + " | ".join(_fmt_stat(c["metrics"].get(m), d) for m, _, d in TABLE_METRICS)
                     + " |")
    lines.append("")
    summary: dict = {"campaign": name, "grid": grid, "counts": counts,
                     "statuses": status_counts, "cells": cells}
    if plain_rows:
        paper = summarise(plain_rows)
        paper["run"] = {"seeds": grid.get("seeds"), "onset": "paper", "onset_s": 0.0,
                        "estimator": grid.get("estimator"), "flights": len(plain_rows)}
        summary["paper"] = paper
        lines.append(markdown_table(paper).replace(
            "# Paper reproduction", "## Paper comparison (plain scenario)", 1))
    if run_info:
        summary["run"] = run_info
    table = "\n".join(lines)
    (out_dir / "table.md").write_text(table + "\n", encoding="utf-8")
    write_json(summary, out_dir / "summary.json")
    if plots:
        summary["figures"] = [str(p) for p in write_plots(cells, out_dir)]
    return table, summary


def write_plots(cells: dict[str, dict], out_dir: Path) -> list[Path]:
    """Bar charts of the cell means with their 95 % CI (errors per axis; swing, saturation)."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        log.warning("matplotlib is not installed: no plots (pip install matplotlib)")
        return []
    if not cells:
        return []
    labels = list(cells)
    written = []
    groups = ((("mean_abs_err_x_5_35_m", "mean abs err x, m"),
               ("mean_abs_err_y_5_35_m", "mean abs err y, m"),
               ("mean_abs_err_z_5_35_m", "mean abs err z, m")),
              (("swing_rms_5_35_deg", "RMS swing, deg"),
               ("saturated_fraction", "saturated fraction")))
    for fname, metrics in zip(("campaign_errors.png", "campaign_swing.png"), groups, strict=True):
        fig = Figure(figsize=(max(7.0, 0.45 * len(labels) + 3), 2.6 * len(metrics) + 1.5),
                     layout="constrained")
        FigureCanvasAgg(fig)
        axs = fig.subplots(len(metrics), 1, sharex=True, squeeze=False)[:, 0]
        x = list(range(len(labels)))
        colours = {"bks": "tab:pink", "adp": "tab:red", "rbf": "tab:blue"}
        for ax, (m, ylabel) in zip(axs, metrics, strict=True):
            means, lo, hi, col = [], [], [], []
            for lbl in labels:
                st = cells[lbl]["metrics"].get(m) or {}
                mean = st.get("mean")
                means.append(math.nan if mean is None else mean)
                lo.append(0.0 if st.get("ci95_low") is None else mean - st["ci95_low"])
                hi.append(0.0 if st.get("ci95_high") is None else st["ci95_high"] - mean)
                col.append(colours.get(cells[lbl]["spec"]["controller"], "tab:gray"))
            ax.bar(x, means, yerr=[lo, hi], color=col, capsize=3)
            ax.set_ylabel(ylabel)
            ax.grid(True, axis="y", alpha=0.3)
        axs[-1].set_xticks(x)
        axs[-1].set_xticklabels(labels, rotation=60, ha="right", fontsize=7)
        axs[0].set_title("cell means with 95 % confidence intervals over seeds")
        path = out_dir / fname
        fig.savefig(path, dpi=100)
        written.append(path)
    return written


# =============================================================================================
# command line
# =============================================================================================

class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _endpoint(text: str) -> str:
    try:
        return parse_endpoint(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _pos_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {v}")
    return v


def _pos_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return v


def _parse_kv(text: str) -> tuple[str, list]:
    key, sep, vals = text.partition("=")
    if not sep or not key or not vals:
        raise argparse.ArgumentTypeError(f"expected KEY=V1,V2,..., got {text!r}")
    out = []
    for v in vals.split(","):
        v = v.strip()
        low = v.lower()
        if low in ("true", "false"):
            out.append(low == "true")
            continue
        try:
            out.append(int(v) if v.lstrip("-").isdigit() else float(v))
        except ValueError:
            out.append(v)
    return key.strip(), out


def _parse_gust(text: str) -> tuple[str, dict | None]:
    """``none`` or ``NAME:peak_m_s=3,direction_to_deg=90,start_s=20`` (or without NAME)."""
    if text.strip().lower() == "none":
        return "none", None
    name, sep, rest = text.partition(":")
    if not sep:
        name, rest = "", text
    g = {}
    for part in rest.split(","):
        k, s, v = part.partition("=")
        if not s:
            raise argparse.ArgumentTypeError(f"gust: expected KEY=VALUE, got {part!r}")
        try:
            g[k.strip()] = float(v)
        except ValueError:
            raise argparse.ArgumentTypeError(f"gust: {k} must be a number, got {v!r}") from None
    name = name.strip() or f"peak{g.get('peak_m_s', 0):g}_dir{g.get('direction_to_deg', 90):g}"
    return name, g


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Monte Carlo campaigns of headless in-process flights, "
                "distributed over zenoh (coordinator + workers on any host).")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    r = sub.add_parser("run", help="coordinate a campaign (and optionally run local workers)",
                       description="Expand the grid into jobs, store them in --db, hand them to "
                       "workers over zenoh, store every result, then write table.md, "
                       "results.csv, summary.json and plots to --out. Re-running the same "
                       "command resumes: finished jobs are skipped.")
    r.add_argument("--grid", default="paper",
                   help="'paper' (Bks/Adp/Rbf x weak/strong, the paper's comparison) or a "
                        "TOML/JSON grid file (see docs/ZENOH.md) (default: %(default)s)")
    r.add_argument("--seeds", type=_pos_int, default=None,
                   help="seeds per cell (overrides the grid)")
    r.add_argument("--seed-start", type=_pos_int, default=None, help="first seed (default 0)")
    r.add_argument("--controllers", default=None, metavar="LIST", help="e.g. bks,adp,rbf")
    r.add_argument("--wind", default=None, metavar="LIST", help="e.g. weak,strong")
    r.add_argument("--gust", type=_parse_gust, action="append", default=None, metavar="SPEC",
                   help="gust setting, repeatable: 'none' or "
                        "'NAME:peak_m_s=3,direction_to_deg=90,start_s=20,rise_s=0.5,hold_s=1'")
    r.add_argument("--sweep", type=_parse_kv, action="append", default=None, metavar="KEY=V,...",
                   help="parameter sweep, repeatable: gain.NAME=..., sim.SECTION.FIELD=..., "
                        "swing_control=true,false")
    r.add_argument("--duration", type=_pos_float, default=None, metavar="S",
                   help="flight length, sim s (default 35, the paper's)")
    r.add_argument("--name", default=None, help="campaign name (default: from the grid hash)")
    r.add_argument("--db", type=Path, default=Path("campaign.sqlite"),
                   help="SQLite database (default: %(default)s)")
    r.add_argument("--out", type=Path, default=Path("results") / "campaign",
                   help="output directory (default: %(default)s)")
    net = r.add_mutually_exclusive_group()
    net.add_argument("--listen", type=_endpoint, action="append", default=None,
                     metavar="ENDPOINT",
                     help=f"be the zenoh router, listening here (default {DEFAULT_ENDPOINT} "
                          f"unless --connect)")
    net.add_argument("--connect", type=_endpoint, action="append", default=None,
                     metavar="ENDPOINT", help="join a running qball-router instead")
    r.add_argument("--workers-local", type=_pos_int, default=0, metavar="K",
                   help="start K worker processes on this machine (default 0)")
    r.add_argument("--lease-timeout", type=_pos_float, default=10.0, metavar="S",
                   help="re-issue a worker's jobs after S wall s without heartbeat (default 10)")
    r.add_argument("--job-timeout", type=_pos_float, default=300.0, metavar="S",
                   help="re-issue a job that runs longer than S wall s (default 300)")
    r.add_argument("--max-attempts", type=_pos_int, default=5,
                   help="leases per job before it is recorded as lost (default 5)")
    r.add_argument("--timeout", type=_pos_float, default=None, metavar="S",
                   help="give up after S wall s (results so far are kept; re-run to resume)")
    r.add_argument("--no-plots", dest="plots", action="store_false", help="skip the plots")
    r.add_argument("--quiet", action="store_true", help="no progress bar, no table on stdout")
    r.add_argument("--log-level", default="WARNING",
                   choices=("DEBUG", "INFO", "WARNING", "ERROR"))

    w = sub.add_parser("worker", help="fly jobs for whichever campaign runs on the router",
                       description="Join the router, take jobs, fly them headless, return the "
                       "metrics. Runs until Ctrl-C (or --exit-when-done / --max-idle).")
    w.add_argument("--connect", type=_endpoint, action="append", default=None,
                   metavar="ENDPOINT", help=f"zenoh router (default {DEFAULT_ENDPOINT})")
    w.add_argument("--name", default=None, help="worker id (default host-pid-random)")
    w.add_argument("--campaign", default=None, help="only this campaign (default: any)")
    w.add_argument("--batch", type=_pos_int, default=0,
                   help="jobs per lease (default 0: about 2 s of flights)")
    w.add_argument("--exit-when-done", action="store_true",
                   help="exit when the campaign it worked on is finished")
    w.add_argument("--max-idle", type=_pos_float, default=None, metavar="S",
                   help="exit after S wall s without work")
    w.add_argument("--max-jobs", type=_pos_int, default=None, help="exit after N flights")
    w.add_argument("--exit-with-parent", type=int, default=None, metavar="PID",
                   help=argparse.SUPPRESS)
    w.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))

    s = sub.add_parser("status", help="progress of the campaigns in a database")
    s.add_argument("--db", type=Path, default=Path("campaign.sqlite"))

    rp = sub.add_parser("report", help="write the table, CSV, JSON and plots from a database")
    rp.add_argument("--db", type=Path, default=Path("campaign.sqlite"))
    rp.add_argument("--name", default=None, help="campaign (default: the latest)")
    rp.add_argument("--out", type=Path, default=Path("results") / "campaign")
    rp.add_argument("--no-plots", dest="plots", action="store_false")
    return p


def grid_from_args(args) -> Grid:
    grid = load_grid(args.grid)
    d = grid.to_dict()
    if args.seeds is not None:
        d["seeds"] = args.seeds
    if args.seed_start is not None:
        d["seed_start"] = args.seed_start
    if args.controllers:
        d["controllers"] = args.controllers
    if args.wind:
        d["wind"] = args.wind
    if args.gust:
        d["gusts"] = {n: g for n, g in args.gust}
    if args.sweep:
        d["sweep"] = {**d["sweep"], **{k: v for k, v in args.sweep}}
    if args.duration is not None:
        d["duration_s"] = args.duration
    return grid_from_dict(d)


def _local_endpoint(ep: str) -> str:
    proto, _, rest = ep.partition("/")
    host, _, port = rest.rpartition(":")
    if host in ("0.0.0.0", "[::]"):
        host = "127.0.0.1"
    return f"{proto}/{host}:{port}"


def _spawn_worker(i: int, endpoint: str, name: str, log_dir: Path) -> subprocess.Popen:
    argv = [sys.executable, "-m", "gcs_tools.campaign", "worker", "--connect", endpoint,
            "--campaign", name, "--exit-when-done", "--exit-with-parent", str(os.getpid()),
            "--name", f"local{i}-{os.getpid()}", "--log-level", "INFO"]
    logf = open(log_dir / f"worker-local{i}.log", "ab")  # noqa: SIM115 - owned by the child
    try:
        return subprocess.Popen(argv, stdout=logf, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)
    finally:
        logf.close()


def cmd_run(args) -> int:
    try:
        grid = grid_from_args(args)
        validate_grid(grid)
    except GridError as exc:
        print(f"{PROG} run: error: {exc}", file=sys.stderr)
        return 2
    name = args.name or "c" + hashlib.sha256(_canonical(grid.to_dict()).encode()).hexdigest()[:10]
    if not all(ch.isalnum() or ch in "-_" for ch in name):
        print(f"{PROG} run: error: --name may hold letters, digits, - and _ only", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        db = CampaignDB(args.db)
    except (RuntimeError, sqlite3.Error) as exc:
        print(f"{PROG} run: error: {exc}", file=sys.stderr)
        return 1
    procs: list[subprocess.Popen] = []
    session = coord = None
    stop = threading.Event()
    previous = {}
    try:
        try:
            counts = db.register(name, grid)
        except GridError as exc:
            print(f"{PROG} run: error: {exc}", file=sys.stderr)
            return 2
        resumed = counts["done"]
        listen = args.listen or ([] if args.connect else [DEFAULT_ENDPOINT])
        try:
            session = (open_session("router", connect=[], listen=listen) if listen
                       else open_session("client", connect=args.connect))
        except Exception as exc:  # noqa: BLE001 - zenoh.ZError
            where = ", ".join(listen or args.connect)
            hint = (f" (a router already there? then use --connect {listen[0]})" if listen
                    else f" (start one: qball-router --listen {args.connect[0]})")
            print(f"{PROG} run: error: zenoh at {where}: {exc}{hint}", file=sys.stderr)
            return 1
        settings = CoordinatorSettings(lease_timeout_s=args.lease_timeout,
                                       job_timeout_s=args.job_timeout,
                                       max_attempts=max(1, args.max_attempts))
        try:
            settings.validate()
        except ValueError as exc:
            print(f"{PROG} run: error: {exc}", file=sys.stderr)
            return 2
        coord = Coordinator(db, name, session, settings)
        endpoint = _local_endpoint((listen or args.connect)[0])
        print(f"campaign {name}: {coord.total} jobs ({resumed} already done) in {args.db}; "
              f"workers join with: {PROG} worker --connect {endpoint}", file=sys.stderr)
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous[sig] = signal.signal(sig, lambda *_: stop.set())
        t_start = time.monotonic()
        if not coord.finished:
            for i in range(args.workers_local):
                procs.append(_spawn_worker(i, endpoint, name, args.out))
        from tqdm import tqdm

        bar = tqdm(total=coord.total, initial=coord.done, desc=name, unit="flight",
                   file=sys.stderr, disable=True if args.quiet else None, dynamic_ncols=True)
        respawns = 0
        next_warn = time.monotonic() + 30.0
        try:
            while not coord.finished and not stop.is_set():
                if args.timeout is not None and time.monotonic() - t_start > args.timeout:
                    print(f"{PROG} run: --timeout {args.timeout:g} s reached", file=sys.stderr)
                    break
                n = coord.step(0.05)
                if n:
                    bar.update(n)
                    bar.set_postfix(workers=coord.active_workers, refresh=False)
                for i, pr in enumerate(procs):
                    if pr.poll() is not None and not coord.finished and respawns < 3 * len(procs):
                        respawns += 1
                        log.warning("local worker %d exited with %s: restarting it", i,
                                    pr.returncode)
                        procs[i] = _spawn_worker(i, endpoint, name, args.out)
                now = time.monotonic()
                if now > next_warn and coord.active_workers == 0:
                    next_warn = now + 30.0
                    print(f"{PROG} run: no worker connected; start one with: {PROG} worker "
                          f"--connect {endpoint}", file=sys.stderr)
        finally:
            bar.close()
        flying_s = time.monotonic() - t_start
        # let every worker learn that the campaign is over (bounded: 3 s)
        t_end = time.monotonic() + (3.0 if coord.finished else 0.0)
        while time.monotonic() < t_end and (coord.untold_workers()
                                            or any(p.poll() is None for p in procs)):
            coord.step(0.05)
        coord.publish_status("finished" if coord.finished else "stopped")
        new = coord.done - resumed
        run_info = {"flights_new": new, "flights_resumed": resumed, "wall_s": round(flying_s, 2),
                    "flights_per_min_steady": coord.flights_per_min(),
                    "flights_per_min_end_to_end": (60.0 * new / flying_s) if flying_s > 0 else None,
                    "workers_seen": len(coord.workers), "reissued": coord.reissued,
                    "duplicates_ignored": coord.duplicates, "lost": coord.lost,
                    "by_worker": db.job_counts_by_worker(name)}
        table, summary = write_report(db, name, args.out, plots=args.plots, run_info=run_info)
        if not args.quiet:
            print(table)
        fpm = run_info["flights_per_min_end_to_end"]
        print(f"campaign {name}: {coord.done}/{coord.total} done ({new} flown now, {resumed} "
              f"resumed) in {flying_s:.1f} s"
              + (f", {fpm:.0f} flights/min" if fpm and new else "")
              + f"; {coord.reissued} re-issued, {coord.duplicates} duplicate result(s) ignored; "
              f"wrote {args.out}", file=sys.stderr)
        if not coord.finished:
            print(f"{PROG} run: incomplete ({coord.done}/{coord.total}); re-run the same "
                  f"command to resume", file=sys.stderr)
            return 1
        bad = summary["statuses"].get("error", 0) + summary["statuses"].get("lost", 0)
        return 1 if bad else 0
    finally:
        for pr in procs:
            if pr.poll() is None:
                pr.terminate()
        for pr in procs:
            try:
                pr.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                pr.kill()
                pr.wait()
        if coord is not None:
            coord.close()
        if session is not None:
            session.close()
        db.close()
        for sig, h in previous.items():
            signal.signal(sig, h)


def cmd_worker(args) -> int:
    connect = args.connect or [DEFAULT_ENDPOINT]
    stop = threading.Event()
    worker: Worker | None = None

    def _on_signal(*_):
        stop.set()
        if worker is not None:
            worker.stop()

    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, _on_signal)
    session = None
    try:
        t = warm_up()
        log.info("flight kernels ready in %.1f s", t)
        deadline = time.monotonic() + (args.max_idle if args.max_idle else math.inf)
        while session is None:  # wait for the router (until stopped / --max-idle)
            try:
                session = open_session("client", connect)
            except Exception as exc:  # noqa: BLE001 - zenoh.ZError: no router (yet)
                gone = (args.exit_with_parent is not None
                        and not _parent_alive(args.exit_with_parent))
                if stop.is_set() or gone or time.monotonic() > deadline:
                    print(f"{PROG} worker: no zenoh router at {', '.join(connect)}: {exc}",
                          file=sys.stderr)
                    return 0 if stop.is_set() else 1
                log.info("waiting for the router at %s", ", ".join(connect))
                stop.wait(1.0)
        worker = Worker(session, WorkerSettings(
            name=args.name, campaign=args.campaign, batch=args.batch,
            exit_when_done=args.exit_when_done, max_idle_s=args.max_idle,
            max_jobs=args.max_jobs, parent_pid=args.exit_with_parent))
        if stop.is_set():
            return 0
        return worker.run()
    finally:
        if session is not None:
            session.close()
        for sig, h in previous.items():
            signal.signal(sig, h)


def cmd_status(args) -> int:
    if not args.db.exists():
        print(f"{PROG} status: no database {args.db}", file=sys.stderr)
        return 1
    db = CampaignDB(args.db, lock=False)
    try:
        names = db.campaigns()
        if not names:
            print("no campaign in the database")
        for name in names:
            c = db.counts(name)
            print(f"{name}: {c['done']}/{c['total']} done, {c['pending']} pending, "
                  f"{c['leased']} leased")
    finally:
        db.close()
    return 0


def cmd_report(args) -> int:
    if not args.db.exists():
        print(f"{PROG} report: no database {args.db}", file=sys.stderr)
        return 1
    db = CampaignDB(args.db, lock=False)
    try:
        names = db.campaigns()
        name = args.name or (names[-1] if names else None)
        if name not in names:
            print(f"{PROG} report: no campaign {name!r} in {args.db} (have: {', '.join(names)})",
                  file=sys.stderr)
            return 1
        table, _ = write_report(db, name, args.out, plots=args.plots)
        print(table)
    finally:
        db.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 2
    if args.command is None:
        parser.print_usage(sys.stderr)
        print(f"{PROG}: error: a command is required (run, worker, status, report)",
              file=sys.stderr)
        return 2
    logging.basicConfig(level=getattr(args, "log_level", "WARNING"),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return {"run": cmd_run, "worker": cmd_worker, "status": cmd_status,
            "report": cmd_report}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
