"""The vertical channel before and after the disturbance observer (docs/VERTICAL_CHANNEL.md).

Flies the paper's scenario in-process (``qball_flights.inprocess.fly_paper``: take-off, helix from
5 s, wind from 15 s, the autopilot's estimator) with the Rbf controller twice per seed and wind:
with the previous vertical channel (z gains (k1, k2, mu) = (3, 8, 2), no disturbance observer)
and with the current defaults. Prints per wind the mean |error| X, Y, Z over [5, 35] s (mean and
std over seeds, and Z over [5, 15] and [15, 35] s), and the share of the Z error variance over
[15, 35] s in frequency bands, and draws the figure: the Z error of one flight, the amplitude
spectrum of the Z error over [15, 35] s averaged over seeds, and the observer's estimate against
the vertical wind the vehicle meets.

    python benchmarks/vertical_channel.py [--seeds 10] [--out docs/figures/vertical_channel.png]
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from autopilot.control import layout as cl
from qball_flights.inprocess import fly_paper
from sitl import layout as sl

# the vertical channel before this change: the z gains of the previous defaults, no observer
PREVIOUS = {"POS_Z_K1": 3.0, "POS_Z_K2": 8.0, "POS_Z_MU": 2.0, "POS_Z_DOB_WN": 0.0}
CASES = (("previous", PREVIOUS), ("current", {}))
BANDS_RAD_S = ((0.0, 1.0), (1.0, 3.0), (3.0, 10.0), (10.0, 1e9))
WIND_ON_S = (15.0, 35.0)


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def z_error_spectrum(t_s: np.ndarray, ez_m: np.ndarray, window_s=WIND_ON_S):
    """One-sided amplitude spectrum of the Z error over ``window_s`` (Hann window, mean
    removed): (angular frequencies rad/s, amplitude density m/sqrt(rad/s), power per bin)."""
    m = (t_s >= window_s[0]) & (t_s < window_s[1])
    x = ez_m[m] - ez_m[m].mean()
    dt = float(np.median(np.diff(t_s)))
    w = np.hanning(len(x))
    X = np.fft.rfft(x * w)
    # power per bin, normalised so that the bins add up to the windowed variance
    p = np.abs(X) ** 2 / (np.sum(w ** 2) * len(x)) * 2.0
    p[0] /= 2.0
    omega = 2.0 * np.pi * np.fft.rfftfreq(len(x), dt)
    d_omega = omega[1] - omega[0]
    return omega, np.sqrt(p / d_omega), p


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=_positive_int, default=10, help="seeds 0 .. N-1 (default 10)")
    ap.add_argument("--out", default="", help="write the figure (PNG) here")
    args = ap.parse_args(argv)

    flights = {}
    for wind in ("weak", "strong"):
        for name, ov in CASES:
            flights[wind, name] = [fly_paper("rbf", wind, s, gain_overrides=ov)
                                   for s in range(args.seeds)]

    print(f"Rbf, paper scenario, observer, seeds 0-{args.seeds - 1}: mean |error| m, "
          "mean ± std over seeds")
    print("| wind | vertical channel | X [5, 35] s | Y [5, 35] s | Z [5, 35] s | Z [5, 15] s "
          "| Z [15, 35] s | Z variance [15, 35] s below 1 / 1-3 / 3-10 / above 10 rad/s |")
    print("|---|---|---|---|---|---|---|---|")
    spectra = {}
    for (wind, name), fl in flights.items():
        rows = []
        shares = []
        amps = []
        for f in fl:
            t = f.log.t_s
            e = f.reference[:, 0:3] - f.log.pos_enu_m
            def mean_abs(ax, lo, hi):
                m = (t >= lo) & (t <= hi)
                return np.abs(e[m, ax]).mean()
            rows.append([mean_abs(0, 5, 35), mean_abs(1, 5, 35), mean_abs(2, 5, 35),
                         mean_abs(2, 5, 15), mean_abs(2, 15, 35)])
            omega, amp, p = z_error_spectrum(t, e[:, 2])
            amps.append(amp)
            tot = p[1:].sum()
            shares.append([p[(omega >= lo) & (omega < hi) & (omega > 0)].sum() / tot
                           for lo, hi in BANDS_RAD_S])
        r = np.array(rows)
        sh = np.mean(shares, axis=0)
        spectra[wind, name] = (omega, np.sqrt(np.mean(np.array(amps) ** 2, axis=0)))
        cells = " | ".join(f"{m:.4f} ± {s:.4f}" for m, s in zip(r.mean(0), r.std(0)))
        print(f"| {wind} | {name} | {cells} | " + " / ".join(f"{100 * v:.0f} %" for v in sh)
              + " |")

    if args.out:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, axs = plt.subplots(3, 1, figsize=(7.5, 8.0))
        colours = {"previous": "tab:red", "current": "tab:blue"}
        for name, _ in CASES:
            f = flights["strong", name][0]
            ez = f.reference[:, 2] - f.log.pos_enu_m[:, 2]
            axs[0].plot(f.log.t_s, 1e3 * ez, lw=0.7, color=colours[name], label=name)
            omega, amp = spectra["strong", name]
            axs[1].loglog(omega[1:], 1e3 * amp[1:], lw=0.8, color=colours[name],
                          label=f"{name}, strong")
            omega, amp = spectra["weak", name]
            axs[1].loglog(omega[1:], 1e3 * amp[1:], lw=0.8, ls=":", color=colours[name],
                          label=f"{name}, weak")
        axs[0].set(xlabel="t, s", ylabel="Z error, mm", xlim=(0, 35),
                   title="Rbf, strong wind from 15 s, seed 0")
        axs[0].legend(loc="upper left", fontsize=8)
        axs[1].axvline(15.0, color="grey", lw=0.6, ls="--")
        axs[1].text(15.5, axs[1].get_ylim()[0] * 3, "motors 15 rad/s", fontsize=7, color="grey")
        axs[1].set(xlabel="angular frequency, rad/s", ylabel="mm/sqrt(rad/s)",
                   title=f"Z error over [15, 35] s, amplitude spectrum (RMS over {args.seeds} "
                         "seeds)", xlim=(0.3, 400))
        axs[1].legend(fontsize=7, ncol=2)
        f = flights["strong", "current"][0]
        t = f.log.t_s
        axs[2].plot(t, f.diag[:, cl.D_DHAT + 2], lw=0.7, color="tab:blue",
                    label="z disturbance estimate (observer + Rbf), m/s^2")
        axs[2].plot(t, f.log.aux[:, sl.A_WIND + 2], lw=0.7, color="tab:green", alpha=0.8,
                    label="vertical wind at the vehicle, m/s")
        axs[2].set(xlabel="t, s", xlim=(14, 35), ylim=(-2.5, 2.5),
                   title="current: what the observer sees (strong wind, seed 0)")
        axs[2].legend(fontsize=7, loc="upper left")
        fig.tight_layout()
        fig.savefig(args.out, dpi=72)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
