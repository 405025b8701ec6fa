"""Flight reports (``qball-gcs report``) from synthetic logs with known answers.

A synthetic qball-autopilot tlog is written with pymavlink: the vehicle (system 1) moves in a
straight line (so the reference reconstructed from the estimate + ERR is exact under linear
interpolation), ERR_X steps from 0.1 to 0.3 m at flight time 15 s, ERR_Y = -0.05 m,
ERR_Z = 0.002 m, the swing estimate is 0.1 rad; a ground station arms it at sim t = 2.5 s
(COMMAND_LONG + the vehicle's COMMAND_ACK), heartbeats say armed from 3 s to 37 s. The truth
log puts the true vehicle a known offset (0, 0.02, -0.01) m from the reference, the payload
hanging straight below. World frame ENU; the wire NED (README "Conventions").
"""
from __future__ import annotations

import contextlib
import io
import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from gcs_tools.cli import main
from gcs_tools.mavclient import GcsError, InputError
from gcs_tools.tlog import read_tlog
from gcs_tools.report import (build_report, load_flight, markdown_table, parse_windows,
                              read_series, write_outputs)
from sitl import layout as sl
from qball_common.truthlog import TruthLogWriter

T_ARM_S = 2.5
T_DISARM_HB_S = 38.0  # first heartbeat that says disarmed
T_END_S = 40.0
TRUTH_OFFSET_M = np.array([0.0, 0.02, -0.01])  # reference - truth
SWING_RAD = 0.1


def est_pos_enu(t: float) -> tuple[float, float, float]:
    return (0.1 * t, 0.2 + 0.05 * t, 1.0)


def err_enu(t: float) -> tuple[float, float, float]:
    tau = t - T_ARM_S
    return (0.1 if tau < 15.0 else 0.3, -0.05, 0.002)


def _frame(mav, msg) -> bytes:
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) & 0xFF
    return buf


def write_tlog(path: Path, *, with_err: bool = True, t_end_s: float = T_END_S,
               sat_from_s: float = math.inf, rope_on_ground_from_s: float | None = None,
               arm_system_time_ms: int | None = None, rearm_at_s: float | None = None) -> None:
    """A 50 Hz tlog of the flight. ``rope_on_ground_from_s``: the autopilot also sends its
    rope state ROPE (1 taut, then 0 on the ground from that sim time, when its swing estimate
    reads 90 deg). ``arm_system_time_ms``: a SYSTEM_TIME with that time follows the arm's
    COMMAND_ACK (as qball-autopilot sends it). ``rearm_at_s``: armed again from that sim time
    (a second flight in the same log)."""
    veh = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    out = bytearray()
    wall = 1.7e9

    def rec(mav, msg) -> None:
        nonlocal wall
        wall += 1e-4
        out.extend(struct.pack(">Q", int(wall * 1e6)) + _frame(mav, msg))

    for k in range(int(t_end_s * 50) + 1):  # 50 Hz steps, t = k * 20 ms exactly
        ms = k * 20
        t = ms / 1000.0
        e, n, u = est_pos_enu(t)
        rec(veh, veh.local_position_ned_encode(ms, n, e, -u, 0.05, 0.1, 0.0))
        if ms % 1000 == 0:  # untimed messages are dated by the last timed one before them
            armed = 3.0 <= t < T_DISARM_HB_S or (rearm_at_s is not None and t >= rearm_at_s)
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
                mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
            rec(veh, veh.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR,
                                          mavlink.MAV_AUTOPILOT_GENERIC, base,
                                          (4 << 16) | (4 << 24), 4))
            rec(gcs, gcs.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                          0, 0, 4))
        if ms % 100 == 0 and with_err:
            ex, ey, ez = err_enu(t)
            down = rope_on_ground_from_s is not None and t >= rope_on_ground_from_s
            # a payload lying beside the vehicle: the swing estimate reads 90 deg
            alpha = math.pi / 2 if down else SWING_RAD
            for name, value in (("ERR_X", ex), ("ERR_Y", ey), ("ERR_Z", ez),
                                ("SWG_ALPHA", alpha), ("SWG_BETA", 0.0),
                                ("DHAT_X", 0.5), ("DHAT_Y", -0.2), ("DHAT_Z", 0.0),
                                ("WNORM_X", 1.0), ("SAT", float(t >= sat_from_s))):
                rec(veh, veh.named_value_float_encode(ms, name.encode(), value))
            if rope_on_ground_from_s is not None:
                rec(veh, veh.named_value_float_encode(ms, b"ROPE", 0.0 if down else 1.0))
        if ms == int(T_ARM_S * 1000):
            rec(gcs, gcs.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                             1, 0, 0, 0, 0, 0, 0))
            rec(veh, veh.command_ack_encode(mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                            mavlink.MAV_RESULT_ACCEPTED, 0, 0, 255, 190))
            if arm_system_time_ms is not None:
                rec(veh, veh.system_time_encode(0, arm_system_time_ms))
        if ms == 10000:
            rec(veh, veh.mission_item_reached_encode(3))
            rec(veh, veh.statustext_encode(6, b"mission item 3 reached"))
    path.write_bytes(bytes(out))


def write_truth(path: Path, t_from_s: float = 0.0, t_to_s: float = T_END_S, *,
                grounded_from_s: float = math.inf) -> None:
    """Truth rows every 4 ms: reference (estimate + ERR, interpolated the report's way)
    minus the offset; payload 0.5 m below; wind 3 m/s east. From sim time
    ``grounded_from_s`` on the payload lies on the ground with the rope stretched out level
    (90 deg from the vertical, payload contact flag set), as beside a landed vehicle."""
    t_err = np.arange(0, int(T_END_S * 10) + 1) / 10.0
    err = np.array([err_enu(t) for t in t_err])
    w = TruthLogWriter(path)
    X = np.zeros(sl.N_STATE)
    aux = np.zeros(sl.N_AUX)
    aux[sl.A_TAUT] = 1.0
    aux[sl.A_WIND] = 3.0
    X[sl.X_QUAT] = 1.0
    for step in range(int(round(t_from_s * 1000)) + 4, int(round(t_to_s * 1000)) + 1, 4):
        t = step / 1000.0
        ref = np.array(est_pos_enu(t)) + [np.interp(t, t_err, err[:, i]) for i in range(3)]
        pos = ref - TRUTH_OFFSET_M
        X[sl.X_POS:sl.X_POS + 3] = pos
        X[sl.X_PPOS:sl.X_PPOS + 3] = pos - [0.0, 0.0, 0.5]
        aux[sl.A_PCONTACT] = 0.0
        if t >= grounded_from_s:
            X[sl.X_PPOS:sl.X_PPOS + 3] = pos + [0.5, 0.0, 0.0]
            aux[sl.A_PCONTACT] = 1.0
        X[sl.X_STEP] = step
        w.write(X, aux, np.zeros(4))
    w.close()


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("logs")
    write_tlog(d / "flight.tlog")
    write_truth(d / "truth.bin")
    return d / "flight.tlog", d / "truth.bin"


def cli(*args) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    return code, out.getvalue(), err.getvalue()


# ------------------------------------------------------------------------------------ tests
def test_windows_parse_and_reject_bad_ones():
    assert parse_windows("5:35,15:35") == [(5.0, 35.0), (15.0, 35.0)]
    assert parse_windows(" 0:1.5 ") == [(0.0, 1.5)]
    for bad in ("35:5", "5", "a:b", "", "5:5", "0:inf"):
        with pytest.raises(ValueError):
            parse_windows(bad)


def test_the_tlog_series_know_the_vehicle_the_arming_and_the_events(logs):
    s = read_series(logs[0])
    assert s.sysid == 1
    # Given an arm ACK at 2.5 s and the first armed heartbeat at 3 s, When read, Then the
    # armed interval starts at the ACK and ends with the first disarmed heartbeat
    assert s.armed_intervals == [(T_ARM_S, T_DISARM_HB_S)]
    assert s.reached == [(10.0, 3)]
    assert s.statustext[0][2] == "mission item 3 reached"
    # positions arrive as NED and are kept as ENU
    k = int(np.searchsorted(s.pos_t_s, 10.0))
    np.testing.assert_allclose(s.pos_enu_m[k], est_pos_enu(10.0), atol=1e-6)


def test_controller_and_truth_errors_per_window(logs):
    data = load_flight(*logs)
    assert data.t0_sim_s == T_ARM_S and data.t0_source == "arming"
    rep = build_report(data, [(5.0, 35.0), (15.0, 35.0), (0.0, 14.9)])
    ctrl, truth = rep["sources"]["controller"], rep["sources"]["truth"]
    # controller: 100 samples of 0.1 m (t = 5.0 .. 14.9) and 201 of 0.3 m (15.0 .. 35.0)
    assert ctrl["n_samples_5_35"] == 301
    assert ctrl["mean_abs_err_x_5_35_m"] == pytest.approx((100 * 0.1 + 201 * 0.3) / 301,
                                                          rel=1e-6)
    assert ctrl["mean_abs_err_x_15_35_m"] == pytest.approx(0.3, rel=1e-6)
    assert ctrl["mean_abs_err_y_5_35_m"] == pytest.approx(0.05, rel=1e-6)
    assert ctrl["rms_err_z_5_35_m"] == pytest.approx(0.002, rel=1e-5)
    assert ctrl["max_abs_err_x_0_14.9_m"] == pytest.approx(0.1, rel=1e-6)
    assert ctrl["swing_max_5_35_deg"] == pytest.approx(math.degrees(SWING_RAD), rel=1e-6)
    # truth: the constant offset from the reconstructed reference, at every 4 ms sample
    assert truth["n_samples_5_35"] == 7501
    for i, ax in enumerate("xyz"):
        assert truth[f"mean_abs_err_{ax}_5_35_m"] == pytest.approx(abs(TRUTH_OFFSET_M[i]),
                                                                   abs=2e-6)
    assert truth["max_err_norm_15_35_m"] == pytest.approx(np.linalg.norm(TRUTH_OFFSET_M),
                                                          abs=2e-6)
    assert truth["swing_max_5_35_deg"] == pytest.approx(0.0, abs=1e-6)


def test_swing_while_the_payload_rests_on_the_ground_is_left_out(tmp_path, logs):
    """Given the truth payload on the ground, rope level (90 deg), from sim time 30 s (flight
    time 27.5 s) to the end, hanging straight below before
    When reported
    Then the truth swing over [5, 35] s is 0 deg, not 90, the share left out is that of
    [27.5, 35] s, the controller's swing estimate (0.1 rad throughout) is left out at the same
    samples, and the flight passes its verdict. Without a truth log (and, in this tlog, no ROPE
    telemetry) nothing of the controller's swing is left out, and the table says why."""
    truth = tmp_path / "grounded.bin"
    write_truth(truth, grounded_from_s=30.0)
    data = load_flight(logs[0], truth)
    rep = build_report(data, [(5.0, 35.0), (0.0, 20.0)])
    tr, ctrl = rep["sources"]["truth"], rep["sources"]["controller"]
    assert np.degrees(data.truth.swing_rad).max() > 89.9  # what an unmasked angle reads
    assert tr["swing_max_5_35_deg"] == pytest.approx(0.0, abs=1e-6)
    t = data.truth_t_s[(data.truth_t_s >= 5.0) & (data.truth_t_s <= 35.0)]
    assert tr["swing_excluded_fraction_5_35"] == pytest.approx(np.mean(t >= 27.5))
    assert tr["swing_excluded_fraction_0_20"] == 0.0
    assert ctrl["swing_max_5_35_deg"] == pytest.approx(math.degrees(SWING_RAD), rel=1e-6)
    # controller samples at 10 Hz: 5.0 .. 27.4 kept (225), 27.5 .. 35.0 left out (76)
    assert ctrl["swing_excluded_fraction_5_35"] == pytest.approx(76 / 301)
    assert rep["verdict"]["failed"] is False and rep["verdict"]["source"] == "truth"
    md = markdown_table(rep)
    assert "| truth vs reference | [5, 35] s | 0.00 | 0.00 | 25.0 % |" in md
    alone = markdown_table(build_report(load_flight(logs[0]), [(5.0, 35.0)]))
    assert "without a truth log the autopilot's own rope state (its ROPE telemetry) decides, " \
        "and where the tlog has none nothing is left out" in alone


def test_without_a_truth_log_the_autopilots_rope_state_leaves_out_the_unloaded_swing(tmp_path):
    """Given a tlog whose autopilot sends its rope state (ROPE), on the ground from sim time 30 s
    (flight time 27.5 s) on, where its swing estimate reads 90 deg, and no truth log,
    When reported
    Then the controller's swing over [5, 35] s is the 0.1 rad of the loaded part, not 90 deg,
    and the samples left out are those at which the rope state said "on ground"."""
    tlog = tmp_path / "landed.tlog"
    write_tlog(tlog, rope_on_ground_from_s=30.0)
    rep = build_report(load_flight(tlog), [(5.0, 35.0)])
    ctrl = rep["sources"]["controller"]
    assert ctrl["swing_max_5_35_deg"] == pytest.approx(math.degrees(SWING_RAD), rel=1e-6)
    assert ctrl["swing_excluded_fraction_5_35"] == pytest.approx(76 / 301)


def test_the_report_judges_the_flight_like_the_experiments(tmp_path, logs):
    """Given the SAT telemetry saying a limit is active from sim time 20 s to the end
    When reported
    Then the verdict (gcs_tools.verdict, the experiments' rule) fails for saturation: the
    fraction is that of the armed SAT samples, named in the table and the JSON; the same
    flight without it passes."""
    tlog = tmp_path / "sat.tlog"
    write_tlog(tlog, sat_from_s=20.0)
    data = load_flight(tlog, logs[1])
    rep = build_report(data, [(5.0, 35.0)])
    t_sat, v_sat = data.dhat["SAT"]
    assert rep["verdict"]["saturated_fraction"] == pytest.approx(np.mean(v_sat > 0.5))
    expected = np.mean(t_sat + T_ARM_S >= 20.0)
    assert rep["verdict"]["saturated_fraction"] == pytest.approx(expected)
    assert rep["verdict"]["failed"] is True
    assert rep["verdict"]["reasons"] == [f"saturated {100 * expected:.1f} % of the steps > 5 %"]
    md = markdown_table(rep)
    assert "## Verdict" in md and "**FAILED**: saturated" in md
    write_outputs(rep, data, tmp_path / "out", plots=False)
    doc = json.loads((tmp_path / "out" / "table.json").read_text())
    assert doc["verdict"]["failed"] is True and doc["verdict"]["limits"]["max_swing_deg"] == 60
    ok = build_report(load_flight(*logs), [(5.0, 35.0)])
    assert ok["verdict"] == {**ok["verdict"], "failed": False, "reasons": [],
                             "saturated_fraction": 0.0}
    assert "**ok**" in markdown_table(ok)
    # a log with nothing in the verdict's window (another scenario) is not judged at all
    early = build_report(load_flight(logs[0], t0=40.0), [(-30.0, -5.0)])
    assert early["verdict"]["failed"] is None
    assert early["verdict"]["reasons"] == ["not judged: no sample in [5, 35] s"]
    assert "**not judged: no sample in [5, 35] s**" in markdown_table(early)
    # nor is one that covers only part of it (a short test flight): the reason says how much
    short = build_report(load_flight(logs[0], t0=T_ARM_S + 15.0), [(0.0, 20.0)])
    assert short["verdict"]["failed"] is None
    (why,) = short["verdict"]["reasons"]
    assert why.startswith("not judged: the flight's samples cover [5.00, 20.") and \
        why.endswith("s of the verdict window [5, 35] s; a verdict needs all of it")
    assert f"**{why}**" in markdown_table(short)


def test_time_zero_can_be_sim_time_or_given(logs):
    data = load_flight(logs[0], t0="sim")
    rep = build_report(data, [(5.0, 35.0)])
    ctrl = rep["sources"]["controller"]
    # sim t 5.0 .. 17.4 is flight time < 15 (125 samples), 17.5 .. 35.0 is >= 15 (176)
    assert ctrl["n_samples_5_35"] == 301
    assert ctrl["mean_abs_err_x_5_35_m"] == pytest.approx((125 * 0.1 + 176 * 0.3) / 301,
                                                          rel=1e-6)
    assert load_flight(logs[0], t0=1.25).t0_sim_s == 1.25


def test_only_samples_while_armed_count(logs):
    rep = build_report(load_flight(logs[0]), [(30.0, 40.0)])
    # flight time 30 .. 35.5 (sim 32.5 .. 38.0, the disarm)
    assert rep["sources"]["controller"]["n_samples_30_40"] == 56


def test_markdown_and_json_and_figures(logs, tmp_path):
    data = load_flight(*logs)
    rep = build_report(data, [(5.0, 35.0), (15.0, 35.0)], controller="rbf", wind="strong",
                       events=[(15.0, "wind on"), (20.0, "gust")])
    md = markdown_table(rep)
    assert "| truth vs reference | [5, 35] s | 0.0000 | 0.0200 | 0.0100 |" in md
    assert "| controller ERR_* (estimate) | [15, 35] s | 0.3000 | 0.0500 | 0.0020 |" in md
    assert "paper Tables 2-4 (rbf, strong wind)" in md and "0.0962" in md
    assert "t = 20 s gust" in md
    written = write_outputs(rep, data, tmp_path, paper_figures=True)
    names = {p.name for p in written}
    for name in ("table.md", "table.json", "error_xyz.png", "position_xyz.png",
                 "trajectory_top.png", "trajectory_3d.png", "swing.png", "rbf_wind.png",
                 "fig04_trajectory_3d_strong.png", "fig07_x_error_strong.png",
                 "fig12_attitude_strong.png"):
        assert name in names, name
        assert (tmp_path / name).stat().st_size > 0
    doc = json.loads((tmp_path / "table.json").read_text(), parse_constant=pytest.fail)
    assert doc["sources"]["truth"]["mean_abs_err_y_5_35_m"] == pytest.approx(0.02, abs=2e-6)
    assert doc["armed_intervals_s"] == [[0.0, T_DISARM_HB_S - T_ARM_S]]


def test_unusable_inputs_say_what_is_wrong(tmp_path, logs):
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(b"\x00" * 100)
    with pytest.raises(InputError, match="not a MAVLink telemetry log"):
        read_series(junk)
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    with pytest.raises(InputError, match="no complete record"):
        read_series(empty)
    no_err = tmp_path / "noerr.tlog"
    write_tlog(no_err, with_err=False)
    with pytest.raises(GcsError, match="no NAMED_VALUE_FLOAT ERR_X, ERR_Y, ERR_Z"):
        load_flight(no_err)
    other = tmp_path / "other.bin"
    write_truth(other, 100.0, 110.0)
    with pytest.raises(GcsError, match="logs of different flights"):
        load_flight(logs[0], other)
    with pytest.raises(InputError, match="not a qball truth log"):
        load_flight(logs[0], junk)


def test_a_truncated_last_record_ends_the_log(tmp_path, logs):
    data = logs[0].read_bytes()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(data[:-7])  # the writer was killed mid-record
    n_full = sum(1 for _ in read_tlog(logs[0]))
    assert sum(1 for _ in read_tlog(cut)) == n_full - 1


def test_cli_report_prints_the_table_and_exits_with_the_right_codes(tmp_path, logs):
    code, out, err = cli("report", logs[0], "--truth", logs[1], "--windows", "5:35",
                         "--out", tmp_path / "r", "--no-plots")
    assert code == 0, err
    assert "| truth vs reference | [5, 35] s |" in out
    assert (tmp_path / "r" / "table.md").read_text().startswith("# Flight report")
    code, _, err = cli("report", tmp_path / "missing.tlog")
    assert code == 2 and "no such file" in err
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(b"not a log at all, just text\n" * 10)
    code, _, err = cli("report", junk)
    assert code == 2 and "not a MAVLink telemetry log" in err
    code, _, err = cli("report", logs[0], "--paper-figures")
    assert code == 2 and "--paper-figures needs" in err
    code, _, err = cli("report", logs[0], "--windows", "nonsense")
    assert code == 2 and "START:END" in err


def test_the_system_time_after_the_arm_ack_dates_the_arming(tmp_path):
    # Given the arm's ACK logged after the last 50 Hz sample (t = 2.5 s) but followed by the
    # SYSTEM_TIME of the control step that accepted it (2.516 s)
    write_tlog(tmp_path / "a.tlog", arm_system_time_ms=2516)
    s = read_series(tmp_path / "a.tlog")
    # Then the arming is at that time (without it: the sample before, 2.5 s)
    assert s.armed_intervals[0][0] == 2.516 and s.arm_ack_times_s == [2.516]
    assert load_flight(tmp_path / "a.tlog").t0_sim_s == 2.516
    # and a SYSTEM_TIME elsewhere dates nothing
    assert read_series(tmp_path / "a.tlog").armed_intervals[0][1] == T_DISARM_HB_S


def test_a_truth_log_of_another_flight_is_reported(logs):
    from gcs_tools import report as rp
    from qball_common.truthlog import read_truth_log
    data = load_flight(*logs)
    lg = read_truth_log(logs[1])
    # Given a truth that follows the tlog's position estimate to 0.2 mm (one flight's)
    lg.pos_enu_m[:] = np.array([est_pos_enu(t) for t in lg.t_s]) + [0.0002, 0.0, 0.0]
    data.warnings.clear()
    rp._check_truth_matches(data, lg, logs[1])
    assert data.warnings == []
    assert data.truth_vs_estimate_median_m == pytest.approx(0.0002, abs=1e-5)
    # Given one 25 mm off it (the same mission flown with another seed)
    lg.pos_enu_m[:] += [0.0, 0.025, 0.0]
    rp._check_truth_matches(data, lg, logs[1])
    # Then the report warns that the logs are probably of different flights, with the distance
    assert data.truth_vs_estimate_median_m == pytest.approx(0.025, abs=1e-3)
    assert len(data.warnings) == 1 and "different flights" in data.warnings[0]
    assert "median 25.0 mm apart" in data.warnings[0]
    rep = build_report(data, [(5.0, 35.0)])
    assert rep["warnings"] == data.warnings
    assert "**Warning:** the truth log" in rp.markdown_table(rep)


def test_a_tlog_of_several_flights_is_reported_with_a_warning(tmp_path):
    write_tlog(tmp_path / "two.tlog", rearm_at_s=T_DISARM_HB_S + 2.0)
    data = load_flight(tmp_path / "two.tlog")
    assert len(data.tlog.armed_intervals) == 2
    assert data.t0_sim_s == T_ARM_S  # the first arming
    (w,) = data.warnings
    assert w.startswith("the tlog holds 2 armed flights (armed at sim t = 2.500, ")
    assert "--t0 SIM_T and --windows pick one flight" in w
    # one flight: no warning
    write_tlog(tmp_path / "one.tlog")
    assert load_flight(tmp_path / "one.tlog").warnings == []
