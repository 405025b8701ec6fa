"""Many vehicles in shared processes: ``python -m sitl.fleet`` serving every simulator and
``python -m autopilot.fleet`` running every flight stack, over loopback UDP.

The test picks free loopback ports for every vehicle (HIL, sim-control, GCS link) and binds a
ground-station connection per vehicle (:class:`gcs_tools.mavclient.Connection`, udpin) whose port
it hands to the autopilots as their telemetry output. Every process is killed in a fixture
finalizer; every wait is bounded in wall time.
"""
from __future__ import annotations

import re
import signal
import socket
import sys
import threading
import time
from pathlib import Path

import pytest

from gcs_tools import mavclient as mc
from gcs_tools.spiral import hover_mission
from qball_common.mavwire import mavlink
from qball_common.net import free_udp_ports
from qball_flights.gcs_client import GcsClient
from net_harness import Procs, TakenLinkPorts

REPO = Path(__file__).resolve().parents[2]
STARTUP_S = 120.0  # wall: a first start compiles the numba kernels; the machine may be busy
N = 3
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED


class Fleet:
    """3 vehicles in one simulator process and one autopilot process, at --speed max."""

    def __init__(self, tmp: Path, *, sitl_args=(), ap_args=(), gcs: bool = True):
        self.procs = Procs(tmp)
        ports = free_udp_ports(3 * N)
        self.hil, self.sim, self.link = ports[:N], ports[N:2 * N], ports[2 * N:]
        self.conns: list[mc.Connection] = []
        self.gcs: list[GcsClient] = []
        self._stop = threading.Event()
        self._pumps: list[threading.Thread] = []
        outs = []
        if not gcs:  # telemetry to free ports nobody listens on (not to the default ones)
            outs = [f"127.0.0.1:{p}" for p in free_udp_ports(N)]
        else:
            for k in range(N):
                c = mc.Connection(mc.Endpoint("udpin", "127.0.0.1", 0), want_sysid=1 + k,
                                  name=f"vehicle {1 + k}")
                port = c.sock.getsockname()[1]
                c.endpoint = mc.Endpoint("udpin", "127.0.0.1", port)
                c.expect_from = ("127.0.0.1", self.link[k])
                self.conns.append(c)
                outs.append(f"127.0.0.1:{port}")
        py = sys.executable
        self.sitl = self.procs.start("sitl-fleet", [
            py, "-m", "sitl.fleet", "--count", str(N), "--speed", "max", "--seed", "0",
            "--hil-ports", ",".join(map(str, self.hil)),
            "--sim-ports", ",".join(map(str, self.sim)), *sitl_args])
        self.sitl.wait_log(r"3 vehicles in one loop", STARTUP_S)
        ap = [py, "-m", "autopilot.fleet", "--count", str(N), "--speed", "max",
              "--sitl-ports", ",".join(map(str, self.hil)),
              "--gcs-ports", ",".join(map(str, self.link)), *ap_args]
        if outs:
            ap += ["--outs", ",".join(outs)]
        self.autopilot = self.procs.start("autopilot-fleet", ap)

    def connect(self) -> None:
        for c in self.conns:
            c.connect(STARTUP_S)
            g = GcsClient(c)
            self.gcs.append(g)
            t = threading.Thread(target=self._pump, args=(g,), daemon=True)
            t.start()
            self._pumps.append(t)

    def _pump(self, g: GcsClient) -> None:
        """Between the test's calls: queue the vehicle's messages, send our HEARTBEAT."""
        while not self._stop.wait(0.05):
            try:
                if g.lock.acquire(timeout=0.2):
                    try:
                        g.background_step()
                    finally:
                        g.lock.release()
            except (OSError, ValueError):
                return

    def sim_time(self, k: int) -> float:
        g = self.gcs[k]
        g.pump()
        return g.state.sim_time_s or 0.0

    def close(self) -> None:
        """Stop the ground stations and both processes (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        for t in self._pumps:
            t.join(2.0)
        for c in self.conns:
            c.close()
        self.procs.close()


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    f = Fleet(tmp_path_factory.mktemp("fleet"))
    try:
        f.connect()
        yield f
    finally:
        f.close()


def _wait(cond, timeout_s: float, what: str, step_s: float = 0.02):
    deadline = time.monotonic() + timeout_s
    for _ in range(int(timeout_s / step_s) + 2):
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            break
        time.sleep(step_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def test_each_vehicle_answers_heartbeat_with_its_own_system_id_on_its_own_port(fleet):
    """Given 3 vehicles in shared processes
    When a ground station sends HEARTBEAT to vehicle k's GCS link port
    Then the answer on that socket comes from system 1+k, and no other system is heard on it."""
    heard: dict[int, set[int]] = {}
    for k in range(N):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", 0))
            s.settimeout(0.1)
            mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
            mav.robust_parsing = True
            hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS,
                                                   mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
            systems: set[int] = set()
            deadline = time.monotonic() + 20.0
            heartbeats = 0
            for _ in range(2000):
                if time.monotonic() > deadline or heartbeats >= 5:
                    break
                s.sendto(hb.pack(mav), ("127.0.0.1", fleet.link[k]))
                try:
                    data = s.recv(65535)
                except socket.timeout:
                    continue
                for m in mav.parse_buffer(data) or []:
                    if m.get_type() == "HEARTBEAT":
                        systems.add(m.get_srcSystem())
                        heartbeats += 1
            heard[k] = systems
        finally:
            s.close()
    assert heard == {0: {1}, 1: {2}, 2: {3}}, heard


def test_mission_upload_arm_and_takeoff_on_vehicle_2_flies_only_vehicle_2(fleet):
    """Given 3 vehicles at rest on the ground
    When vehicle 2 gets a hover mission, is armed and takes off to 1 m
    Then it climbs to 1 m while vehicles 1 and 3 stay disarmed on the ground."""
    g2 = fleet.gcs[1]
    g2.upload_mission(hover_mission(alt_m=1.0, hold_s=30.0))
    assert g2.download_mission()  # the mission is vehicle 2's
    for k in (0, 2):
        assert fleet.gcs[k].download_mission() == []
    g2.arm()
    g2.takeoff(1.0)
    t0 = fleet.sim_time(1)

    def up() -> bool:
        g2.pump()
        return abs(g2.state.pos_enu_m[2] - 1.0) < 0.15

    _wait(up, 60.0, "vehicle 2 at 1 m")
    # the others have run as long (they step in the same loop) and are still on the ground
    _wait(lambda: all(fleet.sim_time(k) > t0 + 1.0 for k in (0, 2)), 30.0,
          "the sim time of vehicles 1 and 3 to advance")
    for k in (0, 2):
        st = fleet.gcs[k].state
        assert not st.base_mode & ARMED, f"vehicle {k + 1} armed"
        assert abs(st.pos_enu_m[2]) < 0.05, f"vehicle {k + 1} at {st.pos_enu_m}"
    assert g2.state.base_mode & ARMED


def test_a_malformed_datagram_is_counted_and_dropped_and_every_vehicle_keeps_stepping(fleet):
    """Given 3 vehicles stepping
    When garbage arrives on vehicle 1's HIL port
    Then all three keep stepping, and when the simulator process stops, vehicle 1's HIL link
    counts it as malformed and vehicles 2 and 3 count nothing malformed."""
    t0 = [fleet.sim_time(k) for k in range(N)]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(b"\x00not mavlink\xff" * 4, ("127.0.0.1", fleet.hil[0]))
    _wait(lambda: all(fleet.sim_time(k) > t0[k] + 2.0 for k in range(N)), 60.0,
          "every vehicle's sim time to advance 2 s")
    fleet.sitl.signal(signal.SIGTERM)
    assert fleet.sitl.wait(30.0) == 0
    text = fleet.sitl.text()
    malformed = {int(m.group(1)): int(m.group(2)) for m in re.finditer(
        r"sitl\.bridge\[(\d+)\]: stopped after \d+ HIL steps .*?HIL link .*?malformed=(\d+)",
        text)}
    assert malformed == {1: 1, 2: 0, 3: 0}, text[-3000:]
    # the fleet is done: nothing of it may talk to ports that later tests are given
    fleet.close()


def _truth(tmp: Path, fleet_run: bool) -> bytes:
    """Vehicle 2 (seed 0+1) flying the paper experiment for 2 s of sim time at --speed max:
    in the shared processes with vehicles 1 and 3 beside it, or alone."""
    stop = ["--stop-at", "2"]
    if fleet_run:
        f = Fleet(tmp, gcs=False, sitl_args=[*stop, "--truth-log", str(tmp / "v{sysid}.bin")],
                  ap_args=["--experiment", "paper"])
        try:
            assert f.sitl.wait(STARTUP_S) == 0, f.sitl.text()[-3000:]
        finally:
            f.close()
        return (tmp / "v2.bin").read_bytes()
    procs = Procs(tmp)
    hil, sim, link = free_udp_ports(3)
    py = sys.executable
    try:
        sitl = procs.start("sitl", [py, "-m", "sitl.cli", "--instance", "1", "--speed", "max",
                                    "--seed", "1", "--hil-port", str(hil), "--sim-port",
                                    str(sim), *stop, "--truth-log", str(tmp / "solo.bin")])
        sitl.wait_log(r"HIL link on", STARTUP_S)
        procs.start("autopilot", [py, "-m", "autopilot.cli", "--instance", "1", "--speed",
                                  "max", "--sitl", f"127.0.0.1:{hil}", "--gcs-port", str(link),
                                  "--out", f"127.0.0.1:{free_udp_ports(1)[0]}",
                                  "--experiment", "paper"])
        assert sitl.wait(STARTUP_S) == 0, sitl.text()[-3000:]
    finally:
        procs.close()
    return (tmp / "solo.bin").read_bytes()


def test_a_vehicles_truth_log_in_the_shared_processes_is_the_solo_flights(tmp_path):
    """Given vehicle 2 (seed 1) flying the paper experiment for 2 s at --speed max
    When it flies in the shared processes beside vehicles 1 and 3, and when it flies alone
    (qball-sitl + qball-autopilot)
    Then its truth logs are byte-identical."""
    (tmp_path / "fleet").mkdir()
    (tmp_path / "solo").mkdir()
    shared = _truth(tmp_path / "fleet", True)
    solo = _truth(tmp_path / "solo", False)
    assert len(solo) > 400 * 50  # 500 HIL steps of rows
    assert shared == solo


def _children_of(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            stat = (p / "stat").read_text()
        except OSError:
            continue
        if int(stat[stat.rindex(")") + 2:].split()[1]) == pid:
            out.append(int(p.name))
    return out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc for child pids")
@pytest.mark.parametrize("groups", [None, 2])
def test_qball_stack_shared_processes_runs_two_processes_per_group(tmp_path, groups):
    """Given ``qball-stack --count 3 --processes shared --free-ports --speed max`` (one group
    by default for 3 vehicles; ``--groups 2``: vehicles 1-2 and 3, with ``--identity
    generic``)
    Then it starts two children per group (sitl.fleet and autopilot.fleet, serving 2 + 1
    vehicles with --groups 2), reports the three vehicles up, and each vehicle's telemetry port
    hears HEARTBEATs of its own system id only;
    When it gets SIGTERM
    Then it exits 0 and all children are gone."""
    procs = Procs(tmp_path)
    try:
        stack = procs.start("qball-stack", [
            sys.executable, "-m", "qball_flights.stack", "--count", str(N), "--processes",
            "shared", "--free-ports", "--speed", "max", "--log-level", "WARNING",
            *(["--groups", str(groups), "--identity", "generic"] if groups else [])])
        stack.wait_log(r"3 vehicles up", STARTUP_S)
        spans = "systems 1..3" if groups is None else "systems 1..2 | systems 3..3"
        stack.wait_log(re.escape(f"({spans})"), 10.0)
        kids = _children_of(stack.pid)
        argvs = [Path("/proc", str(k), "cmdline").read_bytes().split(b"\0") for k in kids]
        served = sorted((a[2], a[a.index(b"--count") + 1]) for a in argvs)
        if groups is None:
            assert served == [(b"autopilot.fleet", b"3"), (b"sitl.fleet", b"3")], served
        else:
            assert served == [(b"autopilot.fleet", b"1"), (b"autopilot.fleet", b"2"),
                              (b"sitl.fleet", b"1"), (b"sitl.fleet", b"2")], served
        stack.wait_log(r"system 3: telemetry to udp", 10.0)  # (printed after the spans line)
        ports = {int(m.group(1)): int(m.group(2)) for m in re.finditer(
            r"system (\d+): telemetry to udp 127\.0\.0\.1:(\d+)", stack.text())}
        assert sorted(ports) == [1, 2, 3]
        socks = {}
        try:
            for sysid, port in ports.items():
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks[sysid] = s
                s.bind(("127.0.0.1", port))
                s.settimeout(0.1)
            heard = {}
            autopilots: set[int] = set()
            for sysid, s in socks.items():
                mav = mavlink.MAVLink(None)
                mav.robust_parsing = True
                seen: set[int] = set()
                deadline = time.monotonic() + 20.0
                n_hb = 0
                for _ in range(100_000):
                    if n_hb >= 3 or time.monotonic() > deadline:
                        break
                    try:
                        data = s.recv(65535)
                    except socket.timeout:
                        continue
                    for m in mav.parse_buffer(data) or []:
                        if m.get_type() == "HEARTBEAT":
                            seen.add(m.get_srcSystem())
                            autopilots.add(m.autopilot)
                            n_hb += 1
                heard[sysid] = seen
        finally:
            for s in socks.values():
                s.close()
        assert heard == {1: {1}, 2: {2}, 3: {3}}, heard
        # and every vehicle says the identity asked for (--identity; px4 by default)
        assert autopilots == {mavlink.MAV_AUTOPILOT_GENERIC if groups
                              else mavlink.MAV_AUTOPILOT_PX4}, autopilots
        stack.signal(signal.SIGTERM)
        assert stack.wait(30.0) == 0
        _wait(lambda: not any(Path("/proc", str(k)).exists() for k in kids), 10.0,
              "the children to be gone")
    finally:
        procs.close()


def test_the_harness_fleet_starts_again_when_a_chosen_port_was_taken(tmp_path, monkeypatch):
    """Given another program holding the GCS-link port chosen for the first vehicle of a
    ``start_fleet(2)`` (taken between the choice and the fleet autopilot's start), Then the
    fleet autopilot's start-up error makes the fleet start again on newly chosen ports, and
    both vehicles come up on them."""
    from qball_flights import fleet_harness
    from qball_flights.fleet_harness import start_fleet

    pick = TakenLinkPorts()
    monkeypatch.setattr(fleet_harness, "free_udp_ports", pick)
    try:
        with start_fleet(2, speed="max", log_dir=tmp_path, startup_timeout_s=STARTUP_S) as fleet:
            assert len(pick.chosen) == 4  # two vehicles, twice
            links = [v.ports.gcs_link for v in fleet.vehicles]
            assert links == [pick.chosen[2][2], pick.chosen[3][2]] and pick.busy not in links
            for v in fleet.vehicles:
                assert v.gcs.param_get("MPC_XY_VEL_MAX") > 0.0  # each link answers
    finally:
        pick.close()


def test_the_harness_fleet_flies_one_vehicle_and_leaves_the_other_on_the_ground(tmp_path):
    """Given ``start_fleet(2)`` (two vehicles in the shared processes, the harness's stacks)
    When the second one arms and takes off to 1 m
    Then it reaches 1 m, the first stays disarmed on the ground, and each truth log (under
    its own vehicle folder) says so."""
    from qball_flights.fleet_harness import start_fleet

    with start_fleet(2, speed="max", log_dir=tmp_path, startup_timeout_s=STARTUP_S) as fleet:
        a, b = fleet.vehicles
        assert b.sysid == a.sysid + 1
        assert a.truth_log_path != b.truth_log_path
        b.gcs.arm()
        b.gcs.takeoff(1.0)
        b.wait_altitude(1.0, tol_m=0.15, timeout_s=30)
        a.gcs.pump()
        assert not a.gcs.state.base_mode & ARMED
        fleet.stop()
        ta, tb = a.read_truth(), b.read_truth()
    assert float(tb.pos_enu_m[:, 2].max()) > 0.85
    assert float(abs(ta.pos_enu_m[:, 2]).max()) < 0.05
    assert len(ta.t_s) > 0


def test_each_vehicle_of_a_fleet_has_its_own_clock_hold(tmp_path):
    """Given ``start_fleet(2, hold_at_s=1)``: both clocks hold at t = 1 s
    When only the first vehicle's hold is released (SIM_HOLD 0 on its sim-control endpoint)
    Then its sim time runs on past 2 s while the second vehicle's stays held at 1 s."""
    from qball_flights.fleet_harness import start_fleet

    with start_fleet(2, speed="max", hold_at_s=1.0, log_dir=tmp_path,
                     startup_timeout_s=STARTUP_S) as fleet:
        a, b = fleet.vehicles
        a.wait_held()
        b.wait_held()
        a.release_hold()
        a.wait_sim_time(2.0)
        assert b.sim_param_get("SIM_HOLD") == 1.0
        b.gcs.pump()
        assert (b.gcs.state.sim_time_s or 0.0) <= 1.0 + 1e-6


def _held_truth(tmp: Path, groups) -> list[bytes]:
    """Three vehicles of the harness fleet in strong wind: held at t = 0.5 s, armed while held
    (so the flight clock, and with it the wind of each vehicle's seed, starts at exactly 0.5
    s), run on to a second hold at 1.5 s: every vehicle's truth log."""
    from qball_flights.fleet_harness import start_fleet

    with start_fleet(3, groups=groups, config="paper_strong", speed="max", seed=4,
                     hold_at_s=0.5, log_dir=tmp, startup_timeout_s=STARTUP_S) as fleet:
        assert [v.options.seed for v in fleet.vehicles] == [4, 5, 6]
        for v in fleet.vehicles:
            v.wait_held()
            v.gcs.arm()
            v.sim_param_set("SIM_HOLD_AT", 1.5)
            v.release_hold()
        for v in fleet.vehicles:
            v.wait_sim_time(1.0)
            v.wait_held()
        fleet.stop()
        return [v.truth_log_path.read_bytes() for v in fleet.vehicles]


def test_a_fleet_in_two_groups_runs_four_processes_and_flies_the_vehicles_of_one_group(
        tmp_path):
    """Given ``start_fleet(3, groups=2)``: vehicles 1-2 in one simulator + autopilot process
    pair, vehicle 3 in a second pair (four processes, four logs)
    When vehicle 3 (the second group's) arms and takes off to 1 m
    Then it reaches 1 m while vehicles 1 and 2 stay disarmed on the ground."""
    from qball_flights.fleet_harness import start_fleet

    with start_fleet(3, groups=2, speed="max", log_dir=tmp_path,
                     startup_timeout_s=STARTUP_S) as fleet:
        logs = sorted(p.name for p in tmp_path.glob("*-fleet*.log"))
        assert logs == ["autopilot-fleet-0.log", "autopilot-fleet-1.log", "sitl-fleet-0.log",
                        "sitl-fleet-1.log"]
        a, b, c = fleet.vehicles
        assert (b.sysid, c.sysid) == (a.sysid + 1, a.sysid + 2)
        c.gcs.arm()
        c.gcs.takeoff(1.0)
        c.wait_altitude(1.0, tol_m=0.15, timeout_s=30)
        for v in (a, b):
            v.gcs.pump()
            assert not v.gcs.state.base_mode & ARMED
        fleet.stop()
        tc = c.read_truth()
        ta, tb = a.read_truth(), b.read_truth()
        alone = f"1 vehicles in one loop (systems {c.sysid}..{c.sysid})"
    assert float(tc.pos_enu_m[:, 2].max()) > 0.85
    assert max(float(abs(t.pos_enu_m[:, 2]).max()) for t in (ta, tb)) < 0.05
    text = (tmp_path / "sitl-fleet-1.log").read_text()
    assert alone in text, text[-2000:]


def test_a_vehicles_truth_log_does_not_depend_on_the_grouping(tmp_path):
    """Given the same three vehicles (seeds 4, 5, 6, strong wind) held at t = 0.5 s
    When they run in one group, and in two groups (1-2 | 3)
    Then each vehicle's truth log is byte-identical between the two, and the three differ
    from each other (each its own seed's wind)."""
    (tmp_path / "one").mkdir()
    (tmp_path / "two").mkdir()
    one = _held_truth(tmp_path / "one", 1)
    two = _held_truth(tmp_path / "two", 2)
    assert all(len(t) > 100 * 50 for t in one)
    assert one == two
    assert len(set(one)) == 3
