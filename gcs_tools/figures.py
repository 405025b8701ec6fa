"""The figures of the reports, one module beneath them all (PNG, drawn with matplotlib's Agg
canvas; every writer returns the files it wrote, an empty list when matplotlib is missing).

* :func:`write_flight_figures`: one recorded flight (``qball-gcs report``, the main job):
  error and position per axis, top view and 3-D trajectory, swing, RBF estimates and wind;
* :func:`write_paper_figures`: the paper's Figs. 4-13 from per-group time series (the
  experiment's seed-0 flights, a campaign's kept logs, or one SITL flight's truth log), so a
  flight through the processes and an in-process flight look alike;
* :func:`write_cell_figures`: a campaign's cell means with their confidence intervals.

The groups of the paper's figures are named by :func:`group_key`; the built-in controllers'
labels and colours are the paper's, a controller of the user's own (``module:Name``) is drawn
next to them, labelled by its name (:func:`controller_label`), in a colour of its own. Times are flight time (s), positions world ENU (m), angles radians in
the arrays and degrees on the axes.
"""
from __future__ import annotations

import logging
import math
import re
from pathlib import Path
from typing import Sequence

import numpy as np

from qball_common.controllers import CONTROLLER_LABELS
from qball_common.paper import WIND_LEVELS_M_S, WIND_ONSET_S

log = logging.getLogger(__name__)

__all__ = ["CONTROLLER_LABELS", "PAPER_COLOURS", "controller_label", "group_key",
           "paper_figures_problem", "write_cell_figures", "write_flight_figures",
           "write_paper_figures"]

#: The paper's controllers in its table order, with their labels and colours.
PAPER_COLOURS = {"bks": "tab:pink", "adp": "tab:red", "rbf": "tab:blue"}
#: Colours of the user's own controllers, in the order they appear (none of the paper's, nor
#: the payload's green).
_OWN_COLOURS = ("tab:orange", "tab:purple", "tab:brown", "tab:olive", "tab:cyan", "tab:gray")
_FLIGHT_COLOURS = {"truth": "tab:blue", "controller": "tab:orange"}


def group_key(controller: str, wind: str, swing_control: bool = True) -> str:
    """Name of a (controller, wind) group: ``"rbf/strong"``, ``"rbf-noswing/strong"``."""
    return f"{controller}{'' if swing_control else '-noswing'}/{wind}"


def controller_label(controller: str) -> str:
    """A controller's name on a figure: the paper's label of a built-in (``Rbf``), a controller
    of the user's own by its name (``mypd:MyPD``; ``path/to/pd.py:PD`` as ``pd.py:PD``)."""
    if controller in CONTROLLER_LABELS:
        return CONTROLLER_LABELS[controller]
    module, sep, name = controller.rpartition(":")
    return f"{Path(module).name}{sep}{name}" if sep else controller


def _controllers_in(logs: dict[str, dict], wind: str) -> list[str]:
    """The controllers with swing control of ``wind``'s groups in ``logs``: the built-ins in
    the paper's order, then the user's own in the order they came."""
    own = []
    for key in logs:
        c, _, w = key.rpartition("/")  # a wind name has no "/"; a file path may
        # "-noswing": a group without swing control (a user's module:Name, its Name an
        # identifier, never ends so)
        if w == wind and c not in CONTROLLER_LABELS and not c.endswith("-noswing") \
                and c not in own:
            own.append(c)
    return [c for c in CONTROLLER_LABELS if group_key(c, wind) in logs] + own


def paper_figures_problem(logs: dict[str, dict], winds: Sequence[str]) -> str | None:
    """Why :func:`write_paper_figures` would write nothing (one phrase), or None."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return "matplotlib is not installed (pip install matplotlib)"
    if not any(_controllers_in(logs, w) for w in winds):
        return (f"no kept flight log of {', '.join(winds)} wind (the figures draw the seed-0 "
                f"flights with swing control)")
    return None


class _Sheet:
    """New figures on the Agg canvas and the files they were saved to."""

    def __init__(self, out_dir: Path, dpi: int):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from mpl_toolkits.mplot3d import Axes3D  # noqa: F401  (registers the 3-D projection)

        self._figure, self._canvas = Figure, FigureCanvasAgg
        self.out_dir, self.dpi = out_dir, dpi
        self.written: list[Path] = []

    @classmethod
    def open(cls, out_dir: Path, *, dpi: int, warn: bool = True) -> "_Sheet | None":
        try:
            return cls(out_dir, dpi)
        except ImportError:
            if warn:
                log.warning("matplotlib is not installed: no figures (pip install matplotlib)")
            return None

    def new(self, **kw):
        fig = self._figure(figsize=kw.pop("figsize", (8, 5)), layout="constrained", **kw)
        self._canvas(fig)
        return fig

    def save(self, fig, name: str) -> None:
        path = self.out_dir / name
        fig.savefig(path, dpi=self.dpi)
        self.written.append(path)


def write_flight_figures(data, out_dir: Path, *,
                         windows: Sequence[tuple[float, float]] = (),
                         events: Sequence[tuple[float, str]] = ()) -> list[Path]:
    """The figures of one recorded flight (PNG): error per axis, position per axis, top view and
    3-D trajectory, swing angles, RBF estimates and wind. ``data`` is a
    :class:`gcs_tools.report.FlightData` (flight time, s; world ENU, m). Empty when matplotlib
    is missing."""
    sheet = _Sheet.open(out_dir, dpi=110, warn=False)
    if sheet is None:
        return []
    new, save = sheet.new, sheet.save
    has_truth = data.truth_t_s is not None

    def marks(ax, shade: bool = True) -> None:
        for i, (a, b) in enumerate(windows if shade else ()):
            ax.axvspan(a, b, color="0.85", alpha=0.25 if i else 0.35, lw=0)
        for t, what in events:
            ax.axvline(t, color="0.4", lw=0.8, ls=":")
            ax.text(t, 1.0, f" {what}", transform=ax.get_xaxis_transform(), fontsize=7,
                    va="top", color="0.3")

    # tracking error per axis
    fig = new(figsize=(8, 7.5))
    axs = fig.subplots(3, 1, sharex=True)
    for i, name in enumerate("XYZ"):
        if has_truth:
            axs[i].plot(data.truth_t_s, data.truth_err_m[:, i], color=_FLIGHT_COLOURS["truth"], lw=1.6,
                        label="truth vs reference")
        axs[i].plot(data.ctrl_t_s, data.ctrl_err_m[:, i], color=_FLIGHT_COLOURS["controller"],
                    lw=0.8, ls="--" if has_truth else "-", label="controller ERR (estimate)")
        axs[i].axhline(0.0, color="k", lw=0.6)
        marks(axs[i])
        axs[i].set_ylabel(f"{name} error (m)")
        axs[i].grid(True, alpha=0.3)
    axs[0].legend(fontsize=8, loc="upper right")
    axs[0].set_title("Tracking error, reference - actual (windows shaded)")
    axs[-1].set_xlabel("flight time (s)")
    save(fig, "error_xyz.png")

    # position per axis against the reference
    actual_t = data.truth_t_s if has_truth else data.ctrl_t_s
    actual = data.truth_pos_m if has_truth else data.ref_enu_m - data.ctrl_err_m
    label = "actual (truth)" if has_truth else "estimate"
    fig = new(figsize=(8, 7.5))
    axs = fig.subplots(3, 1, sharex=True)
    for i, name in enumerate("XYZ"):
        axs[i].plot(data.ref_t_s, data.ref_enu_m[:, i], "k--", lw=1.2, label="reference")
        axs[i].plot(actual_t, actual[:, i], color="tab:blue", lw=1.0, label=label)
        marks(axs[i], shade=False)
        axs[i].set_ylabel(f"{name} (m)")
        axs[i].grid(True, alpha=0.3)
    axs[0].legend(fontsize=8, loc="upper right")
    axs[0].set_title("Position, world frame ENU")
    axs[-1].set_xlabel("flight time (s)")
    save(fig, "position_xyz.png")

    # top view and 3-D trajectory
    fig = new(figsize=(6.5, 6.5))
    ax = fig.add_subplot()
    ax.plot(data.ref_enu_m[:, 0], data.ref_enu_m[:, 1], "k--", lw=1.2, label="reference")
    ax.plot(actual[:, 0], actual[:, 1], color="tab:blue", lw=1.0, label=label)
    if has_truth:
        ax.plot(data.truth_payload_m[:, 0], data.truth_payload_m[:, 1], color="tab:green",
                ls="--", lw=0.8, label="payload (truth)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("X east (m)")
    ax.set_ylabel("Y north (m)")
    ax.set_title("Top view")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    save(fig, "trajectory_top.png")

    fig = new(figsize=(7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    ax.plot(*data.ref_enu_m.T, "k--", lw=1.2, label="reference")
    ax.plot(*actual.T, color="tab:blue", lw=1.0, label=label)
    if has_truth:
        ax.plot(*data.truth_payload_m.T, color="tab:green", ls="--", lw=0.8,
                label="payload (truth)")
    ax.set_xlabel("X (m)")
    ax.set_ylabel("Y (m)")
    ax.set_zlabel("Z (m)")
    ax.set_title("3-D trajectory")
    ax.legend(loc="upper left", fontsize=8)
    save(fig, "trajectory_3d.png")

    # swing angles
    fig = new(figsize=(8, 6))
    axs = fig.subplots(2, 1, sharex=True)
    for i, name in enumerate(("alpha", "beta")):
        if has_truth:
            axs[i].plot(data.truth_t_s, np.degrees(data.truth_swing_ab_rad[:, i]),
                        color="tab:red", lw=1.0, label="truth")
        if len(data.ctrl_swing_t_s):
            axs[i].plot(data.ctrl_swing_t_s, np.degrees(data.ctrl_swing_ab_rad[:, i]),
                        color="k", lw=0.8, ls="--", label="estimate (SWG_*)")
        marks(axs[i], shade=False)
        axs[i].set_ylabel(f"{name} (deg)")
        axs[i].grid(True, alpha=0.3)
        axs[i].legend(fontsize=8, loc="upper right")
    axs[0].set_title("Payload swing angles")
    axs[-1].set_xlabel("flight time (s)")
    save(fig, "swing.png")

    # RBF disturbance estimates and the wind
    fig = new(figsize=(8, 6.5 if has_truth else 4.5))
    axs = fig.subplots(2 if has_truth else 1, 1, sharex=True, squeeze=False)[:, 0]
    for name, colour in (("DHAT_X", "tab:blue"), ("DHAT_Y", "tab:orange"),
                         ("DHAT_Z", "tab:green")):
        if name in data.dhat:
            t, v = data.dhat[name]
            axs[0].plot(t, v, color=colour, lw=1.0, label=name.lower().replace("_", " "))
    marks(axs[0], shade=False)
    axs[0].set_ylabel("disturbance estimate (m/s²)")
    axs[0].set_title("RBF disturbance estimates" + (" and the wind at the vehicle"
                                                     if has_truth else ""))
    axs[0].grid(True, alpha=0.3)
    axs[0].legend(fontsize=8, loc="upper right")
    if has_truth:
        w = data.truth_wind_m_s
        axs[1].plot(data.truth_t_s, np.linalg.norm(w, axis=1), color="k", lw=1.0,
                    label="|wind|")
        for i, (name, colour) in enumerate((("east", "tab:blue"), ("north", "tab:orange"))):
            axs[1].plot(data.truth_t_s, w[:, i], color=colour, lw=0.8, label=name)
        marks(axs[1], shade=False)
        axs[1].set_ylabel("wind (m/s)")
        axs[1].grid(True, alpha=0.3)
        axs[1].legend(fontsize=8, loc="upper right")
    axs[-1].set_xlabel("flight time (s)")
    save(fig, "rbf_wind.png")
    return sheet.written


def fault_time_s(error: str | None) -> float | None:
    """The sim time of a controller fault from a flight's error ("controller fault at t =
    9.9960 s: ..."), or None."""
    m = re.search(r"at t = ([0-9.]+) s", error) if isinstance(error, str) else None
    return float(m.group(1)) if m else None


def write_paper_figures(logs: dict[str, dict], winds: Sequence[str],
                        out_dir: Path) -> list[Path]:
    """The paper's Figs. 4-13 (one PNG per figure and wind level) from the kept seed-0 logs:
    every controller with swing control of the wind's groups (the built-ins and the user's
    own, :func:`controller_label`); Figs. 12-13 only with an Rbf flight. Returns the files
    written; an empty list (with a warning) when matplotlib is missing, or when no group of
    ``winds`` is in ``logs`` (:func:`paper_figures_problem` says which)."""
    sheet = _Sheet.open(out_dir, dpi=110)
    if sheet is None:
        return []
    new, save = sheet.new, sheet.save

    def wind_line(ax) -> None:
        ax.axvline(WIND_ONSET_S, color="0.5", lw=0.8, ls=":", label="wind on")

    for wind in winds:
        flights = {c: logs[group_key(c, wind)] for c in _controllers_in(logs, wind)}
        if not flights:
            continue
        own = iter(_OWN_COLOURS * (1 + len(flights) // len(_OWN_COLOURS)))
        colour = {c: PAPER_COLOURS.get(c) or next(own) for c in flights}
        label = {c: controller_label(c) for c in flights}
        # a controller of one's own that failed flew only until its fault: the built-in flew
        # the rest (its numbers are not the controller's: say so on the curve and mark it)
        fault_t = {c: fault_time_s(lg.get("controller_fault")) for c, lg in flights.items()}
        for c, t in fault_t.items():
            if flights[c].get("controller_fault"):
                label[c] += (" (controller fault" + (f" at t = {t:.1f} s" if t is not None
                                                      else "") + ", the built-in flew after)")

        def fault_lines(ax) -> None:
            for c, t in fault_t.items():
                if t is not None:
                    ax.axvline(t, color=colour[c], lw=0.9, ls="-.")

        title_wind = f"{wind} wind ({WIND_LEVELS_M_S.get(wind, float('nan')):g} m/s mean)"
        any_log = next(iter(flights.values()))
        t_ref, ref = any_log["t_s"], any_log["ref_pos_enu_m"]
        rbf = flights.get("rbf")

        # Fig. 4: 3-D trajectory
        fig = new(figsize=(7.5, 6.5))
        ax = fig.add_subplot(projection="3d")
        ax.plot(*ref.T, "k--", lw=1.2, label="reference")
        for c, lg in flights.items():
            ax.plot(*lg["pos_enu_m"].T, color=colour[c], lw=1.0, label=label[c])
        if rbf is not None:
            ax.plot(*rbf["payload_pos_enu_m"].T, color="tab:green", ls="--", lw=0.8,
                    label="payload (Rbf)")
            for t_mark in (12.0, 22.0, 32.0):  # quad and load at a few sampling moments
                k = int(np.searchsorted(rbf["t_s"], t_mark))
                if k < len(rbf["t_s"]):
                    q, p = rbf["pos_enu_m"][k], rbf["payload_pos_enu_m"][k]
                    ax.plot([q[0], p[0]], [q[1], p[1]], [q[2], p[2]], color="0.3", lw=1.0)
                    ax.scatter(*q, color="tab:blue", s=18)
                    ax.scatter(*p, color="tab:green", s=12)
        ax.set_xlabel("X (m)")
        ax.set_ylabel("Y (m)")
        ax.set_zlabel("Z (m)")
        ax.set_title(f"Fig. 4: 3-D trajectory, {title_wind}")
        ax.legend(loc="upper left", fontsize=8)
        save(fig, f"fig04_trajectory_3d_{wind}.png")

        # Fig. 5: top view
        fig = new(figsize=(6.5, 6.5))
        ax = fig.add_subplot()
        ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1.2, label="reference")
        for c, lg in flights.items():
            ax.plot(lg["pos_enu_m"][:, 0], lg["pos_enu_m"][:, 1], color=colour[c], lw=1.0,
                    label=label[c])
        if rbf is not None:
            ax.plot(rbf["payload_pos_enu_m"][:, 0], rbf["payload_pos_enu_m"][:, 1],
                    color="tab:green", ls="--", lw=0.8, label="payload (Rbf)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("X (m)")
        ax.set_ylabel("Y (m)")
        ax.set_title(f"Fig. 5: top view, {title_wind}")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        save(fig, f"fig05_top_view_{wind}.png")

        # Figs. 6-11: each axis and its error over time
        for i, (ax_name, n_pos, n_err) in enumerate((("X", 6, 7), ("Y", 8, 9), ("Z", 10, 11))):
            fig = new()
            ax = fig.add_subplot()
            ax.plot(t_ref, ref[:, i], "k--", lw=1.2, label="reference")
            for c, lg in flights.items():
                ax.plot(lg["t_s"], lg["pos_enu_m"][:, i], color=colour[c], lw=1.0,
                        label=label[c])
            wind_line(ax)
            fault_lines(ax)
            ax.set_xlabel("time (s)")
            ax.set_ylabel(f"{ax_name} (m)")
            ax.set_title(f"Fig. {n_pos}: {ax_name} position, {title_wind}")
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=8)
            save(fig, f"fig{n_pos:02d}_{ax_name.lower()}_{wind}.png")

            fig = new()
            ax = fig.add_subplot()
            for c, lg in flights.items():
                ax.plot(lg["t_s"], lg["ref_pos_enu_m"][:, i] - lg["pos_enu_m"][:, i],
                        color=colour[c], lw=1.0, label=label[c])
            ax.axhline(0.0, color="k", lw=0.6)
            wind_line(ax)
            fault_lines(ax)
            ax.set_xlabel("time (s)")
            ax.set_ylabel(f"{ax_name} error, reference - actual (m)")
            ax.set_title(f"Fig. {n_err}: {ax_name} error, {title_wind}")
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=8)
            save(fig, f"fig{n_err:02d}_{ax_name.lower()}_error_{wind}.png")

        if rbf is None:
            log.warning("no rbf flight for %s wind: figures 12 and 13 skipped", wind)
            continue

        # Fig. 12: attitude of rbf with its setpoints
        fig = new(figsize=(8, 7))
        axs = fig.subplots(3, 1, sharex=True)
        for i, name in enumerate(("roll", "pitch", "yaw")):
            axs[i].plot(rbf["t_s"], np.degrees(rbf["euler_setpoint_rpy_rad"][:, i]), "k--",
                        lw=1.0, label=f"{name} setpoint")
            axs[i].plot(rbf["t_s"], np.degrees(rbf["euler_rpy_rad"][:, i]), color="tab:blue",
                        lw=1.0, label=f"{name} (Rbf)")
            wind_line(axs[i])
            axs[i].set_ylabel(f"{name} (deg)")
            axs[i].grid(True, alpha=0.3)
            axs[i].legend(fontsize=8, loc="upper right")
        axs[-1].set_xlabel("time (s)")
        axs[0].set_title(f"Fig. 12: attitude of Rbf, {title_wind}")
        save(fig, f"fig12_attitude_{wind}.png")

        # Fig. 13: swing angles with and without swing control
        off = logs.get(group_key("rbf", wind, False))
        fig = new(figsize=(8, 6))
        axs = fig.subplots(2, 1, sharex=True)
        for i, name in enumerate(("alpha", "beta")):
            if off is not None:
                axs[i].plot(off["t_s"], np.degrees(off["swing_angles_rad"][:, i]), color="k",
                            lw=1.0, label="swing control off")
            axs[i].plot(rbf["t_s"], np.degrees(rbf["swing_angles_rad"][:, i]), color="tab:red",
                        lw=1.0, label="swing control on")
            wind_line(axs[i])
            axs[i].set_ylabel(f"{name} (deg)")
            axs[i].grid(True, alpha=0.3)
            axs[i].legend(fontsize=8, loc="upper right")
        axs[-1].set_xlabel("time (s)")
        axs[0].set_title(f"Fig. 13: swing angles of Rbf, {title_wind}")
        save(fig, f"fig13_swing_{wind}.png")
    return sheet.written


def write_cell_figures(cells: dict[str, dict], out_dir: Path) -> list[Path]:
    """A campaign's bar charts of the cell means with their 95 % CI (errors per axis; swing,
    saturation). ``cells``: label -> {"spec": {"controller": ...}, "metrics": {name: stats}}."""
    if not cells:
        return []
    sheet = _Sheet.open(out_dir, dpi=100)
    if sheet is None:
        return []
    labels = list(cells)
    groups = ((("mean_abs_err_x_5_35_m", "mean abs err x, m"),
               ("mean_abs_err_y_5_35_m", "mean abs err y, m"),
               ("mean_abs_err_z_5_35_m", "mean abs err z, m")),
              (("swing_rms_5_35_deg", "RMS swing, deg"),
               ("saturated_fraction", "saturated fraction")))
    for fname, metrics in zip(("campaign_errors.png", "campaign_swing.png"), groups, strict=True):
        fig = sheet.new(figsize=(max(7.0, 0.45 * len(labels) + 3), 2.6 * len(metrics) + 1.5))
        axs = fig.subplots(len(metrics), 1, sharex=True, squeeze=False)[:, 0]
        x = list(range(len(labels)))
        for ax, (m, ylabel) in zip(axs, metrics, strict=True):
            means, lo, hi, col = [], [], [], []
            for lbl in labels:
                st = cells[lbl]["metrics"].get(m) or {}
                mean = st.get("mean")
                means.append(math.nan if mean is None else mean)
                lo.append(0.0 if st.get("ci95_low") is None else mean - st["ci95_low"])
                hi.append(0.0 if st.get("ci95_high") is None else st["ci95_high"] - mean)
                col.append(PAPER_COLOURS.get(cells[lbl]["spec"]["controller"], "tab:gray"))
            ax.bar(x, means, yerr=[lo, hi], color=col, capsize=3)
            ax.set_ylabel(ylabel)
            ax.grid(True, axis="y", alpha=0.3)
        axs[-1].set_xticks(x)
        axs[-1].set_xticklabels(labels, rotation=60, ha="right", fontsize=7)
        axs[0].set_title("cell means with 95 % confidence intervals over seeds")
        sheet.save(fig, fname)
    return sheet.written
