"""The swing a controller cannot remove (MODEL.md section 3.3): a payload in wind hangs at its
drag angle, and the flight metrics split the rope angle into that quasi-static part and the
dynamic swing around it (gcs_tools.verdict).

Frames: world ENU (z up); the rope direction n points from the vehicle to the payload.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from gcs_tools.verdict import (PayloadAero, quasi_static_rope_dir, swing_decomposition_deg,
                               window_metrics)
from sitl import layout as ly

WIND_M_S = 6.7  # the paper's strong wind
WIND_TO_DEG = 30.0
RHO = 1.225
CDA_P = 0.005
M_P = 0.2
G = 9.81
L_M = 0.4


def drag_angle_rad(wind_m_s: float = WIND_M_S) -> float:
    """atan(F_drag / (m g)) of a payload at rest in a steady wind."""
    return math.atan(0.5 * RHO * CDA_P * wind_m_s ** 2 / (M_P * G))


def steady_wind_stand(lab_config, make_sim):
    """The vehicle held on the test stand, air and drag on, a steady 6.7 m/s wind toward 30 deg
    from t = 0 (no turbulence, no slow variation, no gusts, no ramp)."""
    return make_sim(lab_config,
                    environment={"ground": False, "air_density_kg_m3": RHO},
                    payload={"mass_kg": M_P, "drag_area_m2": CDA_P, "rope_length_m": L_M},
                    wind={"mean_speed_m_s": WIND_M_S, "direction_to_deg": WIND_TO_DEG,
                          "speed_variation": 0.0, "direction_variation_deg": 0.0,
                          "onset_s": 0.0, "ramp_s": 0.0, "turbulence": False},
                    sim={"vehicle_fixed": True})


def hang_payload(sim, angle_rad: float) -> None:
    """Put the payload at rest on the taut rope, tilted by ``angle_rad`` downwind."""
    c = math.radians(WIND_TO_DEG)
    n = np.array([math.sin(angle_rad) * math.cos(c), math.sin(angle_rad) * math.sin(c),
                  -math.cos(angle_rad)])
    r = sim.X[ly.X_POS:ly.X_POS + 3].copy()
    sim.set_state(vel_enu_m_s=np.zeros(3), payload_pos_enu_m=r + L_M * n,
                  payload_vel_enu_m_s=np.zeros(3))


def rope_angles(sim, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Per physics step: (total rope angle from the vertical, rad; the rope's horizontal
    displacement along the wind over L, i.e. the sine of the angle in the wind's plane)."""
    c = math.radians(WIND_TO_DEG)
    along = np.array([math.cos(c), math.sin(c), 0.0])
    total, downwind = [], []
    for _ in range(n_steps):
        sim.step(np.zeros(4), 1)
        d = sim.X[ly.X_PPOS:ly.X_PPOS + 3] - sim.X[ly.X_POS:ly.X_POS + 3]
        total.append(math.acos(-d[2] / np.linalg.norm(d)))
        downwind.append(float(d @ along) / np.linalg.norm(d))
    return np.array(total), np.array(downwind)


def test_payload_in_steady_wind_rests_at_its_drag_angle(lab_config, make_sim):
    """Given the vehicle held still in a steady 6.7 m/s wind and the payload put at rest at
    the drag angle atan(1/2 rho CdA w^2 / (m g)) = 4.01 deg downwind,
    when 5 s are simulated,
    then the rope stays at that angle within 1e-4 deg (it is the equilibrium: any other angle
    would swing about the true one with the difference as amplitude)."""
    theta = drag_angle_rad()
    assert math.degrees(theta) == pytest.approx(4.0, abs=0.02)  # MODEL.md section 2.4 table
    sim = steady_wind_stand(lab_config, make_sim)
    hang_payload(sim, theta)
    total, _ = rope_angles(sim, 5000)
    assert np.max(np.abs(np.degrees(total - theta))) < 1e-4
    # a payload put 1 deg off the drag angle does swing: the check above can fail
    sim = steady_wind_stand(lab_config, make_sim)
    hang_payload(sim, theta + math.radians(1.0))
    total, _ = rope_angles(sim, 1000)
    assert np.max(np.abs(np.degrees(total - theta))) > 0.9


def test_payload_released_hanging_straight_swings_about_its_drag_angle(lab_config, make_sim):
    """Given the vehicle held still in the steady wind and the payload released at rest hanging
    straight down,
    when 20 s are simulated (about 16 periods, the payload's drag damping it),
    then the downwind swing oscillates about the drag angle: its mean over the last 10 s is
    sin(4.01 deg) within 1 %, and the swing has decayed (the payload settles there)."""
    theta = drag_angle_rad()
    sim = steady_wind_stand(lab_config, make_sim)
    hang_payload(sim, 0.0)
    _, downwind = rope_angles(sim, 20000)
    late = downwind[10000:]
    assert np.mean(late) == pytest.approx(math.sin(theta), rel=0.01)
    early_amp = np.ptp(downwind[:2000])
    assert np.ptp(downwind[-2000:]) < 0.8 * early_amp


# --- the quasi-static direction and the metric -------------------------------------------------


def test_quasi_static_direction_is_the_drag_angle_at_rest_and_the_lean_on_a_circle():
    """Given a payload at rest in a steady wind (no acceleration), and one on a circle of 2 m
    at pi/10 rad/s in still air,
    then the quasi-static rope angle from the vertical is the drag angle downwind, and
    atan(omega^2 R / g) toward the outside of the circle (the centripetal lean, 1.15 deg)."""
    c = math.radians(WIND_TO_DEG)
    wind = np.array([[WIND_M_S * math.cos(c), WIND_M_S * math.sin(c), 0.0]])
    n = quasi_static_rope_dir(np.zeros((1, 3)), wind, np.zeros((1, 3)))
    _, qs = swing_decomposition_deg(n, n)
    assert qs[0] == pytest.approx(math.degrees(drag_angle_rad()), abs=1e-9)
    assert n[0, 0] / n[0, 1] == pytest.approx(1.0 / math.tan(c))  # downwind
    w, r = math.pi / 10.0, 2.0
    acc = np.array([[-w * w * r, 0.0, 0.0]])  # at (+R, 0): toward the centre
    n = quasi_static_rope_dir(np.zeros((1, 3)), np.zeros((1, 3)), acc)
    _, qs = swing_decomposition_deg(n, n)
    assert qs[0] == pytest.approx(math.degrees(math.atan(w * w * r / G)), abs=1e-9)
    assert qs[0] == pytest.approx(1.15, abs=0.01)
    assert n[0, 0] > 0.0  # the payload leans outward
    # a heavier payload leans less in the same wind
    heavy = quasi_static_rope_dir(np.zeros((1, 3)), wind, np.zeros((1, 3)),
                                  PayloadAero(mass_kg=0.4))
    f_n = 0.5 * RHO * CDA_P * WIND_M_S ** 2
    assert swing_decomposition_deg(heavy, heavy)[1][0] == pytest.approx(
        math.degrees(math.atan(f_n / (0.4 * G))), abs=1e-9)


def test_dynamic_swing_is_the_angle_from_the_quasi_static_direction():
    """Given a rope 3 deg beyond its quasi-static direction in the same vertical plane, and one
    3 deg off it sideways,
    then the dynamic swing is 3 deg for both, while the total angle differs."""
    qs = quasi_static_rope_dir(np.zeros((2, 3)), np.array([[WIND_M_S, 0.0, 0.0]] * 2),
                               np.zeros((2, 3)))
    th = math.atan2(qs[0, 0], -qs[0, 2])
    d = math.radians(3.0)
    rope = np.array([[math.sin(th + d), 0.0, -math.cos(th + d)],
                     [math.sin(th) * math.cos(d), math.sin(d), -math.cos(th) * math.cos(d)]])
    dyn, qs_deg = swing_decomposition_deg(0.4 * rope, qs)
    assert dyn == pytest.approx([3.0, 3.0], abs=1e-9)
    assert qs_deg == pytest.approx([math.degrees(th)] * 2, abs=1e-9)


def test_window_metrics_report_dynamic_swing_and_the_floor_over_the_loaded_samples():
    """Given swing, dynamic swing and quasi-static samples with one unloaded sample (the
    payload on the ground) in the window,
    then swing_dyn_max/rms and swing_qs_rms count the same loaded samples as the swing, and a
    window without loaded samples has none of them."""
    t = np.array([5.0, 6.0, 7.0, 8.0])
    err = np.zeros((4, 3))
    m = window_metrics(t, err, [(5.0, 8.0), (9.0, 10.0)],
                       swing_deg=np.array([4.0, 5.0, 90.0, 3.0]),
                       swing_loaded=np.array([True, True, False, True]),
                       swing_dyn_deg=np.array([1.0, 2.0, 80.0, 2.0]),
                       swing_qs_deg=np.array([4.0, 4.0, 4.0, 4.0]))
    assert m["swing_dyn_max_5_8_deg"] == 2.0
    assert m["swing_dyn_rms_5_8_deg"] == pytest.approx(math.sqrt(3.0))
    assert m["swing_qs_rms_5_8_deg"] == pytest.approx(4.0)
    assert "swing_dyn_rms_9_10_deg" not in m and "swing_qs_rms_9_10_deg" not in m


@pytest.mark.slow
def test_paper_flight_metrics_split_the_swing_into_floor_and_dynamic_swing():
    """Given the paper's helix (rbf, strong wind, seed 0) flown in-process with and without
    swing control,
    then its metrics carry the dynamic swing and the quasi-static floor per window, the total
    RMS is the root sum of squares of the two within 3 % (the dynamic swing is the deviation
    from the floor's direction), the floor is the same with and without swing control within
    5 % (it is set by the wind and the reference, not the controller), and swing control
    lowers the dynamic swing RMS at least 2x."""
    from qball_flights.inprocess import fly_paper

    on = fly_paper("rbf", "strong", 0).metrics
    off = fly_paper("rbf", "strong", 0, swing_control=False).metrics
    for m in (on, off):
        for k in ("5_35", "15_35"):
            total, qs, dyn = (m[f"swing_rms_{k}_deg"], m[f"swing_qs_rms_{k}_deg"],
                              m[f"swing_dyn_rms_{k}_deg"])
            assert math.hypot(qs, dyn) == pytest.approx(total, rel=0.03), (k, total, qs, dyn)
    assert on["swing_qs_rms_5_35_deg"] == pytest.approx(off["swing_qs_rms_5_35_deg"], rel=0.05)
    assert off["swing_dyn_rms_5_35_deg"] >= 2.0 * on["swing_dyn_rms_5_35_deg"]
