"""``qball-gcs`` as an operator console on the real stack (``qball-sitl`` + ``qball-autopilot``
on free loopback ports, unpaced): arm, take off, hold, switch modes, land, disarm, each printing
the vehicle's answer and waiting for the state it asked for; refusals name the reason; Ctrl-C
during ``fly`` lands the vehicle and says what to do next; ``qball-stack`` with
``--free-ports`` reports its vehicle up only once heard, and fails with the child's last line.

Every wait is bounded (sim time inside qball-gcs, wall-clock timeouts of the subprocesses here);
every process is stopped by the ``procs`` fixture (of the gcs CLI tests).
"""
from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from gcs_tools import mavclient as mc
from tests.integration.test_gcs_cli import (MISSIONS, REPO, STARTUP_S, Stack,  # noqa: F401
                                            procs, run_cli, wait_stack_up)


class GroundStation:
    """A ground station that stays connected between the commands (on the telemetry port,
    sending a GCS HEARTBEAT every second from a thread), as QGC would be: the vehicle's
    GCS-loss failsafe must not act between two commands of the test."""

    def __init__(self, stack: Stack):
        self.conn = mc.Connection(mc.parse_endpoint(stack.vehicle))
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        for _ in range(100_000):  # bounded: 0.05 s a round
            if self.stop.is_set():
                return
            self.conn.recv(0.05)
            self.conn._queue.clear()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5.0)
        self.conn.close()


@pytest.fixture
def ground_station():
    made = []

    def _make(stack: Stack) -> GroundStation:
        g = GroundStation(stack)
        made.append(g)
        return g
    yield _make
    for g in made:
        g.close()


def _state(stack: Stack) -> mc.VehicleState:
    """A snapshot of the vehicle's state from its telemetry (about 1.5 s of it)."""
    with mc.Connection(mc.parse_endpoint(stack.vehicle_link)) as conn:
        conn.connect(5.0)
        conn.drain(1.5)
        return conn.state


def test_operator_commands_fly_the_vehicle_up_and_down(procs, tmp_path, ground_station):
    """Given the real stack, vehicle disarmed on the ground
    When the operator runs takeoff (before the arm: waits for it), disarm, arm, takeoff 1.5, hold,
    mode POSCTL, mode AUTO.LOITER, mode OFFBOARD (refused: no setpoints), land
    Then each prints the vehicle's COMMAND_ACK result and the state it waited for; refusals exit
    1 with the vehicle's reason; at the end the vehicle is disarmed on the ground."""
    stack = Stack(procs, tmp_path, truth=False, tlog=False)
    wait_stack_up(stack)
    ground_station(stack)
    link = ("--connect", stack.vehicle_link)

    # take-off before the arm (PX4's and QGC's order): accepted, the climb waits for the arm
    r = run_cli("takeoff", "1.5", *link)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "takeoff to 1.5 m: ACCEPTED" in r.stdout and "when armed" in r.stdout, r.stdout
    assert _state(stack).mode == "AUTO.TAKEOFF"
    r = run_cli("mode", "posctl", *link)  # back on the ground in POSCTL for what follows
    assert r.returncode == 0, r.stdout + r.stderr

    r = run_cli("disarm", *link)  # already disarmed: accepted, nothing to wait for
    assert r.returncode == 0 and "disarm: ACCEPTED" in r.stdout, r.stdout + r.stderr

    for _ in range(30):  # the estimator may need a moment after start-up (preflight)
        r = run_cli("arm", *link)
        if r.returncode == 0:
            break
        assert "TEMPORARILY_REJECTED" in r.stderr and "preflight" in r.stderr, r.stderr
        time.sleep(0.5)
    assert r.returncode == 0, r.stderr
    assert "arm: ACCEPTED" in r.stdout and "armed at sim t = " in r.stdout, r.stdout

    r = run_cli("takeoff", "1.5", *link, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "takeoff to 1.5 m: ACCEPTED" in r.stdout
    assert "1.5 m above home at sim t = " in r.stdout, r.stdout
    st = _state(stack)
    assert st.armed and st.relative_alt_m == pytest.approx(1.5, abs=0.15), st

    r = run_cli("hold", *link)
    assert r.returncode == 0 and "mode AUTO.LOITER at sim t = " in r.stdout, r.stdout + r.stderr
    r = run_cli("mode", "posctl", *link)
    assert r.returncode == 0 and "mode POSCTL at sim t = " in r.stdout, r.stdout + r.stderr
    r = run_cli("mode", "HOLD", *link)
    assert r.returncode == 0 and "mode AUTO.LOITER at sim t = " in r.stdout, r.stdout + r.stderr
    r = run_cli("mode", "OFFBOARD", *link)
    assert r.returncode == 1 and "DENIED" in r.stderr and "setpoint" in r.stderr, r.stderr

    r = run_cli("disarm", *link)  # in the air without --force: refused, with the reason
    assert r.returncode == 1 and "TEMPORARILY_REJECTED" in r.stderr and "in flight" in r.stderr, r.stderr

    r = run_cli("fly", MISSIONS / "hover_test.plan", *link)  # armed: the hint names land
    assert r.returncode == 1 and "qball-gcs land" in r.stderr, r.stderr

    r = run_cli("land", *link, timeout=150)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "land: ACCEPTED" in r.stdout and "touchdown and disarm at sim t = " in r.stdout
    st = _state(stack)
    assert not st.armed and st.landed == "ON_GROUND", st


def _signals_as_at_a_terminal() -> None:
    """In the child: SIGINT and SIGTERM delivered and handled as in a terminal, whatever this
    test process inherited or another test of the session left (an ignored SIGINT is
    inherited across exec, and the suite once saw a Ctrl-C that never arrived)."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_ctrl_c_during_fly_lands_the_vehicle_and_says_what_next(procs, tmp_path,
                                                                ground_station, sig):
    """Given the real stack and ``qball-gcs fly`` flying the square mission
    When it gets SIGINT (Ctrl-C), or SIGTERM (a CI job's timeout), once the mission runs
    Then it commands LAND, prints that the vehicle is landing and the next step, exits 130,
    and the vehicle lands and disarms by itself."""
    stack = Stack(procs, tmp_path, truth=False, tlog=False, speed="1")
    wait_stack_up(stack)
    ground_station(stack)
    proc = subprocess.Popen([sys.executable, "-m", "gcs_tools.cli", "fly",
                             str(MISSIONS / "square.plan"), "--connect", stack.vehicle_link],
                            cwd=REPO, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"),
                            preexec_fn=_signals_as_at_a_terminal)
    try:
        lines = []
        deadline = time.monotonic() + 120.0
        for _ in range(10_000):  # until the mission started (the vehicle is in the air)
            line = proc.stdout.readline()
            if not line or time.monotonic() > deadline:
                break
            lines.append(line)
            if "mission started" in line:
                break
        assert any("mission started" in ln for ln in lines), "".join(lines)
        time.sleep(3.0)  # a few seconds into the mission, at real-time speed
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 130, "".join(lines) + out + err
    assert "Traceback" not in err, err
    assert "land: ACCEPTED" in out, out
    assert "the vehicle is landing" in err and "qball-gcs disarm" in err, err
    # the vehicle lands by itself: AUTO.LAND now, disarmed on the ground within 60 s sim
    with mc.Connection(mc.parse_endpoint(stack.vehicle_link)) as conn:
        conn.connect(5.0)
        conn.drain(1.2)
        assert conn.state.mode == "AUTO.LAND" or not conn.state.armed, conn.state.mode
        from gcs_tools.fly import FlyOptions, wait_until
        wait_until(conn, lambda: not conn.state.armed, 60.0, "the disarm", FlyOptions())
        conn.drain(0.6)
        assert conn.state.landed == "ON_GROUND"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_every_command_takes_sigterm_as_an_interrupt(sig):
    """Given ``qball-gcs mission upload`` waiting for a vehicle that does not answer, When it
    gets SIGINT or SIGTERM (a CI job's timeout), Then it says "interrupted" and exits 130, no
    traceback (a SIGTERM ended it silently with -15, while only ``fly`` took it)."""
    from qball_common.net import free_udp_ports

    (port,) = free_udp_ports(1)
    proc = subprocess.Popen([sys.executable, "-m", "gcs_tools.cli", "mission", "upload",
                             "square", "--connect", f"udp:127.0.0.1:{port}", "--timeout", "60"],
                            cwd=REPO, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=_signals_as_at_a_terminal)
    try:
        time.sleep(2.0)  # (a lower bound: it is waiting for the vehicle's HEARTBEAT by then)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 130, out + err
    assert "qball-gcs: interrupted" in err and "Traceback" not in err, err


def test_qball_stack_free_ports_reports_up_after_heartbeats_and_fails_with_the_last_line(
        tmp_path):
    """Given ``qball-stack --free-ports --speed max``
    Then it prints "1 vehicle up" with the ports, and qball-gcs talks to the vehicle there;
    Given a stack on an instance whose GCS link port is taken
    Then it exits 1 naming the child and its last log line, without claiming a vehicle up."""
    log = tmp_path / "stack.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "qball_flights.stack", "--free-ports",
                                 "--speed", "max", "--log-level", "WARNING"], cwd=REPO,
                                stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + STARTUP_S + 30
            text = ""
            while time.monotonic() < deadline and proc.poll() is None:
                text = log.read_text()
                if "vehicle up" in text and "GCS link udpout:" in text:
                    break
                time.sleep(0.2)
            assert "1 vehicle up" in text, text
            link = text.split("GCS link ")[1].split(",")[0]
            r = run_cli("mode", "HOLD", "--connect", link)
            assert r.returncode == 0 and "mode AUTO.LOITER" in r.stdout, r.stdout + r.stderr
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(15) == 0, log.read_text()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)

    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for inst in range(200, 253):  # an instance whose GCS link port we can take
            try:
                busy.bind(("127.0.0.1", 18570 + inst))
                break
            except OSError:
                continue
        r = subprocess.run([sys.executable, "-m", "qball_flights.stack", "--instance", str(inst),
                            "--speed", "max", "--log-level", "WARNING"], cwd=REPO,
                           stdin=subprocess.DEVNULL, capture_output=True, text=True,
                           timeout=STARTUP_S + 30)
    finally:
        busy.close()
    assert r.returncode == 1, r.stderr
    assert re.search(r"\b\d+ vehicles? up\b", r.stderr) is None, r.stderr
    last = [ln for ln in r.stderr.splitlines() if "qball-stack: error:" in ln]
    assert len(last) == 1 and f"autopilot[{inst}] exited with code 1" in last[0], r.stderr
    assert f"127.0.0.1:{18570 + inst}" in last[0] and "in use" in last[0], last[0]
