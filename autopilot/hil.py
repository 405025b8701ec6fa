"""HIL link, autopilot side: the only module of the autopilot that speaks to the simulator.

The autopilot sends HEARTBEAT to the SITL (UDP 127.0.0.1:4560+i) until frames arrive; each
HIL step the SITL sends ATT_POS_MOCAP and DEBUG_VECT "PAYLOAD" when a new motion-capture
sample is delivered, HIL_STATE_QUATERNION (truth, for logs) and HIL_SENSOR; the frame is
complete when HIL_SENSOR arrives (the SITL sends it last). The autopilot answers each
HIL_SENSOR with exactly one HIL_ACTUATOR_CONTROLS whose ``time_usec`` echoes the frame's.

Decoding fills the autopilot's sensor-input array (layout ``I_*`` of
:mod:`autopilot.estimator`, world ENU / body FLU): FRD -> FLU body vectors, NED -> ENU
positions, quaternions via :mod:`autopilot.frames`; the payload marker arrives as its offset
from the vehicle marker in NED.
"""
from __future__ import annotations

import logging
import math
import os
import socket

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from .estimator import (  # noqa: E402
    I_ACC, I_ALPHA, I_BARO_ALT, I_BETA, I_GYRO, I_MAG, I_MOC_POS, I_MOC_QUAT, I_MOC_T,
    I_PAY_POS, I_PRESS, I_T, I_TEMP, N_INPUT,
)
from .frames import ned_to_enu, quat_ned_frd_to_enu_flu  # noqa: E402

log = logging.getLogger(__name__)

MAX_DATAGRAM = 65535


class HilClient:
    """UDP client of the SITL's HIL endpoint. Non-blocking; :meth:`poll` returns True when a
    complete sensor frame is ready in :attr:`S`."""

    def __init__(self, sitl_addr: tuple[str, int], sysid: int = 1, compid: int = 1,
                 bind: tuple[str, int] = ("127.0.0.1", 0)):
        self.sitl_addr = sitl_addr
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(bind)
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.S = np.zeros(N_INPUT)
        self.S[I_MOC_T] = -1.0
        self.frame_time_usec: int | None = None
        self.truth = None  # last HIL_STATE_QUATERNION (for logs/tests)
        self.stats = {"frames": 0, "bad": 0, "other": 0, "sent": 0}
        self._mocap_pos = (0.0, 0.0, 0.0)
        self._ready = False

    def fileno(self) -> int:
        return self.sock.fileno()

    def _send(self, msg) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        try:
            self.sock.sendto(buf, self.sitl_addr)
            self.stats["sent"] += 1
        except OSError as exc:  # SITL not there (yet): keep going, it is UDP
            log.debug("HIL send failed: %s", exc)

    def send_heartbeat(self) -> None:
        self._send(mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, 0, 0,
            mavlink.MAV_STATE_ACTIVE, 3))

    def send_actuators(self, u: np.ndarray, armed: bool) -> None:
        """Answer the current frame (lockstep): controls[0..3] = u1..u4, zero when disarmed."""
        controls = [0.0] * 16
        if armed:
            for i in range(4):
                controls[i] = float(u[i])
        mode = mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        self._send(mavlink.MAVLink_hil_actuator_controls_message(
            self.frame_time_usec or 0, controls, mode, 1))

    def poll(self) -> bool:
        """Read every pending datagram; True if a new HIL_SENSOR completed a frame."""
        got = False
        while True:
            try:
                data = self.sock.recv(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ICMP port unreachable surfaces here on Linux
                break
            try:
                msgs = self.mav.parse_buffer(data) or []
            except mavlink.MAVError:
                self.stats["bad"] += 1
                continue
            for m in msgs:
                if self._handle(m):
                    got = True
            if got:
                # a frame is complete: leave later datagrams for the next poll so that frames
                # are answered one by one
                return True
        return got

    def _handle(self, m) -> bool:
        t = m.get_type()
        S = self.S
        if t == "HIL_SENSOR":
            S[I_T] = m.time_usec * 1e-6
            S[I_ACC:I_ACC + 3] = (m.xacc, -m.yacc, -m.zacc)
            S[I_GYRO:I_GYRO + 3] = (m.xgyro, -m.ygyro, -m.zgyro)
            S[I_MAG:I_MAG + 3] = (m.xmag, -m.ymag, -m.zmag)
            S[I_PRESS] = m.abs_pressure
            S[I_TEMP] = m.temperature
            S[I_BARO_ALT] = m.pressure_alt
            self.frame_time_usec = m.time_usec
            self.stats["frames"] += 1
            return True
        if t == "ATT_POS_MOCAP":
            S[I_MOC_T] = m.time_usec * 1e-6
            pos = ned_to_enu((m.x, m.y, m.z))
            self._mocap_pos = pos
            S[I_MOC_POS:I_MOC_POS + 3] = pos
            S[I_MOC_QUAT:I_MOC_QUAT + 4] = quat_ned_frd_to_enu_flu(m.q)
            return False
        if t == "DEBUG_VECT":
            if m.name.rstrip("\x00") == "PAYLOAD":
                dx, dy, dz = ned_to_enu((m.x, m.y, m.z))
                p = self._mocap_pos
                S[I_PAY_POS:I_PAY_POS + 3] = (p[0] + dx, p[1] + dy, p[2] + dz)
                dist = math.sqrt(dx * dx + dy * dy + dz * dz)
                if dist > 1e-9:
                    S[I_ALPHA] = math.atan2(dy, -dz)
                    S[I_BETA] = math.asin(max(-1.0, min(1.0, dx / dist)))
                else:
                    S[I_ALPHA] = 0.0
                    S[I_BETA] = 0.0
            return False
        if t == "HIL_STATE_QUATERNION":
            self.truth = m
            return False
        if t == "BAD_DATA":
            self.stats["bad"] += 1
            return False
        self.stats["other"] += 1
        return False

    def close(self) -> None:
        self.sock.close()
