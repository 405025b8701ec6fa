"""qball_flights without processes: the options a stack refuses, the shipped configurations,
the failure message of a wait, log-folder names."""
from __future__ import annotations

import math

import pytest

from qball_flights.harness import StackOptions, _speed, safe_name, shipped_config
from qball_flights.waits import NotAchieved, Seen, swing_deg


@pytest.mark.parametrize("bad", [dict(controller="pid"), dict(identity="ardupilot"),
                                 dict(seed=-1), dict(seed=1.5), dict(speed=0),
                                 dict(speed="fast"), dict(hold_at_s=-1.0),
                                 dict(hold_at_s=math.nan), dict(log_level="LOUD"),
                                 dict(log_level=3), dict(params="/no/such/file.params"),
                                 dict(spin_us=-1.0), dict(spin_us=math.inf),
                                 dict(spin_us="fast"), dict(spin_us=True)])
def test_options_refused_before_anything_starts(bad):
    with pytest.raises(ValueError):
        StackOptions(**bad)


@pytest.mark.parametrize("bad, says", [
    (dict(speed="fast"), "speed must be 'max' or a factor > 0 of real time, got 'fast'"),
    (dict(speed=None), "speed must be 'max'"),
    (dict(speed=True), "speed must be 'max'"),
    (dict(params={"MPC_XY_VEL_MAX": 1.0}), "params must be the path of a parameter file"),
])
def test_a_refused_option_says_which_and_why(bad, says):
    """The message names the option and what it takes (found by review: 'could not convert
    string to float' and 'expected str, bytes or os.PathLike object, not dict')."""
    with pytest.raises(ValueError, match=None) as err:
        StackOptions(**bad)
    assert says in str(err.value), str(err.value)


@pytest.mark.parametrize("bad, says", [
    (dict(seed="abc"), "seed must be an integer in 0..2**63-1, got 'abc'"),
    (dict(seed=None), "seed must be an integer"),
    (dict(seed=3.0), "seed must be an integer"),  # the simulator refused '3.0' after starting
    (dict(seed=2 ** 63), "seed must be an integer"),
    (dict(hold_at_s="2"), "hold_at_s must be a sim time >= 0 s, got '2'"),
    (dict(config=42), "config must be a path (str or os.PathLike) or None, got int 42"),
    (dict(log_dir=123), "log_dir must be a path"),
    (dict(signing_key=1), "signing_key must be a path"),
    (dict(startup_timeout_s="10"), "startup_timeout_s must be a number of wall seconds > 0"),
    (dict(startup_timeout_s=-5), "startup_timeout_s must be a number of wall seconds > 0"),
    (dict(startup_timeout_s=math.nan), "startup_timeout_s must be"),
    (dict(zenoh="no"), "zenoh must be True or False, got 'no'"),  # it started a router
    (dict(hold_on_disarm="yes"), "hold_on_disarm must be True or False (or None)"),
    (dict(controller=7), "controller must be bks, adp, rbf or module:Name, got int 7"),
])
def test_an_option_of_the_wrong_type_is_refused_naming_it(bad, says):
    """Found by review: tracebacks that named no option ("invalid literal for int()", "expected
    str, bytes or os.PathLike object, not int", a TypeError from the port wait after the
    simulator had started) or options taken as they were."""
    with pytest.raises(ValueError) as err:
        StackOptions(**bad)
    assert says in str(err.value), str(err.value)


def test_an_unknown_option_is_named_with_the_closest_one_and_the_list():
    import numpy as np

    with pytest.raises(TypeError, match=r"^unknown option 'sede' \(did you mean 'seed'\?\); "
                                        r"the options are: controller, config, seed, "):
        StackOptions.of(sede=3)
    assert StackOptions.of(seed=np.int64(3)).seed == 3  # numpy integers are integers


@pytest.mark.parametrize("call, says", [
    (lambda s: s.wait_altitude(1.0, timeout_s="5"), "timeout_s must be a finite number"),
    (lambda s: s.wait_altitude("1"), "alt_m must be a finite number, got '1'"),
    (lambda s: s.wait_altitude(1.0, tol_m=-0.1), "tol_m must be a finite number >= 0"),
    (lambda s: s.wait_position((0, 0, "1")), "enu_m must be a finite number"),
    (lambda s: s.wait_swing_below(0), "deg must be a finite number > 0"),
    (lambda s: s.wait_sim_time(None), "t_s must be a finite number >= 0"),
])
def test_a_wait_with_an_argument_of_the_wrong_type_names_it(tmp_path, call, says):
    stack = _stack_without_processes(tmp_path)
    try:
        with pytest.raises(ValueError) as err:
            call(stack)
        assert says in str(err.value), str(err.value)
    finally:
        stack.close()


def test_log_levels_in_any_case_are_taken():
    assert StackOptions(log_level="warning").log_level == "warning"


def test_speed_text_and_factor():
    assert _speed("max") == ("max", math.inf)
    assert _speed(math.inf) == ("max", math.inf)
    assert _speed(5) == ("5", 5.0)
    assert _speed("0.5") == ("0.5", 0.5)


def test_shipped_configs_are_found_by_name():
    for name in ("paper_strong", "paper_weak", "paper_strong.toml"):
        assert shipped_config(name).read_text().startswith("# The paper's")
    with pytest.raises(FileNotFoundError, match="paper_strong.toml, paper_weak.toml"):
        shipped_config("paper_calm")


def test_not_achieved_says_what_was_expected_and_seen():
    seen = Seen(sim_time_s=12.5, mode="AUTO.MISSION", armed=True, landed="IN_AIR",
                pos_enu_m=(0.1, 2.0, 1.5), relative_alt_m=1.5, swing_deg=3.25, mission_seq=4,
                reached=(0, 1, 2, 3), clock_held=False)
    exc = NotAchieved("mode AUTO.LOITER", "not within 5 s of sim time, from t = 7.50 s", seen,
                      ["[t=3.00] INFO: mode MISSION"])
    assert isinstance(exc, AssertionError)
    assert str(exc) == (
        "not achieved: mode AUTO.LOITER (not within 5 s of sim time, from t = 7.50 s); last "
        "seen at t = 12.50 s: mode AUTO.MISSION, armed, landed state IN_AIR, position ENU "
        "(0.10, 2.00, 1.50) m, altitude 1.50 m above home, swing 3.2 deg, mission item 4, "
        "items reached [0, 1, 2, 3]; recent STATUSTEXT: [t=3.00] INFO: mode MISSION")
    assert exc.seen is seen and exc.expected == "mode AUTO.LOITER"


def test_swing_is_the_total_rope_angle():
    assert swing_deg(0.0, 0.0) == 0.0
    assert swing_deg(math.radians(30.0), 0.0) == pytest.approx(30.0)
    assert swing_deg(0.0, math.radians(-20.0)) == pytest.approx(20.0)
    assert swing_deg(math.radians(30.0), math.radians(40.0)) == pytest.approx(
        math.degrees(math.acos(math.cos(math.radians(30.0)) * math.cos(math.radians(40.0)))))


def test_test_ids_become_one_folder_name():
    assert safe_name("examples/test_x.py::test_a[seed=1-adp]") == \
        "examples_test_x.py_test_a_seed_1-adp"
    assert "/" not in safe_name("../../etc") and safe_name("::") == "test"


# --------------------------------------------------------------------- a stack without processes
def _stack_without_processes(tmp_path):
    """A SitlStack whose links are real loopback connections that no process answers (what
    the harness refuses before it sends anything needs no vehicle)."""
    from gcs_tools import mavclient as mc
    from qball_flights.harness import GcsClient, Ports, SitlStack, _Resources

    res = _Resources()
    vehicle = mc.Connection(mc.Endpoint("udpin", "127.0.0.1", 0), heartbeat_period_s=None)
    sim = mc.Connection(mc.Endpoint("udpout", "127.0.0.1", vehicle.sock.getsockname()[1]),
                        heartbeat_period_s=None)
    res.connections += [vehicle, sim]
    return SitlStack(options=StackOptions(), instance=0, ports=Ports(0, 0, 0, 0, 0, 0),
                     log_dir=tmp_path, gcs=GcsClient(vehicle), sim=sim, _res=res)


def test_a_stopped_stack_says_it_is_stopped_and_by_what(tmp_path):
    """Given a stack stopped by stop(), Then its waits, its ground-station client, its
    simulator calls and the raw connections raise StackError naming the stop, not the
    ValueError of a closed socket's file descriptor (-1)."""
    from gcs_tools import mavclient as mc
    from qball_flights.harness import StackError

    stack = _stack_without_processes(tmp_path)
    stack.stop()
    stopped = r"^the stack is stopped \(by stop\(\)\): its processes have exited; start a new"
    for use in (lambda: stack.wait_sim_time(100.0), lambda: stack.wait_disarmed(),
                stack.gcs.arm, lambda: stack.gcs.takeoff(1.0), lambda: stack.gcs.pump(),
                lambda: stack.gcs.conn.recv(0.1), lambda: stack.sim_param_get("SIM_HOLD"),
                stack.release_hold, lambda: stack.set_wind(speed_m_s=1.0),
                lambda: stack.gust(peak_m_s=1.0, dir_from_deg=0.0),
                lambda: mc.param_read(stack.sim, "SIM_HOLD")):
        with pytest.raises(StackError, match=stopped):
            use()
    stack.close()  # closing a stopped stack is fine, and keeps what stopped it
    with pytest.raises(StackError, match=r"by stop\(\)"):
        stack.wait_armed()


def test_a_stack_left_by_its_with_block_says_so(tmp_path):
    from qball_flights.harness import StackError

    with _stack_without_processes(tmp_path) as stack:
        pass
    with pytest.raises(StackError, match=r"stopped \(by the end of its with block\)"):
        stack.gcs.disarm()


def test_an_unknown_simulator_parameter_is_refused_at_once(tmp_path):
    """The simulator does not answer a name it does not have (a read or a set of one would
    time out after 4 tries of 1 s): the harness refuses it before sending, with the close
    names, or all of them."""
    from gcs_tools.mavclient import NoSuchParam

    stack = _stack_without_processes(tmp_path)
    try:
        with pytest.raises(NoSuchParam, match=r"^the simulator has no parameter SIM_NOPE "
                                              r"\(its parameters: SIM_WIND_SPD, .*SIM_HOLD, "):
            stack.sim_param_set("SIM_NOPE", 1.0)
        with pytest.raises(NoSuchParam, match=r"no parameter SIM_HOLDD \(did you mean "
                                              r"SIM_HOLD, "):
            stack.sim_param_get("SIM_HOLDD")
    finally:
        stack.close()


@pytest.mark.parametrize("controller, why", [
    ("nosuchmod:Nope", r"^controller 'nosuchmod:Nope': cannot import 'nosuchmod': "
                       r"ModuleNotFoundError"),
    ("no/such/file.py:Ctrl", r"^no controller module file 'no/such/file.py'$")])
def test_a_controller_that_does_not_load_is_refused_before_anything_starts(controller, why,
                                                                           monkeypatch):
    """The check of qball-stack (autopilot.control.external.load_problem), before a port is
    chosen or a process started: not qball-autopilot's exit code 2 at start-up."""
    from qball_flights import fleet_harness, harness
    from qball_flights.harness import StackError

    def no_process(*args, **kwargs):
        raise AssertionError("a process was started")

    monkeypatch.setattr(harness, "Child", no_process)
    monkeypatch.setattr(fleet_harness, "Child", no_process)
    monkeypatch.setattr(harness, "free_udp_ports", no_process)
    monkeypatch.setattr(fleet_harness, "free_udp_ports", no_process)
    for start in (harness.start_stack, lambda **o: fleet_harness.start_fleet(2, **o)):
        with pytest.raises(StackError, match=why):
            start(controller=controller)


def test_an_empty_mission_and_a_takeoff_to_no_altitude_are_refused_before_sending(tmp_path):
    """An empty upload would clear the vehicle's mission (MISSION_COUNT 0) and a NaN takeoff
    altitude would be the vehicle's default: the harness refuses both, sending nothing (as
    qball-gcs does)."""
    import numpy as np

    from gcs_tools.spiral import hover_mission

    stack = _stack_without_processes(tmp_path)
    try:
        sent = []
        stack.gcs.conn.send = lambda *a, **k: sent.append(a)  # nothing may reach the wire
        with pytest.raises(ValueError, match=r"^upload_mission: the mission is empty, nothing "
                                             r"was sent .*clear_mission\(\) removes it"):
            stack.gcs.upload_mission([])
        empty = hover_mission()
        empty.items.clear()
        with pytest.raises(ValueError, match="the mission is empty"):
            stack.gcs.upload_mission(empty)
        for bad in (float("nan"), float("inf"), 0.0, -1.0, True, "2", None):
            with pytest.raises(ValueError, match=r"^takeoff: the altitude must be a finite "
                                                 r"number of metres above 0"):
                stack.gcs.takeoff(bad)
        assert sent == []
        # numpy numbers are numbers (the refusal is of the value, not of its type)
        with pytest.raises(ValueError, match="above 0"):
            stack.gcs.takeoff(np.float32(-2.0))
    finally:
        stack.close()
