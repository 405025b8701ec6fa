"""The campaign's SQLite store (:class:`CampaignDB`): every flight's result under its id, stored
once, so a run resumes where the last one stopped.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import sqlite3
import time
from pathlib import Path
from typing import Iterable, Iterator

from qball_experiments.campaign.grid import (Grid, GridError, _canonical, code_record, expand,
                                             flight_id, grid_from_dict, record_codes)

__all__ = ["DB_SCHEMA_VERSION", "FINAL_STATUSES", "FLIGHT_STATUSES", "PROG", "CampaignDB"]

PROG = "qball-campaign"
DB_SCHEMA_VERSION = "2"
#: ``ok``, ``diverged`` (a non-finite state, or the simulator stopped the flight) and ``fault``
#: (the user's controller failed, the built-in flew on: its numbers are not the controller's;
#: a database of an older version stored these as ``diverged``) are final; ``error`` (the
#: flight raised, its process died, or Dask gave up on its task) and ``timeout`` are failure
#: rows, flown again by the next ``run``.
FLIGHT_STATUSES = ("ok", "diverged", "fault", "error", "timeout")
FINAL_STATUSES = ("ok", "diverged", "fault")


class NotACampaignDB(RuntimeError):
    """The file is not a campaign database (not SQLite, or SQLite of something else)."""


class CampaignDB:
    """The campaign's SQLite store (one ``run`` per file at a time: a lock file enforces it).

    Tables: ``campaigns(name, grid, n_flights, created, updated)``; ``flown_code(campaign,
    record)``: the code its last ``run`` flew (:func:`.grid.code_record`: the kernels' digest,
    each controller's code and module file), so that ``status`` and ``report`` find the
    flights that run stored, whatever was edited since or wherever they run; ``results(flight_id,
    status, error, metrics JSON, worker, wall_s, recorded)``: one row per flight, whichever
    campaign flew it; ``logs(flight_id, arrays)``: the figures' time series of the seed-0
    flights (compressed npz). WAL journal: readers (``status``, tests) never block ``run``.
    """

    def __init__(self, path: str | Path, *, lock: bool = True):
        self.path = Path(path)
        self._lock_fd = None
        if lock:
            self._take_lock()
        self.con = sqlite3.connect(str(self.path), timeout=30.0, isolation_level=None)
        try:
            self._open()
        except sqlite3.DatabaseError as exc:  # e.g. a file that is not a campaign database
            self.close()
            raise NotACampaignDB(f"{self.path}: {exc}") from None

    def _open(self) -> None:
        # an SQLite file of something else is not written to (no tables added, no WAL)
        tables = {r[0] for r in self.con.execute(
            "SELECT name FROM sqlite_master WHERE type='table'")}
        if tables and "meta" not in tables:
            self.close()
            raise NotACampaignDB(f"{self.path}: an SQLite database, but not a campaign's (its "
                               f"tables: {', '.join(sorted(tables)[:5])}); use another --db")
        self.con.execute("PRAGMA journal_mode=WAL")
        self.con.execute("PRAGMA synchronous=NORMAL")
        row = None
        with contextlib.suppress(sqlite3.OperationalError):
            row = self.con.execute("SELECT value FROM meta WHERE key='schema'").fetchone()
        if row is not None and row[0] != DB_SCHEMA_VERSION:
            self.close()
            raise RuntimeError(f"{self.path}: database schema {row[0]} (an older "
                               f"{PROG}); this version reads schema {DB_SCHEMA_VERSION}: use "
                               f"another --db")
        self.con.executescript("""
            CREATE TABLE IF NOT EXISTS meta(key TEXT PRIMARY KEY, value TEXT);
            CREATE TABLE IF NOT EXISTS campaigns(name TEXT PRIMARY KEY, grid TEXT NOT NULL,
                n_flights INTEGER NOT NULL, created REAL, updated REAL);
            CREATE TABLE IF NOT EXISTS results(flight_id TEXT PRIMARY KEY, status TEXT NOT NULL,
                error TEXT, metrics TEXT NOT NULL, worker TEXT, wall_s REAL, recorded REAL);
            CREATE TABLE IF NOT EXISTS logs(flight_id TEXT PRIMARY KEY, arrays BLOB NOT NULL);
            CREATE TABLE IF NOT EXISTS flown_code(campaign TEXT PRIMARY KEY, record TEXT NOT NULL,
                recorded REAL);
        """)
        self.con.execute("INSERT OR IGNORE INTO meta VALUES('schema', ?)", (DB_SCHEMA_VERSION,))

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
            raise RuntimeError(f"{self.path} is in use by another {PROG} run (one per "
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

    def register(self, name: str, grid: Grid) -> Grid:
        """Create the campaign, or find it again (resume); another grid under the same name
        is a GridError. Stores the code its flights fly now (:func:`.grid.code_record`, in
        place of an earlier run's: after an edit the changed flights are flown again) and
        returns the grid with it (:meth:`Grid.with_codes`)."""
        gtext = _canonical(grid.to_dict())
        now = time.time()
        record = code_record(grid.controllers)
        with self.tx() as c:
            row = c.execute("SELECT grid FROM campaigns WHERE name=?", (name,)).fetchone()
            if row is not None and row[0] != gtext:
                raise GridError(f"campaign {name!r} in {self.path} has another grid; use "
                                f"another --name (or --db)")
            if row is None:
                c.execute("INSERT INTO campaigns VALUES(?,?,?,?,?)",
                          (name, gtext, grid.n_flights, now, now))
            else:
                c.execute("UPDATE campaigns SET updated=? WHERE name=?", (now, name))
            c.execute("INSERT OR REPLACE INTO flown_code VALUES(?,?,?)",
                      (name, json.dumps(record, sort_keys=True), now))
        return grid.with_codes(record_codes(record))

    def code_record(self, name: str) -> dict | None:
        """The code the campaign's last ``run`` flew (:func:`.grid.code_record`), or None (a
        campaign of an older version: its flights are those of the current files)."""
        row = self.con.execute("SELECT record FROM flown_code WHERE campaign=?",
                               (name,)).fetchone()
        return None if row is None else json.loads(row[0])

    def grid(self, name: str) -> Grid:
        """The campaign's grid, its flights those its last ``run`` flew (stored code)."""
        row = self.con.execute("SELECT grid FROM campaigns WHERE name=?", (name,)).fetchone()
        if row is None:
            raise KeyError(name)
        return grid_from_dict(json.loads(row[0])).with_codes(record_codes(self.code_record(name)))

    def campaigns(self) -> list[str]:
        return [r[0] for r in self.con.execute("SELECT name FROM campaigns ORDER BY created")]

    def status_of(self, fid: str) -> str | None:
        row = self.con.execute("SELECT status FROM results WHERE flight_id=?", (fid,)).fetchone()
        return None if row is None else row[0]

    def missing(self, grid: Grid) -> Iterator[tuple[str, dict]]:
        """(id, spec) of every flight of the grid without a final result, in grid order (a
        generator: nothing is held in memory)."""
        for spec in expand(grid):
            fid = flight_id(spec)
            if self.status_of(fid) not in FINAL_STATUSES:
                yield fid, spec

    def counts(self, grid: Grid) -> dict:
        """Flights of the grid by status, plus ``missing`` and ``total``."""
        out = dict.fromkeys(FLIGHT_STATUSES, 0)
        out["missing"] = 0
        for spec in expand(grid):
            st = self.status_of(flight_id(spec))
            out["missing" if st is None else st] = out.get(st or "missing", 0) + 1
        out["total"] = grid.n_flights
        out["done"] = out["ok"] + out["diverged"] + out["fault"]
        out["failed"] = out["error"] + out["timeout"]
        return out

    def record(self, results: Iterable[dict]) -> tuple[int, int]:
        """Store results. A final result (ok / diverged / fault) replaces a failure row, never another
        final result. Returns (rows written, results ignored because the flight already had a
        final result: duplicates)."""
        written = ignored = 0
        now = time.time()
        with self.tx() as c:
            for r in results:
                fid = r["id"]
                st = c.execute("SELECT status FROM results WHERE flight_id=?",
                               (fid,)).fetchone()
                if st is not None and (st[0] in FINAL_STATUSES
                                       or r["status"] not in FINAL_STATUSES):
                    if st[0] in FINAL_STATUSES:
                        ignored += 1
                        continue
                c.execute("INSERT OR REPLACE INTO results VALUES(?,?,?,?,?,?,?)",
                          (fid, r["status"], str(r.get("error") or ""),
                           json.dumps(r.get("metrics") or {}), r.get("worker"),
                           float(r.get("wall_s") or 0.0), now))
                if r.get("arrays") is not None:
                    c.execute("INSERT OR REPLACE INTO logs VALUES(?,?)", (fid, r["arrays"]))
                written += 1
        return written, ignored

    def result(self, fid: str):
        """(status, error, metrics dict, worker, wall_s) or None."""
        row = self.con.execute("SELECT status, error, metrics, worker, wall_s FROM results "
                               "WHERE flight_id=?", (fid,)).fetchone()
        if row is None:
            return None
        return row[0], row[1], json.loads(row[2]), row[3], row[4]

    def arrays(self, fid: str) -> dict | None:
        row = self.con.execute("SELECT arrays FROM logs WHERE flight_id=?", (fid,)).fetchone()
        if row is None:
            return None
        import numpy as np

        with np.load(io.BytesIO(row[0])) as z:
            return {k: z[k] for k in z.files}
