"""Running a campaign on Dask distributed: the cluster (an embedded ``LocalCluster`` or a running
scheduler), the flights in batches with a bounded window of tasks, the results streamed into
the store, and the progress on the zenoh bus (``qball/campaign/<name>/status``).
"""
from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import logging
import math
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from qball_common.bus import zenoh_error_text
from qball_common.wording import counted
from qball_experiments.campaign.grid import Grid, is_plain
from qball_experiments.campaign.store import CampaignDB, FINAL_STATUSES, PROG
from qball_experiments.campaign.worker import fly_batch

log = logging.getLogger(__name__)

__all__ = ["DEFAULT_FLIGHT_TIMEOUT_S", "KEY_ROOT", "SCHEMA_STATUS", "BusStatus", "open_client",
           "run_campaign", "RunStats"]

SCHEMA_STATUS = "qball.campaign.status/1"
KEY_ROOT = "qball/campaign"
#: Default wall-time bound of one flight (a 35 s paper flight takes 0.1-0.5 s on one core).
DEFAULT_FLIGHT_TIMEOUT_S = 120.0


@dataclass
class RunStats:
    """What one ``run`` did (``summary.json`` -> ``run``)."""
    flights_new: int = 0
    flights_resumed: int = 0
    failed: int = 0
    duplicates_ignored: int = 0
    wall_s: float = 0.0
    flights_per_min_end_to_end: float | None = None
    flights_per_min_steady: float | None = None
    worker_threads: int = 0
    batch: int = 0
    cluster: str = ""
    stopped: bool = False
    by_worker: dict | None = None


class BusStatus:
    """Campaign progress on the zenoh bus (best effort: a bus that is down never stops or
    slows the campaign)."""

    def __init__(self, endpoint: str | None, name: str):
        self.key = f"{KEY_ROOT}/{name}/status"
        self.name = name
        self.session = None
        self._last = 0.0
        if endpoint:
            try:
                from gcs_tools.bus_common import open_session

                self.session = open_session("client", [endpoint])
            except Exception as exc:  # noqa: BLE001 - zenoh.ZError: no router there
                log.warning("campaign progress not published: zenoh at %s: %s", endpoint,
                            zenoh_error_text(exc))

    def publish(self, counts: dict, workers: int, fpm: float | None, state: str,
                force: bool = False) -> None:
        now = time.monotonic()
        if self.session is None or (not force and now - self._last < 1.0):
            return
        self._last = now
        msg = {"schema": SCHEMA_STATUS, "campaign": self.name, "state": state,
               "done": counts["done"], "failed": counts["failed"], "total": counts["total"],
               "workers": workers, "flights_per_min": fpm}
        with contextlib.suppress(Exception):
            import zenoh

            self.session.put(self.key, json.dumps(msg).encode(),
                             encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(SCHEMA_STATUS))

    def close(self) -> None:
        if self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()


def open_client(scheduler: str | None, scheduler_file: Path | None, workers: int):
    """A Dask client: of the cluster at ``scheduler`` / in ``scheduler_file``, or of a new
    LocalCluster of ``workers`` single-threaded workers. Returns (client, cluster or None,
    description). Dask's scheduler and workers serve HTTP (the dashboard, health checks)
    whatever one asks; here on loopback ports the system chooses, so they collide with
    nothing and listen on no other interface.

    The local workers run in this process (``processes=False``): every flight already runs in
    a child process of its worker thread (:class:`FlightProcess`), so worker processes would
    only add interpreters to start (a nanny and a worker each, about 1.5 CPU s) and a hop for
    every task and result."""
    from distributed import Client, LocalCluster

    if scheduler:
        return Client(scheduler, timeout="30s"), None, scheduler
    if scheduler_file:
        return Client(scheduler_file=str(scheduler_file), timeout="30s"), None, \
            f"scheduler file {scheduler_file}"
    import dask

    # The workers' and scheduler's debugging logs keep the last N events each, and with
    # in-process workers an event holds the task's arguments (the flight specs): at Dask's
    # default of 1000 that is ~10 MB that fills up over the first 10,000 flights.
    dask.config.set({"distributed.admin.low-level-log-length": 50})
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=False,
                           dashboard_address="127.0.0.1:0",
                           worker_dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR)
    return Client(cluster), cluster, f"local cluster, {counted(workers, 'worker')}"


def _keep_log(spec: dict, grid: Grid) -> bool:
    return spec["seed"] == 0 and is_plain(spec, grid)


def _batches(items: Iterator[tuple[str, dict]], grid: Grid, size: int):
    while True:
        chunk = [(fid, spec, _keep_log(spec, grid)) for fid, spec in itertools.islice(items, size)]
        if not chunk:
            return
        yield chunk


def run_campaign(db: CampaignDB, name: str, grid: Grid, client, *, batch: int = 0,
                 flight_timeout_s: float = DEFAULT_FLIGHT_TIMEOUT_S,
                 timeout_s: float | None = None, progress: bool = True,
                 bus: BusStatus | None = None, stop: threading.Event | None = None) -> RunStats:
    """Fly every missing flight of the campaign on ``client``'s cluster and store the
    results. At most ``3 x worker threads`` tasks are queued at a time (memory stays flat over
    any number of flights); a task that Dask gives up on (its workers kept dying) becomes a
    failure row for each of its flights. Returns early (``stopped``) when ``stop`` is set."""
    from distributed import wait
    from tqdm import tqdm

    t_start = time.monotonic()
    stats = RunStats()
    counts = db.counts(grid)
    total = counts["total"]
    stats.flights_resumed = counts["done"]
    threads = max(1, sum(client.nthreads().values()))
    stats.worker_threads = threads
    if batch <= 0:  # about 8 tasks per thread: a short tail, little per-task overhead
        batch = max(1, min(16, math.ceil((total - counts["done"]) / (8 * threads))))
    stats.batch = batch
    window = 3 * threads
    bar = tqdm(total=total, initial=counts["done"], desc=name, unit="flight", file=sys.stderr,
               disable=None if progress else True, dynamic_ncols=True)
    tally = {"done": counts["done"], "failed": 0, "new": 0}
    by_worker: dict[str, int] = {}
    to_fly = total - counts["done"]
    marks: dict[str, tuple[float, int]] = {}  # "lo" / "hi": (wall time, flights) at 10 / 90 %
    pending: dict = {}
    source = _batches(db.missing(grid), grid, batch)

    def submit_more() -> None:
        while len(pending) < window:
            chunk = next(source, None)
            if chunk is None:
                return
            fut = client.submit(fly_batch, chunk, flight_timeout_s, pure=False)
            pending[fut] = [fid for fid, _, _ in chunk]

    def rate() -> float | None:
        el = time.monotonic() - t_start
        return 60.0 * tally["new"] / el if tally["new"] and el > 0 else None

    def handle(fut, ids: list[str]) -> None:
        if fut.status == "finished":
            results = fut.result()
        else:  # the task itself failed (e.g. KilledWorker): a failure row per flight
            exc = fut.exception()
            results = [{"id": fid, "status": "error", "error": f"{type(exc).__name__}: {exc}",
                        "metrics": {}, "worker": "", "wall_s": 0.0} for fid in ids]
        fut.release()
        _, ignored = db.record(results)
        stats.duplicates_ignored += ignored
        n_ok = sum(r["status"] in FINAL_STATUSES for r in results)
        tally["done"] += n_ok
        tally["failed"] += len(results) - n_ok
        tally["new"] += len(results)
        for r in results:
            w = r.get("worker") or "?"
            by_worker[w] = by_worker.get(w, 0) + 1
            if r["status"] not in FINAL_STATUSES:
                log.warning("flight %s failed on %s: %s", r["id"], w, r.get("error"))
        # steady rate: from 10 % to 90 % of the flights to fly (start-up and tail excluded;
        # the work in flight at the two marks about cancels)
        now = time.monotonic()
        for m, frac in (("lo", 0.1), ("hi", 0.9)):
            if m not in marks and tally["new"] >= frac * to_fly:
                marks[m] = (now, tally["new"])
        if "lo" in marks and "hi" in marks and marks["hi"][0] > marks["lo"][0]:
            (t0, n0), (t1, n1) = marks["lo"], marks["hi"]
            stats.flights_per_min_steady = 60.0 * (n1 - n0) / (t1 - t0)
        bar.update(n_ok)
        r_ = rate()
        bar.set_postfix_str(f"done {tally['done']} failed {tally['failed']} left "
                            f"{total - tally['done'] - tally['failed']}"
                            + (f", {r_:.0f} flights/min" if r_ else ""), refresh=False)
        if bus is not None:
            bus.publish({"done": tally["done"], "failed": tally["failed"], "total": total},
                        len(client.nthreads()), r_, "running")

    try:
        submit_more()
        while pending:
            if stop is not None and stop.is_set():
                print(f"{PROG} run: stopped", file=sys.stderr)
                stats.stopped = True
                break
            if timeout_s is not None and time.monotonic() - t_start > timeout_s:
                print(f"{PROG} run: --timeout {timeout_s:g} s reached", file=sys.stderr)
                break
            try:  # wake up at least every second for --timeout and Ctrl-C
                finished = wait(list(pending), timeout=1.0, return_when="FIRST_COMPLETED").done
            except (TimeoutError, asyncio.TimeoutError):  # distinct types before Python 3.11
                continue
            for fut in finished:
                handle(fut, pending.pop(fut))
            submit_more()
    finally:
        for fut in pending:
            fut.cancel()
        bar.close()
        stats.flights_new = tally["new"]
        stats.failed = tally["failed"]
        stats.wall_s = round(time.monotonic() - t_start, 3)
        stats.flights_per_min_end_to_end = rate()
        stats.by_worker = by_worker
    return stats
