"""``qball-campaign``: the command line (``run``, ``status``, ``report``) over the grid, the
store, the Dask run and the report.
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import logging
import os
import signal
import sqlite3
import sys
import threading
import time
from pathlib import Path

from qball_common import cliargs as ca
from qball_common.wording import counted
from qball_experiments.campaign.grid import (MAX_DURATION_S, Grid, GridError, _canonical,
                                             code_changes, grid_from_dict, load_grid,
                                             validate_grid)
from qball_experiments.campaign.report import stale_note, write_report
from qball_experiments.campaign.run import (BusStatus, DEFAULT_FLIGHT_TIMEOUT_S, RunStats,
                                            open_client, run_campaign)
from qball_experiments.campaign.store import PROG, CampaignDB, NotACampaignDB

log = logging.getLogger(__name__)

__all__ = ["build_parser", "cmd_report", "cmd_run", "cmd_status", "grid_from_args", "main"]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


_nonneg_int = ca.nonneg_int  # the shared argument types (qball_common.cliargs)
_pos_int = ca.positive_int
_pos_float = ca.positive_float
_duration = ca.float_in(0.0, MAX_DURATION_S, lo_open=True,
                        what=f"a flight length in sim s, > 0 and <= {MAX_DURATION_S:g}")


def _scheduler(text: str) -> str:
    t = text.strip()
    proto, sep, rest = t.partition("://")
    host, _, port = rest.rpartition(":")
    if not sep or proto not in ("tcp", "tls", "ws", "wss", "inproc", "ucx") or not host \
            or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected a Dask scheduler address like "
                                         f"tcp://HOST:8786, got {text!r}")
    return t


def scheduler_file_problem(path: Path) -> str | None:
    """What is wrong with a Dask scheduler file (one phrase), or None: it must be a JSON
    object whose ``address`` is a scheduler address (``tcp://HOST:PORT``), as ``dask
    scheduler --scheduler-file`` writes it."""
    import json

    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return "no such file"
    except (OSError, UnicodeDecodeError) as exc:
        return f"cannot be read ({getattr(exc, 'strerror', None) or exc})"
    try:
        data = json.loads(text)
    except ValueError as exc:
        return f"not JSON ({exc})"
    if not isinstance(data, dict):
        return "not a scheduler file (expected a JSON object with the scheduler's \"address\")"
    address = data.get("address")
    if not isinstance(address, str):
        return "not a scheduler file: it has no \"address\" of a scheduler"
    try:
        _scheduler(address)
    except argparse.ArgumentTypeError as exc:
        return f"its \"address\": {exc}"
    return None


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
    p = _Parser(prog=PROG, description="Monte Carlo campaigns of headless in-process flights "
                "on Dask distributed: an embedded local cluster, or any running cluster.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    r = sub.add_parser("run", help="fly a campaign (the flights the database does not hold)",
                       description="Expand the grid into flights, fly those without a result "
                       "in --db on a Dask cluster (a local one with one worker per core by "
                       "default), store every result, then write table.md, results.csv, "
                       "summary.json, plots and paper/ to --out. Re-running the same command "
                       "resumes: finished flights are skipped, those that did not finish (an "
                       "error, a timeout) flown again. Exit code 0 when every flight finished "
                       "and passed the flight verdict, 1 when some failed it, did not finish, "
                       "or the run was stopped, 2 for a bad command line or grid.")
    r.add_argument("--grid", default="paper",
                   help="'paper' (Bks/Adp/Rbf x weak/strong, the paper's comparison) or a "
                        "TOML/JSON grid file (see the README) (default: %(default)s)")
    r.add_argument("--seeds", type=_pos_int, default=None,
                   help="seeds per cell, >= 1 (overrides the grid)")
    r.add_argument("--seed-start", type=_nonneg_int, default=None,
                   help="first seed (default 0)")
    r.add_argument("--controllers", default=None, metavar="LIST", help="e.g. bks,adp,rbf")
    r.add_argument("--wind", default=None, metavar="LIST", help="e.g. weak,strong")
    r.add_argument("--gust", type=_parse_gust, action="append", default=None, metavar="SPEC",
                   help="gust setting, repeatable: 'none' or "
                        "'NAME:peak_m_s=3,direction_from_deg=180,start_s=20,rise_s=0.5,hold_s=1' "
                        "(direction_from_deg: compass, where it comes from; or direction_to_deg)")
    r.add_argument("--sweep", type=_parse_kv, action="append", default=None, metavar="KEY=V,...",
                   help="parameter sweep, repeatable: gain.NAME=..., sim.SECTION.FIELD=..., "
                        "swing_control=true,false (not sim.sim.seed: --seeds sets the seeds)")
    r.add_argument("--swing-compare", action="store_true", default=None,
                   help="also fly rbf without swing control in every wind (the paper's Fig. 13 "
                        "comparison, as qball-experiment paper does)")
    r.add_argument("--duration", type=_duration, default=None, metavar="S",
                   help=f"flight length, sim s, at most {MAX_DURATION_S:g} (default 35, the "
                        f"paper's)")
    r.add_argument("--name", default=None, help="campaign name (default: from the grid hash)")
    r.add_argument("--db", type=Path, default=Path("campaign.sqlite"),
                   help="SQLite database (default: %(default)s)")
    r.add_argument("--out", type=Path, default=Path("results") / "campaign",
                   help="output directory (default: %(default)s)")
    where = r.add_mutually_exclusive_group()
    where.add_argument("--scheduler", type=_scheduler, default=None, metavar="ADDRESS",
                       help="a running Dask scheduler, e.g. tcp://HOST:8786 (default: start a "
                            "local cluster)")
    where.add_argument("--scheduler-file", type=Path, default=None, metavar="FILE",
                       help="the scheduler file of a running Dask cluster")
    where.add_argument("--workers", type=ca.positive_int, default=None, metavar="K",
                       help=f"worker processes of the local cluster (default: the number of "
                            f"cores, {os.cpu_count() or 1})")
    r.add_argument("--batch", type=_nonneg_int, default=0, metavar="N",
                   help="flights per Dask task (default 0: about 8 tasks per worker thread, "
                        "at most 16 flights each)")
    r.add_argument("--flight-timeout", type=_pos_float, default=DEFAULT_FLIGHT_TIMEOUT_S,
                   metavar="S", help="wall seconds one flight may take before it is killed and "
                   "recorded as a timeout (default %(default)g)")
    r.add_argument("--timeout", type=_pos_float, default=None, metavar="S",
                   help="give up after S wall s (results so far are kept; re-run to resume)")
    r.add_argument("--zenoh", type=ca.zenoh_endpoint, default=None, metavar="ENDPOINT",
                   help="publish progress on the zenoh bus via this router, for "
                        "'qball-gcs monitor --bus' (e.g. tcp/127.0.0.1:7447)")
    r.add_argument("--no-plots", dest="plots", action="store_false", help="skip the plots")
    r.add_argument("--quiet", action="store_true", help="no progress bar, no table on stdout")
    r.add_argument("--log-level", default="WARNING",
                   choices=("DEBUG", "INFO", "WARNING", "ERROR"))

    s = sub.add_parser("status", help="progress of the campaigns in a database")
    s.add_argument("--db", type=Path, default=Path("campaign.sqlite"))

    rp = sub.add_parser("report", help="write the table, CSV, JSON and plots from a database",
                        description="Write table.md, results.csv, summary.json, plots and "
                        "paper/ of a campaign in --db to --out. Exit code 0 when every flight "
                        "of the campaign finished and passed the flight verdict, 1 when some "
                        "failed it or are not done (not flown yet, or did not finish), or the "
                        "database holds no such campaign, 2 for a bad command line or a file "
                        "that is not a campaign database.")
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
    if args.swing_compare:
        d["swing_compare"] = True
    if args.duration is not None:
        d["duration_s"] = args.duration
    return grid_from_dict(d)


def _judged(what: str, summary: dict, counts: dict, rest: str) -> int:
    """The exit code of a written report, and a line on stderr for each reason it is not 0: 1
    when a finished flight failed the flight verdict or a flight is not done (not flown yet, or
    did not finish), else 0. ``rest`` says how to fly the flights not done."""
    code = 0
    n_bad = summary["verdict"]["failed"]
    if n_bad:
        first = summary["verdict"]["flights"][0]
        print(f"{PROG} {what}: {n_bad} of {counted(counts['done'], 'finished flight')} failed "
              f"the flight verdict (table.md lists them), e.g. {first}", file=sys.stderr)
        code = 1
    if counts["done"] < counts["total"]:
        print(f"{PROG} {what}: incomplete ({counts['done']}/{counts['total']} done, "
              f"{counts['failed']} did not finish); {rest}", file=sys.stderr)
        code = 1
    return code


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
    if args.out.exists() and not args.out.is_dir():
        print(f"{PROG} run: error: --out {args.out} exists and is not a directory",
              file=sys.stderr)
        return 2
    db_path = Path(args.db)
    if db_path.is_dir():
        print(f"{PROG} run: error: argument --db: {db_path} is a directory (give a file, e.g. "
              f"{db_path / 'campaign.sqlite'})", file=sys.stderr)
        return 2
    if not db_path.parent.is_dir():
        print(f"{PROG} run: error: argument --db: no such directory {db_path.parent}",
              file=sys.stderr)
        return 2
    if args.scheduler_file is not None:
        problem = scheduler_file_problem(args.scheduler_file)
        if problem is not None:
            print(f"{PROG} run: error: --scheduler-file {args.scheduler_file}: {problem}",
                  file=sys.stderr)
            return 2
    try:
        db = CampaignDB(args.db)
    except NotACampaignDB as exc:
        print(f"{PROG} run: error: argument --db: {exc}", file=sys.stderr)
        return 2
    except (RuntimeError, sqlite3.Error) as exc:
        print(f"{PROG} run: error: {exc}", file=sys.stderr)
        return 1
    args.out.mkdir(parents=True, exist_ok=True)
    stop = threading.Event()
    previous = {}
    client = cluster = bus = None
    try:
        before = db.code_record(name) if name in db.campaigns() else None
        try:
            grid = db.register(name, grid)  # the code its flights fly now
        except GridError as exc:
            print(f"{PROG} run: error: {exc}", file=sys.stderr)
            return 2
        changed = code_changes(before)
        if changed:
            print(f"{PROG} run: note: campaign {name}'s stored flights flew other code than the "
                  f"current files ({'; '.join(changed)}): the flights of the changed code are "
                  f"flown again", file=sys.stderr)
        counts = db.counts(grid)
        print(f"campaign {name}: {counted(counts['total'], 'flight')} ({counts['done']} already "
              f"done) in {args.db}", file=sys.stderr)
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous[sig] = signal.signal(sig, lambda *_: stop.set())
        t0 = time.monotonic()
        stats = RunStats(flights_resumed=counts["done"])
        if counts["done"] < counts["total"]:
            try:
                client, cluster, where = open_client(args.scheduler, args.scheduler_file,
                                                     args.workers or os.cpu_count() or 1)
            except (OSError, TimeoutError, ValueError) as exc:
                print(f"{PROG} run: error: no Dask cluster at "
                      f"{args.scheduler or args.scheduler_file}: {exc}", file=sys.stderr)
                return 1
            bus = BusStatus(args.zenoh, name)
            from .worker import allow_flights
            allow_flights()  # (after a stopped run in the same process)
            stats = run_campaign(db, name, grid, client, batch=args.batch,
                                 flight_timeout_s=args.flight_timeout, timeout_s=args.timeout,
                                 progress=not args.quiet, bus=bus, stop=stop)
            stats.cluster = where
        counts = db.counts(grid)
        finished = counts["done"] == counts["total"]
        if bus is not None:
            bus.publish(counts, len(stats.by_worker or {}), stats.flights_per_min_end_to_end,
                        "finished" if finished else "stopped", force=True)
        run_info = {k: getattr(stats, k) for k in RunStats.__dataclass_fields__}
        run_info["command_wall_s"] = round(time.monotonic() - t0, 3)
        table, summary = write_report(db, name, args.out, plots=args.plots,
                                      run_info=run_info)
        if not args.quiet:
            print(table)
        fpm = stats.flights_per_min_end_to_end
        n_bad = summary["verdict"]["failed"]
        print(f"campaign {name}: {counts['done']}/{counts['total']} done "
              f"({stats.flights_new} flown now, {stats.flights_resumed} resumed; "
              f"{n_bad} failed the flight verdict, {counts['failed']} did not finish) in "
              f"{stats.wall_s:.1f} s"
              + (f", {fpm:.0f} flights/min" if fpm else "") + f"; wrote {args.out}",
              file=sys.stderr)
        return _judged("run", summary, counts, "re-run the same command to fly the rest")
    finally:
        if cluster is not None:  # the embedded workers' flights end now, not after their
            # batches (a stop or an error: their results are not wanted any more)
            from .worker import stop_flights
            stop_flights()
            # the workers' threads, cut short, are cancelled by the close: Dask logs that as
            # errors with tracebacks, which say nothing about the campaign
            for name_ in ("distributed", "distributed.worker", "distributed.core"):
                logging.getLogger(name_).setLevel(logging.CRITICAL)
        if client is not None:
            # (so does asyncio, for a comm's future that timed out while the client closes:
            # "Future exception was never retrieved ... TimeoutError", seen once in six runs
            # after every flight was stored)
            logging.getLogger("asyncio").setLevel(logging.CRITICAL)
            with contextlib.suppress(Exception):
                client.close(timeout=10)
        if cluster is not None:
            with contextlib.suppress(Exception):
                cluster.close(timeout=10)
        if bus is not None:
            bus.close()
        db.close()
        for sig, h in previous.items():
            signal.signal(sig, h)


def _open_existing(args, what: str) -> CampaignDB | int:
    """The campaign database of ``--db``, or the exit code: 2 when there is none or the file is
    not a campaign database (a bad argument), 1 when it cannot be read."""
    if not args.db.is_file():
        print(f"{PROG} {what}: error: argument --db: no database {args.db}", file=sys.stderr)
        return 2
    try:
        return CampaignDB(args.db, lock=False)
    except NotACampaignDB as exc:
        print(f"{PROG} {what}: error: argument --db: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:  # e.g. a database of an older version
        print(f"{PROG} {what}: error: {exc}", file=sys.stderr)
        return 1
    except sqlite3.Error as exc:
        print(f"{PROG} {what}: error: {exc}", file=sys.stderr)
        return 1


def cmd_status(args) -> int:
    db = _open_existing(args, "status")
    if isinstance(db, int):
        return db
    try:
        names = db.campaigns()
        if not names:
            print("no campaign in the database")
        for name in names:
            c = db.counts(db.grid(name))  # the flights its last run flew, from the database
            print(f"{name}: {c['done']}/{c['total']} done ({c['ok']} ok, {c['diverged']} "
                  f"diverged, {counted(c['fault'], 'controller fault')}), {c['failed']} did "
                  f"not finish (flown again by the next "
                  f"run), {c['missing']} not flown yet; 'qball-campaign report' judges them")
            changed = code_changes(db.code_record(name))
            if changed:
                print(f"{name}: note: {stale_note(changed)}")
    finally:
        db.close()
    return 0


def cmd_report(args) -> int:
    db = _open_existing(args, "report")
    if isinstance(db, int):
        return db
    try:
        names = db.campaigns()
        if not names:
            print(f"{PROG} report: error: no campaign in {args.db} yet", file=sys.stderr)
            return 1
        name = args.name or names[-1]
        if name not in names:
            print(f"{PROG} report: error: no campaign {name!r} in {args.db} (have: "
                  f"{', '.join(names) or 'none'})", file=sys.stderr)
            return 1
        table, summary = write_report(db, name, args.out, plots=args.plots)
        print(table)
        if summary.get("code_changes"):
            print(f"{PROG} report: note: campaign {name}: {stale_note(summary['code_changes'])}",
                  file=sys.stderr)
        return _judged("report", summary, db.counts(db.grid(name)),
                       "'qball-campaign run' with the campaign's command flies the rest")
    finally:
        db.close()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = ca.parse_or_code(parser, argv)
    if isinstance(args, int):  # --help (0) or a usage error (2)
        return args
    if args.command is None:
        parser.print_usage(sys.stderr)
        print(f"{PROG}: error: a command is required (run, status, report)", file=sys.stderr)
        return 2
    level = getattr(args, "log_level", "WARNING")
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if level not in ("DEBUG", "INFO"):  # Dask's own chatter (the failure rows say what failed)
        os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "error")  # read at its import
        logging.getLogger("distributed").setLevel(logging.ERROR)
    return {"run": cmd_run, "status": cmd_status, "report": cmd_report}[args.command](args)


def cli() -> None:
    """The console script: :func:`main`, then exit without waiting for threads a controller
    of the user's own left running (:func:`qball_common.cliargs.exit_console`)."""
    from qball_common.cliargs import exit_console
    exit_console(PROG, main())


if __name__ == "__main__":
    cli()
