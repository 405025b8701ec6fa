"""MAVLink 2 signing on the endpoints that obey commands, over real UDP on 127.0.0.1.

1. The autopilot's GCS link (in-process :class:`GcsLink`, the bench of test_gcs_link): each of
   the eight command kinds (arm, takeoff by COMMAND_INT, DO_SET_MODE, SET_MODE, PARAM_SET,
   PARAM_REQUEST_READ, MISSION_COUNT, MISSION_CLEAR_ALL) sent unsigned, signed with a wrong key,
   and as a replay of a genuine signed frame is not answered and not obeyed: the state it would
   change (armed, mode, parameter value, stored mission), read back from the vehicle over
   MAVLink, is unchanged; each is counted. The same message signed with the key is answered and
   obeyed: the state read back is the commanded one (for PARAM_REQUEST_READ, whose only effect
   is its answer, the PARAM_VALUE arrives). Unsigned observers get telemetry but are not a
   ground station for the GCS-loss failsafe.
2. ``qball-sitl --signing-key``: the sim-control endpoint obeys only signed PARAM_SET and gust
   commands; ``qball-gcs wind set`` works with the key and fails with a one-line hint without.
3. ``qball-autopilot --signing-key``: ``qball-gcs mission upload`` with the key succeeds, without
   it fails naming signing; keys appear in no log.

Every wait is bounded in steps and wall time; every process started is killed in a finalizer.
"""
from __future__ import annotations

import math
import signal
import subprocess
import sys
from dataclasses import dataclass
from typing import Callable

import pytest

from qball_common.mavwire import mavlink  # noqa: E402

from autopilot.commander import RESULT_ACCEPTED, Mode  # noqa: E402
from autopilot.control import layout as cl  # noqa: E402
from gcs_tools.missionfile import load_mission  # noqa: E402
from qball_common.signing import SigningConfig, enable_signing, write_key_file  # noqa: E402
from net_harness import REPO, Procs, free_udp_ports  # noqa: E402
from test_gcs_link import Bench, Client, is_ack  # noqa: E402
from test_missions import item_msg  # noqa: E402

M = mavlink

KEY = bytes(range(100, 132))
WRONG = bytes(range(1, 33))
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
STARTUP_S = 60.0
QUIET_STEPS = 25  # control steps (0.1 s of sim time) in which an answer would have arrived


def _client(key: bytes | None) -> Client:
    c = Client()
    if key is not None:
        enable_signing(c.mav, SigningConfig(key))
    return c


@pytest.fixture
def signed_bench():
    b = Bench(signing=SigningConfig(KEY))
    enable_signing(b.client.mav, SigningConfig(KEY))  # the bench's own client holds the key
    yield b
    b.close()


def _answers(bench, clients, pred, steps=QUIET_STEPS) -> list:
    """What arrives in ``steps`` control steps at the bench's client (it steps with the bench)
    and at ``clients`` that satisfies ``pred``."""
    got = []
    for _ in range(steps):
        got += [m for m in bench.step() if pred(m)]
        for c in clients:
            if c is not bench.client:
                got += [m for m in c.drain() if pred(m)]
    return got


# ------------------------------------------------------------ reading the vehicle back
# What a command changed is read back from the vehicle over MAVLink by the signed client (never
# from the objects in this process), so the test sees what a ground station would see.
PX4_POSCTL = Mode.POSITION.custom_mode


def _heartbeat(bench):
    """A HEARTBEAT built now (REQUEST_MESSAGE for it, or the 1 Hz one if it comes first)."""
    bench.send(bench.client.mav.command_long_encode(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                                    M.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0))
    got = bench.wait_for(lambda m: m.get_type() == "HEARTBEAT")
    return [m for m in got if m.get_type() == "HEARTBEAT"][-1]


def _armed(bench) -> bool:
    return bool(_heartbeat(bench).base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)


def _mode(bench) -> int:
    """The PX4-layout custom_mode the vehicle reports."""
    return _heartbeat(bench).custom_mode


def _param(bench, name: str) -> float:
    bench.send(bench.client.mav.param_request_read_encode(1, 1, name.encode(), -1))
    is_it = lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name  # noqa: E731
    return [m for m in bench.wait_for(is_it) if is_it(m)][-1].param_value


def _mission_count(bench) -> int:
    bench.send(bench.client.mav.mission_request_list_encode(1, 1, 0))
    got = bench.wait_for(lambda m: m.get_type() == "MISSION_COUNT")
    return [m for m in got if m.get_type() == "MISSION_COUNT"][-1].count


# ------------------------------------------------- bringing the vehicle to a known state
MISSION = load_mission(REPO / "missions" / "hover_test.plan").items


def _ok(result: int, what: str) -> None:
    assert result == RESULT_ACCEPTED, f"{what}: result {result}"


def _arm(bench) -> None:
    _ok(bench.command(ARM, 1)[0], "arm")


def _disarm(bench) -> None:
    _ok(bench.command(ARM, 0)[0], "disarm")


def _airborne(bench) -> None:
    """Armed, the estimate 1 m above the ground (in the air: a LAND does not touch down and
    disarm at once, which would hide the mode it set)."""
    _arm(bench)
    bench.E[cl.E_POS + 2] = 1.0
    bench.step(5)


def _posctl(bench) -> None:
    bench.send(bench.client.mav.set_mode_encode(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                                PX4_POSCTL))
    got = bench.wait_for(lambda m: is_ack(m, M.MAVLINK_MSG_ID_SET_MODE))
    _ok([m for m in got if is_ack(m, M.MAVLINK_MSG_ID_SET_MODE)][-1].result, "POSCTL")


def _send_items(bench) -> None:
    """The signed ground station sends the mission's items in order, each after a few steps:
    they complete an upload if, and only if, the vehicle has opened one (by obeying a
    MISSION_COUNT), so an obeyed count from anyone shows in the stored mission."""
    for seq, item in enumerate(MISSION):
        bench.send(item_msg(bench.client.mav, item, seq))
        bench.step(3)


def _upload(bench) -> None:
    bench.send(bench.client.mav.mission_count_encode(1, 1, len(MISSION), 0))
    bench.step(2)
    _send_items(bench)
    assert _mission_count(bench) == len(MISSION)


def _clear(bench) -> None:
    bench.send(bench.client.mav.mission_clear_all_encode(1, 1, 0))
    bench.wait_for(lambda m: m.get_type() == "MISSION_ACK")
    assert _mission_count(bench) == 0


def _nothing(bench) -> None:
    pass


@dataclass(frozen=True)
class Case:
    """One command kind. ``read(bench)`` is the vehicle state the command changes (None: a read
    whose only effect is its answer); ``setup`` brings the vehicle where the command changes it
    to ``expect``; ``restore`` puts the state back with signed commands before the replay;
    ``then`` is what the signed ground station sends next (the items after a count)."""
    name: str
    build: Callable  # mav -> the command message
    is_answer: Callable  # message -> is it the vehicle's answer to the command?
    read: Callable | None
    expect: object
    setup: Callable = _nothing
    restore: Callable = _nothing
    then: Callable = _nothing


def _ack(cmd):
    return lambda m: is_ack(m, cmd)


CASES = [
    Case("arm COMMAND_LONG", lambda mav: mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0),
         _ack(ARM), _armed, True, restore=_disarm),
    Case("takeoff COMMAND_INT",
         lambda mav: mav.command_int_encode(1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                            M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, math.nan,
                                            0, 0, 1.0),
         _ack(M.MAV_CMD_NAV_TAKEOFF), _mode, Mode.TAKEOFF.custom_mode, setup=_arm,
         restore=_posctl),
    Case("DO_SET_MODE land", lambda mav: mav.command_long_encode(
        1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 6, 0, 0, 0, 0),
    # (PX4 numbers: AUTO.LAND = main 4, sub 6; the default identity is PX4's)
         _ack(M.MAV_CMD_DO_SET_MODE), _mode, Mode.LAND.custom_mode, setup=_airborne,
         restore=_posctl),
    Case("SET_MODE hold", lambda mav: mav.set_mode_encode(
        1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, Mode.HOLD.custom_mode),  # PX4 AUTO.LOITER
         _ack(M.MAVLINK_MSG_ID_SET_MODE), _mode, Mode.HOLD.custom_mode, setup=_airborne,
         restore=_posctl),
    Case("PARAM_SET", lambda mav: mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 2.5,
                                                       M.MAV_PARAM_TYPE_REAL32),
         lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "MIS_TAKEOFF_ALT",
         lambda b: _param(b, "MIS_TAKEOFF_ALT"), 2.5,
         restore=lambda b: b.send(b.client.mav.param_set_encode(
             1, 1, b"MIS_TAKEOFF_ALT", 1.0, M.MAV_PARAM_TYPE_REAL32))),
    Case("PARAM_REQUEST_READ", lambda mav: mav.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT",
                                                                         -1),
         lambda m: m.get_type() == "PARAM_VALUE", None, None),
    Case("MISSION_COUNT", lambda mav: mav.mission_count_encode(1, 1, len(MISSION), 0),
         lambda m: m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST"), _mission_count,
         len(MISSION), restore=_clear, then=_send_items),
    Case("MISSION_CLEAR_ALL", lambda mav: mav.mission_clear_all_encode(1, 1, 0),
         lambda m: m.get_type() == "MISSION_ACK", _mission_count, 0, setup=_upload,
         restore=_upload),
]


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_only_signed_commands_are_obeyed(signed_bench, case):
    """Each command kind, sent unsigned, signed with another key and replayed, is neither
    answered nor obeyed (the state read back is unchanged) and is counted; signed with the key
    it is answered (signed) and obeyed (the state read back is the commanded one)."""
    bench = signed_bench
    good = bench.client
    unsigned, forger = _client(None), _client(WRONG)
    try:
        to = bench.link.local_address
        case.setup(bench)
        state = (lambda: case.read(bench)) if case.read is not None else (lambda: None)
        before = state()
        assert case.read is None or before != case.expect, f"{case.name}: nothing to change"
        n_unauth = bench.link.stats["rx_unauthenticated"]
        # unsigned and badly signed: not answered, not obeyed, counted
        for i, c in enumerate((unsigned, forger)):
            c.send_raw(c.frame(case.build(c.mav)), to)
            assert _answers(bench, [c, good], case.is_answer) == [], \
                f"{case.name}: answered sender {i}"
            assert bench.link.stats["rx_unauthenticated"] == n_unauth + i + 1
            case.then(bench)
            assert state() == before, f"{case.name}: obeyed an unauthenticated sender {i}"
        counters = bench.link.signing_counters
        assert counters.rejected_unsigned >= 1 and counters.rejected_bad_signature >= 1
        # signed with the key: answered (signed) and obeyed
        frame = good.frame(case.build(good.mav))
        good.send_raw(frame, to)
        got = _answers(bench, [good], case.is_answer)
        assert got, f"{case.name}: the signed message got no answer"
        assert all(m.get_signed() for m in got)  # the answers are signed and verified
        case.then(bench)
        if case.read is not None:
            assert state() == case.expect, f"{case.name}: the signed command was not obeyed"
        # put the state back, then the very same bytes again (a replay): not answered, not obeyed
        case.restore(bench)
        assert state() == before, f"{case.name}: could not restore the state"
        replays = counters.rejected_replay
        good.send_raw(frame, to)
        assert _answers(bench, [good], case.is_answer) == [], f"{case.name}: a replay was answered"
        assert counters.rejected_replay == replays + 1
        case.then(bench)
        assert state() == before, f"{case.name}: a replay was obeyed"
    finally:
        unsigned.close()
        forger.close()


def test_replayed_arm_does_not_rearm(signed_bench):
    bench = signed_bench
    c = bench.client
    to = bench.link.local_address
    arm = c.frame(c.mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))
    c.send_raw(arm, to)
    bench.step(5)
    assert bench.commander.armed
    c.send_raw(c.frame(c.mav.command_long_encode(1, 1, ARM, 0, 0, 0, 0, 0, 0, 0, 0)), to)
    bench.step(5)
    assert not bench.commander.armed
    c.send_raw(arm, to)  # an attacker who recorded the arm command plays it back
    bench.step(QUIET_STEPS)
    assert not bench.commander.armed and bench.link.signing_counters.rejected_replay == 1


def test_unsigned_observer_sees_telemetry_but_is_no_ground_station(signed_bench):
    bench = signed_bench
    obs = _client(None)
    try:
        bench.params.set("NAV_GCS_ACT", 2)
        timeout_s = bench.params.get("COM_GCS_TIMEOUT")
        to = bench.link.local_address
        hb = lambda c: c.frame(c.mav.heartbeat_encode(  # noqa: E731
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE))
        obs.send_raw(hb(obs), to)
        got = _answers(bench, [obs], lambda m: m.get_type() == "ATTITUDE", steps=50)
        assert got, "the unsigned observer got no telemetry"
        # (it parses signed telemetry without the key: pymavlink ignores the signature)
        assert bench.link.signing_counters.accepted_unsigned == 1
        # its HEARTBEAT does not start the GCS-loss clock (nothing to lose yet) ...
        bench.step(1, wall_dt_s=timeout_s + 1.0)
        assert not bench.commander.gcs_lost
        # ... while the signed ground station's does, and silence then trips the failsafe
        bench.client.send_raw(hb(bench.client), to)
        bench.step()
        for _ in range(3):  # the observer keeps talking: it cannot keep the link "alive"
            obs.send_raw(hb(obs), to)
            bench.step(1, wall_dt_s=timeout_s / 2.0)
        assert bench.commander.gcs_lost
    finally:
        obs.close()


# ---------------------------------------------------------------------------- processes
@pytest.fixture
def procs(tmp_path):
    ps = Procs(tmp_path)
    yield ps
    ps.close()


def _stop(proc) -> str:
    """SIGTERM (the process logs its counters on the way out); returns its whole output."""
    proc.signal(signal.SIGTERM)
    proc.wait(10.0)
    return proc.text()


def _gcs(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gcs_tools.cli", *args], capture_output=True,
                          text=True, timeout=timeout_s, cwd=REPO)


def test_sitl_sim_endpoint_obeys_only_signed_wind_commands(procs, tmp_path):
    key = tmp_path / "fleet.key"
    secret = write_key_file(key)
    hil, sim = free_udp_ports(2)
    sitl = procs.start("sitl", [sys.executable, "-m", "sitl.cli", "--hil-port", str(hil),
                                "--sim-port", str(sim), "--signing-key", str(key),
                                "--speed", "max"])
    sitl.wait_log("signing on", STARTUP_S)
    # by default both endpoints are bound to loopback only
    sitl.wait_log(f"HIL link on 127.0.0.1:{hil}", STARTUP_S)  # after the kernels compile
    sitl.wait_log(f"sim-control on 127.0.0.1:{sim}", 10.0)
    ep = f"udpout:127.0.0.1:{sim}"
    # without the key: the signed HEARTBEAT is seen, the PARAM_SET is not obeyed -> exit 1
    r = _gcs("wind", "set", "--speed", "6.5", "--sim", ep, "--sim-timeout", "10")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "signing-key" in r.stderr and r.stderr.count("\n") == 1, r.stderr
    # a wrong key: the vehicle's messages fail verification -> exit 1, naming the key
    wrong = tmp_path / "wrong.key"
    write_key_file(wrong)
    r = _gcs("wind", "set", "--speed", "6.5", "--sim", ep, "--sim-timeout", "2",
             "--signing-key", str(wrong))
    assert r.returncode == 1 and "key" in r.stderr, r.stderr
    # with the key: accepted, confirmed by the signed PARAM_VALUE echo
    r = _gcs("wind", "set", "--speed", "6.5", "--sim", ep, "--sim-timeout", "10",
             "--signing-key", str(key))
    assert r.returncode == 0, r.stdout + r.stderr
    r = _gcs("wind", "show", "--sim", ep, "--signing-key", str(key))
    assert r.returncode == 0 and any(
        line.split()[:2] == ["SIM_WIND_SPD", "6.5"] for line in r.stdout.splitlines()), r.stdout
    r = _gcs("wind", "gust", "--peak", "2", "--dir", "90", "--sim", ep, "--signing-key", str(key))
    assert r.returncode == 0, r.stdout + r.stderr
    r = _gcs("wind", "gust", "--peak", "2", "--dir", "90", "--sim", ep, "--sim-timeout", "3")
    assert r.returncode == 1, r.stdout + r.stderr
    text = _stop(sitl)
    assert "Traceback" not in text
    assert secret.hex() not in text and secret.hex()[:16] not in text
    counts = dict(kv.split("=") for kv in text.split("sim-control signing: ")[1].split()[:5])
    assert int(counts["rejected_unsigned"]) >= 2 and int(counts["rejected_bad_signature"]) >= 1
    assert int(counts["accepted_signed"]) >= 3


def test_autopilot_mission_upload_needs_the_key(procs, tmp_path):
    key = tmp_path / "fleet.key"
    secret = write_key_file(key)
    gcs_port, out_port, hil_port = free_udp_ports(3)
    ap = procs.start("autopilot", [sys.executable, "-m", "autopilot.cli", "--sitl",
                                   f"127.0.0.1:{hil_port}", "--gcs-port", str(gcs_port), "--out",
                                   f"127.0.0.1:{out_port}", "--signing-key", str(key),
                                   "--tlog", str(tmp_path / "ap.tlog")])
    ap.wait_log("signing on", STARTUP_S)
    ap.wait_log(f"on udp 127.0.0.1:{gcs_port}", 10.0)  # bound to loopback by default
    mission = REPO / "missions" / "hover_test.plan"
    ep = f"udpout:127.0.0.1:{gcs_port}"
    r = _gcs("mission", "upload", str(mission), "--connect", ep, "--timeout", "20")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "signing-key" in r.stderr, r.stderr
    r = _gcs("mission", "upload", str(mission), "--connect", ep, "--timeout", "20",
             "--signing-key", str(key))
    assert r.returncode == 0, r.stdout + r.stderr
    r = _gcs("mission", "download", "-o", str(tmp_path / "back.plan"), "--connect", ep,
             "--signing-key", str(key))
    assert r.returncode == 0, r.stdout + r.stderr
    text = _stop(ap)
    assert "Traceback" not in text and secret.hex() not in text
    assert "rejected_unsigned=" in text and "rx_unauthenticated=0" not in text
    assert secret not in (tmp_path / "ap.tlog").read_bytes()  # the tlog holds no key


def test_signing_keygen_and_show(tmp_path):
    key = tmp_path / "k.key"
    r = _gcs("signing", "keygen", str(key))
    assert r.returncode == 0 and key.exists(), r.stderr
    secret = key.read_text().strip()
    r = _gcs("signing", "show", str(key))
    assert r.returncode == 0 and secret not in r.stdout and "key " in r.stdout
    r = _gcs("signing", "keygen", str(key))
    assert r.returncode == 2 and "exists" in r.stderr
    (tmp_path / "empty.key").write_text("")
    r = _gcs("signing", "show", str(tmp_path / "empty.key"))
    assert r.returncode == 2 and "empty" in r.stderr
    # a bad key file stops the vehicle processes with exit code 2, naming the file
    r = subprocess.run([sys.executable, "-m", "sitl.cli", "--signing-key",
                        str(tmp_path / "none.key")], capture_output=True, text=True, timeout=60,
                       cwd=REPO)
    assert r.returncode == 2 and "none.key" in r.stderr
    r = subprocess.run([sys.executable, "-m", "autopilot.cli", "--signing-key",
                        str(tmp_path / "empty.key"), "--gcs-port", str(free_udp_ports(1)[0])],
                       capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 2 and "empty.key" in r.stderr
