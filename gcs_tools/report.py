"""Flight report from a recorded flight: the tracking-error table and paper-style figures.

Inputs: the autopilot's ``.tlog`` (``qball-autopilot --tlog``) and, optionally, the
simulator's truth log (``qball-sitl --truth-log``).

Tracking error (world frame ENU, m; README "Conventions"), from two sources:

* **controller**: the autopilot's own ``ERR_X/Y/Z`` (NAMED_VALUE_FLOAT) = reference - its
  position estimate, what the controller flew on;
* **truth** (with ``--truth``): reference - true position. The reference is the one the
  autopilot flew (the mission's trajectory), reconstructed from the tlog as the estimate
  (LOCAL_POSITION_NED, NED -> ENU) + ERR at the same ``time_boot_ms`` and interpolated
  linearly to the truth samples (at the 10 Hz default telemetry rate the interpolation error
  is below 0.3 mm on the paper's helix; ``qball-paper-flight`` asks for 50 Hz).

Time: ``time_boot_ms`` of qball-autopilot's telemetry is sim time, the same clock as the truth
log. The report's time is the *flight time* t = sim time - t0, by default t0 = the arming (the
COMMAND_ACK that accepted the arm request, dated by the SYSTEM_TIME qball-autopilot sends right
after it, else by the last timestamped message before it; or the first armed HEARTBEAT): the
paper's t = 0, when the take-off begins. Only samples while armed count.

Per window [a, b] (flight time, s), computed by :func:`gcs_tools.verdict.window_metrics` like
the in-process flights' metrics (same names, e.g. ``mean_abs_err_x_5_35_m``): mean |error|, RMS
error and max |error| per axis, the max norm of the error, and the swing: total rope angle from
the vertical, arccos(cos alpha cos beta), max and RMS in degrees (controller: its swing
estimate SWG_ALPHA / SWG_BETA; truth: the true rope angle). The swing counts only while the
rope carries the payload (taut and the payload off the ground, from the truth log; the share of
the window left out is ``swing_excluded_fraction_K``): a payload resting on the ground after
landing has no swing, not 90 deg. Without a truth log the autopilot's own rope state (the
ROPE telemetry: on ground / taut / slack) decides for the controller's swing; without either it
cannot be checked for that and the report says so.

A truth log of another flight is told apart: the report compares the truth with the tlog's
position estimate (LOCAL_POSITION_NED) at the estimate's times while armed. Of one flight they
agree to a fraction of a millimetre (the paper flight: median 0.26 mm); two seeds of the same
mission differ by centimetres (25 mm). Above ``TRUTH_MATCH_MEDIAN_M`` (10 mm) the report
carries a warning (``warnings`` in the JSON, first in the table, and on stderr) instead of
failing, since a flight can have a larger estimate error (noisier motion capture, dead
reckoning).

The verdict (:func:`gcs_tools.verdict.flight_verdict`, the same rule as qball-experiment's) is
judged on the truth (else the controller's) error over its window, the SAT telemetry (fraction
of samples with a limit active while armed) and the loaded-rope swing.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from qball_common.mavwire import mavlink  # the MAVLink 2 dialect, set up once

from gcs_tools.figures import group_key, write_flight_figures
from gcs_tools.figures import write_paper_figures as _paper_figures
from gcs_tools.mavclient import GcsError, InputError
from gcs_tools.tlog import read_tlog
from gcs_tools.verdict import (DEFAULT_WINDOWS_S, FlightLimits, flight_verdict, window_key,
                               window_label)
from gcs_tools.verdict import window_metrics as _window_metrics
from qball_common.jsonable import jsonable
from qball_common.paper import PAPER_MEAN_ABS_ERR_M

__all__ = ["DEFAULT_WINDOWS", "TlogSeries", "FlightData", "parse_windows", "read_series",
           "load_flight", "window_metrics", "report_verdict", "build_report", "markdown_table",
           "write_outputs", "write_paper_figures"]

DEFAULT_WINDOWS: tuple[tuple[float, float], ...] = DEFAULT_WINDOWS_S
AXES = ("x", "y", "z")
#: median distance between the truth and the tlog's position estimate above which the truth
#: log is reported as probably not of this flight (module doc)
TRUTH_MATCH_MEDIAN_M = 0.01
SOURCES = {"truth": "truth vs reference", "controller": "controller ERR_* (estimate)"}
_ERR_NAMES = ("ERR_X", "ERR_Y", "ERR_Z")


# ------------------------------------------------------------------------------------ input
def parse_windows(text: str) -> list[tuple[float, float]]:
    """``"5:35,15:35"`` -> [(5, 35), (15, 35)]; ValueError with a one-line message."""
    windows = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo, sep, hi = part.partition(":")
        try:
            a, b = float(lo), float(hi)
        except ValueError:
            raise ValueError(f"window {part!r} is not START:END in seconds "
                             f"(e.g. 5:35,15:35)") from None
        if not sep or not (math.isfinite(a) and math.isfinite(b)) or b <= a:
            raise ValueError(f"window {part!r} must be START:END with END > START")
        windows.append((a, b))
    if not windows:
        raise ValueError("no window given (e.g. 5:35,15:35)")
    return windows


@dataclass
class TlogSeries:
    """The time series of one vehicle in a tlog (sim time in s, world frame ENU)."""
    path: str
    sysid: int
    named: dict[str, tuple[np.ndarray, np.ndarray]]  # name -> (t_s, value)
    pos_t_s: np.ndarray
    pos_enu_m: np.ndarray  # (n, 3)
    armed_intervals: list[tuple[float, float]]  # sim s; the last may end at +inf
    arm_ack_times_s: list[float]
    modes: list[tuple[float, str]]  # (sim t, PX4 mode name) at each change
    reached: list[tuple[float, int]]  # MISSION_ITEM_REACHED
    statustext: list[tuple[float, int, str]]
    t_end_s: float

    def err(self) -> tuple[np.ndarray, np.ndarray]:
        """(t_s, ERR (n, 3)) at the times all three components were sent."""
        if not all(n in self.named for n in _ERR_NAMES):
            missing = [n for n in _ERR_NAMES if n not in self.named]
            raise GcsError(f"{self.path}: no NAMED_VALUE_FLOAT {', '.join(missing)} from system "
                           f"{self.sysid}: not a qball-autopilot log, or telemetry was off")
        t = self.named["ERR_X"][0]
        for n in _ERR_NAMES[1:]:
            t = np.intersect1d(t, self.named[n][0])
        cols = []
        for n in _ERR_NAMES:
            tn, vn = self.named[n]
            _, idx, _ = np.intersect1d(tn, t, return_indices=True)
            cols.append(vn[idx])
        return t, np.stack(cols, axis=1)

    def value(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        return self.named.get(name, (np.empty(0), np.empty(0)))

    def armed_mask(self, t_s: np.ndarray) -> np.ndarray:
        m = np.zeros(len(t_s), dtype=bool)
        for a, b in self.armed_intervals:
            m |= (t_s >= a) & (t_s <= b)
        return m


def read_series(path: str | Path) -> TlogSeries:
    """Parse a qball-autopilot tlog. InputError when it is not a tlog at all."""
    from gcs_tools.mavclient import px4_mode_name

    name = str(path)
    sysid = compid = None
    t_last = None
    named: dict[str, tuple[list, list]] = {}
    pos_t, pos = [], []
    armed_since = None
    armed_intervals: list[tuple[float, float]] = []
    pending_arm = False
    ack_t = None
    ack_dated = False
    arm_acks: list[float] = []
    modes: list[tuple[float, str]] = []
    reached: list[tuple[float, int]] = []
    texts: list[tuple[float, int, str]] = []
    gcs_ids = set()
    for rec in read_tlog(path):
        m = rec.msg
        mid = m.get_msgId()
        src = (m.get_srcSystem(), m.get_srcComponent())
        if sysid is None:
            if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT and m.type != mavlink.MAV_TYPE_GCS:
                sysid, compid = src
            else:
                if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                    gcs_ids.add(src)
                continue
        if src != (sysid, compid):
            # a ground station's request: remember an arm command to date its ACK
            if (mid == mavlink.MAVLINK_MSG_ID_COMMAND_LONG
                    and m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and m.param1 == 1.0):
                pending_arm = True
            continue
        t_ms = getattr(m, "time_boot_ms", None)
        if t_ms is not None:
            t_last = t_ms / 1000.0
        t = t_last if t_last is not None else 0.0
        dating, ack_dated = ack_dated, False
        if dating and mid == mavlink.MAVLINK_MSG_ID_SYSTEM_TIME and ack_t is not None:
            # the SYSTEM_TIME right after the arm's ACK: the sim time of the arming itself
            ack_t = arm_acks[-1] = t
        if mid == mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT:
            key = m.name if isinstance(m.name, str) else m.name.decode("ascii", "replace")
            key = key.split("\x00", 1)[0]
            ts, vs = named.setdefault(key, ([], []))
            ts.append(t)
            vs.append(float(m.value))
        elif mid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            pos_t.append(t)
            pos.append((m.y, m.x, -m.z))
        elif mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            if armed and armed_since is None:
                # heartbeats come at 1 Hz: the ACK of the arm command dates the arming better
                armed_since = ack_t if ack_t is not None else t
                ack_t = None
            elif not armed:
                if armed_since is not None:
                    armed_intervals.append((armed_since, t))
                    armed_since = None
                if ack_t is not None and t > ack_t + 1.5:
                    ack_t = None  # armed and disarmed again between two heartbeats
            mode = px4_mode_name(m.custom_mode)
            if not modes or modes[-1][1] != mode:
                modes.append((t, mode))
        elif mid == mavlink.MAVLINK_MSG_ID_COMMAND_ACK:
            if (m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and pending_arm
                    and m.result == mavlink.MAV_RESULT_ACCEPTED):
                if armed_since is None:
                    arm_acks.append(t)
                    ack_t = t
                    ack_dated = True  # a SYSTEM_TIME may follow with the exact time
                pending_arm = False
        elif mid == mavlink.MAVLINK_MSG_ID_MISSION_ITEM_REACHED:
            reached.append((t, int(m.seq)))
        elif mid == mavlink.MAVLINK_MSG_ID_STATUSTEXT:
            text = m.text if isinstance(m.text, str) else m.text.decode("ascii", "replace")
            texts.append((t, int(m.severity), text.split("\x00", 1)[0]))
    if sysid is None:
        raise InputError(f"{name}: no vehicle HEARTBEAT in the log (only ground stations "
                         f"{sorted(gcs_ids)})" if gcs_ids else
                         f"{name}: no vehicle HEARTBEAT in the log")
    if armed_since is not None:
        armed_intervals.append((armed_since, math.inf))
    return TlogSeries(
        path=name, sysid=sysid,
        named={k: (np.array(ts), np.array(vs)) for k, (ts, vs) in named.items()},
        pos_t_s=np.array(pos_t), pos_enu_m=np.array(pos).reshape(-1, 3),
        armed_intervals=armed_intervals, arm_ack_times_s=arm_acks, modes=modes,
        reached=reached, statustext=texts, t_end_s=t_last if t_last is not None else 0.0)


@dataclass
class FlightData:
    """Everything the table and plots need, in flight time (t = sim - t0)."""
    tlog: TlogSeries
    t0_sim_s: float
    t0_source: str
    ref_t_s: np.ndarray  # reference samples (flight time)
    ref_enu_m: np.ndarray
    ctrl_t_s: np.ndarray  # controller error samples (flight time, armed only)
    ctrl_err_m: np.ndarray
    ctrl_swing_t_s: np.ndarray
    ctrl_swing_ab_rad: np.ndarray  # (n, 2) alpha, beta estimates
    ctrl_swing_loaded: np.ndarray | None = None  # rope carrying the payload (truth), per sample
    truth: object | None = None  # qball_common.flightlog.FlightLog
    truth_path: str | None = None
    truth_t_s: np.ndarray | None = None  # flight time, inside the reference span, armed
    truth_err_m: np.ndarray | None = None
    truth_pos_m: np.ndarray | None = None
    truth_payload_m: np.ndarray | None = None
    truth_swing_ab_rad: np.ndarray | None = None  # NaN while the rope carries no load
    truth_loaded: np.ndarray | None = None  # rope taut and payload off the ground
    truth_wind_m_s: np.ndarray | None = None
    truth_euler_rad: np.ndarray | None = None
    dhat: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    truth_vs_estimate_median_m: float | None = None  # module doc: a truth log of this flight?
    warnings: list[str] = field(default_factory=list)


def load_flight(tlog_path: str | Path, truth_path: str | Path | None = None, *,
                t0: str | float = "arm", t0_label: str = "the given sim time",
                truth_dt_s: float = 1e-3) -> FlightData:
    """Read the logs and line them up (see the module doc). ``t0``: "arm", "sim" (t0 = 0)
    or a sim time in s (described as ``t0_label``)."""
    tl = read_series(tlog_path)
    if t0 == "arm":
        if tl.armed_intervals:
            t0_sim, src = tl.armed_intervals[0][0], "arming"
        else:
            raise GcsError(f"{tl.path}: the vehicle never armed in this log; give --t0 "
                           f"(a sim time, or 'sim' for t = sim time)")
    elif t0 == "sim":
        t0_sim, src = 0.0, "sim time"
    else:
        t0_sim, src = float(t0), t0_label
    t_err, err = tl.err()
    if len(tl.pos_t_s) < 2:
        raise GcsError(f"{tl.path}: fewer than 2 LOCAL_POSITION_NED from system {tl.sysid}")
    est = np.stack([np.interp(t_err, tl.pos_t_s, tl.pos_enu_m[:, i]) for i in range(3)], axis=1)
    armed = tl.armed_mask(t_err)
    inside = (t_err >= tl.pos_t_s[0]) & (t_err <= tl.pos_t_s[-1])
    keep = armed & inside
    if not np.any(keep):
        raise GcsError(f"{tl.path}: no controller samples while the vehicle was armed")
    ref_t = t_err[keep]
    ref = est[keep] + err[keep]
    data = FlightData(tlog=tl, t0_sim_s=t0_sim, t0_source=src, ref_t_s=ref_t - t0_sim,
                      ref_enu_m=ref, ctrl_t_s=ref_t - t0_sim, ctrl_err_m=err[keep],
                      ctrl_swing_t_s=np.empty(0), ctrl_swing_ab_rad=np.empty((0, 2)))
    if t0 == "arm" and len(tl.armed_intervals) > 1:
        starts = ", ".join(f"{a:.3f}" for a, _ in tl.armed_intervals[:6])
        more = ", ..." if len(tl.armed_intervals) > 6 else ""
        data.warnings.append(
            f"the tlog holds {len(tl.armed_intervals)} armed flights (armed at sim t = "
            f"{starts}{more} s): t = 0 is the first arming, and the metrics count every "
            f"armed sample; --t0 SIM_T and --windows pick one flight")
    ta, va = tl.value("SWG_ALPHA")
    tb, vb = tl.value("SWG_BETA")
    if len(ta) and len(tb):
        t_sw = np.intersect1d(ta, tb)
        _, ia, _ = np.intersect1d(ta, t_sw, return_indices=True)
        _, ib, _ = np.intersect1d(tb, t_sw, return_indices=True)
        m = tl.armed_mask(t_sw)
        data.ctrl_swing_t_s = t_sw[m] - t0_sim
        data.ctrl_swing_ab_rad = np.stack([va[ia], vb[ib]], axis=1)[m]
        # the autopilot's own rope state (NAMED_VALUE_FLOAT ROPE: 0 on ground, 1 taut,
        # 2 slack) at (or just before) each swing sample: its swing counts only while taut.
        # A truth log, when given, decides instead.
        tr, vr = tl.value("ROPE")
        if len(tr):
            k = np.searchsorted(tr, t_sw[m], side="right") - 1
            data.ctrl_swing_loaded = (k >= 0) & (vr[np.clip(k, 0, len(vr) - 1)] == 1.0)
    for name in ("DHAT_X", "DHAT_Y", "DHAT_Z", "WNORM_X", "SAT"):
        t, v = tl.value(name)
        if len(t):
            m = tl.armed_mask(t)
            data.dhat[name] = (t[m] - t0_sim, v[m])
    if truth_path is not None:
        _add_truth(data, truth_path, truth_dt_s)
    return data


def _add_truth(data: FlightData, truth_path: str | Path, dt_s: float) -> None:
    from gcs_tools.verdict import rope_loaded
    from qball_common.truthlog import read_truth_log

    try:
        lg = read_truth_log(truth_path, dt_s)
    except OSError as exc:
        raise InputError(f"{truth_path}: cannot read: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise InputError(str(exc)) from None
    if len(lg.t_s) == 0:
        raise InputError(f"{truth_path}: the truth log has no rows")
    t_sim = lg.t_s
    ref_sim = data.ref_t_s + data.t0_sim_s
    inside = (t_sim >= ref_sim[0]) & (t_sim <= ref_sim[-1]) & data.tlog.armed_mask(t_sim)
    if not np.any(inside):
        raise GcsError(f"{truth_path}: no truth sample in the time of the tlog's reference "
                       f"(sim t {ref_sim[0]:.2f} .. {ref_sim[-1]:.2f} s; truth "
                       f"{t_sim[0]:.2f} .. {t_sim[-1]:.2f} s): logs of different flights?")
    ts = t_sim[inside]
    ref = np.stack([np.interp(ts, ref_sim, data.ref_enu_m[:, i]) for i in range(3)], axis=1)
    pos = lg.pos_enu_m[inside]
    swing = lg.swing_angles_rad[inside]
    loaded = rope_loaded(lg.aux[inside])
    swing[~loaded] = np.nan
    data.truth = lg
    data.truth_path = str(truth_path)
    data.truth_t_s = ts - data.t0_sim_s
    data.truth_err_m = ref - pos
    data.truth_pos_m = pos
    data.truth_payload_m = lg.payload_pos_enu_m[inside]
    data.truth_swing_ab_rad = swing
    data.truth_loaded = loaded
    # the controller's swing samples: loaded as the truth at (or just before) their time;
    # outside the truth's span there is nothing to check them against
    tc = data.ctrl_swing_t_s
    k = np.searchsorted(data.truth_t_s, tc, side="right") - 1
    covered = (k >= 0) & (tc <= data.truth_t_s[-1])
    data.ctrl_swing_loaded = covered & loaded[np.clip(k, 0, len(loaded) - 1)]
    data.truth_wind_m_s = lg.wind_enu_m_s[inside]
    data.truth_euler_rad = lg.euler_rpy_rad[inside]
    _check_truth_matches(data, lg, truth_path)


def _check_truth_matches(data: FlightData, lg, truth_path) -> None:
    """Compare the truth with the tlog's position estimate (module doc)."""
    tl = data.tlog
    t = tl.pos_t_s
    m = tl.armed_mask(t) & (t >= lg.t_s[0]) & (t <= lg.t_s[-1])
    if not np.any(m):
        return
    truth = np.stack([np.interp(t[m], lg.t_s, lg.pos_enu_m[:, i]) for i in range(3)], axis=1)
    med = float(np.median(np.linalg.norm(tl.pos_enu_m[m] - truth, axis=1)))
    data.truth_vs_estimate_median_m = med
    if med > TRUTH_MATCH_MEDIAN_M:
        data.warnings.append(
            f"the truth log {truth_path} does not follow this tlog's position estimate "
            f"(median {med * 1e3:.1f} mm apart over {int(m.sum())} samples while armed; one "
            f"flight's agree to ~0.3 mm): logs of different flights?")


# ---------------------------------------------------------------------------------- metrics
def _total_swing_deg(ab_rad: np.ndarray) -> np.ndarray:
    if len(ab_rad) == 0:
        return np.empty(0)
    c = np.cos(ab_rad[:, 0]) * np.cos(ab_rad[:, 1])
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def window_metrics(t_s: np.ndarray, err_m: np.ndarray, swing_t_s: np.ndarray,
                   swing_deg: np.ndarray, windows: Sequence[tuple[float, float]],
                   swing_loaded: np.ndarray | None = None) -> dict:
    """Metrics per window (key suffix ``a_b``; :func:`gcs_tools.verdict.window_metrics`): a
    window without samples gets n_samples 0 and no error values; the swing counts where
    ``swing_loaded`` (default: everywhere) and finite."""
    return _window_metrics(t_s, err_m, windows, swing_t_s=swing_t_s, swing_deg=swing_deg,
                           swing_loaded=swing_loaded)


def _source_metrics(data: FlightData, source: str,
                    windows: Sequence[tuple[float, float]]) -> dict:
    if source == "truth":
        return window_metrics(data.truth_t_s, data.truth_err_m, data.truth_t_s,
                              _total_swing_deg(data.truth_swing_ab_rad), windows,
                              data.truth_loaded)
    return window_metrics(data.ctrl_t_s, data.ctrl_err_m, data.ctrl_swing_t_s,
                          _total_swing_deg(data.ctrl_swing_ab_rad), windows,
                          data.ctrl_swing_loaded)


#: how far inside the verdict window a flight's first or last sample may lie and the window
#: still count as covered, s (telemetry comes every 20 ms, truth every 4 ms)
VERDICT_COVER_SLACK_S = 0.1


def report_verdict(data: FlightData, limits: FlightLimits = FlightLimits()) -> dict:
    """The flight's verdict (:func:`gcs_tools.verdict.flight_verdict`) from the truth (else
    the controller's) error and swing over ``limits.window_s``, whatever windows the table
    shows, and the saturated fraction of the SAT telemetry while armed. A log whose samples do
    not cover that window (another scenario, a short test: no sample in it, or the first or
    last more than :data:`VERDICT_COVER_SLACK_S` inside it) is not judged: ``failed`` is None,
    and the reason says what the flight covers."""
    source = "truth" if data.truth_t_s is not None else "controller"
    metrics = _source_metrics(data, source, [limits.window_s])
    common = {"source": source, "swing_load_checked": data.truth_t_s is not None,
              "limits": limits.as_dict()}
    lo, hi = limits.window_s
    t = data.truth_t_s if source == "truth" else data.ctrl_t_s
    inside = t[(t >= lo) & (t <= hi)] if t is not None else np.zeros(0)
    why = None
    if metrics[f"n_samples_{window_key(limits.window_s)}"] == 0 or not len(inside):
        why = f"not judged: no sample in {window_label(limits.window_s)}"
    elif inside[0] > lo + VERDICT_COVER_SLACK_S or inside[-1] < hi - VERDICT_COVER_SLACK_S:
        why = (f"not judged: the flight's samples cover [{inside[0]:.2f}, {inside[-1]:.2f}] s "
               f"of the verdict window {window_label(limits.window_s)}; a verdict needs all "
               f"of it")
    if why is not None:
        return {"failed": None, "saturated_fraction": None, "reasons": [why], **common}
    err = data.truth_err_m if source == "truth" else data.ctrl_err_m
    metrics["diverged"] = not bool(np.all(np.isfinite(err)))
    if "SAT" in data.dhat and len(data.dhat["SAT"][1]):
        metrics["saturated_fraction"] = float(np.mean(data.dhat["SAT"][1] > 0.5))
    v = flight_verdict(metrics, limits)
    return {"failed": v.failed, "reasons": list(v.reasons),
            "saturated_fraction": metrics.get("saturated_fraction"), **common}


def build_report(data: FlightData, windows: Sequence[tuple[float, float]], *,
                 controller: str | None = None, wind: str | None = None,
                 events: Sequence[tuple[float, str]] = (), flight: dict | None = None,
                 limits: FlightLimits = FlightLimits()) -> dict:
    """The report as a JSON-able dict (sources -> metrics, the verdict, plus context)."""
    sources: dict = {}
    if data.truth_t_s is not None:
        sources["truth"] = _source_metrics(data, "truth", windows)
    sources["controller"] = _source_metrics(data, "controller", windows)
    tl = data.tlog
    report = {
        "tlog": tl.path, "truth": data.truth_path, "system": tl.sysid,
        "t0_sim_s": data.t0_sim_s, "t0_source": data.t0_source,
        "windows_s": [list(w) for w in windows],
        "sources": sources,
        "verdict": report_verdict(data, limits),
        "events": [{"t_s": t, "what": what} for t, what in events],
        "armed_intervals_s": [[a - data.t0_sim_s, b - data.t0_sim_s if math.isfinite(b) else None]
                              for a, b in tl.armed_intervals],
        "items_reached": [{"t_s": t - data.t0_sim_s, "seq": s} for t, s in tl.reached],
        "controller": controller, "wind": wind,
        "truth_vs_estimate_median_m": data.truth_vs_estimate_median_m,
        "warnings": list(data.warnings),
    }
    if flight:
        report["flight"] = flight
    paper = _paper_values(controller, wind)
    if paper:
        report["paper_mean_abs_err_m"] = paper
    return report


def _paper_values(controller: str | None, wind: str | None) -> dict | None:
    if controller is None or wind is None:
        return None
    vals = {ax: PAPER_MEAN_ABS_ERR_M[ax].get(wind, {}).get(controller) for ax in AXES}
    return vals if all(v is not None for v in vals.values()) else None


# ---------------------------------------------------------------------------------- output
def _f(v, digits: int = 4) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _interrupted(report: dict) -> bool:
    """Whether the flight left its mission (qball-paper-flight's report: judged failed for
    that, before its samples were)."""
    return bool((report.get("flight") or {}).get("interrupted"))


def markdown_table(report: dict) -> str:
    """The report as Markdown (what ``table.md`` holds and the CLI prints)."""
    windows = [tuple(w) for w in report["windows_s"]]
    lines: list[str] = []
    add = lines.append
    add("# Flight report")
    add("")
    truth = f", truth log {report['truth']}" if report.get("truth") else ""
    add(f"Telemetry log {report['tlog']} (system {report['system']}){truth}. Flight time "
        f"t = sim time - {report['t0_sim_s']:.3f} s (t = 0 at {report['t0_source']}).")
    for w in report.get("warnings") or ():
        add("")
        add(f"**Warning:** {w}")
    flight = report.get("flight") or {}
    if flight.get("description"):
        add(flight["description"])
    add("Mean |error| = mean over the samples of |r_d - r| per axis (m, world frame ENU) while "
        "armed; swing = total rope angle from the vertical (deg).")
    add("")
    add("## Tracking error, m")
    add("")
    add("| source | window | mean abs X | mean abs Y | mean abs Z | RMS X | RMS Y | RMS Z | "
        "max norm | samples |")
    add("|---|---|---|---|---|---|---|---|---|---|")
    for src, label in SOURCES.items():
        met = report["sources"].get(src)
        if met is None:
            continue
        for w in windows:
            k = window_key(w)
            cells = [_f(met.get(f"mean_abs_err_{ax}_{k}_m")) for ax in AXES]
            cells += [_f(met.get(f"rms_err_{ax}_{k}_m")) for ax in AXES]
            cells.append(_f(met.get(f"max_err_norm_{k}_m")))
            add(f"| {label} | {window_label(w)} | " + " | ".join(cells)
                + f" | {met.get(f'n_samples_{k}', 0)} |")
    paper = report.get("paper_mean_abs_err_m")
    if paper:
        add(f"| paper Tables 2-4 ({report['controller']}, {report['wind']} wind) | "
            f"window not stated | " + " | ".join(_f(paper[ax]) for ax in AXES)
            + " | – | – | – | – | – |")
    add("")
    add("## Swing, deg")
    add("")
    checked = bool(report.get("truth"))
    add("Only while the rope carries the payload (taut, payload off the ground); \"not loaded\" "
        "is the share of the window left out" + ("." if checked else
                                                 ": without a truth log the autopilot's own rope "
                                                 "state (its ROPE telemetry) decides, and where "
                                                 "the tlog has none nothing is left out."))
    add("")
    add("| source | window | max | RMS | not loaded |")
    add("|---|---|---|---|---|")
    for src, label in SOURCES.items():
        met = report["sources"].get(src)
        if met is None:
            continue
        for w in windows:
            k = window_key(w)
            excl = met.get(f"swing_excluded_fraction_{k}")
            add(f"| {label} | {window_label(w)} | {_f(met.get(f'swing_max_{k}_deg'), 2)} | "
                f"{_f(met.get(f'swing_rms_{k}_deg'), 2)} | "
                f"{'–' if excl is None else f'{100 * excl:.1f} %'} |")
    verdict = report.get("verdict")
    if verdict:
        lim = verdict["limits"]
        add("")
        add("## Verdict")
        add("")
        if verdict["failed"] is None:
            add(f"**{'; '.join(verdict['reasons'])}**")
        elif verdict["failed"]:
            add("**FAILED**: " + "; ".join(verdict["reasons"]))
        else:
            add("**ok**")
        sat = verdict.get("saturated_fraction")
        add("")
        add(f"Judged on the {verdict['source']} over [{lim['window_s'][0]:g}, "
            f"{lim['window_s'][1]:g}] s: failed when diverged, mean |error| X or Y > "
            f"{lim['max_mean_abs_err_xy_m']:g} m, Z > {lim['max_mean_abs_err_z_m']:g} m, "
            f"saturated > {100 * lim['max_saturated_fraction']:g} % of the samples "
            + (f"(this flight: {100 * sat:.2f} %) " if sat is not None else
               "(no SAT telemetry: not judged) " if verdict["failed"] is not None
               and not _interrupted(report) else "")
            + f"or swing > {lim['max_swing_deg']:g} deg.")
    if report.get("events"):
        add("")
        add("Events: " + "; ".join(f"t = {e['t_s']:g} s {e['what']}" for e in report["events"]))
    return "\n".join(lines)


def write_outputs(report: dict, data: FlightData, out_dir: Path, *, plots: bool = True,
                  paper_figures: bool = False) -> list[Path]:
    """table.md, table.json and the figures; returns the files written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    md = out_dir / "table.md"
    md.write_text(markdown_table(report) + "\n", encoding="utf-8")
    js = out_dir / "table.json"
    with open(js, "w", encoding="utf-8", newline="\n") as f:
        json.dump(jsonable(report), f, indent=2, allow_nan=False)
        f.write("\n")
    written = [md, js]
    if plots:
        windows = [tuple(w) for w in report["windows_s"]]
        events = [(e["t_s"], e["what"]) for e in report.get("events", [])]
        written += write_flight_figures(data, out_dir, windows=windows, events=events)
        if paper_figures and data.truth_t_s is not None and report.get("controller") \
                and report.get("wind"):
            written += write_paper_figures(data, out_dir, report["controller"], report["wind"])
    return written


def write_paper_figures(data: FlightData, out_dir: Path, controller: str,
                        wind: str) -> list[Path]:
    """The paper's Figs. 4-12 from the truth log, drawn by the experiment's figure code
    (:func:`gcs_tools.figures.write_paper_figures`: a SITL flight and an in-process flight look
    alike; the attitude setpoints are not in the telemetry and are left out)."""
    n = len(data.truth_t_s)
    ref = np.stack([np.interp(data.truth_t_s, data.ref_t_s, data.ref_enu_m[:, i])
                    for i in range(3)], axis=1)
    arrays = {
        "t_s": data.truth_t_s,
        "pos_enu_m": data.truth_pos_m,
        "payload_pos_enu_m": data.truth_payload_m,
        "ref_pos_enu_m": ref,
        "ref_yaw_rad": np.zeros(n),
        "euler_rpy_rad": data.truth_euler_rad,
        "euler_setpoint_rpy_rad": np.full((n, 3), np.nan),
        "swing_angles_rad": data.truth_swing_ab_rad,
    }
    return _paper_figures({group_key(controller, wind): arrays}, [wind], out_dir)
