"""MAVProxy against qball-autopilot and qball-sitl, driven through its stdin as a person would.

Under the default identity (``--identity px4``, MAV_AUTOPILOT_PX4) MAVProxy (pymavlink's
``interpret_px4_mode`` / ``px4_map``) names the modes from the PX4 custom_mode layout
(main << 16 | sub << 24: POSCTL, LOITER = Hold, TAKEOFF, MISSION, RTL, LAND, OFFBOARD) and
``mode NAME`` sends DO_SET_MODE with PX4's (main, sub) numbers. Under ``--identity generic``
it treats the vehicle as any MAV_AUTOPILOT_GENERIC quadrotor: ArduCopter mode numbers for
``mode N`` (DO_SET_MODE with param3 = 0), and it prints the custom_mode as a number
(``Mode(196608)``). Integer parameters: bytewise INT32 for PX4 (MAVProxy decodes them as
PX4's), REAL32 for generic. Either way: MISSION_ITEM_INT, and it tries MAVLink FTP
for the parameter list first. Commands are typed only after the parameter list has arrived
(``--cmd`` would run before the first heartbeat). ``wp load`` sends every row of a QGC WPL
file, the home row included as seq 0 (the ArduPilot convention).
"""
from __future__ import annotations

import time

import pytest

from . import (MISSIONS, SYSID, check_landed_flight, float32, mavproxy_command,  # noqa: F401
               mavproxy_factory, read_tlog, stack_factory,
               wait_hover, wait_until, warm_kernels)

pytest.importorskip("MAVProxy", reason="MAVProxy is not installed (pip install --no-deps MAVProxy)")
if mavproxy_command() is None:
    pytest.skip("the mavproxy.py script is not installed", allow_module_level=True)

from autopilot.commander import Mode  # noqa: E402
from autopilot.params import ParamStore  # noqa: E402
from gcs_tools.mavclient import param_number  # noqa: E402
from qball_common.mavwire import mavlink as M  # noqa: E402

pytestmark = pytest.mark.interop

CONNECT_S = 20.0  # wall-clock bound: first heartbeat seen
PARAMS_S = 20.0  # wall-clock bound: parameter list complete after the first heartbeat
# FTP is answered with a NAK at once, so the list must complete well before MAVProxy's ~11 s
# FTP give-up would even end
PARAMS_AFTER_HEARTBEAT_S = 9.0  # (room for a loaded machine; the FTP give-up is ~11 s)
FLOAT = r"(-?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)"
IDENTITIES = ("px4", "generic")
#: how MAVProxy shows our modes under the px4 identity (pymavlink's interpret_px4_mode)
PX4_NAMES = {Mode.POSITION: "POSCTL", Mode.HOLD: "LOITER", Mode.TAKEOFF: "TAKEOFF",
             Mode.MISSION: "MISSION", Mode.RTL: "RTL", Mode.LAND: "LAND",
             Mode.OFFBOARD: "OFFBOARD"}
#: ArduCopter numbers MAVProxy sends for ``mode N`` under the generic identity
ARDUCOPTER = {Mode.MISSION: 3, Mode.OFFBOARD: 4, Mode.HOLD: 5, Mode.RTL: 6, Mode.LAND: 9}


def shown(mode: Mode, identity: str) -> str:
    """A regex for MAVProxy's display of ``mode`` (prompt / "Mode ..." announcement; not the
    autopilot's own "AP: mode ..." STATUSTEXT)."""
    if identity == "px4":
        return rf"(?<!AP: mode )\b{PX4_NAMES[mode]}\b"
    return rf"Mode\({mode.custom_mode}\)"


def mode_command(mode: Mode, identity: str) -> str:
    """What to type to select ``mode``. Under px4: DO_SET_MODE with PX4's (main, sub) through
    ``long``, because MAVProxy 1.8's ``mode NAME`` for a PX4 vehicle hands pymavlink's
    ``set_mode_px4`` the (base, main, sub) tuple of ``px4_map`` instead of the name and fails
    in the client ("required argument is not a float"); nothing is sent."""
    if identity == "px4":
        main, sub = mode.value
        return f"long DO_SET_MODE 1 {main} {sub}"
    return f"mode {ARDUCOPTER[mode]}"


def _connect(mavproxy_factory, port: int, compid: int = 1):
    """MAVProxy listening on ``port``; waits for the vehicle and the complete parameter list.
    Returns (client, wall time of detection, wall time the list was complete, list size)."""
    mp = mavproxy_factory(f"udpin:127.0.0.1:{port}")
    _, t_seen = mp.expect(rf"Detected vehicle {SYSID}:{compid} on link", CONNECT_S)
    m, t_params = mp.expect(r"Received (\d+) parameters", PARAMS_S)
    return mp, t_seen, t_params, int(m.group(1))


def _arm(mp, timeout_s: float = 15.0) -> None:
    """``arm throttle`` until ACCEPTED (the preflight check needs a motion-capture estimate,
    which exists a few sim steps after start-up)."""
    deadline = time.monotonic() + timeout_s
    while True:
        result = mp.command("arm throttle", r"COMPONENT_ARM_DISARM: (\w+)").group(1)
        if result == "ACCEPTED":
            return
        assert time.monotonic() < deadline, f"arming answered {result}\n{mp.tail()}"
        time.sleep(0.5)


@pytest.mark.parametrize("identity", IDENTITIES)
def test_mavproxy_sees_the_vehicle_and_gets_the_parameters_without_waiting_on_ftp(
        stack_factory, mavproxy_factory, identity):
    # Given the stack sending its telemetry to MAVProxy
    stack = stack_factory(identity=identity)
    # When MAVProxy connects
    mp, t_seen, t_params, n_params = _connect(mavproxy_factory, stack.client_port)

    if identity == "px4":
        # Then it names the vehicle's mode: POSCTL, never a number
        mp.expect(r"(?<!AP: mode )\bPOSCTL\b", 5.0)
        assert "Mode(" not in mp.output(), mp.tail()
    else:
        # Then it shows the vehicle's mode number: POSCTL in the PX4 layout (3 << 16)
        mode = int(mp.expect(r"Mode\((\d+)\)", 5.0)[0].group(1))
        assert mode == Mode.POSITION.custom_mode == 3 << 16
    # and it has the whole parameter list, soon after the first heartbeat (no FTP wait)
    assert n_params == len(ParamStore())
    assert t_params - t_seen < PARAMS_AFTER_HEARTBEAT_S, \
        f"parameter list took {t_params - t_seen:.1f} s after the heartbeat\n{mp.tail()}"

    # When reading an integer parameter, it is a plain number (INT32 bytewise under the px4
    # identity, which MAVProxy reads as PX4's; REAL32 under the generic one)
    m = mp.command("param show CTL_VARIANT", rf"CTL_VARIANT\s+{FLOAT}")
    assert float(m.group(1)) == 2.0  # rbf
    # and setting one takes (MAVProxy sends the type it saw), read back from the vehicle
    # (the watch line is the echo's arrival; MAVProxy 1.8 prints a bytewise integer's raw
    # float there, 0.000000, while 'param fetch' decodes it)
    mp.send("param watch NAV_GCS_ACT")
    mp.command("param set NAV_GCS_ACT 1", rf"> NAV_GCS_ACT={FLOAT}")
    m = mp.command("param fetch NAV_GCS_ACT", rf"NAV_GCS_ACT = {FLOAT}")
    assert float(m.group(1)) == 1.0

    # When setting a float parameter, the PARAM_VALUE echo arrives with the new value
    mp.send("param watch POS_XY_K1")
    m = mp.command("param set POS_XY_K1 1.3", rf"> POS_XY_K1={FLOAT}")
    assert float(m.group(1)) == pytest.approx(1.3, abs=1e-6)
    m = mp.command("param show POS_XY_K1", rf"POS_XY_K1\s+{FLOAT}")
    assert float(m.group(1)) == pytest.approx(float32(1.3), abs=1e-9)
    # and reading it back from the vehicle (PARAM_REQUEST_READ) gives it too
    m = mp.command("param fetch POS_XY_K1", rf"POS_XY_K1 = {FLOAT}")
    assert float(m.group(1)) == pytest.approx(1.3, abs=1e-6)
    # and MAVProxy does not retry the set and give up (it would after 3 x 1 s without echo)
    time.sleep(1.5)
    assert "Failed to set" not in mp.output(), mp.tail()

    # And on the wire (the autopilot's tlog): MAVProxy asked for the parameter file over FTP,
    # every FTP request was answered, and PARAM_REQUEST_LIST followed within seconds
    stack.autopilot.stop()  # flushes the tlog
    msgs = read_tlog(stack.tlog_path)
    # the vehicle's own last word on NAV_GCS_ACT: 1, in the identity's encoding
    (pv,) = [m for t, m in msgs if m.get_type() == "PARAM_VALUE"
             and m.param_id == "NAV_GCS_ACT"][-1:]
    assert param_number(pv) == 1.0
    assert pv.param_type == (M.MAV_PARAM_TYPE_INT32 if identity == "px4"
                             else M.MAV_PARAM_TYPE_REAL32)
    ftp_in = [t for t, m in msgs if m.get_type() == "FILE_TRANSFER_PROTOCOL"
              and m.get_srcSystem() != SYSID]
    ftp_out = [t for t, m in msgs if m.get_type() == "FILE_TRANSFER_PROTOCOL"
               and m.get_srcSystem() == SYSID]
    lists = [t for t, m in msgs if m.get_type() == "PARAM_REQUEST_LIST"]
    assert ftp_in, "MAVProxy sent no FTP request (has its parameter download changed?)"
    assert len(ftp_out) >= len(ftp_in), f"{len(ftp_in)} FTP requests, {len(ftp_out)} answers"
    gap = lists[0] - ftp_in[0] if lists else None
    # (MAVProxy asks for the list at once after the NAK; its FTP give-up would be ~11 s)
    assert gap is not None and gap < 8.0, f"PARAM_REQUEST_LIST {gap} s after the first FTP request"


@pytest.mark.parametrize("identity", IDENTITIES)
def test_mavproxy_arms_takes_off_to_1_m_lands_and_the_vehicle_disarms(stack_factory,
                                                                        mavproxy_factory,
                                                                        identity):
    # Given MAVProxy connected to the stack, parameters downloaded
    stack = stack_factory(identity=identity)
    mp, *_ = _connect(mavproxy_factory, stack.client_port)

    # When arming
    mark = mp.mark()
    _arm(mp)
    # Then MAVProxy sees the armed flag in the heartbeat
    mp.expect(r"\bARMED\b", 10.0, since=mark)

    # When taking off to 1 m (param7 = 1: metres above home under either identity)
    mark = mp.mark()
    assert mp.command("takeoff 1", r"NAV_TAKEOFF: (\w+)").group(1) == "ACCEPTED"
    # Then the vehicle goes through TAKEOFF to HOLD
    mp.expect(shown(Mode.TAKEOFF, identity), 10.0, since=mark)
    mp.expect(r"AP: mode HOLD", 30.0, since=mark)
    mp.expect(shown(Mode.HOLD, identity), 5.0, since=mark)
    # and it truly hovers at 1 m (truth log of the SITL)
    wait_hover(stack, 1.0, 0.1)
    # and MAVProxy's view agrees (GLOBAL_POSITION_INT relative_alt in mm)
    m = mp.command("status GLOBAL_POSITION_INT", r"relative_alt : (-?\d+)")
    assert int(m.group(1)) == pytest.approx(1000, abs=100)

    # When switching to LAND (PX4 numbers under px4, its ArduCopter number under generic)
    mark = mp.mark()
    assert mp.command(mode_command(Mode.LAND, identity),
                      r"DO_SET_MODE: (\w+)").group(1) == "ACCEPTED"
    # Then it lands and disarms by itself
    mp.expect(shown(Mode.LAND, identity), 10.0, since=mark)
    mp.expect(r"\bDISARMED\b", 30.0, since=mark)
    mp.expect(shown(Mode.POSITION, identity), 10.0, since=mark)
    check_landed_flight(stack, 1.0)


def test_mavproxy_sets_the_wind_on_the_sim_control_endpoint(stack_factory, mavproxy_factory):
    from sitl.mavwire import SIM_COMPONENT_ID
    from sitl.simparams import SIM_PARAMS
    from sitl.params import load_config
    from sitl import layout as ly

    # Given the stack, and MAVProxy connected to the SITL's sim-control endpoint
    stack = stack_factory()
    mp = mavproxy_factory(f"udpout:127.0.0.1:{stack.sim_port}")
    mp.expect(rf"Detected vehicle {SYSID}:{SIM_COMPONENT_ID} on link", CONNECT_S)
    n = int(mp.expect(r"Received (\d+) parameters", PARAMS_S)[0].group(1))
    assert n == len(SIM_PARAMS)
    m = mp.command("param show SIM_WIND_SPD", rf"SIM_WIND_SPD\s+{FLOAT}")
    assert float(m.group(1)) == load_config(None).wind.mean_speed_m_s == 0.0

    # When setting the mean wind speed
    mp.send("param watch SIM_WIND_SPD")
    m = mp.command("param set SIM_WIND_SPD 6.7", rf"> SIM_WIND_SPD={FLOAT}")
    # Then the PARAM_VALUE echo carries it
    assert float(m.group(1)) == pytest.approx(6.7, abs=1e-6)
    m = mp.command("param show SIM_WIND_SPD", rf"SIM_WIND_SPD\s+{FLOAT}")
    assert float(m.group(1)) == pytest.approx(float32(6.7), abs=1e-9)

    # and, from the onset (SIM_WIND_T0: flight time since arming; the air is calm before the
    # first arming), the simulation blows it once the vehicle is armed
    mp.send("param watch SIM_WIND_T0")
    m = mp.command("param set SIM_WIND_T0 0", rf"> SIM_WIND_T0={FLOAT}")
    assert float(m.group(1)) == 0.0
    from gcs_tools import mavclient as mc
    from gcs_tools.fly import Console, FlyOptions, arm
    with mc.Connection(mc.parse_endpoint(f"udpout:127.0.0.1:{stack.gcs_port}")) as conn:
        conn.connect(CONNECT_S)
        arm(conn, FlyOptions(), Console(quiet=True))

    # the mean wind in the truth log (slow variation +- 10 %)
    def mean_wind_m_s():
        log = stack.truth()
        w = log.aux[:, ly.A_MEAN_WIND:ly.A_MEAN_WIND + 3]
        speed = float((w[-1] ** 2).sum() ** 0.5) if len(w) else 0.0
        return speed if speed > 0.85 * 6.7 else None
    speed = wait_until(mean_wind_m_s, 10.0, "the mean wind in the truth log")
    assert speed == pytest.approx(6.7, rel=0.15)
    assert float((stack.truth().aux[0, ly.A_MEAN_WIND:ly.A_MEAN_WIND + 3] ** 2).sum()) == 0.0

    # When starting a gust with the sim-control command (MAV_CMD_USER_1: peak m/s, from deg,
    # rise s, hold s, delay s), it is ACCEPTED and the SITL starts exactly that gust
    m = mp.command("long USER_1 3 270 0.5 1 0", r"USER_1: (\w+)")
    assert m.group(1) == "ACCEPTED"
    wait_until(lambda: "gust 3.00 m/s from 270 deg" in stack.sitl.log(), 5.0,
               "the gust in the SITL log", diagnostics=stack.diagnostics)

    # When setting a value out of range, the echo carries the old value and MAVProxy says so
    m = mp.command("param set SIM_WIND_SPD 99",
                   rf"Failed to set SIM_WIND_SPD to 99 \(invalid returned value {FLOAT}\)",
                   timeout_s=15.0)
    assert float(m.group(1)) == pytest.approx(6.7, abs=1e-6)


def test_mavproxy_uploads_and_downloads_the_paper_spiral(stack_factory, mavproxy_factory,
                                                         tmp_path):
    from gcs_tools.missionfile import read_waypoints

    # Given MAVProxy connected to the stack
    stack = stack_factory()
    mp, *_ = _connect(mavproxy_factory, stack.client_port)
    src = MISSIONS / "paper_spiral.waypoints"
    sent = read_waypoints(src)

    # When loading the paper's spiral (MISSION_COUNT, then MISSION_ITEM_INT per request)
    mark = mp.send(f"wp load {src}")
    n_file = int(mp.expect(r"Loaded (\d+) waypoints from", 10.0, since=mark)[0].group(1))
    # Then every item is requested and sent, and the upload is ACCEPTED
    assert int(mp.expect(r"Sent all (\d+) waypoints", 30.0, since=mark)[0].group(1)) == n_file
    result = mp.expect(r"Got MISSION_ACK: TYPE_MISSION: (\w+)", 10.0, since=mark)[0].group(1)
    assert result == "ACCEPTED", mp.tail()

    # When downloading it again into a file
    dst = tmp_path / "downloaded.waypoints"
    mark = mp.send(f"wp save {dst}")
    mp.expect(r"Saved (\d+) waypoints to", 30.0, since=mark)
    got = read_waypoints(dst)

    # Then the mission items are the ones sent: float32 params, degE7 lat/lon on the wire, and
    # MAVProxy writes every number with 6 decimals ("%f", up to 5e-7 off)
    assert len(got.items) == len(sent.items)
    for k, (a, b) in enumerate(zip(sent.items, got.items)):
        assert (a.command, a.frame, a.autocontinue) == (b.command, b.frame, b.autocontinue), k
        for i, (x, y) in enumerate(zip(a.params7, b.params7)):
            latlon = i in (4, 5) and a.is_positional
            tol = 6e-7 + (0.0 if latlon else 1.2e-7 * abs(x))
            assert (x != x and y != y) or abs(x - y) <= tol, f"item {k} param{i + 1}: {x} vs {y}"


def test_mavproxy_changes_one_waypoint_altitude_with_a_partial_write(stack_factory,
                                                                     mavproxy_factory,
                                                                     tmp_path):
    from gcs_tools.missionfile import read_waypoints

    # Given MAVProxy connected to the stack, the square mission loaded from its waypoints file
    stack = stack_factory()
    mp, *_ = _connect(mavproxy_factory, stack.client_port)
    src = MISSIONS / "square.waypoints"
    mark = mp.send(f"wp load {src}")
    result = mp.expect(r"Got MISSION_ACK: TYPE_MISSION: (\w+)", 30.0, since=mark)[0].group(1)
    assert result == "ACCEPTED", mp.tail()
    # When changing the altitude of waypoint 4 (MISSION_WRITE_PARTIAL_LIST, then the items
    # the vehicle requests)
    mark = mp.send("wp changealt 4 2.0")
    mp.expect(r"Changed alt for WPs 4:4 to 2.0", 10.0, since=mark)
    result = mp.expect(r"Got MISSION_ACK: TYPE_MISSION: (\w+)", 30.0, since=mark)[0].group(1)
    assert result == "ACCEPTED", mp.tail()
    # Then the mission downloaded again has waypoint 4 at 2 m and every other item unchanged
    # (the file's row 4; its items leave out the home row 0, so it is item 3 of them)
    dst = tmp_path / "downloaded.waypoints"
    mark = mp.send(f"wp save {dst}")
    mp.expect(r"Saved (\d+) waypoints to", 30.0, since=mark)
    sent, got = read_waypoints(src).items, read_waypoints(dst).items
    assert len(got) == len(sent)
    assert sent[3].alt_m == pytest.approx(1.0, abs=1e-5)
    assert got[3].alt_m == pytest.approx(2.0, abs=1e-6)
    for k, (a, b) in enumerate(zip(sent, got)):
        if k != 3:
            assert a.alt_m == pytest.approx(b.alt_m, abs=1e-5), k


@pytest.mark.parametrize("identity", IDENTITIES)
def test_mavproxy_mission_from_a_waypoints_file_does_not_fly_to_its_home_row(
        stack_factory, mavproxy_factory, identity):
    # Given the paper's spiral loaded with MAVProxy, the vehicle hovering at 1 m
    stack = stack_factory(identity=identity)
    mp, *_ = _connect(mavproxy_factory, stack.client_port)
    mark = mp.send(f"wp load {MISSIONS / 'paper_spiral.waypoints'}")
    result = mp.expect(r"Got MISSION_ACK: TYPE_MISSION: (\w+)", 30.0, since=mark)[0].group(1)
    assert result == "ACCEPTED", mp.tail()
    _arm(mp)
    assert mp.command("takeoff 1", r"NAV_TAKEOFF: (\w+)").group(1) == "ACCEPTED"
    wait_hover(stack, 1.0, 0.1, hold_sim_s=0.5)
    t0 = stack.truth().t_s[-1]
    # When starting the mission (PX4's AUTO.MISSION, or AUTO by its ArduCopter number)
    mark = mp.mark()
    assert mp.command(mode_command(Mode.MISSION, identity),
                      r"DO_SET_MODE: (\w+)").group(1) == "ACCEPTED"
    mp.expect(r"AP: mode MISSION", 10.0, since=mark)
    mp.expect(shown(Mode.MISSION, identity), 10.0, since=mark)  # "MISSION" or Mode(67371008)
    # Then over the next 4 s (sim) it flies the mission from the air: the first items are
    # the takeoff to 0.5 m and the spiral's start at 0.5 m, nothing near the ground
    def four_seconds_flown():
        lg = stack.truth()
        return lg if lg.t_s[-1] > t0 + 4.0 else None
    log = wait_until(four_seconds_flown, 20.0, "4 s of sim time in MISSION")
    z = log.pos_enu_m[(log.t_s > t0) & (log.t_s <= t0 + 4.0), 2]
    assert z.min() > 0.3, f"the vehicle went down to {z.min():.3f} m"


def test_mavproxy_starts_one_gust_with_sim_gust_now(stack_factory, mavproxy_factory):
    # Given MAVProxy on the sim-control endpoint
    stack = stack_factory()
    mp = mavproxy_factory(f"udpout:127.0.0.1:{stack.sim_port}")
    mp.expect(r"Received (\d+) parameters", CONNECT_S + PARAMS_S)
    # When starting a gust through the parameter (as with ArduPilot's SITL parameters)
    mark = mp.send("param set SIM_GUST_NOW 1")
    wait_until(lambda: " scheduled at " in stack.sitl.log(), 15.0, "the gust in the SITL's log")
    time.sleep(5.0)  # MAVProxy's set retries (3 x 1 s) are over by then
    # Then the set is not reported failed, and one gust was started
    assert "Failed to set SIM_GUST_NOW" not in mp.output(mark)
    gusts = stack.sitl.log().count(" scheduled at ")  # the SITL logs every gust it schedules
    assert gusts == 1, f"{gusts} gusts started"


def test_mavproxy_reports_no_fence_breach_on_connect(stack_factory, mavproxy_factory):
    stack = stack_factory()
    mp, *_ = _connect(mavproxy_factory, stack.client_port)
    time.sleep(2.5)  # two more SYS_STATUS at 1 Hz of sim time
    assert "fence breach" not in mp.output()


def test_mavproxy_commands_a_signing_vehicle_only_with_the_key(stack_factory, mavproxy_factory,
                                                              tmp_path):
    """The key file holds a passphrase, the way MAVProxy's ``signing key`` makes its key."""
    passphrase = "qball-interop-passphrase"
    key_file = tmp_path / "fleet.key"
    key_file.write_text(passphrase + "\n")
    key_file.chmod(0o600)
    # Given a stack that signs and obeys only signed commands
    stack = stack_factory(signing_key=key_file)
    mp = mavproxy_factory(f"udpin:127.0.0.1:{stack.client_port}")
    # Then MAVProxy without the key still sees the vehicle (its telemetry goes to --out) ...
    mp.expect(rf"Detected vehicle {SYSID}:1 on link", CONNECT_S)
    # ... but arming it gets no answer at all
    mark = mp.send("arm throttle")
    with pytest.raises(AssertionError):
        mp.expect(r"COMPONENT_ARM_DISARM: (\w+)", 4.0, since=mark)
    assert "ARMED" not in mp.output(mark).replace("DISARMED", "")
    # When MAVProxy takes the passphrase
    mp.send(f"signing key {passphrase}")
    # Then the same command is obeyed
    _arm(mp)
    mp.expect(r"\bARMED\b", 10.0, since=mark)
    assert passphrase not in stack.autopilot.log() and passphrase not in stack.sitl.log()
