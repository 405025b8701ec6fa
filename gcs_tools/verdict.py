"""Flight metrics over explicit time windows, and the one definition of a failed flight.

Both the in-process flights (:func:`qball_flights.inprocess.flight_metrics`, the experiment and
campaign tables) and the SITL flight report (:mod:`gcs_tools.report`) compute their numbers
with :func:`window_metrics` and judge them with :func:`flight_verdict`, so "failed" means the
same thing everywhere. This module needs only numpy (the report imports it without loading
the compiled simulator).

Metric names (window [lo, hi] s -> key suffix ``f"{lo:g}_{hi:g}"``, e.g. ``5_35``):

* ``n_samples_K``; ``mean_abs_err_{x,y,z}_K_m``, ``rms_err_{x,y,z}_K_m``,
  ``max_abs_err_{x,y,z}_K_m``, ``max_err_norm_K_m``: tracking error r_d - r (world ENU, m)
  over the samples with lo <= t <= hi;
* ``swing_max_K_deg``, ``swing_rms_K_deg``: total rope angle from the vertical, only over
  the samples where the rope carries the payload (taut, payload off the ground): a payload
  lying on the ground or a slack rope has no meaningful swing angle (a payload resting next to
  a landed vehicle reads 90 deg). Left out when no such sample is in the window;
* ``swing_excluded_fraction_K``: the fraction of the window's samples left out of the swing;
* ``swing_dyn_max_K_deg``, ``swing_dyn_rms_K_deg``: the dynamic swing, the angle between the
  rope and its quasi-static direction (:func:`quasi_static_rope_dir`: where a payload in
  equilibrium would hang, given its drag in the air it sees and the reference's
  acceleration) -- the part of the swing a controller can remove; same samples as the swing;
* ``swing_qs_rms_K_deg``: RMS of the quasi-static angle from the vertical over the same
  samples, the lowest total-angle RMS any controller could reach (dynamic swing zero).
  These three only where the truth (payload velocity, wind) and the reference are given.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

__all__ = ["CONTROLLER_FAULT", "DEFAULT_WINDOWS_S", "FlightLimits", "PayloadAero", "Verdict", "flight_verdict",
           "quasi_static_rope_dir", "rope_loaded", "swing_decomposition_deg", "window_key",
           "window_label", "window_metrics"]

#: The paper's windows: the whole helix (abrupt start at 5 s included) and wind on.
DEFAULT_WINDOWS_S: tuple[tuple[float, float], ...] = ((5.0, 35.0), (15.0, 35.0))
AXES = ("x", "y", "z")
#: How an in-process flight's error begins when a controller of the user's own failed (it
#: raised, or returned no valid command; the built-in flew on): such a flight counts as
#: stopped early (``diverged``), and its verdict says "controller fault", not "diverged"
CONTROLLER_FAULT = "controller fault"


def window_key(window: tuple[float, float]) -> str:
    """Key suffix of a window: (5, 35) -> ``"5_35"``."""
    return f"{window[0]:g}_{window[1]:g}"


def window_label(window: tuple[float, float]) -> str:
    return f"[{window[0]:g}, {window[1]:g}] s"


def check_windows(windows: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    """The windows as float pairs; ValueError (one line) unless each is finite with hi > lo."""
    out = []
    for w in windows:
        try:
            lo, hi = (float(v) for v in w)
        except (TypeError, ValueError):
            raise ValueError(f"window {w!r} is not a pair (lo, hi) of seconds") from None
        if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
            raise ValueError(f"window {w!r} must be finite with hi > lo")
        out.append((lo, hi))
    if not out:
        raise ValueError("no window given")
    return out


def rope_loaded(aux: np.ndarray) -> np.ndarray:
    """Per row of a truth log's aux array: True where the rope is taut and the payload is off
    the ground (truth layout A_TAUT / A_PCONTACT), i.e. where a swing angle means something."""
    from qball_common import truth_layout as sl

    return (aux[:, sl.A_TAUT] > 0.5) & (aux[:, sl.A_PCONTACT] < 0.5)


@dataclass(frozen=True)
class PayloadAero:
    """What the quasi-static rope direction needs of the payload and the air (the simulator's
    defaults, MODEL.md section 2.4: a 0.2 kg package of CdA 0.005 m^2 in air of 1.225 kg/m^3)."""
    mass_kg: float = 0.2
    drag_area_m2: float = 0.005  # Cd * A of the payload, m^2
    air_density_kg_m3: float = 1.225
    gravity_m_s2: float = 9.81


def quasi_static_rope_dir(payload_vel_enu_m_s: np.ndarray, wind_enu_m_s: np.ndarray,
                          ref_acc_enu_m_s2: np.ndarray,
                          aero: PayloadAero = PayloadAero()) -> np.ndarray:
    """Unit vectors (n, 3), vehicle -> payload, world ENU: the direction of a rope whose payload
    is in equilibrium with its drag and the reference's acceleration.

    A payload that moves with the vehicle (acceleration a = the reference's) and feels the
    drag F = 1/2 rho CdA |w - v_p| (w - v_p) (relative airspeed of its own velocity v_p) is
    held by the rope tension T = m (a + g e_z) - F along the rope, so the rope points along
    F / m - a - g e_z from the vehicle. No controller can remove this angle: it is the swing a
    perfectly damped payload still has (the drag angle atan(F / (m g)) in steady wind, the
    centripetal lean on the helix)."""
    v_rel = np.asarray(wind_enu_m_s, float) - np.asarray(payload_vel_enu_m_s, float)
    k = 0.5 * aero.air_density_kg_m3 * aero.drag_area_m2 / aero.mass_kg
    d = (k * np.linalg.norm(v_rel, axis=1, keepdims=True) * v_rel
         - np.asarray(ref_acc_enu_m_s2, float))
    d[:, 2] -= aero.gravity_m_s2
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def swing_decomposition_deg(rope_enu_m: np.ndarray, qs_dir: np.ndarray) -> tuple[np.ndarray,
                                                                                np.ndarray]:
    """(dynamic swing, quasi-static angle) in degrees per sample: the angle between the rope
    ``rope_enu_m`` (vehicle -> payload, any length) and its quasi-static direction ``qs_dir``
    (unit, :func:`quasi_static_rope_dir`), and the angle of ``qs_dir`` from the vertical."""
    rope = np.asarray(rope_enu_m, float)
    n = rope / np.maximum(np.linalg.norm(rope, axis=1, keepdims=True), 1e-12)
    dyn = np.degrees(np.arccos(np.clip(np.sum(n * qs_dir, axis=1), -1.0, 1.0)))
    qs = np.degrees(np.arccos(np.clip(-qs_dir[:, 2], -1.0, 1.0)))
    return dyn, qs


def window_metrics(t_s: np.ndarray, err_m: np.ndarray,
                   windows: Sequence[tuple[float, float]] = DEFAULT_WINDOWS_S, *,
                   swing_t_s: np.ndarray | None = None, swing_deg: np.ndarray | None = None,
                   swing_loaded: np.ndarray | None = None,
                   swing_dyn_deg: np.ndarray | None = None,
                   swing_qs_deg: np.ndarray | None = None) -> dict:
    """Error and swing metrics per window (names in the module doc).

    ``err_m`` (n, 3) at ``t_s``; the swing (deg) at ``swing_t_s`` (default ``t_s``) counts
    only where ``swing_loaded`` is True (default: everywhere) and the value is finite. The
    dynamic swing and the quasi-static angle (deg, :func:`swing_decomposition_deg`), when
    given, are sampled with the swing and count over the same samples.
    Non-finite errors are kept, so a flight that blew up gets NaN means, never a flattering
    number from the samples that happened to stay finite. A window without samples gets
    ``n_samples_K = 0`` and no error values."""
    t_s = np.asarray(t_s, dtype=float)
    err_m = np.asarray(err_m, dtype=float).reshape(-1, 3)
    if swing_deg is not None:
        swing_deg = np.asarray(swing_deg, dtype=float)
        swing_t_s = t_s if swing_t_s is None else np.asarray(swing_t_s, dtype=float)
        usable = np.isfinite(swing_deg)
        if swing_loaded is not None:
            usable &= np.asarray(swing_loaded, dtype=bool)
    out: dict = {}
    for w in check_windows(windows):
        k = window_key(w)
        m = (t_s >= w[0]) & (t_s <= w[1])
        out[f"n_samples_{k}"] = int(m.sum())
        if np.any(m):
            e = err_m[m]
            for i, ax in enumerate(AXES):
                out[f"mean_abs_err_{ax}_{k}_m"] = float(np.abs(e[:, i]).mean())
                out[f"rms_err_{ax}_{k}_m"] = float(np.sqrt((e[:, i] ** 2).mean()))
                out[f"max_abs_err_{ax}_{k}_m"] = float(np.abs(e[:, i]).max())
            out[f"max_err_norm_{k}_m"] = float(np.linalg.norm(e, axis=1).max())
        if swing_deg is None:
            continue
        ms = (swing_t_s >= w[0]) & (swing_t_s <= w[1])
        n_win = int(ms.sum())
        sw = swing_deg[ms & usable]
        if n_win:
            out[f"swing_excluded_fraction_{k}"] = 1.0 - len(sw) / n_win
        if len(sw):
            out[f"swing_max_{k}_deg"] = float(sw.max())
            out[f"swing_rms_{k}_deg"] = float(np.sqrt((sw ** 2).mean()))
            if swing_dyn_deg is not None:
                dyn = np.asarray(swing_dyn_deg, dtype=float)[ms & usable]
                out[f"swing_dyn_max_{k}_deg"] = float(dyn.max())
                out[f"swing_dyn_rms_{k}_deg"] = float(np.sqrt((dyn ** 2).mean()))
            if swing_qs_deg is not None:
                qs = np.asarray(swing_qs_deg, dtype=float)[ms & usable]
                out[f"swing_qs_rms_{k}_deg"] = float(np.sqrt((qs ** 2).mean()))
    return out


@dataclass(frozen=True)
class FlightLimits:
    """What a flight may not exceed and still count as flown (not failed).

    Chosen from measured flights with margin (20 seeds of the paper's scenario per
    controller and wind, README "Flight verdicts"): nominal flights reach at most 0.22 m mean
    |error| X/Y (Bks, strong wind; Rbf 0.06 m), 0.006 m Z, 0.6 % saturated steps and 18 deg
    swing with swing control (37 deg without it). A failed flight is one that no longer
    tracks, rides its limits, or lets the payload swing out of control."""
    window_s: tuple[float, float] = (5.0, 35.0)  # the window the limits apply to, s
    max_mean_abs_err_xy_m: float = 0.30  # mean |error| X and Y each, m
    max_mean_abs_err_z_m: float = 0.05  # mean |error| Z, m
    max_saturated_fraction: float = 0.05  # fraction of control steps with a limit active
    max_swing_deg: float = 60.0  # max total rope angle while the rope carries the payload

    def __post_init__(self) -> None:
        check_windows([self.window_s])
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name != "window_s" and not (isinstance(v, (int, float)) and v > 0
                                             and math.isfinite(v)):
                raise ValueError(f"FlightLimits.{f.name} must be a positive finite number, "
                                 f"got {v!r}")

    def as_dict(self) -> dict:
        return {f.name: (list(getattr(self, f.name)) if f.name == "window_s"
                         else getattr(self, f.name)) for f in dataclasses.fields(self)}


@dataclass(frozen=True)
class Verdict:
    failed: bool
    reasons: tuple[str, ...] = ()

    def __str__(self) -> str:
        return "failed: " + "; ".join(self.reasons) if self.failed else "ok"


def _number(v) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
        return None
    return float(v)


def flight_verdict(metrics: Mapping, limits: FlightLimits = FlightLimits()) -> Verdict:
    """Judge one flight from its metrics (a :func:`window_metrics` / ``flight_metrics`` dict
    or an experiment result row: the same names).

    Failed when: ``diverged`` is true (a non-finite state, or the flight stopped early: the
    row's ``error`` text is quoted), ``controller_fault`` is true (the user's controller
    failed and the built-in flew on; or, in rows of older versions, ``diverged`` with an
    ``error`` that begins with :data:`CONTROLLER_FAULT`: that error is the reason, as is),
    the window has no error samples, a mean |error| is not finite or above its limit, the
    saturated fraction is above its limit, or the max swing (loaded rope only) is above its
    limit. Saturation and swing are judged only when present (a telemetry log without the
    controller's diagnostics has no saturation; a window where the payload never hung has no
    swing)."""
    reasons: list[str] = []
    if metrics.get("diverged") or metrics.get("controller_fault"):
        err = metrics.get("error")
        if isinstance(err, str) and err.startswith(CONTROLLER_FAULT):
            reasons.append(err)
        elif metrics.get("controller_fault") and not metrics.get("diverged"):
            reasons.append(CONTROLLER_FAULT + (f" ({err})" if isinstance(err, str) and err
                                               else ""))
        else:
            reasons.append("diverged" + (f" ({err})" if isinstance(err, str) and err else
                                         " (non-finite state)"))
    w = limits.window_s
    k = window_key(w)
    label = window_label(w)
    for ax in AXES:
        bound = limits.max_mean_abs_err_z_m if ax == "z" else limits.max_mean_abs_err_xy_m
        v = _number(metrics.get(f"mean_abs_err_{ax}_{k}_m"))
        if v is None:  # (with the reason the flight gave, e.g. its process died)
            err = metrics.get("error")
            said = isinstance(err, str) and err and not reasons
            reasons.append(f"no tracking error over {label}" + (f" ({err})" if said else ""))
            break
        if not math.isfinite(v):
            reasons.append(f"mean |error| {ax.upper()} over {label} is not finite")
        elif v > bound:
            reasons.append(f"mean |error| {ax.upper()} {v:.3f} m > {bound:g} m over {label}")
    sat = _number(metrics.get("saturated_fraction"))
    if sat is not None and not sat <= limits.max_saturated_fraction:
        reasons.append(f"saturated {100 * sat:.1f} % of the steps > "
                       f"{100 * limits.max_saturated_fraction:g} %")
    sw = _number(metrics.get(f"swing_max_{k}_deg"))
    if sw is not None and not sw <= limits.max_swing_deg:
        reasons.append(f"swing {sw:.1f} deg > {limits.max_swing_deg:g} deg over {label}")
    return Verdict(bool(reasons), tuple(dict.fromkeys(reasons)))
