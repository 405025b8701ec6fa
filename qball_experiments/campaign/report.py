"""A campaign's report from its store: the cell table with confidence intervals over seeds, and
for the plain paper scenario the experiment's own table, CSV, summary and figures.
"""
from __future__ import annotations

import csv
from pathlib import Path

from qball_experiments.campaign.grid import (Grid, cell_label, cell_of, code_changes, expand,
                                             flight_id, is_plain)
from qball_experiments.campaign.store import CampaignDB, FINAL_STATUSES, FLIGHT_STATUSES

__all__ = ["TABLE_METRICS", "stale_note", "write_paper_outputs", "write_report"]

#: the end of the windows of the cell table's metrics (the paper's [5, 35] s), s
WINDOW_END_S = 35.0
#: Metrics of the cell table (and plots), from :func:`qball_flights.inprocess.flight_metrics`.
TABLE_METRICS = (("mean_abs_err_x_5_35_m", "mean abs err x [5,35] s, m", 4),
                 ("mean_abs_err_y_5_35_m", "mean abs err y [5,35] s, m", 4),
                 ("mean_abs_err_z_5_35_m", "mean abs err z [5,35] s, m", 4),
                 ("swing_rms_5_35_deg", "RMS swing [5,35] s, deg", 2),
                 ("saturated_fraction", "saturated fraction", 4))


def stale_note(changed: list[str]) -> str:
    """The note of ``status`` and ``report`` when a campaign's stored flights flew other code
    than the current files (:func:`.grid.code_changes`)."""
    return (f"the stored results were flown with code that differs from the current files "
            f"({'; '.join(changed)}); they are reported as flown, and 'qball-campaign run' with "
            f"the campaign's command flies the changed flights again with the current code")


def _cell_stats(values: dict[str, list[float]]) -> dict:
    from qball_experiments.experiment import stats

    return {m: stats(v) for m, v in values.items()}


def _fmt_stat(st: dict | None, digits: int) -> str:
    if not st or st.get("mean") is None:
        return "–"
    if st.get("std") is None:
        return f"{st['mean']:.{digits}f}"
    return (f"{st['mean']:.{digits}f} ± {st['std']:.{digits}f} "
            f"[{st['ci95_low']:.{digits}f}, {st['ci95_high']:.{digits}f}]")


def _onset_name(onset_s: float) -> str:
    from qball_experiments.experiment import ONSETS_S

    return next((k for k, v in ONSETS_S.items() if v == onset_s), f"{onset_s:g} s")


def write_paper_outputs(rows: list[dict], logs: dict[str, dict], grid: Grid, out_dir: Path,
                        *, plots: bool = True) -> tuple[str, dict, list[Path]]:
    """The plain-scenario flights as ``qball-experiment paper`` writes them (its own code:
    :func:`~qball_experiments.experiment.summarise`, ``markdown_table``, ``write_csv``,
    :func:`gcs_tools.figures.write_paper_figures`): table.md, results.csv, summary.json and
    Figs. 4-13 in ``out_dir``.
    For the same flights the table and the CSV are the experiment's, byte for byte."""
    from gcs_tools.figures import write_paper_figures
    from qball_common.jsonable import write_json
    from qball_experiments.experiment import markdown_table, row_order, summarise, write_csv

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
    figures = write_paper_figures(logs, list(grid.wind), out_dir) if plots and logs else []
    return table, summary, figures


def write_report(db: CampaignDB, name: str, out_dir: Path, *, plots: bool = True,
                 run_info: dict | None = None) -> tuple[str, dict]:
    """From the database: ``results.csv`` (every flight of the campaign: id, status, error,
    the flight verdict (``failed``, ``failure``: :func:`gcs_tools.verdict.flight_verdict`, as
    ``qball-experiment``'s CSV), worker, metrics), ``table.md`` and ``summary.json`` (counts,
    the flights that failed the verdict (``verdict``) and those that did not finish
    (``failures``), the cell table of every grid cell), ``campaign_*.png``; and in ``paper/`` the experiment's table, CSV,
    summary and figures of the plain-scenario flights (:func:`write_paper_outputs`). Returns
    (table markdown, summary)."""
    from gcs_tools.figures import group_key, write_cell_figures
    from qball_flights.inprocess import flight_verdict  # a controller fault fails a flight
    from qball_common.wording import counted
    from qball_common.jsonable import write_json
    from qball_experiments.experiment import FlightSpec, flight_row

    out_dir.mkdir(parents=True, exist_ok=True)
    grid = db.grid(name)
    counts = db.counts(grid)
    cells: dict[str, dict] = {}
    metric_names: list[str] | None = None
    plain_rows: list[dict] = []
    logs: dict[str, dict] = {}
    failures: list[str] = []
    verdict_failures: list[str] = []  # finished flights that failed the flight verdict
    cols = ["flight_id", "cell", "controller", "wind", "gust", "seed", "status", "error",
            "failed", "failure", "worker", "wall_s"]
    csv_rows: list[tuple[list, dict]] = []  # (the row's first columns, its metrics)
    short_s: set[float] = set()  # durations of flights that end before the windows do
    for spec in expand(grid):
        fid = flight_id(spec)
        res = db.result(fid)
        if res is None:
            continue
        status, error, metrics, worker, wall = res
        if float(spec.get("duration_s", WINDOW_END_S)) < WINDOW_END_S:
            short_s.add(float(spec["duration_s"]))
        if metric_names is None and status in FINAL_STATUSES:
            metric_names = [m for m in metrics if m not in ("diverged", "controller_fault")]
        label = cell_label(spec)
        c = cells.setdefault(label, {"spec": cell_of(spec), "n_flights": 0,
                                     **{f"n_{s}": 0 for s in FLIGHT_STATUSES},
                                     "n_failed_verdict": 0,
                                     "_vals": {m: [] for m, _, _ in TABLE_METRICS}})
        c["n_flights"] += 1
        c[f"n_{status}"] = c.get(f"n_{status}", 0) + 1
        failed, failure = "", ""
        if status in FINAL_STATUSES:  # the one failed-flight rule (README "Flight verdicts")
            verdict = flight_verdict({**metrics, "error": error})
            failed, failure = verdict.failed, "; ".join(verdict.reasons)
            if verdict.failed:
                c["n_failed_verdict"] += 1
                verdict_failures.append(f"{fid} ({label}, seed {spec['seed']}): {failure}")
        if status == "ok":
            for m in c["_vals"]:
                v = metrics.get(m)
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    c["_vals"][m].append(float(v))
        if status not in FINAL_STATUSES:
            failures.append(f"{fid} ({label}, seed {spec['seed']}) on {worker or '?'}: "
                            f"{status}: {error}")
        csv_rows.append(([fid, label, spec["controller"], spec["wind"],
                          spec.get("gust_name", "none"), spec["seed"], status, error,
                          failed, failure, worker, "" if wall is None else f"{wall:.4f}"],
                         metrics))
        if is_plain(spec, grid) and status in FINAL_STATUSES:
            fs = FlightSpec(spec["controller"], spec["wind"], spec["seed"],
                            spec["swing_control"], spec["onset_s"], spec["estimator"])
            plain_rows.append(flight_row(fs, metrics, error or ""))
            if spec["seed"] == 0:
                arrays = db.arrays(fid)
                if arrays is not None:
                    if plain_rows[-1]["controller_fault"]:  # as the experiment's figures
                        arrays = dict(arrays, controller_fault=plain_rows[-1]["error"])
                    logs[group_key(spec["controller"], spec["wind"],
                                   spec["swing_control"])] = arrays
    # a row of a flight that did not finish (no metrics) is written too, also before the first
    # finished flight: the metric columns are those of the finished flights
    with open(out_dir / "results.csv", "w", encoding="utf-8", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(cols + (metric_names or []))
        for first, metrics in csv_rows:
            w.writerow(first + [metrics.get(m, "") for m in (metric_names or [])])
    for c in cells.values():
        c["metrics"] = _cell_stats(c.pop("_vals"))

    n_failed = len(verdict_failures)
    lines = [f"# Campaign {name}", ""]
    lines.append(f"{counts['done']} of {counted(counts['total'], 'flight')} finished: "
                 f"{counts['done'] - n_failed} passed the flight verdict, {n_failed} failed it "
                 f"({counts['diverged']} of them diverged, "
                 f"{counted(counts['fault'], 'controller fault')}: the built-in flew on); "
                 f"{counts['failed']} did not finish ({counted(counts['error'], 'error')}"
                 f", {counted(counts['timeout'], 'timeout')}: flown again by the next run), "
                 f"{counts['missing']} not flown yet; {counted(len(cells), 'cell')}. Cells: "
                 f"mean ± sample std [95 % CI of the mean, Student t] over the seeds that "
                 f"finished without diverging or a controller fault.")
    changed = code_changes(db.code_record(name))
    if changed:
        lines.append("")
        lines.append(f"Note: {stale_note(changed)}.")
    if short_s:
        d = max(short_s)
        lines.append("")
        lines.append(f"Note: flights of {', '.join(f'{x:g}' for x in sorted(short_s))} s end "
                     f"before {WINDOW_END_S:g} s: their [5, {WINDOW_END_S:g}] s figures (and "
                     f"the verdict) cover [5, {d:g}] s at most.")
    lines.append("")
    lines.append("| cell | flights | failed the verdict | diverged | controller fault | "
                 "did not finish | " + " | ".join(lbl for _, lbl, _ in TABLE_METRICS) + " |")
    lines.append("|---|---|---|---|---|---|" + "---|" * len(TABLE_METRICS))
    for label, c in cells.items():
        lines.append(f"| {label} | {c['n_flights']} | {c['n_failed_verdict']} | "
                     f"{c['n_diverged']} | {c['n_fault']} | {c['n_error'] + c['n_timeout']} | "
                     + " | ".join(_fmt_stat(c["metrics"].get(m), d) for m, _, d in TABLE_METRICS)
                     + " |")
    lines.append("")
    if verdict_failures:
        lines.append("## Flights that failed the flight verdict")
        lines.append("")
        lines += [f"- {x}" for x in verdict_failures]
        lines.append("")
    if failures:
        lines.append("## Flights that did not finish (flown again by the next run)")
        lines.append("")
        lines += [f"- {x}" for x in failures]
        lines.append("")
    summary: dict = {"campaign": name, "grid": grid.to_dict(), "counts": counts,
                     "cells": cells, "failures": failures,
                     "verdict": {"failed": n_failed, "flights": verdict_failures},
                     "code_changes": changed}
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
        summary["figures"] = [str(p) for p in write_cell_figures(cells, out_dir)]
    write_json(summary, out_dir / "summary.json")
    return table, summary
