"""The paper's experiment campaign: Bks / Adp / RBF-IBKS on the helix in weak and strong wind.

``qball-experiment paper`` flies every (controller, wind, seed) combination headless and
in-process (:func:`qball_flights.inprocess.fly_paper`) on a process pool, then writes

* ``results.csv``: one row per flight with all its metrics;
* ``summary.json``: mean, sample standard deviation and 95 % confidence interval of the mean
  (Student t) over the seeds of every (controller, wind) and metric, next to the paper's
  Tables 2-4, plus the orderings, the paired-seed comparison Rbf <= Adp, the Bks/Adp and
  Adp/Rbf error ratios and the swing-control on/off comparison of Fig. 13;
* ``table.md``: the same as Markdown (also printed);
* ``readme_results.md``: the README's results block (:func:`results_block`): the X/Y/Z table
  with confidence intervals and the paper's values, the ordering, the swing with and without
  swing control, failed flights and saturation, between markers naming the command;
* ``fig04`` ... ``fig13`` PNG figures equivalent to the paper's, from the seed-0 flights.

Definitions (MODEL.md section 3): the error is r_d - r of the vehicle position, "mean |error|"
is the mean over the control-rate samples of |error| per axis in the windows [5, 35] s (the
whole helix, including the abrupt start at 5 s) and [15, 35] s (wind on); the swing is the
total rope angle from the vertical, arccos(cos alpha cos beta), only while the rope carries the
payload. Statistics skip diverged flights (a non-finite state, or the simulator stopped the
flight) and flights whose controller of the user's own failed (a controller fault: the built-in
flew on, so their numbers are not the controller's); their numbers are reported next to every
group.

Every flight gets a verdict (:func:`gcs_tools.verdict.flight_verdict` with
:class:`gcs_tools.verdict.FlightLimits`, through :func:`qball_flights.inprocess.flight_verdict`:
diverged, a controller fault, mean |error| X/Y or Z, saturation or swing above its limit over
[5, 35] s). The rows carry ``failed`` and ``failure`` (the reasons), every
group its ``n_failed``, every table a "failed" column, and the summary the list of failed
flights; ``qball-experiment paper`` exits with code 1 when a flight failed. Failed flights that
did not diverge stay in the statistics (leaving them out would flatter the means).

The statistics (:func:`summarise`), the table (:func:`markdown_table`) and the README block
(:func:`results_block`) are pure functions of the per-flight rows, so they are tested without
flying. ``qball-experiment readme`` runs the command the README's block names and puts the
fresh block in its place (``--check``: only compare).
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import logging
import math
import os
import sys
import time
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from gcs_tools.figures import group_key, paper_figures_problem, write_paper_figures
from gcs_tools.verdict import CONTROLLER_FAULT, FlightLimits
from qball_common import cliargs as ca
from qball_common.jsonable import write_json
from qball_common.paper import (PAPER_DURATION_S, PAPER_MEAN_ABS_ERR_M, PAPER_TABLES,
                                WIND_LEVELS_M_S, WIND_ONSET_S)
from qball_common.controllers import CONTROLLER_LABELS, CONTROLLERS  # noqa: F401 (re-exported)
from qball_common.controllers import check_controller_spec, is_external
from qball_flights.inprocess import flight_verdict  # a controller fault fails a flight too
from qball_flights.inprocess_api import fly_paper, plot_arrays

log = logging.getLogger(__name__)

__all__ = [
    "CONTROLLERS",
    "PAPER_MEAN_ABS_ERR_M",
    "FlightSpec",
    "fly_one",
    "flight_row",
    "flight_specs",
    "main",
    "markdown_table",
    "replace_results_block",
    "results_block",
    "results_block_argv",
    "results_command",
    "row_order",
    "run_flights",
    "stats",
    "summarise",
]

#: Controller variants, in the paper's table order (CONTROLLERS, CONTROLLER_LABELS):
#: qball_common.controllers.
#: Wind levels the in-process scenario knows ("none" has no paper numbers).
WIND_NAMES: tuple[str, ...] = tuple(WIND_LEVELS_M_S)
AXES = ("x", "y", "z")
#: Metric windows: key suffix -> label.
WINDOWS = {"5_35": "[5, 35] s", "15_35": "[15, 35] s"}
#: Window of the paper comparison, the orderings and the acceptance bounds.
PRIMARY_WINDOW = "5_35"
#: ``--onset smooth``: helix start smoothed over this many seconds.
SMOOTH_ONSET_S = 2.0
ONSETS_S = {"paper": 0.0, "smooth": SMOOTH_ONSET_S}

#: Columns that identify a flight (the rest of a row are metrics).
ID_COLUMNS = ("controller", "wind", "seed", "swing_control", "onset_s", "estimator",
              "diverged", "controller_fault", "error", "failed", "failure")

_PAPER_ORDER = ("rbf", "adp", "bks")  # the paper's claim: Rbf < Adp < Bks
#: The README's results block as a run renders it (:func:`results_block`).
README_RESULTS = "readme_results.md"
#: ``qball-experiment readme``: the file whose block it regenerates by default.
DEFAULT_README = Path("README.md")


# ---------------------------------------------------------------------------------------------
# flights


@dataclasses.dataclass(frozen=True)
class FlightSpec:
    """One flight of the campaign (picklable: it crosses the process boundary)."""
    controller: str
    wind: str
    seed: int
    swing_control: bool = True
    onset_s: float = 0.0
    estimator: str = "observer"
    keep_log: bool = False  # return the time series for the figures (seed 0 only)


def flight_specs(controllers: Sequence[str], winds: Sequence[str], seeds: int, *,
                 onset_s: float = 0.0, estimator: str = "observer",
                 swing_compare: bool = True) -> list[FlightSpec]:
    """Every (controller, wind, seed) flight, plus rbf without swing control for every wind and
    seed when ``swing_compare`` (and rbf is among the controllers). Seed 0 keeps its log."""
    variants = [(c, True) for c in controllers]
    if swing_compare and "rbf" in controllers:
        variants.append(("rbf", False))
    return [FlightSpec(c, w, s, sw, onset_s, estimator, keep_log=(s == 0))
            for c, sw in variants for w in winds for s in range(seeds)]


def fly_one(spec: FlightSpec) -> tuple[dict, dict | None]:
    """Fly one flight (the pool's work item). Returns the result row (identification + all
    metrics) and, when ``spec.keep_log``, the arrays for the figures."""
    flight = fly_paper(spec.controller, spec.wind, spec.seed, onset_s=spec.onset_s,
                       swing_control=spec.swing_control, estimator=spec.estimator)
    row = flight_row(spec, flight.metrics, flight.log.error or "")
    return row, (plot_arrays(flight) if spec.keep_log else None)


def flight_row(spec: FlightSpec, metrics: dict, error: str) -> dict:
    """The result row of one flight from its :func:`flight_metrics` (also used by
    ``qball-campaign``, whose flights come back from other processes, so that both build
    their tables from the same rows)."""
    metrics = dict(metrics)
    diverged = bool(metrics.pop("diverged", False))
    if "controller_fault" in metrics:
        fault = bool(metrics.pop("controller_fault"))
    else:  # metrics of an older version (a campaign's database): "diverged" held the fault too
        fault = isinstance(error, str) and error.startswith(CONTROLLER_FAULT)
        diverged = diverged and not fault
    row = {"controller": spec.controller, "wind": spec.wind, "seed": spec.seed,
           "swing_control": spec.swing_control, "onset_s": spec.onset_s,
           "estimator": spec.estimator, "diverged": diverged, "controller_fault": fault,
           "error": error}
    row.update(metrics)
    verdict = flight_verdict(row)
    row["failed"] = verdict.failed
    row["failure"] = "; ".join(verdict.reasons)
    return row


def row_order(row: dict) -> tuple:
    """Sort key of the result rows: controller, swing control on first, wind, seed."""
    c = row["controller"]
    return (CONTROLLERS.index(c) if c in CONTROLLERS else len(CONTROLLERS),
            not row["swing_control"],
            WIND_NAMES.index(row["wind"]) if row["wind"] in WIND_NAMES else len(WIND_NAMES),
            row["seed"])


def ignore_interrupts() -> None:
    """In a worker process: Ctrl-C (SIGINT to the whole process group) is the parent's to
    handle; it ends the workers (each printed a KeyboardInterrupt traceback before)."""
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_flights(specs: Sequence[FlightSpec], jobs: int = 1, progress: bool = True,
                flight_timeout_s: float | None = None) -> tuple[list[dict], dict[str, dict]]:
    """Fly ``specs`` on ``jobs`` worker processes (spawned; each imports the flight stack once
    and keeps it for all its flights). Returns the rows (sorted by controller, wind, seed) and
    the kept logs by :func:`group_key`. ``flight_timeout_s``: the wall-time bound of a flight
    of a controller of one's own (default :data:`ISOLATED_FLIGHT_TIMEOUT_S`)."""
    from tqdm import tqdm

    rows: list[dict] = []
    logs: dict[str, dict] = {}
    bar = tqdm(total=len(specs), desc="flights", unit="flight", file=sys.stderr,
               disable=(None if progress else True), dynamic_ncols=True)

    def collect(result: tuple[dict, dict | None]) -> None:
        row, arrays = result
        rows.append(row)
        if arrays is not None:
            if row["controller_fault"]:  # the figures say when the built-in took over
                arrays = dict(arrays, controller_fault=row["error"])
            logs[group_key(row["controller"], row["wind"], row["swing_control"])] = arrays
        bar.update(1)

    try:
        jobs = max(1, min(jobs, len(specs)))
        if any(is_external(spec.controller) for spec in specs):
            _fly_isolated(specs, jobs, collect,
                          ISOLATED_FLIGHT_TIMEOUT_S if flight_timeout_s is None
                          else flight_timeout_s)
        elif jobs == 1:
            for spec in specs:
                collect(fly_one(spec))
        else:
            import multiprocessing as mp

            chunk = max(1, min(8, math.ceil(len(specs) / (4 * jobs))))
            with mp.get_context("spawn").Pool(jobs, initializer=ignore_interrupts) as pool:
                for result in pool.imap_unordered(fly_one, specs, chunksize=chunk):
                    collect(result)
    finally:
        bar.close()
    rows.sort(key=row_order)
    return rows, logs


#: wall-time bound of one flight flown in a flight process (a controller of one's own that
#: hangs, or needs hours, fails its flight instead of the run)
ISOLATED_FLIGHT_TIMEOUT_S = 600.0


def _fly_isolated(specs: Sequence[FlightSpec], jobs: int, collect,
                  timeout_s: float = ISOLATED_FLIGHT_TIMEOUT_S) -> None:
    """Fly ``specs`` in flight processes (:class:`~qball_experiments.campaign.worker.
    FlightProcess`, one per job, each reused from flight to flight), as a campaign flies them:
    the runs with a controller of one's own, whose code (a C extension, ``os._exit``) can end
    the process that flies it. A flight whose process dies or that runs longer than
    ``timeout_s`` of wall time is a failed flight with the reason, and the others fly
    on (a pool's worker that died would hang the pool; one flight process would end the run).
    The flights and their rows are the same as in-process."""
    import queue
    import threading

    from qball_experiments.campaign.worker import (FlightProcess, FlightProcessDied,
                                                   FlightTimeout, died_result)

    todo: queue.SimpleQueue = queue.SimpleQueue()
    for spec in specs:
        todo.put(spec)
    done: queue.SimpleQueue = queue.SimpleQueue()
    stop = threading.Event()

    processes = [FlightProcess() for _ in range(jobs)]

    def work(fp: FlightProcess) -> None:
        try:
            while not stop.is_set():
                try:
                    spec = todo.get_nowait()
                except queue.Empty:
                    return
                job = {"controller": spec.controller, "wind": spec.wind, "seed": spec.seed,
                       "onset_s": spec.onset_s, "swing_control": spec.swing_control,
                       "estimator": spec.estimator}
                try:
                    r = fp.fly(job, spec.keep_log, timeout_s)
                except FlightProcessDied as exc:  # a controller fault, as in a campaign
                    r = died_result(exc, spec.controller)
                except FlightTimeout as exc:
                    r = {"status": "error", "error": f"{type(exc).__name__}: {exc}",
                         "metrics": {}, "arrays": None}
                done.put((spec, r))
        except BaseException as exc:  # noqa: BLE001 - said by the main thread
            done.put((None, exc))
        finally:
            fp.close()

    threads = [threading.Thread(target=work, args=(fp,), name=f"flight-{k}", daemon=True)
               for k, fp in enumerate(processes)]
    for t in threads:
        t.start()
    try:
        for _ in range(len(specs)):
            while True:  # (a bounded wait, so that Ctrl-C is taken at once)
                try:
                    spec, r = done.get(timeout=0.5)
                    break
                except queue.Empty:
                    continue
            if spec is None:
                raise r
            row = flight_row(spec, r["metrics"], r["error"])  # (judged with the error)
            arrays = None
            if r.get("arrays") is not None:
                with np.load(io.BytesIO(r["arrays"])) as z:
                    arrays = {k: z[k] for k in z.files}
            collect((row, arrays))
    finally:
        stop.set()
        for fp in processes:  # a flight still flying (Ctrl-C, an error) is ended with it
            fp.close()
        for t in threads:
            t.join(10.0)


# ---------------------------------------------------------------------------------------------
# statistics (pure)


def _t975(dof: int) -> float:
    """Two-sided 95 % Student-t quantile."""
    from scipy.stats import t

    return float(t.ppf(0.975, dof))


def stats(values: Iterable[float]) -> dict:
    """n, mean, sample std (ddof = 1) and the 95 % confidence interval of the mean
    (mean -/+ t(0.975, n - 1) std / sqrt(n)) of the finite values. Undefined entries are None
    (std and CI need n >= 2)."""
    v = np.array([float(x) for x in values], dtype=float)
    v = v[np.isfinite(v)]
    n = int(v.size)
    out = {"n": n, "mean": None, "std": None, "ci95_low": None, "ci95_high": None,
           "min": None, "max": None}
    if n == 0:
        return out
    mean = float(v.mean())
    out.update(mean=mean, min=float(v.min()), max=float(v.max()))
    if n >= 2:
        std = float(v.std(ddof=1))
        half = _t975(n - 1) * std / math.sqrt(n)
        out.update(std=std, ci95_low=mean - half, ci95_high=mean + half)
    return out


def _metric_names(rows: Sequence[dict]) -> list[str]:
    """Numeric metric columns in first-seen order."""
    names: list[str] = []
    for r in rows:
        for k, v in r.items():
            if (k not in ID_COLUMNS and k not in names and isinstance(v, (int, float))
                    and not isinstance(v, bool)):
                names.append(k)
    return names


def _by_seed(rows: Sequence[dict], key: str, metric: str) -> dict[int, float]:
    """metric per seed of one group, flights of the statistics (:func:`_counted_in_stats`)
    with a finite value only."""
    out = {}
    for r in rows:
        if group_key(r["controller"], r["wind"], r["swing_control"]) != key \
                or not _counted_in_stats(r):
            continue
        v = r.get(metric)
        if isinstance(v, (int, float)) and math.isfinite(v):
            out[int(r["seed"])] = float(v)
    return out


def _counted_in_stats(row: dict) -> bool:
    """Whether a flight's numbers enter the statistics: neither diverged nor flown on by the
    built-in after a controller fault (its numbers are not its controller's)."""
    return not row["diverged"] and not row.get("controller_fault", False)


def paired_fraction_le(rows: Sequence[dict], key_a: str, key_b: str, metric: str) -> dict:
    """Fraction of the seeds flown by both groups (neither diverged nor faulted) where
    a <= b."""
    a = _by_seed(rows, key_a, metric)
    b = _by_seed(rows, key_b, metric)
    seeds = sorted(set(a) & set(b))
    wins = sum(1 for s in seeds if a[s] <= b[s])
    return {"n_pairs": len(seeds), "n_le": wins,
            "fraction": (wins / len(seeds)) if seeds else None}


def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or b == 0:
        return None
    return a / b


def summarise(rows: Sequence[dict], limits: FlightLimits = FlightLimits()) -> dict:
    """Statistics over seeds of every group and metric, and the paper comparison.

    ``rows``: one dict per flight with the :data:`ID_COLUMNS` (at least controller, wind, seed,
    swing_control, diverged) and numeric metrics named like :func:`flight_metrics`'s
    (``mean_abs_err_x_5_35_m``, ``swing_rms_5_35_deg``, ``saturated_fraction`` ...).

    Returns ``{"groups", "comparisons", "swing_compare", "paper", "diverged_flights",
    "controller_fault_flights", "failed_flights", "limits"}``:

    * ``groups[key]``: controller, wind, swing_control, n_flights, n_diverged,
      n_controller_fault, n_failed (the verdict of every row, judged here with ``limits`` from
      its metrics, so rows from any source count alike) and ``metrics[name]`` =
      :func:`stats` over the seeds that neither diverged nor had a controller fault;
    * ``comparisons[wind][window][axis]``: the mean of each controller, the paper's value,
      whether Rbf < Adp < Bks holds (None unless all three flew), Bks/Adp and Adp/Rbf ratios of
      the means (and the paper's), and the paired-seed fractions Rbf <= Adp and Adp <= Bks;
    * ``swing_compare[wind][window]``: rbf RMS swing with and without swing control, the ratio
      off/on of the means and the statistics of the per-seed ratios.
    """
    metrics = _metric_names(rows)
    groups: dict[str, dict] = {}
    members: dict[str, list[dict]] = {}
    failed: list[str] = []
    n_failed: dict[str, int] = {}
    for r in rows:
        key = group_key(r["controller"], r["wind"], r["swing_control"])
        members.setdefault(key, []).append(r)
        verdict = flight_verdict(r, limits)
        n_failed[key] = n_failed.get(key, 0) + int(verdict.failed)
        if verdict.failed:
            failed.append(f"{key} seed {r['seed']}: {'; '.join(verdict.reasons)}")
    for key, rs in members.items():
        ok = [r for r in rs if _counted_in_stats(r)]
        groups[key] = {
            "controller": rs[0]["controller"], "wind": rs[0]["wind"],
            "swing_control": bool(rs[0]["swing_control"]),
            "n_flights": len(rs), "n_diverged": sum(bool(r["diverged"]) for r in rs),
            "n_controller_fault": sum(bool(r.get("controller_fault")) and not r["diverged"]
                                      for r in rs),
            "n_failed": n_failed[key],
            "metrics": {m: stats(r.get(m, math.nan) for r in ok) for m in metrics},
        }

    def mean_of(key: str, metric: str) -> float | None:
        g = groups.get(key)
        return None if g is None or metric not in g["metrics"] else g["metrics"][metric]["mean"]

    winds = [w for w in WIND_NAMES if any(g["wind"] == w for g in groups.values())]
    winds += sorted({g["wind"] for g in groups.values()} - set(winds))
    comparisons: dict = {}
    for wind in winds:
        comparisons[wind] = {}
        for win in WINDOWS:
            comparisons[wind][win] = {}
            for ax in AXES:
                metric = f"mean_abs_err_{ax}_{win}_m"
                means = {c: mean_of(group_key(c, wind), metric)
                         for c in _controllers_of(groups.values())
                         if group_key(c, wind) in groups}
                paper = PAPER_MEAN_ABS_ERR_M.get(ax, {}).get(wind, {})
                have_all = all(means.get(c) is not None for c in _PAPER_ORDER)
                ordering = (bool(means["rbf"] < means["adp"] < means["bks"]) if have_all
                            else None)
                paired = (paired_fraction_le(rows, group_key("rbf", wind),
                                             group_key("adp", wind), metric)
                          if "rbf" in means and "adp" in means else None)
                paired_ab = (paired_fraction_le(rows, group_key("adp", wind),
                                                group_key("bks", wind), metric)
                             if "adp" in means and "bks" in means else None)
                comparisons[wind][win][ax] = {
                    "metric": metric,
                    "mean": means,
                    "paper": dict(paper),
                    "rbf_lt_adp_lt_bks": ordering,
                    "paper_rbf_lt_adp_lt_bks": (bool(paper["rbf"] < paper["adp"] < paper["bks"])
                                                if paper else None),
                    "bks_over_adp": _ratio(means.get("bks"), means.get("adp")),
                    "adp_over_rbf": _ratio(means.get("adp"), means.get("rbf")),
                    "paper_bks_over_adp": _ratio(paper.get("bks"), paper.get("adp")),
                    "paper_adp_over_rbf": _ratio(paper.get("adp"), paper.get("rbf")),
                    "paired_rbf_le_adp": paired,
                    "paired_adp_le_bks": paired_ab,
                }

    swing_compare: dict = {}
    for wind in winds:
        on_key, off_key = group_key("rbf", wind, True), group_key("rbf", wind, False)
        if on_key not in groups or off_key not in groups:
            continue
        swing_compare[wind] = {}
        for win in WINDOWS:
            entry = {}
            for what in ("rms", "max"):
                metric = f"swing_{what}_{win}_deg"
                on, off = mean_of(on_key, metric), mean_of(off_key, metric)
                a, b = _by_seed(rows, off_key, metric), _by_seed(rows, on_key, metric)
                per_seed = [a[s] / b[s] for s in sorted(set(a) & set(b)) if b[s] > 0]
                entry[what] = {"metric": metric, "on_deg": on, "off_deg": off,
                               "off_over_on": _ratio(off, on),
                               "paired_off_over_on": stats(per_seed)}
            swing_compare[wind][win] = entry

    def named(r: dict) -> str:
        return (f"{group_key(r['controller'], r['wind'], r['swing_control'])} seed {r['seed']}"
                + (f": {r['error']}" if r.get("error") else ""))

    diverged = [named(r) for r in rows if r["diverged"]]
    faults = [named(r) for r in rows if r.get("controller_fault") and not r["diverged"]]
    return {
        "groups": groups,
        "comparisons": comparisons,
        "swing_compare": swing_compare,
        "paper": {"mean_abs_err_m": PAPER_MEAN_ABS_ERR_M, "tables": PAPER_TABLES},
        "diverged_flights": diverged,
        "controller_fault_flights": faults,
        "failed_flights": failed,
        "limits": limits.as_dict(),
    }


# ---------------------------------------------------------------------------------------------
# Markdown (pure)


def _f(v: float | None, digits: int = 4) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _pm(st: dict | None, digits: int = 4) -> str:
    """"mean ± std" (just the mean when the std is undefined)."""
    if not st or st.get("mean") is None:
        return "–"
    if st.get("std") is None:
        return _f(st["mean"], digits)
    return f"{st['mean']:.{digits}f} ± {st['std']:.{digits}f}"


def _yn(b: bool | None) -> str:
    return "–" if b is None else ("yes" if b else "no")


def _label(g: dict) -> str:
    name = CONTROLLER_LABELS.get(g["controller"], g["controller"])
    return name if g["swing_control"] else f"{name} (swing control off)"


def _failed_cell(g: dict | None) -> str:
    """"failed/flights" of a group ("–" when the group was not flown)."""
    return "–" if g is None else f"{g.get('n_failed', 0)}/{g['n_flights']}"


def markdown_table(summary: dict) -> str:
    """The summary as Markdown: per-axis error tables next to the paper's Tables 2-4, swing and
    saturation, orderings and ratios, paired-seed comparison, swing control on/off."""
    groups = summary["groups"]
    comparisons = summary["comparisons"]
    winds = list(comparisons)
    lines: list[str] = []
    add = lines.append
    run = summary.get("run", {})
    add("# Paper reproduction: Bks / Adp / RBF-IBKS on the helix in wind")
    add("")
    if run:
        ramp_s = run.get("onset_s", 0.0)
        start = ("an abrupt helix start at 5 s" if not ramp_s else
                 f"the helix from 5 s, its speed ramped up over {ramp_s:g} s")
        add(f"Seeds per (controller, wind): {run.get('seeds', '?')}; reference: "
            f"{run.get('onset', '?')} ({start}); "
            f"estimator: {run.get('estimator', '?')}; {run.get('flights', '?')} flights.")
    add("Mean |error| = mean over the samples of |r_d - r| per axis in the window, as "
        "mean ± std over seeds (m); swing = total rope angle from the vertical. "
        "Paper values: its Tables 2-4 (\"average error\", window not stated).")
    lim = summary.get("limits")
    if lim:
        add(f"Failed flight: diverged, a controller fault, or over [{lim['window_s'][0]:g}, "
            f"{lim['window_s'][1]:g}] s mean |error| X or Y > {lim['max_mean_abs_err_xy_m']:g} m, Z > "
            f"{lim['max_mean_abs_err_z_m']:g} m, saturated > "
            f"{100 * lim['max_saturated_fraction']:g} % of the steps or swing > "
            f"{lim['max_swing_deg']:g} deg (swing only while the rope carries the payload).")
    add("")
    for ax in AXES:
        add(f"## Mean |error| {ax.upper()} (paper {PAPER_TABLES[ax]}), m")
        add("")
        add("| wind | controller | paper | " + " | ".join(WINDOWS.values()) + " | failed |")
        add("|---|---|---|" + "---|" * len(WINDOWS) + "---|")
        for wind in winds:
            for c in _controllers_of(groups.values()):
                g = groups.get(group_key(c, wind))
                if g is None:
                    continue
                paper = PAPER_MEAN_ABS_ERR_M.get(ax, {}).get(wind, {}).get(c)
                cells = [_pm(g["metrics"].get(f"mean_abs_err_{ax}_{w}_m")) for w in WINDOWS]
                add(f"| {wind} | {_label(g)} | {_f(paper)} | " + " | ".join(cells)
                    + f" | {_failed_cell(g)} |")
        add("")
    add("## Swing and saturation")
    add("")
    add("| wind | controller | max swing [5, 35] s, deg | RMS swing [5, 35] s, deg | "
        "RMS swing [15, 35] s, deg | saturated fraction | flights | diverged | failed |")
    add("|---|---|---|---|---|---|---|---|---|")
    for wind in winds:
        for key, g in groups.items():
            if g["wind"] != wind:
                continue
            m = g["metrics"]
            add(f"| {wind} | {_label(g)} | {_pm(m.get('swing_max_5_35_deg'), 2)} | "
                f"{_pm(m.get('swing_rms_5_35_deg'), 2)} | {_pm(m.get('swing_rms_15_35_deg'), 2)} | "
                f"{_pm(m.get('saturated_fraction'), 4)} | {g['n_flights']} | {g['n_diverged']} | "
                f"{g.get('n_failed', 0)} |")
    add("")
    add("## Orderings and ratios of the mean errors (X and Y)")
    add("")
    add("| wind | window | axis | Rbf < Adp < Bks | Bks/Adp (paper) | Adp/Rbf (paper) | "
        "Rbf <= Adp, paired seeds | failed (Bks, Adp, Rbf) |")
    add("|---|---|---|---|---|---|---|---|")
    for wind in winds:
        for win, wlabel in WINDOWS.items():
            for ax in ("x", "y"):
                cmp_ = comparisons[wind][win][ax]
                fails = ", ".join(_failed_cell(groups.get(group_key(c, wind)))
                                  for c in CONTROLLERS)
                p = cmp_["paired_rbf_le_adp"]
                paired = ("–" if not p or p["fraction"] is None
                          else f"{p['fraction']:.2f} ({p['n_le']}/{p['n_pairs']})")
                add(f"| {wind} | {wlabel} | {ax.upper()} | {_yn(cmp_['rbf_lt_adp_lt_bks'])} | "
                    f"{_f(cmp_['bks_over_adp'], 2)} ({_f(cmp_['paper_bks_over_adp'], 2)}) | "
                    f"{_f(cmp_['adp_over_rbf'], 2)} ({_f(cmp_['paper_adp_over_rbf'], 2)}) | "
                    f"{paired} | {fails} |")
    add("")
    if summary.get("swing_compare"):
        add("## Swing control on/off (Rbf, paper Fig. 13)")
        add("")
        add("| wind | window | RMS swing on, deg | RMS swing off, deg | off/on | "
            "off/on per seed | max swing on, deg | max swing off, deg | failed on, off |")
        add("|---|---|---|---|---|---|---|---|---|")
        for wind, per_win in summary["swing_compare"].items():
            for win, e in per_win.items():
                r, mx = e["rms"], e["max"]
                add(f"| {wind} | {WINDOWS.get(win, win)} | {_f(r['on_deg'], 2)} | "
                    f"{_f(r['off_deg'], 2)} | {_f(r['off_over_on'], 2)} | "
                    f"{_pm(r['paired_off_over_on'], 2)} | {_f(mx['on_deg'], 2)} | "
                    f"{_f(mx['off_deg'], 2)} | "
                    f"{_failed_cell(groups.get(group_key('rbf', wind, True)))}, "
                    f"{_failed_cell(groups.get(group_key('rbf', wind, False)))} |")
        add("")
    if summary.get("failed_flights"):
        add("## Failed flights")
        add("")
        for d in summary["failed_flights"]:
            add(f"- {d}")
        add("")
    if summary.get("diverged_flights"):
        add("## Diverged flights")
        add("")
        for d in summary["diverged_flights"]:
            add(f"- {d}")
        add("")
    if summary.get("controller_fault_flights"):
        add("## Flights whose controller failed (the built-in flew on; left out of the "
            "statistics)")
        add("")
        for d in summary["controller_fault_flights"]:
            add(f"- {d}")
        add("")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# README results block (pure)

#: The README's results block sits between these markers; the opening one names the command
#: that rendered it (``qball-experiment readme`` reads it there and runs it again).
RESULTS_BEGIN = "<!-- results: "
RESULTS_END = "<!-- /results -->"
#: Swing figures of the block, Rbf with and without swing control: (label, metric). A metric
#: that no group has is left out, so a new swing metric only needs a line here.
RESULTS_SWING: tuple[tuple[str, str], ...] = (
    ("RMS", f"swing_rms_{PRIMARY_WINDOW}_deg"),
    ("max", f"swing_max_{PRIMARY_WINDOW}_deg"),
    ("dynamic RMS", f"swing_dyn_rms_{PRIMARY_WINDOW}_deg"),
    ("dynamic max", f"swing_dyn_max_{PRIMARY_WINDOW}_deg"),
    ("quasi-static RMS", f"swing_qs_rms_{PRIMARY_WINDOW}_deg"),
)
_ESTIMATOR_TEXT = {"observer": "the autopilot's estimator from sensor frames",
                   "truth": "the simulator's state as the estimate"}
_ONSET_TEXT = {"paper": "the paper's abrupt helix start",
               "smooth": f"the helix start smoothed over {SMOOTH_ONSET_S:g} s"}


def results_command(run: dict) -> str:
    """The ``qball-experiment paper`` command of a run (``summary["run"]``), with the options
    that shape the results block and ``--jobs``; the output options (``--out``, ``--quiet``,
    ``--no-plots``) leave the block as it is and are not named."""
    words = ["qball-experiment", "paper", "--seeds", str(run["seeds"])]
    if list(run["controllers"]) != list(CONTROLLERS):
        words += ["--controllers", ",".join(run["controllers"])]
    if list(run["winds"]) != ["weak", "strong"]:
        words += ["--wind", ",".join(run["winds"])]
    if run["onset"] != "paper":
        words += ["--onset", run["onset"]]
    if run["estimator"] != "observer":
        words += ["--estimator", run["estimator"]]
    if not run["swing_compare"] and "rbf" in run["controllers"]:
        words += ["--no-swing-compare"]
    words += ["--jobs", str(run["jobs"])]
    return " ".join(words)


def _pm_ci(st: dict | None, digits: int) -> str:
    """"mean ± std [CI low, CI high]" of :func:`stats` (what is defined of it)."""
    if not st or st.get("ci95_low") is None:
        return _pm(st, digits)
    return (f"{_pm(st, digits)} [{st['ci95_low']:.{digits}f}, "
            f"{st['ci95_high']:.{digits}f}]")


def _span(values: Sequence[float], digits: int, unit: str = "") -> str:
    """"low–high" of the values ("v" when they are all equal at ``digits``)."""
    lo, hi = f"{min(values):.{digits}f}", f"{max(values):.{digits}f}"
    return (lo if lo == hi else f"{lo}–{hi}") + unit


def _count_of(n_true: int, n: int) -> str:
    return f"{n_true} of {n}"


def results_block(summary: dict) -> str:
    """The README's results block, markers included, from a :func:`summarise` summary with its
    ``run``: per wind and controller the X/Y/Z mean |error| over [5, 35] s (mean ± std over
    the seeds, the 95 % confidence interval of the mean, the paper's value, failed flights);
    Rbf against the paper; the ordering Rbf < Adp < Bks with the paired seeds; the swing with
    and without swing control; the failed flights and the saturated steps. Every figure comes
    from the summary (no wall time: it is not the same twice)."""
    groups = summary["groups"]
    comparisons = summary["comparisons"]
    run = summary["run"]
    win = PRIMARY_WINDOW
    wlabel = WINDOWS[win]
    winds = list(comparisons)
    controllers = _controllers_of(groups.values())
    lines: list[str] = []
    add = lines.append
    n_flights = sum(g["n_flights"] for g in groups.values())
    add(f"{RESULTS_BEGIN}{results_command(run)} -->")
    swing_off = (" including Rbf without swing control" if run.get("swing_compare") else "")
    add(f"`{results_command(run)}`: {run['seeds']} seed{'' if run['seeds'] == 1 else 's'} "
        f"per (controller, wind), {n_flights} flight{'' if n_flights == 1 else 's'}"
        f"{swing_off}; "
        f"{_ONSET_TEXT.get(run['onset'], run['onset'])}, "
        f"{_ESTIMATOR_TEXT.get(run['estimator'], run['estimator'])}. Mean |error| over "
        f"{wlabel} (m): mean ± std over the seeds [95 % confidence interval of the mean] "
        "(the paper's value, its Tables 2-4):")
    add("")
    add("| wind | controller | X | Y | Z | failed |")
    add("|---|---|---|---|---|---|")
    for wind in winds:
        for c in controllers:
            g = groups.get(group_key(c, wind))
            if g is None:
                continue
            cells = []
            for ax in AXES:
                cell = _pm_ci(g["metrics"].get(f"mean_abs_err_{ax}_{win}_m"), 5)
                paper = PAPER_MEAN_ABS_ERR_M.get(ax, {}).get(wind, {}).get(c)
                cells.append(cell if paper is None else f"{cell} ({_f(paper)})")
            add(f"| {wind} | {_label(g)} | " + " | ".join(cells) + f" | {_failed_cell(g)} |")
    add("")

    # Rbf against the paper's Rbf, every column
    below, below_ci, cols, worst = 0, 0, 0, []
    for wind in winds:
        g = groups.get(group_key("rbf", wind))
        for ax in AXES:
            paper = PAPER_MEAN_ABS_ERR_M.get(ax, {}).get(wind, {}).get("rbf")
            st = g["metrics"].get(f"mean_abs_err_{ax}_{win}_m") if g else None
            if paper is None or not st or st.get("mean") is None:
                continue
            cols += 1
            below += int(st["mean"] < paper)
            high = st["ci95_high"] if st.get("ci95_high") is not None else st["mean"]
            below_ci += int(high < paper)
            if ax == "z":
                worst.append(f"{st['max']:.5f} m ({wind}; paper {_f(paper)} m)")
    if cols:
        add(f"* Rbf below the paper's Rbf in {_count_of(below, cols)} columns (X, Y, Z; "
            f"{' and '.join(winds)} wind), the upper end of the confidence interval too in "
            f"{_count_of(below_ci, cols)}; Z on its worst seed: {', '.join(worst)}.")

    # ordering and paired seeds
    def cases(axes: Sequence[str], windows: Sequence[str]) -> list[dict]:
        return [comparisons[w][wi][ax] for w in winds for wi in windows for ax in axes]

    xy = [c for c in cases(("x", "y"), tuple(WINDOWS)) if c["rbf_lt_adp_lt_bks"] is not None]
    z = [c for c in cases(("z",), (win,)) if c["rbf_lt_adp_lt_bks"] is not None]
    if xy:
        n_xy = sum(bool(c["rbf_lt_adp_lt_bks"]) for c in xy)
        n_z = sum(bool(c["rbf_lt_adp_lt_bks"]) for c in z)
        primary = cases(("x", "y"), (win,))
        paired = []
        for name, key in (("Rbf ≤ Adp", "paired_rbf_le_adp"), ("Adp ≤ Bks", "paired_adp_le_bks")):
            ps = [c[key] for c in primary if c.get(key) and c[key]["n_pairs"]]
            if ps:
                counts = [p["n_le"] for p in ps]
                lo, hi = min(counts), max(counts)
                paired.append(f"{name} on {lo if lo == hi else f'{lo}–{hi}'} of "
                              f"{max(p['n_pairs'] for p in ps)}")
        bks_adp = [c["bks_over_adp"] for c in primary if c["bks_over_adp"] is not None]
        adp_rbf = [c["adp_over_rbf"] for c in primary if c["adp_over_rbf"] is not None]
        add(f"* Ordering of the means Rbf < Adp < Bks: in X and Y in {_count_of(n_xy, len(xy))}"
            f" cases ({' and '.join(winds)} wind, {' and '.join(WINDOWS.values())}), in Z "
            f"over {wlabel} in {_count_of(n_z, len(z))}. Paired seeds, X and Y over "
            f"{wlabel}: {', '.join(paired)}; Bks/Adp {_span(bks_adp, 2)}, Adp/Rbf "
            f"{_span(adp_rbf, 2)}.")

    # swing with and without swing control
    swing_rows = []
    for wind in winds:
        on = groups.get(group_key("rbf", wind, True))
        off = groups.get(group_key("rbf", wind, False))
        if on is None or off is None:
            continue
        for label, metric in RESULTS_SWING:
            a, b = on["metrics"].get(metric), off["metrics"].get(metric)
            if not a or not b or a.get("mean") is None or b.get("mean") is None:
                continue
            ratio = _ratio(b["mean"], a["mean"])
            per = summary.get("swing_compare", {}).get(wind, {}).get(win, {})
            per_seed = next((e["paired_off_over_on"] for e in per.values()
                             if e.get("metric") == metric), None)
            swing_rows.append(f"| {wind} | {label} | {_pm_ci(a, 2)} | {_pm_ci(b, 2)} | "
                              f"{_f(ratio, 2)} | {_pm(per_seed, 2)} |")
    if swing_rows:
        add("")
        add(f"Swing of the payload while the rope carries it, Rbf, over {wlabel} (deg), "
            f"mean ± std [95 % confidence interval]: the total rope angle (RMS, max), the "
            f"dynamic swing about the rope's quasi-static direction (where the payload would "
            f"hang in equilibrium with its drag and the reference's acceleration) and that "
            f"direction's own angle, the floor no controller removes (docs/MODEL.md 3.3):")
        add("")
        add("| wind | swing | with swing control | without | without/with (means) | "
            "without/with, per seed |")
        add("|---|---|---|---|---|---|")
        lines.extend(swing_rows)
        add("")

    # failed flights and saturation
    n_failed = sum(g.get("n_failed", 0) for g in groups.values())
    n_div = sum(g["n_diverged"] for g in groups.values())
    n_fault = sum(g.get("n_controller_fault", 0) for g in groups.values())
    of_them = [f"{n_div} of them diverged"] if n_div else []
    of_them += [f"{n_fault} of them with a controller fault"] if n_fault else []
    add(f"* Failed flights (README \"Flight verdicts\"): {n_failed} of {n_flights}"
        + "".join(f", {x}" for x in of_them) + (":" if n_failed else "."))
    for d in summary.get("failed_flights", []):
        add(f"  * {d}")
    sat = [g["metrics"]["saturated_fraction"] for g in groups.values()
           if g["metrics"].get("saturated_fraction", {}).get("mean") is not None]
    if sat:
        add(f"* Saturated steps (a control limit active): "
            f"{_span([100 * s['mean'] for s in sat], 2, ' %')} on average per group, at most "
            f"{max(100 * s['max'] for s in sat):.2f} % in one flight.")
    add(RESULTS_END)
    return "\n".join(lines)


def results_block_span(text: str) -> tuple[int, int]:
    """Start and end offsets of the results block (markers included) in ``text``; ValueError
    when it has none, or not exactly one."""
    start = text.find(RESULTS_BEGIN)
    if start < 0 or text.find(RESULTS_BEGIN, start + 1) >= 0:
        raise ValueError(f"no single results block ({RESULTS_BEGIN.strip()} ... -->)")
    end = text.find(RESULTS_END, start)
    if end < 0:
        raise ValueError(f"the results block has no closing {RESULTS_END}")
    return start, end + len(RESULTS_END)


def results_block_argv(text: str) -> list[str]:
    """The arguments after ``qball-experiment`` of the command the results block in ``text``
    names (``["paper", "--seeds", "100", ...]``)."""
    import shlex

    start, _ = results_block_span(text)
    head = text[start + len(RESULTS_BEGIN):text.index("\n", start)]
    words = shlex.split(head.removesuffix("-->"))
    if words[:2] != ["qball-experiment", "paper"]:
        raise ValueError(f"the results block names {' '.join(words[:2])!r}, not "
                         "'qball-experiment paper'")
    return words[1:]


def replace_results_block(text: str, block: str) -> str:
    """``text`` with its results block replaced by ``block``."""
    start, end = results_block_span(text)
    return text[:start] + block + text[end:]


# ---------------------------------------------------------------------------------------------
# output files


def write_csv(rows: Sequence[dict], path: Path) -> None:
    columns = list(ID_COLUMNS) + _metric_names(rows)
    with open(path, "w", encoding="utf-8", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in columns})


# ---------------------------------------------------------------------------------------------
# command line


_Parser = ca.OneLineParser


def _controllers_of(groups: Iterable[dict]) -> list[str]:
    """The controllers of the groups: the built-ins in the paper's table order, then the
    user's own (``module:Name``) in first-seen order."""
    seen = {g["controller"] for g in groups}
    return [c for c in CONTROLLERS if c in seen] + sorted(seen - set(CONTROLLERS))


def _controller_names(text: str) -> list[str]:
    """``--controllers``: comma-separated built-in names (any case) and ``module:Name``."""
    names: list[str] = []
    for name in (s.strip() for s in text.split(",")):
        if not name:
            continue
        if not is_external(name):
            name = name.lower()
        try:
            check_controller_spec(name)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"unknown controller {name!r}; choose from {', '.join(CONTROLLERS)} or "
                "module:Name") from None
        if name not in names:
            names.append(name)
    if not names:
        raise argparse.ArgumentTypeError(f"no controller given; choose from "
                                         f"{', '.join(CONTROLLERS)} or module:Name")
    return names


def _names(valid: Sequence[str], what: str):
    def parse(text: str) -> list[str]:
        names: list[str] = []
        for name in (s.strip().lower() for s in text.split(",")):
            if not name:
                continue
            if name not in valid:
                raise argparse.ArgumentTypeError(
                    f"unknown {what} {name!r}; choose from {', '.join(valid)}")
            if name not in names:
                names.append(name)
        if not names:
            raise argparse.ArgumentTypeError(f"no {what} given; choose from {', '.join(valid)}")
        return names
    return parse


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="qball-experiment",
        description="Experiment campaigns of the QBall2 + payload flight stack, flown headless "
                    "in-process.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    p = sub.add_parser(
        "paper", help="the paper's Tables 2-4 and Figs. 4-13 over many seeds",
        description="Fly the paper's scenario (take-off, helix from 5 s, wind from 15 s, 35 s) "
                    "for every controller, wind level and seed; write results.csv, "
                    "summary.json, table.md and the figures to --out. Exit code 1 when a "
                    "flight failed: diverged, a controller fault, or error, saturation or "
                    "swing over its limit (README \"Flight verdicts\"; the outputs are still written).")
    p.add_argument("--seeds", type=ca.int_in(1, 10_000, "a number of seeds in 1..10000"),
                   default=20, metavar="N",
                   help="turbulence seeds 0 .. N-1 per (controller, wind) (default: %(default)s)")
    p.add_argument("--controllers", type=_controller_names,
                   default=list(CONTROLLERS), metavar="LIST",
                   help=f"comma-separated, of {', '.join(CONTROLLERS)} (default: all) and "
                        "controllers of your own, module:Name or path/to/file.py:Name "
                        "(autopilot.control.external)")
    p.add_argument("--wind", type=_names(WIND_NAMES, "wind level"), default=["weak", "strong"],
                   metavar="LIST",
                   help=f"comma-separated, of {', '.join(WIND_NAMES)} (default: weak,strong)")
    p.add_argument("--onset", choices=tuple(ONSETS_S), default="paper",
                   help="paper: the paper's abrupt helix start at 5 s; smooth: "
                        f"{SMOOTH_ONSET_S:g} s smoothed onset (default: %(default)s)")
    p.add_argument("--estimator", choices=("observer", "truth"), default="observer",
                   help="observer: the autopilot's estimator from sensor frames; truth: the "
                        "simulator state (default: %(default)s)")
    p.add_argument("--no-swing-compare", dest="swing_compare", action="store_false",
                   help="skip the rbf flights without swing control (Fig. 13 on/off ratio)")
    p.add_argument("--jobs", type=ca.int_in(1, 256, "a number of jobs in 1..256"),
                   default=os.cpu_count() or 1, metavar="N",
                   help="worker processes (default: the number of CPUs, %(default)s)")
    p.add_argument("--flight-timeout", type=ca.float_in(1.0, 86400.0),
                   default=ISOLATED_FLIGHT_TIMEOUT_S, metavar="S",
                   help="wall seconds a flight of a controller of your own may take before it "
                        "is failed and the others fly on (default %(default)g)")
    p.add_argument("--out", type=Path, default=Path("results") / "paper", metavar="DIR",
                   help="output directory (default: %(default)s)")
    p.add_argument("--no-plots", dest="plots", action="store_false",
                   help="do not draw the figures")
    p.add_argument("--quiet", action="store_true",
                   help="no progress bar and no table on stdout")
    r = sub.add_parser(
        "readme", help="regenerate README's results block with the command it names",
        description="Run the qball-experiment paper command named in FILE's results block "
                    f"({RESULTS_BEGIN}COMMAND -->) and replace the block with the one it "
                    f"renders ({README_RESULTS}). Exit code 1 when a flight failed or, with "
                    "--check, when the block differs from the fresh run.")
    r.add_argument("file", nargs="?", type=Path, default=DEFAULT_README, metavar="FILE",
                   help="the Markdown file with the block (default: %(default)s)")
    r.add_argument("--check", action="store_true",
                   help="only compare the block with a fresh run (print the difference)")
    r.add_argument("--out", type=Path, default=Path("results") / "readme", metavar="DIR",
                   help="output directory of the run (default: %(default)s)")
    return parser


def run_paper(args: argparse.Namespace) -> int:
    from qball_flights.inprocess_api import load_problem_elsewhere

    for c in args.controllers:
        # checked in a Python process of its own: the instance the check makes (its
        # __init__, a thread it starts) stays out of this one, which only shares flights out
        why = load_problem_elsewhere(c)
        if why is not None:
            print(f"qball-experiment paper: error: --controllers: {why}", file=sys.stderr)
            return 2
    out_dir: Path = args.out
    if out_dir.exists() and not out_dir.is_dir():
        print(f"qball-experiment paper: error: --out {out_dir} exists and is not a directory",
              file=sys.stderr)
        return 2
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"qball-experiment paper: error: --out {out_dir}: {exc.strerror or exc}",
              file=sys.stderr)
        return 2
    onset_s = ONSETS_S[args.onset]
    specs = flight_specs(args.controllers, args.wind, args.seeds, onset_s=onset_s,
                         estimator=args.estimator, swing_compare=args.swing_compare)
    if args.swing_compare and "rbf" not in args.controllers:
        print("note: swing-control comparison needs rbf in --controllers; skipped",
              file=sys.stderr)
    jobs = max(1, min(args.jobs, len(specs)))
    t0 = time.perf_counter()
    rows, logs = run_flights(specs, jobs, progress=not args.quiet,
                             flight_timeout_s=args.flight_timeout)
    flight_wall_s = time.perf_counter() - t0

    summary = summarise(rows)
    summary["run"] = {
        "seeds": args.seeds, "controllers": args.controllers, "winds": args.wind,
        "onset": args.onset, "onset_s": onset_s, "estimator": args.estimator,
        "swing_compare": bool(args.swing_compare and "rbf" in args.controllers),
        "flights": len(rows), "jobs": jobs, "duration_s": PAPER_DURATION_S,
        "wind_onset_s": WIND_ONSET_S, "primary_window": PRIMARY_WINDOW,
        "flight_wall_time_s": round(flight_wall_s, 2),
    }
    table = markdown_table(summary)
    write_csv(rows, out_dir / "results.csv")
    write_json(summary, out_dir / "summary.json")
    (out_dir / "table.md").write_text(table + "\n", encoding="utf-8")
    (out_dir / README_RESULTS).write_text(results_block(summary) + "\n", encoding="utf-8")
    if not args.quiet:
        print(table)
    written = [out_dir / n for n in ("table.md", README_RESULTS, "results.csv", "summary.json")]
    if args.plots:
        figures = write_paper_figures(logs, args.wind, out_dir)
        if not figures:
            why = paper_figures_problem(logs, args.wind) or "none of the figures applies"
            print(f"note: no figures written: {why}", file=sys.stderr)
        written += figures
    from qball_common.wording import counted
    print(f"{counted(len(rows), 'flight')} in {flight_wall_s:.1f} s with "
          f"{counted(jobs, 'job')}; wrote {counted(len(written), 'file')} to {out_dir}",
          file=sys.stderr)
    if summary["failed_flights"]:
        print(f"{counted(len(summary['failed_flights']), 'flight')} failed: "
              + " | ".join(summary["failed_flights"]), file=sys.stderr)
        return 1
    return 0


def run_readme(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    """``qball-experiment readme``: run the command the file's results block names (output to
    ``--out``, no figures) and put the block it renders in place of the old one, or with
    ``--check`` only compare them. Exit code 1 when a flight failed (the block is still
    written and lists them) or, with ``--check``, when the blocks differ."""
    import difflib

    path: Path = args.file
    try:
        text = path.read_text(encoding="utf-8")
        argv = results_block_argv(text)
    except (OSError, ValueError) as exc:
        print(f"qball-experiment readme: error: {path}: {getattr(exc, 'strerror', None) or exc}",
              file=sys.stderr)
        return 2
    try:
        paper_args = parser.parse_args(argv + ["--out", str(args.out), "--quiet", "--no-plots"])
    except SystemExit:
        print(f"qball-experiment readme: error: {path}: the results block names a command "
              f"qball-experiment cannot run: {' '.join(argv)}", file=sys.stderr)
        return 2
    print(f"qball-experiment {' '.join(argv)} (results block of {path})", file=sys.stderr)
    load_before = os.getloadavg()[0]
    t0 = time.perf_counter()
    rc = run_paper(paper_args)
    wall_s = time.perf_counter() - t0
    if rc == 2:
        return rc
    block = (args.out / README_RESULTS).read_text(encoding="utf-8").rstrip("\n")
    try:  # the file as it is now: edited while the flights ran, the edits stay
        text = path.read_text(encoding="utf-8")
        start, end = results_block_span(text)
    except (OSError, ValueError) as exc:
        print(f"qball-experiment readme: error: {path}: {getattr(exc, 'strerror', None) or exc}",
              file=sys.stderr)
        return 2
    print(f"the command took {wall_s:.1f} s wall (load average {load_before:.1f} before, "
          f"{os.getloadavg()[0]:.1f} after)", file=sys.stderr)
    if args.check:
        if text[start:end] != block:
            sys.stderr.writelines(difflib.unified_diff(
                text[start:end].splitlines(keepends=True), (block + "\n").splitlines(True),
                f"{path} (committed)", "fresh run"))
            print(f"\nqball-experiment readme: the results block of {path} differs from a "
                  "fresh run", file=sys.stderr)
            return 1
        print(f"the results block of {path} is the fresh run's", file=sys.stderr)
        return rc
    new_text = replace_results_block(text, block)
    if new_text != text:
        path.write_text(new_text, encoding="utf-8")
    print(f"{'rewrote' if new_text != text else 'unchanged:'} the results block of {path}",
          file=sys.stderr)
    return rc


def main(argv: list[str] | None = None) -> int:
    parser = _build_parser()
    args = ca.parse_or_code(parser, argv)
    if isinstance(args, int):  # --help (0) or a usage error (2)
        return args
    if args.command is None:
        print("qball-experiment: error: a command is required (paper or readme; see --help)",
              file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from gcs_tools.errors import sigterm_interrupts
    try:
        with sigterm_interrupts():  # a CI job's SIGTERM interrupts as Ctrl-C does
            if args.command == "readme":
                return run_readme(args, parser)
            return run_paper(args)
    except KeyboardInterrupt:
        # the worker processes are ended (the pool's, the flight processes); what was flown
        # is not written: a table of part of the seeds would read as the whole
        print("qball-experiment: interrupted (no tables written)", file=sys.stderr)
        return 130


def cli() -> None:
    """The console script: :func:`main`, then exit without waiting for threads a controller
    of the user's own left running (:func:`qball_common.cliargs.exit_console`)."""
    from qball_common.cliargs import exit_console
    exit_console("qball-experiment", main())


if __name__ == "__main__":
    cli()
