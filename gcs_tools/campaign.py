"""``qball-campaign``: Monte Carlo campaigns of in-process flights on Dask distributed.

    qball-campaign run --grid paper --seeds 100 --db campaign.sqlite --out DIR
    qball-campaign run --grid paper --seeds 100 --scheduler tcp://HOST:8786 --db ... --out ...
    qball-campaign status --db campaign.sqlite
    qball-campaign report --db campaign.sqlite --out DIR

A *grid* (controllers x wind levels x gust settings x seeds x parameter sweeps, see
:func:`load_grid`) expands into flights, one headless in-process flight each
(:func:`gcs_tools.inprocess.fly_paper`). ``run`` sends the flights that the database does not
hold yet, a few per task, to a Dask cluster: an embedded ``LocalCluster`` (one single-threaded
worker per core, each driving its flight process) by default, or any running cluster
(``--scheduler`` / ``--scheduler-file``: ``dask scheduler`` + ``dask worker``, SSH, SLURM,
Kubernetes ...). The scheduling, the re-run of the tasks of a lost worker and the transport
are Dask's; this module owns the grid, the flight identity, the store and the report.

Guarantees (each has an integration test):

* **Stored once.** A flight's id is (controller, wind, seed, hash of everything else that
  defines it) (:func:`flight_id`). Results are stored under it, so a flight that Dask re-runs
  after a lost worker, or that another campaign in the same file already flew, is stored once.
* **Resumable.** ``run`` on an existing database flies only the flights without a result
  (failed flights are flown again; ok and diverged ones never).
* **Bounded flights.** Every flight runs in a child process of the Dask worker thread
  (:class:`FlightProcess`): a flight that exceeds ``--flight-timeout`` wall seconds is killed
  and recorded as a failure row (the flight's id, the reason, the worker); a flight that raises
  is recorded the same way. Neither stops the other flights.
* **Flat memory.** At most a few tasks per worker thread are in flight; results stream into
  SQLite as each task finishes.

The campaign's progress may be published on the zenoh bus (``--zenoh``) for
``qball-gcs monitor --bus``: ``qball/campaign/<name>/status``, schema
``qball.campaign.status/1``.
"""
from __future__ import annotations

import argparse
import asyncio
import contextlib
import csv
import hashlib
import io
import itertools
import json
import logging
import math
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Sequence

from qball_common import cliargs as ca
from qball_common.controllers import CONTROLLERS

log = logging.getLogger(__name__)

PROG = "qball-campaign"
SCHEMA_STATUS = "qball.campaign.status/1"
DB_SCHEMA_VERSION = "2"
KEY_ROOT = "qball/campaign"

WINDS = ("none", "weak", "strong")
ESTIMATORS = ("observer", "truth")
GUST_FIELDS = ("start_s", "peak_m_s", "direction_to_deg", "rise_s", "hold_s")
#: Metrics of the cell table (and plots), from :func:`gcs_tools.inprocess.flight_metrics`.
TABLE_METRICS = (("mean_abs_err_x_5_35_m", "mean abs err x [5,35] s, m", 4),
                 ("mean_abs_err_y_5_35_m", "mean abs err y [5,35] s, m", 4),
                 ("mean_abs_err_z_5_35_m", "mean abs err z [5,35] s, m", 4),
                 ("swing_rms_5_35_deg", "RMS swing [5,35] s, deg", 2),
                 ("saturated_fraction", "saturated fraction", 4))
#: ``ok`` and ``diverged`` are final; ``error`` (the flight raised, its process died, or Dask
#: gave up on its task) and ``timeout`` are failure rows, flown again by the next ``run``.
FLIGHT_STATUSES = ("ok", "diverged", "error", "timeout")
FINAL_STATUSES = ("ok", "diverged")
#: Default wall-time bound of one flight (a 35 s paper flight takes 0.1-0.5 s on one core).
DEFAULT_FLIGHT_TIMEOUT_S = 120.0
#: Bound on starting a flight process (interpreter, imports, loading the compiled kernels;
#: compiling them on a cold cache takes about a minute on a loaded core).
FLIGHT_PROCESS_START_S = 600.0

__all__ = ["CampaignDB", "FlightProcess", "Grid", "GridError", "cell_label", "expand",
           "fly_batch", "fly_job", "flight_id", "load_grid", "main", "write_report"]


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
    ``swing_compare``: also fly rbf without swing control in every wind and gust setting (the
    extra flights of ``qball-experiment paper``'s Fig. 13 comparison).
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
    swing_compare: bool = False

    def to_dict(self) -> dict:
        return {"controllers": list(self.controllers), "wind": list(self.wind),
                "seeds": self.seeds, "seed_start": self.seed_start,
                "gusts": {n: g for n, g in self.gusts},
                "sweep": {k: list(v) for k, v in self.sweep},
                "swing_control": self.swing_control, "onset_s": self.onset_s,
                "estimator": self.estimator, "duration_s": self.duration_s,
                "swing_compare": self.swing_compare}

    @property
    def n_cells(self) -> int:
        variants = len(self.controllers) + (1 if self.swing_compare and "rbf" in
                                            self.controllers else 0)
        n = variants * len(self.wind) * len(self.gusts)
        for _, v in self.sweep:
            n *= len(v)
        return n

    @property
    def n_flights(self) -> int:
        return self.n_cells * self.seeds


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
    for k in ("swing_control", "swing_compare"):
        if k in d:
            if not isinstance(d[k], bool):
                raise GridError(f"{k} must be true or false")
            kw[k] = d[k]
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
            try:
                import tomllib
            except ImportError:  # Python 3.10: the same parser as the tomli package
                import tomli as tomllib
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
    variants = [(c, grid.swing_control) for c in grid.controllers]
    if grid.swing_compare and "rbf" in grid.controllers:
        variants.append(("rbf", False))
    for c, swing in variants:
        for w in grid.wind:
            for gname, gust in grid.gusts:
                for combo in combos:
                    spec = {"controller": c, "wind": w, "gust_name": gname, "gust": gust,
                            "swing_control": swing, "onset_s": grid.onset_s,
                            "estimator": grid.estimator, "duration_s": grid.duration_s,
                            "gains": {}, "sim": {}}
                    for k, v in zip(keys, combo, strict=True):
                        _apply_sweep(spec, k, v)
                    cells.append(spec)
    for seed in range(grid.seed_start, grid.seed_start + grid.seeds):
        for cell in cells:
            yield {**cell, "seed": seed}


def flight_id(spec: dict) -> str:
    """Identity of a flight: ``CONTROLLER-WIND-sSEED-HASH``, the hash over everything else
    that defines the flight (gust, sweep values, swing control, onset, estimator, duration;
    not its labels), so two campaigns that contain the same flight share its result."""
    rest = {k: v for k, v in spec.items()
            if k not in ("gust_name", "controller", "wind", "seed")}
    h = hashlib.sha256(_canonical(rest).encode()).hexdigest()[:12]
    return f"{spec['controller']}-{spec['wind']}-s{int(spec['seed'])}-{h}"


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


def is_plain(spec: dict, grid: Grid) -> bool:
    """The paper's scenario (no gust, no parameter change, the paper's 35 s, the grid's
    onset and estimator): ``qball-experiment paper``'s table and figures apply."""
    return (spec.get("gust") is None and not spec.get("gains") and not spec.get("sim")
            and spec.get("onset_s", 0.0) == grid.onset_s
            and spec.get("estimator", "observer") == grid.estimator
            and spec.get("duration_s", 35.0) == 35.0)


def validate_grid(grid: Grid) -> None:
    """Build every cell's gains and simulator config once: GridError names a bad entry."""
    from autopilot.control.params import variant_gains
    from gcs_tools import inprocess
    from sitl.params import ConfigError

    seen = set()
    # expand() is seed-major: the first seed has every cell
    for spec in itertools.islice(expand(grid), grid.n_cells):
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
# one flight, in a child process of the Dask worker
# =============================================================================================

def _plain_number(v):
    """numpy scalars -> Python (NaN kept: the CSV shows it as the experiment's does)."""
    if hasattr(v, "item") and not isinstance(v, (list, dict)):
        return v.item()
    return v


def fly_job(spec: dict, keep_log: bool = False) -> dict:
    """Fly one flight headless and in-process; returns ``{"status", "error", "metrics",
    "wall_s", "arrays"}``: status ok / diverged / error (an exception becomes a failure row,
    never an exception of the caller). ``metrics`` are :func:`flight_metrics`'s, in its order,
    ``diverged`` included; ``arrays`` (``keep_log``) the compressed time series of the
    experiment's figures."""
    from gcs_tools.experiment import plot_arrays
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
        metrics = {k: _plain_number(v) for k, v in flight.metrics.items()}
        out = {"status": "diverged" if metrics.get("diverged") else "ok",
               "error": flight.log.error or "", "metrics": metrics, "arrays": None}
        if keep_log:
            import numpy as np

            buf = io.BytesIO()
            np.savez_compressed(buf, **plot_arrays(flight))
            out["arrays"] = buf.getvalue()
        del flight
    except Exception as exc:  # noqa: BLE001 - a bad flight must not stop the others
        out = {"status": "error", "error": f"{type(exc).__name__}: {exc}", "metrics": {},
               "arrays": None}
    out["wall_s"] = time.perf_counter() - t0
    return out


def flight_process_main(rx_fd: int, tx_fd: int) -> None:
    """Body of a :class:`FlightProcess` child: load the flight kernels, say ready, then fly
    every (spec, keep_log) received and send back its result, until the parent's end of the
    pipe closes (the worker finished, or died: the child never outlives it by more than the
    flight it is flying)."""
    from multiprocessing.connection import Connection

    rx = Connection(rx_fd, writable=False)
    tx = Connection(tx_fd, readable=False)
    from gcs_tools.inprocess import fly_paper

    fly_paper("rbf", "weak", 0, duration_s=0.2)  # load (or compile) the kernels
    tx.send(("ready", os.getpid()))
    while True:
        try:
            spec, keep_log = rx.recv()
        except (EOFError, OSError):
            return
        try:
            tx.send(fly_job(spec, keep_log))
        except (BrokenPipeError, OSError):
            return


class FlightTimeout(Exception):
    """A flight ran longer than the per-flight timeout."""


class FlightProcessDied(Exception):
    """The flight process exited (crashed, was killed) while flying."""


class FlightProcess:
    """One child process that flies flights for one worker thread.

    Why a child: a flight is one compiled loop that cannot be interrupted from Python, so the
    only way to bound it is to kill the process flying it. The child is started once (about
    1-3 s: interpreter, imports, cached kernels) and reused; after a timeout or a crash the
    next flight starts a new one. It talks over two pipes (``multiprocessing.connection``
    framing) and exits when the parent's end closes.
    """

    def __init__(self, start_timeout_s: float = FLIGHT_PROCESS_START_S):
        self.start_timeout_s = start_timeout_s
        self.proc: subprocess.Popen | None = None
        self._rx = self._tx = None

    def _start(self) -> None:
        from multiprocessing.connection import Connection

        p2c_r, p2c_w = os.pipe()
        c2p_r, c2p_w = os.pipe()
        code = (f"from gcs_tools.campaign import flight_process_main; "
                f"flight_process_main({p2c_r}, {c2p_w})")
        try:
            self.proc = subprocess.Popen([sys.executable, "-c", code], pass_fds=(p2c_r, c2p_w),
                                         stdin=subprocess.DEVNULL)
        finally:
            os.close(p2c_r)
            os.close(c2p_w)
        self._tx = Connection(p2c_w, readable=False)
        self._rx = Connection(c2p_r, writable=False)
        try:
            if not self._rx.poll(self.start_timeout_s):
                raise FlightProcessDied(f"the flight process did not start within "
                                        f"{self.start_timeout_s:g} s")
            self._rx.recv()
        except (EOFError, OSError):
            code_ = self._reap()
            raise FlightProcessDied(f"the flight process exited while starting (exit code "
                                    f"{code_})") from None
        except FlightProcessDied:
            self._reap()
            raise

    def _reap(self) -> int | None:
        for c in (self._rx, self._tx):
            if c is not None:
                with contextlib.suppress(OSError):
                    c.close()
        self._rx = self._tx = None
        code = None
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.kill()
            code = self.proc.wait()
            self.proc = None
        return code

    def fly(self, spec: dict, keep_log: bool, timeout_s: float) -> dict:
        """The result of one flight (fly_job's dict); raises FlightTimeout (the child is
        killed) or FlightProcessDied."""
        if self.proc is None or self.proc.poll() is not None:
            self._reap()
            self._start()
        try:
            self._tx.send((spec, keep_log))
            if not self._rx.poll(timeout_s):
                self._reap()
                raise FlightTimeout(f"no result after {timeout_s:g} s (flight process killed)")
            return self._rx.recv()
        except (EOFError, OSError, BrokenPipeError):
            code = self._reap()
            raise FlightProcessDied(f"the flight process died while flying (exit code "
                                    f"{code})") from None

    def close(self) -> None:
        self._reap()


_local = threading.local()
_all_flight_processes: list[FlightProcess] = []
_fp_lock = threading.Lock()


def _flight_process() -> FlightProcess:
    fp = getattr(_local, "fp", None)
    if fp is None:
        fp = _local.fp = FlightProcess()
        with _fp_lock:
            if not _all_flight_processes:
                import atexit

                atexit.register(lambda: [f.close() for f in list(_all_flight_processes)])
            _all_flight_processes.append(fp)
    return fp


def _worker_id() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return f"{socket.gethostname()}:{os.getpid()}"


def fly_batch(items: list[tuple[str, dict, bool]], timeout_s: float) -> list[dict]:
    """The Dask task: fly ``items`` (flight id, spec, keep_log) one after the other in this
    thread's :class:`FlightProcess`. Never raises for a flight: each one's result or failure
    row (id, status, error, worker) is in the returned list."""
    worker = _worker_id()
    fp = _flight_process()
    out = []
    for fid, spec, keep_log in items:
        t0 = time.perf_counter()
        try:
            r = fp.fly(spec, keep_log, timeout_s)
        except FlightTimeout as exc:
            r = {"status": "timeout", "error": f"FlightTimeout: {exc}", "metrics": {},
                 "arrays": None, "wall_s": time.perf_counter() - t0}
        except FlightProcessDied as exc:
            r = {"status": "error", "error": f"FlightProcessDied: {exc}", "metrics": {},
                 "arrays": None, "wall_s": time.perf_counter() - t0}
        r["id"] = fid
        r["worker"] = worker
        out.append(r)
    return out


# =============================================================================================
# database
# =============================================================================================

class CampaignDB:
    """The campaign's SQLite store (one ``run`` per file at a time: a lock file enforces it).

    Tables: ``campaigns(name, grid, n_flights, created, updated)``; ``results(flight_id,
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

    def register(self, name: str, grid: Grid) -> None:
        """Create the campaign, or find it again (resume); another grid under the same name
        is a GridError."""
        gtext = _canonical(grid.to_dict())
        now = time.time()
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

    def grid(self, name: str) -> Grid:
        row = self.con.execute("SELECT grid FROM campaigns WHERE name=?", (name,)).fetchone()
        if row is None:
            raise KeyError(name)
        return grid_from_dict(json.loads(row[0]))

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
        out["done"] = out["ok"] + out["diverged"]
        out["failed"] = out["error"] + out["timeout"]
        return out

    def record(self, results: Iterable[dict]) -> tuple[int, int]:
        """Store results. A final result (ok / diverged) replaces a failure row, never another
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


# =============================================================================================
# running on Dask
# =============================================================================================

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
                from .bus_common import open_session

                self.session = open_session("client", [endpoint])
            except Exception as exc:  # noqa: BLE001 - zenoh.ZError: no router there
                log.warning("campaign progress not published: zenoh at %s: %s", endpoint, exc)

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
            self.session.put(self.key, json.dumps(msg).encode())

    def close(self) -> None:
        if self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()


def open_client(scheduler: str | None, scheduler_file: Path | None, workers: int):
    """A Dask client: of the cluster at ``scheduler`` / in ``scheduler_file``, or of a new
    LocalCluster of ``workers`` single-threaded workers (no dashboard: no port to collide
    with). Returns (client, cluster or None, description).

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
                           dashboard_address=None, silence_logs=logging.ERROR)
    return Client(cluster), cluster, f"local cluster, {workers} worker(s)"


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
    # the task by its importable name: under ``python -m gcs_tools.campaign`` this module is
    # __main__, whose functions Dask would have to pickle by value
    import gcs_tools.campaign as importable

    def submit_more() -> None:
        while len(pending) < window:
            chunk = next(source, None)
            if chunk is None:
                return
            fut = client.submit(importable.fly_batch, chunk, flight_timeout_s, pure=False)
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


def _onset_name(onset_s: float) -> str:
    from gcs_tools.experiment import ONSETS_S

    return next((k for k, v in ONSETS_S.items() if v == onset_s), f"{onset_s:g} s")


def write_paper_outputs(rows: list[dict], logs: dict[str, dict], grid: Grid, out_dir: Path,
                        *, plots: bool = True) -> tuple[str, dict, list[Path]]:
    """The plain-scenario flights as ``qball-experiment paper`` writes them (its own code:
    :func:`~gcs_tools.experiment.summarise`, ``markdown_table``, ``write_csv``,
    ``write_figures``): table.md, results.csv, summary.json and Figs. 4-13 in ``out_dir``.
    For the same flights the table and the CSV are the experiment's, byte for byte."""
    from gcs_tools.experiment import (markdown_table, row_order, summarise, write_csv,
                                      write_figures, write_json)

    out_dir.mkdir(parents=True, exist_ok=True)
    rows = sorted(rows, key=row_order)
    summary = summarise(rows)
    summary["run"] = {"seeds": grid.seeds, "onset": _onset_name(grid.onset_s),
                      "onset_s": grid.onset_s, "estimator": grid.estimator,
                      "flights": len(rows), "controllers": list(grid.controllers),
                      "winds": list(grid.wind), "swing_compare": grid.swing_compare}
    table = markdown_table(summary)
    write_csv(rows, out_dir / "results.csv")
    write_json(summary, out_dir / "summary.json")
    (out_dir / "table.md").write_text(table + "\n", encoding="utf-8")
    figures = write_figures(logs, list(grid.wind), out_dir) if plots and logs else []
    return table, summary, figures


def write_report(db: CampaignDB, name: str, out_dir: Path, *, plots: bool = True,
                 run_info: dict | None = None) -> tuple[str, dict]:
    """From the database: ``results.csv`` (every flight of the campaign: id, status, error,
    worker, metrics), ``table.md`` and ``summary.json`` (counts, failures, the cell table of
    every grid cell), ``campaign_*.png``; and in ``paper/`` the experiment's table, CSV,
    summary and figures of the plain-scenario flights (:func:`write_paper_outputs`). Returns
    (table markdown, summary)."""
    from gcs_tools.experiment import FlightSpec, flight_row, group_key, write_json

    out_dir.mkdir(parents=True, exist_ok=True)
    grid = db.grid(name)
    counts = db.counts(grid)
    cells: dict[str, dict] = {}
    metric_names: list[str] | None = None
    plain_rows: list[dict] = []
    logs: dict[str, dict] = {}
    failures: list[str] = []
    cols = ["flight_id", "cell", "controller", "wind", "gust", "seed", "status", "error",
            "worker", "wall_s"]
    with open(out_dir / "results.csv", "w", encoding="utf-8", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        header_written = False
        for spec in expand(grid):
            fid = flight_id(spec)
            res = db.result(fid)
            if res is None:
                continue
            status, error, metrics, worker, wall = res
            if metric_names is None and status in FINAL_STATUSES:
                metric_names = [m for m in metrics if m != "diverged"]
            if not header_written and metric_names is not None:
                w.writerow(cols + metric_names)
                header_written = True
            label = cell_label(spec)
            c = cells.setdefault(label, {"spec": cell_of(spec), "n_flights": 0,
                                         **{f"n_{s}": 0 for s in FLIGHT_STATUSES},
                                         "_vals": {m: [] for m, _, _ in TABLE_METRICS}})
            c["n_flights"] += 1
            c[f"n_{status}"] = c.get(f"n_{status}", 0) + 1
            if status == "ok":
                for m in c["_vals"]:
                    v = metrics.get(m)
                    if isinstance(v, (int, float)) and not isinstance(v, bool):
                        c["_vals"][m].append(float(v))
            if status not in FINAL_STATUSES:
                failures.append(f"{fid} ({label}, seed {spec['seed']}) on {worker or '?'}: "
                                f"{status}: {error}")
            if header_written:
                w.writerow([fid, label, spec["controller"], spec["wind"],
                            spec.get("gust_name", "none"), spec["seed"], status, error, worker,
                            "" if wall is None else f"{wall:.4f}"]
                           + [metrics.get(m, "") for m in metric_names])
            if is_plain(spec, grid) and status in FINAL_STATUSES:
                fs = FlightSpec(spec["controller"], spec["wind"], spec["seed"],
                                spec["swing_control"], spec["onset_s"], spec["estimator"])
                plain_rows.append(flight_row(fs, metrics, error or ""))
                if spec["seed"] == 0:
                    arrays = db.arrays(fid)
                    if arrays is not None:
                        logs[group_key(spec["controller"], spec["wind"],
                                       spec["swing_control"])] = arrays
        if not header_written:
            w.writerow(cols)
    for c in cells.values():
        c["metrics"] = _cell_stats(c.pop("_vals"))

    lines = [f"# Campaign {name}", ""]
    lines.append(f"{counts['done']} of {counts['total']} flights finished ({counts['ok']} ok, "
                 f"{counts['diverged']} diverged), {counts['failed']} failed "
                 f"({counts['error']} errors, {counts['timeout']} timeouts), "
                 f"{counts['missing']} not flown yet; {len(cells)} cell(s). Cells: mean ± "
                 f"sample std [95 % CI of the mean, Student t] over the seeds that finished "
                 f"without diverging.")
    lines.append("")
    lines.append("| cell | flights | diverged | failed | "
                 + " | ".join(lbl for _, lbl, _ in TABLE_METRICS) + " |")
    lines.append("|---|---|---|---|" + "---|" * len(TABLE_METRICS))
    for label, c in cells.items():
        lines.append(f"| {label} | {c['n_flights']} | {c['n_diverged']} | "
                     f"{c['n_error'] + c['n_timeout']} | "
                     + " | ".join(_fmt_stat(c["metrics"].get(m), d) for m, _, d in TABLE_METRICS)
                     + " |")
    lines.append("")
    if failures:
        lines.append("## Failed flights (flown again by the next run)")
        lines.append("")
        lines += [f"- {x}" for x in failures]
        lines.append("")
    summary: dict = {"campaign": name, "grid": grid.to_dict(), "counts": counts,
                     "cells": cells, "failures": failures}
    if plain_rows:
        ptable, psummary, figures = write_paper_outputs(plain_rows, logs, grid,
                                                        out_dir / "paper", plots=plots)
        summary["paper"] = {k: v for k, v in psummary.items() if k != "paper"}
        summary["paper_figures"] = [str(p) for p in figures]
        lines.append(ptable.replace("# Paper reproduction", "## Paper comparison (plain "
                                    "scenario; also in paper/)", 1))
    if run_info:
        summary["run"] = run_info
    table = "\n".join(lines)
    (out_dir / "table.md").write_text(table + "\n", encoding="utf-8")
    if plots:
        summary["figures"] = [str(p) for p in write_plots(cells, out_dir)]
    write_json(summary, out_dir / "summary.json")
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


_pos_int = ca.nonneg_int  # the shared argument types (qball_common.cliargs)
_pos_float = ca.positive_float


def _scheduler(text: str) -> str:
    t = text.strip()
    proto, sep, rest = t.partition("://")
    host, _, port = rest.rpartition(":")
    if not sep or proto not in ("tcp", "tls", "ws", "wss", "inproc", "ucx") or not host \
            or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected a Dask scheduler address like "
                                         f"tcp://HOST:8786, got {text!r}")
    return t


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
                       "resumes: finished flights are skipped, failed ones flown again. Exit "
                       "code 0 when every flight finished, 1 when some failed or the run was "
                       "stopped, 2 for a bad command line or grid.")
    r.add_argument("--grid", default="paper",
                   help="'paper' (Bks/Adp/Rbf x weak/strong, the paper's comparison) or a "
                        "TOML/JSON grid file (see the README) (default: %(default)s)")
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
    r.add_argument("--swing-compare", action="store_true", default=None,
                   help="also fly rbf without swing control in every wind (the paper's Fig. 13 "
                        "comparison, as qball-experiment paper does)")
    r.add_argument("--duration", type=_pos_float, default=None, metavar="S",
                   help="flight length, sim s (default 35, the paper's)")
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
    r.add_argument("--batch", type=_pos_int, default=0, metavar="N",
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
    if args.swing_compare:
        d["swing_compare"] = True
    if args.duration is not None:
        d["duration_s"] = args.duration
    return grid_from_dict(d)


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
    if args.scheduler_file is not None and not args.scheduler_file.is_file():
        print(f"{PROG} run: error: --scheduler-file {args.scheduler_file}: no such file",
              file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        db = CampaignDB(args.db)
    except (RuntimeError, sqlite3.Error) as exc:
        print(f"{PROG} run: error: {exc}", file=sys.stderr)
        return 1
    stop = threading.Event()
    previous = {}
    client = cluster = bus = None
    try:
        try:
            db.register(name, grid)
        except GridError as exc:
            print(f"{PROG} run: error: {exc}", file=sys.stderr)
            return 2
        counts = db.counts(grid)
        print(f"campaign {name}: {counts['total']} flights ({counts['done']} already done) in "
              f"{args.db}", file=sys.stderr)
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
            stats = run_campaign(db, name, grid, client, batch=args.batch,
                                 flight_timeout_s=args.flight_timeout, timeout_s=args.timeout,
                                 progress=not args.quiet, bus=bus, stop=stop)
            stats.cluster = where
        counts = db.counts(grid)
        finished = counts["done"] == counts["total"]
        if bus is not None:
            bus.publish(counts, 0, stats.flights_per_min_end_to_end,
                        "finished" if finished else "stopped", force=True)
        run_info = {k: getattr(stats, k) for k in RunStats.__dataclass_fields__}
        run_info["command_wall_s"] = round(time.monotonic() - t0, 3)
        table, _ = write_report(db, name, args.out, plots=args.plots, run_info=run_info)
        if not args.quiet:
            print(table)
        fpm = stats.flights_per_min_end_to_end
        print(f"campaign {name}: {counts['done']}/{counts['total']} done "
              f"({stats.flights_new} flown now, {stats.flights_resumed} resumed, "
              f"{counts['failed']} failed) in {stats.wall_s:.1f} s"
              + (f", {fpm:.0f} flights/min" if fpm else "") + f"; wrote {args.out}",
              file=sys.stderr)
        if not finished:
            print(f"{PROG} run: incomplete ({counts['done']}/{counts['total']}, "
                  f"{counts['failed']} failed); re-run the same command to fly the rest",
                  file=sys.stderr)
            return 1
        return 0
    finally:
        if client is not None:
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
    """The campaign database of ``--db``, or the exit code: 2 when there is none (a bad
    argument), 1 when it cannot be read."""
    if not args.db.is_file():
        print(f"{PROG} {what}: error: argument --db: no database {args.db}", file=sys.stderr)
        return 2
    try:
        return CampaignDB(args.db, lock=False)
    except (RuntimeError, sqlite3.Error) as exc:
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
            c = db.counts(db.grid(name))
            print(f"{name}: {c['done']}/{c['total']} done ({c['ok']} ok, {c['diverged']} "
                  f"diverged), {c['failed']} failed, {c['missing']} not flown yet")
    finally:
        db.close()
    return 0


def cmd_report(args) -> int:
    db = _open_existing(args, "report")
    if isinstance(db, int):
        return db
    try:
        names = db.campaigns()
        name = args.name or (names[-1] if names else None)
        if name not in names:
            print(f"{PROG} report: error: no campaign {name!r} in {args.db} (have: "
                  f"{', '.join(names) or 'none'})", file=sys.stderr)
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
        print(f"{PROG}: error: a command is required (run, status, report)", file=sys.stderr)
        return 2
    level = getattr(args, "log_level", "WARNING")
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if level not in ("DEBUG", "INFO"):  # Dask's own chatter (the failure rows say what failed)
        os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "error")  # read at its import
        logging.getLogger("distributed").setLevel(logging.ERROR)
    return {"run": cmd_run, "status": cmd_status, "report": cmd_report}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
