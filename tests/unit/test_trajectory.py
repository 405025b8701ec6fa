"""The paper's reference (autopilot.trajectory): quintic take-off, the helix of Section 4 with
its abrupt start, the smoothed onset, and derivative consistency by finite differences.

Layout of the returned vector: R_* of autopilot.control.layout (position, velocity,
acceleration in world ENU, yaw).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.control import layout as cl
from autopilot.trajectory import paper_reference, paper_reference_array

POS = slice(cl.R_POS, cl.R_POS + 3)
VEL = slice(cl.R_VEL, cl.R_VEL + 3)
ACC = slice(cl.R_ACC, cl.R_ACC + 3)
HELIX_SPEED_M_S = math.hypot(2.0 * math.pi / 10.0, 0.1)  # 0.6362


def ref(t_s: float, onset_s: float = 0.0, takeoff_start_s: float = 0.0) -> np.ndarray:
    out = np.full(cl.N_REF, np.nan)
    paper_reference(t_s, onset_s, takeoff_start_s, out)
    return out


def central_difference(t_s: float, sl: slice, h: float = 1e-5, **kw) -> np.ndarray:
    return (ref(t_s + h, **kw)[sl] - ref(t_s - h, **kw)[sl]) / (2.0 * h)


def test_passes_the_start_point_at_5_s():
    """At t = 5 s the reference is (0, 0, 0.5) in both modes, with yaw 0."""
    for onset in (0.0, 2.0):
        r = ref(5.0, onset_s=onset)
        assert r[POS] == pytest.approx([0.0, 0.0, 0.5], abs=1e-12)
        assert r[cl.R_YAW] == 0.0


def test_helix_is_the_papers_formula():
    """For 5 <= t <= 35 s (abrupt mode): r = [2 cos(pi t/10), -2 sin(pi t/10) + 2, 0.1 t]."""
    for t in np.linspace(5.0, 35.0, 61):
        w = math.pi / 10.0
        expect = [2 * math.cos(w * t), -2 * math.sin(w * t) + 2, 0.1 * t]
        assert ref(t)[POS] == pytest.approx(expect, abs=1e-12)


def test_abrupt_mode_velocity_jumps_at_the_start():
    """Given the paper's abrupt start (onset 0),
    then the velocity is zero just before 5 s and (-0.628, 0, 0.1) m/s from 5 s on
    (a 0.636 m/s jump), while the position is continuous."""
    before, at = ref(5.0 - 1e-9), ref(5.0)
    assert before[VEL] == pytest.approx([0.0, 0.0, 0.0], abs=1e-6)
    assert at[VEL] == pytest.approx([-0.2 * math.pi, 0.0, 0.1], abs=1e-12)
    assert at[VEL] == pytest.approx([-0.628, 0.0, 0.1], abs=5e-4)
    assert np.linalg.norm(at[VEL]) == pytest.approx(0.636, abs=5e-4)
    assert before[POS] == pytest.approx(at[POS], abs=1e-9)


@pytest.mark.parametrize("onset_s", [1.0, 2.0, 3.0])
def test_smooth_mode_is_continuous_through_the_onset(onset_s):
    """Given a smoothed onset,
    when the reference is sampled finely around t = 5..5 + onset (+1 s),
    then the returned velocity and acceleration equal the finite differences of position and
    velocity to 1e-6, and position, velocity and acceleration are continuous (no step larger
    than the slope over 1 ms allows)."""
    ts = np.linspace(4.5, 5.0 + onset_s + 1.0, 1001)
    for t in ts:
        r = ref(t, onset_s=onset_s)
        assert central_difference(t, POS, onset_s=onset_s) == pytest.approx(r[VEL], abs=1e-6)
        assert central_difference(t, VEL, onset_s=onset_s) == pytest.approx(r[ACC], abs=1e-6)
    fine = paper_reference_array(np.arange(4.9, 5.1, 1e-4), onset_s=onset_s)
    for sl, bound in ((POS, 1e-3), (VEL, 1e-3), (ACC, 1e-2)):
        assert np.abs(np.diff(fine[:, sl], axis=0)).max() < bound


@pytest.mark.parametrize("onset_s", [1.0, 2.0])
def test_smooth_mode_reaches_helix_speed_after_the_onset(onset_s):
    """Given a smoothed onset, then the speed rises monotonically from 0 at 5 s to the helix
    speed 0.636 m/s at 5 s + onset and stays there, and from then on the reference is the
    paper's helix onset/2 seconds behind the paper's clock."""
    ts = np.linspace(5.0, 5.0 + onset_s, 201)
    speed = np.linalg.norm(paper_reference_array(ts, onset_s=onset_s)[:, VEL], axis=1)
    assert speed[0] == pytest.approx(0.0, abs=1e-12)
    assert np.all(np.diff(speed) >= -1e-12)
    for t in np.linspace(5.0 + onset_s, 35.0, 31):
        r = ref(t, onset_s=onset_s)
        assert np.linalg.norm(r[VEL]) == pytest.approx(HELIX_SPEED_M_S, rel=1e-12)
        assert HELIX_SPEED_M_S == pytest.approx(0.636, abs=5e-4)
        assert r[POS] == pytest.approx(ref(t - onset_s / 2.0)[POS], abs=1e-12)


@pytest.mark.parametrize("takeoff_start_s", [0.0, 2.0])
def test_take_off_quintic(takeoff_start_s):
    """Given the take-off from z = 0 (at and before takeoff_start_s) to 0.5 m at 5 s,
    then the reference stays at the origin with zero derivatives until the start, reaches
    0.5 m at 5 s with zero velocity and acceleration at both ends, passes half height at mid
    time (quintic symmetry) with peak speed 1.875 * 0.5 / T, never leaves the z axis and
    rises monotonically."""
    T = 5.0 - takeoff_start_s
    for t in (-1.0, takeoff_start_s - 0.5, takeoff_start_s):
        assert np.all(ref(t, takeoff_start_s=takeoff_start_s)[:9] == 0.0)
    end = ref(5.0 - 1e-12, takeoff_start_s=takeoff_start_s)
    assert end[POS] == pytest.approx([0.0, 0.0, 0.5], abs=1e-9)
    assert end[VEL] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    assert end[ACC] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    start = ref(takeoff_start_s + 1e-12, takeoff_start_s=takeoff_start_s)
    assert start[VEL] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    assert start[ACC] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    mid = ref(takeoff_start_s + T / 2, takeoff_start_s=takeoff_start_s)
    assert mid[cl.R_POS + 2] == pytest.approx(0.25, abs=1e-12)
    assert mid[cl.R_VEL + 2] == pytest.approx(1.875 * 0.5 / T, rel=1e-12)
    arr = paper_reference_array(np.linspace(takeoff_start_s, 5.0 - 1e-9, 500),
                                takeoff_start_s=takeoff_start_s)
    assert np.all(arr[:, cl.R_POS:cl.R_POS + 2] == 0.0)
    assert np.all(np.diff(arr[:, cl.R_POS + 2]) >= 0.0)


@pytest.mark.parametrize("onset_s", [0.0, 2.0])
def test_derivatives_consistent_everywhere(onset_s):
    """Over t in [-1, 40] s (also beyond the helix's 35 s), away from the abrupt start's jump,
    the returned velocity and acceleration are the derivatives of position and velocity
    (central differences, 1e-6)."""
    for t in np.linspace(-1.0, 40.0, 823):
        if onset_s == 0.0 and abs(t - 5.0) < 1e-3:
            continue
        r = ref(t, onset_s=onset_s)
        assert central_difference(t, POS, onset_s=onset_s) == pytest.approx(r[VEL], abs=1e-6), t
        assert central_difference(t, VEL, onset_s=onset_s) == pytest.approx(r[ACC], abs=1e-6), t


def test_array_matches_pointwise_and_writes_every_entry():
    """paper_reference overwrites all 10 entries (stale values in the output vector do not
    survive), and paper_reference_array equals the pointwise calls."""
    ts = np.array([-0.5, 0.0, 2.5, 4.999, 5.0, 6.3, 20.0, 35.0])
    arr = paper_reference_array(ts, onset_s=1.5, takeoff_start_s=0.5)
    for k, t in enumerate(ts):
        r = ref(t, onset_s=1.5, takeoff_start_s=0.5)
        assert np.all(np.isfinite(r))
        assert np.array_equal(arr[k], r)
