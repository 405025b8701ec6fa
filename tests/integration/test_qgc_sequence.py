"""QGroundControl's connection sequence and guided actions, replayed against the real processes.

QGC cannot run on a headless machine, so a scripted raw pymavlink client (test_stack's ground
station: GCS HEARTBEAT every wall second) sends what QGC's PX4 support sends, in QGC's order,
and every answer is checked. The sequence follows QGC's own source (mavlink/qgroundcontrol):

1. ``Vehicle`` is created from the first HEARTBEAT; ``autopilot`` = MAV_AUTOPILOT_PX4 selects
   ``PX4FirmwarePlugin`` (mode names from ``custom_mode`` = main << 16 | sub << 24, the
   guided actions, the Fly view);
2. ``InitialConnectStateMachine``: REQUEST_MESSAGE(AUTOPILOT_VERSION) to component 1
   (capabilities; ``flight_sw_version`` parsed as major.minor.patch.type: the PX4 plugin warns
   below 1.4.1; ``flight_custom_version`` bytes 2, 1, 0 as the custom version), then
   REQUEST_MESSAGE(PROTOCOL_VERSION) (without an answer QGC falls back to MAVLink 1), then
   component information (REQUEST_MESSAGE COMPONENT_METADATA / COMPONENT_INFORMATION: a refusal
   ends that step at once), standard modes (REQUEST_MESSAGE AVAILABLE_MODES: refused -> the
   plugin's built-in PX4 mode list), the parameter list (PARAM_REQUEST_LIST), the mission
   (MISSION_REQUEST_LIST), and geofence / rally points only when the capability bits
   MISSION_FENCE / MISSION_RALLY are set (they are not: those steps are skipped);
3. the Fly view reads HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE, GLOBAL_POSITION_INT,
   GPS_RAW_INT, ATTITUDE, VFR_HUD and HOME_POSITION;
4. guided actions of ``PX4FirmwarePlugin``: take-off = NAV_TAKEOFF (COMMAND_LONG, param7 AMSL)
   *before* the arm, then COMPONENT_ARM_DISARM; pause = DO_REPOSITION with NaN position and
   the CHANGE_MODE flag; orbit = DO_ORBIT (COMMAND_INT, GLOBAL frame, AMSL); Return / Land =
   the SET_MODE message with PX4's custom mode.

Every wait is bounded in wall time; the processes are killed at teardown.
"""
from __future__ import annotations

import math
import struct

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M
from pymavlink.generator.mavcrc import x25crc

from autopilot.params import ParamStore

from test_stack import (  # noqa: F401  (start, stack, ground_station: fixtures used here)
    ACCEPTED, ARMED, GCS_COMPID, GCS_SYSID, STARTUP_S, GroundStation, ground_station,
    px4_mode, stack, start)

NAN = math.nan
PROTOCOL_VERSION_ID = 300
PROTOCOL_VERSION_CRC_EXTRA = 217  # mavgen's hash of the PROTOCOL_VERSION definition
COMPONENT_INFORMATION_ID, COMPONENT_METADATA_ID, AVAILABLE_MODES_ID = 395, 397, 435
QGC_PARAMS = ("MPC_XY_VEL_MAX", "MIS_TAKEOFF_ALT", "NAV_GCS_ACT", "COM_GCS_TIMEOUT",
              "GF_MAX_HOR_DIST", "GF_MAX_VER_DIST", "RTL_RETURN_ALT")


def request_message(gcs: GroundStation, msg_id: int, want: str | None, timeout: float = 5.0):
    """REQUEST_MESSAGE(msg_id) to component 1 as QGC's Vehicle::requestMessage sends it;
    returns (COMMAND_ACK result, the wanted message or None)."""
    gcs.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, msg_id,
                                            0, 0, 0, 0, 0, 0))
    ack = got = None
    for m in gcs.messages(timeout):
        if m.get_type() == "COMMAND_ACK" and m.command == M.MAV_CMD_REQUEST_MESSAGE:
            assert (m.target_system, m.target_component) == (GCS_SYSID, GCS_COMPID)
            ack = m.result
        if want is not None and m.get_type() == want:
            got = m
        if ack is not None and (want is None or got is not None or ack != ACCEPTED):
            return ack, got
    raise AssertionError(f"REQUEST_MESSAGE {msg_id}: ack {ack}, {want} {got}")


def decode_protocol_version(frame: bytes) -> tuple[int, int, int]:
    """A PROTOCOL_VERSION frame (pymavlink's common dialect lacks it) -> (version, min, max),
    after checking its MAVLink 2 CRC."""
    assert frame[0] == 0xFD
    n = frame[1]
    body = frame[1:10 + n]
    (crc,) = struct.unpack("<H", frame[10 + n:12 + n])
    assert x25crc(body + bytes([PROTOCOL_VERSION_CRC_EXTRA])).crc == crc
    payload = frame[10:10 + n] + bytes(22 - n)  # MAVLink 2 trims trailing zeros
    return struct.unpack_from("<HHH", payload)


def test_qgc_connection_sequence_fly_view_and_guided_actions(stack, ground_station):
    stack.start_sitl("--speed", "2")
    stack.start_autopilot()  # the default identity: px4
    gcs = ground_station(stack)

    # 1. the HEARTBEAT selects QGC's PX4 plugin, and its custom mode is a PX4 mode
    hb = gcs.wait_type("HEARTBEAT", STARTUP_S)
    assert hb.autopilot == M.MAV_AUTOPILOT_PX4 and hb.type == M.MAV_TYPE_QUADROTOR
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.custom_mode == 3 << 16  # PX4CustomMode::POSCTL_POSCTL: QGC shows "Position"
    assert mavutil.interpret_px4_mode(hb.base_mode, hb.custom_mode) == "POSCTL"
    gcs.wait_sim_running()

    # 2a. AUTOPILOT_VERSION
    result, v = request_message(gcs, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, "AUTOPILOT_VERSION")
    assert result == ACCEPTED
    for bit in (M.MAV_PROTOCOL_CAPABILITY_MISSION_INT, M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                M.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
                M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,  # integers as PX4 sends them
                M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
                M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT):
        assert v.capabilities & bit, bit
    for bit in (M.MAV_PROTOCOL_CAPABILITY_FTP,  # no file system: QGC uses the param protocol
                M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE,  # QGC skips the geofence download
                M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY,  # and the rally point download
                M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST):  # (one encoding, not both)
        assert not v.capabilities & bit, bit
    sw = v.flight_sw_version
    assert ((sw >> 24) & 0xFF, (sw >> 16) & 0xFF, (sw >> 8) & 0xFF) >= (1, 4, 1)
    assert v.uid != 0

    # 2b. PROTOCOL_VERSION: MAVLink 2
    result, pv = request_message(gcs, PROTOCOL_VERSION_ID, f"UNKNOWN_{PROTOCOL_VERSION_ID}")
    assert result == ACCEPTED
    assert decode_protocol_version(bytes(pv.data)) == (200, 200, 200)

    # 2c. component information and standard modes: refused at once (QGC moves on)
    for msg_id in (COMPONENT_METADATA_ID, COMPONENT_INFORMATION_ID, AVAILABLE_MODES_ID):
        result, _ = request_message(gcs, msg_id, None)
        assert result == M.MAV_RESULT_DENIED, msg_id

    # 2d. MAVLink FTP (QGC's metadata and PX4 parameter cache path) is answered with a NAK
    req = struct.pack("<HBBBBBBI", 1, 0, M.MAV_FTP_OPCODE_OPENFILERO, 14, 0, 0, 0, 0) \
        + b"@PARAM/param.pck"
    gcs.send(M.MAVLink_file_transfer_protocol_message(0, 1, 1, list(req + bytes(251 - len(req)))))
    ftp = gcs.wait_type("FILE_TRANSFER_PROTOCOL", 5.0)
    _seq, _sess, opcode, _size, req_op = struct.unpack_from("<HBBBB", bytes(ftp.payload))
    assert (opcode, req_op) == (M.MAV_FTP_OPCODE_NAK, M.MAV_FTP_OPCODE_OPENFILERO)
    assert bytes(ftp.payload)[12] == M.MAV_FTP_ERR_FILENOTFOUND

    # 2e. the parameter list: complete, unique indices; the integer parameters INT32 with their
    # bytes in the float field (as PX4 sends them, which QGC's PX4 support reads), the others
    # REAL32
    gcs.send(M.MAVLink_param_request_list_message(1, 1))
    params: dict[str, tuple[int, float]] = {}
    count = None
    integers = {n for n in ParamStore().names if ParamStore().spec(n).integer}
    for m in gcs.messages(30.0):
        if m.get_type() == "PARAM_VALUE":
            if m.param_id in integers:
                assert m.param_type == M.MAV_PARAM_TYPE_INT32, m.param_id
                value = float(struct.unpack("<i", struct.pack("<f", m.param_value))[0])
            else:
                assert m.param_type == M.MAV_PARAM_TYPE_REAL32, m.param_id
                value = m.param_value
            count = m.param_count
            params[m.param_id] = (m.param_index, value)
            if len(params) == count:
                break
    assert count is not None and len(params) == count
    assert sorted(i for i, _ in params.values()) == list(range(count))
    for name in QGC_PARAMS:
        assert name in params, name
    assert params["NAV_GCS_ACT"][1] == 3.0  # land on GCS loss
    assert params["GF_MAX_HOR_DIST"][1] == 6.0

    # 2f. the mission download (empty), ended by QGC's MISSION_ACK
    gcs.send(M.MAVLink_mission_request_list_message(1, 1, M.MAV_MISSION_TYPE_MISSION))
    mc = gcs.wait_type("MISSION_COUNT", 5.0)
    assert mc.count == 0 and mc.mission_type == M.MAV_MISSION_TYPE_MISSION
    gcs.send(M.MAVLink_mission_ack_message(1, 1, M.MAV_MISSION_ACCEPTED,
                                           M.MAV_MISSION_TYPE_MISSION))

    # 3. the Fly view's messages, and HOME_POSITION on request
    result, home = request_message(gcs, M.MAVLINK_MSG_ID_HOME_POSITION, "HOME_POSITION")
    assert result == ACCEPTED and abs(home.latitude * 1e-7 - 47.397742) < 1e-5
    fly_view = {"HEARTBEAT", "SYS_STATUS", "EXTENDED_SYS_STATE", "GLOBAL_POSITION_INT",
                "GPS_RAW_INT", "ATTITUDE", "VFR_HUD"}
    seen = {m.get_type() for m in gcs.run_for_sim(2.5, 30.0)}
    assert fly_view <= seen, fly_view - seen
    assert gcs.last["GPS_RAW_INT"].fix_type == M.GPS_FIX_TYPE_3D_FIX
    assert gcs.last["SYS_STATUS"].onboard_control_sensors_health & M.MAV_SYS_STATUS_SENSOR_GPS
    gpi = gcs.last["GLOBAL_POSITION_INT"]
    assert abs(gpi.relative_alt) < 50  # mm: on the ground
    vfr = gcs.last["VFR_HUD"]
    assert abs(vfr.alt - gpi.alt * 1e-3) < 0.05 and vfr.groundspeed < 0.1

    # 4a. take-off as QGC's PX4 plugin does it: NAV_TAKEOFF with an AMSL altitude, then arm
    alt_amsl = gpi.alt * 1e-3 + 1.0
    assert gcs.command(M.MAV_CMD_NAV_TAKEOFF, -1, 0, 0, NAN, NAN, NAN, alt_amsl) == ACCEPTED
    gcs.wait_type("HEARTBEAT", 5.0, lambda m: px4_mode(m.custom_mode) == "AUTO.TAKEOFF")
    gcs.arm()
    gcs.wait_hover(-1.0, 40.0, tol=0.08)
    gcs.wait_type("HEARTBEAT", 10.0, lambda m: px4_mode(m.custom_mode) == "AUTO.LOITER")

    # 4b. Orbit as QGC's Vehicle::guidedModeOrbit sends it to a vehicle with COMMAND_INT: the
    # GLOBAL frame (AMSL), the radius in param1, NaN speed, yaw and orbits; a centre 1 m north
    # of where it hovers (1e-5 deg of latitude: 1.11 m). The map draws the circle from
    # ORBIT_EXECUTION_STATUS
    here = gcs.wait_type("GLOBAL_POSITION_INT", 5.0)
    gcs.send(M.MAVLink_command_int_message(1, 1, M.MAV_FRAME_GLOBAL, M.MAV_CMD_DO_ORBIT, 0, 1,
                                           1.0, NAN, NAN, NAN, here.lat + 100, here.lon,
                                           here.alt * 1e-3))
    ack = gcs.wait_type("COMMAND_ACK", 5.0, lambda m: m.command == M.MAV_CMD_DO_ORBIT)
    assert ack.result == ACCEPTED, gcs.texts[-3:]
    gcs.wait_type("HEARTBEAT", 5.0, lambda m: px4_mode(m.custom_mode) == "POSCTL.ORBIT")
    st = gcs.wait_type("ORBIT_EXECUTION_STATUS", 5.0)
    assert st.radius == 1.0 and (st.x, st.y) == (here.lat + 100, here.lon)
    assert st.frame == M.MAV_FRAME_GLOBAL and abs(st.z - here.alt * 1e-3) < 0.01

    # 4c. pause: DO_REPOSITION with NaN position and CHANGE_MODE -> Hold (the orbit ends)
    assert gcs.command(M.MAV_CMD_DO_REPOSITION, -1, M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0,
                       NAN, NAN, NAN, NAN) == ACCEPTED
    gcs.wait_type("HEARTBEAT", 5.0, lambda m: px4_mode(m.custom_mode) == "AUTO.LOITER")

    # 4d. Return: the SET_MODE message with PX4's AUTO_RTL, base mode as QGC builds it; the
    # vehicle is home, so it lands and disarms
    base = (gcs.last["HEARTBEAT"].base_mode & ~M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) \
        | M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    gcs.send(M.MAVLink_set_mode_message(1, base, (4 << 16) | (5 << 24)))
    ack = gcs.wait_type("COMMAND_ACK", 5.0, lambda m: m.command == M.MAVLINK_MSG_ID_SET_MODE)
    assert ack.result == ACCEPTED
    gcs.wait_type("HEARTBEAT", 60.0, lambda m: not m.base_mode & ARMED)
    assert "Traceback" not in stack.autopilot.text() + stack.sitl.text()
