"""The motion-capture-loss failsafe, through the real processes.

``qball-sitl``'s SIM_MOCAP_DROP (sim-control endpoint) makes the motion-capture system lose
the vehicle: no ATT_POS_MOCAP / payload DEBUG_VECT reaches the autopilot. README "Reliability":
the estimate is invalid 0.5 s after the last sample; ``COM_POS_LOSS_T`` (0.5 s of sim time)
later the autopilot says so, lands on dead reckoning
(AUTO.LAND) and disarms on the ground, or cuts the motors after ``COM_POS_CUT_T``; when the
samples come back the failsafe ends and the vehicle can be armed again. A raw pymavlink ground
station (test_stack's) watches; every wait is bounded; every process is killed at teardown.
"""
from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from qball_common.truthlog import read_truth_log
from qball_common import truth_layout as sl
from test_stack import (  # noqa: F401  (start, stack, ground_station: fixtures used here)
    ARMED, GroundStation, ground_station, mavlink, px4_mode, stack, start, take_off)


def _set_sim_param(port: int, name: str, value: float, timeout_s: float = 5.0) -> float:
    """PARAM_SET on the SITL's sim-control endpoint; returns the PARAM_VALUE echo."""
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    mav.robust_parsing = True
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(0.2)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            s.sendto(mavlink.MAVLink_param_set_message(
                1, 25, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32).pack(mav),
                ("127.0.0.1", port))
            try:
                data = s.recv(65535)
            except socket.timeout:
                continue
            for m in mav.parse_buffer(data) or []:
                if m.get_type() == "PARAM_VALUE" and m.param_id == name:
                    return m.param_value
    raise AssertionError(f"no PARAM_VALUE echo for {name} from the sim-control endpoint")


def test_mocap_loss_lands_the_vehicle_and_its_return_ends_the_failsafe(stack, ground_station,
                                                                         tmp_path):
    truth = tmp_path / "mocap_loss.truth"
    sitl = stack.start_sitl("--speed", "4", "--truth-log", str(truth))
    ap = stack.start_autopilot()
    gcs: GroundStation = ground_station(stack)
    gcs.wait_sim_running()
    take_off(gcs, 1.0, timeout=25.0)

    # When the motion-capture system loses the vehicle
    assert _set_sim_param(stack.sim_port, "SIM_MOCAP_DROP", 1.0) == 1.0
    # (the sim time of the drop from the SITL's own log line, stamped with its sim time; the
    # GCS's clock is that of the last telemetry it read, which may be older)
    t_drop = float(sitl.wait_log(r"t=([0-9.]+)s INFO \S+: sim-control: SIM_MOCAP_DROP = 1 ",
                                 5.0).group(1))
    # Then the autopilot reports it and lands (AUTO.LAND) ...
    text = gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "motion capture lost" in m.text,
                    10.0, "the failsafe's STATUSTEXT")
    t_fs = text.sim_t  # (the sim time of the telemetry just before it, not of the whole batch)
    gcs.wait_type("HEARTBEAT", 5.0, lambda m: px4_mode(m.custom_mode) == "AUTO.LAND")
    # ... 0.5 s (the estimate is invalid 0.5 s after the last sample) + COM_POS_LOSS_T (0.5 s)
    # of sim time after the drop, give or take a telemetry period
    assert 0.9 <= t_fs - t_drop < 0.5 + 0.5 + 0.3, (t_drop, t_fs)
    # and the vehicle ends disarmed on the ground
    gcs.wait_type("HEARTBEAT", 30.0, lambda m: not m.base_mode & ARMED)
    assert any("disarmed" in t or "motors cut" in t for t in gcs.texts), gcs.texts[-8:]
    # flown down on dead reckoning, not dropped: the motors run after the estimate is lost
    # (0.5 s after the drop), and the vehicle comes down at a landing's speed (AUTO.LAND
    # descends at 0.3 m/s; a fall from 1 m hits the ground at 4.4 m/s), from the truth log
    log = read_truth_log(truth)
    t = log.t_s
    after = (t > t_drop + 0.6) & (t < t_drop + 3.0)
    assert after.any() and log.u[after].min(axis=1).max() > 0.3, "motors off after the loss"
    down = t > t_drop
    vz = log.state[down, sl.X_VEL + 2]
    print(f"after the drop: fastest descent {-vz.min():.2f} m/s, z from "
          f"{log.pos_enu_m[down, 2].max():.2f} m")
    assert vz.min() > -1.0, f"descent at {-vz.min():.2f} m/s after the loss: it fell"
    # the landing's own descent (README "Reliability", its Failsafes: 0.3 m/s, MPC_LAND_SPEED): from 1 s after
    # the failsafe to 0.15 m above the ground, the median vertical speed of the truth
    landing = (t > t_fs + 1.0) & (log.pos_enu_m[:, 2] > 0.15)
    vz_landing = float(np.median(log.state[landing, sl.X_VEL + 2]))
    print(f"landing on dead reckoning: median descent {-vz_landing:.3f} m/s over "
          f"{landing.sum() / 250:.1f} s")
    assert landing.sum() > 250 and -vz_landing == pytest.approx(0.3, abs=0.05)

    # When the samples come back, Then the failsafe ends and the vehicle can fly again
    assert _set_sim_param(stack.sim_port, "SIM_MOCAP_DROP", 0.0) == 0.0
    gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "motion capture restored" in m.text,
             10.0, "motion capture restored")
    take_off(gcs, 0.5, timeout=25.0)
    assert sitl.alive() and ap.alive()
    assert "Traceback" not in sitl.text() + ap.text()
